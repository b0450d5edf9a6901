"""SITL vehicle physics (sitl/vehicle.py) against model (1) with the inner-loop lag."""

import numpy as np
import pytest

from companion.model import double_integrator_with_lag
from sitl.vehicle import Fleet, PhysicsParams


def _airborne_fleet(n=1, **kw):
    params = PhysicsParams(**kw)
    p0 = np.tile([0.0, 0.0, -10.0], (n, 1))
    return Fleet(n, params, p0, np.zeros((n, 3)))


def test_acceleration_setpoints_follow_the_lagged_model_rollout():
    dt, tau = 0.01, 0.15
    fleet = _airborne_fleet(dt_s=dt, tau_s=tau)
    rng = np.random.default_rng(3)
    # piecewise-constant commands, each held for 0.2 s (one control period of the paper)
    cmds = rng.uniform(-1.5, 1.5, size=(15, 3))
    model = double_integrator_with_lag(dt, tau, n_axes=3)
    x = model.state(fleet.p[0].copy(), fleet.v[0].copy())
    for u in cmds:
        fleet.set_target(0, acc=u)
        for _ in range(20):
            fleet.step()
            x = model.step(x, u)
    np.testing.assert_allclose(fleet.p[0], x[model.pos], atol=1e-9)
    np.testing.assert_allclose(fleet.v[0], x[model.vel], atol=1e-9)
    np.testing.assert_allclose(fleet.a[0], x[6:9], atol=1e-9)


def test_zero_lag_is_the_double_integrator_closed_form():
    fleet = _airborne_fleet(dt_s=0.01, tau_s=0.0)
    fleet.set_target(0, acc=np.array([0.5, -0.2, 0.0]))
    for _ in range(300):
        fleet.step()
    t = 3.0
    np.testing.assert_allclose(fleet.p[0], [0.25 * t**2, -0.1 * t**2, -10.0], atol=1e-9)


def test_acceleration_capability_limits_the_command():
    fleet = _airborne_fleet(dt_s=0.01, tau_s=0.0, accel_limit_xy_m_s2=2.0)
    fleet.set_target(0, acc=np.array([3.0, 4.0, 0.0]))  # norm 5 -> scaled to 2
    fleet.step()
    np.testing.assert_allclose(fleet.a[0, :2], [1.2, 1.6], atol=1e-12)


def test_velocity_mode_converges_and_position_mode_holds():
    fleet = _airborne_fleet(dt_s=0.01, tau_s=0.1)
    fleet.set_target(0, vel=np.array([2.0, -1.0, 0.0]))
    for _ in range(500):
        fleet.step()
    np.testing.assert_allclose(fleet.v[0], [2.0, -1.0, 0.0], atol=1e-3)
    target = np.array([fleet.p[0, 0] + 5.0, fleet.p[0, 1], -12.0])
    fleet.set_target(0, pos=target)
    for _ in range(2000):
        fleet.step()
    np.testing.assert_allclose(fleet.p[0], target, atol=0.02)
    assert np.linalg.norm(fleet.v[0]) < 0.02


def test_ground_contact_landed_state_and_free_fall_without_thrust():
    params = PhysicsParams(dt_s=0.01, tau_s=0.1)
    fleet = Fleet(2, params, np.zeros((2, 3)), np.zeros((2, 3)))
    assert fleet.landed.all()
    fleet.motors_on[:] = True
    fleet.set_target(0, pos=np.array([0.0, 0.0, -3.0]))  # climb
    fleet.set_target(1, acc=np.array([1.0, 0.0, 0.0]))  # sideways on the ground: stays put
    for _ in range(800):
        fleet.step()
    assert not fleet.landed[0] and abs(fleet.p[0, 2] + 3.0) < 0.05
    assert fleet.landed[1] and np.allclose(fleet.p[1], 0.0)
    fleet.motors_on[0] = False  # disarmed in the air: it falls and lands
    for _ in range(200):
        fleet.step()
    assert fleet.landed[0] and fleet.p[0, 2] == 0.0 and np.allclose(fleet.v[0], 0.0)


def test_wind_and_noise_are_seeded():
    runs = []
    for _ in range(2):
        fleet = _airborne_fleet(dt_s=0.01, wind_gust_m_s2=0.5, position_noise_m=0.1, seed=11)
        fleet.brake(0)
        for _ in range(300):
            fleet.step()
        runs.append((fleet.p[0].copy(), fleet.measured(0)[0]))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    assert np.linalg.norm(runs[0][0][:2]) > 1e-4  # the wind did push it


def test_optional_jerk_limit_leaves_a_squared_over_j_of_velocity_after_a_pulse():
    # MAVLINK_NOTES 2: a +A/-A pulse through a jerk limit J leaves A^2/J of velocity behind
    A, J = 1.0, 5.0
    fleet = _airborne_fleet(dt_s=0.01, tau_s=0.0, jerk_limit_m_s3=J, delay_s=0.08)
    for a, n in ((A, 200), (-A, 200), (0.0, 100)):
        fleet.set_target(0, acc=np.array([a, 0.0, 0.0]))
        for _ in range(n):
            fleet.step()
    # the +A -> -A swing lasts 2A/J s with zero area instead of -2A^2/J: +2A^2/J; the start
    # and end ramps (A/J s each) lose A^2/2J each: net +A^2/J
    assert fleet.v[0, 0] == pytest.approx(A**2 / J, abs=0.01)


def test_delay_shifts_the_response_by_whole_steps():
    ref = _airborne_fleet(dt_s=0.01, tau_s=0.1)
    late = _airborne_fleet(dt_s=0.01, tau_s=0.1, delay_s=0.08)
    ref.set_target(0, acc=np.array([1.0, 0.0, 0.0]))
    late.set_target(0, acc=np.array([1.0, 0.0, 0.0]))
    hist = []
    for _ in range(100):
        ref.step()
        late.step()
        hist.append((ref.v[0, 0], late.v[0, 0]))
    np.testing.assert_allclose([h[1] for h in hist[8:]], [h[0] for h in hist[:-8]], atol=1e-12)


def test_ideal_plant_preset_is_the_exact_double_integrator():
    from companion.model import double_integrator
    from companion.plant import PRESETS

    dt = 0.01
    fleet = _airborne_fleet(dt_s=dt, plant=PRESETS["ideal"])
    rng = np.random.default_rng(8)
    m = double_integrator(dt, 3)
    x = np.concatenate([fleet.p[0], fleet.v[0]])
    for u in rng.uniform(-2, 2, size=(10, 3)):
        fleet.set_target(0, acc=u)
        for _ in range(20):
            fleet.step()
            x = m.A @ x + m.B @ u
    np.testing.assert_allclose(np.concatenate([fleet.p[0], fleet.v[0]]), x, atol=1e-9)


def test_default_physics_is_the_flavours_identified_stack_and_ideal_one_flag_away():
    from companion.config import DEFAULT_CONFIG, load_scenario
    from companion.plant import PRESETS
    from sitl.world import physics_for

    s = load_scenario(DEFAULT_CONFIG)
    assert physics_for(s, "ardupilot").plant == PRESETS["arducopter-4.5"]
    assert physics_for(s, "px4").plant == PRESETS["px4-sih-accel"]
    assert physics_for(s, "px4", plant="ideal").plant.is_ideal
    legacy = physics_for(s, "px4", tau_s=0.2)
    assert legacy.plant is None and legacy.plant_params().tau_s == 0.2


def test_px4_altitude_hold_settles_off_target_within_its_bound():
    from companion.plant import PRESETS

    p = PRESETS["px4-sih-accel"]
    fleet = _airborne_fleet(n=8, dt_s=0.01, plant=p, seed=4)
    for i in range(8):
        fleet.hold_position(i, np.array([0.0, 0.0, -10.0]))
    for _ in range(3000):
        fleet.step()
    err = np.abs(fleet.p[:, 2] + 10.0)
    lo, hi = p.alt_hold_error_m
    assert np.all((err > lo - 0.02) & (err < hi + 0.02))
    np.testing.assert_allclose(fleet.p[:, 2], -10.0 + fleet.plant.alt_bias_m, atol=0.02)


def test_armed_on_the_ground_a_px4_vehicle_idles_whatever_its_altitude_hold_error():
    """The hold error is an airborne thing: armed on the ground the vehicle stays landed (with
    an upward error it used to hop, flicker "in air", and PX4's take-off then did nothing)."""
    from companion.plant import PRESETS

    p = PRESETS["px4-sih-velff"]
    n = 16
    fleet = Fleet(n, PhysicsParams(dt_s=0.01, plant=p, seed=5), np.zeros((n, 3)), np.zeros((n, 3)))
    assert (fleet.plant.alt_bias_m < -0.2).any()  # some want to sit above their target
    fleet.motors_on[:] = True  # armed
    for i in range(n):
        fleet.hold_position(i)
    landed_all_along = np.ones(n, dtype=bool)
    for _ in range(500):
        fleet.step()
        landed_all_along &= fleet.landed
    assert landed_all_along.all()
    np.testing.assert_allclose(fleet.p[:, 2], 0.0)
    # and a take-off still lifts off, to its target plus the hold error
    for i in range(n):
        fleet.set_target(i, pos=np.array([0.0, 0.0, -5.0]))
    for _ in range(3000):
        fleet.step()
    assert not fleet.landed.any()
    np.testing.assert_allclose(fleet.p[:, 2], -5.0 + fleet.plant.alt_bias_m, atol=0.05)


def test_disarmed_on_the_ground_a_px4_vehicle_stays_put():
    """No thrust, no thrust-model error: PX4's climb bias with acceleration-only commands used to
    lift a disarmed vehicle too. It crept up, hopped, flickered "in air" every 2 s, and a
    take-off that came during a hop was answered "already flying" (start-up timed out in 5 of
    12 loaded emulator launches)."""
    from companion.plant import PRESETS

    p = PRESETS["px4-sih-accel"]
    assert p.climb_bias_m_s2 < 0  # the term this is about
    n = 4
    fleet = Fleet(n, PhysicsParams(dt_s=0.01, plant=p, seed=3), np.zeros((n, 3)), np.zeros((n, 3)))
    assert not fleet.motors_on.any()
    landed_all_along = np.ones(n, dtype=bool)
    for _ in range(1000):  # 10 s disarmed on the ground
        fleet.step()
        landed_all_along &= fleet.landed
    assert landed_all_along.all()
    np.testing.assert_allclose(fleet.p, 0.0)
    np.testing.assert_allclose(fleet.v, 0.0)
