"""Section VI reproduced: the paper preset and its emergency variant, flown in-process.

Collisions are checked here from the plant trajectories (every sub-step), independently of the
controller and of the summary code.
"""

import itertools
from pathlib import Path

import numpy as np
import pytest

from companion.config import DEFAULT_CONFIG, load_scenario
from companion.team import run_team, summarize

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def _min_distance(run) -> float:
    P = run.fine_pos_m[:, :, :2]
    return min(
        float(np.min(np.linalg.norm(P[:, a] - P[:, b], axis=1)))
        for a, b in itertools.combinations(range(P.shape[1]), 2)
    )


def _outside_obstacles(run) -> bool:
    s = run.scenario
    half = 0.5 * s.protection.collision_distance_m
    for ob in s.obstacles:
        lo, hi = ob.min_m[:2] - half, ob.max_m[:2] + half
        P = run.fine_pos_m[:, :, :2]
        if np.any(np.all((P > lo) & (P < hi), axis=2)):
            return False
    return True


@pytest.mark.slow
def test_paper_scenario_flies_into_the_moving_triangle_without_collision():
    s = load_scenario(DEFAULT_CONFIG)
    run = run_team(s)
    summ = summarize(run)
    assert _min_distance(run) > s.protection.collision_distance_m
    assert _outside_obstacles(run)
    # "in formation": every slot error within the tolerance for the hold time, and at the end
    assert summ["time_to_formation_s"] is not None
    ref = s.formation.reference_at(run.t_s[-1])[:2]
    err = np.linalg.norm(run.pos_m[-1, :, :2] - ref - s.formation.slots_m[:, :2], axis=1)
    assert np.all(err <= s.sim.formation_tolerance_m), err
    assert summ["collisions"] == 0 and summ["obstacle_intrusions"] == 0


@pytest.mark.slow
def test_emergency_variant_stops_recovers_and_catches_up():
    s = load_scenario(CONFIGS / "paper_six_uav_emergencies.toml")
    run = run_team(s)
    summ = summarize(run)
    assert _min_distance(run) > s.protection.collision_distance_m
    # some local problems went infeasible and those vehicles flew their emergency stops ...
    infeasible = np.array([[r == "infeasible" for r in row] for row in run.reason])
    stopped = {run.ids[k] for k in range(s.n_vehicles) if infeasible[:, k].any()}
    assert stopped and summ["emergency_events"] >= len(stopped)
    # ... every stop stayed inside its emergency region around r_e (8) ...
    box = s.limits.emergency_box_m
    for k in range(s.n_vehicles):
        em = infeasible[:, k] | (run.mode[:, k] == 1)
        r_e = run.r_e_m[em, k]
        ok = np.isfinite(r_e[:, 0])
        assert np.all(np.abs(run.pos_m[em, k, :2][ok] - r_e[ok]) <= box + 1e-6)
    # ... they recovered feasibility and caught up: all nominal and in formation at the end
    assert np.all(run.mode[-1] == 0)
    assert summ["time_to_formation_s"] is not None
