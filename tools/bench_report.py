"""Benchmarks of ``formation report`` and ``formation montecarlo`` (sections for tools/bench.py).

- :func:`bench_report`: time to draw the four figures and the GIF of a 400-step, 6-vehicle run
  (the paper's 80 s flight); target: animation < 20 s on the 2-core machine. The run directory
  is written by the real writer from a hand-built trajectory (the report does not care who flew).
- :func:`bench_montecarlo`: campaign throughput (runs per minute, realtime factor per process) on
  the default randomization of the paper scenario with short flights.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np


def _synthetic_run_dir(out: Path, steps: int = 400) -> Path:
    from companion.config import DEFAULT_CONFIG, load_scenario
    from tools.sim_cmd import write_run

    s = load_scenario(DEFAULT_CONFIG)
    nv, ts = s.n_vehicles, s.model.period_s
    t = np.arange(steps) * ts
    p0 = np.array([v.position_m for v in s.vehicles])
    ref = s.formation.reference_start_m + np.outer(t, s.formation.reference_velocity_m_s)
    goal = ref[:, None, :] + s.formation.slots_m[None]
    w = np.clip(t / 30.0, 0.0, 1.0)[:, None, None]
    straight = p0[None] + np.outer(t, s.formation.reference_velocity_m_s)[:, None, :]
    pos = (1 - w) * straight + w * goal
    vel = np.gradient(pos, ts, axis=0)
    mode = np.zeros((steps, nv), int)
    mode[50:70, 2] = 1
    run = SimpleNamespace(
        scenario=s,
        design=SimpleNamespace(zone=SimpleNamespace(half_width_m=2.3)),
        ids=[v.id for v in s.vehicles],
        t_s=t,
        pos_m=pos,
        vel_m_s=vel,
        u_m_s2=np.gradient(vel, ts, axis=0)[:, :, :2],
        mode=mode,
        reason=[["infeasible" if m else "feasible" for m in row] for row in mode],
        neighbours=[[(1, 2)] * nv for _ in range(steps)],
        solve_ms=np.random.default_rng(0).lognormal(1.0, 0.5, (steps, nv)),
    )
    write_run(run, {"scenario": s.name}, out)
    return out


def bench_report(quick: bool = False) -> dict:
    """Figures and animation time for 400 steps x 6 vehicles [s]."""
    from tools.report import load_run, report_run, write_animation

    with tempfile.TemporaryDirectory() as tmp:
        d = _synthetic_run_dir(Path(tmp) / "run")
        t0 = time.perf_counter()
        run = load_run(d)
        t_load = time.perf_counter() - t0
        t0 = time.perf_counter()
        report_run(run, Path(tmp) / "rep", animation=False)
        t_figs = time.perf_counter() - t0
        t0 = time.perf_counter()
        write_animation(run, Path(tmp) / "flight.gif", max_frames=40 if quick else 80)
        t_anim = time.perf_counter() - t0
    return {
        "steps": run.n_steps,
        "vehicles": run.n_vehicles,
        "load_s": round(t_load, 3),
        "figures_s": round(t_figs, 3),
        "animation_s": round(t_anim, 3),
        "animation_frames": 40 if quick else 80,
        "animation_target_s": 20.0,
    }


def bench_montecarlo(quick: bool = False, jobs: int | None = None) -> dict:
    """Throughput of a small default-randomization campaign of the paper scenario."""
    from companion.config import DEFAULT_CONFIG, load_scenario
    from tools.montecarlo_cmd import run_campaign

    runs, dur = (2, 5.0) if quick else (4, 20.0)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        agg = run_campaign(
            load_scenario(DEFAULT_CONFIG), runs, 0, jobs, tmp, dur, progress=False, plot=False
        )
        wall = time.perf_counter() - t0
    return {
        "runs": runs,
        "duration_s": dur,
        "jobs": agg["timing"]["jobs"],
        "wall_s": round(wall, 2),
        "runs_per_min": round(60 * runs / wall, 2),
        "flown_s_per_wall_s": round(runs * dur / wall, 2),
        "collisions": agg["collisions_total"],
        "emergency_per_vehicle_min": agg["emergency"]["events_per_vehicle_minute"],
        "deadline_miss_rate": agg["deadline_miss_rate"],
    }


if __name__ == "__main__":
    print(bench_report())
    print(bench_montecarlo(quick=True))
