"""The braking terminal set X_f in the stop-point coordinates of the robust design (issue 10;
companion/local_problem_terminal.py, module doc; docs/ROBUST.md, "A stop point ahead").

The robust design on a double-integrator belief plans the stop point ``s = p + L v``, and its
obstacle rows keep every stop point out of the margin. X_f must then keep every stop point of
the braking out, not only the rest point: braking towards a face, the stop point comes back
towards the vehicle, so with ``L`` larger than the braking's own reach the stop point is
*ahead* of the rest point on the way. Without X_f a plan may end flying at a tower with no
room left, and the next P_i(t) is infeasible: an emergency right after one ended (the
gust rung's vehicles 2 and 5 at their towers, docs/ROBUST.md, "Leaving an emergency cannot
flap").
"""

from __future__ import annotations

import copy
import dataclasses
import tomllib

import numpy as np
import pytest

from companion.config import DEFAULT_CONFIG, FT, parse_scenario
from companion.local_problem import LocalProblemCache, SolveStatus
from companion.local_problem_cvxpy import solve_reference
from companion.local_problem_terminal import TerminalDesign, terminal_design
from companion.model import LinearModel
from companion.robust_design import design_robust_cached
from companion.scheme import local_params
from companion.sets import design_sets
from tests.test_recursive_feasibility import BOX, lone_vehicle_input


def _gust_scenario(terminal_set: bool = True):
    """The paper preset with a 0.2 m/s^2 gust (the ladder's wind0.2): a robust design with a
    stop lead on a double-integrator belief."""
    d = copy.deepcopy(tomllib.loads(DEFAULT_CONFIG.read_text()))
    d["sim"]["wind_gust"] = 0.2 / FT
    d["rhc"]["terminal_set"] = terminal_set
    return parse_scenario(d, "<gust 0.2>")


@pytest.fixture(scope="module")
def robust_params():
    s = _gust_scenario()
    d = design_sets(s)
    r = design_robust_cached(s, d)
    assert r.active and r.stop_lead_s > 0.0
    return replace_limit(local_params(s, d, 0.0, r)), r.stop_lead_s


def replace_limit(p):
    return dataclasses.replace(p, time_limit_s=10.0)  # the verdict must not be the clock's


def _braking_stop_points(s0: float, v0: float, a: float, T: float, lead: float) -> np.ndarray:
    """Stop points (one axis) of the discrete braking of the module doc from stop point ``s0``
    and velocity ``v0``: ``u = -a`` while the speed allows, then the last partial step."""
    p, v, out = s0 - lead * v0, v0, [s0]
    while abs(v) > 1e-15:
        u = -np.sign(v) * min(a, abs(v) / T)
        p, v = p + T * v + 0.5 * T * T * u, v + T * u
        out.append(p + lead * v)
    return np.array(out)


def _lowest_admissible(td: TerminalDesign, v: float) -> float:
    """The lowest ``sigma s`` that X_f's rows admit at ``sigma v = v`` (face at c = 0)."""
    return float(np.max(td.icpt - td.slope * v))


def test_rows_keep_every_stop_point_of_the_braking_out(robust_params):
    """From the lowest point the rows admit, the braking's stop points never cross the face,
    and they touch it (the rows are not loose); the rows of the paper's design (the rest
    point only) would let stop points cross by centimetres."""
    p, lead = robust_params
    td = terminal_design(p)
    assert td is not None
    T, a = p.model.period_s, p.a_nominal_m_s2
    paper_rows = terminal_design(dataclasses.replace(p, model=_di(T)))
    assert paper_rows is not None
    worst_new = worst_old = 0.0
    touches = 0
    for v in np.linspace(-td.v_max, td.v_max, 401):
        s0 = max(_lowest_admissible(td, v), 0.0)
        low = _braking_stop_points(s0, v, a, T, lead).min()
        worst_new = min(worst_new, low)
        touches += low < 1e-9
        s_old = max(_lowest_admissible(paper_rows, v), 0.0)  # the rest point only
        worst_old = min(worst_old, _braking_stop_points(s_old, v, a, T, lead).min())
    assert worst_new > -1e-9
    assert touches > 100
    assert worst_old < -0.05


def _di(T: float) -> LinearModel:
    A = np.block([[np.eye(2), T * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
    B = np.vstack([0.5 * T * T * np.eye(2), T * np.eye(2)])
    return LinearModel(A, B, T, 2, "double integrator")


def _next_step_failures(p, samples: int = 60) -> tuple[int, int]:
    """(feasible samples, samples whose P_i(t + Ts) from the plan's x_1 is infeasible): one
    vehicle flying at the box in stop-point coordinates, the slot beyond it."""
    cache = LocalProblemCache(p)
    rng = np.random.default_rng(5)
    face = BOX[0, 0, 0] - p.obstacle_margin_m
    vb = 1.0 / float(np.max(np.abs(p.xi_v_H)))  # the box Xi_v's bound per axis
    feasible = failed = 0
    for _ in range(samples):
        pos = np.array([rng.uniform(face - 2.6, face - 1.0), rng.uniform(-3.0, 3.0)])
        v = np.array([rng.uniform(0.6, 0.98) * vb, rng.uniform(-0.9, 0.9) * vb])
        res = cache.solve(lone_vehicle_input(p, np.concatenate([pos, v]), BOX))
        if not res.feasible:
            continue
        feasible += 1
        nxt = cache.solve(lone_vehicle_input(p, np.asarray(res.states_self[1], float), BOX))
        failed += not nxt.feasible
    return feasible, failed


def test_shifted_plan_stays_feasible_in_stop_point_coordinates(robust_params):
    p, _ = robust_params
    assert p.terminal_set
    feasible, failed = _next_step_failures(p)
    assert feasible > 30
    assert failed == 0


def test_without_x_f_the_shifted_plan_of_the_robust_design_can_fail(robust_params):
    """The same states with the terminal set off (the robust design before): some next
    steps are infeasible, which in flight is an emergency one period after a feasible plan."""
    p, _ = robust_params
    feasible, failed = _next_step_failures(dataclasses.replace(p, terminal_set=False))
    assert feasible > 30
    assert failed > 0


def test_the_scenario_key_switches_it_in_the_robust_design():
    for on in (True, False):
        s = _gust_scenario(terminal_set=on)
        d = design_sets(s)
        p = local_params(s, d, 0.0, design_robust_cached(s, d))
        assert p.terminal_set is on
        assert terminal_design(p) is not None  # the design fits; the key decides


def test_a_lag_belief_gets_no_terminal_set():
    """The lag's further states need another braking law: the design declines (None)."""
    d = copy.deepcopy(tomllib.loads(DEFAULT_CONFIG.read_text()))
    d["model"]["inner_loop_tau_s"] = 0.3
    s = parse_scenario(d, "<lag 0.3>")
    sd = design_sets(s)
    p = local_params(s, sd, 0.0, design_robust_cached(s, sd))
    assert p.n_states == 6 and terminal_design(p) is None


def test_cross_check_with_cvxpy_in_stop_point_coordinates(robust_params):
    """The MILP with the stop-point rows gives the cvxpy reference's verdict and optimum, on
    instances flying at the box from the sampled states."""
    p, _ = robust_params
    p = dataclasses.replace(p, mip_rel_gap=0.0, time_limit_s=float("inf"))
    cache = LocalProblemCache(p)
    rng = np.random.default_rng(8)
    face = BOX[0, 0, 0] - p.obstacle_margin_m
    statuses = set()
    for i in range(12):
        pos = np.array([rng.uniform(face - 3.0, face - 0.5), rng.uniform(-5.0, 5.0)])
        v = np.array([rng.uniform(0.2, 1.3), rng.uniform(-0.8, 0.8)])
        inp = lone_vehicle_input(p, np.concatenate([pos, v]), BOX)
        res = cache.solve(inp)
        status, obj, _ = solve_reference(p, inp)
        assert res.status is status, (i, res.status, status)
        statuses.add(status)
        if status is SolveStatus.OPTIMAL:
            assert res.objective == pytest.approx(obj, rel=1e-6, abs=1e-6), i
    assert SolveStatus.OPTIMAL in statuses


def test_reachable_positions_of_the_stop_point_form_bracket_its_flights(robust_params):
    """The big-M values and the pruning of P_i(t) rest on the reachable positions. In the
    stop-point form the input moves the position by ``Ts^2/2 + L Ts``; the intervals with that
    gain contain 300 random admissible flights, the
    double integrator's ``Ts^2/2`` does not: with it, P_i(t) called the plans of the gust
    rung infeasible that the cvxpy reference solved (the shifted-plan test above)."""
    from companion.local_problem_bounds import di_position_gain, reachable_intervals

    p, lead = robust_params
    T, a, N = p.model.period_s, p.a_nominal_m_s2, p.horizon
    b = di_position_gain(p.model)
    assert b == pytest.approx(0.5 * T * T + lead * T)
    vmax = np.full((1, 2), 1.3)
    x0 = np.array([[0.0, 0.0, 0.4, -0.2]])
    lo, hi = reachable_intervals(x0, T, N, a, vmax, b)
    lo0, hi0 = reachable_intervals(x0, T, N, a, vmax)
    rng = np.random.default_rng(3)
    outside_plain = 0
    for _ in range(300):
        x = x0[0].copy()
        for k in range(N):
            v = x[2:]
            u = rng.choice([-a, a, 0.0], 2) * rng.uniform(0.5, 1.0, 2)
            u = np.clip(u, (-vmax[0] - v) / T, (vmax[0] - v) / T)  # the speed box at k + 1
            x = p.model.A @ x + p.model.B @ u
            assert np.all(x[:2] >= lo[0, k + 1] - 1e-12) and np.all(x[:2] <= hi[0, k + 1] + 1e-12)
            outside_plain += bool(np.any(x[:2] > hi0[0, k + 1] + 1e-9))
            outside_plain += bool(np.any(x[:2] < lo0[0, k + 1] - 1e-9))
    assert outside_plain > 0
