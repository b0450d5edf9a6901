"""Centralized RHC baseline (companion/centralized.py): one joint MILP for the whole team.

Separations are checked here from the plans and the plant samples with distance computations
written in this file, independently of the controller and of companion.team's summary.
"""

import itertools

import numpy as np
import pytest

from companion.centralized import centralized_input, centralized_params, run_centralized
from companion.sets import design_sets
from companion.team import summarize
from tests.scenarios import build


def min_pair_distance(run) -> float:
    P = run.fine_pos_m[:, :, :2]
    return min(
        float(np.min(np.hypot(*(P[:, a] - P[:, b]).T)))
        for a, b in itertools.combinations(range(P.shape[1]), 2)
    )


def three_crossing(duration_s: float):
    # three vehicles whose straight paths cross near the origin; the third pair (2, 3) is one
    # that the decentralized P_1(t) would only see as a neighbour-neighbour pair (16b)
    return build(
        [[-9.0, 0.0], [9.0, 1.0], [0.0, -9.0]],
        [[9.0, 0.0], [-9.0, -1.0], [0.0, 9.0]],
        duration_s=duration_s,
    )


def test_every_pair_is_kept_apart_in_every_plan_and_no_collision():
    s = three_crossing(8.0)
    run = run_centralized(s, horizon=10)
    hw = run.design.zone.half_width_m
    plans = [p for p in run.extras["plans"] if p is not None]
    assert len(plans) >= 0.8 * len(run.t_s)  # mostly solved (not a stop-everything run)
    checked = 0
    for xs in plans:  # (Nv, N+1, 4): every vehicle's planned states
        assert xs.shape[0] == 3
        for a, b in itertools.combinations(range(3), 2):
            d_inf = np.max(np.abs(xs[a, 1:, :2] - xs[b, 1:, :2]), axis=1)
            assert np.all(d_inf >= 2.0 * hw - 1e-5), (a, b, float(d_inf.min()))
            checked += 1
    assert checked == 3 * len(plans)
    # the plan is flown: the applied first input is the planned one while feasible
    ok = [k for k, p in enumerate(run.extras["plans"]) if p is not None]
    assert np.all(run.mode[ok] == 0)
    d = min_pair_distance(run)
    assert d > s.protection.collision_distance_m, d
    summ = summarize(run)
    assert summ["collisions"] == 0 and summ["vehicles"] == 3


def test_infeasible_joint_problem_stops_every_vehicle():
    # 2 m apart (inside 2 hw) and closing: the joint problem is infeasible, everybody stops
    s = build(
        [[0.0, 0.0], [2.0, 0.0], [20.0, 0.0]],
        [[10.0, 0.0], [-10.0, 0.0], [20.0, 0.0]],
        velocities=[[0.5, 0.0], [-0.5, 0.0], [0.0, 0.0]],
        duration_s=3.0,
    )
    run = run_centralized(s, horizon=10)
    assert run.reason[0] == ["infeasible"] * 3
    assert run.mode[0].tolist() == [1, 1, 1]
    np.testing.assert_allclose(run.r_e_m[0], run.pos_m[0, :, :2])
    # the emergency stops stay in their regions (8) around r_e and nobody collides
    em = run.mode == 1
    box = s.limits.emergency_box_m
    for k in range(3):
        assert np.all(np.abs(run.pos_m[em[:, k], k, :2] - run.r_e_m[em[:, k], k]) <= box + 1e-9)
    assert min_pair_distance(run) > s.protection.collision_distance_m
    assert summarize(run)["emergency_events"] == 3


def test_cluster_input_and_longer_horizon_params():
    s = three_crossing(1.0)
    design = design_sets(s)
    p = centralized_params(s, design)
    from companion.centralized import CentralizedSettings

    p20 = centralized_params(s, design, CentralizedSettings(horizon=20, time_limit_s=0.5))
    assert p.horizon == s.rhc.horizon and p20.horizon == 20 and p20.time_limit_s == 0.5
    x = np.zeros((3, 4))
    x[:, :2] = [v.position_m[:2] for v in s.vehicles]
    inp = centralized_input(s, p20, 0.4, x, members=np.array([2, 0]))
    assert inp.self_id == 3 and inp.neighbour_ids == (1,)
    assert inp.reference_m.shape == (21, 2)
    np.testing.assert_allclose(inp.x_neighbours, x[[0]])


@pytest.mark.xfail(
    strict=True,
    reason="centralized RHC with the paper's 1-norm cost stalls face to face in the head-on "
    "swap for N = 10..30 (a local minimum of the finite-horizon cost, not of decentralization); "
    "the decentralized scheme completes only thanks to the dead-lock recovery",
)
def test_head_on_swap_completes_with_longer_horizon():
    s = build([[0.0, 0.0], [14.0, 0.0]], [[14.0, 0.0], [0.0, 0.0]], duration_s=25.0)
    run = run_centralized(s, horizon=20)
    assert min_pair_distance(run) > s.protection.collision_distance_m
    assert summarize(run)["time_to_formation_s"] is not None
