"""``formation bench``: the performance targets of DESIGN §3, measured in one run.

Each section is a function in its own module (tools/bench_*.py) returning a dict; this command
runs them in turn, prints a table (or one JSON object with ``--json``) and never asserts: the
figures go to BENCHMARKS.md with the command and the machine. ``--quick`` keeps the whole run
within about a minute by using fewer samples.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import sys
import time
import traceback


def machine() -> dict:
    info = {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
    }
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    info["cpu"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return info


def _sections(quick: bool):
    """(name, callable) pairs; each module is imported only when its section runs."""

    def sets():
        from tools.bench_sets import bench_sets

        return bench_sets()

    def milp():
        from tools.bench_milp import bench_milp

        return bench_milp(quick=quick)

    def sim():
        from tools.bench_sim import bench_sim

        return bench_sim(quick=quick)

    def scale():
        from tools.bench_sim import bench_scale

        return bench_scale(quick=quick)

    def sitl():
        from tools.bench_sitl import bench_sitl

        return bench_sitl(seconds=3.0 if quick else 10.0)

    def companion():
        from tools.bench_companion import bench_companion

        return bench_companion(quick=quick)

    def bridge():
        from tools.bench_bridge import bench_bridge

        return bench_bridge(quick=quick)

    def report():
        from tools.bench_report import bench_report

        return bench_report(quick=quick)

    def robustness():
        from tools.bench_robustness import bench_robustness

        return bench_robustness(quick=quick)

    def liveness():
        from tools.bench_liveness import bench_liveness

        return bench_liveness(quick=quick)

    return [
        ("sets", sets),
        ("milp", milp),
        ("sim", sim),
        ("scale", scale),
        ("sitl", sitl),
        ("companion", companion),
        ("bridge", bridge),
        ("report", report),
        ("robustness", robustness),
        ("liveness", liveness),
    ]


# headline keys promised by issue 3 (and read by CI-free scripts): section, key in section
HEADLINE = {
    "milp_p95_ms": ("milp", "milp_p95_ms"),
    "milp_vs_cvxpy_ratio": ("milp", "milp_vs_cvxpy_ratio"),
    "sim_realtime_factor": ("sim", "realtime_factor"),
    "deadline_miss_rate": ("sim", "deadline_miss_rate"),
    "scale_growth_6_to_50": ("scale", "per_vehicle_growth"),
    "sets_cold_s": ("sets", "cold_s"),
    "sets_cached_s": ("sets", "cached_s"),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="formation bench", description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--quick", action="store_true", help="fewer samples (about a minute)")
    ap.add_argument("--only", default="", help="comma-separated sections to run")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    only = {s for s in args.only.split(",") if s}
    result: dict = {"machine": machine(), "quick": args.quick, "sections": {}}
    for name, fn in _sections(args.quick):
        if only and name not in only:
            continue
        t0 = time.perf_counter()
        if not args.json:
            print(f"[bench] {name} ...", file=sys.stderr, flush=True)
        try:
            out = fn()
        except Exception as e:  # a broken section is reported, the others still run
            out = {"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()}
        out["section_wall_s"] = round(time.perf_counter() - t0, 2)
        result["sections"][name] = out
    for key, (sec, sub) in HEADLINE.items():
        result[key] = result["sections"].get(sec, {}).get(sub)
    if args.json:
        print(json.dumps(result, indent=2, default=float))
        return 0
    m = result["machine"]
    print(f"machine: {m.get('cpu', '?')}, {m['cpus']} cpus, Python {m['python']}")
    for name, out in result["sections"].items():
        print(f"\n## {name}")
        for k, v in out.items():
            if k == "traceback":
                continue
            print(f"  {k:<32} {v:.4g}" if isinstance(v, float) else f"  {k:<32} {v}")
    print("\n## headline")
    for key in HEADLINE:
        print(f"  {key:<32} {result[key]}")
    return 0
