"""``formation companion CONFIG --vehicle ID``: one companion process next to one autopilot.

Defaults follow the SITL endpoints (vehicle row i of CONFIG): PX4 ``udpin:127.0.0.1:14540+i``,
ArduPilot ``udpin:127.0.0.1:5760+10i``; team link ``udpout:127.0.0.1:14640+i`` (the radio hub of
``formation launch``). On hardware pass ``--autopilot /dev/ttyUSB0,921600`` (or the mavlink-router
port) and ``--peers udpbcast:<mesh broadcast>:14550`` (docs/DEPLOYMENT.md). Run ``--check`` first.

Exit status: 0 flew the duration or stopped on SIGINT/SIGTERM after commanding a stop; 3 --check
failed; 4 the autopilot left OFFBOARD/GUIDED (the companion stopped commanding); 5 autopilot lost
and not back in control mode; 6 start-up failed; 2 bad arguments or config.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys

TEAM_BASE_PORT = 14640
AP_BASE = {"px4": (14540, 1), "ardupilot": (5760, 10)}


def default_autopilot_url(flavour: str, index: int) -> str:
    base, stride = AP_BASE[flavour]
    return f"udpin:127.0.0.1:{base + stride * index}"


def default_peers_url(index: int, base: int = TEAM_BASE_PORT) -> str:
    return f"udpout:127.0.0.1:{base + index}"


def _early_status(path: str, vehicle: int) -> None:
    """The status file before the runtime exists (phase "connecting", not ready)."""
    import json
    import os

    try:
        with open(path + ".tmp", "w", encoding="utf-8") as fh:
            json.dump({"vehicle": vehicle, "pid": os.getpid(), "phase": "connecting"}, fh)
        os.replace(path + ".tmp", path)
    except OSError:
        pass  # the runtime writes it again (and reports a bad path) soon


def _positive_seconds(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds > 0, got {text!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"expected seconds > 0, got {text!r}")
    return v


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="formation companion", description=__doc__.split("\n\n")[0])
    p.add_argument("config", help="scenario TOML")
    p.add_argument("--vehicle", type=int, required=True, help="vehicle id (= MAVLink sysid)")
    p.add_argument("--autopilot", default=None, help="pymavlink URL of the autopilot")
    p.add_argument("--peers", default=None, help="pymavlink URL of the team link")
    p.add_argument("--flavour", choices=("px4", "ardupilot"), default="px4")
    p.add_argument("--key", default=None, help="team signing key file (MAVLink 2 signing)")
    p.add_argument("--tlog", default=None, help="tlog to write (default: vehicle_<id>.tlog)")
    p.add_argument("--check", action="store_true", help="check the autopilot and exit (no arming)")
    p.add_argument("--check-timeout", type=float, default=10.0, help="--check heartbeat wait [s]")
    p.add_argument("--speedup", type=float, default=1.0, help="clock speed-up (SITL)")
    p.add_argument("--clock-ref", default=None, help="MONO:UTC shared team clock reference")
    p.add_argument("--duration", type=float, default=None, help="scheme seconds to fly, then stop")
    p.add_argument("--start-file", default=None, help="JSON {t0_s} written by the launcher")
    p.add_argument("--status", default=None, help="JSON status file")
    p.add_argument("--run-up", type=float, default=5.0, help="run-up before t0 [s]")
    p.add_argument(
        "--startup-timeout",
        type=_positive_seconds,
        default=60.0,
        help="bound on each start-up wait (heartbeat, state, take-off) and on waiting for a "
        "silent autopilot before the flight [s]",
    )
    p.add_argument(
        "--setpoint",
        choices=("auto", "accel", "velaccel"),
        default="auto",
        help="setpoint mode: acceleration only, or velocity + acceleration feed-forward; "
        "auto = the stack's default (PX4 velaccel, ArduPilot accel; docs/DEPLOYMENT.md)",
    )
    p.add_argument(
        "--nice",
        type=int,
        default=-5,
        help="raise the process priority to this nice value where permitted (0 = leave it)",
    )
    p.add_argument(
        "--timesync-hz",
        type=float,
        default=2.0,
        help="TIMESYNC requests to the autopilot per second (0 = none: fit the stamps only)",
    )
    p.add_argument("--gcs", default=None, help="forward the autopilot stream to udpout:HOST:PORT")
    p.add_argument("--log-level", default="WARNING")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, args.log_level.upper(), logging.WARNING),
        format="%(asctime)s companion %(name)s %(levelname)s %(message)s",
    )
    # first of all (before the imports and the off-line set design, seconds of CPU on a
    # loaded machine): the raised priority, and a status file saying the process is up
    from companion.keepalive import raise_priority

    priority = raise_priority(args.nice)
    if args.status and not args.check:
        _early_status(args.status, args.vehicle)
    from companion.config import ConfigError, load_scenario
    from companion.runtime import (
        ExitCode,
        RuntimeOptions,
        ScaledClock,
        check_autopilot,
        make_adapter,
        open_connection,
        open_runtime,
        team_origin_of,
    )
    from mavlink_bridge.connection import ConnectionError_
    from mavlink_bridge.forward import GcsUrlError, forward_link
    from mavlink_bridge.signing import SigningKeyError, load_key

    try:
        scenario = load_scenario(args.config)
    except ConfigError as e:
        print(f"formation companion: {e}", file=sys.stderr)
        return ExitCode.BAD_ARGS
    ids = [v.id for v in scenario.vehicles]
    if args.vehicle not in ids:
        print(
            f"formation companion: vehicle {args.vehicle} not in {args.config} (ids {ids})",
            file=sys.stderr,
        )
        return ExitCode.BAD_ARGS
    index = ids.index(args.vehicle)
    if not (args.speedup > 0 and math.isfinite(args.speedup)):
        print("formation companion: --speedup must be a finite number > 0", file=sys.stderr)
        return ExitCode.BAD_ARGS
    ref_mono = ref_utc = None
    if args.clock_ref:
        try:
            a, b = args.clock_ref.split(":")
            ref_mono, ref_utc = float(a), float(b)
        except ValueError:
            print("formation companion: --clock-ref must be MONO:UTC", file=sys.stderr)
            return ExitCode.BAD_ARGS
    clock = ScaledClock(args.speedup, ref_mono, ref_utc)
    if args.speedup != 1.0:
        # the solver's limit is wall time: keep it the same share of the (shorter) wall period
        import dataclasses

        rhc = dataclasses.replace(
            scenario.rhc, time_limit_s=scenario.rhc.time_limit_s / args.speedup
        )
        scenario = dataclasses.replace(scenario, rhc=rhc)
    ap_url = args.autopilot or default_autopilot_url(args.flavour, index)
    try:
        if args.check:
            link = open_connection(ap_url, source_system=args.vehicle)
            ap = make_adapter(args.flavour, link, team_origin_of(scenario), clock=clock.now)
            rep = check_autopilot(ap, clock, timeout_s=args.check_timeout)
            lines, ok = list(rep.lines), rep.ok
            if ok:  # the position is plausible for the config (companion/preflight.py)
                from companion.preflight import start_position_report
                from companion.sets import design_sets

                pos = ap.state().pos_ned_m
                design = design_sets(scenario)
                st = start_position_report(
                    scenario, design, args.vehicle, pos, on_ground=not ap.armed()
                )
                lines, ok = lines + list(st.lines), st.ok
            for line in lines:
                print(line)
            print("check: OK" if ok else "check: FAILED")
            link.close()
            return ExitCode.OK if ok else ExitCode.CHECK_FAILED
        key = load_key(args.key) if args.key else None
        rt = open_runtime(
            scenario,
            RuntimeOptions(
                vehicle_index=index,
                flavour=args.flavour,
                setpoint_mode=args.setpoint,
                duration_s=args.duration,
                run_up_s=args.run_up,
                start_file=args.start_file,
                status_path=args.status,
                timesync_hz=args.timesync_hz,
                startup_timeout_s=args.startup_timeout,
            ),
            autopilot_url=ap_url,
            peers_url=args.peers or default_peers_url(index),
            clock=clock,
            tlog_path=args.tlog or f"vehicle_{args.vehicle}.tlog",
            key=key,
        )
        if args.gcs:  # live view: mavlink_bridge/forward.py (never blocks the loop)
            forward_link(rt.ap_link, rt.tlog, args.gcs)
    except (ConnectionError_, SigningKeyError, OSError, GcsUrlError) as e:
        print(f"formation companion: {e}", file=sys.stderr)
        return ExitCode.BAD_ARGS
    rt.priority = priority
    rt.install_signal_handlers()
    code = rt.run()
    if rt.stats.exit_reason:
        print(f"companion {args.vehicle}: {rt.stats.exit_reason}", file=sys.stderr)
    if rt.tlog is not None:
        rt.tlog.close()
    return int(code)


if __name__ == "__main__":
    sys.exit(main())
