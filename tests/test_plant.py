"""companion.plant: the plant truth shared by sim and SITL (analytic checks, no fitting)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.model import double_integrator, double_integrator_with_lag
from companion.plant import PRESETS, Plant, PlantParams, preset


def _commands(rng, steps, nv, n):
    return rng.uniform(-2, 2, (steps, nv, n))


def test_ideal_plant_is_exactly_the_double_integrator():
    rng = np.random.default_rng(3)
    nv, n, dt = 4, 2, 0.02
    p0, v0 = rng.normal(size=(nv, n)), rng.normal(size=(nv, n))
    plant = Plant(PRESETS["ideal"], p0, v0, dt)
    m = double_integrator(dt, n)
    x = np.hstack([p0, v0])
    for u in _commands(rng, 300, nv, n):
        plant.step(u)
        x = x @ m.A.T + u @ m.B.T
        assert np.array_equal(plant.state(), x)


def test_lag_only_plant_is_exactly_the_lagged_model():
    rng = np.random.default_rng(4)
    nv, n, dt = 3, 3, 0.01
    plant = Plant(PlantParams(tau_s=0.3), np.zeros((nv, n)), np.zeros((nv, n)), dt)
    m = double_integrator_with_lag(dt, 0.3, n)
    x = np.zeros((nv, 3 * n))
    for u in _commands(rng, 200, nv, n):
        plant.step(u)
        x = x @ m.A.T + u @ m.B.T
        assert np.array_equal(np.hstack([plant.p, plant.v, plant.a]), x)


@pytest.mark.parametrize("delay", [0.1, 0.15, 0.237])
def test_dead_time_shifts_a_step_exactly_also_between_steps(delay):
    dt, a = 0.05, 1.5
    plant = Plant(PlantParams(delay_s=delay), np.zeros((1, 1)), np.zeros((1, 1)), dt)
    for k in range(1, 41):
        plant.step(np.array([[a]]))
        t = k * dt
        te = max(t - delay, 0.0)
        assert plant.v[0, 0] == pytest.approx(a * te, abs=1e-12)
        assert plant.p[0, 0] == pytest.approx(0.5 * a * te**2, abs=1e-12)


def test_drag_gives_the_first_order_velocity_and_terminal_speed():
    dt, a, k = 0.01, 1.0, 1.1
    plant = Plant(PlantParams(drag_per_s=k), np.zeros((1, 2)), np.zeros((1, 2)), dt)
    for step in range(1, 1001):
        plant.step(np.array([[a, 0.0]]))
        t = step * dt
        assert plant.v[0, 0] == pytest.approx(a / k * (1 - math.exp(-k * t)), abs=1e-12)
    assert plant.v[0, 0] == pytest.approx(a / k, rel=1e-4)


def test_jerk_limit_ramps_the_direct_command():
    dt = 0.01
    plant = Plant(PlantParams(jerk_limit_m_s3=5.0), np.zeros((1, 2)), np.zeros((1, 2)), dt)
    for k in range(1, 31):
        plant.step(np.array([[1.0, 0.0]]))
        assert plant.a[0, 0] == pytest.approx(min(5.0 * k * dt, 1.0), abs=1e-12)


def test_lean_cap_limits_the_horizontal_norm_only():
    p = PlantParams(accel_limit_m_s2=2.0)
    plant = Plant(p, np.zeros((1, 3)), np.zeros((1, 3)), 0.01)
    plant.step(np.array([[3.0, 4.0, 3.0]]))
    assert np.linalg.norm(plant.a[0, :2]) == pytest.approx(2.0)
    assert plant.a[0, 0] / plant.a[0, 1] == pytest.approx(0.75)
    assert plant.a[0, 2] == pytest.approx(3.0)


def _fly(plant, accel, velocity, seconds):
    out = []
    for _ in range(int(round(seconds / plant.dt_s))):
        plant.step(accel, velocity)
        out.append(plant.v[0, 0])
    return np.array(out)


def test_reference_structure_holds_speed_at_zero_acceleration_and_brakes_on_velocity_zero():
    p = preset("arducopter-4.5")
    plant = Plant(p, np.zeros((1, 2)), np.zeros((1, 2)), 0.01)
    _fly(plant, np.array([[1.0, 0.0]]), None, 4.0)
    v_after = plant.v[0, 0]
    assert 3.4 < v_after < 4.0  # jerk ramp and dead time cost a little of the ideal 4 m/s
    hold = _fly(plant, np.zeros((1, 2)), None, 6.0)
    # afx = 0: the speed is kept (the real STOP_afx0 drifted 4.12 -> 4.02 m/s over 8 s)
    # (after the jerk ramp's 0.2 m/s, as measured 4.0 -> 4.5 s)
    settled = hold[100:]
    assert np.ptp(settled) < 0.1 and settled.min() > v_after
    brake = _fly(plant, np.zeros((1, 2)), np.zeros((1, 2)), 8.0)
    assert abs(brake[-1]) < 0.05  # a small overshoot decays (real STOP_vel0: -0.15 m/s)
    decel = -np.diff(brake) / plant.dt_s
    assert decel.max() < p.accel_limit_m_s2
    assert np.all(np.abs(brake[-100:]) < 0.1)  # stopped (timing: tests/test_stack_fidelity.py)


def test_direct_velocity_loop_holds_speed_against_drag():
    p = PlantParams(drag_per_s=1.0, kv_vel_per_s=2.0, ki_vel_per_s2=1.0, delay_s=0.1)
    plant = Plant(p, np.zeros((1, 2)), np.zeros((1, 2)), 0.01)
    v = _fly(plant, np.zeros((1, 2)), np.array([[2.0, 0.0]]), 20.0)
    assert v[-1] == pytest.approx(2.0, abs=0.01)  # the I term wins against drag
    acc = _fly(plant, np.array([[0.61, 0.0]]), None, 20.0)  # acceleration only: drag wins
    assert acc[-1] == pytest.approx(0.61 / p.drag_per_s, abs=0.01)


def test_noise_is_seeded_and_within_its_stated_bound():
    p = PlantParams(position_noise_m=0.1, velocity_noise_m_s=0.05, bound_sigma=2.0)
    plant = Plant(p, np.zeros((50, 3)), np.zeros((50, 3)), 0.01)
    b = p.bounds()
    rng = np.random.default_rng(1)
    dp, dv = [], []
    for _ in range(200):
        pm, vm = plant.measure(rng)
        dp.append(pm)
        dv.append(vm)
    dp, dv = np.abs(np.array(dp)), np.abs(np.array(dv))
    assert dp.max() == pytest.approx(b["position_noise_m"])  # 2-sigma draws do occur: clipped
    assert dv.max() == pytest.approx(b["velocity_noise_m_s"])
    assert 0.08 < np.sqrt(np.mean(dp**2)) < 0.1
    again = Plant(p, np.zeros((50, 3)), np.zeros((50, 3)), 0.01).measure(np.random.default_rng(1))
    assert np.array_equal(again[0], np.array(dp[0]) * np.sign(again[0]))


def test_measure_of_one_row_draws_like_the_old_sim():
    p = PlantParams(position_noise_m=0.1, velocity_noise_m_s=0.05)
    plant = Plant(p, np.ones((3, 2)), np.zeros((3, 2)), 0.01)
    pm, vm = plant.measure(np.random.default_rng(7), 1)
    r = np.random.default_rng(7)
    old_p = 1.0 + r.normal(0, 0.1, 2)
    old_v = r.normal(0, 0.05, 2)
    assert pm.shape == (2,)
    assert np.array_equal(pm, old_p) and np.array_equal(vm, old_v)


@pytest.mark.parametrize("tau", [0.0, 2.0])
def test_wind_stays_within_its_bound(tau):
    p = PlantParams(wind_gust_m_s2=0.2, wind_tau_s=tau)
    plant = Plant(p, np.zeros((20, 2)), np.zeros((20, 2)), 0.01)
    rng = np.random.default_rng(5)
    w = []
    for _ in range(3000):
        plant.update_wind(rng, 0.1)
        w.append(plant.wind.copy())
    w = np.abs(np.array(w))
    assert w.max() <= p.bounds()["wind_gust_m_s2"] + 1e-12
    assert 0.15 < np.sqrt(np.mean(w**2)) < 0.22


def test_altitude_hold_error_within_its_range_and_seeded():
    p = preset("px4-sih-accel")
    a = Plant(p, np.zeros((40, 3)), np.zeros((40, 3)), 0.01, seed=2).alt_bias_m
    b = Plant(p, np.zeros((40, 3)), np.zeros((40, 3)), 0.01, seed=2).alt_bias_m
    assert np.array_equal(a, b)
    lo, hi = p.alt_hold_error_m
    assert np.all((np.abs(a) >= lo) & (np.abs(a) <= hi))
    assert (a > 0).any() and (a < 0).any()
    assert p.bounds()["alt_hold_error_m"] == hi


@pytest.mark.parametrize(
    "field, value",
    [("tau_s", -0.1), ("delay_s", math.nan), ("accel_limit_m_s2", 0.0), ("structure", "x")],
)
def test_bad_params_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        PlantParams(**{field: value})


def test_unknown_preset_lists_the_known_ones():
    with pytest.raises(ValueError, match="arducopter-4.5"):
        preset("nope")


def test_every_preset_has_the_four_stacks():
    assert {"ideal", "arducopter-4.5", "px4-sih-accel", "px4-sih-velff"} <= set(PRESETS)
    assert PRESETS["ideal"].is_ideal
    assert not any(PRESETS[k].is_ideal for k in PRESETS if k != "ideal")


def test_quadratic_drag_gives_the_tanh_velocity_of_a_constant_push():
    dt, a, c = 0.001, 1.0, 0.57
    plant = Plant(PlantParams(drag_quad_per_m=c), np.zeros((1, 2)), np.zeros((1, 2)), dt)
    vt = math.sqrt(a / c)
    for step in range(1, 4001):
        plant.step(np.array([[a, 0.0]]))
        if step % 500 == 0:
            t = step * dt
            assert plant.v[0, 0] == pytest.approx(vt * math.tanh(a * t / vt), abs=2e-3)


def test_setpoint_mode_is_validated_and_velff_is_the_same_airframe():
    with pytest.raises(ValueError, match="setpoint_mode"):
        PlantParams(setpoint_mode="position")
    a, b = PRESETS["px4-sih-accel"], PRESETS["px4-sih-velff"]
    assert b.setpoint_mode == "velocity_ff" and a.setpoint_mode == "accel"
    assert a.with_(preset=b.preset, setpoint_mode=b.setpoint_mode) == b


def test_a_guided_timeout_brakes_within_the_same_sub_mode():
    # velocity zero without re-initialisation keeps the reference (a smooth brake from the
    # reference's speed); a new velocity sub-mode restarts it at the measured state
    p = preset("arducopter-4.5")
    a = Plant(p, np.zeros((2, 2)), np.zeros((2, 2)), 0.01)
    for _ in range(300):
        a.step(np.array([[1.0, 0.0], [1.0, 0.0]]))
    assert np.array_equal(a.v_r[0], a.v_r[1])
    a.step(np.zeros((2, 2)), np.zeros((2, 2)), reinit=np.array([False, True]))
    assert a.v_r[0, 0] > a.v_r[1, 0] + 1e-3 or not np.allclose(a.integ[0], a.integ[1])
    assert np.allclose(a.v_r[1], a.v[1] + a.a_r[1] * 0.01, atol=0.05)


def test_plant_steps_like_the_old_sim_with_lag_and_gust():
    # companion.team's former step_plant (kept for companion.centralized) with the same draws
    import dataclasses

    from companion.team import plant_model, step_plant
    from tests.scenarios import build

    s = build([[0.0, 0.0], [10.0, 0.0]], [[0.0, 0.0], [10.0, 0.0]], duration_s=1.0)
    s = dataclasses.replace(s, model=dataclasses.replace(s.model, inner_loop_tau_s=0.3))
    sub, ts, gust = 10, s.model.period_s, 0.2
    old = plant_model(s, sub)
    x = np.zeros((2, old.n_states))
    x[1, 0] = 10.0
    plant = Plant(
        PlantParams(tau_s=0.3, wind_gust_m_s2=gust, bound_sigma=50.0),
        x[:, :2].copy(),
        x[:, 2:4].copy(),
        ts / sub,
    )
    ra, rb = np.random.default_rng(9), np.random.default_rng(9)
    for u in np.random.default_rng(1).uniform(-1, 1, (30, 2, 2)):
        x, _ = step_plant(old, x, u, 10.0, gust, ra, sub)
        plant.update_wind(rb, ts)
        for _ in range(sub):
            plant.step(u)
    np.testing.assert_allclose(np.hstack([plant.p, plant.v, plant.a]), x, rtol=0, atol=1e-12)


def test_run_team_flies_the_plant_it_is_given_and_maps_the_legacy_keys():
    import dataclasses

    from companion.config import parse_scenario
    from companion.team import plant_params_from_scenario, run_team
    from tests.scenarios import build

    s = build(
        [[0.0, 0.0], [10.0, 0.0]],
        [[10.0, 2.0], [0.0, -2.0]],
        duration_s=3.0,
        rhc={"time_limit_s": 30.0},  # a limit that never binds: the solver is deterministic
    )
    # the older [model] inner_loop_tau_s key fills the plant's lag (companion/config.py)
    raw = {**s.raw, "model": {**s.raw["model"], "inner_loop_tau_s": 0.3}}
    lagged = parse_scenario(raw, "<lagged>")
    assert lagged.plant.tau_s == 0.3 and lagged.belief.tau_s == 0.3
    # fly it with the paper's controller (it believes in the ideal plant), as run_team(s) does
    lagged = dataclasses.replace(lagged, belief=s.belief)
    pp = plant_params_from_scenario(lagged)
    assert pp.tau_s == 0.3 and pp.wind_tau_s == 0.0 and pp.preset == "legacy-lag"
    a = run_team(lagged)
    b = run_team(s, plant=PlantParams(tau_s=0.3))
    np.testing.assert_array_equal(a.fine_pos_m, b.fine_pos_m)
    c = run_team(s)
    assert not np.array_equal(a.fine_pos_m, c.fine_pos_m)  # the lag is flown
    ideal = run_team(s, plant=PRESETS["ideal"])
    np.testing.assert_array_equal(ideal.fine_pos_m, c.fine_pos_m)


def _gm2_rho(t: float, tau: float) -> float:
    """Autocorrelation of a critically damped second-order Gauss-Markov process."""
    return (1 + t / tau) * math.exp(-t / tau)


def test_nav_velocity_error_is_smooth_per_axis_and_the_position_follows_the_truth():
    """The stack's estimate error (PX4 EKF2 on SIH): a critically damped velocity error, north
    and east stds of their own, whose changes move the state's velocity while the state's
    position moves with the true velocity. Open loop (acceleration 0, no velocity loop) the
    truth stands still: the reported velocity is the error itself, with the stated std,
    autocorrelation, per-period change and bound, and the reported position stays put."""
    north, east, tau, ts = 0.13, 0.22, 1.5, 0.2
    p = PlantParams(
        nav_velocity_error_m_s=north, nav_velocity_error_east_m_s=east, nav_velocity_error_tau_s=tau
    )
    nv = 400
    plant = Plant(p, np.zeros((nv, 3)), np.zeros((nv, 3)), ts)
    rng = np.random.default_rng(1)
    vs, ps = [], []
    for _ in range(300):
        plant.nav_error(rng, ts)
        plant.step(np.zeros((nv, 3)))
        vs.append(plant.v.copy())
        ps.append(plant.p.copy())
    v, pos = np.array(vs), np.array(ps)  # (steps, nv, 3)
    np.testing.assert_array_equal(v[..., 2], 0.0)  # horizontal only
    late = v[75:]  # after 15 s: ten time constants, stationary
    for axis, std in ((0, north), (1, east)):
        e = late[..., axis]
        assert e.std() == pytest.approx(std, rel=0.1)
        for lag in (1.0, 2.0, 3.0):
            k = int(round(lag / ts))
            ac = float((e[:-k] * e[k:]).mean() / (e * e).mean())
            assert ac == pytest.approx(_gm2_rho(lag, tau), abs=0.06)
        change = math.sqrt(2 * (1 - _gm2_rho(ts, tau)))  # smooth: 0.13 std per 0.2 s
        assert np.diff(e, axis=0).std() == pytest.approx(std * change, rel=0.1)
        assert np.abs(v[..., axis]).max() <= p.bound_sigma * std + 1e-12
    # the step integrates the reported velocity, the estimate takes the error back out: what
    # is left telescopes to half a step of the last error
    assert np.abs(pos[..., :2]).max() <= 0.5 * ts * p.bound_sigma * east + 1e-12
    # rows not given keep their error and their state; no error, no draw (runs stay seeded)
    q = Plant(p, np.zeros((2, 3)), np.zeros((2, 3)), ts)
    for _ in range(5):
        q.nav_error(np.random.default_rng(2), ts, rows=np.array([True, False]))
    assert np.any(q.v[0] != 0) and np.any(q.p[0] != 0)
    assert np.all(q.v[1] == 0) and np.all(q.p[1] == 0)
    r = np.random.default_rng(3)
    Plant(PlantParams(), np.zeros((2, 3)), np.zeros((2, 3)), ts).nav_error(r, ts)
    assert r.random() == np.random.default_rng(3).random()


def test_nav_error_shared_between_vehicles_as_stated():
    """SIH seeds its sensor noise with a fixed value, so instances booted together fly nearly
    the same estimate error: ``nav_error_shared`` is the fraction of the variance common to
    every vehicle, so two vehicles' errors correlate by that fraction (and not at all
    without it)."""
    ts = 0.2
    for shared in (0.0, 0.6):
        p = PlantParams(
            nav_velocity_error_m_s=0.1,
            nav_velocity_error_east_m_s=0.1,
            nav_velocity_error_tau_s=1.5,
            nav_position_error_m=0.1,
            nav_position_error_tau_s=2.0,
            nav_error_shared=shared,
        )
        plant = Plant(p, np.zeros((2, 2)), np.zeros((2, 2)), ts)
        rng = np.random.default_rng(7)
        ev, ep = [], []
        for _ in range(20000):
            plant.nav_error(rng, ts)
            ev.append(plant.nav_v_err.copy())
            ep.append(plant.nav_p_err[..., 0].copy())
        for e in (np.array(ev), np.array(ep)):  # (steps, 2 vehicles, 2 axes)
            for axis in (0, 1):
                c = np.corrcoef(e[:, 0, axis], e[:, 1, axis])[0, 1]
                assert c == pytest.approx(shared, abs=0.1)
    with pytest.raises(ValueError, match="nav_error_shared"):
        PlantParams(nav_error_shared=1.5)


def test_a_velocity_loop_pulls_the_estimate_back():
    """With velocity setpoints the stack regulates its estimate: the error's changes are undone
    at the loop's rate, so the state's velocity error stays far below the open-loop one (this
    is what PX4's velocity + feed-forward mode does with EKF2's corrections)."""
    p = PRESETS["px4-sih-velff"]
    assert p.nav_velocity_error_m_s > 0
    p = p.with_(nav_velocity_error_east_m_s=p.nav_velocity_error_m_s)  # one std for the ratio
    nv, ts = 200, 0.02
    plant = Plant(p, np.zeros((nv, 2)), np.zeros((nv, 2)), ts)
    rng = np.random.default_rng(4)
    err = []
    for k in range(3000):
        plant.nav_error(rng, ts)
        plant.step(np.zeros((nv, 2)), np.zeros((nv, 2)))
        if k >= 1000:
            err.append(plant.v.copy())
    # a P loop of gain kv high-passes the error, s / (s + kv); on the critically damped
    # spectrum 4 std^2 w0^3 / (w^2 + w0^2)^2, w0 = 1 / tau, that leaves std / (1 + kv tau)
    # (0.27 of the open loop's); the stack's dead time and I term make it somewhat larger
    ratio = float(np.std(err)) / p.nav_velocity_error_m_s
    first_order = 1.0 / (1.0 + p.kv_vel_per_s * p.nav_velocity_error_tau_s)
    assert 0.8 * first_order < ratio < 0.5


def test_nav_position_error_is_smooth_with_its_stated_correlation():
    """The estimate's position error: a critically damped second-order Gauss-Markov process,
    autocorrelation (1 + t / tau) exp(-t / tau), the same statistics at any step length."""
    std, tau = 0.17, 2.0
    p = PlantParams(nav_position_error_m=std, nav_position_error_tau_s=tau)
    for dt in (0.01, 0.2):
        nv = 300
        plant = Plant(p, np.zeros((nv, 3)), np.zeros((nv, 3)), dt)
        rng = np.random.default_rng(5)
        pos = []
        for _ in range(int(60 / dt)):
            plant.nav_error(rng, dt)
            pos.append(plant.p[:, :2].copy())
        e = np.array(pos)[int(10 / dt) :]
        np.testing.assert_array_equal(plant.v, 0.0)  # the position only
        assert e.std() == pytest.approx(std, rel=0.15)
        for lag in (1.0, 2.0, 5.0):
            k = int(round(lag / dt))
            ac = float((e[:-k] * e[k:]).mean() / (e * e).mean())
            assert ac == pytest.approx((1 + lag / tau) * math.exp(-lag / tau), abs=0.08)
        s = int(round(0.2 / dt))  # smooth: it moves little per 0.2 s (white noise would move
        assert np.diff(e[::s], axis=0).std() < 0.2 * std  # sqrt(2) std)
