"""Telemetry of the emulated autopilot: which stream is due, and each message's encoding.

A mixin of :class:`sitl.autopilot.Autopilot` (it reads the autopilot's mode, arming state, targets
and its vehicle in the shared :class:`sitl.vehicle.Fleet`); split from it so that the command and
setpoint handling stays readable in one sitting.
"""

from __future__ import annotations

import math

import numpy as np

from .stack_tables import (
    ATTITUDE,
    AUTOPILOT_VERSION,
    CAPABILITIES,
    EXTENDED_SYS_STATE,
    GLOBAL_POSITION_INT,
    GPS_GLOBAL_ORIGIN,
    HEARTBEAT,
    HOME_POSITION,
    LOCAL_POSITION_NED,
    POSITION_TARGET_LOCAL_NED,
    SENSORS_ALL,
    SYS_STATUS,
    mavlink,
)
from .vehicle import GRAVITY_M_S2

__all__ = ["Telemetry"]


class Telemetry:
    """Streams and message builders (uses the attributes :class:`Autopilot` sets)."""

    def send_due(self, now: float) -> None:
        """Send every stream whose time has come."""
        self.now = now
        for msgid, hz in self.rates_hz.items():
            if hz <= 0:
                continue
            due = self.next_due.get(msgid, 0.0)
            if now + 1e-9 >= due:
                period = 1.0 / hz
                due += period
                if due < now:
                    due = now + period
                self.next_due[msgid] = due
                self._send_message(msgid)

    def _can_build(self, msgid: int) -> bool:
        return msgid in _BUILDERS

    def _send_message(self, msgid: int) -> None:
        msg = getattr(self, _BUILDERS[msgid])()
        if msg is not None:
            self._send(msg)

    def _time_ms(self) -> int:
        return int(round(self.now * 1000)) & 0xFFFFFFFF

    def _heartbeat(self):
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.px4:
            base |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
            if self.mode in ("offboard", "hold", "takeoff", "land", "posctl"):
                base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
            if self.mode in ("hold", "takeoff", "land"):
                base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED
        else:
            base |= (
                mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
            )
            if self.mode == "guided":
                base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if self.failsafe:
            status = mavlink.MAV_STATE_CRITICAL
        elif self.armed:
            status = mavlink.MAV_STATE_ACTIVE
        else:
            status = mavlink.MAV_STATE_STANDBY
        ap = mavlink.MAV_AUTOPILOT_PX4 if self.px4 else mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        return self.tx.heartbeat_encode(
            mavlink.MAV_TYPE_QUADROTOR, ap, base, self.custom_mode, status, 3
        )

    def _sys_status(self):
        return self.tx.sys_status_encode(
            SENSORS_ALL, SENSORS_ALL, SENSORS_ALL, 200, 16000, -1, 100, 0, 0, 0, 0, 0, 0
        )

    def _attitude(self):
        a = self.fleet.a[self.i]
        pitch = -math.atan2(a[0], GRAVITY_M_S2)
        roll = math.atan2(a[1], GRAVITY_M_S2)
        return self.tx.attitude_encode(self._time_ms(), roll, pitch, 0.0, 0.0, 0.0, 0.0)

    def _local_position(self):
        p, v = self.fleet.measured(self.i)
        return self.tx.local_position_ned_encode(
            self._time_ms(), p[0], p[1], p[2], v[0], v[1], v[2]
        )

    def _global_position(self):
        p, v = self.fleet.measured(self.i)
        lat, lon, alt = self.origin.to_geodetic(p)
        vc = np.clip(np.round(v * 100.0), -32767, 32767).astype(int)
        return self.tx.global_position_int_encode(
            self._time_ms(),
            int(round(lat * 1e7)),
            int(round(lon * 1e7)),
            int(round(alt * 1000.0)),
            int(round(-p[2] * 1000.0)),
            int(vc[0]),
            int(vc[1]),
            int(vc[2]),
            0,
        )

    def _extended_sys_state(self):
        if self.fleet.landed[self.i]:
            state = mavlink.MAV_LANDED_STATE_ON_GROUND
        elif self.control == "takeoff":
            state = mavlink.MAV_LANDED_STATE_TAKEOFF
        elif self.control == "land":
            state = mavlink.MAV_LANDED_STATE_LANDING
        else:
            state = mavlink.MAV_LANDED_STATE_IN_AIR
        return self.tx.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_MC, state)

    def _home_position(self):
        o = self.origin
        return self.tx.home_position_encode(
            int(round(o.lat_deg * 1e7)),
            int(round(o.lon_deg * 1e7)),
            int(round(o.alt_m * 1000)),
            0.0,
            0.0,
            0.0,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            int(self.now * 1e6),
        )

    def _gps_global_origin(self):
        o = self.origin
        return self.tx.gps_global_origin_encode(
            int(round(o.lat_deg * 1e7)),
            int(round(o.lon_deg * 1e7)),
            int(round(o.alt_m * 1000)),
            int(self.now * 1e6),
        )

    def _autopilot_version(self):
        if self.px4:
            sw = (1 << 24) | (15 << 16) | (4 << 8) | 255
        else:
            sw = (4 << 24) | (5 << 16) | (6 << 8) | 255
        return self.tx.autopilot_version_encode(
            CAPABILITIES, sw, sw, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 1000 + self.sysid
        )

    def _position_target(self):
        t = self.active_target
        if t is None:
            return None
        frame, mask, pos, vel, acc = t
        f = [float(x) if math.isfinite(x) else 0.0 for x in (*pos, *vel, *acc)]
        return self.tx.position_target_local_ned_encode(self._time_ms(), frame, mask, *f, 0.0, 0.0)


_BUILDERS: dict[int, str] = {  # message id -> the method that builds it
    HEARTBEAT: "_heartbeat",
    SYS_STATUS: "_sys_status",
    ATTITUDE: "_attitude",
    LOCAL_POSITION_NED: "_local_position",
    GLOBAL_POSITION_INT: "_global_position",
    EXTENDED_SYS_STATE: "_extended_sys_state",
    HOME_POSITION: "_home_position",
    GPS_GLOBAL_ORIGIN: "_gps_global_origin",
    AUTOPILOT_VERSION: "_autopilot_version",
    POSITION_TARGET_LOCAL_NED: "_position_target",
}
