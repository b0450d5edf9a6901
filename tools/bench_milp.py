"""Benchmark of the local MILP P_i(t) (issue 3, DESIGN section 3): reused vs fresh vs cvxpy.

``bench_milp(n_instances, quick) -> dict`` runs, in one process and on the same instances:

(a) the reused :class:`companion.local_problem.LocalProblem` (time limit off),
(b) a fresh highspy model built per instance (same formulation, ``LocalProblem`` constructed
    each time: structure build + passModel + solve),
(c) the cvxpy reference rebuilt per instance (fewer instances: it is slow),

on planar N = 10, 2 neighbours, 2 obstacles, with states from the paper scenario
(configs/paper_six_uav.toml): the six vehicles fly from line abreast toward the moving triangle
in a closed-loop run of this very P_i(t) with the emergency switch (:func:`paper_team_run`),
snapshots are taken along the way and perturbed; vehicle i is drawn at random and its
neighbours are its two nearest. Prints nothing.

Until companion/sets.py lands, Xi_v is the box ``|v_axis| <= 1.3 m/s`` and the protection zone
half-width 2.1 m (see :func:`paper_params`).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from companion.config import DEFAULT_CONFIG, Scenario, load_scenario
from companion.local_problem import LocalInput, LocalProblem, LocalProblemParams
from companion.model import double_integrator

__all__ = ["bench_milp", "paper_params", "paper_instances", "lqr_gain_di"]

XI_V_BOX_M_S = 1.3  # placeholder for Xi_v until sets.py lands
ZONE_HALF_WIDTH_M = 2.1  # placeholder protection-zone half-width


def lqr_gain_di(period_s: float, n_axes: int, q_pos=1.0, q_vel=1.0, r=1.0) -> np.ndarray:
    """LQR gain (n, 2 n) of the double integrator, Q = diag(q_pos, q_vel), R = r I (4)."""
    from scipy.linalg import solve_discrete_are

    m = double_integrator(period_s, n_axes)
    Q = np.diag([q_pos] * n_axes + [q_vel] * n_axes)
    R = r * np.eye(n_axes)
    P = solve_discrete_are(m.A, m.B, Q, R)
    return np.linalg.solve(R + m.B.T @ P @ m.B, m.B.T @ P @ m.A)


def _emergency_gain(model, sc: Scenario) -> np.ndarray:
    """K of (4) from companion.emergency when present, else the same DARE here."""
    try:
        from companion.emergency import lqr_gain
    except ImportError:  # pragma: no cover - emergency.py is another engineer's module
        e = sc.emergency
        return lqr_gain_di(sc.model.period_s, model.n_axes, e.q_pos, e.q_vel, e.r)
    return np.array(lqr_gain(model, sc.emergency))


def paper_params(scenario: Scenario | None = None, **overrides) -> LocalProblemParams:
    """LocalProblemParams of the paper preset (planar), with the placeholder Xi_v and zone."""
    sc = scenario or load_scenario(DEFAULT_CONFIG)
    n = sc.model.dimensions
    model = double_integrator(sc.model.period_s, n)
    kw = dict(
        model=model,
        horizon=sc.rhc.horizon,
        v_nominal_m_s=sc.limits.v_nominal_m_s,
        a_nominal_m_s2=sc.limits.a_nominal_m_s2,
        v_emergency_m_s=sc.limits.v_emergency_m_s,
        a_emergency_m_s2=sc.limits.a_emergency_m_s2,
        xi_v_H=np.vstack([np.eye(n), -np.eye(n)]),
        xi_v_h=np.full(2 * n, XI_V_BOX_M_S),
        zone_half_width_m=ZONE_HALF_WIDTH_M,
        obstacle_margin_m=sc.limits.emergency_box_m + 0.5 * 3.0 * 0.3048,
        d_safe_m=sc.rhc.d_safe_m,
        rho=sc.rhc.rho,
        w_formation_keeping=sc.rhc.w_formation_keeping,
        w_formation_flying=sc.rhc.w_formation_flying,
        w_terminal=sc.rhc.w_terminal,
        w_input=sc.rhc.w_input,
        K_emergency=_emergency_gain(model, sc),
        right_of_way=sc.rhc.right_of_way,
        time_limit_s=sc.rhc.time_limit_s,
        mip_rel_gap=sc.rhc.mip_rel_gap,
    )
    kw.update(overrides)
    return LocalProblemParams(**kw)


def paper_team_run(
    duration_s: float = 30.0, scenario: Scenario | None = None, params=None
) -> list[dict]:
    """Closed-loop run of the paper scenario with this P_i(t) (a minimal stand-in for team.py).

    Six vehicles, each solving P_i(t) with its two nearest neighbours and both obstacles;
    infeasible (or timed-out) -> logic state 1 and the emergency controller from r_e = (p, 0)
    (18); back to nominal when feasible. Returns one dict per step with positions, velocities,
    logic states and r_e of every vehicle.
    """
    from companion.local_problem import LocalProblemCache

    sc = scenario or load_scenario(DEFAULT_CONFIG)
    params = params or paper_params(sc, time_limit_s=float("inf"))
    cache = LocalProblemCache(params)
    n = sc.model.dimensions
    Ts = sc.model.period_s
    N = params.horizon
    A, B, K = params.model.A, params.model.B, params.K_emergency
    X = np.array([np.concatenate([v.position_m[:n], v.velocity_m_s[:n]]) for v in sc.vehicles])
    ids = [v.id for v in sc.vehicles]
    slots = np.array(sc.formation.slots_m)[:, :n]
    r0 = np.array(sc.formation.reference_start_m)[:n]
    rv = np.array(sc.formation.reference_velocity_m_s)[:n]
    obstacles = np.array([[o.min_m[:n], o.max_m[:n]] for o in sc.obstacles])
    nv = len(ids)
    mode = np.zeros(nv, dtype=bool)
    r_e = np.zeros((nv, 2 * n))
    out = []
    for step in range(int(round(duration_s / Ts))):
        t = step * Ts
        out.append({"t": t, "X": X.copy(), "mode": mode.copy(), "r_e": r_e.copy()})
        U = np.zeros((nv, n))
        new_mode = mode.copy()
        for i in range(nv):
            nb = _nearest(X[:, :n], i, 2)
            inp = _make_input(X, i, nb, mode, r_e, ids, slots, r0, rv, t, Ts, N, obstacles)
            res = cache.solve(inp)
            if res.feasible:
                new_mode[i] = False
                U[i] = res.u0
            else:
                if not mode[i]:
                    r_e[i] = np.concatenate([X[i, :n], np.zeros(n)])
                new_mode[i] = True
                U[i] = -K @ (X[i] - r_e[i])
        mode = new_mode
        X = X @ A.T + U @ B.T
    return out


def _nearest(P: np.ndarray, i: int, k: int) -> np.ndarray:
    dist = np.linalg.norm(P - P[i], axis=1)
    dist[i] = np.inf
    return np.argsort(dist, kind="stable")[:k]


def _make_input(X, i, nb, mode, r_e, ids, slots, r0, rv, t, Ts, N, obstacles) -> LocalInput:
    return LocalInput(
        x_self=X[i].copy(),
        x_neighbours=X[nb].copy(),
        neighbour_emergency=mode[nb].copy(),
        neighbour_r_e=r_e[nb].copy(),
        self_id=ids[i],
        neighbour_ids=tuple(ids[j] for j in nb),
        slot_self_m=slots[i],
        slot_neighbours_m=slots[nb],
        reference_m=r0 + rv * (t + Ts * np.arange(N + 1))[:, None],
        reference_velocity_m_s=rv,
        obstacles=obstacles,
    )


_RUN_CACHE: dict = {}


def paper_instances(
    n_instances: int, seed: int = 0, scenario: Scenario | None = None, duration_s: float = 30.0
) -> list[LocalInput]:
    """Instances along the paper scenario's way from line abreast to the triangle.

    Snapshots of :func:`paper_team_run` at random steps, for a random vehicle i with its two
    nearest neighbours (their logic states and r_e as in the run), positions perturbed by
    N(0, 0.05 m) and velocities by N(0, 0.02 m/s) (kept inside the Xi_v box).
    """
    sc = scenario or load_scenario(DEFAULT_CONFIG)
    key = (sc.source, duration_s)
    if key not in _RUN_CACHE:
        _RUN_CACHE[key] = paper_team_run(duration_s, sc)
    run = _RUN_CACHE[key]
    rng = np.random.default_rng(seed)
    n = sc.model.dimensions
    Ts = sc.model.period_s
    N = sc.rhc.horizon
    ids = [v.id for v in sc.vehicles]
    slots = np.array(sc.formation.slots_m)[:, :n]
    r0 = np.array(sc.formation.reference_start_m)[:n]
    rv = np.array(sc.formation.reference_velocity_m_s)[:n]
    obstacles = np.array([[o.min_m[:n], o.max_m[:n]] for o in sc.obstacles])
    vmax = XI_V_BOX_M_S
    out = []
    for _ in range(n_instances):
        snap = run[int(rng.integers(0, len(run)))]
        X = snap["X"].copy()
        X[:, :n] += rng.normal(0, 0.05, (len(ids), n))
        X[:, n:] = np.clip(X[:, n:] + rng.normal(0, 0.02, (len(ids), n)), -vmax, vmax)
        i = int(rng.integers(0, len(ids)))
        nb = _nearest(X[:, :n], i, 2)
        out.append(
            _make_input(
                X, i, nb, snap["mode"], snap["r_e"], ids, slots, r0, rv, snap["t"], Ts, N, obstacles
            )
        )
    return out


def _summary(times_s: list[float], gaps: list[float]) -> dict:
    ms = np.array(times_s) * 1e3
    g = np.array([x for x in gaps if np.isfinite(x)])
    return {
        "n": int(len(ms)),
        "p50_ms": float(np.percentile(ms, 50)) if len(ms) else None,
        "p95_ms": float(np.percentile(ms, 95)) if len(ms) else None,
        "max_ms": float(ms.max()) if len(ms) else None,
        "mean_gap": float(g.mean()) if len(g) else None,
    }


def bench_milp(
    n_instances: int = 200, quick: bool = False, seed: int = 0, **param_overrides
) -> dict:
    """Run the benchmark; returns a dict (prints nothing).

    Keys: ``reused``, ``fresh``, ``cvxpy`` (each p50_ms, p95_ms, max_ms, mean_gap, n),
    ``milp_p95_ms`` (reused), ``milp_vs_cvxpy_ratio`` (cvxpy p50 / reused p50 on the same
    instances), ``statuses`` (reused: counts), ``n_binaries``, ``mean_free_binaries``.
    """
    if quick:
        n_instances = min(n_instances, 40)
    params = paper_params(time_limit_s=float("inf"), **param_overrides)
    insts = paper_instances(n_instances, seed=seed)
    prob = LocalProblem(params, 2, 2)
    t_reused, g_reused, statuses, free = [], [], {}, []
    objs = []
    for inp in insts:
        t0 = time.perf_counter()
        res = prob.solve(inp)
        t_reused.append(time.perf_counter() - t0)
        g_reused.append(res.stats.mip_gap)
        statuses[res.status.value] = statuses.get(res.status.value, 0) + 1
        free.append(res.stats.n_binaries_free)
        objs.append(res.stats.objective)
    n_fresh = min(len(insts), 20 if quick else 60)
    t_fresh, g_fresh = [], []
    for inp in insts[:n_fresh]:
        t0 = time.perf_counter()
        res = LocalProblem(params, 2, 2).solve(inp)
        t_fresh.append(time.perf_counter() - t0)
        g_fresh.append(res.stats.mip_gap)
    from companion.local_problem_cvxpy import solve_reference

    n_cvx = min(len(insts), 5 if quick else 20)
    t_cvx = []
    for inp in insts[:n_cvx]:
        t0 = time.perf_counter()
        solve_reference(params, inp)
        t_cvx.append(time.perf_counter() - t0)
    reused = _summary(t_reused, g_reused)
    same = _summary(t_reused[:n_cvx], [])
    cvx = _summary(t_cvx, [])
    return {
        "reused": reused,
        "fresh": _summary(t_fresh, g_fresh),
        "cvxpy": cvx,
        "milp_p95_ms": reused["p95_ms"],
        "milp_vs_cvxpy_ratio": cvx["p50_ms"] / same["p50_ms"],
        "statuses": statuses,
        "n_binaries": prob.st.n_binaries,
        "mean_free_binaries": float(np.mean(free)),
        "params": {
            k: v for k, v in dataclasses.asdict(params).items() if isinstance(v, (int, float, bool))
        },
    }
