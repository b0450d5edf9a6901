"""Model (1): discretization checked against closed-form kinematics and the matrix exponential."""

import numpy as np
import pytest

from companion.model import LinearModel, ModelError, double_integrator, double_integrator_with_lag


def test_double_integrator_matches_constant_acceleration_kinematics():
    m = double_integrator(0.2, n_axes=2)
    x0 = m.state(np.array([1.0, -2.0]), np.array([0.5, 0.0]))
    a = np.array([0.3, -0.1])
    xs = m.rollout(x0, np.tile(a, (10, 1)))
    t = 2.0
    np.testing.assert_allclose(
        xs[-1][m.pos], [1 + 0.5 * t + 0.15 * t**2, -2 - 0.05 * t**2], atol=1e-12
    )
    np.testing.assert_allclose(xs[-1][m.vel], [0.5 + 0.3 * t, -0.1 * t], atol=1e-12)


def test_lag_model_tends_to_double_integrator_for_small_tau():
    fast = double_integrator_with_lag(0.2, 1e-4, n_axes=1)
    ideal = double_integrator(0.2, n_axes=1)
    x = fast.rollout(np.zeros(3), np.ones((20, 1)))[-1]
    y = ideal.rollout(np.zeros(2), np.ones((20, 1)))[-1]
    np.testing.assert_allclose(x[:2], y, atol=1e-3)


def test_lag_model_lags():
    lag = double_integrator_with_lag(0.1, 0.5, n_axes=1)
    x = lag.rollout(np.zeros(3), np.ones((5, 1)))[-1]
    # after 0.5 s = one time constant, achieved acceleration is 1 - e^-1
    assert x[2] == pytest.approx(1 - np.exp(-1.0), rel=1e-9)


@pytest.mark.parametrize(
    "A,B,axes",
    [
        (np.eye(2), np.ones((3, 1)), 1),
        (np.ones((2, 3)), np.ones((2, 1)), 1),
        (np.eye(2), np.ones((2, 1)), 2),
    ],
)
def test_bad_shapes_rejected(A, B, axes):
    with pytest.raises(ModelError):
        LinearModel(A, B, 0.1, axes)


def test_nan_rejected():
    A = np.eye(2)
    A[0, 1] = np.nan
    with pytest.raises(ModelError):
        LinearModel(A, np.ones((2, 1)), 0.1, 1)
