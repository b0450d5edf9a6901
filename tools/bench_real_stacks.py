"""Real stacks: fly a 3-vehicle fleet of real SITL instances with ``formation launch --fleet``.

Not part of ``formation bench`` and never run by CI: the real PX4 and ArduCopter builds live
outside the repository (../shared/REAL_SITL.md says how to build them; they take minutes to
hours on 2 cores). Given a start script that boots N instances of one stack and stays in the
foreground as their supervisor, writing ``RUN_DIR/ready`` when every instance is ready (the
interface of the scripts REAL_SITL.md describes), this tool runs, inside a private network
namespace:

1. the start script for 3 instances, at the homes of the config's vehicles;
2. ``formation launch CONFIG --fleet FLEET --out OUT --duration D``;
3. the same config on our emulator with its default flavour (``--flavour``, no fleet), for
   the comparison the issue asks: the emulator must predict the real outcome's formation time
   within 20 %.

It prints one JSON object: per run the launch summary's collisions, emergencies, formation
time, and the exit codes. Example::

    python -m tools.bench_real_stacks --stack px4 --start /work/realsitl/start_px4.sh \\
        --run-dir /work/realsitl/run/px4 --out /tmp/real_px4
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from pathlib import Path

CONFIGS = {
    "px4": "configs/launch_three_px4.toml",
    "ardupilot": "configs/launch_three_ardupilot.toml",
}
FLEETS = {
    "px4": "configs/fleets/px4_sitl_three.toml",
    "ardupilot": "configs/fleets/ardupilot_sitl_three.toml",
}


def _summary(out: Path) -> dict:
    try:
        s = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError) as e:
        return {"error": f"no summary: {e}"}
    keys = ("collisions", "min_separation_m", "emergency_events", "time_to_formation_s")
    return {k: s.get(k) for k in keys} | {"launch": s.get("launch", {})}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.bench_real_stacks", description=__doc__)
    ap.add_argument("--stack", choices=tuple(CONFIGS), required=True)
    ap.add_argument("--start", required=True, help="start script: START N (supervisor)")
    ap.add_argument("--run-dir", required=True, help="where the start script writes 'ready'")
    ap.add_argument("--out", required=True)
    ap.add_argument("--config", default=None, help="scenario (default: launch_three_<stack>)")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--ready-timeout", type=float, default=300.0)
    ap.add_argument("--no-emulator", action="store_true", help="skip the emulator comparison")
    a = ap.parse_args(argv)
    repo = Path(__file__).resolve().parent.parent
    cfg = a.config or CONFIGS[a.stack]
    out = Path(a.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    py = shlex.quote(sys.executable)
    real = out / "real"
    launch = (
        f"{py} -m tools.cli launch {shlex.quote(cfg)} --fleet {FLEETS[a.stack]} "
        f"--out {shlex.quote(str(real))} --duration {a.duration:g}"
    )
    ready = Path(a.run_dir) / "ready"
    script = (
        "ip link set lo up; mount -t tmpfs tmpfs /tmp; "
        f"rm -f {shlex.quote(str(ready))}; "
        f"{shlex.quote(a.start)} 3 > {shlex.quote(str(out / 'stack.log'))} 2>&1 & sup=$!; "
        f"for i in $(seq {int(a.ready_timeout)}); do [ -f {shlex.quote(str(ready))} ] && break; "
        "sleep 1; done; "
        f"cd {shlex.quote(str(repo))} && {launch} > {shlex.quote(str(out / 'launch.log'))} 2>&1; "
        "rc=$?; kill $sup; wait $sup; exit $rc"
    )
    rc_real = subprocess.run(["unshare", "--net", "--mount", "bash", "-c", script]).returncode
    result = {"stack": a.stack, "config": cfg, "real": _summary(real), "real_exit": rc_real}
    if not a.no_emulator:
        emu = out / "emulator"
        cmd = (
            "ip link set lo up; mount -t tmpfs tmpfs /tmp; "
            f"cd {shlex.quote(str(repo))} && {py} -m tools.cli launch {shlex.quote(cfg)} "
            f"--flavour {a.stack} --out {shlex.quote(str(emu))} --duration {a.duration:g} "
            f"> {shlex.quote(str(out / 'emulator.log'))} 2>&1"
        )
        rc_emu = subprocess.run(["unshare", "--net", "--mount", "bash", "-c", cmd]).returncode
        result["emulator"] = _summary(emu)
        result["emulator_exit"] = rc_emu
        tr = result["real"].get("time_to_formation_s")
        te = result["emulator"].get("time_to_formation_s")
        if tr and te:
            result["formation_time_ratio_emulator_to_real"] = te / tr
    print(json.dumps(result, indent=2))
    return 0 if rc_real == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
