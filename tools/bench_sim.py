"""Benchmarks of the in-process team simulation (DESIGN §3): realtime factor of the paper
scenario, and per-vehicle step cost against team size."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from companion.config import DEFAULT_CONFIG, load_scenario

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def bench_sim(quick: bool = False) -> dict:
    """Paper scenario in-process: wall time against flown time, and deadline misses."""
    from companion.sets import design_sets
    from companion.team import run_team, summarize

    s = load_scenario(DEFAULT_CONFIG)
    design = design_sets(s)
    duration = s.sim.duration_s  # the whole flight even with --quick: about 6 s of wall time
    t0 = time.perf_counter()
    run = run_team(s, design=design, duration_s=duration)
    wall = time.perf_counter() - t0
    summ = summarize(run)
    return {
        "scenario": s.name,
        "flown_s": duration,
        "wall_s": wall,
        "realtime_factor": duration / wall,
        "steps": summ["steps"],
        "vehicle_steps": summ["steps"] * summ["vehicles"],
        "solve_p50_ms": summ["solve_time_ms"]["p50"],
        "solve_p95_ms": summ["solve_time_ms"]["p95"],
        "solve_max_ms": summ["solve_time_ms"]["max"],
        "deadline_misses": summ["deadline_misses"],
        "deadline_miss_rate": summ["deadline_miss_rate"],
        "emergency_events": summ["emergency_events"],
        "collisions": summ["collisions"],
        "time_to_formation_s": summ["time_to_formation_s"],
    }


def _per_vehicle_step_ms(path: Path, duration: float) -> dict:
    from companion.sets import design_sets
    from companion.team import run_team

    s = load_scenario(path)
    design = design_sets(s)
    t0 = time.perf_counter()
    run = run_team(s, design=design, duration_s=duration)
    wall = time.perf_counter() - t0
    vs = len(run.t_s) * s.n_vehicles
    return {
        "vehicles": s.n_vehicles,
        "per_vehicle_step_ms": 1e3 * wall / vs,
        "solve_mean_ms": float(np.mean(run.solve_ms)),
        "mean_neighbours": float(np.mean([len(nb) for row in run.neighbours for nb in row])),
    }


def bench_scale(quick: bool = False) -> dict:
    """Per-vehicle cost per step (whole step: graph, model update, solve, plant) for 6, 12 and
    50 vehicles flying the same kind of manoeuvre; target growth 6 -> 50 below 1.5x."""
    duration = 4.0 if quick else 10.0
    out = {}
    for name in ("scale_6.toml", "scale_12.toml", "scale_50.toml"):
        r = _per_vehicle_step_ms(CONFIGS / name, duration)
        out[f"n{r['vehicles']}_per_vehicle_step_ms"] = r["per_vehicle_step_ms"]
        out[f"n{r['vehicles']}_solve_mean_ms"] = r["solve_mean_ms"]
        out[f"n{r['vehicles']}_mean_neighbours"] = r["mean_neighbours"]
    out["per_vehicle_growth"] = out["n50_per_vehicle_step_ms"] / out["n6_per_vehicle_step_ms"]
    out["flown_s"] = duration
    return out
