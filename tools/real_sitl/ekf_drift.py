"""EKF2's velocity error against SIH's ground truth, from the ulogs of a real PX4 SIH run.

    PYTHONPATH=/path/to/pyulog python -m tools.real_sitl.ekf_drift RUN_DIR LAUNCH_OUT [--npz F]

``RUN_DIR`` is the start script's (``RUN_DIR/px4_i/log/*/*.ulg``, each instance's ulog
of that flight), ``LAUNCH_OUT`` the ``formation launch`` output of the same flight (its
``start.json`` t0 and each companion's tlog, whose LOCAL_POSITION_NED ``time_boot_ms`` maps
the autopilot's clock, the ulog's, onto team time). Prints, per vehicle and window after t0,
the mean and RMS of the reported minus the true north / east velocity, the accelerometer bias
estimate, the tilt error of the attitude estimate and the GNSS velocity innovation; ``--npz``
keeps the series on a 0.05 s grid of time since t0 for fits (docs/notes/px4_ekf_drift.md).
Needs pyulog (a benchmark-only dependency, not the project's).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

GRID_S = 0.05


def _flight_ulog(inst_dir: Path, after: float) -> Path:
    """The instance's ulog of the flight that started at wall time ``after`` (the first one
    last written after it: a run dir keeps the ulogs of every run)."""
    logs = sorted(
        (p for p in inst_dir.glob("log/*/*.ulg") if p.stat().st_mtime > after),
        key=lambda p: p.stat().st_mtime,
    )
    if not logs:
        raise SystemExit(f"no ulog under {inst_dir}/log written after the flight's start")
    return logs[0]


def boot_of_t0(tlog: Path, sysid: int, t0_s: float) -> float:
    """Autopilot boot time [s] at team time ``t0_s``, from the tlog's LOCAL_POSITION_NED."""
    from mavlink_bridge.tlog import read_tlog
    from tools.launch import sample_times

    t, boot = [], []
    for rec in read_tlog(tlog, types=["LOCAL_POSITION_NED"]):
        m = rec.msg
        if m.get_srcSystem() == sysid and m.get_srcComponent() == 1:
            t.append(rec.timestamp_s)
            boot.append(m.time_boot_ms * 1e-3)
    ts = sample_times(np.array(t), np.array(boot))
    return float(np.interp(t0_s, ts, np.array(boot)))


def _topic(ulog, name: str):
    for d in ulog.data_list:
        if d.name == name and d.multi_id == 0:
            return d.data
    return None


def _quat_tilt_yaw(q: np.ndarray):
    """Roll, pitch, yaw [rad] of quaternions (w, x, y, z) (N, 4)."""
    w, x, y, z = q.T
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1, 1))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def series(ulg: Path, boot_t0_s: float, t_from: float = -75.0, t_to: float = 60.0) -> dict:
    """The ulog's estimate and truth on a grid of time since t0 [s]."""
    from pyulog import ULog

    u = ULog(str(ulg))
    grid = np.arange(t_from, t_to, GRID_S)
    out: dict[str, np.ndarray] = {"t": grid}

    def on_grid(d, key):
        ts = d["timestamp"] * 1e-6 - boot_t0_s
        return np.interp(grid, ts, d[key], left=np.nan, right=np.nan)

    est = _topic(u, "vehicle_local_position")
    tru = _topic(u, "vehicle_local_position_groundtruth")
    for k in ("x", "y", "z", "vx", "vy", "vz", "ax", "ay"):
        out["est_" + k] = on_grid(est, k)
        if k in tru:
            out["true_" + k] = on_grid(tru, k)
    bias = _topic(u, "estimator_sensor_bias")
    if bias is not None:
        for j in range(3):
            out[f"accel_bias_{j}"] = on_grid(bias, f"accel_bias[{j}]")
            out[f"gyro_bias_{j}"] = on_grid(bias, f"gyro_bias[{j}]")
    att = _topic(u, "vehicle_attitude")
    gatt = _topic(u, "vehicle_attitude_groundtruth")
    if att is not None and gatt is not None:
        qe = np.stack([on_grid(att, f"q[{j}]") for j in range(4)], axis=1)
        qt = np.stack([on_grid(gatt, f"q[{j}]") for j in range(4)], axis=1)
        re, pe, ye = _quat_tilt_yaw(qe)
        rt, pt, yt = _quat_tilt_yaw(qt)
        out["roll_err"], out["pitch_err"] = re - rt, pe - pt
        out["yaw_err"] = np.angle(np.exp(1j * (ye - yt)))
        out["true_roll"], out["true_pitch"] = rt, pt
    inn = _topic(u, "estimator_innovations")
    if inn is not None:
        for j, ax in enumerate("ne"):
            out[f"gps_vel_innov_{ax}"] = on_grid(inn, f"gps_hvel[{j}]")
    gps = _topic(u, "vehicle_gps_position")
    if gps is not None:
        out["gps_vn"] = on_grid(gps, "vel_n_m_s")
        out["gps_ve"] = on_grid(gps, "vel_e_m_s")
    states = _topic(u, "estimator_states")
    if states is not None:
        for j in range(24):
            key = f"states[{j}]"
            if key in states:
                out[f"state_{j}"] = on_grid(states, key)
    out["verr_n"] = out["est_vx"] - out["true_vx"]
    out["verr_e"] = out["est_vy"] - out["true_vy"]
    out["perr_n"] = out["est_x"] - out["true_x"]
    out["perr_e"] = out["est_y"] - out["true_y"]
    return out


WINDOWS = ((-10, -5), (-5, 0), (0, 4), (4, 8), (8, 12), (12, 20), (20, 40))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("launch_out")
    ap.add_argument("--npz", default=None)
    ap.add_argument("--instances", type=int, default=3)
    a = ap.parse_args(argv)
    run, lo = Path(a.run_dir), Path(a.launch_out)
    t0 = float(json.loads((lo / "start.json").read_text())["t0_s"])
    keep: dict[str, np.ndarray] = {}
    for i in range(a.instances):
        ulg = _flight_ulog(run / f"px4_{i}", (lo / "start.json").stat().st_mtime)
        b0 = boot_of_t0(lo / f"vehicle_{i + 1}.tlog", i + 1, t0)
        s = series(ulg, b0)
        print(f"vehicle {i + 1}: {ulg.name}, t0 at boot {b0:.2f} s")
        print(
            "  window     verr_n mean/rms  verr_e mean/rms  ab_x  ab_y  pitch_err roll_err [mrad]"
        )
        for w0, w1 in WINDOWS:
            m = (s["t"] >= w0) & (s["t"] < w1)
            vn, ve = s["verr_n"][m], s["verr_e"][m]
            line = (
                f"  {w0:4d}..{w1:<4d} {np.nanmean(vn):+.3f}/{np.sqrt(np.nanmean(vn**2)):.3f}"
                f"    {np.nanmean(ve):+.3f}/{np.sqrt(np.nanmean(ve**2)):.3f}"
            )
            if "accel_bias_0" in s:
                bx, by = np.nanmean(s["accel_bias_0"][m]), np.nanmean(s["accel_bias_1"][m])
                line += f"  {bx:+.3f} {by:+.3f}"
            if "pitch_err" in s:
                line += (
                    f"  {1e3 * np.nanmean(s['pitch_err'][m]):+.1f}"
                    f" {1e3 * np.nanmean(s['roll_err'][m]):+.1f}"
                )
            print(line)
        for k, v in s.items():
            keep[f"v{i + 1}_{k}"] = v
    if a.npz:
        np.savez_compressed(a.npz, **keep)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


def replay_error(orig_ulg: Path, replayed_ulg: Path, boot_t0_s: float, t_from=-40.0, t_to=60.0):
    """(t, north error, east error) of a replayed estimate against the original flight's SIH
    ground truth, on the grid of time since t0 (the replay keeps the original's clock)."""
    from pyulog import ULog

    grid = np.arange(t_from, t_to, GRID_S)
    tru = _topic(ULog(str(orig_ulg)), "vehicle_local_position_groundtruth")
    est = _topic(ULog(str(replayed_ulg)), "vehicle_local_position")

    def og(d, k):
        return np.interp(grid, d["timestamp"] * 1e-6 - boot_t0_s, d[k], left=np.nan, right=np.nan)

    return grid, og(est, "vx") - og(tru, "vx"), og(est, "vy") - og(tru, "vy")
