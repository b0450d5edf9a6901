"""Liveness (issue 11): named hard cases of the dead-lock recovery, each flown in-process.

Every case must reach formation (every slot error within the tolerance, held) in bounded time
with no collision. Collisions and the time to formation are computed here from the plant
trajectories, independently of companion.team's summary. The solver time limit is lifted
(``time_limit_s = 10``): where several vehicles converge a solve can take longer than the
preset's 0.1 s on a busy machine, and the incumbent at the limit would make the outcome depend
on the machine's speed.
"""

from __future__ import annotations

import copy
import itertools
import tomllib

import numpy as np
import pytest

from companion.config import DEFAULT_CONFIG, FT, parse_scenario
from companion.team import run_team
from tests.scenarios import build

NO_LIMIT = {"time_limit_s": 10.0}
V_FORMATION = 0.9  # [m/s] north, the moving cases


def min_pair_distance(run) -> float:
    """Smallest planar distance between any two vehicles over all plant sub-steps."""
    P = run.fine_pos_m[:, :, :2]
    best = np.inf
    for a, b in itertools.combinations(range(P.shape[1]), 2):
        best = min(best, float(np.min(np.hypot(*(P[:, a] - P[:, b]).T))))
    return best


def formation_time(run) -> float | None:
    """First time from which every slot error stays within the tolerance to the end of the run
    (at least the hold time)."""
    s = run.scenario
    ref = s.formation.reference_start_m[:2] + np.outer(
        run.t_s, s.formation.reference_velocity_m_s[:2]
    )
    err = run.pos_m[:, :, :2] - ref[:, None, :] - s.formation.slots_m[None, :, :2]
    ok = np.all(np.linalg.norm(err, axis=2) <= s.sim.formation_tolerance_m, axis=1)
    if not ok[-1]:
        return None
    k = len(ok) - 1
    while k > 0 and ok[k - 1]:
        k -= 1
    if run.t_s[-1] - run.t_s[k] < s.sim.formation_hold_s:
        return None
    return float(run.t_s[k])


def fly(s):
    run = run_team(s)
    d = min_pair_distance(run)
    assert d > s.protection.collision_distance_m, f"collision: {d:.2f} m"
    return run, formation_time(run)


# ------------------------------------------------------------------------------- scenarios


def case(starts, targets, name, duration_s, v_north=0.0, obstacles=()):
    """``build`` with the formation flying north at ``v_north`` (vehicles start at its speed)."""
    s = build(starts, targets, name=name, duration_s=duration_s, rhc=NO_LIMIT, obstacles=obstacles)
    if v_north == 0.0:
        return s
    d = copy.deepcopy(s.raw)
    d["formation"]["reference_velocity"] = [v_north, 0.0]
    for veh in d["vehicles"]:
        veh["velocity"] = [v_north, 0.0]
    return parse_scenario(d, f"<{name}>")


def head_on():
    """Two vehicles swap sides head-on while the formation flies north."""
    return case([[0.0, -7.0], [0.0, 7.0]], [[0.0, 7.0], [0.0, -7.0]], "head_on", 45.0, V_FORMATION)


def four_way():
    """Four vehicles cross at one point to the opposite side (static formation)."""
    r = 12.0
    starts = [[r, 0.0], [0.0, r], [-r, 0.0], [0.0, -r]]
    return case(starts, [[-a, -b] for a, b in starts], "four_way", 60.0)


def circle8():
    """Eight vehicles on a circle, each to the antipodal point (static formation)."""
    r = 16.0
    ang = np.arange(8) * np.pi / 4
    starts = [[r * np.cos(a), r * np.sin(a)] for a in ang]
    return case(starts, [[-a, -b] for a, b in starts], "circle8", 90.0)


def column():
    """Vehicle 3 starts behind vehicle 2, in one column, with its slot ahead of 2."""
    starts = [[0.0, -9.0], [0.0, 0.0], [-8.0, 0.0]]
    targets = [[0.0, -9.0], [0.0, 0.0], [10.0, 0.0]]
    return case(starts, targets, "column", 45.0, V_FORMATION)


def preset_west():
    """The paper preset with vehicle 2 starting 0.3 m west (README: never in formation)."""
    d = copy.deepcopy(tomllib.loads(DEFAULT_CONFIG.read_text()))
    d["vehicles"][1]["position"][1] -= 0.3 / FT
    d["rhc"].update(NO_LIMIT)
    d["sim"]["duration_s"] = 60.0
    return parse_scenario(d, "<preset_west>")


def rows_round_obstacle():
    """Two rows of three swap places round a box between the rows (static formation)."""
    a = [[7.0, -8.0], [7.0, 0.0], [7.0, 8.0]]
    b = [[-7.0, -8.0], [-7.0, 0.0], [-7.0, 8.0]]
    return case(a + b, b + a, "rows", 80.0, obstacles=[([-1.5, -4.0], [1.5, 4.0])])


# ----------------------------------------------------------------------------------- tests
# Each bound below was missed by the recovery before issue 11 (measured on the same scenarios:
# "never" = not in formation by the end of the run); see BENCHMARKS.md's liveness section
# and docs/LIVENESS.md for the mechanisms each case exercises.


def test_head_on_swap_in_a_moving_formation():
    # before: the holder stopped in the ground frame and fell 19 m behind (formation at 41 s;
    # now 35 s)
    run, tf = fly(head_on())
    assert tf is not None and tf <= 38.0, tf


def test_column_order_vehicle_behind_passes_instead_of_pushing():
    # before: vehicle 3 pushed vehicle 2 along at 0.3 m/s and never got past (never)
    run, tf = fly(column())
    assert tf is not None and tf <= 40.0, tf


@pytest.mark.slow
def test_four_way_crossing():
    # before: one at a time round the three holders, about 20 s a turn (never by 60 s); the
    # roundabout of companion/recovery.py: 23 s
    run, tf = fly(four_way())
    assert tf is not None and tf <= 30.0, tf


@pytest.mark.slow
def test_eight_vehicle_antipodal_circle_swap():
    # before: never by 90 s; the roundabout: 62 s
    run, tf = fly(circle8())
    assert tf is not None and tf <= 75.0, tf


@pytest.mark.slow
def test_paper_preset_with_vehicle_2_starting_0_3_m_west():
    # before: vehicle 3 ended up behind vehicle 2 in one column and pushed it (never by 60 s);
    # a detour without formation keeping (companion/scheme.py, _cache_for): 38 s
    run, tf = fly(preset_west())
    assert tf is not None and tf <= 45.0, tf


@pytest.mark.slow
def test_formation_change_round_an_obstacle_between_the_rows():
    # before: never by 80 s (8-12 emergency events on the way). Third round, on its machine:
    # d5afe70 never by 80 s with the terminal set off, 93.4 s with it on (a member held 46 s
    # with its way clear); with rule 8 of docs/LIVENESS.md and the terminal set on: 75.4 s
    run, tf = fly(rows_round_obstacle())
    assert tf is not None, "never in formation"
