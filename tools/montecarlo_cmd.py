"""``formation montecarlo [CONFIG] --runs N --seed S --out DIR [--jobs J] [--duration S]``.

Flies N scenarios randomized from CONFIG (:func:`companion.randomize.randomize`, "the default
randomization") in parallel processes and writes

    DIR/runs/<k>/summary.json    per-run summary (DESIGN §1) + the run's index, seed, status
    DIR/runs/<k>/scenario.toml   the randomized scenario (``formation sim`` flies it again)
    DIR/runs/<k>/traceback.txt   only for a run that raised (recorded failed; the campaign goes on)
    DIR/aggregate.json           collisions, separation distribution, emergency and completion
                                 rates, pooled solve-time percentiles, deadline miss rate
    DIR/montecarlo.png           min-separation histogram with the collision line, emergencies

With ``--save-runs`` every run directory also gets the vehicle CSVs and design.json, so that
``formation report DIR/runs/<k>`` draws it. Run k's scenario depends only on (CONFIG, S, k) and
the randomization options, not on J. Exit status: 0; 3 if any run collided; 1 if a run failed
(and none collided); 2 on a bad config.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import multiprocessing
import os
import sys
import time
import traceback
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from companion.config import DEFAULT_CONFIG, ConfigError, Scenario, load_scenario
from companion.randomize import RandomizeOptions, randomize, scenario_toml

log = logging.getLogger(__name__)

__all__ = ["run_campaign", "aggregate", "run_seed_sequence", "randomized_scenario", "main"]

EXIT_COLLISION = 3
EXIT_FAILED = 1

# summary keys copied into the per-run record the aggregate is computed from
_RECORD_KEYS = (
    "collisions",
    "collision_pairs",
    "min_separation_m",
    "collision_distance_m",
    "obstacle_intrusions",
    "emergency_events",
    "emergency_steps",
    "time_to_formation_s",
    "deadline_misses",
    "steps",
    "vehicles",
    "duration_s",
    "deadlock_recoveries",
)


def run_seed_sequence(seed: int, k: int) -> np.random.SeedSequence:
    """The seed sequence of run ``k`` of a campaign seeded ``seed`` (independent of the others
    and of the number of processes)."""
    return np.random.SeedSequence(entropy=seed, spawn_key=(k,))


def randomized_scenario(
    base: Scenario, seed: int, k: int, options: RandomizeOptions | None = None
) -> Scenario:
    """Run ``k``'s scenario: ``randomize`` with run ``k``'s generator, named ``<base>_mc<k>``."""
    rng = np.random.default_rng(run_seed_sequence(seed, k))
    s = randomize(base, rng, options)
    name = f"{base.name}_mc{k}"
    return replace(s, name=name, source=f"{base.source}#mc{seed}/{k}", raw={**s.raw, "name": name})


def _run_one(
    base: Scenario,
    seed: int,
    k: int,
    options: RandomizeOptions | None,
    duration_s: float | None,
    run_dir: str,
    save_run: bool,
    fly: Callable | None = None,
) -> dict:
    """Worker: randomize, fly, summarize, write. Never raises: a failure is a record."""
    d = Path(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    rec: dict = {"run": k, "status": "failed"}
    t0 = time.perf_counter()
    try:
        scenario = randomized_scenario(base, seed, k, options)
        rec["sim_seed"] = scenario.sim.seed
        (d / "scenario.toml").write_text(scenario_toml(scenario))
        from companion.team import run_team, summarize

        run = (fly or run_team)(scenario, duration_s=duration_s)
        summary = summarize(run)
        wall = time.perf_counter() - t0
        summary.update({"run": k, "status": "ok", "campaign_seed": seed, "wall_time_s": wall})
        if save_run:
            from tools.sim_cmd import write_run

            write_run(run, summary, d)  # keeps our scenario.toml: the source is not a file
        (d / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        solved = np.array([[r != "bad_state" for r in row] for row in run.reason], dtype=bool)
        rec.update({key: summary.get(key) for key in _RECORD_KEYS})
        rec.update(
            status="ok",
            emergency_any=bool(summary["emergency_events"] > 0),
            solve_ms=run.solve_ms[solved].astype(np.float32) if solved.size else np.zeros(0),
            wall_time_s=wall,
        )
    except Exception as e:  # noqa: BLE001 - a failed run is recorded, the campaign goes on
        tb = traceback.format_exc()
        (d / "traceback.txt").write_text(tb)
        err = f"{type(e).__name__}: {e}"
        rec.update(error=err, wall_time_s=time.perf_counter() - t0)
        (d / "summary.json").write_text(
            json.dumps(
                {"run": k, "status": "failed", "error": err, "campaign_seed": seed}, indent=2
            )
            + "\n"
        )
    return rec


def _pct(x: np.ndarray, q: float) -> float | None:
    return float(np.percentile(x, q)) if x.size else None


def aggregate(records: list[dict], *, seed: int, base_name: str, options: RandomizeOptions) -> dict:
    """Campaign figures from the per-run records (sorted by run index). Timing (wall times) goes
    under ``"timing"`` only, so the rest is deterministic for a fixed seed."""
    records = sorted(records, key=lambda r: r["run"])
    ok = [r for r in records if r["status"] == "ok"]
    failed = [r for r in records if r["status"] != "ok"]
    min_sep = np.array([r["min_separation_m"] for r in ok], float)
    collided = [r for r in ok if r["collisions"]]
    veh_min = sum(r["vehicles"] * r["duration_s"] / 60.0 for r in ok)
    events = sum(r["emergency_events"] for r in ok)
    ttf = np.array([r["time_to_formation_s"] for r in ok if r["time_to_formation_s"] is not None])
    solve = np.concatenate([r["solve_ms"] for r in ok]) if ok else np.zeros(0)
    steps = sum(r["steps"] * r["vehicles"] for r in ok)
    misses = sum(r["deadline_misses"] for r in ok)
    n_ok = max(len(ok), 1)
    return {
        "base_scenario": base_name,
        "seed": seed,
        "runs": len(records),
        "runs_ok": len(ok),
        "runs_failed": len(failed),
        "failed": [{"run": r["run"], "error": r.get("error", "")} for r in failed],
        "collisions_total": int(sum(r["collisions"] for r in ok)),
        "runs_with_collision": len(collided),
        "collided_runs": [{"run": r["run"], "pairs": r["collision_pairs"]} for r in collided],
        "collision_distance_m": ok[0]["collision_distance_m"] if ok else None,
        "min_separation_m": {
            "min": float(min_sep.min()) if min_sep.size else None,
            "p5": _pct(min_sep, 5),
            "p50": _pct(min_sep, 50),
        },
        "obstacle_intrusions_total": int(sum(r["obstacle_intrusions"] for r in ok)),
        "emergency": {
            "events_total": int(events),
            "events_per_vehicle_minute": events / veh_min if veh_min > 0 else None,
            "fraction_of_runs_with_any": sum(r["emergency_any"] for r in ok) / n_ok,
        },
        "completion_rate": len(ttf) / n_ok if ok else None,
        "time_to_formation_s": {
            "p50": _pct(ttf, 50),
            "max": float(ttf.max()) if ttf.size else None,
        },
        "deadlock_recoveries_total": int(sum(r.get("deadlock_recoveries") or 0 for r in ok)),
        "solve_time_ms": {
            "samples": int(solve.size),
            "p50": _pct(solve, 50),
            "p95": _pct(solve, 95),
            "max": float(solve.max()) if solve.size else None,
        },
        "deadline_miss_rate": misses / steps if steps else None,
        "randomize_options": asdict(options),
        "timing": {"run_wall_time_s_total": float(sum(r.get("wall_time_s", 0.0) for r in records))},
    }


def plot_campaign(records: list[dict], agg: dict, path: Path) -> Path:
    """Histogram of the per-run minimum separation with the collision distance, and of the
    emergency events per run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in records if r["status"] == "ok"]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.5))
    sep = np.array([r["min_separation_m"] for r in ok], float)
    if sep.size:
        a1.hist(sep, bins=max(5, min(50, int(math.sqrt(sep.size)) + 1)), color="C0", alpha=0.8)
    if agg["collision_distance_m"] is not None:
        a1.axvline(agg["collision_distance_m"], color="red", lw=1.5, label="collision distance")
    if agg["min_separation_m"]["p5"] is not None:
        a1.axvline(agg["min_separation_m"]["p5"], color="C1", ls="--", label="p5")
    a1.set_xlim(left=0)
    a1.yaxis.get_major_locator().set_params(integer=True)
    a1.set_xlabel("minimum separation over the run [m]")
    a1.set_ylabel("runs")
    a1.set_title(
        f"{agg['runs_ok']} runs: {agg['runs_with_collision']} with collision, "
        f"{agg['runs_failed']} failed"
    )
    a1.legend(fontsize=8)
    ev = np.array([r["emergency_events"] for r in ok], int)
    if ev.size:
        bins = np.arange(ev.max() + 2) - 0.5 if ev.max() <= 30 else 30
        a2.hist(ev, bins=bins, color="C3", alpha=0.8)
        a2.yaxis.get_major_locator().set_params(integer=True)
    e = agg["emergency"]
    rate = e["events_per_vehicle_minute"]
    a2.set_title(
        f"emergency events per run\n({'n/a' if rate is None else f'{rate:.2f}'} per vehicle-min, "
        f"{100 * e['fraction_of_runs_with_any']:.0f} % of runs with any)"
    )
    a2.set_xlabel("emergency events")
    a2.set_ylabel("runs")
    for a in (a1, a2):
        a.grid(alpha=0.3)
    fig.suptitle(f"Monte-Carlo campaign of {agg['base_scenario']}, seed {agg['seed']}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def run_campaign(
    base: Scenario,
    runs: int,
    seed: int,
    jobs: int | None,
    out: str | Path,
    duration_s: float | None = None,
    options: RandomizeOptions | None = None,
    *,
    progress: bool = True,
    save_runs: bool = False,
    plot: bool = True,
    fly: Callable | None = None,
) -> dict:
    """Fly ``runs`` randomized scenarios of ``base``; write and return the aggregate.

    Parameters
    ----------
    base : Scenario
    runs : int
    seed : int
        Campaign seed; run k uses :func:`run_seed_sequence` (seed, k).
    jobs : int or None
        Worker processes (None: ``os.cpu_count()``); 1 flies in this process.
    out : path
        Campaign directory (created).
    duration_s : float, optional
        Flight time per run (default: the base's). Also spreads the obstacles over the route
        flown in that time unless ``options.route_duration_s`` is set.
    options : RandomizeOptions, optional
        Default: ``RandomizeOptions()``.
    progress : bool
        tqdm progress bar on stderr.
    save_runs : bool
        Also write each run's vehicle CSVs and design.json (for ``formation report``).
    plot : bool
        Write montecarlo.png.
    fly : callable(scenario, duration_s=...) -> TeamRun, optional
        The flight (default :func:`companion.team.run_team`); a module-level function when
        ``jobs > 1`` (it is pickled to the workers). A seam for variants and fault injection.

    Notes
    -----
    Workers start by ``forkserver`` (they must not inherit HiGHS or tqdm threads), so a script
    calling this with ``jobs > 1`` needs the ``if __name__ == "__main__":`` guard.
    """
    if runs < 1:
        raise ValueError(f"runs: expected >= 1, got {runs}")
    opts = options if options is not None else RandomizeOptions()
    if duration_s is not None and opts.route_duration_s is None:
        opts = replace(opts, route_duration_s=float(duration_s))
    out = Path(out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    jobs = max(1, min(jobs or os.cpu_count() or 1, runs))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=runs, desc=f"montecarlo {base.name}", unit="run", file=sys.stderr)
    records: list[dict] = []
    n_coll = n_fail = 0

    def done(rec: dict) -> None:
        nonlocal n_coll, n_fail
        records.append(rec)
        n_fail += rec["status"] != "ok"
        n_coll += bool(rec.get("collisions"))
        if bar is not None:
            bar.set_postfix(collided=n_coll, failed=n_fail, refresh=False)
            bar.update(1)

    t0 = time.perf_counter()
    args = [
        (base, seed, k, opts, duration_s, str(out / "runs" / str(k)), save_runs, fly)
        for k in range(runs)
    ]
    if jobs == 1:
        for a in args:
            done(_run_one(*a))
    else:
        # forkserver: workers do not inherit this process's threads (tqdm, HiGHS)
        ctx = multiprocessing.get_context("forkserver")
        with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
            futs = {pool.submit(_run_one, *a): a[2] for a in args}
            for f in as_completed(futs):
                k = futs[f]
                try:
                    done(f.result())
                except (BrokenProcessPool, Exception) as e:  # noqa: BLE001 - a worker died
                    err = f"{type(e).__name__}: {e}"
                    d = out / "runs" / str(k)
                    d.mkdir(parents=True, exist_ok=True)
                    (d / "traceback.txt").write_text(err + "\n")
                    done({"run": k, "status": "failed", "error": err})
    if bar is not None:
        bar.close()
    agg = aggregate(records, seed=seed, base_name=base.name, options=opts)
    agg["timing"]["campaign_wall_time_s"] = time.perf_counter() - t0
    agg["timing"]["jobs"] = jobs
    (out / "aggregate.json").write_text(json.dumps(agg, indent=2) + "\n")
    if plot:
        plot_campaign(records, agg, out / "montecarlo.png")
    return agg


def _print(agg: dict, out: Path) -> None:
    ms = agg["min_separation_m"]
    st = agg["solve_time_ms"]
    e = agg["emergency"]

    def f(v, spec=".2f"):
        return "n/a" if v is None else f"{v:{spec}}"

    print(
        f"runs           {agg['runs']} ({agg['runs_ok']} ok, {agg['runs_failed']} failed), "
        f"seed {agg['seed']}"
    )
    print(
        f"collisions     {agg['collisions_total']} in {agg['runs_with_collision']} runs "
        f"(collision distance {f(agg['collision_distance_m'])} m)"
    )
    print(f"min separation min {f(ms['min'])} m, p5 {f(ms['p5'])} m, p50 {f(ms['p50'])} m")
    print(
        f"emergencies    {e['events_total']} events, {f(e['events_per_vehicle_minute'])} per "
        f"vehicle-minute, {100 * e['fraction_of_runs_with_any']:.0f} % of runs with any"
    )
    cr = agg["completion_rate"]
    print(f"completion     {'n/a' if cr is None else f'{100 * cr:.0f} %'} reached formation")
    print(
        f"solve time     p50 {f(st['p50'])} ms, p95 {f(st['p95'])} ms, max {f(st['max'])} ms; "
        f"deadline miss rate {f(agg['deadline_miss_rate'], '.4f')}"
    )
    print(f"wall time      {agg['timing']['campaign_wall_time_s']:.1f} s")
    print(f"wrote          {out}/aggregate.json, montecarlo.png, runs/<k>/summary.json")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="formation montecarlo", description=__doc__.splitlines()[0])
    ap.add_argument(
        "config",
        nargs="?",
        default=str(DEFAULT_CONFIG),
        help="base scenario TOML (default: the embedded paper scenario)",
    )
    ap.add_argument("--runs", type=int, default=20, help="number of runs (default: 20)")
    ap.add_argument("--seed", type=int, default=0, help="campaign seed (default: 0)")
    ap.add_argument("--out", default="out/montecarlo", help="campaign directory")
    ap.add_argument("--jobs", type=int, default=None, help="processes (default: cpu count)")
    ap.add_argument("--duration", type=float, default=None, help="seconds to fly per run")
    ap.add_argument("--save-runs", action="store_true", help="write per-run CSVs for reports")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.runs < 1:
        print("formation montecarlo: --runs: expected >= 1", file=sys.stderr)
        return 2
    if args.duration is not None and not args.duration > 0:
        print("formation montecarlo: --duration: expected > 0", file=sys.stderr)
        return 2
    try:
        base = load_scenario(args.config)
    except ConfigError as e:
        print(f"formation montecarlo: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    agg = run_campaign(
        base,
        args.runs,
        args.seed,
        args.jobs,
        out,
        duration_s=args.duration,
        progress=not args.quiet,
        save_runs=args.save_runs,
    )
    _print(agg, out)
    if agg["runs_with_collision"]:
        print(
            f"formation montecarlo: COLLISION in runs {[c['run'] for c in agg['collided_runs']]}",
            file=sys.stderr,
        )
        return EXIT_COLLISION
    if agg["runs_failed"]:
        print(
            f"formation montecarlo: {agg['runs_failed']} runs failed "
            f"(see {out}/runs/<k>/traceback.txt)",
            file=sys.stderr,
        )
        return EXIT_FAILED
    return 0


if __name__ == "__main__":
    sys.exit(main())
