"""Robust design (companion/robust.py): belief model, tube bounds, robust Xi and its validation."""

import dataclasses

import numpy as np
import pytest

from companion.config import load_scenario
from companion.model import double_integrator_with_lag
from companion.robust import (
    Disturbances,
    InnerLoop,
    axis_model,
    design_tube,
    impulse_bound,
    robust_xi,
    validate_robust_xi,
)
from companion.sets import SetComputationError, design_sets

PAPER = "configs/paper_six_uav.toml"


def _fine_step(inner: InnerLoop, x: np.ndarray, u_hist: list[float], Ts: float, sub: int = 2000):
    """One period of the continuous plant by fine Euler-free exact sub-steps (reference)."""
    dt = Ts / sub
    p, v, a = x
    c, tau, d = inner.drag_per_s, inner.tau_s, inner.delay_s
    for s in range(sub):
        t = s * dt + 0.5 * dt
        # command in force at (k Ts + t - d): index back from the newest command u_hist[-1]
        back = int(np.floor((d - t) / Ts)) + 1 if d > t else 0
        u = u_hist[-1 - back]
        if tau > 0:
            a = a + dt * (u - a) / tau
        else:
            a = u
        v = v + dt * (a - c * v)
        p = p + dt * v
    return np.array([p, v, a])


def test_ideal_axis_model_is_the_double_integrator():
    ax = axis_model(0.2, InnerLoop())
    assert ax.dim == 2
    np.testing.assert_allclose(ax.A, [[1, 0.2], [0, 1]], atol=1e-12)
    np.testing.assert_allclose(ax.B, [0.02, 0.2], atol=1e-12)


def test_lag_axis_model_matches_the_lagged_model():
    ax = axis_model(0.2, InnerLoop(tau_s=0.3))
    ref = double_integrator_with_lag(0.2, 0.3, n_axes=1)
    np.testing.assert_allclose(ax.A, ref.A, atol=1e-12)
    np.testing.assert_allclose(ax.B, ref.B.ravel(), atol=1e-12)


@pytest.mark.parametrize(
    "inner",
    [
        InnerLoop(delay_s=0.08, tau_s=0.03),
        InnerLoop(delay_s=0.15, tau_s=0.2, drag_per_s=1.1),
        InnerLoop(delay_s=0.25),  # longer than a period: two commands in the buffer
    ],
)
def test_delayed_axis_model_matches_the_continuous_plant(inner):
    Ts = 0.2
    ax = axis_model(Ts, inner)
    rng = np.random.default_rng(3)
    cmds = list(rng.uniform(-1, 1, 12))
    xi = np.zeros(ax.dim)
    phys = np.zeros(3)
    hist = [0.0, 0.0, 0.0]
    for u in cmds:
        hist.append(u)
        xi = ax.A @ xi + ax.B * u
        phys = _fine_step(inner, phys, hist, Ts)
        np.testing.assert_allclose(xi[:2], phys[:2], atol=2e-3)


def test_impulse_bound_is_attained_and_never_exceeded():
    A = np.array([[0.9, 0.2], [-0.1, 0.7]])
    W = np.array([[0.0], [1.0]])
    C = np.array([[1.0, 0.0]])
    b = impulse_bound(A, W, np.array([0.5]), C)[0]
    # the worst case at step K: w_{K-1-j} = sign(C A^j W)
    K = 200
    signs = [np.sign((C @ np.linalg.matrix_power(A, j) @ W).item()) for j in range(K)]
    e = np.zeros(2)
    for k in range(K):
        e = A @ e + W[:, 0] * 0.5 * signs[K - 1 - k]
    assert abs(e[0]) == pytest.approx(b, rel=1e-6)
    rng = np.random.default_rng(0)
    for _ in range(20):
        e = np.zeros(2)
        for _k in range(300):
            e = A @ e + W[:, 0] * rng.uniform(-0.5, 0.5)
            assert abs(e[0]) <= b + 1e-12


def test_tube_is_zero_for_the_ideal_plant_and_covers_a_lagged_one():
    ax = axis_model(0.2, InnerLoop())
    t = design_tube(ax, Disturbances(), v_max_m_s=1.5, a_nominal_m_s2=0.61)
    assert t.zero and t.e_pos_m == 0.0 and t.du_m_s2 == 0.0
    inner = InnerLoop(tau_s=0.1)
    ax = axis_model(0.2, inner)
    dist = Disturbances(model_error_m_s2=0.05)
    t = design_tube(ax, dist, v_max_m_s=1.5, a_nominal_m_s2=0.61, nominal_is_belief=False)
    assert not t.zero and t.e_pos_m > 0
    # fly the ancillary law on the lagged plant along a random nominal plan
    rng = np.random.default_rng(1)
    An = np.array([[1, 0.2], [0, 1]])
    Bn = np.array([0.02, 0.2])
    z = np.zeros(2)
    xi = np.zeros(3)
    zeta = np.zeros(3)
    worst_p = worst_v = 0.0
    for _k in range(600):
        v = rng.uniform(-0.61, 0.61)
        if abs(z[1] + 0.2 * v) > 1.5:
            v = -np.sign(z[1]) * 0.61
        u = v + t.K @ (xi - zeta)
        w = rng.uniform(-1, 1) * dist.model_error_m_s2
        xi = ax.A @ xi + ax.B * u + ax.G * w
        zeta_next = ax.A @ zeta + ax.B * v
        z = An @ z + Bn * v
        zeta = np.concatenate([z, zeta_next[2:]])
        worst_p = max(worst_p, abs(xi[0] - z[0]))
        worst_v = max(worst_v, abs(xi[1] - z[1]))
    assert worst_p <= t.e_pos_m + 1e-9
    assert worst_v <= t.e_vel_m_s + 1e-9


def _paper_limits():
    s = load_scenario(PAPER)
    d = design_sets(s)
    K = d.controller.K
    n = s.model.dimensions
    L = s.limits
    kw = dict(v_er=L.v_emergency_m_s, a_er=L.a_emergency_m_s2, r_er=L.emergency_box_m)
    return d, np.array([K[0, 0], K[0, n]]), kw, L


def test_robust_xi_without_disturbance_is_the_paper_xi_v():
    d, Kpv, kw, _ = _paper_limits()
    ax = axis_model(0.2, InnerLoop())
    rx = robust_xi(ax, Kpv, dist=Disturbances(), filter_gain=None, extra_bounds=np.zeros(0), **kw)
    assert rx.v_max_true_m_s == pytest.approx(float(d.xi_v.box_bound_m_s[0]), rel=1e-6)


def test_robust_xi_validation_passes_the_set_and_catches_one_too_large():
    _, Kpv, kw, L = _paper_limits()
    ax = axis_model(0.2, InnerLoop(delay_s=0.08, tau_s=0.03))
    dist = Disturbances(model_error_m_s2=0.1)
    ext = np.full(2, L.a_nominal_m_s2)
    rx = robust_xi(ax, Kpv, dist=dist, filter_gain=None, extra_bounds=ext, **kw)
    ideal = robust_xi(ax, Kpv, dist=Disturbances(), filter_gain=None, extra_bounds=ext, **kw)
    assert 0 < rx.v_max_true_m_s < ideal.v_max_true_m_s
    val = validate_robust_xi(rx, ax, dist=dist, filter_gain=None, n_samples=1000, **kw)
    assert val.states >= 1000 and val.stochastic
    assert val.ok  # each constraint at each step within the 3-sigma tail
    too_big = dataclasses.replace(rx, G=rx.G * 0.9)
    bad = validate_robust_xi(too_big, ax, dist=dist, filter_gain=None, n_samples=1000, **kw)
    assert bad.violations > 0
    # the nominal (disturbance-free) set is too large for the disturbed loop
    bad2 = validate_robust_xi(ideal, ax, dist=dist, filter_gain=None, n_samples=1000, **kw)
    assert bad2.violations > 0


def test_robust_xi_with_noise_and_gust_holds_in_closed_loop_with_the_filter():
    from companion.estimator import design_filter

    _, Kpv, kw, L = _paper_limits()
    ax = axis_model(0.2, InnerLoop(tau_s=0.1))
    dist = Disturbances(
        gust_std_m_s2=0.05, gust_tau_s=2.0, position_std_m=0.05, velocity_std_m_s=0.02
    )
    f = design_filter(ax, 0.05, 0.02, 0.05)
    rx = robust_xi(ax, Kpv, dist=dist, filter_gain=f.L, extra_bounds=np.full(1, 0.8), **kw)
    val = validate_robust_xi(rx, ax, dist=dist, filter_gain=f.L, n_samples=1000, **kw)
    # Gaussian terms at 3 sigma: excursions are possible but rare
    assert val.ok


def test_robust_xi_refuses_a_disturbance_larger_than_the_limits():
    _, Kpv, kw, _ = _paper_limits()
    ax = axis_model(0.2, InnerLoop())
    with pytest.raises(SetComputationError, match="disturbance"):
        robust_xi(
            ax,
            Kpv,
            dist=Disturbances(model_error_m_s2=0.6),
            filter_gain=None,
            extra_bounds=np.zeros(0),
            **kw,
        )


def test_tube_with_the_belief_as_nominal_covers_model_error_and_gust_samples():
    inner = InnerLoop(delay_s=0.08, tau_s=0.2)
    ax = axis_model(0.2, inner)
    dist = Disturbances(model_error_m_s2=0.03, gust_std_m_s2=0.05, gust_tau_s=1.0)
    t = design_tube(ax, dist, v_max_m_s=1.5, a_nominal_m_s2=0.61, kappa=4.0)
    # nominal = the belief model itself: only the disturbances open the tube
    t0 = design_tube(ax, Disturbances(), v_max_m_s=1.5, a_nominal_m_s2=0.61)
    assert t0.zero
    rng = np.random.default_rng(7)
    phi = dist.gust_pole(0.2)
    worst = 0.0
    for _run in range(20):
        xi = np.zeros(ax.dim)
        zeta = np.zeros(ax.dim)
        g = rng.normal() * dist.gust_std_m_s2
        for _k in range(300):
            v = rng.uniform(-0.61, 0.61)
            u = v + t.K @ (xi - zeta)
            w = rng.uniform(-1, 1) * dist.model_error_m_s2
            g = phi * g + rng.normal() * dist.gust_std_m_s2 * np.sqrt(1 - phi**2)
            xi = ax.A @ xi + ax.B * u + ax.G * (w + g)
            zeta = ax.A @ zeta + ax.B * v
            worst = max(worst, abs(xi[0] - zeta[0]))
    assert 0 < worst <= t.e_pos_m


def test_belief_model_matches_the_plant_step_response_of_the_identified_stacks():
    """The augmented model P_i(t) plans with (the identified belief of each stack) against the
    plant truth that sim and SITL fly, on the shared step test (1 m/s^2 4 s, -1 4 s, 0 4 s),
    started from hover and re-anchored at the plant's state every period as in flight."""
    from companion.config import IDENTIFIED_BELIEFS
    from companion.plant import PRESETS, Plant
    from companion.setpoints import drag_feedforward

    Ts, sub = 0.2, 20
    cmds = [0.6] * 20 + [-0.6] * 20 + [0.0] * 20
    for name, ident in IDENTIFIED_BELIEFS.items():
        params = PRESETS[name]
        inner = InnerLoop(ident["delay_s"], ident["tau_s"], ident["drag_per_s"])
        errs = {}
        for label, ax in (("belief", axis_model(Ts, inner)), ("di", axis_model(Ts, InnerLoop()))):
            plant = Plant(params, np.zeros((1, 2)), np.zeros((1, 2)), Ts / sub)
            xi = np.zeros(ax.dim)
            worst = 0.0
            for u in cmds:
                xi[0], xi[1] = plant.p[0, 0], plant.v[0, 0]
                v0 = xi[1]
                xi = ax.A @ xi + ax.B * u
                # sent as the companion sends it (companion/setpoints.py): velocity + feed-forward
                # presets get the mid-period velocity and the belief's drag law on top
                v_mid = np.array([[0.5 * (v0 + xi[1]), 0.0]])
                sent = np.array([[u, 0.0]]) + drag_feedforward(
                    v_mid, ident.get("drag_ff_per_s", 0.0), ident.get("drag_ff_quad_per_m", 0.0)
                )
                vel = v_mid if params.setpoint_mode == "velocity_ff" else None
                for _ in range(sub):
                    plant.step(sent, vel)
                # one-period prediction error, as an acceleration
                worst = max(worst, abs(plant.v[0, 0] - xi[1]) / Ts)
            errs[label] = worst
        # the belief's worst one-period error on the steps is a few of its model error's
        # standard deviations; ignoring the inner loop is far worse
        assert errs["belief"] <= 5.0 * ident["model_error_m_s2"], (name, errs)
        assert errs["di"] > 3.0 * errs["belief"], (name, errs)
