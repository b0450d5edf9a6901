"""Scheme and in-process team: the collision-avoidance scenarios of issue 3.

Collisions are counted here from the simulated plant trajectories by a distance check written in
this file, independently of the controller and of companion.team's own summary.
"""

import itertools
from dataclasses import replace

import numpy as np
import pytest

from companion.scheme import Mode, PeerInfo, StepReason, VehicleScheme
from companion.team import run_team, summarize
from tests.scenarios import build


def min_pair_distance(run) -> float:
    """Smallest planar distance between any two vehicles over all plant sub-steps."""
    P = run.fine_pos_m[:, :, :2]
    best = np.inf
    for a, b in itertools.combinations(range(P.shape[1]), 2):
        best = min(best, float(np.min(np.hypot(*(P[:, a] - P[:, b]).T))))
    return best


def final_slot_errors(run) -> np.ndarray:
    s = run.scenario
    ref = s.formation.reference_at(run.t_s[-1])[:2]
    return np.linalg.norm(run.pos_m[-1, :, :2] - ref - s.formation.slots_m[:, :2], axis=1)


def test_two_vehicles_swap_head_on():
    s = build([[0.0, 0.0], [14.0, 0.0]], [[14.0, 0.0], [0.0, 0.0]], duration_s=45.0)
    run = run_team(s)
    d = min_pair_distance(run)
    assert d > s.protection.collision_distance_m, d
    # they got past each other and reached their slots
    assert np.all(final_slot_errors(run) < 0.5), final_slot_errors(run)
    assert summarize(run)["collisions"] == 0


@pytest.mark.slow
def test_four_vehicles_crossing_at_one_point():
    r = 12.0
    starts = [[r, 0.0], [0.0, r], [-r, 0.0], [0.0, -r]]
    targets = [[-r, 0.0], [0.0, -r], [r, 0.0], [0.0, r]]
    # symmetric: the decentralized scheme usually dead-locks in the middle, and the recovery
    # (outermost first, others holding) lets them through one after the other, which takes a
    # while; the dead-lock itself is asserted by the head-on test below.
    # Where the four converge, P_i(t) takes up to 0.1 s and more (three neighbours each), so with
    # the preset's 0.1 s wall-time limit the incumbent at the limit, and then the whole crossing,
    # depended on the machine's speed: 2 of 4 runs failed on one machine. A limit that never
    # binds makes the run deterministic; solve times are benchmarked, not tested.
    s = build(starts, targets, duration_s=120.0, rhc={"time_limit_s": 30.0})
    run = run_team(s)
    d = min_pair_distance(run)
    assert d > s.protection.collision_distance_m, d
    assert np.all(final_slot_errors(run) < 1.0), final_slot_errors(run)


def test_start_inside_each_others_protection_zone_is_emergency_without_collision():
    # 2.0 m apart: beyond the 0.91 m collision distance but well inside 2 x zone half-width,
    # and closing at 1 m/s: the local problems are infeasible and both vehicles stop.
    s = build(
        [[0.0, 0.0], [2.0, 0.0]],
        [[10.0, 0.0], [-10.0, 0.0]],
        velocities=[[0.5, 0.0], [-0.5, 0.0]],
        duration_s=6.0,
    )
    run = run_team(s)
    assert run.mode[0].tolist() == [1, 1]  # emergency from the first step
    assert min_pair_distance(run) > s.protection.collision_distance_m
    # each emergency stop stays inside its emergency region around r_e (8)
    box = s.limits.emergency_box_m
    for k in range(2):
        em = run.mode[:, k] == 1
        r_e = run.r_e_m[em, k]
        assert np.all(np.abs(run.pos_m[em, k, :2] - r_e) <= box + 1e-6)


def test_neighbour_in_emergency_is_predicted_as_stopping():
    s = build([[0.0, 0.0], [8.0, 0.0]], [[0.0, 0.0], [8.0, 0.0]], duration_s=1.0)
    sch = VehicleScheme(s, 0)
    x1 = np.array([0.0, 0.0, 0.0, 0.0])
    x2 = np.array([8.0, 0.0, -0.8, 0.0])
    r_e = np.array([8.0, 0.0])
    res = sch.step(0.0, x1, [PeerInfo(id=2, x=x2, emergency=True, r_e_pos_m=r_e)])
    assert res.reason is StepReason.FEASIBLE
    pred = res.plan.states_neighbours[0]
    # independent prediction: u = -K (x - r_e) rolled out with the model
    K, m = sch.design.controller.K, sch.design.model
    x = x2.copy()
    ref = np.concatenate([r_e, [0.0, 0.0]])
    for k in range(pred.shape[0]):
        np.testing.assert_allclose(pred[k], x, atol=1e-6)
        x = m.A @ x + m.B @ (-K @ (x - ref))
    assert np.all(np.abs(pred[:, :2] - r_e) <= s.limits.emergency_box_m + 1e-9)


def test_infeasible_step_switches_to_emergency_and_back():
    s = build([[0.0, 0.0], [3.0, 0.0]], [[0.0, 0.0], [3.0, 0.0]], duration_s=1.0)
    sch = VehicleScheme(s, 0)
    x = np.array([0.0, 0.0, 0.0, 0.0])
    close = PeerInfo(id=2, x=np.array([1.5, 0.0, 0.0, 0.0]))
    r1 = sch.step(0.0, x, [close])
    assert r1.mode is Mode.EMERGENCY and r1.reason is StepReason.INFEASIBLE
    np.testing.assert_allclose(r1.r_e_pos_m, x[:2])
    # emergency input is the LQR law around r_e (4): zero at rest on r_e
    np.testing.assert_allclose(r1.u, 0.0, atol=1e-12)
    far = PeerInfo(id=2, x=np.array([30.0, 0.0, 0.0, 0.0]))
    r2 = sch.step(0.2, x, [far])
    assert r2.mode is Mode.NOMINAL and r2.reason is StepReason.FEASIBLE


def test_time_out_without_feasible_point_means_emergency():
    s = build(
        [[0.0, 0.0], [10.0, 0.0], [5.0, 6.0]],
        [[10.0, 0.0], [0.0, 0.0], [5.0, -6.0]],
        duration_s=2.0,
        rhc={"time_limit_s": 1e-6},
    )
    run = run_team(s)
    assert set(r for row in run.reason for r in row) <= {"timeout", "feasible"}
    assert "timeout" in {r for row in run.reason for r in row}
    summ = summarize(run)
    assert summ["deadline_misses"] > 0 and summ["collisions"] == 0


def test_nan_state_is_handled_as_emergency():
    s = build([[0.0, 0.0], [8.0, 0.0]], [[0.0, 0.0], [8.0, 0.0]], duration_s=1.0)
    sch = VehicleScheme(s, 0)
    ok = sch.step(0.0, np.array([0.0, 0.0, 0.5, 0.0]), [])
    assert ok.mode is Mode.NOMINAL
    bad = sch.step(0.2, np.array([np.nan, 0.0, 0.5, 0.0]), [])
    assert bad.reason is StepReason.BAD_STATE and bad.mode is Mode.EMERGENCY
    assert np.all(np.isfinite(bad.u))


def test_stale_peer_becomes_an_obstacle_not_a_neighbour():
    s = build([[0.0, 0.0], [8.0, 0.0]], [[0.0, 0.0], [8.0, 0.0]], duration_s=1.0)
    sch = VehicleScheme(s, 0)
    silent = PeerInfo(id=2, x=np.array([8.0, 0.0, 0.0, 0.0]), stale=True, age_s=2.0)
    res = sch.step(0.0, np.array([0.0, 0.0, 0.0, 0.0]), [silent])
    assert res.neighbours == () and res.stale_peers == (2,)
    # the plan keeps out of everything the silent peer can have reached
    reach = s.limits.v_emergency_m_s * 2.0
    hw = sch.design.zone.half_width_m
    if res.plan is not None and res.plan.feasible:
        gap = 8.0 - reach - 2 * hw - res.plan.states_self[:, 0]
        assert np.all(gap >= -1e-6)


def _tangled_pair():
    """Two vehicles at rest 0.85 x 2 hw apart (zones overlapping, 4-5 collision distances
    apart), each with its slot 10 m away on its own side."""
    probe = VehicleScheme(build([[0.0, 0.0], [30.0, 0.0]], [[0.0, 0.0], [30.0, 0.0]]), 0)
    d = 0.85 * 2 * probe.params.zone_half_width_m
    s = build([[0.0, 0.0], [d, 0.0]], [[-10.0, 0.0], [d + 10.0, 0.0]], duration_s=40.0)
    assert d > 3 * s.protection.collision_distance_m
    return s, d


def test_emergency_neighbours_with_overlapping_zones_untangle_one_at_a_time():
    # two emergency stops can end closer than 2 hw; against each other (16a) is then
    # infeasible for ever and both stood still (liveness benchmark, 6-vehicle run 87: 60 s).
    # The lower id plans against the other as a box at the current separation; the other
    # keeps (16a) and waits in emergency.
    s, d = _tangled_pair()
    one, two = VehicleScheme(s, 0), VehicleScheme(s, 1)
    x1, x2 = np.zeros(4), np.array([d, 0.0, 0.0, 0.0])
    peer = {1: PeerInfo(id=1, x=x1), 2: PeerInfo(id=2, x=x2)}
    assert one.step(0.0, x1, [peer[2]]).mode is Mode.EMERGENCY  # both nominal: (16a) fails
    assert two.step(0.0, x2, [peer[1]]).mode is Mode.EMERGENCY
    em1 = PeerInfo(id=1, x=x1, emergency=True, r_e_pos_m=x1[:2])
    em2 = PeerInfo(id=2, x=x2, emergency=True, r_e_pos_m=x2[:2])
    r1 = one.step(0.2, x1, [em2])
    assert r1.mode is Mode.NOMINAL and r1.neighbours == ()
    # never closer to the other's stop than now (infinity norm, as the zones)
    gap = np.max(np.abs(r1.plan.states_self[:, :2] - x2[:2]), axis=1)
    assert np.all(gap >= d - 1e-2), gap
    assert two.step(0.2, x2, [em1]).mode is Mode.EMERGENCY  # the higher id waits ...
    r2 = two.step(0.4, x2, [PeerInfo(id=1, x=x1)])
    assert r2.mode is Mode.EMERGENCY  # ... also once the other is nominal, until 2 hw apart


def test_a_tangled_pair_separates_and_reaches_its_slots_by_the_scheme_alone():
    # without the dead-lock recovery (whose turns, one at a time, freed a pair like this but
    # not run 87's row of three in time): the tangle itself must not be a dead-lock
    s, _ = _tangled_pair()
    s = replace(s, rhc=replace(s.rhc, deadlock_recovery=False))
    run = run_team(s)
    assert run.mode[0].tolist() == [1, 1]
    summ = summarize(run)
    assert summ["time_to_formation_s"] is not None, final_slot_errors(run)
    assert min_pair_distance(run) > s.protection.collision_distance_m


def _pair_in_a_column():
    """The tangled pair of :func:`_tangled_pair`, but both slots beyond vehicle 2: vehicle 1's
    way to its slot leads through vehicle 2's zone."""
    _, d = _tangled_pair()
    s = build([[0.0, 0.0], [d, 0.0]], [[d + 10.0, 0.0], [d + 20.0, 0.0]], duration_s=40.0)
    return s, d


def test_a_nominal_vehicle_inside_an_emergency_neighbours_zone_moves_apart_first():
    # rule 12 (docs/LIVENESS.md): the nominal one of an overlapping pair boxes the other (rule
    # 11), but the other keeps (16a) and waits until the two are 2 hw apart; with its slot
    # beyond the other, the 1-norm cost gave the nominal one no reason to move away, and it
    # stood still, feasible, for ever (6-vehicle run 142: a nominal vehicle inside a tangle of
    # four in emergency, 60 s). Its aim now takes it out of the zone first.
    s, d = _pair_in_a_column()
    one = VehicleScheme(s, 0)
    two_hw = 2 * one.params.zone_half_width_m
    x2 = np.array([d, 0.0, 0.0, 0.0])
    em2 = PeerInfo(id=2, x=x2, emergency=True, r_e_pos_m=x2[:2])
    x1, gaps = np.zeros(4), []
    for k in range(25):  # 5 s
        r = one.step(0.2 * k, x1, [em2])
        assert r.mode is Mode.NOMINAL
        gap = np.max(np.abs(r.plan.states_self[:, :2] - x2[:2]), axis=1)
        now = float(np.max(np.abs(x1[:2] - x2[:2])))
        assert np.all(gap >= min(now, two_hw) - 1e-2)  # never closer than now, or 2 hw (rule 11)
        x1 = np.array(r.plan.states_self[1], dtype=float)
        gaps.append(float(np.max(np.abs(x1[:2] - x2[:2]))))
    assert max(gaps) >= two_hw, gaps  # out of the zone: the other's (16a) can hold again


def test_a_pair_in_a_column_untangles_and_reaches_its_slots_by_the_scheme_alone():
    s, _ = _pair_in_a_column()
    s = replace(s, rhc=replace(s.rhc, deadlock_recovery=False))
    run = run_team(s)
    assert run.mode[0].tolist() == [1, 1]
    summ = summarize(run)
    assert summ["time_to_formation_s"] is not None, final_slot_errors(run)
    assert min_pair_distance(run) > s.protection.collision_distance_m


@pytest.mark.parametrize("seed", [0, 1])
def test_team_run_is_deterministic_for_a_seed(seed):
    s = build(
        [[0.0, 0.0], [10.0, 0.0]],
        [[10.0, 2.0], [0.0, -2.0]],
        duration_s=4.0,
        sim={"position_noise": 0.01, "wind_gust": 0.05},
    )
    a, b = run_team(s, seed=seed), run_team(s, seed=seed)
    np.testing.assert_array_equal(a.fine_pos_m, b.fine_pos_m)


def test_head_on_dead_locks_without_recovery_and_completes_with_it():
    starts, targets = [[0.0, 0.0], [14.0, 0.0]], [[14.0, 0.0], [0.0, 0.0]]
    stuck = run_team(build(starts, targets, duration_s=45.0, rhc={"deadlock_recovery": False}))
    freed = run_team(build(starts, targets, duration_s=45.0))
    assert summarize(stuck)["time_to_formation_s"] is None
    assert np.all(final_slot_errors(stuck) > 5.0)  # still facing each other
    summ = summarize(freed)
    assert summ["time_to_formation_s"] is not None and summ["deadlock_recoveries"] >= 1
    assert min_pair_distance(freed) > freed.scenario.protection.collision_distance_m


def test_measured_speed_just_outside_xi_v_is_projected_far_outside_is_emergency():
    s = build([[0.0, 0.0], [20.0, 0.0]], [[0.0, 0.0], [20.0, 0.0]], duration_s=1.0)
    sch = VehicleScheme(s, 0)
    bound = float(sch.design.xi_v.box_bound_m_s[0])
    r1 = sch.step(0.0, np.array([0.0, 0.0, 1.01 * bound, 0.0]), [])
    assert r1.reason is StepReason.FEASIBLE and sch.velocity_projections == 1
    # the plan keeps the planning margin inside Xi_v from k = 1 on
    H, h = sch.design.xi_v.H, sch.design.xi_v.h
    margin = sch.params.xi_v_plan_margin
    assert np.all(r1.plan.states_self[1:, 2:] @ H.T <= (1 - margin) * h + 1e-7)
    r2 = VehicleScheme(s, 0).step(0.0, np.array([0.0, 0.0, 1.05 * bound, 0.0]), [])
    assert r2.reason is StepReason.INFEASIBLE and r2.mode is Mode.EMERGENCY
