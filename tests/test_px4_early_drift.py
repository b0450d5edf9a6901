"""The PX4 emulator's early north error of EKF2's estimate, as measured on real PX4 SIH.

docs/notes/px4_ekf_drift.md: over 33 vehicle-flights of real PX4 v1.15.4 SIH (ulogs, EKF2's
vehicle_local_position against SIH's vehicle_local_position_groundtruth) the reported north
velocity reads 0.09-0.16 m/s below the truth 20-40 s after take-off (mean per 5 s window) and
within 0.04 m/s of it before and after, while the reported position stays with the truth, so the
reported position runs about 1 m north of the integral of the reported velocity. These tests fly
the emulator's vehicle physics (:class:`sitl.vehicle.Fleet`) through a staging-like manoeuvre
with the px4 preset's zero-mean random errors off, so only the deterministic part is seen.
"""

from __future__ import annotations

import numpy as np
import pytest

from companion.plant import PRESETS
from sitl.vehicle import Fleet, PhysicsParams


def _fly(plant, seconds=70.0, dt=0.02):
    """One vehicle in the air (3 m up), flown 10 s south at 1.1 m/s (the staging's way back
    to the start line), then north at 1.2 m/s; returns time in the air, the reported and the
    true north velocity and the reported north position, per step."""
    fleet = Fleet(
        1, PhysicsParams(dt_s=dt, plant=plant), np.array([[0.0, 0.0, -3.0]]), np.zeros((1, 3))
    )
    t, v_rep, v_true, p_rep = [], [], [], []
    for k in range(int(seconds / dt)):
        tk = (k + 1) * dt
        vn = -1.1 if tk < 15.0 else (0.0 if tk < 18.0 else 1.2)
        fleet.set_target(0, pos=np.array([np.nan, np.nan, -3.0]), vel=np.array([vn, 0.0, np.nan]))
        fleet.step()
        e = fleet.plant.nav_v_offset[0] + fleet.plant.nav_v_err[0, 0]
        t.append(tk)  # in the air from the start: the time in the air
        v_rep.append(fleet.v[0, 0])
        v_true.append(fleet.v[0, 0] - e)
        p_rep.append(fleet.p[0, 0])
    return tuple(np.array(x) for x in (t, v_rep, v_true, p_rep))


def _deterministic(name):
    return PRESETS[name].with_(
        nav_velocity_error_m_s=0.0, nav_velocity_error_east_m_s=0.0, nav_position_error_m=0.0
    )


@pytest.mark.parametrize("name", ["px4-sih-velff", "px4-sih-accel"])
def test_px4_estimate_under_reads_the_north_velocity_early_in_the_flight_as_measured(name):
    t, v_rep, v_true, p_rep = _fly(_deterministic(name))
    err = v_rep - v_true
    early = (t > 20.0) & (t < 35.0)
    # real PX4 SIH, mean of 33 vehicle-flights per 5 s window of time in the air (20-35 s):
    # -0.09 .. -0.16 m/s; the law's peak is nav_north_underread_m_s at nav_north_underread_peak_s
    assert -0.17 < err[early].mean() < -0.08
    assert np.abs(err[t < 10.0]).max() < 0.01  # before: nothing (real: within 0.03)
    assert np.abs(err[t > 55.0]).max() < 0.01  # after: nothing (real: within 0.01)
    # PX4 regulates its estimate: the vehicle truly flies faster north than it reports
    cruise = (t > 25.0) & (t < 32.0)
    assert v_true[cruise].mean() > v_rep[cruise].mean() + 0.08


def test_px4_reported_position_runs_ahead_of_the_integrated_reported_velocity():
    """The estimate's position follows the truth (GNSS-aided), so over the early error it runs
    north of the integral of the reported velocity, as on real PX4 (+1.0 m by t0 + 8 s). Taken
    against the same flight without the error, which cancels the emulator's own small
    difference between its position and the integral of its end-of-step velocities."""
    dt = 0.02
    law = _fly(_deterministic("px4-sih-velff"), dt=dt)
    base = _fly(_deterministic("px4-sih-velff").with_(nav_north_underread_m_s=0.0), dt=dt)

    def drift(run):
        t, v_rep, v_true, p_rep = run
        i0, i1 = np.searchsorted(t, 18.0), np.searchsorted(t, 40.0)
        return (p_rep[i1] - p_rep[i0]) - v_rep[i0 + 1 : i1 + 1].sum() * dt, i0, i1

    d_law, i0, i1 = drift(law)
    d_base, _, _ = drift(base)
    assert 1.0 < d_law - d_base < 3.0
    # and the reported position moved with the truth: the extra true distance flown
    extra_true = (law[2][i0 + 1 : i1 + 1] - base[2][i0 + 1 : i1 + 1]).sum() * dt
    extra_rep = (law[3][i1] - law[3][i0]) - (base[3][i1] - base[3][i0])
    assert extra_rep == pytest.approx(extra_true, abs=0.05)


def test_without_the_underread_the_estimate_has_no_early_north_error():
    """The law is what makes the difference (this test passes without it, the others do not)."""
    plant = _deterministic("px4-sih-velff").with_(nav_north_underread_m_s=0.0)
    t, v_rep, v_true, _ = _fly(plant)
    assert np.abs(v_rep - v_true).max() < 1e-9


def test_the_underread_is_a_field_checked_like_the_others():
    with pytest.raises(ValueError, match="nav_north_underread_m_s"):
        PRESETS["ideal"].with_(nav_north_underread_m_s=-0.1)
    with pytest.raises(ValueError, match="nav_north_underread_peak_s"):
        PRESETS["ideal"].with_(nav_north_underread_m_s=0.1, nav_north_underread_peak_s=0.0)
