"""Table of replayed EKF2 estimates against the original flight's ground truth (docs/notes/px4_ekf_drift.md).

    PYTHONPATH=PYULOG:. python3 tools/real_sitl/replay_table.py ORIG_ULOG LAUNCH_OUT VEHICLE REPLAYED.ulg...
"""
import json
import sys
from pathlib import Path

import numpy as np

sys.path[:0] = [str(Path(__file__).resolve().parents[2])]
from tools.real_sitl.ekf_drift import replay_error, boot_of_t0
orig, lo, vid = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
t0 = json.loads((lo / "start.json").read_text())["t0_s"]
b0 = boot_of_t0(lo / f"vehicle_{vid}.tlog", vid, t0)
W = ((-15, -10), (-10, -5), (-5, 0), (0, 4), (4, 8), (8, 12), (12, 20), (20, 40))
print("replay".ljust(28), " ".join(f"{a:>4d}..{b:<4d}" for a, b in W), "  (north error mean, m/s)")
for rp in sys.argv[4:]:
    t, en, ee = replay_error(orig, Path(rp), b0)
    print(Path(rp).parent.name.ljust(28), " ".join(f"{np.nanmean(en[(t>=a)&(t<b)]):+9.3f}" for a, b in W))
    print("   east".ljust(28), " ".join(f"{np.nanmean(ee[(t>=a)&(t<b)]):+9.3f}" for a, b in W))
