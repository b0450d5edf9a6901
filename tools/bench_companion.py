"""Companion benchmark (DESIGN section 3): six companions at 10 Hz against the SITL, 2 cores.

:func:`bench_companion` runs the paper scenario at a 10 Hz control period
(configs/launch_paper_10hz.toml) in real time: the SITL world and the radio hub run in threads of
this process (so the setpoint arrival times can be read where the autopilot sees them), each
companion is its own ``formation companion`` process. Measured:

* loop period jitter: step start minus scheduled start, over all companions [ms] (p50/p99/max;
  target p99 <= 30 ms);
* the longest gap between two setpoints as each emulated autopilot received them, in its own
  (simulated = real) time, once the companion is in control [s] (vs the timeout: PX4 1.0 s,
  ArduPilot 3 s);
* companion resident memory (max VmRSS from /proc during the flight) [MB] (target <= 150 MB);
* time from the autopilot's first HEARTBEAT to the companion's first setpoint [s] (target <= 3 s;
  airborne start, so no take-off in between);
* whether cvxpy/matplotlib were imported in the companion processes.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "launch_paper_10hz.toml"

__all__ = ["bench_companion"]


def _rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


def bench_companion(
    quick: bool = False, flavour: str = "px4", base_port: int = 34540, nice: int = 0
) -> dict:
    """Run the benchmark; returns the figures (prints nothing).

    Parameters
    ----------
    quick : bool
        10 s of flight instead of 40 s.
    flavour : {"px4", "ardupilot"}
    base_port : int
        SITL base port; the radio hub uses ``base_port + 100``.
    nice : int
        Niceness of the companion processes (docs/DEPLOYMENT.md runs them at -5; negative
        values need the privilege). On a machine shared with other work the loop lateness is
        mostly wake-up latency behind other processes: compare 0 and -5.
    """
    from companion.config import load_scenario
    from companion.runtime import STEP_FIELDS
    from mavlink_bridge.tlog import read_tlog
    from sitl.world import World
    from tools.radio import RadioHub

    scenario = load_scenario(CONFIG)
    duration = 10.0 if quick else 40.0
    run_up = 2.0
    tmp = Path(tempfile.mkdtemp(prefix="bench_companion_"))
    world = World(scenario, flavour, base_port=base_port, airborne=True, tau_s=0.0)
    hub = RadioHub(scenario.n_vehicles, base_port + 100)
    arrivals: dict[int, list[float]] = {ap.sysid: [] for ap in world.autopilots}
    for ap in world.autopilots:
        orig = ap._setpoint  # noqa: SLF001 - observe what the autopilot receives

        def hook(m, _ap=ap, _orig=orig):
            arrivals[_ap.sysid].append(_ap.now)
            _orig(m)

        ap._setpoint = hook  # noqa: SLF001
    stop = threading.Event()
    threads = [
        threading.Thread(target=world.run, kwargs={"speedup": 1.0, "stop": stop}, daemon=True),
        threading.Thread(target=hub.run, daemon=True),
    ]
    for t in threads:
        t.start()
    ref = (time.monotonic(), time.time())
    procs = {}
    start_file = tmp / "start.json"
    try:
        for k, v in enumerate(scenario.vehicles):
            cmd = [
                sys.executable, "-m", "tools.cli", "companion", str(CONFIG), "--vehicle",
                str(v.id), "--flavour", flavour, "--autopilot", world.endpoints[k].pymavlink_url,
                "--peers", f"udpout:127.0.0.1:{base_port + 100 + k}",
                "--clock-ref", f"{ref[0]!r}:{ref[1]!r}", "--start-file", str(start_file),
                "--status", str(tmp / f"status_{v.id}.json"),
                "--tlog", str(tmp / f"vehicle_{v.id}.tlog"), "--run-up", str(run_up),
                "--duration", str(duration),
            ]  # fmt: skip
            procs[v.id] = subprocess.Popen(
                cmd,
                cwd=REPO,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                preexec_fn=(lambda: os.nice(nice)) if nice else None,
            )

        def status(vid):
            try:
                return json.loads((tmp / f"status_{vid}.json").read_text())
            except (OSError, ValueError):
                return {}

        end = time.monotonic() + 120
        while not all(status(v).get("ready") for v in procs):
            if time.monotonic() > end or any(p.poll() is not None for p in procs.values()):
                raise RuntimeError(f"companions not ready: { {v: status(v) for v in procs} }")
            time.sleep(0.05)
        t_ready = {v: world.time_s for v in procs}
        t0 = ref[1] + (time.monotonic() - ref[0]) + 0.5 + run_up
        start_file.write_text(json.dumps({"t0_s": t0}))
        rss: dict[int, int] = {}
        while any(p.poll() is None for p in procs.values()):
            for v, p in procs.items():
                r = _rss_kb(p.pid)
                if r is not None:
                    rss[v] = max(rss.get(v, 0), r)
            time.sleep(0.2)
            if time.monotonic() > end + duration + 60:
                raise RuntimeError("companions did not finish")
        codes = {v: p.wait() for v, p in procs.items()}
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
        stop.set()
        hub.stop()
        for t in threads:
            t.join(5)
        world.close()
        hub.close()
    late, gaps, first_sp, heavy = [], {}, {}, set()
    for v in procs:
        st = status(v)
        first_sp[v] = st.get("first_setpoint_after_heartbeat_s")
        heavy |= set(st.get("heavy_modules", []))
        for r in read_tlog(tmp / f"vehicle_{v}.tlog", types=["DEBUG_FLOAT_ARRAY"]):
            late.append(float(r.msg.data[STEP_FIELDS["late_ms"]]))
        a = np.array([t for t in arrivals[v] if t >= t_ready[v]])
        gaps[v] = float(np.max(np.diff(a))) if a.size > 1 else None
    lat = np.array(late)
    fs = [x for x in first_sp.values() if x is not None]
    return {
        "config": CONFIG.name,
        "flavour": flavour,
        "vehicles": len(procs),
        "period_s": scenario.model.period_s,
        "duration_s": duration,
        "steps": int(lat.size),
        "exit_codes": codes,
        "jitter_ms": {
            "p50": float(np.percentile(lat, 50)),
            "p99": float(np.percentile(lat, 99)),
            "max": float(lat.max()),
        },
        "jitter_p99_target_ms": 30.0,
        "max_setpoint_gap_s": max(g for g in gaps.values() if g is not None),
        "setpoint_gap_s_per_vehicle": gaps,
        "setpoint_timeout_s": 1.0 if flavour == "px4" else 3.0,
        "rss_mb_max": max(rss.values()) / 1024.0 if rss else None,
        "rss_target_mb": 150.0,
        "first_setpoint_s_max": max(fs) if fs else None,
        "first_setpoint_target_s": 3.0,
        "heavy_modules_in_companion": sorted(heavy),
        "sitl_overruns": world.overruns,
        "cpu_count": os.cpu_count(),
        "nice": nice,
        "load_average_1min_at_end": os.getloadavg()[0],
        "tmp": str(tmp),
    }


if __name__ == "__main__":
    nice = -5 if "--nice" in sys.argv else 0
    print(json.dumps(bench_companion(quick="--quick" in sys.argv, nice=nice), indent=2))
