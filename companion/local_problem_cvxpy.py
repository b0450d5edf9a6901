"""Reference formulation of P_i(t), (16) with (19)-(22), in cvxpy: tests and benchmarks only.

Never imported by the flight path (it imports cvxpy). The same problem as
:mod:`companion.local_problem`, written independently and rebuilt on every call: no pruning, no
reachable-set big-M (one generous constant M per family from a crude bound on every position),
every binary free. It shares only the right-of-way rule, the emergency rollout definition and
the rows of the braking terminal set (:func:`companion.local_problem_terminal.terminal_design`;
written here as one constant-M row per clearance row and side, no auxiliary column). Any plan
model of :class:`LocalProblemParams`: the double integrator, its stop-point form, and belief
models with a lag's further states (the speed box on the velocities, the symmetric (16c) rows
``-h <= H x <= h`` of the robust design).
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np

from companion.local_problem import (
    LocalInput,
    LocalProblemParams,
    SolveStatus,
    right_of_way_side,
    side_index,
    validate_input,
)
from companion.local_problem_terminal import TERMINAL_CLEARANCE_M, terminal_design

__all__ = ["solve_reference"]


def solve_reference(
    params: LocalProblemParams, inp: LocalInput, mip_rel_gap: float = 0.0
) -> tuple[SolveStatus, float, np.ndarray | None]:
    """Solve P_i(t) with cvxpy (HiGHS MILP). Returns (status, objective, u0 (n,) or None)."""
    p = params
    d = validate_input(p, inp)
    n, N, nx = p.n_axes, p.horizon, p.n_states  # nx > 2 n: a belief model's further states
    A, B, K = p.model.A, p.model.B, p.K_emergency
    H, h = p.xi_v_H, p.xi_v_h
    if p.xi_v_symmetric:  # -h <= H x <= h
        H, h = np.vstack([H, -H]), np.tile(h, 2)
    k_nb = d["x_neighbours"].shape[0]
    nv = k_nb + 1
    X0 = [d["x_self"]] + list(d["x_neighbours"])
    em = [False] + list(d["emergency"])
    slots = [d["slot_self"]] + list(d["slot_nb"])
    ids = d["ids"]
    vbox = p.v_emergency_m_s if inp.relax_xi_v else p.v_nominal_m_s

    cons = []
    X, U = [], []
    for v in range(nv):
        if em[v]:
            xs = np.empty((N + 1, nx))
            us = np.empty((N, n))
            xs[0] = X0[v]
            r_e = d["r_e"][v - 1]
            for k in range(N):
                us[k] = -K @ (xs[k] - r_e)
                xs[k + 1] = A @ xs[k] + B @ us[k]
            X.append(cp.Constant(xs))
            U.append(cp.Constant(us))
            continue
        x = cp.Variable((N + 1, nx))
        u = cp.Variable((N, n))
        X.append(x)
        U.append(u)
        if v > 0 and np.any(d["x0_spread"][v - 1] > 0):  # a stale neighbour: x_0 in its box
            cons.append(cp.abs(x[0] - X0[v]) <= d["x0_spread"][v - 1])
        else:
            cons.append(x[0] == X0[v])  # (16e)
        for k in range(N):
            cons.append(x[k + 1] == A @ x[k] + B @ u[k])
        cons += [cp.abs(u) <= p.a_nominal_m_s2]  # (2)
        cons += [cp.abs(x[1:, n : 2 * n]) <= vbox]  # (2) / (3) when relaxed
        if not inp.relax_xi_v:
            # (16c)(16d): the measured k = 0 against Xi_v, the planned k >= 1 with the margin
            cons += [x[:1, n:] @ H.T <= h[None, :]]
            cons += [x[1:, n:] @ H.T <= (1 - p.xi_v_plan_margin) * h[None, :]]

    # crude bound on every position over the horizon -> one constant big-M per family
    v_top = max(p.v_emergency_m_s, max(np.max(np.abs(x[n : 2 * n])) for x in X0))
    span = max(np.max(np.abs(x[:n])) for x in X0) + N * p.model.period_s * v_top + 10.0
    obs = d["obstacles"]
    if obs.size:
        span = max(span, float(np.max(np.abs(obs))) + 10.0)
    c_pair = 2 * p.zone_half_width_m + p.d_safe_m
    M_pair = c_pair + 2 * span
    M_obs = p.obstacle_margin_m + 2 * span

    obj = 0
    pairs = [(0, j) for j in range(1, nv)] + [
        (q, r) for q in range(1, nv) for r in range(q + 1, nv)
    ]
    for v, w in pairs:
        if em[v] and em[w]:
            continue
        eps = cp.Variable(N)
        b = cp.Variable((N, 2 * n), boolean=True)
        cons += [eps >= 0, eps <= 1]  # (20)(21)
        cons += [cp.sum(b, axis=1) >= 1]
        dpos = X[v][1:, :n] - X[w][1:, :n]  # (N, n), k = 1..N
        slack = p.d_safe_m * cp.reshape(eps, (N, 1), order="C")
        # (19) with g = 2hw + d_safe - sigma d, active when the side's binary is 1
        cons.append(dpos + slack >= c_pair - M_pair * (1 - b[:, 0::2]))
        cons.append(-dpos + slack >= c_pair - M_pair * (1 - b[:, 1::2]))
        obj = obj + p.rho * cp.sum(eps)  # (22)
        if p.right_of_way:
            a_p, s_p = right_of_way_side(
                ids[v], X0[v], ids[w], X0[w], n, p.right_of_way_min_closing_m_s
            )
            mask = np.ones(2 * n)
            mask[side_index(a_p, s_p)] = 0.0
            obj = obj + p.w_right_of_way * cp.sum(b @ mask)
    for v in range(nv):
        if em[v]:
            continue
        for o in range(obs.shape[0]):
            b = cp.Variable((N, 2 * n), boolean=True)
            cons += [cp.sum(b, axis=1) >= 1]
            m = p.obstacle_margin_m - (p.neighbour_obstacle_tolerance_m if v > 0 else 0.0)
            pos = X[v][1:, :n]
            cons.append(pos >= obs[o, 1][None, :] + m - M_obs * (1 - b[:, 0::2]))
            cons.append(pos <= obs[o, 0][None, :] - m + M_obs * (1 - b[:, 1::2]))

    td = terminal_design(p) if (p.terminal_set and obs.shape[0]) else None
    if td is not None and not inp.relax_xi_v:
        # X_f of vehicle i: for each obstacle a side it can still brake before
        xN = X[0][N]
        M_t = M_obs + 2.0 * float(np.max(np.abs(td.slope))) * vbox + float(np.max(-td.icpt))
        m = p.obstacle_margin_m + TERMINAL_CLEARANCE_M
        for o in range(obs.shape[0]):
            b = cp.Variable(2 * n, boolean=True)
            cons.append(cp.sum(b) >= 1)
            for a in range(n):
                for sl, ic in zip(td.slope, td.icpt, strict=True):
                    cons.append(
                        xN[a] + sl * xN[n + a] >= obs[o, 1, a] + m + ic - M_t * (1 - b[2 * a])
                    )
                    cons.append(
                        -xN[a] - sl * xN[n + a] >= -obs[o, 0, a] + m + ic - M_t * (1 - b[2 * a + 1])
                    )

    ref = d["ref"]
    for v in range(nv):
        tgt = ref + slots[v][None, :]
        obj = obj + p.w_formation_flying * cp.sum(cp.abs(X[v][1:N, :n] - tgt[1:N]))
        obj = obj + p.w_terminal * cp.sum(cp.abs(X[v][N, :n] - tgt[N]))
        obj = obj + p.w_input * cp.sum(cp.abs(U[v]))
        if p.w_velocity_tracking > 0:
            vel = X[v][1:, n : 2 * n]
            obj = obj + p.w_velocity_tracking * cp.sum(cp.abs(vel - d["vref"][None]))
    for j in range(1, nv):
        rel = X[0][1:, :n] - X[j][1:, :n] - (slots[0] - slots[j])[None, :]
        obj = obj + p.w_formation_keeping * cp.sum(cp.abs(rel))

    prob = cp.Problem(cp.Minimize(obj), cons)
    try:
        prob.solve(solver=cp.HIGHS, mip_rel_gap=mip_rel_gap, threads=1)
    except cp.error.SolverError:
        return SolveStatus.ERROR, float("inf"), None
    if prob.status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
        return SolveStatus.INFEASIBLE, float("inf"), None
    if prob.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
        return SolveStatus.ERROR, float("inf"), None
    u0 = np.asarray(U[0].value)[0].copy()
    return SolveStatus.OPTIMAL, float(prob.value), u0
