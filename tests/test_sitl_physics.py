"""SITL vehicle physics (sitl/vehicle.py) against model (1) with the inner-loop lag."""

import numpy as np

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
