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

With ``--runs N`` it flies N real runs (a fresh stack each) and the emulator on seeds 1..N,
and compares the medians: one run of either says little, since the real formation time spreads
by ±25 % from run to run (BENCHMARKS.md, "Real stacks").

PX4 SIH seeds its sensor noise with a fixed ``srand(1234)``, so every real run flies the same
noise realization. With ``--sih-seed S`` run k exports ``SIH_SEED=S+k-1``; a PX4 build patched
with ``tools/real_sitl/sih_seed.patch`` seeds SIH with it (an unpatched build ignores it), so
the real runs sample the noise as the emulator's seeds do.

It prints one JSON object: per run the launch summary's collisions, emergencies, formation
time, and the exit codes, then the medians and their ratio. Example::

    python -m tools.bench_real_stacks --stack px4 --start /work/realsitl/start_px4.sh \\
        --run-dir /work/realsitl/run/px4 --out /tmp/real_px4
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import statistics
import subprocess
import sys
from pathlib import Path

from companion.config import load_scenario
from companion.randomize import scenario_toml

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


def _netns(script: str) -> int:
    """Run ``script`` in a private network namespace (loopback only) with a private /tmp."""
    pre = "ip link set lo up; mount -t tmpfs tmpfs /tmp; "
    return subprocess.run(["unshare", "--net", "--mount", "bash", "-c", pre + script]).returncode


def _seeded(cfg: str, seed: int, out: Path) -> str:
    """The scenario ``cfg`` with ``[sim] seed = seed``, written under ``out``; its path."""
    sc = load_scenario(cfg)
    raw = {k: (dict(v) if isinstance(v, dict) else v) for k, v in sc.raw.items()}
    raw.setdefault("sim", {})["seed"] = seed
    path = out / f"scenario_seed{seed}.toml"
    path.write_text(scenario_toml(dataclasses.replace(sc, raw=raw)))
    return str(path)


def _median_time(runs: list[dict]) -> float | None:
    """Median formation time over ``runs``; a run that never formed counts as infinite."""
    ts = [r.get("time_to_formation_s") for r in runs if "error" not in r]
    if not ts:
        return None
    m = statistics.median(float("inf") if t is None else float(t) for t in ts)
    return None if m == float("inf") else m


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
    ap.add_argument(
        "--no-real", action="store_true", help="emulator seeds only (--start is not run)"
    )
    ap.add_argument("--runs", type=int, default=1, help="real runs and emulator seeds (1..N)")
    ap.add_argument(
        "--sih-seed", type=int, default=None, help="run k exports SIH_SEED=S+k-1 (patched PX4)"
    )
    a = ap.parse_args(argv)
    if a.runs < 1:
        ap.error("--runs must be at least 1")
    repo = Path(__file__).resolve().parent.parent
    cfg = a.config or CONFIGS[a.stack]
    out = Path(a.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    py = shlex.quote(sys.executable)
    ready = Path(a.run_dir) / "ready"
    result: dict = {"stack": a.stack, "config": cfg, "runs": a.runs}
    reals, emus, rc_real = [], [], 0
    for k in range(1, 0 if a.no_real else a.runs + 1):
        tag = "" if a.runs == 1 else f"_{k}"
        real = out / f"real{tag}"
        launch = (
            f"{py} -m tools.cli launch {shlex.quote(cfg)} --fleet {FLEETS[a.stack]} "
            f"--out {shlex.quote(str(real))} --duration {a.duration:g}"
        )
        seed = "" if a.sih_seed is None else f"export SIH_SEED={a.sih_seed + k - 1}; "
        rc = _netns(
            f"{seed}rm -f {shlex.quote(str(ready))}; "
            f"{shlex.quote(a.start)} 3 > {shlex.quote(str(out / f'stack{tag}.log'))} 2>&1 & "
            f"sup=$!; for i in $(seq {int(a.ready_timeout)}); do "
            f"[ -f {shlex.quote(str(ready))} ] && break; sleep 1; done; "
            f"cd {shlex.quote(str(repo))} && {launch} "
            f"> {shlex.quote(str(out / f'launch{tag}.log'))} 2>&1; "
            "rc=$?; kill $sup; wait $sup; exit $rc"
        )
        rc_real = rc_real or rc
        reals.append(_summary(real) | {"exit": rc})
        if a.sih_seed is not None:
            reals[-1]["sih_seed"] = a.sih_seed + k - 1
        print(
            f"real run {k}/{a.runs}: formation {reals[-1].get('time_to_formation_s')}",
            file=sys.stderr,
            flush=True,
        )
    result["real"] = reals[0] if a.runs == 1 and reals else reals
    result["real_exit"] = rc_real
    if not a.no_emulator:
        for k in range(1, a.runs + 1):
            tag = "" if a.runs == 1 else f"_{k}"
            emu = out / f"emulator{tag}"
            ecfg = cfg if a.runs == 1 else _seeded(cfg, k, out)
            rc = _netns(
                f"cd {shlex.quote(str(repo))} && {py} -m tools.cli launch {shlex.quote(ecfg)} "
                f"--flavour {a.stack} --out {shlex.quote(str(emu))} --duration {a.duration:g} "
                f"> {shlex.quote(str(out / f'emulator{tag}.log'))} 2>&1"
            )
            emus.append(_summary(emu) | {"exit": rc})
            print(
                f"emulator seed {k}/{a.runs}: formation {emus[-1].get('time_to_formation_s')}",
                file=sys.stderr,
                flush=True,
            )
        result["emulator"] = emus[0] if a.runs == 1 else emus
        result["emulator_exit"] = max(e["exit"] for e in emus)
        tr, te = _median_time(reals), _median_time(emus)
        result["median_formation_s"] = {"real": tr, "emulator": te}
        if tr and te:
            result["formation_time_ratio_emulator_to_real"] = te / tr
            result["within_20_percent"] = abs(te / tr - 1.0) <= 0.2
    print(json.dumps(result, indent=2))
    return 0 if rc_real == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
