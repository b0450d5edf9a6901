"""Replay the real stacks' logged setpoints into the SITL emulator and compare its velocity.

``python -m tools.stack_fidelity [--data DIR] [--plant NAME|legacy]``

Each response of ``tests/data/stack_responses`` (see :mod:`tools.fit_stacks`) is flown through
the emulator's MAVLink interface as a ground station would: a lockstep :class:`sitl.world.World`
of one vehicle, a pymavlink client on its port, GUIDED (ArduPilot) or OFFBOARD (PX4), take-off,
hover, then every logged setpoint sent as SET_POSITION_TARGET_LOCAL_NED at its logged time
(acceleration-only type_mask 3135, velocity-only 3527), and LOCAL_POSITION_NED requested at
50 Hz. The emulator's horizontal velocity is compared with the real one over the comparison
window of :mod:`tools.fit_stacks` (RMS of the error vector's length). The replay starts from the
measured velocity at its first setpoint (the real hover drifted up to 0.05 m/s); that is the only
state set from outside. The preset's navigation error (a random term, :mod:`companion.plant`)
is off in these replays.

Opens UDP sockets on 127.0.0.1 (run it inside a private network namespace in tests).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

from companion.config import DEFAULT_CONFIG, load_scenario
from mavlink_bridge.testing import free_port_range
from tools.fit_stacks import DEFAULT_DATA, Case, arducopter_cases, px4_case, rms_h

__all__ = ["fly_case", "main", "ACC_ONLY", "VEL_ONLY"]

ACC_ONLY = 3135
VEL_ONLY = 3527
NAN = float("nan")


class _Gcs:
    def __init__(self, world, k: int = 0):
        self.world = world
        self.ep = world.endpoints[k]
        self.conn = mavutil.mavlink_connection(
            self.ep.pymavlink_url, source_system=245, source_component=190
        )
        self.conn.mav.robust_parsing = True
        self.lpos: list = []
        self.step(0.05)

    def drain(self) -> None:
        while True:
            m = self.conn.recv_match(blocking=False)
            if m is None:
                return
            if m.get_type() == "LOCAL_POSITION_NED":
                self.lpos.append((m.time_boot_ms / 1000.0, m.vx, m.vy, m.vz))

    def step(self, seconds: float) -> None:
        self.world.step(seconds)
        self.drain()

    def command(self, cmd: int, *p: float) -> None:
        q = list(p) + [0.0] * (7 - len(p))
        self.conn.mav.command_long_send(self.ep.sysid, 1, cmd, 0, *q)
        self.step(0.05)

    def setpoint(self, mask: int, vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0)) -> None:
        self.conn.mav.set_position_target_local_ned_send(
            0, self.ep.sysid, 1, mav.MAV_FRAME_LOCAL_NED, mask, 0, 0, 0, *vel, *acc, 0, 0
        )


def _world(flavour: str, plant: str | None):
    from companion.plant import preset
    from sitl.world import FLAVOUR_PLANT, World

    scenario = load_scenario(DEFAULT_CONFIG)
    stride = 1 if flavour == "px4" else 10
    kw = {}
    if plant == "legacy":
        kw["tau_s"] = 0.1
    else:
        # the stack's estimate error is random (the log holds the real flight's own draw of
        # it) or, for EKF2's under-read, a law fitted on the mean of 33 team flights: a step
        # replay compares the stack's response; the estimate error is held against team
        # flights (docs/plants.md, tests/test_plant.py, tests/test_px4_early_drift.py)
        name = plant or FLAVOUR_PLANT[flavour]
        kw["plant"] = preset(
            name,
            nav_velocity_error_m_s=0.0,
            nav_velocity_error_east_m_s=0.0,
            nav_position_error_m=0.0,
            nav_accel_underread_s=0.0,
            nav_accel_underread_east_s=0.0,
        )
    return World(scenario, flavour, base_port=free_port_range(1, stride), n_vehicles=1, **kw)


def _send(g: _Gcs, case: Case, k: int) -> None:
    vel, acc = case.sp_vel[k], case.sp_acc[k]
    if np.all(np.isfinite(vel)):
        g.setpoint(VEL_ONLY, vel=tuple(float(x) for x in vel))
    else:
        g.setpoint(ACC_ONLY, acc=tuple(float(x) for x in acc))


def fly_case(case: Case, plant: str | None = None) -> np.ndarray:
    """The emulator's velocity at the case's sample times, shape (M, 3).

    ``plant``: None = the flavour's default, "legacy" = the lag-only emulator (tau 0.1 s), else a
    preset name of :data:`companion.plant.PRESETS`."""
    flavour = "px4" if case.stack == "px4" else "ardupilot"
    world = _world(flavour, plant)
    try:
        g = _Gcs(world)
        g.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 20000)  # LOCAL_POSITION_NED at 50 Hz
        if flavour == "ardupilot":
            g.command(mav.MAV_CMD_DO_SET_MODE, 1, 4, 0)  # GUIDED
            g.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            g.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10.0)
            g.step(15.0)  # take-off to 10 m, then hover until still
        else:
            g.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            g.command(mav.MAV_CMD_NAV_TAKEOFF, *[NAN] * 6, world.origins[0].alt_m + 5.0)
            g.step(10.0)
            for _ in range(20):  # a velocity-zero stream before OFFBOARD (proof of life)
                g.setpoint(VEL_ONLY)
                g.step(0.05)
            g.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0)
            for _ in range(60):
                g.setpoint(VEL_ONLY)
                g.step(0.05)
        dt = world.dt_s
        t_start = world.time_s
        # first setpoint index due at each tick; the replay starts at case.t0
        t_rel = case.t0
        end = case.t[-1] + 2 * dt
        k = 0
        first = True
        g.lpos.clear()
        while t_rel <= end:
            sent = False
            while k < len(case.sp_t) and case.sp_t[k] <= t_rel + 1e-9:
                k += 1
                sent = True
            if sent:
                if first:
                    world.fleet.v[0, :2] = case.v0[:2]
                    first = False
                _send(g, case, k - 1)
            g.step(dt)
            t_rel += dt
        t_off = t_start - case.t0
        lp = np.array(g.lpos)
        t_emu = lp[:, 0] - t_off
        return np.stack([np.interp(case.t, t_emu, lp[:, j]) for j in (1, 2, 3)], axis=1)
    finally:
        world.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.stack_fidelity")
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--plant", default=None, help="default: the flavour's; legacy; or a preset")
    args = ap.parse_args(argv)
    rows = []
    for case in arducopter_cases(args.data) + [px4_case(args.data)]:
        v = fly_case(case, args.plant)
        r = rms_h(v, case)
        rn, re_ = np.sqrt(np.mean((v[:, :2] - case.v[:, :2]) ** 2, axis=0))
        rows.append((case.stack, case.name, r))
        print(
            f"{case.stack:10s} {case.name:13s} RMS {r:.4f} m/s (north {rn:.4f}, east {re_:.4f})",
            flush=True,
        )
    worst = max(r for s, _, r in rows if s == "arducopter")
    print(f"arducopter worst RMS {worst:.4f} m/s", file=sys.stderr)
    return 0 if math.isfinite(worst) else 1


if __name__ == "__main__":
    raise SystemExit(main())
