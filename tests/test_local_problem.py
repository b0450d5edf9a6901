"""Tests of the local MILP P_i(t) (16), (19)-(22): real HiGHS, cvxpy reference, paper numbers."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from companion.config import DEFAULT_CONFIG, load_scenario
from companion.local_problem import (
    LocalInput,
    LocalProblem,
    LocalProblemCache,
    SolveStatus,
    right_of_way_side,
)
from companion.local_problem_cvxpy import solve_reference
from companion.model import double_integrator
from tools.bench_milp import paper_instances, paper_params

N_AX = 2
PARAMS = paper_params(time_limit_s=float("inf"), mip_rel_gap=0.0)
HW = PARAMS.zone_half_width_m
TS = PARAMS.model.period_s
A, B = PARAMS.model.A, PARAMS.model.B


def make_input(
    x_self,
    x_nb=(),
    emergency=None,
    r_e=None,
    slot_self=(0.0, 0.0),
    slot_nb=None,
    ref0=(0.0, 0.0),
    ref_vel=(0.0, 0.0),
    obstacles=(),
    ids=None,
    relax=False,
) -> LocalInput:
    x_nb = np.asarray(x_nb, dtype=float).reshape(-1, 2 * N_AX)
    k = x_nb.shape[0]
    N = PARAMS.horizon
    ref_vel = np.asarray(ref_vel, dtype=float)
    ref = np.asarray(ref0, dtype=float) + ref_vel * TS * np.arange(N + 1)[:, None]
    return LocalInput(
        x_self=np.asarray(x_self, dtype=float),
        x_neighbours=x_nb,
        neighbour_emergency=np.zeros(k, bool) if emergency is None else np.asarray(emergency),
        neighbour_r_e=np.zeros((k, 2 * N_AX)) if r_e is None else np.asarray(r_e, dtype=float),
        self_id=1 if ids is None else ids[0],
        neighbour_ids=tuple(range(2, 2 + k)) if ids is None else tuple(ids[1:]),
        slot_self_m=np.asarray(slot_self, dtype=float),
        slot_neighbours_m=np.zeros((k, N_AX)) if slot_nb is None else np.asarray(slot_nb, float),
        reference_m=ref,
        reference_velocity_m_s=ref_vel,
        obstacles=np.asarray(obstacles, dtype=float).reshape(-1, 2, N_AX),
        relax_xi_v=relax,
    )


def inf_dist(p, q) -> float:
    """Independent check: Chebyshev distance between two points."""
    return float(max(abs(p[0] - q[0]), abs(p[1] - q[1])))


def lqr_gain_independent() -> np.ndarray:
    """K of (4) from the config's weights, computed here (not by the code under test)."""
    e = load_scenario(DEFAULT_CONFIG).emergency
    Q = np.diag([e.q_pos] * N_AX + [e.q_vel] * N_AX)
    R = e.r * np.eye(N_AX)
    P = solve_discrete_are(A, B, Q, R)
    return np.linalg.inv(R + B.T @ P @ B) @ (B.T @ P @ A)


def check_plan_dynamics(res, x0) -> None:
    """States of the plan follow x+ = A x + B u from the measured state (16e)."""
    x = np.array(x0, dtype=float)
    assert np.allclose(res.states_self[0], x, atol=1e-7)
    for k, u in enumerate(res.inputs_self):
        x = A @ x + B @ u
        assert np.allclose(res.states_self[k + 1], x, atol=1e-5)
    assert np.all(np.abs(res.inputs_self) <= PARAMS.a_nominal_m_s2 + 1e-6)  # (2)
    # Xi_v (16c): H v <= h at every step
    assert np.all(res.states_self[:, 2:] @ PARAMS.xi_v_H.T <= PARAMS.xi_v_h + 1e-6)


# ----------------------------------------------------------------------------------- scenarios


def test_head_on_swap_keeps_zone_separation():
    """Two vehicles swap places head-on; every plan keeps |p_i - p_j|_inf >= 2 hw (16a)."""
    cache = LocalProblemCache(PARAMS)
    K = lqr_gain_independent()
    xa = np.array([0.0, 0.0, 1.0, 0.0])
    xb = np.array([10.0, 0.0, -1.0, 0.0])
    goal_a, goal_b = np.array([10.0, 0.0]), np.array([0.0, 0.0])
    feasible_steps = 0
    closest_plan = np.inf
    r_e = {"a": None, "b": None}
    for _ in range(110):
        ra = cache.solve(make_input(xa, [xb], slot_self=goal_a, slot_nb=[goal_b], ids=(1, 2)))
        rb = cache.solve(make_input(xb, [xa], slot_self=goal_b, slot_nb=[goal_a], ids=(2, 1)))
        ua = ub = None
        for res, x0, who in ((ra, xa, "a"), (rb, xb, "b")):
            if res.feasible:
                feasible_steps += 1
                check_plan_dynamics(res, x0)
                for k in range(1, PARAMS.horizon + 1):
                    d = inf_dist(res.states_self[k], res.states_neighbours[0, k])
                    closest_plan = min(closest_plan, d)
                    assert d >= 2 * HW - 1e-6
                r_e[who] = None
                u = res.u0
            else:  # emergency (18) from the first infeasible time
                if r_e[who] is None:
                    r_e[who] = np.concatenate([x0[:2], [0.0, 0.0]])
                u = -K @ (x0 - r_e[who])
            if who == "a":
                ua = u
            else:
                ub = u
        xa, xb = A @ xa + B @ ua, A @ xb + B @ ub
        assert inf_dist(xa, xb) >= 0.9144  # never a collision in closed loop
    assert feasible_steps >= 150
    assert closest_plan < 2 * HW + PARAMS.d_safe_m + 1.0  # they did come close
    # N = 10 with a_nom = 0.61 m/s^2 cannot see the pay-off of a 4.2 m side step: the pair stops
    # nose to nose (the paper's dead-lock, case iii; recovery is recovery.py's job)
    assert xa[0] < xb[0]


def test_neighbour_in_emergency_predicted_as_stopping():
    x_nb = np.array([8.0, 3.0, 0.6, -0.3])
    r_e = np.array([8.0, 3.0, 0.0, 0.0])  # p(t_e) = now, velocity reference 0 (5)
    inp = make_input([0.0, 0.0, 0.0, 0.0], [x_nb], emergency=[True], r_e=[r_e])
    res = LocalProblem(PARAMS, 1, 0).solve(inp)
    assert res.feasible
    K = lqr_gain_independent()
    x = x_nb.copy()
    pred = res.states_neighbours[0]
    for k in range(PARAMS.horizon):
        u = -K @ (x - r_e)
        assert np.allclose(res.inputs_neighbours[0, k], u, atol=1e-9)
        x = A @ x + B @ u
        assert np.allclose(pred[k + 1], x, atol=1e-9)
    speeds = np.linalg.norm(pred[:, 2:], axis=1)
    assert speeds[-1] < 0.5 * speeds[0]  # stopping
    assert np.all(np.max(np.abs(pred[:, :2] - r_e[:2]), axis=1) <= 1.524)  # emergency box (8)


def test_infeasible_overlap_and_speed():
    overl = make_input([0.0, 0.0, 0.0, 0.0], [[1.0, 0.5, 0.0, 0.0]])
    too_fast = make_input([0.0, 0.0, 1.6, 0.0], [[20.0, 0.0, 0.0, 0.0]])  # outside Xi_v (16c)
    for inp in (overl, too_fast):
        res = LocalProblem(PARAMS, 1, 0).solve(inp)
        assert res.status is SolveStatus.INFEASIBLE
        assert not res.feasible and res.u0 is None and res.states_self is None
        assert solve_reference(PARAMS, inp)[0] is SolveStatus.INFEASIBLE
    # the same fast start is fine with the hybrid speed relaxation (V-A)
    relaxed = dataclasses.replace(too_fast, relax_xi_v=True)
    assert LocalProblem(PARAMS, 1, 0).solve(relaxed).feasible


def test_tiny_time_limit_never_crashes():
    insts = paper_instances(12, seed=3, duration_s=8.0)
    seen = set()
    for tl in (1e-7, 1e-4, 2e-3):
        prob = LocalProblem(dataclasses.replace(PARAMS, time_limit_s=tl), 2, 2)
        for inp in insts:
            res = prob.solve(inp)
            seen.add(res.status)
            assert res.status in (
                SolveStatus.OPTIMAL,
                SolveStatus.FEASIBLE,
                SolveStatus.TIMEOUT,
                SolveStatus.INFEASIBLE,
            )
            if res.status is SolveStatus.FEASIBLE:
                assert res.u0 is not None and res.stats.mip_gap >= 0.0
                assert not np.isnan(res.stats.mip_gap)
            if res.status is SolveStatus.TIMEOUT:
                assert res.u0 is None and not res.feasible
    assert SolveStatus.TIMEOUT in seen or SolveStatus.FEASIBLE in seen


@pytest.mark.parametrize("lp_dive", [True, False])
def test_warm_start_same_objective(lp_dive):
    params = dataclasses.replace(PARAMS, lp_dive=lp_dive)
    prob = LocalProblem(params, 2, 2)
    cold_prob = LocalProblem(params, 2, 2)
    n_cmp = 0
    any_warm = False
    for inp in paper_instances(8, seed=5, duration_s=8.0):
        prev = prob.solve(inp)
        for _ in range(3):
            if not prev.feasible:
                break
            x_s = A @ inp.x_self + B @ prev.u0
            x_n = np.array(
                [
                    A @ x + B @ u
                    for x, u in zip(inp.x_neighbours, prev.inputs_neighbours[:, 0], strict=True)
                ]
            )
            inp = dataclasses.replace(
                inp,
                x_self=x_s,
                x_neighbours=x_n,
                reference_m=inp.reference_m + TS * inp.reference_velocity_m_s,
            )
            warm = prob.solve(inp, warm_start=prev)
            cold = cold_prob.solve(inp)
            assert warm.status == cold.status
            if cold.feasible:
                n_cmp += 1
                assert warm.objective == pytest.approx(cold.objective, rel=1e-6, abs=1e-7)
            any_warm |= warm.stats.warm_started
            prev = cold
    assert n_cmp >= 5
    if not lp_dive:
        assert any_warm  # the MIP start was offered to HiGHS


def test_malformed_input_raises():
    prob = LocalProblem(PARAMS, 1, 0)
    good = make_input([0.0, 0.0, 0.0, 0.0], [[10.0, 0.0, 0.0, 0.0]])
    assert prob.solve(good).feasible
    with pytest.raises(ValueError):
        prob.solve(dataclasses.replace(good, x_self=np.array([np.nan, 0.0, 0.0, 0.0])))
    with pytest.raises(ValueError):
        prob.solve(dataclasses.replace(good, x_neighbours=np.array([[np.inf, 0.0, 0.0, 0.0]])))
    with pytest.raises(ValueError):
        prob.solve(dataclasses.replace(good, x_self=np.zeros(3)))
    with pytest.raises(ValueError):
        prob.solve(dataclasses.replace(good, reference_m=np.zeros((3, 2))))
    with pytest.raises(ValueError):
        prob.solve(dataclasses.replace(good, neighbour_ids=(1,)))  # same as self_id
    with pytest.raises(ValueError):  # structure mismatch
        LocalProblem(PARAMS, 2, 0).solve(good)


def test_obstacle_avoidance_closed_loop():
    """Plan and closed loop stay outside the obstacle box enlarged by the margin."""
    m = PARAMS.obstacle_margin_m
    box = np.array([[4.0, -0.5], [7.0, 0.5]])  # the straight line to the goal clips its margin
    prob = LocalProblem(PARAMS, 0, 1)
    x = np.array([0.0, 2.0, 0.0, 0.0])
    goal = np.array([12.0, 2.0])
    went_round = False

    def outside(p) -> bool:
        return bool(
            p[0] >= box[1, 0] + m - 1e-6
            or p[0] <= box[0, 0] - m + 1e-6
            or p[1] >= box[1, 1] + m - 1e-6
            or p[1] <= box[0, 1] - m + 1e-6
        )

    for _ in range(120):
        res = prob.solve(make_input(x, slot_self=goal, obstacles=[box]))
        assert res.feasible
        check_plan_dynamics(res, x)
        assert all(outside(p) for p in res.states_self[1:, :2])
        x = A @ x + B @ res.u0
        assert outside(x[:2])
        went_round |= x[1] >= box[1, 1] + m - 1e-6 and box[0, 0] - m < x[0] < box[1, 0] + m
    assert went_round and np.linalg.norm(x[:2] - goal) < 1.0


def test_model_built_once_and_reused():
    cache = LocalProblemCache(PARAMS)
    p1 = cache.get(2, 2)
    assert cache.get(2, 2) is p1
    builds = LocalProblem.n_builds_total
    insts = paper_instances(10, seed=7, duration_s=8.0)
    for i, inp in enumerate(insts):
        em = np.array([i % 2 == 0, i % 3 == 0])
        inp = dataclasses.replace(inp, neighbour_emergency=em, relax_xi_v=(i % 4 == 0))
        cache.solve(inp)
    assert LocalProblem.n_builds_total == builds
    assert len(cache) == 1 and p1.n_builds == 1 and p1.n_solves == len(insts)


def test_right_of_way_rule_symmetric():
    rng = np.random.default_rng(0)
    for _ in range(200):
        xa, xb = rng.normal(0, 5, 4), rng.normal(0, 5, 4)
        a1, s1 = right_of_way_side(3, xa, 7, xb, 2)
        a2, s2 = right_of_way_side(7, xb, 3, xa, 2)
        assert a1 == a2 and s1 == -s2  # both vehicles agree on the geometry


def test_right_of_way_ignores_a_closing_speed_below_the_threshold():
    # a pair in formation, 7 (behind-right) and 3 (ahead-left), separated north: peers' speeds
    # come in 1 cm/s steps, so 3 can look 4 mm/s slower than 7 without anything happening
    x3 = np.array([6.096, -3.81, 0.91, 0.0])
    x7 = np.array([0.0, 0.0, 0.9144, 0.0])
    side = right_of_way_side(3, x3, 7, x7, 2, min_closing_m_s=0.1)
    assert side == (0, 1)  # the side that separates them now: 3 north of 7
    assert right_of_way_side(3, x3, 7, x7, 2) == (1, -1)  # no threshold: 3 to the west
    # a real encounter, closing at 1 m/s head-on: each to its right (3 west of 7 when 7 comes
    # from the south), the threshold does not change it
    x3h = np.array([10.0, 0.0, -0.5, 0.0])
    x7h = np.array([0.0, 0.0, 0.5, 0.0])
    assert right_of_way_side(3, x3h, 7, x7h, 2, 0.1) == right_of_way_side(3, x3h, 7, x7h, 2)
    assert right_of_way_side(3, x3h, 7, x7h, 2, 0.1)[0] == 1


def test_formation_instance_with_quantized_peer_speeds_pays_no_right_of_way():
    """Vehicle 4 in the paper's triangle, its neighbours 2 and 5 as received in launch (speed
    rounded to 1 cm/s): the plan keeps the formation's sides, so the optimum costs about what
    the exact instance costs (it paid 20 non-preferred binaries x 0.05 before the threshold)."""
    exact = make_input(
        [64.008, 0.0, 0.9144, 0.0],
        [[70.104, -3.81, 0.9144, 0.0], [70.104, 3.81, 0.9144, 0.0]],
        slot_self=(0.0, 0.0),
        slot_nb=[[6.096, -3.81], [6.096, 3.81]],
        ref0=(64.008, 0.0),
        ref_vel=(0.9144, 0.0),
        ids=(4, 2, 5),
    )
    rounded = dataclasses.replace(
        exact, x_neighbours=exact.x_neighbours.copy() * [1, 1, 0, 1] + [0, 0, 0.91, 0]
    )
    params = dataclasses.replace(PARAMS, right_of_way_min_closing_m_s=0.02)  # as in a companion
    prob = LocalProblemCache(params)
    r_exact, r_rounded = prob.solve(exact), prob.solve(rounded)
    assert r_exact.feasible and r_rounded.feasible
    assert r_exact.objective < 0.05
    # the 4.4 mm/s drift costs formation keeping and inputs, a few hundredths, no more
    assert r_rounded.objective < r_exact.objective + 0.2, (r_exact.objective, r_rounded.objective)
    status, obj, _ = solve_reference(params, rounded)
    assert status is SolveStatus.OPTIMAL and obj == pytest.approx(r_rounded.objective, rel=1e-6)


def _braking_at_obstacle(past_m: float, who: str) -> LocalInput:
    """A vehicle flying north at v = 5 a Ts towards an obstacle: full braking (a_nom, five
    steps, exact for the discrete model) stops it ``past_m`` beyond its margin. ``who`` is
    "neighbour" (the other vehicle is 15 m east, far from everything) or "self"."""
    a, ts, m = PARAMS.a_nominal_m_s2, TS, PARAMS.obstacle_margin_m
    v = 5 * a * ts
    stop = v * v / (2 * a)  # the braking distance, independently of the code under test
    obstacle = [[3.0, -2.0], [7.0, 2.0]]
    p0 = 3.0 - m - stop + past_m
    near = [p0, 0.0, v, 0.0]
    far = [p0, 15.0, 0.0, 0.0]
    x_self, x_nb = (far, [near]) if who == "neighbour" else (near, [far])
    return make_input(x_self, x_nb, slot_nb=[[0.0, 0.0]], obstacles=[obstacle])


def test_a_neighbour_may_graze_an_obstacle_margin_by_the_tolerance_the_own_vehicle_not():
    tol = 0.01
    exact = LocalProblemCache(dataclasses.replace(PARAMS, neighbour_obstacle_tolerance_m=0.0))
    loose = LocalProblemCache(dataclasses.replace(PARAMS, neighbour_obstacle_tolerance_m=tol))
    cases = [
        ("neighbour", -0.005, exact, SolveStatus.OPTIMAL),  # stops 5 mm short: fine
        ("neighbour", 0.005, exact, SolveStatus.INFEASIBLE),  # 5 mm past, no tolerance
        ("neighbour", 0.005, loose, SolveStatus.OPTIMAL),  # rounded peer data: tolerated
        ("neighbour", 0.015, loose, SolveStatus.INFEASIBLE),  # beyond the tolerance
        ("self", 0.005, loose, SolveStatus.INFEASIBLE),  # the own rows stay exact
    ]
    for who, past, cache, want in cases:
        inp = _braking_at_obstacle(past, who)
        res = cache.solve(inp)
        assert res.status is want, (who, past, cache.params.neighbour_obstacle_tolerance_m)
        ref_status, ref_obj, _ = solve_reference(cache.params, inp)
        assert ref_status is want
        if want is SolveStatus.OPTIMAL:
            assert res.objective == pytest.approx(ref_obj, rel=1e-6)


# ----------------------------------------------------------------------- reference cross-check


def random_instances(n: int, seed: int) -> list[tuple[LocalInput, bool]]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        k = int(rng.integers(0, 3))
        o = int(rng.integers(0, 3))
        p = rng.uniform(-7, 7, (k + 1, 2))
        v = rng.uniform(-1.35, 1.35, (k + 1, 2))
        x = np.hstack([p, v])
        em = rng.random(k) < 0.3
        r_e = np.hstack([p[1:] + rng.normal(0, 0.3, (k, 2)), np.zeros((k, 2))])
        lo = rng.uniform(-12, 12, (o, 2))
        obstacles = np.stack([lo, lo + rng.uniform(0.5, 4, (o, 2))], axis=1)
        inp = make_input(
            x[0],
            x[1:],
            emergency=em,
            r_e=r_e,
            slot_self=rng.uniform(-5, 5, 2),
            slot_nb=rng.uniform(-5, 5, (k, 2)),
            ref0=rng.uniform(-3, 3, 2),
            ref_vel=rng.uniform(-0.6, 0.6, 2),
            obstacles=obstacles,
            ids=tuple(int(j) for j in rng.permutation(10)[: k + 1] + 1),
            relax=bool(rng.random() < 0.2),
        )
        out.append((inp, bool(rng.random() < 0.7)))
    return out


def test_cross_check_against_cvxpy_reference():
    """60 seeded instances, each solver path: same verdict, same optimum within 1e-6 relative."""
    variants = [
        PARAMS,
        dataclasses.replace(PARAMS, right_of_way=False),
        dataclasses.replace(PARAMS, lp_dive=False),  # HiGHS branch and bound only
        dataclasses.replace(PARAMS, max_bnb_lps=1),  # dive, then HiGHS MIP from the incumbent
    ]
    caches = [LocalProblemCache(p) for p in variants]
    n_feas = n_inf = n_em = 0
    for i, (inp, _) in enumerate(random_instances(60, seed=11)):
        cache = caches[i % len(caches)]
        res = cache.solve(inp)
        status, obj, u0 = solve_reference(cache.params, inp)
        assert res.status is status, (i, res.status, status)
        n_em += bool(np.any(inp.neighbour_emergency))
        if status is SolveStatus.OPTIMAL:
            n_feas += 1
            assert res.objective == pytest.approx(obj, rel=1e-6, abs=1e-6), i
        else:
            n_inf += 1
    assert n_feas >= 15 and n_inf >= 5 and n_em >= 10, (n_feas, n_inf, n_em)


def test_cross_check_with_the_braking_terminal_set():
    """terminal_set on (docs/LIVENESS.md, section 4): same verdict and optimum as the cvxpy
    reference on the seeded instances, and the set changes some of them (it binds)."""
    on = dataclasses.replace(PARAMS, terminal_set=True)
    variants = [on, dataclasses.replace(on, prune=False), dataclasses.replace(on, lp_dive=False)]
    caches = [LocalProblemCache(p) for p in variants]
    plain = LocalProblemCache(dataclasses.replace(PARAMS, terminal_set=False))
    n_feas = n_changed = 0
    for i, (inp, _) in enumerate(random_instances(45, seed=11)):
        cache = caches[i % len(caches)]
        res = cache.solve(inp)
        status, obj, _ = solve_reference(cache.params, inp)
        assert res.status is status, (i, res.status, status)
        if status is SolveStatus.OPTIMAL:
            n_feas += 1
            assert res.objective == pytest.approx(obj, rel=1e-6, abs=1e-6), i
        ref = plain.solve(inp)
        n_changed += ref.status is not res.status or (
            res.feasible and abs(ref.objective - res.objective) > 1e-6 * (1 + abs(obj))
        )
    assert n_feas >= 10 and n_changed >= 1, (n_feas, n_changed)


def test_three_dimensional_cross_check():
    """n_axes = 3: 6 binaries per pair per step; same optimum as the reference."""
    model = double_integrator(TS, 3)
    k_p, k_v = PARAMS.K_emergency[0, 0], PARAMS.K_emergency[0, 2]  # per-axis LQR gain
    params = dataclasses.replace(
        PARAMS,
        model=model,
        xi_v_H=np.vstack([np.eye(3), -np.eye(3)]),
        xi_v_h=np.full(6, 1.3),
        K_emergency=np.hstack([np.eye(3) * k_p, np.eye(3) * k_v]),
    )
    rng = np.random.default_rng(4)
    cache = LocalProblemCache(params)
    statuses = set()
    for _ in range(6):
        x = np.hstack([rng.uniform(-5, 5, (3, 3)), rng.uniform(-1.2, 1.2, (3, 3))])
        inp = LocalInput(
            x_self=x[0],
            x_neighbours=x[1:],
            neighbour_emergency=np.array([False, rng.random() < 0.5]),
            neighbour_r_e=np.hstack([x[1:, :3], np.zeros((2, 3))]),
            self_id=1,
            neighbour_ids=(2, 3),
            slot_self_m=rng.uniform(-4, 4, 3),
            slot_neighbours_m=rng.uniform(-4, 4, (2, 3)),
            reference_m=np.zeros((params.horizon + 1, 3)),
            reference_velocity_m_s=np.zeros(3),
            obstacles=np.array([[[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]]),
        )
        res = cache.solve(inp)
        status, obj, _ = solve_reference(params, inp)
        statuses.add(status)
        assert res.status is status
        if res.feasible:
            assert res.objective == pytest.approx(obj, rel=1e-6, abs=1e-6)
            assert res.binaries_pairs.shape[-1] == 6
            for k in range(1, params.horizon + 1):
                for j in range(2):
                    d = np.max(np.abs(res.states_self[k, :3] - res.states_neighbours[j, k, :3]))
                    assert d >= 2 * HW - 1e-6
    assert SolveStatus.OPTIMAL in statuses


def test_pruning_and_dive_never_change_the_optimum():
    """Pruned + dive + own B&B against every binary free in plain HiGHS, closing pairs."""
    fast = LocalProblem(PARAMS, 2, 1)
    plain = LocalProblem(dataclasses.replace(PARAMS, prune=False, lp_dive=False), 2, 1)
    rng = np.random.default_rng(21)
    n_cmp = 0
    for _ in range(60):
        p = np.array([[0.0, 0.0], *rng.uniform(-9, 9, (2, 2))])
        v = np.clip(-0.4 * p + rng.normal(0, 0.3, (3, 2)), -1.25, 1.25)  # closing on self
        v[0] = rng.uniform(-1.0, 1.0, 2)
        x = np.hstack([p, v])
        lo = rng.uniform(-10, 10, 2)
        inp = make_input(
            x[0],
            x[1:],
            slot_self=rng.uniform(-6, 6, 2),
            slot_nb=rng.uniform(-6, 6, (2, 2)),
            obstacles=[[lo, lo + 2.0]],
            ids=(5, 2, 9),
        )
        ra, rb = fast.solve(inp), plain.solve(inp)
        assert ra.status is rb.status
        if ra.feasible:
            n_cmp += 1
            assert ra.objective == pytest.approx(rb.objective, rel=1e-7, abs=1e-7)
    assert n_cmp >= 12


def test_time_limit_is_per_solve_not_cumulative():
    """HiGHS's clock accumulates over runs of one model; the limit must apply per solve."""
    prob = LocalProblem(dataclasses.replace(PARAMS, time_limit_s=0.05), 1, 0)
    inp = make_input([0.0, 0.0, 0.5, 0.0], [[0.0, 9.0, 0.0, 0.0]], slot_self=(3.0, 0.0))
    statuses = [prob.solve(inp).status for _ in range(80)]  # > 0.05 s of solver time in total
    assert statuses.count(SolveStatus.OPTIMAL) >= 78, statuses


def test_time_limit_does_not_grow_over_solves():
    """Measured on HiGHS 1.16: time_limit is per run(); an offset by the accumulated run time
    (getRunTime) would let each later solve run longer (a real-time bug); check it does not."""
    params = dataclasses.replace(PARAMS, lp_dive=False, highs_heuristics=True, time_limit_s=0.01)
    prob = LocalProblem(params, 2, 2)
    inp = make_input(
        [33.08, 3.84, 0.91, -0.03],
        [[27.78, 0.54, 1.26, -0.01], [26.81, 7.63, 0.94, 0.03]],
        slot_self=(6.096, 3.81),
        slot_nb=[(12.192, 0.0), (0.0, 7.62)],
        ref0=(26.88, 0.0),
        ref_vel=(0.914, 0.0),
        obstacles=[[[3.05, -14.02], [7.32, -11.58]], [[4.88, 11.58], [9.14, 14.02]]],
        ids=(5, 3, 6),
    )
    unlimited = LocalProblem(dataclasses.replace(params, time_limit_s=float("inf")), 2, 2)
    assert unlimited.solve(inp).stats.solve_time_s > 0.03  # hard enough to hit the limit
    times = [prob.solve(inp).stats.solve_time_s for _ in range(12)]
    assert max(times) < 0.06, times


def test_warm_start_with_every_binary_pruned_never_times_out_later():
    """Regression: a far neighbour in emergency prunes every binary; warm-started solves of such
    an instance must keep solving after the solver clock has passed the time limit."""
    # the limit is 50 times what the LP needs on an idle machine, so that a busy machine still
    # solves each run within it; the accumulated clock passes it after enough solves
    limit = 0.05
    params = dataclasses.replace(PARAMS, time_limit_s=limit)
    prob = LocalProblem(params, 1, 0)
    inp = make_input([4.6, 4.9, 0.6, 1.1], [[9.3, -0.2, -0.3, -0.2]], slot_self=(14.0, 0.0))
    inp = dataclasses.replace(
        inp,
        neighbour_emergency=np.array([True]),
        neighbour_r_e=np.array([[9.4, -0.1, 0.0, 0.0]]),
    )
    first = prob.solve(inp)
    assert first.feasible and first.stats.n_binaries_free == 0
    statuses = []
    for _ in range(20000):
        statuses.append(prob.solve(inp, warm_start=first).status)
        if prob.h.getRunTime() > 2 * limit:
            break
    statuses += [prob.solve(inp, warm_start=first).status for _ in range(50)]
    assert prob.h.getRunTime() > limit  # the accumulated clock is past the limit
    assert all(st is SolveStatus.OPTIMAL for st in statuses), statuses[-5:]


def test_reduced_lp_agrees_with_the_structure_model():
    """The reduced LP (own presolve, in-place updates, mapped bases) changes no answer."""
    insts = paper_instances(30, seed=5, duration_s=20.0)
    reduced = LocalProblem(PARAMS, 2, 2)
    full = LocalProblem(dataclasses.replace(PARAMS, reduced_lp=False), 2, 2)
    n_feasible = 0
    for inp in insts:
        ref = full.solve(inp)
        for _ in range(2):  # the second solve of the same instance reuses the reduced model
            res = reduced.solve(inp)
            assert res.status is ref.status
            if ref.feasible:
                assert res.objective == pytest.approx(ref.objective, rel=1e-7, abs=1e-7)
                assert np.max(np.abs(res.u0)) <= PARAMS.a_nominal_m_s2 + 1e-9
        n_feasible += ref.feasible
    assert n_feasible >= 20
    assert reduced.n_reduced_builds >= 10 and reduced.n_reduced_updates >= 10


def test_polytope_xi_v_rows_cross_check():
    """A Xi_v that is not a box (an octagon) keeps its rows; the measured speed is checked by
    them (a dropped row of fixed columns in the reduced LP): same verdicts as the reference."""
    c = 1.2
    H = np.array([[1, 0], [0, 1], [-1, 0], [0, -1], [1, 1], [1, -1], [-1, 1], [-1, -1]], float)
    h = np.array([c, c, c, c, 1.5 * c, 1.5 * c, 1.5 * c, 1.5 * c])
    params = dataclasses.replace(PARAMS, xi_v_H=H, xi_v_h=h)
    prob = LocalProblem(params, 1, 1)
    assert prob.st.R_xi.shape[-1] == 8
    rng = np.random.default_rng(8)
    statuses = []
    for i in range(16):
        v0 = rng.uniform(-1.1, 1.1, 2)
        if i % 4 == 0:
            v0 = np.array([1.0, 1.0])  # inside the box, outside the octagon's corner cut
        x_nb = np.hstack([rng.uniform(-8, 8, 2), rng.uniform(-0.5, 0.5, 2)])
        inp = make_input(
            np.hstack([[0.0, 0.0], v0]),
            [x_nb],
            slot_self=rng.uniform(-5, 5, 2),
            obstacles=[[[3.0, -6.0], [5.0, -4.0]]],
        )
        res = prob.solve(inp)
        status, obj, _ = solve_reference(params, inp)
        assert res.status is status, i
        if res.feasible:
            assert res.objective == pytest.approx(obj, rel=1e-6, abs=1e-6)
            v = res.states_self[:, 2:]
            assert np.all(v @ H.T <= h + 1e-6)
        statuses.append(status)
    assert SolveStatus.INFEASIBLE in statuses and SolveStatus.OPTIMAL in statuses
