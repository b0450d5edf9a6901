"""``formation demo``: the README's first command.

Prints the off-line design of the embedded paper scenario (Section III and V), flies it in-process
(Section VI) and writes plots, the animation and a report into ``out/demo`` (or ``--out``).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from companion.config import DEFAULT_CONFIG, ConfigError, load_scenario


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="formation demo", description=__doc__.splitlines()[0])
    ap.add_argument("config", nargs="?", default=str(DEFAULT_CONFIG))
    ap.add_argument("--out", default="out/demo")
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--no-animation", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        scenario = load_scenario(args.config)
    except ConfigError as e:
        print(f"formation demo: {e}", file=sys.stderr)
        return 2
    from tools import sets_cmd, sim_cmd

    print("== off-line design (formation sets) ==")
    sets_cmd.main([args.config])
    print()
    print("== flight (formation sim) ==")
    out = Path(args.out)
    summary, _, files = sim_cmd.simulate_to_dir(
        scenario, out, duration_s=args.duration, animation=not args.no_animation
    )
    sim_cmd.print_summary(summary, out)
    print("plots, animation and report:")
    for f in files:
        print(f"  {f}")
    return sim_cmd.EXIT_COLLISION if summary["collisions"] else 0
