"""Benchmark of the local MILP P_i(t) (issue 3, DESIGN section 3): reused vs fresh vs cvxpy.

``bench_milp(n_instances, quick) -> dict`` runs, in one process and on the same instances:

(a) the reused :class:`companion.local_problem.LocalProblem` (time limit off),
(b) a fresh highspy model built per instance (same formulation, ``LocalProblem`` constructed
    each time: structure build + passModel + solve),
(c) the cvxpy reference rebuilt per instance (fewer instances: it is slow),

on planar N = 10, 2 neighbours, 2 obstacles, with states from the paper scenario
(configs/paper_six_uav.toml): the team flies it in-process (:func:`companion.team.run_team`),
snapshots are taken along the way and perturbed, and each instance is assembled by the
vehicle's own :meth:`VehicleScheme.local_input` (graph, Xi_v, zone and gain from the off-line
design), keeping those with exactly two neighbours and the two obstacles. Prints nothing.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from companion.config import DEFAULT_CONFIG, Scenario, load_scenario
from companion.local_problem import LocalInput, LocalProblem, LocalProblemParams

__all__ = ["bench_milp", "paper_params", "paper_instances"]


def paper_params(scenario: Scenario | None = None, **overrides) -> LocalProblemParams:
    """LocalProblemParams of the paper preset as the scheme builds them, with overrides."""
    from companion.scheme import local_params
    from companion.sets import design_sets

    sc = scenario or load_scenario(DEFAULT_CONFIG)
    return dataclasses.replace(local_params(sc, design_sets(sc)), **overrides)


_RUN_CACHE: dict = {}


def paper_instances(
    n_instances: int, seed: int = 0, scenario: Scenario | None = None, duration_s: float = 30.0
) -> list[LocalInput]:
    """Instances along the paper scenario's way from line abreast to the triangle.

    Snapshots of an in-process run at random steps, for a random vehicle i, positions perturbed
    by N(0, 0.05 m) and velocities by N(0, 0.02 m/s) (scaled back inside Xi_v), assembled by
    the scheme exactly as in flight; only instances with 2 neighbours and 2 obstacles are kept.
    """
    from companion.scheme import PeerInfo, VehicleScheme
    from companion.team import run_team

    sc = scenario or load_scenario(DEFAULT_CONFIG)
    key = (sc.source, duration_s)
    if key not in _RUN_CACHE:
        _RUN_CACHE[key] = run_team(sc, duration_s=duration_s)
    run = _RUN_CACHE[key]
    schemes = [VehicleScheme(sc, k, design=run.design) for k in range(sc.n_vehicles)]
    H, h = run.design.xi_v.H, run.design.xi_v.h
    rng = np.random.default_rng(seed)
    n = sc.model.dimensions
    ids = run.ids
    out: list[LocalInput] = []
    for _ in range(50 * n_instances):
        if len(out) >= n_instances:
            break
        step = int(rng.integers(0, len(run.t_s)))
        X = np.concatenate([run.pos_m[step, :, :n], run.vel_m_s[step, :, :n]], axis=1)
        X[:, :n] += rng.normal(0, 0.05, (len(ids), n))
        X[:, n:] += rng.normal(0, 0.02, (len(ids), n))
        for v in range(len(ids)):  # keep every velocity inside Xi_v (16c)(16d)
            ratio = float(np.max(H @ X[v, n:] / h))
            if ratio > 1.0:
                X[v, n:] /= ratio * (1.0 + 1e-6)
        i = int(rng.integers(0, len(ids)))
        peers = [
            PeerInfo(
                id=ids[j],
                x=X[j],
                emergency=bool(run.mode[step, j]),
                r_e_pos_m=None if not run.mode[step, j] else run.r_e_m[step, j],
            )
            for j in range(len(ids))
            if j != i
        ]
        inp, nbrs, _ = schemes[i].local_input(float(run.t_s[step]), X[i], peers)
        if len(nbrs) == 2 and len(inp.obstacles) == 2:
            out.append(inp)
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
    if not insts:
        return {"error": "no instance with 2 neighbours and 2 obstacles along the paper run"}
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
