"""P_i(t) on a belief model with extra (lag, delay) states (issues 10, 12): the exact reachable
ranges under the input box, the (16c)(16d) rows they imply (left out of the LP), and the
answers against plain HiGHS on instances the robust scheme solves in flight."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from companion.local_problem import (
    LocalProblem,
    build_data,
    reachable_intervals_linear,
    reachable_outputs_linear,
    validate_input,
)
from companion.robust import InnerLoop, axis_model
from companion.robust_design import full_model
from tools.bench_milp import belief_instances

TS = 0.2
N = 10
A_MAX = 0.61
# the px4-sih-accel identification (delay 0.111 s, tau 0.049 s, drag 0.56/s) and a pure lag
MODELS = {
    "px4": full_model(axis_model(TS, InnerLoop(delay_s=0.111, tau_s=0.049, drag_per_s=0.56)), 2),
    "lag": full_model(axis_model(TS, InnerLoop(tau_s=0.3)), 2),
}


@pytest.mark.parametrize("name", sorted(MODELS))
def test_reachable_ranges_contain_every_sampled_trajectory_and_are_attained(name):
    """Random and bang-bang input sequences within the box stay inside the ranges (fails if
    they were too tight); the sequence u_j = a_max sign(row of C A^(k-1-j) B) reaches the
    upper end (fails if they were loose)."""
    model = MODELS[name]
    nx = model.n_states
    rng = np.random.default_rng(3)
    C = rng.normal(size=(5, nx))  # arbitrary outputs, e.g. (16c) rows on the augmented state
    x0 = rng.normal(size=(4, nx))
    centre, half = reachable_outputs_linear(model, C, x0, N, A_MAX)
    lo_p, hi_p = reachable_intervals_linear(model, x0, N, A_MAX)
    for m in range(len(x0)):
        for trial in range(300):
            if trial % 2:
                U = rng.uniform(-A_MAX, A_MAX, (N, model.n_inputs))
            else:
                U = A_MAX * rng.choice([-1.0, 1.0], (N, model.n_inputs))
            X = model.rollout(x0[m], U)
            Y = X @ C.T
            assert np.all(Y <= centre[m] + half + 1e-9)
            assert np.all(Y >= centre[m] - half - 1e-9)
            assert np.all(X[:, :2] <= hi_p[m] + 1e-9) and np.all(X[:, :2] >= lo_p[m] - 1e-9)
    # attained: the maximiser of row r at step k, simulated (not the formula)
    for k in (1, 4, N):
        for r in range(C.shape[0]):
            U = np.zeros((N, model.n_inputs))
            for j in range(k):
                g = C[r] @ np.linalg.matrix_power(model.A, k - 1 - j) @ model.B
                U[j] = A_MAX * np.sign(g)
            y = C[r] @ model.rollout(x0[0], U)[k]
            assert y == pytest.approx(centre[0, k, r] + half[k, r], abs=1e-9)


@pytest.fixture(scope="module")
def px4_instances():
    return belief_instances("px4", 40, seed=1, duration_s=40.0)


@pytest.fixture(scope="module")
def combined_instances():
    """The combined rung's start (lag 0.3 s belief, 2 obstacles), where the (16c) rows bind."""
    return belief_instances("combined", 15, seed=1, duration_s=6.0)


@pytest.mark.parametrize("which", ["px4_instances", "combined_instances"])
def test_every_dropped_xi_row_holds_for_the_worst_input_sequence(which, request):
    """A (16c)(16d) row left out of the LP holds for every input sequence in the box: checked
    for its own worst case (the bang-bang maximiser and minimiser, simulated), per vehicle;
    and some kept rows are reached by theirs (the drop is not everything)."""
    params, insts = request.getfixturevalue(which)
    prob = LocalProblem(params, 2, len(insts[0].obstacles))
    st = prob.st
    H = params.xi_v_H
    n = params.n_axes
    n_dropped = n_kept = n_reached = 0
    model = params.model
    for inp in insts[:15]:
        d = validate_input(params, inp)
        data = build_data(st, params, d, bool(inp.relax_xi_v))
        X0 = np.vstack([d["x_self"][None], d["x_neighbours"]])
        for v in range(st.nv):
            if v > 0 and d["emergency"][v - 1]:
                continue
            for k in range(1, params.horizon + 1):
                for r in range(H.shape[0]):
                    row = st.R_xi[v, k, r]
                    worst = 0.0
                    for sg in (1.0, -1.0):
                        U = np.zeros((params.horizon, n))
                        for j in range(k):
                            G = np.linalg.matrix_power(model.A, k - 1 - j) @ model.B
                            U[j] = sg * params.a_nominal_m_s2 * np.sign(H[r] @ G[n:])
                        y = H[r] @ model.rollout(X0[v], U)[k, n:]
                        worst = max(worst, abs(y))
                    if data.row_ub[row] < np.inf:
                        n_kept += 1
                        n_reached += worst > params.xi_v_h[r]
                        continue
                    n_dropped += 1
                    assert worst <= params.xi_v_h[r] + 1e-9, (v, k, r, worst)
    assert n_dropped > 0  # the test is not vacuous on this belief
    if which == "combined_instances":
        assert n_reached > 0


def test_belief_instances_same_answers_as_plain_highs(px4_instances):
    """Instances of the robust scheme on the px4 belief (delay, lag and drag states): the fast
    path (implied rows dropped, pruning, reduced LP, own B&B) against plain HiGHS on the full
    structure with every row and every binary free: same verdicts and optima."""
    params, insts = px4_instances
    params = dataclasses.replace(params, mip_rel_gap=0.0)
    fast = LocalProblem(params, 2, 0)
    keep_rows = LocalProblem(dataclasses.replace(params, drop_implied_xi_rows=False), 2, 0)
    plain = LocalProblem(
        dataclasses.replace(
            params,
            drop_implied_xi_rows=False,
            eps_strengthening=False,
            prune=False,
            lp_dive=False,
            reduced_lp=False,
        ),
        2,
        0,
    )
    n_cmp = 0
    rows_fast, rows_keep = [], []
    for inp in insts[:25]:
        ra = fast.solve(inp)
        rows_fast.append(fast.h.getNumRow())
        again = fast.solve(inp)  # the reduced LP updated in place (same columns and rows)
        assert again.status is ra.status
        if ra.feasible:
            assert again.objective == pytest.approx(ra.objective, rel=1e-7, abs=1e-7)
        rk = keep_rows.solve(inp)
        rows_keep.append(keep_rows.h.getNumRow())
        rb = plain.solve(inp)
        assert ra.status is rb.status is rk.status
        if ra.feasible:
            n_cmp += 1
            assert ra.objective == pytest.approx(rb.objective, rel=1e-6, abs=1e-6)
            assert rk.objective == pytest.approx(rb.objective, rel=1e-6, abs=1e-6)
            # the plan satisfies every (16c) row, also the ones left out of the LP
            V = ra.states_self[1:, params.n_axes :]
            assert np.all(np.abs(V @ params.xi_v_H.T) <= params.xi_v_h + 1e-6)
    assert n_cmp >= 20
    assert np.median(rows_fast) < 0.6 * np.median(rows_keep)
    assert fast.n_reduced_updates >= 10


@pytest.mark.parametrize("which", ["px4_instances", "combined_instances"])
def test_slack_rows_hold_at_the_optimum_found_without_them(which, request):
    """The slack rows d_safe eps >= sum_s (c - U_s)+ b_s are valid: the optimum of P_i(t)
    without them (plain HiGHS, every binary free) satisfies every one of them (fails if
    kappa overstated what a side needs), and with them the optimum is the same."""
    params, insts = request.getfixturevalue(which)
    params = dataclasses.replace(params, mip_rel_gap=0.0)
    o = len(insts[0].obstacles)
    plain = LocalProblem(
        dataclasses.replace(params, eps_strengthening=False, prune=False, lp_dive=False), 2, o
    )
    fast = LocalProblem(params, 2, o)
    st = fast.st
    n_rows = 0
    for inp in insts:
        ref = plain.solve(inp)
        res = fast.solve(inp)
        assert res.status is ref.status
        if not ref.feasible:
            continue
        assert res.objective == pytest.approx(ref.objective, rel=1e-6, abs=1e-6)
        d = validate_input(params, inp)
        data = build_data(st, params, d, bool(inp.relax_xi_v))
        pi, k, s = np.unravel_index(data.kappa_cols - st.BP.flat[0], st.BP.shape)
        lhs = {}
        for r, a, b, c, v in zip(data.kappa_rows, pi, k, s, data.kappa_vals, strict=True):
            lhs.setdefault(r, params.d_safe_m * ref.slacks[a, b])
            lhs[r] += v * ref.binaries_pairs[a, b, c]  # v = -kappa
        n_rows += len(lhs)
        assert all(val >= -1e-7 for val in lhs.values()), lhs
    assert n_rows > 0


@pytest.mark.parametrize("which", ["px4_instances", "combined_instances"])
def test_belief_instances_same_answers_as_the_cvxpy_reference(which, request):
    """The independent cvxpy formulation (no pruning, no reachable big-M, every row) on belief
    instances of the robust scheme, in its stop-point coordinates with the lag's further
    states: same verdicts and optima. The plain-HiGHS check above shares the reachable sets
    with the fast path; a reachable set too tight for the plan model (the stop-point form's
    fault, tests/test_terminal_stop_point.py) would pass it and fail here."""
    from companion.local_problem_cvxpy import solve_reference

    params, insts = request.getfixturevalue(which)
    params = dataclasses.replace(params, mip_rel_gap=0.0)
    assert params.n_states > 2 * params.n_axes and params.xi_v_symmetric
    from companion.local_problem import LocalProblemCache

    fast = LocalProblemCache(params)
    n_feas = 0
    for i, inp in enumerate(insts[:12]):
        ra = fast.solve(inp)
        status, obj, _ = solve_reference(params, inp)
        assert ra.status is status, (i, ra.status, status)
        if ra.feasible:
            n_feas += 1
            assert ra.objective == pytest.approx(obj, rel=1e-6, abs=1e-6), i
    assert n_feas >= 6
