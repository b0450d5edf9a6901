"""Benchmark of the local MILP P_i(t) (issues 3, 10, 12; DESIGN section 3).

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

``bench_belief(instance_set, n_instances)`` times the reused model on instances of the robust
scheme on a belief model with extra (lag, delay) states, collected by :func:`belief_instances`
from an in-process run (:func:`companion.team.run_team`): every P_i(t) the vehicles' schemes
pass to their :class:`~companion.local_problem.LocalProblemCache` during the flight is
recorded as it is (``VehicleScheme._step_robust`` assembles it: nominal state z, tightened
boxes, ranged (16c) rows over the augmented state), with the scheme's own parameters. Sets:

* ``combined``: the paper preset on issue 10's combined rung (lag 0.3 s, noise, gusts, lossy
  late link; ``tools.bench_robustness.rung_scenario``), 6 vehicles, 2 obstacles, belief
  state (p, v, a) per axis. The pre-flight check refuses its start speed (outside the robust
  Xi_v, BENCHMARKS.md), so it is flown without the check: the instances are what the scheme
  solves then, emergencies included.
* ``px4``: configs/launch_three_px4.toml with its plant pinned to the px4-sih-accel
  identification (delay 0.111 s, tau 0.049 s, drag 0.56/s; the companions believe the plant):
  belief state (p, v, a, one delay buffer) per axis, 3 vehicles, no obstacle.

The solver limit is lifted during the collection (10 s, as bench_robustness does), so the
instances do not depend on the machine's speed. Each instance is timed with the time limit
off, min of ``repeats`` passes over the set (one reused model per set, instances in a seeded
random order), wall time of ``LocalProblem.solve`` (Python included) next to HiGHS's own time.

CLI: ``python3 -m tools.bench_milp --set paper|combined|px4|all [--n N] [--json]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from companion.config import DEFAULT_CONFIG, Scenario, load_scenario
from companion.local_problem import LocalInput, LocalProblem, LocalProblemParams

__all__ = [
    "bench_milp",
    "bench_belief",
    "belief_instances",
    "belief_scenario",
    "time_instances",
    "paper_params",
    "paper_instances",
    "BELIEF_SETS",
    "main",
]

ROOT = Path(__file__).resolve().parents[1]
BELIEF_SETS = ("combined", "px4")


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
    n_instances: int = 200,
    quick: bool = False,
    seed: int = 0,
    belief_sets: tuple[str, ...] = (),
    **param_overrides,
) -> dict:
    """Run the benchmark; returns a dict (prints nothing).

    Keys: ``reused``, ``fresh``, ``cvxpy`` (each p50_ms, p95_ms, max_ms, mean_gap, n),
    ``milp_p95_ms`` (reused), ``milp_vs_cvxpy_ratio`` (cvxpy p50 / reused p50 on the same
    instances), ``statuses`` (reused: counts), ``n_binaries``, ``mean_free_binaries``; with
    ``belief_sets`` (e.g. ``BELIEF_SETS``) also ``belief``: :func:`bench_belief` of each set
    (without the per-instance lists), ``n_instances`` each.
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
    belief = {}
    for name in belief_sets:
        r = bench_belief(name, n_instances, seed)
        belief[name] = {k: v for k, v in r.items() if k not in ("times_ms", "objectives")}
    return {
        **({"belief": belief} if belief else {}),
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


# ------------------------------------------------------------------------ belief-model instances


def belief_scenario(instance_set: str, duration_s: float = 40.0) -> Scenario:
    """The scenario of a belief instance set (module docstring), solver limit lifted."""
    if instance_set == "combined":
        from tools.bench_robustness import rung_scenario

        return rung_scenario("combined", duration_s)  # time_limit_s = 10 s there
    if instance_set == "px4":
        import tomllib

        from companion.config import parse_scenario

        path = ROOT / "configs" / "launch_three_px4.toml"
        d = tomllib.loads(path.read_text())
        # pinned to the px4-sih-accel identification, so the set stays the same when the
        # config moves to another preset
        d.setdefault("plant", {})["preset"] = "px4-sih-accel"
        d["rhc"]["time_limit_s"] = 10.0
        return parse_scenario(d, f"{path} (plant px4-sih-accel)")
    raise ValueError(f"unknown instance set {instance_set!r}; expected one of {BELIEF_SETS}")


_BELIEF_CACHE: dict = {}


def _record_flight(instance_set: str, duration_s: float) -> list[tuple]:
    """Every (params, LocalInput) the schemes solve in one in-process flight, in order."""
    from companion.local_problem import LocalProblemCache
    from companion.team import run_team

    key = (instance_set, duration_s)
    if key in _BELIEF_CACHE:
        return _BELIEF_CACHE[key]
    sc = belief_scenario(instance_set, duration_s)
    seen: list[tuple] = []
    original = LocalProblemCache.solve

    def recording(self, inp, warm_start=None):
        seen.append((self.params, inp))
        return original(self, inp, warm_start)

    LocalProblemCache.solve = recording  # the seam: what the scheme passes, as it passes it
    try:
        run_team(sc, duration_s=duration_s, check=instance_set != "combined")
    finally:
        LocalProblemCache.solve = original
    _BELIEF_CACHE[key] = seen
    return seen


def belief_instances(
    instance_set: str, n_instances: int, seed: int = 0, duration_s: float = 40.0
) -> tuple[LocalProblemParams, list[LocalInput]]:
    """``n_instances`` P_i(t) instances of a belief set (module docstring), drawn at random
    (seeded) from the flight, keeping the set's structure (2 neighbours and the scenario's
    obstacle count). Returns the scheme's parameters (time limit off) and the instances."""
    seen = _record_flight(instance_set, duration_s)
    n_obs = len(belief_scenario(instance_set, duration_s).obstacles)
    keep = [
        (p, inp)
        for p, inp in seen
        if np.asarray(inp.x_neighbours).shape[0] == 2 and len(inp.obstacles) == n_obs
    ]
    if not keep:
        raise RuntimeError(f"{instance_set}: no instance with 2 neighbours and {n_obs} obstacles")
    rng = np.random.default_rng(seed)
    pick = rng.permutation(len(keep))[: min(n_instances, len(keep))]
    params = dataclasses.replace(keep[0][0], time_limit_s=float("inf"))
    return params, [keep[int(i)][1] for i in pick]


def time_instances(
    params: LocalProblemParams, insts: list[LocalInput], repeats: int = 3, n_obstacles=None
) -> dict:
    """Min-of-``repeats`` wall time per instance on one reused model, and what the solver did:
    free binaries, B&B LPs, the LP HiGHS saw (columns x rows), HiGHS time; summaries."""
    k = np.asarray(insts[0].x_neighbours).shape[0]
    o = len(insts[0].obstacles) if n_obstacles is None else n_obstacles
    prob = LocalProblem(params, k, o)
    wall = np.full(len(insts), np.inf)
    highs = np.full(len(insts), np.inf)
    free, lps, cols, rows, objs, statuses = [], [], [], [], [], {}
    for rep in range(repeats):
        for i, inp in enumerate(insts):
            t0 = time.perf_counter()
            res = prob.solve(inp)
            wall[i] = min(wall[i], time.perf_counter() - t0)
            highs[i] = min(highs[i], res.stats.solve_time_s)
            if rep == 0:
                free.append(res.stats.n_binaries_free)
                lps.append(res.stats.nodes)
                cols.append(prob.h.getNumCol())
                rows.append(prob.h.getNumRow())
                objs.append(res.stats.objective)
                statuses[res.status.value] = statuses.get(res.status.value, 0) + 1
    ms = wall * 1e3

    def pct(a, q):
        return round(float(np.percentile(a, q)), 2)

    return {
        "n": len(insts),
        "p50_ms": pct(ms, 50),
        "p95_ms": pct(ms, 95),
        "max_ms": round(float(ms.max()), 2),
        "highs_p50_ms": pct(highs * 1e3, 50),
        "highs_p95_ms": pct(highs * 1e3, 95),
        "python_p50_ms": pct(ms - highs * 1e3, 50),
        "statuses": statuses,
        "n_binaries": prob.st.n_binaries,
        "structure_cols_rows": [prob.st.ncol, prob.st.nrow],
        "mean_free_binaries": round(float(np.mean(free)), 2),
        "p95_free_binaries": pct(free, 95),
        "mean_bnb_lps": round(float(np.mean(lps)), 2),
        "p95_bnb_lps": pct(lps, 95),
        "median_lp_cols_rows": [int(np.median(cols)), int(np.median(rows))],
        "objectives": [float(x) for x in objs],
        "n_states": params.n_states,
        "times_ms": [round(float(x), 3) for x in ms],
    }


def bench_belief(
    instance_set: str, n_instances: int = 200, seed: int = 0, repeats: int = 3, **overrides
) -> dict:
    """Time the reused model on a belief set (``combined`` or ``px4``) or on ``paper``."""
    if instance_set == "paper":
        params = paper_params(time_limit_s=float("inf"))
        insts = paper_instances(n_instances, seed=seed)
    else:
        params, insts = belief_instances(instance_set, n_instances, seed=seed)
    params = dataclasses.replace(params, **overrides)
    out = time_instances(params, insts, repeats)
    out["set"] = instance_set
    return out


def main(argv: list[str] | None = None) -> int:  # pragma: no cover - thin CLI
    ap = argparse.ArgumentParser(prog="python3 -m tools.bench_milp", description=__doc__)
    ap.add_argument("--set", default="all", choices=("paper", *BELIEF_SETS, "all"))
    ap.add_argument("--n", type=int, default=200, help="instances per set")
    ap.add_argument("--repeats", type=int, default=3, help="passes over the set (min taken)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", metavar="FILE", help="write every figure (per-instance too)")
    args = ap.parse_args(argv)
    sets = ("paper", *BELIEF_SETS) if args.set == "all" else (args.set,)
    results = {}
    print("| set | nx | n | p50 ms | p95 ms | max ms | HiGHS p95 | free bin. | B&B LPs | LP |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name in sets:
        r = bench_belief(name, args.n, args.seed, args.repeats)
        results[name] = r
        c, w = r["median_lp_cols_rows"]
        print(
            f"| {name} | {r['n_states']} | {r['n']} | {r['p50_ms']} | {r['p95_ms']} | "
            f"{r['max_ms']} | {r['highs_p95_ms']} | {r['mean_free_binaries']} | "
            f"{r['mean_bnb_lps']} | {c} x {w} |"
        )
        sys.stdout.flush()
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
