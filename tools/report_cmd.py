"""``formation report DIR [--out DIR2]``: figures, animation and report.md from a recorded run.

DIR is a ``formation sim`` run directory (see :mod:`tools.report`). Writes trajectories.png,
separation.png, modes.png, solve_times.png, flight.gif (and flight.mp4 when ffmpeg exists) and
report.md into DIR2 (default: DIR). Exit status: 0, 3 if the run had a collision, 2 if the run
cannot be read.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

EXIT_COLLISION = 3


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="formation report", description=__doc__.splitlines()[0])
    ap.add_argument("run", help="run directory written by formation sim")
    ap.add_argument("--out", default=None, help="output directory (default: the run directory)")
    ap.add_argument("--no-animation", action="store_true", help="skip the animation")
    ap.add_argument("--frames", type=int, default=80, help="maximum animation frames (default: 80)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from tools.report import RunDirError, collision_pairs, load_run, report_run

    t0 = time.perf_counter()
    try:
        run = load_run(args.run)
        out = Path(args.out) if args.out else Path(args.run)
        files = report_run(run, out, not args.no_animation, max(args.frames, 2))
    except RunDirError as e:
        print(f"formation report: {e}", file=sys.stderr)
        return 2
    print(f"report of {run.name} ({run.n_vehicles} vehicles, {run.n_steps} steps) in {out}/:")
    for f in files:
        print(f"  {f}")
    print(f"({time.perf_counter() - t0:.1f} s)")
    coll = collision_pairs(run)
    if coll:
        print(f"formation report: COLLISION between {coll}", file=sys.stderr)
        return EXIT_COLLISION
    return 0


if __name__ == "__main__":
    sys.exit(main())
