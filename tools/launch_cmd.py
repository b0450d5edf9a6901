"""``formation launch [CONFIG] --out DIR [--speedup X] [--duration S] [--flavour px4|ardupilot]
[--fleet FILE] [--gcs udpout:HOST:PORT]``.

Starts the SITL world, a team-link radio hub and one companion process per vehicle on
127.0.0.1, flies the scenario, stops everything on completion or Ctrl-C, and writes the run
directory (per-vehicle tlogs, vehicle_<id>.csv, summary.json with the keys of ``formation sim``,
scenario.toml, design.json) that ``formation report DIR`` reads. With ``--fleet FILE`` (a fleet
TOML, configs/fleets/) no emulator is started: the companions fly those autopilots (PX4 or
ArduPilot SITL, or hardware) after a pre-flight check of each (docs/DEPLOYMENT.md). With
``--gcs`` every companion forwards its autopilot's stream to that ground-station port (live
view in QGroundControl or MAVProxy). Exit status: 0 clean, 3 a collision, 1 a launch failure
or a pre-flight refusal (the message names the vehicle), 2 bad arguments, 130 Ctrl-C.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path

from companion.config import DEFAULT_CONFIG, ConfigError


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="formation launch", description=__doc__.split("\n\n")[0])
    p.add_argument("config", nargs="?", default=str(DEFAULT_CONFIG))
    p.add_argument("--out", default="out/launch")
    p.add_argument("--speedup", type=float, default=1.0)
    p.add_argument("--duration", type=float, default=None, help="scheme seconds to fly")
    p.add_argument("--flavour", choices=("px4", "ardupilot"), default=None, help="emulator's")
    p.add_argument("--base-port", type=int, default=None)
    p.add_argument("--team-port", type=int, default=None)
    p.add_argument("--radio-loss", type=float, default=0.0)
    p.add_argument("--radio-delay", type=float, default=0.0, help="team-link latency [s]")
    p.add_argument("--key", default=None, help="team signing key file")
    p.add_argument(
        "--setpoint",
        choices=("auto", "accel", "velaccel"),
        default=None,
        help="companions' setpoint mode; auto = the stack's default (PX4 velaccel, ArduPilot "
        "accel; docs/DEPLOYMENT.md); default accel on the emulator (as formation sim), auto "
        "with --fleet",
    )
    p.add_argument(
        "--ready-timeout", type=float, default=None, help="[s] (default 90, 180 with --fleet)"
    )
    p.add_argument("--airborne", action="store_true", help="SITL vehicles start in the air")
    p.add_argument("--fleet", default=None, help="fleet TOML: fly these autopilots, no emulator")
    p.add_argument("--gcs", default=None, help="forward every autopilot to udpout:HOST:PORT")
    p.add_argument("--preflight-timeout", type=float, default=60.0, help="--fleet check wait [s]")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s launch %(message)s")
    if not (a.speedup > 0 and math.isfinite(a.speedup)):
        print("formation launch: --speedup must be a finite number > 0", file=sys.stderr)
        return 2
    if a.fleet is not None:
        emulator_only = {
            "--speedup": a.speedup != 1.0,
            "--flavour": a.flavour is not None,
            "--base-port": a.base_port is not None,
            "--airborne": a.airborne,
        }
        bad = [k for k, given in emulator_only.items() if given]
        if bad:
            print(
                f"formation launch: {', '.join(bad)} set the emulator, which --fleet does not "
                "start (the fleet file gives each vehicle's flavour; real stacks run at 1x)",
                file=sys.stderr,
            )
            return 2
    if a.gcs is not None:
        from mavlink_bridge.forward import GcsUrlError, parse_gcs_url

        try:
            parse_gcs_url(a.gcs)
        except GcsUrlError as e:
            print(f"formation launch: --gcs: {e}", file=sys.stderr)
            return 2
    from tools.launch import LaunchError, launch
    from tools.sim_cmd import EXIT_COLLISION, print_summary

    try:
        res = launch(
            a.config,
            a.out,
            speedup=a.speedup,
            duration_s=a.duration,
            flavour=a.flavour or "px4",
            base_port=a.base_port,
            team_port=a.team_port,
            radio_loss=a.radio_loss,
            radio_delay_s=a.radio_delay,
            key_file=a.key,
            setpoint_mode=a.setpoint,
            ready_timeout_s=a.ready_timeout or (180.0 if a.fleet else 90.0),
            airborne=a.airborne,
            fleet=a.fleet,
            gcs=a.gcs,
            preflight_timeout_s=a.preflight_timeout,
        )
    except ConfigError as e:
        print(f"formation launch: {e}", file=sys.stderr)
        return 2
    except LaunchError as e:
        print(f"formation launch: {e}", file=sys.stderr)
        return 1
    print_summary(res.summary, Path(a.out))
    if res.summary["launch"]["interrupted"]:
        print("formation launch: interrupted (companions braked and stopped)", file=sys.stderr)
        return 130
    bad = {k: v for k, v in res.exit_codes.items() if v != 0}
    if bad:
        print(f"formation launch: companions exited with {bad}", file=sys.stderr)
    if res.summary["collisions"]:
        print(f"formation launch: COLLISION {res.summary['collision_pairs']}", file=sys.stderr)
        return EXIT_COLLISION
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
