"""Emergency LQR (4)(5): gain against an independent Riccati iteration, named errors, the loop."""

from __future__ import annotations

import numpy as np
import pytest

from companion.config import DEFAULT_CONFIG, EmergencyWeights, load_scenario
from companion.emergency import (
    EXTRA_STATE_WEIGHT,
    EmergencyController,
    NotStabilizableError,
    design_emergency,
    lqr_gain,
    uncontrollable_modes,
)
from companion.model import LinearModel, double_integrator, double_integrator_with_lag


def _riccati_iteration(A, B, Q, R, tol=1e-13, max_iter=200000):
    """Iterate P+ = Q + A'P A - A'P B (R + B'P B)^-1 B'P A to its fixed point; return K."""
    P = Q.copy()
    for _ in range(max_iter):
        S = R + B.T @ P @ B
        Kk = np.linalg.solve(S, B.T @ P @ A)
        P_new = Q + A.T @ P @ A - A.T @ P @ B @ Kk
        if np.max(np.abs(P_new - P)) < tol * max(1.0, np.max(np.abs(P))):
            P = P_new
            break
        P = P_new
    else:  # pragma: no cover
        raise AssertionError("Riccati iteration did not converge")
    return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)


@pytest.mark.parametrize(
    "weights",
    [
        EmergencyWeights(1.0, 1.0, 1.0),
        EmergencyWeights(1.0, 0.00101, 25.1),
        EmergencyWeights(2.0, 0.0, 0.3),
    ],
)
@pytest.mark.parametrize("n_axes", [1, 2, 3])
def test_gain_matches_riccati_iteration(weights, n_axes):
    m = double_integrator(0.2, n_axes)
    K = lqr_gain(m, weights)
    assert K.shape == (n_axes, 2 * n_axes)
    Q = np.diag([weights.q_pos] * n_axes + [weights.q_vel] * n_axes)
    R = weights.r * np.eye(n_axes)
    np.testing.assert_allclose(K, _riccati_iteration(m.A, m.B, Q, R), rtol=1e-7, atol=1e-10)


def test_gain_of_lag_model_matches_riccati_iteration():
    m = double_integrator_with_lag(0.2, 0.3, n_axes=2)
    w = EmergencyWeights(1.0, 0.5, 4.0)
    K = lqr_gain(m, w)
    Q = np.diag([1.0, 1.0, 0.5, 0.5, EXTRA_STATE_WEIGHT, EXTRA_STATE_WEIGHT])
    np.testing.assert_allclose(K, _riccati_iteration(m.A, m.B, Q, 4.0 * np.eye(2)), rtol=1e-6)


def test_gain_is_optimal_against_perturbations():
    """The LQR gain's infinite-horizon cost from x0 is below that of nearby stabilizing gains."""
    m = double_integrator(0.2, 1)
    w = EmergencyWeights(1.0, 0.1, 5.0)
    K = lqr_gain(m, w)

    def cost(G):
        x, J = np.array([1.0, -0.5]), 0.0
        for _ in range(4000):
            u = -G @ x
            J += w.q_pos * x[0] ** 2 + w.q_vel * x[1] ** 2 + w.r * float(u @ u)
            x = m.A @ x + m.B @ u
        return J

    J0 = cost(K)
    rng = np.random.default_rng(3)
    for _ in range(20):
        assert cost(K + 0.02 * rng.standard_normal(K.shape)) >= J0 - 1e-9


def test_not_stabilizable_is_a_named_error_before_riccati():
    # second state: unstable (1.1) and not reachable by the input
    m = LinearModel(np.diag([1.0, 1.1]), np.array([[1.0], [0.0]]), 0.2, n_axes=1, name="bad")
    assert uncontrollable_modes(m.A, m.B) == [pytest.approx(1.1)]
    with pytest.raises(NotStabilizableError, match="not stabilizable") as info:
        lqr_gain(m, EmergencyWeights(1.0, 1.0, 1.0))
    assert isinstance(info.value, ValueError)
    assert "1.1" in str(info.value)


def test_marginal_unreachable_mode_is_not_stabilizable():
    # double integrator with no input on velocity: the integrator chain at lambda = 1 is lost
    A = np.array([[1.0, 0.2], [0.0, 1.0]])
    B = np.array([[1.0], [0.0]])
    with pytest.raises(NotStabilizableError):
        lqr_gain(LinearModel(A, B, 0.2, 1), EmergencyWeights(1.0, 1.0, 1.0))


def test_stable_unreachable_mode_is_accepted():
    m = LinearModel(np.array([[1.0, 0.0], [0.0, 0.5]]), np.array([[1.0], [0.0]]), 0.2, 1)
    assert uncontrollable_modes(m.A, m.B) == []
    K = lqr_gain(m, EmergencyWeights(1.0, 1.0, 1.0))
    assert np.max(np.abs(np.linalg.eigvals(m.A - m.B @ K))) < 1


def test_controller_law_reference_and_simulation():
    scenario = load_scenario(DEFAULT_CONFIG)
    ctrl = design_emergency(scenario)
    m = ctrl.model
    assert m.n_axes == scenario.model.dimensions == 2
    x = m.state(np.array([10.0, -4.0]), np.array([1.2, -0.7]))
    r_e = ctrl.reference(x)
    assert r_e.shape == (4,)
    np.testing.assert_array_equal(r_e[m.pos], [10.0, -4.0])
    np.testing.assert_array_equal(r_e[m.vel], [0.0, 0.0])
    np.testing.assert_allclose(ctrl.u(x, r_e), -ctrl.K @ (x - r_e))
    # simulate() against a step-by-step rollout through the model with u = g(x, r_e)
    steps = 400
    traj = ctrl.simulate(x, r_e, steps)
    assert traj.shape == (steps + 1, 4)
    xs = [x]
    for _ in range(steps):
        xs.append(m.step(xs[-1], ctrl.u(xs[-1], r_e)))
    np.testing.assert_allclose(traj, np.array(xs), atol=1e-12)
    # the stop ends at r_e: back at the start position, at rest
    np.testing.assert_allclose(traj[-1], r_e, atol=1e-6)
    np.testing.assert_allclose(ctrl.closed_loop_A, m.A - m.B @ ctrl.K)
    assert ctrl.spectral_radius < 1


def test_controller_rejects_wrong_gain_shape():
    m = double_integrator(0.2, 2)
    with pytest.raises(ValueError, match="shape"):
        EmergencyController(m, np.zeros((2, 3)))
