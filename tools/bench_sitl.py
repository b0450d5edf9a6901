"""SITL benchmark: vehicles at 100 Hz physics with their default MAVLink streams, one core.

``bench_sitl(n_vehicles=50, seconds=10.0)`` runs the world as fast as it can (no clients; each
vehicle's stream goes to a sink socket on 127.0.0.1 that nobody reads) and returns the realtime
factor reached, for ``n_vehicles`` and for 6 vehicles (the paper's team); then it runs the
``n_vehicles`` world paced at real time for ``realtime_s`` and reports overruns (times it fell
more than 0.5 s behind) and the CPU fraction of one core it used.
"""

from __future__ import annotations

import dataclasses
import math
import random
import socket
import time

import numpy as np

from companion.config import DEFAULT_CONFIG, VehicleConfig, load_scenario
from sitl.world import World

__all__ = ["bench_sitl"]


def _run(n: int, seconds: float, flavour: str, speedup: float = math.inf) -> dict:
    sc = load_scenario(DEFAULT_CONFIG)
    vehicles = tuple(
        VehicleConfig(k + 1, np.array([0.0, 8.0 * k, -10.0]), np.array([1.0, 0.0, 0.0]))
        for k in range(n)
    )
    sc = dataclasses.replace(sc, vehicles=vehicles)
    for _ in range(100):
        base = random.randint(20000, 40000)
        sinks = []
        try:
            for k in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sinks.append(s)
                s.bind(("127.0.0.1", base + k))
            break
        except OSError:
            for s in sinks:
                s.close()
    world = World(sc, flavour, scheme="px4", base_port=base, airborne=True)
    try:
        world.step(0.1)  # warm-up
        tx0 = sum(ap.counters.tx for ap in world.autopilots)
        wall0, cpu0 = time.perf_counter(), time.process_time()
        world.run(speedup=speedup, duration_s=seconds)
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        tx = sum(ap.counters.tx for ap in world.autopilots) - tx0
    finally:
        world.close()
        for s in sinks:
            s.close()
    return {
        "n_vehicles": n,
        "sim_seconds": seconds,
        "wall_seconds": wall,
        "cpu_seconds": cpu,
        "realtime_factor": seconds / wall,
        "messages_per_sim_second": tx / seconds,
        "physics_hz": 1.0 / world.dt_s,
        "speedup_requested": speedup,
        "overruns": world.overruns,
    }


def bench_sitl(
    n_vehicles: int = 50, seconds: float = 10.0, flavour: str = "px4", realtime_s: float = 3.0
) -> dict:
    """Realtime factor of the SITL world running as fast as possible.

    Returns
    -------
    dict
        ``realtime_factor`` (simulated / wall seconds) for ``n_vehicles``, ``speedup_6`` for six
        vehicles, and the details of both runs under ``"runs"``.
    """
    big = _run(n_vehicles, seconds, flavour)
    six = _run(6, seconds, flavour)
    runs = [big, six]
    out = {
        "n_vehicles": n_vehicles,
        "realtime_factor": big["realtime_factor"],
        "speedup_6": six["realtime_factor"],
    }
    if realtime_s > 0:  # the same world paced by the wall clock: does it keep up?
        rt = _run(n_vehicles, realtime_s, flavour, speedup=1.0)
        runs.append(rt)
        out["realtime_overruns"] = rt["overruns"]
        out["realtime_cpu_fraction"] = rt["cpu_seconds"] / rt["wall_seconds"]
    out["runs"] = runs
    return out


if __name__ == "__main__":
    import json

    print(json.dumps(bench_sitl(), indent=2))
