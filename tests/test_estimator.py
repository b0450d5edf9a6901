"""State estimation (companion/estimator.py): the Kalman filter against the true state."""

import numpy as np

from companion.estimator import Estimator, design_filter
from companion.robust import Disturbances, InnerLoop, axis_model, estimation_std


def _fly(inner, pos_std, vel_std, gust_std, steps=1500, seed=0):
    ax = axis_model(0.2, inner)
    f = design_filter(ax, pos_std, vel_std, gust_std)
    est = Estimator(f, 2)
    rng = np.random.default_rng(seed)
    x = np.zeros((ax.dim, 2))
    err_est, err_raw = [], []
    for k in range(steps):
        y = np.concatenate([x[ax.P], x[ax.V]]) + np.concatenate(
            [rng.normal(0, pos_std, 2), rng.normal(0, vel_std, 2)]
        )
        xh = est.update(y).reshape(ax.dim, 2)
        if k > 50:
            err_est.append(xh - x)
            err_raw.append(y.reshape(2, 2) - x[[ax.P, ax.V]])
        u = 0.5 * np.sin(0.05 * k + np.array([0.0, 1.0]))
        est.predict(u)
        x = ax.A @ x + np.outer(ax.B, u) + np.outer(ax.G, rng.normal(0, gust_std, 2))
    return ax, f, np.array(err_est), np.array(err_raw)


def test_filter_beats_the_raw_measurement_and_matches_its_predicted_error():
    inner = InnerLoop(tau_s=0.3)
    ax, f, e, raw = _fly(inner, 0.1, 0.05, 0.05)
    rms_est = np.sqrt(np.mean(e**2, axis=(0, 2)))
    rms_raw = np.sqrt(np.mean(raw**2, axis=(0, 2)))
    assert rms_est[ax.P] < 0.6 * rms_raw[0]
    assert rms_est[ax.V] < 0.8 * rms_raw[1]
    # the covariance analysis predicts the error the filter really makes (within 25 %)
    sd = estimation_std(ax, f.L, Disturbances(0.05, 0.0, 0.1, 0.05))
    np.testing.assert_allclose(rms_est, sd, rtol=0.25)
    # the achieved acceleration, never measured, is estimated too
    assert rms_est[2] < 0.2


def test_exact_measurement_passes_through_and_predicts_the_lag_state():
    inner = InnerLoop(tau_s=0.3)
    ax, f, e, _ = _fly(inner, 0.0, 0.0, 0.0, steps=200)
    assert f.passthrough
    assert np.max(np.abs(e)) < 1e-9


def test_noise_std_must_match_the_filter_or_the_error_grows():
    # a filter that believes in no gust tracks a gusty vehicle badly: its velocity error is
    # larger than the one of the filter that knows the gust level
    inner = InnerLoop()
    ax = axis_model(0.2, inner)
    good = design_filter(ax, 0.1, 0.05, 0.3)
    blind = design_filter(ax, 0.1, 0.05, 0.0)
    rng = np.random.default_rng(4)
    errs = {}
    for name, f in (("good", good), ("blind", blind)):
        est = Estimator(f, 1)
        x = np.zeros((2, 1))
        ev = []
        r = np.random.default_rng(4)
        for _k in range(2000):
            y = np.array([x[0, 0] + r.normal(0, 0.1), x[1, 0] + r.normal(0, 0.05)])
            xh = est.update(y)
            ev.append(xh[1] - x[1, 0])
            est.predict(np.zeros(1))
            x = ax.A @ x + np.outer(ax.G, [r.normal(0, 0.3)])
        errs[name] = float(np.sqrt(np.mean(np.square(ev[100:]))))
    del rng
    assert errs["good"] < 0.9 * errs["blind"]


def test_estimator_state_layout_and_reset():
    ax = axis_model(0.2, InnerLoop(delay_s=0.08, tau_s=0.03))
    est = Estimator(design_filter(ax, 0.1, 0.05, 0.1), 3)
    x = est.update(np.arange(6.0))
    assert x.shape == (ax.dim * 3,)
    np.testing.assert_allclose(x[:6], np.arange(6.0))  # first update takes the measurement
    est.predict(np.ones(3))
    # the command buffer (last state slot, every axis) holds the command just sent
    np.testing.assert_allclose(est.state[-3:], np.ones(3))
    est.reset(np.zeros(6))
    assert np.all(est.state[:6] == 0)
