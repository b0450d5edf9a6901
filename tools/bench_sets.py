"""Benchmark of the off-line sets: ``design_sets`` cold (cache cleared) and cached.

Targets (DESIGN.md section 3): cold < 1 s, cached < 10 ms. Prints nothing; returns figures.
"""

from __future__ import annotations

import time

from companion.config import DEFAULT_CONFIG, load_scenario
from companion.sets import clear_cache, design_sets

__all__ = ["bench_sets"]


def bench_sets(config: str | None = None, repeats: int = 3) -> dict:
    """Time :func:`companion.sets.design_sets` on a scenario (default: the paper preset).

    Returns
    -------
    dict
        ``cold_s`` (best of ``repeats`` cold runs, cache cleared before each), ``cached_s``
        (median of 20 cached calls), targets and whether they are met, and the set sizes.
    """
    scenario = load_scenario(config or DEFAULT_CONFIG)
    cold = []
    design = None
    for _ in range(repeats):
        clear_cache()
        t0 = time.perf_counter()
        design = design_sets(scenario)
        cold.append(time.perf_counter() - t0)
    cached = []
    for _ in range(20):
        t0 = time.perf_counter()
        design_sets(scenario)
        cached.append(time.perf_counter() - t0)
    cached.sort()
    assert design is not None
    return {
        "name": "sets",
        "config": str(config or DEFAULT_CONFIG),
        "cold_s": min(cold),
        "cold_runs_s": cold,
        "cached_s": cached[len(cached) // 2],
        "cached_max_s": cached[-1],
        "cold_target_s": 1.0,
        "cached_target_s": 0.010,
        "cold_ok": min(cold) < 1.0,
        "cached_ok": cached[len(cached) // 2] < 0.010,
        "xi_halfspaces": design.xi.n_halfspaces,
        "xi_iterations": design.xi.iterations,
        "xi_computation_s": design.xi.computation_s,
        "validation_samples": design.validation.samples if design.validation else 0,
    }
