"""The paper scenario (configs/paper_six_uav.toml) through ``formation launch``: the SITL, the
team radio hub and six companion processes on 127.0.0.1, MAVLink all the way (issue 6).

Everything asserted is computed from the tlogs by the launch summary (positions from the
autopilots' LOCAL_POSITION_NED) or read from them directly; nothing comes from the controller's
own account of itself.

Flown for 40 s instead of the preset's 80 s to keep CI short: ``formation sim`` reaches formation
at 21.2 s, and launch did at 21.6 s in the runs measured for issue 6, so 40 s leaves room for
the 2 s hold and a slower run, while a launch that falls back into the dead-lock recoveries
(the state of issue 6: no formation in 80 s) fails.
"""

from __future__ import annotations

import numpy as np
import pytest

from companion.config import DEFAULT_CONFIG, load_scenario
from mavlink_bridge.testing import free_port_range
from tests.tlog_checks import peer_state_ages

DURATION_S = 40.0
# launch vs ``formation sim`` (same plant, ideal radio), max position difference over all six
# vehicles. Measured on 7 launch runs after the fix of issue 6 (2026-12-13): 0.31-0.99 m over
# the first 8 s and 0.34-2.12 m over 40 s; before it, 9.1 m and 33 m. The difference comes from
# one-step emergencies: the peer messages carry positions to about 1 cm, and vehicle 2's margin
# to the west tower in the first steps is 5-12 mm. With P_i(t)'s tolerance of that rounding
# (06e548a) and the samples dated by time_boot_ms (d324b01): 0.17 m over both.
MATCH_8S_M = 1.5
MATCH_40S_M = 3.0


@pytest.mark.sitl
@pytest.mark.slow
def test_paper_scenario_through_launch_reaches_formation_without_collision(tmp_path):
    from tools.launch import launch

    scenario = load_scenario(DEFAULT_CONFIG)
    ids = [v.id for v in scenario.vehicles]
    res = launch(
        DEFAULT_CONFIG,
        tmp_path,
        speedup=1.0,
        duration_s=DURATION_S,
        base_port=free_port_range(len(ids)),
        team_port=free_port_range(len(ids)),
        run_up_s=3.0,
    )
    s = res.summary
    print(
        f"paper launch: formation {s['time_to_formation_s']} s, emergencies "
        f"{s['emergency_events']}, min separation {s['min_separation_m']:.2f} m, "
        f"recovery holds {s['recovery_hold_steps']}"
    )
    assert res.exit_codes == {vid: 0 for vid in ids}
    assert s["steps"] == round(DURATION_S / scenario.model.period_s)
    assert s["launch"]["missed_steps"] <= 3
    assert s["collisions"] == 0 and s["obstacle_intrusions"] == 0
    assert s["min_separation_m"] > scenario.protection.collision_distance_m
    assert s["time_to_formation_s"] is not None
    # and still in formation at the end (from the autopilots' positions, not the summary)
    tol = scenario.sim.formation_tolerance_m
    for j, vid in enumerate(ids):
        rows = (tmp_path / f"vehicle_{vid}.csv").read_text().splitlines()[1:]
        t, north, east = (float(x) for x in rows[-1].split(",")[:3])
        goal = scenario.formation.reference_at(t)[:2] + scenario.formation.slots_m[j, :2]
        assert np.linalg.norm(np.array([north, east]) - goal) <= tol, (vid, t)
    # the trajectories match the in-process simulation within the stated tolerances
    from companion.team import run_team

    sim = run_team(scenario, duration_s=DURATION_S)
    devs = []
    for j, vid in enumerate(ids):
        rows = (tmp_path / f"vehicle_{vid}.csv").read_text().splitlines()[1:]
        p = np.array([[float(x) for x in ln.split(",")[1:3]] for ln in rows])
        n = min(len(p), sim.pos_m.shape[0])
        devs.append(np.linalg.norm(p[:n] - sim.pos_m[:n, j, :2], axis=1))
    first = max(float(d[:40].max()) for d in devs)
    whole = max(float(d.max()) for d in devs)
    print(f"paper launch vs sim: first 8 s {first:.2f} m, {DURATION_S:.0f} s {whole:.2f} m")
    assert first <= MATCH_8S_M and whole <= MATCH_40S_M, (first, whole)
    # the cause of issue 6 stays fixed: each step plans from its peers' states at the step's
    # own instant (they were one period old, dead-reckoned, before)
    ages = np.concatenate([peer_state_ages(tmp_path / f"vehicle_{v}.tlog", v) for v in ids])
    assert ages.size > 1000
    assert float(np.median(ages)) < 0.01, np.percentile(ages, [50, 90])
