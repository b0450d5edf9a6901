"""Helpers for the fleet tests: our emulator started on its own, as a real fleet would be, and
fleet files pointing at it."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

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
