"""Helpers for the fleet tests: our emulator started on its own, as a real fleet would be, and
fleet files pointing at it."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
THREE = REPO / "configs" / "launch_three.toml"


def start_emulator(config: Path, log: Path, *args: str) -> subprocess.Popen:
    """``python -m sitl CONFIG ARGS`` until it prints ``sitl: ready`` (killed by the caller)."""
    fh = open(log, "w")  # noqa: SIM115 - owned by the child
    p = subprocess.Popen(
        [sys.executable, "-m", "sitl", str(config), *args], stdout=fh, stderr=subprocess.STDOUT
    )
    end = time.monotonic() + 30.0
    while "sitl: ready" not in log.read_text():
        if p.poll() is not None or time.monotonic() > end:
            p.kill()
            raise RuntimeError(f"emulator did not start: {log.read_text()}")
        time.sleep(0.05)
    return p


def stop(p: subprocess.Popen) -> None:
    p.terminate()
    try:
        p.wait(10.0)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait(5.0)


def fleet_file(path: Path, urls: list[str], flavour: str = "px4", sysids=None, extra="") -> Path:
    rows = [
        f'[[vehicles]]\nid = {k + 1}\nurl = "{u}"\nflavour = "{flavour}"\n'
        + (f"sysid = {sysids[k]}\n" if sysids else "")
        for k, u in enumerate(urls)
    ]
    path.write_text(extra + "\n".join(rows))
    return path


def shifted_config(path: Path, *, replace: dict[str, str]) -> Path:
    """launch_three.toml with some lines replaced (an emulator whose homes differ)."""
    text = THREE.read_text()
    for old, new in replace.items():
        assert old in text, old
        text = text.replace(old, new)
    path.write_text(text)
    return path


def gcs_position_errors(out: Path, vid: int, gpi: list) -> tuple[np.ndarray, int]:
    """Horizontal distances [m] between the GLOBAL_POSITION_INT messages a ground station got
    (any sysid; those of ``vid`` are used) and the run directory's ``vehicle_<vid>.csv`` at the
    same instant, and how many such messages the companion's tlog recorded.

    A message is dated by its ``time_boot_ms`` through the offset team time - boot time of the
    same stream in the companion's tlog (its freshest read, as tools.launch.sample_times)."""
    from companion.config import load_scenario
    from companion.runtime import team_origin_of
    from mavlink_bridge.tlog import read_tlog

    team = team_origin_of(load_scenario(out / "scenario.toml"))
    t0 = json.loads((out / "start.json").read_text())["t0_s"]
    rec = [
        r
        for r in read_tlog(out / f"vehicle_{vid}.tlog", types=["GLOBAL_POSITION_INT"])
        if r.msg.get_srcSystem() == vid
    ]
    off = min(r.timestamp_s - r.msg.time_boot_ms * 1e-3 for r in rec)
    rows = np.loadtxt(out / f"vehicle_{vid}.csv", delimiter=",", skiprows=1, usecols=(0, 1, 2))
    errs = []
    for m in gpi:
        if m.get_srcSystem() != vid:
            continue
        t = m.time_boot_ms * 1e-3 + off - t0
        if not rows[0, 0] <= t <= rows[-1, 0]:
            continue
        p = team.to_ned(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3)
        ref = [np.interp(t, rows[:, 0], rows[:, j]) for j in (1, 2)]
        errs.append(float(np.hypot(p[0] - ref[0], p[1] - ref[1])))
    return np.array(errs), len(rec)
