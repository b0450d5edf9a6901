"""``formation montecarlo [CONFIG | --campaign FILE] --runs N --seed S --out DIR [--jobs J]
[--duration S] [--engine local|dask [--scheduler ADDRESS]]`` and ``formation montecarlo
--report DIR``.

Flies N scenarios randomized from CONFIG (:func:`companion.randomize.randomize`, "the default
randomization") or as a campaign file describes (:mod:`tools.campaign_spec`: base scenario,
randomization ranges, plant presets, runs, duration, seed; flags override the file), on a
local process pool or on Dask (:mod:`tools.campaign_engine`), and writes

    DIR/results.sqlite           one row per finished run, written as it lands
                                 (:mod:`tools.campaign_store`); rerunning the same command
                                 flies only the runs that are missing
    DIR/runs/<k>/summary.json    per-run summary (DESIGN §1) + the run's index, seed, status
    DIR/runs/<k>/scenario.toml   the randomized scenario (``formation sim`` flies it again)
    DIR/runs/<k>/traceback.txt   only for a run that raised (recorded failed; the campaign goes on)
    DIR/aggregate.json           collisions, separation distribution, emergency and completion
                                 rates, pooled solve-time percentiles, deadline miss rate
                                 (and the same per plant preset under "plants" in a sweep)
    DIR/montecarlo.png           min-separation histogram with the collision line, emergencies

In a plant sweep run k of preset P is ``DIR/runs/<P>/<k>`` (and ``montecarlo_<P>.png``). With
``--save-runs`` every run directory also gets the vehicle CSVs and design.json, so that
``formation report DIR/runs/<k>`` draws it. Run k's scenario depends only on (base, options,
seed, k, preset), not on the engine or the number of workers. ``--report DIR`` rebuilds
aggregate.json and the plots from the table without flying. Exit status: 0; 3 if any run
collided; 1 if a run failed or is missing (and none collided); 2 on a bad config or argument.
"""

from __future__ import annotations

import argparse
import functools
import json
import logging
import math
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from companion.config import DEFAULT_CONFIG, ConfigError, Scenario, load_scenario
from companion.randomize import RandomizeOptions
from tools.campaign_engine import ENGINES, RECORD_KEYS, Progress, execute
from tools.campaign_spec import (
    CampaignSpec,
    load_campaign,
    randomized_scenario,
    run_seed_sequence,
)
from tools.campaign_store import CampaignError, CampaignStore

log = logging.getLogger(__name__)

__all__ = [
    "run_campaign",
    "run_spec",
    "report",
    "aggregate",
    "run_seed_sequence",
    "randomized_scenario",
    "main",
]

EXIT_COLLISION = 3
EXIT_FAILED = 1

_RECORD_KEYS = RECORD_KEYS  # the per-run record's summary keys (tools.campaign_engine)


def _pct(x: np.ndarray, q: float) -> float | None:
    return float(np.percentile(x, q)) if x.size else None


def aggregate(records: list[dict], *, seed: int, base_name: str, options: RandomizeOptions) -> dict:
    """Campaign figures from the per-run records (sorted by plant, run). Timing (wall times)
    goes under ``"timing"`` only, so the rest is deterministic for a fixed seed."""
    records = sorted(records, key=lambda r: (r.get("plant", ""), r["run"]))

    def key(r: dict) -> dict:
        return {"plant": r["plant"], "run": r["run"]} if r.get("plant") else {"run": r["run"]}

    ok = [r for r in records if r["status"] == "ok"]
    failed = [r for r in records if r["status"] != "ok"]
    min_sep = np.array([r["min_separation_m"] for r in ok], float)
    collided = [r for r in ok if r["collisions"]]
    veh_min = sum(r["vehicles"] * r["duration_s"] / 60.0 for r in ok)
    events = sum(r["emergency_events"] for r in ok)
    ttf = np.array([r["time_to_formation_s"] for r in ok if r["time_to_formation_s"] is not None])
    solve = np.concatenate(
        [r["solve_ms"] for r in ok if r["solve_ms"] is not None] or [np.zeros(0)]
    )
    steps = sum(r["steps"] * r["vehicles"] for r in ok)
    misses = sum(r["deadline_misses"] for r in ok)
    n_ok = max(len(ok), 1)
    return {
        "base_scenario": base_name,
        "seed": seed,
        "runs": len(records),
        "runs_ok": len(ok),
        "runs_failed": len(failed),
        "failed": [{**key(r), "error": r.get("error", "")} for r in failed],
        "collisions_total": int(sum(r["collisions"] for r in ok)),
        "runs_with_collision": len(collided),
        "collided_runs": [{**key(r), "pairs": r["collision_pairs"]} for r in collided],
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


def plot_campaign(records: list[dict], agg: dict, path: Path, title: str = "") -> Path:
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
    tail = f", {title}" if title else ""
    fig.suptitle(f"Monte-Carlo campaign of {agg['base_scenario']}, seed {agg['seed']}{tail}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _fly_id(fly: Callable | None) -> str | None:
    """A stable name of a flight function (module.qualname and partial arguments)."""
    if fly is None:
        return None
    if isinstance(fly, functools.partial):
        kw = sorted(fly.keywords.items())
        return f"{_fly_id(fly.func)}({fly.args!r}, {kw!r})"
    return f"{getattr(fly, '__module__', '?')}.{getattr(fly, '__qualname__', repr(fly))}"


def _campaign_records(store: CampaignStore, spec: CampaignSpec) -> list[dict]:
    """The table's records of this campaign (the first ``spec.runs`` runs of each preset: a
    table may hold more after a larger campaign in the same directory)."""
    keep = set(spec.presets)
    return [r for r in store.records() if r["plant"] in keep and r["run"] < spec.runs]


def _campaign_aggregate(records: list[dict], spec: CampaignSpec) -> dict:
    base_name = spec.base().name
    agg = aggregate(records, seed=spec.seed, base_name=base_name, options=spec.options)
    agg["runs_expected"] = spec.runs * len(spec.presets)
    agg["runs_missing"] = agg["runs_expected"] - agg["runs"]
    agg["campaign"] = {"name": spec.name, "source": spec.source, "plants": list(spec.plants)}
    if spec.plants:
        agg["plants"] = {
            p: aggregate(
                [r for r in records if r["plant"] == p],
                seed=spec.seed,
                base_name=base_name,
                options=spec.options,
            )
            for p in spec.plants
        }
    return agg


def _write_outputs(records: list[dict], agg: dict, spec: CampaignSpec, out: Path, plot: bool):
    (out / "aggregate.json").write_text(json.dumps(agg, indent=2) + "\n")
    if plot:
        plot_campaign(records, agg, out / "montecarlo.png")
        for p, sub in agg.get("plants", {}).items():
            rs = [r for r in records if r["plant"] == p]
            plot_campaign(rs, sub, out / f"montecarlo_{p}.png", title=f"plant {p}")


def run_spec(
    spec: CampaignSpec,
    out: str | Path,
    *,
    engine: str = "local",
    jobs: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    save_runs: bool = False,
    plot: bool = True,
    fly: Callable | None = None,
    on_result: Callable[[dict], None] | None = None,
) -> dict:
    """Fly the runs of ``spec`` missing from ``out``'s results table; write and return the
    aggregate of the campaign (every run of it in the table).

    Parameters
    ----------
    spec : CampaignSpec
    out : path
        Campaign directory (created). Holding a table of another campaign is an error.
    engine : "local" or "dask"
    jobs : int, optional
        Local processes (default: cpu count; 1 flies in this process), or the workers of the
        Dask LocalCluster started when ``scheduler`` is None.
    scheduler : str, optional
        Address (or scheduler file) of a running Dask cluster (``engine="dask"``).
    progress : bool
        Progress on stderr (tqdm bar if installed, else a plain line).
    save_runs, plot, fly, on_result
        See :func:`run_campaign` and :func:`tools.campaign_engine.execute`.

    Raises
    ------
    CampaignMismatch
        If ``out`` holds results of a campaign with other parameters.
    CampaignError
        Dask not installed or scheduler unreachable.
    """
    out = Path(out)
    if fly is not None and spec.fly_id is None:
        spec = replace(spec, fly_id=_fly_id(fly))
    store = CampaignStore.open(out, spec)
    try:
        (out / "runs").mkdir(parents=True, exist_ok=True)
        done = store.done()
        todo = [(p, k) for p in spec.presets for k in range(spec.runs) if (p, k) not in done]
        total = spec.runs * len(spec.presets)
        bar = Progress(total, total - len(todo), f"montecarlo {spec.name}", enabled=progress)
        for r in _campaign_records(store, spec):  # failures and collisions of earlier attempts
            bar.failed += r["status"] != "ok"
            bar.collided += bool(r.get("collisions"))

        def landed(rec: dict) -> None:
            bar.update(rec)
            if on_result is not None:
                on_result(rec)

        t0 = time.perf_counter()
        try:
            rep = execute(
                spec,
                store,
                out,
                todo,
                engine=engine,
                jobs=jobs,
                scheduler=scheduler,
                save_runs=save_runs,
                fly=fly,
                on_result=landed,
            )
        finally:
            bar.close()
        for p, k, err in rep.lost:
            log.warning(
                "run %s%d lost (%s); rerun the command to fly it", f"{p}/" if p else "", k, err
            )
        records = _campaign_records(store, spec)
    finally:
        store.close()
    agg = _campaign_aggregate(records, spec)
    agg["lost"] = [{"plant": p, "run": k, "error": e} for p, k, e in rep.lost]
    agg["timing"].update(
        campaign_wall_time_s=time.perf_counter() - t0,
        engine=rep.engine,
        jobs=rep.workers,
        runs_flown=rep.landed,
    )
    _write_outputs(records, agg, spec, out, plot)
    return agg


def report(out: str | Path, plot: bool = True) -> dict:
    """Rebuild ``out/aggregate.json`` (and the plots) from the results table; fly nothing."""
    out = Path(out)
    store = CampaignStore.open_existing(out)
    try:
        spec = CampaignSpec.from_json(store.spec_json)
        records = _campaign_records(store, spec)
    finally:
        store.close()
    agg = _campaign_aggregate(records, spec)
    agg["timing"]["campaign_wall_time_s"] = None
    _write_outputs(records, agg, spec, out, plot)
    return agg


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
    engine: str = "local",
    scheduler: str | None = None,
) -> dict:
    """Fly ``runs`` randomized scenarios of ``base``; write and return the aggregate.

    Parameters
    ----------
    base : Scenario
    runs : int
    seed : int
        Campaign seed; run k uses :func:`run_seed_sequence` (seed, k).
    jobs : int or None
        Worker processes (None: ``os.cpu_count()``); 1 flies in this process (local engine).
    out : path
        Campaign directory (created). Runs already in its results table are not flown again.
    duration_s : float, optional
        Flight time per run (default: the base's). Also spreads the obstacles over the route
        flown in that time unless ``options.route_duration_s`` is set.
    options : RandomizeOptions, optional
        Default: ``RandomizeOptions()``.
    progress : bool
        Progress bar on stderr.
    save_runs : bool
        Also write each run's vehicle CSVs and design.json (for ``formation report``).
    plot : bool
        Write montecarlo.png.
    fly : callable(scenario, duration_s=...) -> TeamRun, optional
        The flight (default :func:`companion.team.run_team`); a module-level function when
        ``jobs > 1`` or on Dask (it is sent to the workers by reference). A seam for variants
        and fault injection; its name is part of the campaign's identity.
    engine, scheduler
        See :func:`run_spec`.

    Notes
    -----
    Local workers start by ``forkserver`` (they must not inherit HiGHS or tqdm threads), so a
    script calling this with ``jobs > 1`` needs the ``if __name__ == "__main__":`` guard.
    """
    if runs < 1:
        raise ValueError(f"runs: expected >= 1, got {runs}")
    spec = CampaignSpec.from_scenario(
        base, runs, seed, options=options, duration_s=duration_s, fly_id=_fly_id(fly)
    )
    return run_spec(
        spec,
        out,
        engine=engine,
        jobs=jobs,
        scheduler=scheduler,
        progress=progress,
        save_runs=save_runs,
        plot=plot,
        fly=fly,
    )


def _print(agg: dict, out: Path) -> None:
    ms = agg["min_separation_m"]
    st = agg["solve_time_ms"]
    e = agg["emergency"]

    def f(v, spec=".2f"):
        return "n/a" if v is None else f"{v:{spec}}"

    miss = f", {agg['runs_missing']} missing" if agg.get("runs_missing") else ""
    print(
        f"runs           {agg['runs']} ({agg['runs_ok']} ok, {agg['runs_failed']} failed{miss}), "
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
    for p, sub in agg.get("plants", {}).items():
        sm = sub["min_separation_m"]
        print(
            f"plant {p:<16} {sub['runs_ok']} ok, {sub['runs_failed']} failed, "
            f"{sub['runs_with_collision']} with collision, min separation {f(sm['min'])} m, "
            f"{f(sub['emergency']['events_per_vehicle_minute'])} emergencies per vehicle-minute"
        )
    wall = agg["timing"].get("campaign_wall_time_s")
    if wall is not None:
        t = agg["timing"]
        print(
            f"wall time      {wall:.1f} s ({t['runs_flown']} runs flown now, {t['engine']}, "
            f"{t['jobs']} workers)"
        )
    print(f"wrote          {out}/aggregate.json, montecarlo.png, runs/<k>/summary.json")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="formation montecarlo",
        description="Randomized Monte-Carlo campaigns, resumable, on a local process pool or "
        "on Dask; described by flags or by a campaign file (configs/campaigns/).",
    )
    ap.add_argument(
        "config",
        nargs="?",
        default=None,
        help="base scenario TOML (default: the campaign file's base, else the embedded paper "
        "scenario)",
    )
    ap.add_argument("--campaign", default=None, help="campaign TOML (see tools/campaign_spec.py)")
    ap.add_argument("--report", metavar="DIR", default=None, help="rebuild DIR's aggregate")
    ap.add_argument(
        "--runs", type=int, default=None, help="runs per plant (default: the file's, else 20)"
    )
    ap.add_argument(
        "--seed", type=int, default=None, help="campaign seed (default: the file's, else 0)"
    )
    ap.add_argument(
        "--out",
        default=None,
        help="campaign directory (default: out/montecarlo, with --campaign out/campaigns/NAME)",
    )
    ap.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="local processes, or LocalCluster workers (default: cpu count)",
    )
    ap.add_argument(
        "--duration",
        type=float,
        default=None,
        help="seconds to fly per run (default: the file's, else the base's)",
    )
    ap.add_argument("--engine", choices=ENGINES, default="local", help="local pool or Dask")
    ap.add_argument(
        "--scheduler", default=None, help="Dask scheduler address or file (default: a local one)"
    )
    ap.add_argument("--save-runs", action="store_true", help="write per-run CSVs for reports")
    ap.add_argument("--no-plot", action="store_true", help="no montecarlo.png")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    # distributed logs every connection at INFO; the LocalCluster's scheduler runs in here
    logging.getLogger("distributed").setLevel(logging.WARNING)

    def bad(msg: str) -> int:
        print(f"formation montecarlo: {msg}", file=sys.stderr)
        return 2

    if args.report is not None:
        try:
            agg = report(args.report, plot=not args.no_plot)
        except CampaignError as e:
            return bad(str(e))
        out = Path(args.report)
        _print(agg, out)
        return _exit_status(agg, out)
    if args.runs is not None and args.runs < 1:
        return bad("--runs: expected >= 1")
    if args.seed is not None and args.seed < 0:
        return bad("--seed: expected >= 0")
    if args.duration is not None and not args.duration > 0:
        return bad("--duration: expected > 0")
    if args.jobs is not None and args.jobs < 1:
        return bad("--jobs: expected >= 1")
    if args.scheduler and args.engine != "dask":
        return bad("--scheduler: needs --engine dask")
    try:
        if args.campaign is not None:
            spec = load_campaign(
                args.campaign,
                base=args.config,
                runs=args.runs,
                seed=args.seed,
                duration_s=args.duration,
            )
        else:
            base = load_scenario(args.config or DEFAULT_CONFIG)
            spec = CampaignSpec.from_scenario(
                base,
                args.runs if args.runs is not None else 20,
                args.seed if args.seed is not None else 0,
                duration_s=args.duration,
            )
    except ConfigError as e:
        return bad(str(e))
    default_out = f"out/campaigns/{spec.name}" if args.campaign else "out/montecarlo"
    out = Path(args.out or default_out)
    try:
        agg = run_spec(
            spec,
            out,
            engine=args.engine,
            jobs=args.jobs,
            scheduler=args.scheduler,
            progress=not args.quiet,
            save_runs=args.save_runs,
            plot=not args.no_plot,
        )
    except CampaignError as e:
        return bad(str(e))
    _print(agg, out)
    return _exit_status(agg, out)


def _exit_status(agg: dict, out: Path) -> int:
    if agg["runs_with_collision"]:
        where = [
            f"{c['plant']}/{c['run']}" if "plant" in c else c["run"] for c in agg["collided_runs"]
        ]
        print(f"formation montecarlo: COLLISION in runs {where}", file=sys.stderr)
        return EXIT_COLLISION
    if agg["runs_failed"]:
        print(
            f"formation montecarlo: {agg['runs_failed']} runs failed "
            f"(see {out}/runs/<k>/traceback.txt)",
            file=sys.stderr,
        )
        return EXIT_FAILED
    if agg["runs_missing"]:
        lost = agg.get("lost") or []
        why = f" ({lost[0]['error']})" if lost else ""
        print(
            f"formation montecarlo: {agg['runs_missing']} runs missing{why}; "
            "rerun the same command to fly them",
            file=sys.stderr,
        )
        return EXIT_FAILED
    return 0


if __name__ == "__main__":
    sys.exit(main())
