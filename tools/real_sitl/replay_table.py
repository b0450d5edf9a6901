"""Replayed EKF2 estimates against the original flight's SIH ground truth, per window of t - t0.

    PYTHONPATH=PYULOG:. python3 -m tools.real_sitl.replay_table ORIG_ULOG LAUNCH_OUT VEHICLE \
        REPLAYED.ulg...

(docs/notes/px4_ekf_drift.md; the replays come from tools/real_sitl/ekf_replay.sh.)
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from tools.real_sitl.ekf_drift import boot_of_t0, replay_error

WINDOWS = ((-15, -10), (-10, -5), (-5, 0), (0, 4), (4, 8), (8, 12), (12, 20), (20, 40))


def main(argv: list[str]) -> int:
    orig, lo, vid = Path(argv[0]), Path(argv[1]), int(argv[2])
    t0 = json.loads((lo / "start.json").read_text())["t0_s"]
    b0 = boot_of_t0(lo / f"vehicle_{vid}.tlog", vid, t0)
    head = " ".join(f"{a:>4d}..{b:<4d}" for a, b in WINDOWS)
    print("replay".ljust(28), head, "  (mean error, m/s)")
    for rp in argv[3:]:
        t, en, ee = replay_error(orig, Path(rp), b0)
        for name, e in ((Path(rp).parent.name + " north", en), ("   east", ee)):
            cells = " ".join(f"{np.nanmean(e[(t >= a) & (t < b)]):+9.3f}" for a, b in WINDOWS)
            print(name.ljust(28), cells)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
