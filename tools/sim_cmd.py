"""``formation sim``: fly a scenario in-process and write the run directory.

DIR/summary.json (keys of DESIGN §1), DIR/scenario.toml (the config as flown), DIR/design.json
(protection half-width, emergency box), DIR/vehicle_<id>.csv per vehicle (one row per control step:
time, position, velocity, commanded acceleration, mode, reason, neighbours, solve time) and
the report of tools/report.py (trajectories, separation, mode timeline, solve times, animation,
report.md). Exit status: 0 on a clean run, 3 if any pair collided, 2 on a bad config.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import sys
import time
from pathlib import Path

from companion.config import DEFAULT_CONFIG, ConfigError, load_scenario

log = logging.getLogger(__name__)

EXIT_COLLISION = 3


def write_run(run, summary: dict, out: Path) -> None:
    """Write summary.json and one CSV per vehicle into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    # the scenario as flown, so that `formation report DIR` needs nothing else
    src = Path(run.scenario.source)
    if src.is_file():
        (out / "scenario.toml").write_text(src.read_text())
    else:  # built in code (tests, campaigns): write it out as a config document
        from companion.randomize import scenario_toml

        (out / "scenario.toml").write_text(scenario_toml(run.scenario))
    design = {
        "protection_half_width_m": run.design.zone.half_width_m,
        "emergency_box_m": run.scenario.limits.emergency_box_m,
        "collision_distance_m": run.scenario.protection.collision_distance_m,
        "period_s": run.scenario.model.period_s,
    }
    (out / "design.json").write_text(json.dumps(design, indent=2) + "\n")
    n = run.scenario.model.dimensions
    axes = "ned"[:n]
    for k, vid in enumerate(run.ids):
        with open(out / f"vehicle_{vid}.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(
                ["t_s", "north_m", "east_m", "down_m", "vn_m_s", "ve_m_s", "vd_m_s"]
                + [f"a{c}_m_s2" for c in axes]
                + ["mode", "reason", "neighbours", "solve_ms"]
            )
            for s in range(len(run.t_s)):
                w.writerow(
                    [f"{run.t_s[s]:.3f}"]
                    + [f"{v:.4f}" for v in run.pos_m[s, k]]
                    + [f"{v:.4f}" for v in run.vel_m_s[s, k]]
                    + [f"{v:.4f}" for v in run.u_m_s2[s, k]]
                    + [int(run.mode[s, k]), run.reason[s][k]]
                    + [" ".join(str(i) for i in run.neighbours[s][k]), f"{run.solve_ms[s, k]:.3f}"]
                )


def simulate_to_dir(
    scenario, out: Path, *, seed=None, duration_s=None, progress=True, plots=True, animation=True
):
    """Run, summarize, write the run directory and (with ``plots``) the report into it.

    Returns ``(summary, run, report_files)``; the summary carries the realtime factor."""
    from companion.team import run_team, summarize

    bar = None
    cb = None
    if progress:
        try:
            from tqdm import tqdm

            bar = tqdm(total=1, desc=f"sim {scenario.name}", unit="step", file=sys.stderr)

            def cb(k, total):
                bar.total = total
                bar.update(k - bar.n)

        except ImportError:  # plots extra not installed: no bar
            cb = None
    t0 = time.perf_counter()
    run = run_team(scenario, seed=seed, duration_s=duration_s, progress=cb)
    wall = time.perf_counter() - t0
    if bar is not None:
        bar.close()
    summary = summarize(run)
    summary["wall_time_s"] = wall
    summary["realtime_factor"] = summary["duration_s"] / wall if wall > 0 else None
    write_run(run, summary, out)
    files = []
    if plots:
        from tools.report import make_report

        files = make_report(out, out, animation=animation)
    return summary, run, files


def print_summary(summary: dict, out: Path) -> None:
    ttf = summary["time_to_formation_s"]
    st = summary["solve_time_ms"]
    print(
        f"scenario       {summary['scenario']}  ({summary['vehicles']} vehicles, "
        f"{summary['steps']} steps of {summary['period_s']} s)"
    )
    print(
        f"collisions     {summary['collisions']}  (min separation "
        f"{summary['min_separation_m']:.2f} m, collision distance "
        f"{summary['collision_distance_m']:.2f} m)"
    )
    print(
        f"emergencies    {summary['emergency_events']} events, {summary['emergency_steps']} steps"
    )
    print("formation      " + ("never reached" if ttf is None else f"reached at t = {ttf:.1f} s"))
    if st["p50"] is not None:
        print(
            f"solve time     p50 {st['p50']:.1f} ms, p95 {st['p95']:.1f} ms, max {st['max']:.1f} ms"
            f"; deadline misses {summary['deadline_misses']}"
        )
    if summary.get("realtime_factor"):
        print(f"speed          {summary['realtime_factor']:.1f}x real time")
    print(f"wrote          {out}/summary.json, vehicle_<id>.csv")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="formation sim", description=__doc__.splitlines()[0])
    ap.add_argument(
        "config",
        nargs="?",
        default=str(DEFAULT_CONFIG),
        help="scenario TOML (default: the embedded paper scenario)",
    )
    ap.add_argument("--out", default="out/sim", help="run directory (default: out/sim)")
    ap.add_argument("--seed", type=int, default=None, help="random seed (default: the config's)")
    ap.add_argument("--duration", type=float, default=None, help="seconds to fly")
    ap.add_argument("--no-plots", action="store_true", help="skip the report (plots, animation)")
    ap.add_argument("--no-animation", action="store_true", help="report without the animation")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        scenario = load_scenario(args.config)
    except ConfigError as e:
        print(f"formation sim: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    from companion.preflight import UnsafeScenarioError

    try:
        summary, _, files = simulate_to_dir(
            scenario,
            out,
            seed=args.seed,
            duration_s=args.duration,
            progress=not args.quiet,
            plots=not args.no_plots,
            animation=not args.no_animation,
        )
    except UnsafeScenarioError as e:
        print(f"formation sim: {e}", file=sys.stderr)
        return 2
    print_summary(summary, out)
    for f in files:
        print(f"report         {f}")
    if summary["collisions"]:
        print(f"formation sim: COLLISION between {summary['collision_pairs']}", file=sys.stderr)
        return EXIT_COLLISION
    return 0
