"""``formation sitl [CONFIG] [--flavour px4|ardupilot] [--speedup X] [--base-port P]``.

Starts the SITL world for CONFIG's vehicles (default: the embedded paper preset), prints one line
per vehicle with the URL a client should use, then runs until SIGINT/SIGTERM (exit 0).
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
import threading

__all__ = ["main", "endpoint_line"]


def endpoint_line(ep) -> str:
    """One machine-readable line per vehicle (tests parse it)."""
    return (
        f"vehicle sysid={ep.sysid} flavour={ep.flavour} link={ep.link} port={ep.port} "
        f"local_port={ep.local_port} pymavlink={ep.pymavlink_url} mavsdk={ep.mavsdk_url} "
        f"mavproxy={ep.mavproxy_master} monitor={ep.monitor_url}"
    )


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="formation sitl", description=__doc__.split("\n\n")[0])
    p.add_argument("config", nargs="?", default=None, help="scenario TOML (default: paper preset)")
    p.add_argument("--flavour", choices=("px4", "ardupilot"), default="px4")
    p.add_argument(
        "--scheme",
        choices=("px4", "ardupilot"),
        default=None,
        help="port scheme (default: flavour)",
    )
    p.add_argument("--link", choices=("udpout", "udpin", "tcp"), default="udpout")
    p.add_argument(
        "--speedup",
        type=float,
        default=1.0,
        help="simulated/wall time ratio; inf = as fast as possible",
    )
    p.add_argument("--base-port", type=int, default=None)
    p.add_argument("--vehicles", type=int, default=None, help="use only the first N vehicles")
    p.add_argument(
        "--plant",
        default=None,
        help="plant truth: a preset of companion/plant.py (ideal, arducopter-4.5, px4-sih-accel, "
        "px4-sih-velff) or 'legacy' (a first-order lag --tau, else the config's or 0.1 s); "
        "default: the flavour's identified stack, or legacy when --tau/--jerk/--delay is given",
    )
    p.add_argument(
        "--tau", type=float, default=None, help="legacy plant: inner-loop lag [s] (config or 0.1)"
    )
    p.add_argument(
        "--jerk", type=float, default=None, help="legacy plant: jerk limit [m/s^3] (0 = none)"
    )
    p.add_argument("--delay", type=float, default=None, help="legacy plant: dead time [s]")
    p.add_argument("--airborne", action="store_true", help="start in the air at the config state")
    p.add_argument(
        "--duration", type=float, default=None, help="stop after this much simulated time [s]"
    )
    p.add_argument("--status", default=None, help="write a JSON status file every 0.5 s")
    p.add_argument("--log-level", default="WARNING")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, args.log_level.upper(), logging.WARNING),
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    import dataclasses

    from companion.config import DEFAULT_CONFIG, ConfigError, load_scenario
    from companion.plant import PRESETS
    from sitl.world import DEFAULT_TAU_S, FLAVOUR_PLANT, World, physics_for

    try:
        scenario = load_scenario(args.config or DEFAULT_CONFIG)
    except ConfigError as e:
        print(f"formation sitl: {e}", file=sys.stderr)
        return 2
    if not args.speedup > 0 or math.isnan(args.speedup):
        print("formation sitl: --speedup must be > 0", file=sys.stderr)
        return 2
    legacy_knobs = any(x is not None for x in (args.tau, args.jerk, args.delay))
    plant = args.plant or ("legacy" if legacy_knobs else FLAVOUR_PLANT[args.flavour])
    if plant != "legacy" and plant not in PRESETS:
        print(
            f"formation sitl: --plant: unknown plant {plant!r}; expected legacy or one of "
            f"{', '.join(sorted(PRESETS))}",
            file=sys.stderr,
        )
        return 2
    if plant != "legacy" and legacy_knobs:
        print("formation sitl: --tau/--jerk/--delay need --plant legacy", file=sys.stderr)
        return 2
    if plant == "legacy":
        tau = args.tau
        if tau is None:
            tau = scenario.model.inner_loop_tau_s or None  # None: the default lag
        physics = dataclasses.replace(
            physics_for(scenario, args.flavour, tau if tau is not None else DEFAULT_TAU_S),
            jerk_limit_m_s3=args.jerk or 0.0,
            delay_s=args.delay or 0.0,
        )
    else:
        physics = physics_for(scenario, args.flavour, plant=plant)
    try:
        world = World(
            scenario,
            args.flavour,
            scheme=args.scheme,
            link=args.link,
            base_port=args.base_port,
            n_vehicles=args.vehicles,
            physics=physics,
            airborne=args.airborne,
        )
    except OSError as e:
        print(f"formation sitl: cannot open sockets: {e}", file=sys.stderr)
        return 1
    stop = threading.Event()

    def _stop(signum, frame):  # noqa: ARG001
        stop.set()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    print(
        f"sitl: {scenario.name}: {world.n} vehicles, flavour {args.flavour}, "
        f"speedup {args.speedup:g}, plant {plant} (tau {world.fleet.plant_params.tau_s:g} s)"
    )
    for ep in world.endpoints:
        print(endpoint_line(ep))
    print("sitl: ready", flush=True)
    try:
        world.run(
            speedup=args.speedup, duration_s=args.duration, stop=stop, status_path=args.status
        )
    finally:
        world.close()
    try:
        print("sitl: stopped", flush=True)
    except BrokenPipeError:  # stdout closed by the reader (e.g. `| head`): still a clean stop
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
