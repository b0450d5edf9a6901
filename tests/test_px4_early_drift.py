"""The PX4 emulator's transient under-read of the velocity by EKF2, as measured on real PX4 SIH.

docs/notes/px4_ekf_drift.md: over 33 vehicle-flights of real PX4 v1.15.4 SIH (ulogs, EKF2's
vehicle_local_position against SIH's vehicle_local_position_groundtruth) the reported north
velocity reads 0.125 / 0.100 m/s below the truth (mean) over the 4 / 4-8 s after t0, when the
vehicles have just turned north at the end of the staging (from hovering at the start line to
1.1 m/s), and within 0.04 m/s of it from t0 + 12 s on, while the reported position stays with
the truth, so the reported position runs 1 m north of the integral of the reported velocity by
t0 + 8 s. These tests fly the emulator's vehicle physics (:class:`sitl.vehicle.Fleet`) through
that manoeuvre with the px4 presets' zero-mean random errors off, so only the law is seen.
"""

from __future__ import annotations

import numpy as np
import pytest

from companion.plant import PRESETS
from sitl.vehicle import Fleet, PhysicsParams

TURN_S = 20.0  # the staging's turn north: south at 1.1 m/s, a hover, then north at 1.1 m/s


def _north(tk: float) -> float:
    if tk < 5.0:
        return 0.0
    if tk < 13.0:
        return -1.1  # back to the start line
    return 0.0 if tk < TURN_S else 1.1


def _fly(plant, seconds=70.0, dt=0.02):
    """One vehicle in the air (3 m up) flown through the staging; per step: time, reported and
    true north velocity, reported north position."""
    fleet = Fleet(
        1, PhysicsParams(dt_s=dt, plant=plant), np.array([[0.0, 0.0, -3.0]]), np.zeros((1, 3))
    )
    t, v_rep, v_true, p_rep = [], [], [], []
    for k in range(int(seconds / dt)):
        tk = (k + 1) * dt
        vel = np.array([_north(tk), 0.0, np.nan])
        fleet.set_target(0, pos=np.array([np.nan, np.nan, -3.0]), vel=vel)
        fleet.step()
        e = fleet.plant.nav_v_offset[0, 0] + fleet.plant.nav_v_err[0, 0]
        t.append(tk)
        v_rep.append(fleet.v[0, 0])
        v_true.append(fleet.v[0, 0] - e)
        p_rep.append(fleet.p[0, 0])
    return tuple(np.array(x) for x in (t, v_rep, v_true, p_rep))


def _deterministic(name):
    return PRESETS[name].with_(
        nav_velocity_error_m_s=0.0, nav_velocity_error_east_m_s=0.0, nav_position_error_m=0.0
    )


@pytest.mark.parametrize("name", ["px4-sih-velff", "px4-sih-accel"])
def test_px4_estimate_under_reads_the_north_velocity_after_the_staging_turn_as_measured(name):
    t, v_rep, v_true, _ = _fly(_deterministic(name))
    err = v_rep - v_true
    t0 = TURN_S + 4.0  # real: the turn north is about 4 s before t0

    def mean(a, b):
        return err[(t >= t0 + a) & (t < t0 + b)].mean()

    # real PX4 SIH, mean of 33 vehicle-flights: -0.125 over t0..t0+4, -0.100 over +4..+8,
    # -0.040 over +8..+12, -0.009 over +12..+20 (standard errors 0.02-0.035)
    assert -0.17 < mean(-2, 4) < -0.08
    assert -0.15 < mean(4, 8) < -0.05
    assert abs(mean(16, 40)) < 0.03
    assert np.abs(err[t < 5.0]).max() < 1e-9  # nothing before the vehicle moves
    # PX4 regulates its estimate: the vehicle truly flies faster north than it reports
    cruise = (t > t0) & (t < t0 + 6.0)
    assert v_true[cruise].mean() > v_rep[cruise].mean() + 0.06


def test_px4_reported_position_runs_ahead_of_the_integrated_reported_velocity():
    """The estimate's position follows the truth (GNSS-aided), so over the under-read it runs
    north of the integral of the reported velocity, as on real PX4 (+1.0 m from t0 to t0 + 8 s,
    0.3 m of it the position error). Taken against the same flight without the law, which
    cancels the emulator's own small difference between its position and the integral of its
    end-of-step velocities."""
    dt = 0.02
    law = _fly(_deterministic("px4-sih-velff"), dt=dt)
    base = _fly(_deterministic("px4-sih-velff").with_(nav_accel_underread_s=0.0), dt=dt)
    i0, i1 = np.searchsorted(law[0], TURN_S + 4.0), np.searchsorted(law[0], TURN_S + 12.0)

    def drift(run):
        _, v_rep, _, p_rep = run
        return (p_rep[i1] - p_rep[i0]) - v_rep[i0 + 1 : i1 + 1].sum() * dt

    assert 0.5 < drift(law) - drift(base) < 1.3
    # the reported position moved with the truth: by the extra true distance flown
    extra_true = (law[2][i0 + 1 : i1 + 1] - base[2][i0 + 1 : i1 + 1]).sum() * dt
    extra_rep = (law[3][i1] - law[3][i0]) - (base[3][i1] - base[3][i0])
    assert extra_rep == pytest.approx(extra_true, abs=0.02)


def test_without_the_under_read_the_estimate_has_no_error_here():
    """The law is what makes the difference (this test passes without it, the others do not)."""
    plant = _deterministic("px4-sih-velff").with_(
        nav_accel_underread_s=0.0, nav_accel_underread_east_s=0.0
    )
    t, v_rep, v_true, _ = _fly(plant)
    assert np.abs(v_rep - v_true).max() < 1e-9


def test_a_velocity_step_leaves_the_erlang_response():
    """Open loop (no velocity loop): a step dv of the true velocity leaves -K g(t) dv with g the
    order-3 Erlang kernel of scale tau, peak -0.27 K dv / tau at 2 tau."""
    from companion.plant import Plant

    p = PRESETS["ideal"].with_(nav_accel_underread_s=1.29, nav_accel_underread_tau_s=3.15)
    dt = 0.01
    plant = Plant(p, np.zeros((1, 2)), np.zeros((1, 2)), dt)
    rng = np.random.default_rng(0)
    errs = []
    for k in range(3000):
        acc = np.array([[1.0 / dt, 0.0]]) if k == 0 else np.zeros((1, 2))
        plant.nav_error(rng, dt)
        plant.step(acc)
        errs.append(plant.nav_v_offset[0, 0])
    errs = np.array(errs)
    tk = (np.arange(errs.size)) * dt
    tau, gain = 3.15, 1.29
    g = tk**2 * np.exp(-tk / tau) / (2 * tau**3)
    assert np.argmax(-errs) * dt == pytest.approx(2 * tau, abs=0.1)
    assert -errs.min() == pytest.approx(0.2707 * gain / tau, rel=0.03)
    assert np.abs(errs + gain * g).max() < 0.01


def test_the_under_read_is_a_field_checked_like_the_others():
    with pytest.raises(ValueError, match="nav_accel_underread_s"):
        PRESETS["ideal"].with_(nav_accel_underread_s=-0.1)
    with pytest.raises(ValueError, match="nav_accel_underread_tau_s"):
        PRESETS["ideal"].with_(nav_accel_underread_s=1.0, nav_accel_underread_tau_s=0.0)
