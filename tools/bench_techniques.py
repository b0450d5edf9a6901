"""Benchmarks of issue 4: the centralized baseline and the Section V techniques, on and off.

* :func:`bench_centralized`: the decentralized scheme (``run_team``, with dead-lock recovery)
  against one centralized RHC over the whole cluster (:func:`companion.centralized.
  run_centralized`, N = 10 and longer) on the head-on swap, the four-crossing and optionally the
  paper scenario: time to formation, cost proxies, emergencies, recoveries, solve times, wall.
* :func:`bench_techniques`: ONE fixed Monte-Carlo set (``run_campaign``, fixed seed, the default
  :class:`~companion.randomize.RandomizeOptions`) flown once per variant; a variant changes only
  ``scenario.rhc`` inside the flight (the ``fly`` seam), so every variant flies the identical
  randomized scenarios: right of way off / on, slack (19)-(22) off (d_safe = 0) / on, hybrid
  speed relaxation (V-A) off / on.

Never asserts; the figures go to docs/techniques_results.md / BENCHMARKS.md with the command::

    python3 -m tools.bench_techniques centralized [--quick] [--json OUT]
    python3 -m tools.bench_techniques techniques --runs 30 --duration 40 --jobs 2 --seed 11
"""

from __future__ import annotations

import argparse
import functools
import json
import logging
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from companion.config import DEFAULT_CONFIG, Scenario, load_scenario
from companion.team import TeamRun, run_team, summarize

log = logging.getLogger(__name__)

__all__ = [
    "cost_proxies",
    "swap_scenario",
    "four_crossing_scenario",
    "bench_centralized",
    "fly_variant",
    "VARIANTS",
    "bench_techniques",
    "techniques_markdown",
    "clean_options",
    "centralized_markdown",
    "main",
]

ROOT = Path(__file__).resolve().parents[1]


def _build(*args, **kw) -> Scenario:
    try:
        from tests.scenarios import build
    except ImportError:  # run from outside the repository root
        sys.path.insert(0, str(ROOT))
        from tests.scenarios import build
    return build(*args, **kw)


def swap_scenario(duration_s: float = 45.0) -> Scenario:
    """Two vehicles 14 m apart swapping places head on (tests/test_team.py)."""
    return _build([[0.0, 0.0], [14.0, 0.0]], [[14.0, 0.0], [0.0, 0.0]], duration_s=duration_s)


def four_crossing_scenario(duration_s: float = 100.0) -> Scenario:
    """Four vehicles on a 12 m cross, each to the opposite arm (tests/test_team.py)."""
    r = 12.0
    starts = [[r, 0.0], [0.0, r], [-r, 0.0], [0.0, -r]]
    targets = [[-r, 0.0], [0.0, -r], [r, 0.0], [0.0, r]]
    return _build(starts, targets, duration_s=duration_s, name="four_crossing")


def cost_proxies(run: TeamRun) -> dict:
    """Cost proxies of a flown run, measured on the plant, the same for any controller.

    ``slot_error_m_s`` = sum over steps and vehicles of ``|p - (r(t) + s)|_1 Ts``;
    ``input_effort_m_s`` = sum of ``|u|_1 Ts`` (commanded accelerations).
    """
    s = run.scenario
    n = s.model.dimensions
    ts = s.model.period_s
    ref = s.formation.reference_start_m[:n] + np.outer(
        run.t_s, s.formation.reference_velocity_m_s[:n]
    )
    err = run.pos_m[:, :, :n] - ref[:, None, :] - s.formation.slots_m[None, :, :n]
    return {
        "slot_error_m_s": float(np.abs(err).sum() * ts),
        "input_effort_m_s": float(np.abs(run.u_m_s2).sum() * ts),
        "final_max_slot_error_m": float(np.max(np.linalg.norm(err[-1], axis=1))),
    }


def _row(run: TeamRun, wall_s: float, per_period_ms: np.ndarray | None = None) -> dict:
    sm = summarize(run)
    row = {
        "time_to_formation_s": sm["time_to_formation_s"],
        **cost_proxies(run),
        "emergency_events": sm["emergency_events"],
        "deadlock_recoveries": sm["deadlock_recoveries"],
        "collisions": sm["collisions"],
        "obstacle_intrusions": sm["obstacle_intrusions"],
        "min_separation_m": sm["min_separation_m"],
        "solve_ms": sm["solve_time_ms"],
        "wall_s": wall_s,
    }
    first = [r[0] for r in run.reason]  # centralized: the same for every vehicle
    row["steps_infeasible_v0"] = first.count("infeasible")
    row["steps_timeout_v0"] = first.count("timeout")
    if per_period_ms is not None:  # the centralized solve: one per period
        row["solve_ms"] = {
            "p50": float(np.percentile(per_period_ms, 50)),
            "p95": float(np.percentile(per_period_ms, 95)),
            "max": float(np.max(per_period_ms)),
        }
    return row


def bench_centralized(quick: bool = False) -> dict:
    """Decentralized (with recovery) vs centralized RHC on the swap, the cross, the paper run.

    Returns ``{scenario: {method: row}}`` with ``method`` in ``decentralized``, ``central_N10``,
    ``central_N<long>``; a row as :func:`_row` (solve times: per vehicle-step for the
    decentralized scheme, per period (one joint MILP) for the centralized one).
    """
    from companion.centralized import run_centralized
    from companion.sets import design_sets

    cases = [("head_on_swap", swap_scenario(), (10, 20) if quick else (10, 20, 30))]
    cases.append(("four_crossing", four_crossing_scenario(), (10,) if quick else (10, 20)))
    if not quick:
        paper = load_scenario(DEFAULT_CONFIG)
        cases.append(("paper_six_uav", paper, (10,)))
    out: dict = {}
    for name, s, horizons in cases:
        design = design_sets(s)
        res: dict = {}
        t0 = time.perf_counter()
        run = run_team(s, design=design)
        res["decentralized"] = _row(run, time.perf_counter() - t0)
        for N in horizons:
            t0 = time.perf_counter()
            run = run_centralized(s, horizon=N, design=design, keep_plans=False)
            res[f"central_N{N}"] = _row(run, time.perf_counter() - t0, run.extras["solve_ms"])
            res[f"central_N{N}"]["time_limit_s"] = run.extras["time_limit_s"]
        res["duration_s"] = s.sim.duration_s
        out[name] = res
        log.info("bench_centralized %s done", name)
    return out


# --------------------------------------------------------------------------- techniques on/off


def fly_variant(
    scenario: Scenario,
    duration_s: float | None = None,
    *,
    rhc_changes: tuple[tuple[str, object], ...] = (),
) -> TeamRun:
    """``run_team`` on ``scenario`` with ``scenario.rhc`` fields replaced (the ``fly`` seam of
    ``run_campaign``): the randomized scenario itself is unchanged."""
    s = (
        replace(scenario, rhc=replace(scenario.rhc, **dict(rhc_changes)))
        if rhc_changes
        else scenario
    )
    return run_team(s, duration_s=duration_s)


#: variant name -> rhc fields changed from the randomized config (paper preset: right of way on,
#: d_safe 2 ft, hybrid speed relaxation off)
VARIANTS: dict[str, tuple[tuple[str, object], ...]] = {
    "baseline": (),
    "right_of_way_off": (("right_of_way", False),),
    "slack_off_d_safe_0": (("d_safe_m", 0.0),),
    "hybrid_speed_relaxation_on": (("hybrid_speed_relaxation", True),),
}


def clean_options():
    """The default randomization with every disturbance off (no wind, inner-loop lag, sensor
    noise, peer delay or loss): geometry (starts, headings, shapes, obstacles) only."""
    from companion.randomize import RandomizeOptions

    z = (0.0, 0.0)
    return RandomizeOptions(
        wind_gust_m_s2=z,
        inner_loop_tau_s=z,
        position_noise_m=z,
        velocity_noise_m_s=z,
        peer_delay_steps=(0, 0),
        peer_loss=z,
    )


def _variant_row(agg: dict, wall_s: float) -> dict:
    e = agg["emergency"]
    return {
        "runs_ok": agg["runs_ok"],
        "runs_failed": agg["runs_failed"],
        "events_per_vehicle_minute": e["events_per_vehicle_minute"],
        "events_total": e["events_total"],
        "fraction_runs_with_emergency": e["fraction_of_runs_with_any"],
        "completion_rate": agg["completion_rate"],
        "mean_time_to_formation_s": agg.get("_mean_ttf"),
        "collisions": agg["collisions_total"],
        "obstacle_intrusions": agg["obstacle_intrusions_total"],
        "min_separation_m": agg["min_separation_m"]["min"],
        "min_separation_p5_m": agg["min_separation_m"]["p5"],
        "deadlock_recoveries": agg["deadlock_recoveries_total"],
        "solve_p95_ms": agg["solve_time_ms"]["p95"],
        "deadline_miss_rate": agg["deadline_miss_rate"],
        "wall_s": wall_s,
    }


def _mean_ttf(out: Path) -> float | None:
    ttf = []
    for f in sorted((out / "runs").glob("*/summary.json")):
        v = json.loads(f.read_text()).get("time_to_formation_s")
        if v is not None:
            ttf.append(v)
    return float(np.mean(ttf)) if ttf else None


def bench_techniques(
    runs: int = 30,
    duration_s: float = 40.0,
    jobs: int = 2,
    seed: int = 11,
    *,
    variants: Sequence[str] | None = None,
    base: Scenario | None = None,
    out: str | Path | None = None,
    extra_baseline_seeds: Sequence[int] = (),
    progress: bool = False,
    options=None,
) -> dict:
    """Each Section V technique on and off on one fixed Monte-Carlo set.

    Parameters
    ----------
    runs, duration_s, jobs, seed
        Campaign size, flight time per run, worker processes, campaign seed (the set).
    variants : sequence of str, optional
        Keys of :data:`VARIANTS` (default all).
    base : Scenario, optional
        Default the paper preset.
    out : path, optional
        Campaign directories go to ``out/<variant>``; default a temporary directory.
    extra_baseline_seeds : sequence of int
        Also fly the baseline on these other seeds (other sets): the spread between sets.
    options : RandomizeOptions, optional
        Default ``RandomizeOptions()`` (the default randomization); see :func:`clean_options`.

    Returns
    -------
    dict with ``variants`` {name: row}, ``baseline_other_seeds`` {seed: row} and the settings.
    """
    from tools.montecarlo_cmd import run_campaign

    base = base if base is not None else load_scenario(DEFAULT_CONFIG)
    names = list(variants) if variants is not None else list(VARIANTS)
    tmp = None
    if out is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench_techniques_")
        out = tmp.name
    out = Path(out)
    result: dict = {
        "runs": runs,
        "duration_s": duration_s,
        "jobs": jobs,
        "seed": seed,
        "base": base.name,
        "variants": {},
        "baseline_other_seeds": {},
        "options": "default" if options is None else repr(options),
    }

    def one(name: str, changes, sd: int, d: Path) -> dict:
        fly = functools.partial(fly_variant, rhc_changes=changes)
        t0 = time.perf_counter()
        agg = run_campaign(
            base,
            runs,
            sd,
            jobs,
            d,
            duration_s=duration_s,
            options=options,
            progress=progress,
            plot=False,
            fly=fly,
        )
        agg["_mean_ttf"] = _mean_ttf(d)
        row = _variant_row(agg, time.perf_counter() - t0)
        log.info("bench_techniques %s seed %d: %s", name, sd, row)
        return row

    try:
        for name in names:
            result["variants"][name] = one(name, VARIANTS[name], seed, out / name)
        for sd in extra_baseline_seeds:
            result["baseline_other_seeds"][str(sd)] = one(
                "baseline", (), sd, out / f"baseline_seed{sd}"
            )
    finally:
        if tmp is not None:
            tmp.cleanup()
    return result


# ----------------------------------------------------------------------------------- markdown


def _f(v, spec=".2f") -> str:
    if v is None:
        return "—"
    return f"{v:{spec}}"


def techniques_markdown(res: dict) -> str:
    """The table of :func:`bench_techniques` as Markdown."""
    head = (
        "| variant | seed | em. events / veh-min | runs with em. | completed | mean TTF [s] "
        "| collisions | min sep [m] | p5 sep [m] | recoveries | solve p95 [ms] | deadline misses "
        "| wall [s] |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    rows = [(k, res["seed"], v) for k, v in res["variants"].items()]
    rows += [("baseline", int(sd), v) for sd, v in res["baseline_other_seeds"].items()]
    body = ""
    for name, sd, r in rows:
        body += (
            f"| {name} | {sd} | {_f(r['events_per_vehicle_minute'], '.3f')} "
            f"| {_f(100 * r['fraction_runs_with_emergency'], '.0f')} % "
            f"| {_f(None if r['completion_rate'] is None else 100 * r['completion_rate'], '.0f')} %"
            f" | {_f(r['mean_time_to_formation_s'], '.1f')} | {r['collisions']} "
            f"| {_f(r['min_separation_m'])} | {_f(r['min_separation_p5_m'])} "
            f"| {r['deadlock_recoveries']} | {_f(r['solve_p95_ms'], '.1f')} "
            f"| {_f(None if r['deadline_miss_rate'] is None else 100 * r['deadline_miss_rate'])}"
            f" % | {_f(r['wall_s'], '.0f')} |\n"
        )
    return head + body


def centralized_markdown(res: dict) -> str:
    """The table of :func:`bench_centralized` as Markdown."""
    head = (
        "| scenario | method | TTF [s] | slot error [m s] | input effort [m/s] | final max "
        "slot err [m] | em. events | recoveries | collisions | min sep [m] | solve p50 / p95 / "
        "max [ms] | wall [s] |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    body = ""
    for sc, methods in res.items():
        for m, r in methods.items():
            if not isinstance(r, dict):
                continue
            st = r["solve_ms"]
            body += (
                f"| {sc} | {m} | {_f(r['time_to_formation_s'], '.1f')} "
                f"| {_f(r['slot_error_m_s'], '.0f')} | {_f(r['input_effort_m_s'], '.1f')} "
                f"| {_f(r['final_max_slot_error_m'])} | {r['emergency_events']} "
                f"| {r['deadlock_recoveries']} | {r['collisions']} | {_f(r['min_separation_m'])} "
                f"| {_f(st['p50'], '.1f')} / {_f(st['p95'], '.1f')} / {_f(st['max'], '.0f')} "
                f"| {_f(r['wall_s'], '.1f')} |\n"
            )
    return head + body


# the local problem's code: the package module and the modules split from it
_LP_GLOB = "companion/local_problem*.py"


def _local_problem_files() -> list:
    return sorted((ROOT / "companion").glob("local_problem*.py"))


def _local_problem_rev() -> str:
    try:
        return subprocess.run(
            ["git", "log", "-1", "--format=%h", "--", _LP_GLOB],
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=False,
        ).stdout.strip()
    except OSError:
        return "?"


def _local_problem_state() -> dict:
    """Commit of the local problem's modules, whether the working tree differs from it, and
    their content hash (the code actually imported)."""
    import hashlib

    dirty = subprocess.run(
        ["git", "diff", "--quiet", "--", _LP_GLOB], cwd=ROOT, check=False
    ).returncode
    h = hashlib.sha256()
    for f in _local_problem_files():
        h.update(f.read_bytes())
    return {
        "commit": _local_problem_rev(),
        "working_tree_modified": bool(dirty),
        "sha256_12": h.hexdigest()[:12],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python3 -m tools.bench_techniques")
    sub = ap.add_subparsers(dest="what", required=True)
    c = sub.add_parser("centralized")
    c.add_argument("--quick", action="store_true")
    c.add_argument("--json", default=None)
    t = sub.add_parser("techniques")
    t.add_argument("--runs", type=int, default=30)
    t.add_argument("--duration", type=float, default=40.0)
    t.add_argument("--jobs", type=int, default=2)
    t.add_argument("--seed", type=int, default=11)
    t.add_argument("--variants", nargs="*", default=None)
    t.add_argument("--extra-seeds", type=int, nargs="*", default=())
    t.add_argument("--out", default=None)
    t.add_argument("--json", default=None)
    t.add_argument("--clean", action="store_true", help="no disturbances (clean_options)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from tools.bench import machine

    t0 = time.perf_counter()
    rev_start = _local_problem_state()
    if args.what == "centralized":
        res = bench_centralized(quick=args.quick)
        md = centralized_markdown(res)
    else:
        res = bench_techniques(
            args.runs,
            args.duration,
            args.jobs,
            args.seed,
            variants=args.variants,
            out=args.out,
            extra_baseline_seeds=args.extra_seeds,
            progress=True,
            options=clean_options() if args.clean else None,
        )
        md = techniques_markdown(res)
    meta = {
        "machine": machine(),
        "local_problem_rev_start": rev_start,
        "local_problem_rev": _local_problem_state(),
        "total_wall_s": time.perf_counter() - t0,
    }
    print(md)
    print(json.dumps(meta))
    if args.json:
        Path(args.json).write_text(json.dumps({"result": res, "meta": meta}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
