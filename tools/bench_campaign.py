"""Campaign throughput against worker count, local pool and Dask (BENCHMARKS.md, issue 13).

    python3 -m tools.bench_campaign [--runs R] [--duration S] [--workers 1 2 4] [--json]

For each worker count W: the same campaign (the paper scenario, default randomization, seed 0)
on the local process pool (``--jobs W``) and on a Dask LocalCluster of W one-thread workers on
127.0.0.1, each into a fresh directory. Reported per engine and W:

- ``runs_per_min``: runs / campaign wall time (the pool's start included; the cluster's start
  reported apart, as ``cluster_start_s``, since a cluster is started once for many campaigns);
- ``overhead_per_run_s``: W x wall / runs - mean time inside a run (``wall_time_s`` of the
  records: randomize + fly + summarize). What a run costs beyond its own flight: process
  start, pickling, the scheduler, writing the results table.

Run it inside a network namespace on a shared machine (the cluster opens loopback ports).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path


def _row(agg: dict, wall: float, workers: int, runs: int, store_dir: Path) -> dict:
    from tools.campaign_store import CampaignStore

    st = CampaignStore.open_existing(store_dir)
    try:
        in_run = [r["wall_time_s"] for r in st.records()]
    finally:
        st.close()
    mean_run = sum(in_run) / len(in_run)
    return {
        "workers": workers,
        "runs": runs,
        "wall_s": round(wall, 2),
        "runs_per_min": round(60.0 * runs / wall, 2),
        "mean_run_s": round(mean_run, 3),
        "overhead_per_run_s": round(workers * wall / runs - mean_run, 3),
        "runs_ok": agg["runs_ok"],
    }


def bench_campaign(runs: int = 8, duration_s: float = 5.0, workers=(1, 2, 4)) -> dict:
    """Local pool and Dask LocalCluster campaigns of ``runs`` runs for each worker count."""
    from distributed import Client, LocalCluster

    from companion.config import DEFAULT_CONFIG, load_scenario
    from tools.campaign_spec import CampaignSpec
    from tools.montecarlo_cmd import run_spec

    spec = CampaignSpec.from_scenario(load_scenario(DEFAULT_CONFIG), runs, 0, duration_s=duration_s)
    out: dict = {"runs": runs, "duration_s": duration_s, "local": [], "dask": []}
    with tempfile.TemporaryDirectory(prefix="bench_campaign_") as tmp:
        for w in workers:
            d = Path(tmp) / f"local{w}"
            t0 = time.perf_counter()
            agg = run_spec(spec, d, engine="local", jobs=w, progress=False, plot=False)
            out["local"].append(_row(agg, time.perf_counter() - t0, w, runs, d))
            t0 = time.perf_counter()
            cluster = LocalCluster(
                n_workers=w,
                threads_per_worker=1,
                host="127.0.0.1",
                dashboard_address=None,
                scheduler_kwargs={"dashboard": False, "dashboard_address": "127.0.0.1:0"},
                silence_logs=40,
            )
            client = Client(cluster)
            client.wait_for_workers(w)
            start = time.perf_counter() - t0
            try:
                d = Path(tmp) / f"dask{w}"
                t0 = time.perf_counter()
                agg = run_spec(
                    spec,
                    d,
                    engine="dask",
                    scheduler=cluster.scheduler_address,
                    progress=False,
                    plot=False,
                )
                row = _row(agg, time.perf_counter() - t0, w, runs, d)
            finally:
                client.close()
                cluster.close()
            row["cluster_start_s"] = round(start, 2)
            out["dask"].append(row)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python3 -m tools.bench_campaign", description=__doc__)
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    res = bench_campaign(args.runs, args.duration, tuple(args.workers))
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    print(f"{res['runs']} runs of {res['duration_s']} s (paper scenario, default randomization)")
    print("engine  workers  wall [s]  runs/min  mean run [s]  overhead/run [s]  cluster start [s]")
    for eng in ("local", "dask"):
        for r in res[eng]:
            print(
                f"{eng:<7} {r['workers']:>7}  {r['wall_s']:>8}  {r['runs_per_min']:>8}  "
                f"{r['mean_run_s']:>12}  {r['overhead_per_run_s']:>16}  "
                f"{r.get('cluster_start_s', '')!s:>17}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
