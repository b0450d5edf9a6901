"""MAVLink-facing autopilot emulation, one per vehicle, flavour "px4" or "ardupilot".

What it does is what ../shared/MAVLINK_NOTES.md records of the real stacks (sections 1-4):
HEARTBEAT from compid 1 with the live custom mode, COMMAND_LONG/COMMAND_INT with a COMMAND_ACK for
every command addressed to it, arming checks, take-off and landing, OFFBOARD (PX4) / GUIDED
(ArduPilot) with SET_POSITION_TARGET_LOCAL_NED honouring type_mask and frame, the setpoint
time-out failsafes (PX4: leave OFFBOARD after COM_OF_LOSS_T and hold; ArduPilot: keep the last
target for GUID_TIMEOUT, then brake and hold, still in GUIDED), telemetry streams at PX4-onboard
or ArduPilot-like default rates with SET_MESSAGE_INTERVAL / REQUEST_DATA_STREAM, the parameter
protocol for a small table, and an empty mission. Bad input is counted and logged, never raised.

The autopilot owns no socket and no clock: the world gives it received bytes, the simulated time
``now`` [s since boot] and a ``send(bytes)`` callable.
"""

from __future__ import annotations

import logging
import math
import os
import struct
from collections.abc import Callable
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")

import numpy as np  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from mavlink_bridge.geo import GeoOrigin  # noqa: E402

from .stack_tables import (  # noqa: E402
    APM_ARMABLE,
    APM_MODES,
    APM_STREAM_GROUPS,
    ARDUPILOT,
    AUTOPILOT_VERSION,
    DEFAULT_RATES_HZ,
    FLAVOURS,
    FORCE_SET,
    HOME_POSITION,
    IGN_ACC,
    IGN_POS,
    IGN_VEL,
    MAX_ABS_ACC_M_S2,
    MAX_ABS_POS_M,
    MAX_ABS_VEL_M_S,
    OFFBOARD_STREAM_MAX_AGE_S,
    PARAMS,
    PX4,
    PX4_MODES,
    R_ACCEPTED,
    R_DENIED,
    R_FAILED,
    R_TEMP_REJECTED,
    R_UNSUPPORTED,
    px4_mode,
)
from .telemetry import Telemetry  # noqa: E402
from .vehicle import Fleet  # noqa: E402

__all__ = ["Autopilot", "Counters", "PX4", "ARDUPILOT", "FLAVOURS", "px4_mode", "APM_MODES"]

log = logging.getLogger(__name__)


@dataclass
class Counters:
    """What the autopilot saw; tests and the status file read these."""

    rx_ok: int = 0
    rx_bad: int = 0
    rx_not_for_us: int = 0
    commands: int = 0
    commands_unknown: int = 0
    setpoints_ok: int = 0
    setpoints_rejected: int = 0
    setpoints_ignored: int = 0
    failsafes: int = 0
    tx: int = 0
    reject_reasons: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def _param_id(name: str) -> bytes:
    return name.encode()[:16]


class Autopilot(Telemetry):
    """One emulated autopilot for vehicle ``index`` of ``fleet``.

    Parameters
    ----------
    flavour : "px4" or "ardupilot".
    sysid : MAVLink system id (the config vehicle id).
    index : row of the vehicle in ``fleet``.
    fleet : the shared physics.
    origin : geodetic origin of this vehicle's local NED frame (its take-off point).
    send : called with each encoded outgoing frame (bytes).
    """

    def __init__(
        self,
        flavour: str,
        sysid: int,
        index: int,
        fleet: Fleet,
        origin: GeoOrigin,
        send: Callable[[bytes], None],
    ):
        if flavour not in FLAVOURS:
            raise ValueError(f"flavour must be one of {FLAVOURS}, got {flavour!r}")
        self.flavour = flavour
        self.px4 = flavour == PX4
        self.sysid = int(sysid)
        self.compid = mavlink.MAV_COMP_ID_AUTOPILOT1
        self.i = index
        self.fleet = fleet
        self.origin = origin
        self._send_bytes = send
        self.tx = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        self.rx = mavlink.MAVLink(None)
        self.rx.robust_parsing = True
        self.counters = Counters()
        self.params: dict[str, list] = {k: [v, isint] for k, (v, isint) in PARAMS[flavour].items()}
        self.params["MAV_SYS_ID" if self.px4 else "SYSID_THISMAV"][0] = self.sysid
        self._param_names = list(self.params)
        self.armed = False
        self.mode = "hold" if self.px4 else "stabilize"
        self.control = "idle"  # idle, hold, brake, setpoint, takeoff, land
        self.failsafe = False
        self.failsafe_since = 0.0
        self.last_sp_time = -math.inf
        self.last_sp: tuple | None = None  # (frame, mask, pos, vel, acc) in the local frame
        self.active_target: tuple[int, int, np.ndarray, np.ndarray, np.ndarray] | None = None
        self.guided_submode = "pos"
        self.landed_since = 0.0
        self.rates_hz = dict(DEFAULT_RATES_HZ[flavour])
        self.next_due: dict[int, float] = {m: 0.0 for m in self.rates_hz}
        self.now = 0.0
        if not fleet.landed[index]:
            # airborne start (launcher convenience): armed, holding the initial velocity
            self.armed = True
            fleet.motors_on[index] = True
            self.control = "cruise"
            if not self.px4:
                self.mode = "guided"

    # ------------------------------------------------------------------ helpers
    @property
    def custom_mode(self) -> int:
        return PX4_MODES[self.mode] if self.px4 else APM_MODES[self.mode]

    def param(self, name: str) -> float:
        return float(self.params[name][0])

    def _send(self, msg) -> None:
        buf = msg.pack(self.tx)
        self.tx.seq = (self.tx.seq + 1) % 256
        self.counters.tx += 1
        self._send_bytes(bytes(buf))

    def _statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        self._send(self.tx.statustext_encode(severity, text.encode()[:50]))

    def _reject(self, reason: str) -> None:
        c = self.counters
        c.setpoints_rejected += 1
        c.reject_reasons[reason] = c.reject_reasons.get(reason, 0) + 1
        if c.setpoints_rejected <= 20 or c.setpoints_rejected % 100 == 0:
            log.warning(
                "sysid %d: setpoint rejected: %s (total %d)",
                self.sysid,
                reason,
                c.setpoints_rejected,
            )

    @property
    def in_air(self) -> bool:
        return not bool(self.fleet.landed[self.i])

    # ------------------------------------------------------------------ input
    def new_parser(self):
        """A MAVLink parser for one more input stream (e.g. a TCP connection)."""
        p = mavlink.MAVLink(None)
        p.robust_parsing = True
        return p

    @staticmethod
    def _reset(parser) -> None:
        parser.buf = bytearray()
        parser.buf_index = 0
        parser.expected_length = mavlink.HEADER_LEN_V1 + 2

    def handle_stream(self, data: bytes, now: float, parser) -> list:
        """Bytes of a stream (TCP): frames may span calls, so left-over bytes are kept."""
        return self.handle_datagram(data, now, parser, datagram=False)

    def handle_datagram(self, data: bytes, now: float, parser=None, datagram: bool = True) -> list:
        """Parse one received datagram and act on every message; returns the messages."""
        self.now = now
        c = self.counters
        rx = self.rx if parser is None else parser
        try:
            msgs = rx.parse_buffer(data) or []
        except Exception as e:  # pymavlink raises on some malformed input; never crash
            log.warning("sysid %d: unparseable input (%s)", self.sysid, e)
            msgs = []
            c.rx_bad += 1
            self._reset(rx)
        if datagram and rx.buf_len() > 0:  # a datagram that ends mid-frame: truncated
            c.rx_bad += 1
            log.warning("sysid %d: truncated frame (%d bytes left over)", self.sysid, rx.buf_len())
            self._reset(rx)
        good = []
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                c.rx_bad += 1
                if c.rx_bad <= 20 or c.rx_bad % 100 == 0:
                    log.warning(
                        "sysid %d: bad data: %s (total %d)",
                        self.sysid,
                        getattr(m, "reason", "?"),
                        c.rx_bad,
                    )
                continue
            c.rx_ok += 1
            good.append(m)
            try:
                self._dispatch(m)
            except Exception:  # a handler bug must not stop the vehicle
                log.exception("sysid %d: error handling %s", self.sysid, m.get_type())
        return good

    def _for_us(self, m) -> bool:
        ts = getattr(m, "target_system", 0)
        tc = getattr(m, "target_component", 0)
        ok = ts in (0, self.sysid) and tc in (0, self.compid)
        if not ok:
            self.counters.rx_not_for_us += 1
        return ok

    def _dispatch(self, m) -> None:
        t = m.get_type()
        if t == "SET_POSITION_TARGET_LOCAL_NED":
            if self._for_us(m):
                self._setpoint(m)
        elif t == "COMMAND_LONG":
            if self._for_us(m):
                p = [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7]
                self._command(m.command, p, m, None)
        elif t == "COMMAND_INT":
            if self._for_us(m):
                p = [m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y), m.z]
                self._command(m.command, p, m, m.frame)
        elif t == "SET_MODE":
            if m.target_system in (0, self.sysid):
                r = self._set_mode(m.base_mode, m.custom_mode)
                if not self.px4:
                    self._ack(mavlink.MAVLINK_MSG_ID_SET_MODE, r, m)
            else:
                self.counters.rx_not_for_us += 1
        elif t == "PARAM_REQUEST_LIST":
            if self._for_us(m):
                for k in range(len(self._param_names)):
                    self._param_value(k)
        elif t == "PARAM_REQUEST_READ":
            if self._for_us(m):
                name = m.param_id.rstrip("\x00") if isinstance(m.param_id, str) else ""
                if m.param_index >= 0 and m.param_index < len(self._param_names):
                    self._param_value(m.param_index)
                elif name in self.params:
                    self._param_value(self._param_names.index(name))
        elif t == "PARAM_SET":
            if self._for_us(m):
                self._param_set(m)
        elif t == "REQUEST_DATA_STREAM":
            if self._for_us(m) and not self.px4:
                self._request_data_stream(m.req_stream_id, m.req_message_rate, m.start_stop)
        elif t == "MISSION_REQUEST_LIST":
            if self._for_us(m):
                self._send(
                    self.tx.mission_count_encode(
                        m.get_srcSystem(), m.get_srcComponent(), 0, getattr(m, "mission_type", 0)
                    )
                )
        elif t == "PING":
            if m.target_system == 0 and m.target_component == 0:
                self._send(
                    self.tx.ping_encode(m.time_usec, m.seq, m.get_srcSystem(), m.get_srcComponent())
                )
        elif t == "TIMESYNC":
            if m.tc1 == 0:
                self._send(self.tx.timesync_encode(int(self.now * 1e9), m.ts1))

    # ------------------------------------------------------------------ commands
    def _ack(self, command: int, result: int, m) -> None:
        self._send(
            self.tx.command_ack_encode(
                command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()
            )
        )

    def _command(self, cmd: int, p: list, m, frame: int | None) -> None:
        self.counters.commands += 1
        after = None
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            r = self._arm(p)
        elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
            r = self._set_mode(int(p[0]) if math.isfinite(p[0]) else 0, None, p[1], p[2])
        elif cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            r = self._takeoff(p, frame)
        elif cmd == mavlink.MAV_CMD_NAV_LAND:
            r = self._land()
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            r = self._set_interval(p[0], p[1])
        elif cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            msgid = int(p[0]) if math.isfinite(p[0]) else -1
            r = R_ACCEPTED if self._can_build(msgid) else R_DENIED
            if r == R_ACCEPTED:
                after = msgid
        elif cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            r, after = R_ACCEPTED, AUTOPILOT_VERSION
        elif cmd == mavlink.MAV_CMD_GET_HOME_POSITION:
            r, after = R_ACCEPTED, HOME_POSITION
        else:
            self.counters.commands_unknown += 1
            log.info("sysid %d: unsupported command %d", self.sysid, cmd)
            r = R_UNSUPPORTED
        self._ack(cmd, r, m)
        if after is not None:
            self._send_message(after)

    def _arm(self, p: list) -> int:
        force = abs(p[1] - 21196.0) < 0.5 if math.isfinite(p[1]) else False
        fleet, i = self.fleet, self.i
        if p[0] > 0.5:
            if self.armed:
                return R_ACCEPTED
            if fleet.frozen[i] and not force:
                return R_FAILED if not self.px4 else R_DENIED
            if not self.px4 and self.mode not in APM_ARMABLE and not force:
                self._statustext("Arm: Mode not armable", mavlink.MAV_SEVERITY_CRITICAL)
                return R_FAILED
            if self.px4 and self.mode == "offboard" and not self._stream_ok() and not force:
                return R_DENIED
            self.armed = True
            fleet.motors_on[i] = True
            self.landed_since = self.now
            if self.control == "idle":
                self._do_hold()
            log.info("sysid %d: armed", self.sysid)
            return R_ACCEPTED
        if not self.armed:
            return R_ACCEPTED
        if self.in_air and not force:
            return R_DENIED if self.px4 else R_FAILED
        self._disarm()
        return R_ACCEPTED

    def _disarm(self) -> None:
        self.armed = False
        self.failsafe = False  # a failsafe landing ends on the ground
        self.fleet.motors_on[self.i] = False
        self.control = "idle"
        self.active_target = None
        log.info("sysid %d: disarmed", self.sysid)

    def _set_mode(
        self, base_mode: int, custom_mode: int | None, p2: float = 0.0, p3: float = 0.0
    ) -> int:
        """DO_SET_MODE (custom_mode None: main/sub or mode number in p2/p3) or SET_MODE."""
        if not (base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
            return R_DENIED
        if self.px4:
            if custom_mode is None:
                main = int(p2) if math.isfinite(p2) else 0
                sub = int(p3) if math.isfinite(p3) else 0
            else:
                main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
            if main == 4 and sub == 0:
                sub = 3  # AUTO without sub mode: loiter
            want = px4_mode(main, sub)
            name = next((k for k, v in PX4_MODES.items() if v == want), None)
            if name is not None and name == self.mode and not self.failsafe:
                return R_ACCEPTED  # already in that mode: nothing is re-initialised
            if name == "offboard":
                if not self._stream_ok():
                    log.info("sysid %d: OFFBOARD rejected: no setpoint stream", self.sysid)
                    return R_TEMP_REJECTED
                self.mode = "offboard"
                self.failsafe = False
                self._apply_setpoint()
                return R_ACCEPTED
            if name in ("hold", "posctl", "ready"):
                self.mode = "hold" if name == "ready" else name
                self.failsafe = False
                self._do_brake_hold()
                return R_ACCEPTED
            if name == "land":
                return self._land()
            if name == "takeoff":
                return self._takeoff([math.nan] * 7, None)
            return R_TEMP_REJECTED  # manual modes need RC, which the SITL does not have
        number = int(custom_mode if custom_mode is not None else (p2 if math.isfinite(p2) else -1))
        name = next((k for k, v in APM_MODES.items() if v == number), None)
        if name is None:
            return R_FAILED
        if name == self.mode:
            return R_ACCEPTED  # ArduPilot: setting the current mode again changes nothing
        self.mode = name
        self.failsafe = False
        if name == "land":
            self._start_land()
        elif self.armed:
            if name == "guided":
                self.guided_submode = "pos"
                self._do_brake_hold()
            else:
                self._do_brake_hold()
        return R_ACCEPTED

    def _takeoff(self, p: list, frame: int | None) -> int:
        alt = p[6]
        if self.px4:
            home_amsl = self.origin.alt_m
            if not math.isfinite(alt) or alt - home_amsl < 0.5:
                rel = self.param("MIS_TAKEOFF_ALT")  # PX4: param7 is AMSL; NaN -> MIS_TAKEOFF_ALT
            else:
                rel = alt - home_amsl
            if not self.armed:
                return R_DENIED
        else:
            if frame is not None and frame != mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT:
                return R_DENIED
            if not self.armed or self.mode != "guided" or self.in_air:
                return R_FAILED
            if not math.isfinite(alt) or alt <= 0:
                return R_FAILED
            rel = alt
        if self.in_air and self.px4:
            return R_ACCEPTED
        fleet, i = self.fleet, self.i
        target = fleet.p[i].copy()
        target[2] = -float(rel)
        fleet.set_target(i, pos=target)
        self.control = "takeoff"
        self.active_target = (mavlink.MAV_FRAME_LOCAL_NED, 0x0DF8, target, np.zeros(3), np.zeros(3))
        if self.px4:
            self.mode = "takeoff"
        log.info("sysid %d: take-off to %.1f m", self.sysid, rel)
        return R_ACCEPTED

    def _land(self) -> int:
        if self.px4:
            self.mode = "land"
        else:
            self.mode = "land"
        self._start_land()
        return R_ACCEPTED

    def _start_land(self) -> None:
        fleet, i = self.fleet, self.i
        rate = fleet.params.descent_rate_m_s * 0.7
        fleet.set_target(
            i, pos=np.array([fleet.p[i, 0], fleet.p[i, 1], np.nan]), vel=np.array([0, 0, rate])
        )
        self.control = "land"
        self.active_target = (
            mavlink.MAV_FRAME_LOCAL_NED,
            0x0DC4,
            fleet.p_sp[i].copy(),
            fleet.v_ff[i].copy(),
            np.zeros(3),
        )

    def _do_hold(self) -> None:
        self.fleet.hold_position(self.i)
        self.control = "hold"
        self.active_target = (
            mavlink.MAV_FRAME_LOCAL_NED,
            0x0DF8,
            self.fleet.p_sp[self.i].copy(),
            np.zeros(3),
            np.zeros(3),
        )

    def _do_brake_hold(self) -> None:
        """Brake to a stop (velocity zero), then hold the position where it stopped."""
        if not self.armed:
            return
        self.fleet.brake(self.i)
        self.control = "brake"
        self.active_target = (
            mavlink.MAV_FRAME_LOCAL_NED,
            0x0DC7,
            np.zeros(3),
            np.zeros(3),
            np.zeros(3),
        )

    def _set_interval(self, msgid_f: float, interval_us: float) -> int:
        if not (math.isfinite(msgid_f) and math.isfinite(interval_us)):
            return R_DENIED
        msgid = int(msgid_f)
        if not self._can_build(msgid):
            return R_DENIED
        if interval_us < 0:
            self.rates_hz[msgid] = 0.0
        elif interval_us == 0:
            self.rates_hz[msgid] = DEFAULT_RATES_HZ[self.flavour].get(msgid, 0.0)
        else:
            self.rates_hz[msgid] = 1e6 / interval_us
        self.next_due[msgid] = self.now
        return R_ACCEPTED

    def _request_data_stream(self, stream_id: int, rate_hz: int, start: int) -> None:
        groups = (
            list(APM_STREAM_GROUPS) if stream_id == mavlink.MAV_DATA_STREAM_ALL else [stream_id]
        )
        for g in groups:
            for msgid in APM_STREAM_GROUPS.get(g, ()):
                self.rates_hz[msgid] = float(rate_hz) if start and rate_hz > 0 else 0.0
                self.next_due[msgid] = self.now

    # ------------------------------------------------------------------ parameters
    def _encode_param(self, name: str) -> tuple[float, int]:
        value, is_int = self.params[name]
        if not is_int:
            return float(value), mavlink.MAV_PARAM_TYPE_REAL32
        if self.px4:  # PX4 sends int32 bytewise in the float field
            return struct.unpack("<f", struct.pack("<i", int(value)))[
                0
            ], mavlink.MAV_PARAM_TYPE_INT32
        return float(value), mavlink.MAV_PARAM_TYPE_INT32

    def _param_value(self, index: int) -> None:
        name = self._param_names[index]
        v, t = self._encode_param(name)
        self._send(self.tx.param_value_encode(_param_id(name), v, t, len(self._param_names), index))

    def _param_set(self, m) -> None:
        name = m.param_id.rstrip("\x00") if isinstance(m.param_id, str) else ""
        if name not in self.params:
            log.info("sysid %d: PARAM_SET of unknown %r ignored", self.sysid, name)
            return
        is_int = self.params[name][1]
        if is_int and self.px4 and m.param_type != mavlink.MAV_PARAM_TYPE_REAL32:
            value = struct.unpack("<i", struct.pack("<f", m.param_value))[0]
        else:
            value = m.param_value
        if not math.isfinite(value):
            log.warning("sysid %d: PARAM_SET %s non-finite ignored", self.sysid, name)
        else:
            self.params[name][0] = int(round(value)) if is_int else float(value)
        self._param_value(self._param_names.index(name))

    # ------------------------------------------------------------------ setpoints
    def _stream_ok(self) -> bool:
        return self.now - self.last_sp_time <= OFFBOARD_STREAM_MAX_AGE_S

    def _setpoint(self, m) -> None:
        mask = int(m.type_mask)
        frame = int(m.coordinate_frame)
        pos = np.array([m.x, m.y, m.z], dtype=float)
        vel = np.array([m.vx, m.vy, m.vz], dtype=float)
        acc = np.array([m.afx, m.afy, m.afz], dtype=float)
        if self.px4:
            if self.param("MAV_FWDEXTSP") == 0:  # external setpoints not forwarded
                self.counters.setpoints_ignored += 1
                return
            if frame not in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_NED):
                self._reject(f"coordinate frame {frame} unsupported")
                return
            if mask & FORCE_SET and (mask & IGN_ACC) != IGN_ACC:
                self._reject("force setpoint not supported")
                return
            for k in range(3):  # an ignore bit set -> that component NaN
                if mask & (1 << k):
                    pos[k] = np.nan
                if mask & (8 << k):
                    vel[k] = np.nan
                if mask & (64 << k):
                    acc[k] = np.nan
            if not self._values_ok(pos, vel, acc, mask):
                return
            if np.all(np.isnan(np.concatenate([pos, vel, acc]))):
                self._reject("invalid setpoint: position, velocity and acceleration all ignored")
                return
            if frame == mavlink.MAV_FRAME_BODY_NED:  # yaw is 0: body axes = NED axes, pos relative
                pos = pos + self.fleet.p[self.i]
            self.last_sp = (frame, mask, pos, vel, acc)
            self.last_sp_time = self.now
            self.counters.setpoints_ok += 1
            if self.mode == "offboard":
                self._apply_setpoint()
            return
        # ArduPilot Copter
        if self.mode != "guided" or not self.armed or not self.in_air:
            self.counters.setpoints_ignored += 1
            return
        if frame not in (1, 7, 8, 9):
            self._reject(f"coordinate frame {frame} unsupported")
            self._do_brake_hold()
            return
        use_p = not (mask & IGN_POS)
        use_v = not (mask & IGN_VEL)
        use_a = not (mask & IGN_ACC)
        if use_a and mask & FORCE_SET:
            self._reject("force setpoint not supported")
            self._do_brake_hold()
            return
        if not (
            (use_p and use_v)
            or (use_v and not use_p)
            or (use_a and not use_p and not use_v)
            or (use_p and not use_a)
        ):
            self._reject(f"type_mask {mask} combination unsupported")
            self._do_brake_hold()
            return
        for used, arr, name in (
            (use_p, pos, "position"),
            (use_v, vel, "velocity"),
            (use_a, acc, "acceleration"),
        ):
            if used and np.isnan(arr).any():
                self._reject(f"NaN {name} (type_mask {mask})")
                self._do_brake_hold()
                return
        nan3 = np.full(3, np.nan)
        pos, vel, acc = (pos if use_p else nan3), (vel if use_v else nan3), (acc if use_a else nan3)
        if not self._values_ok(pos, vel, acc, mask):
            self._do_brake_hold()
            return
        if use_p and frame in (7, 8, 9):  # offset frames; yaw is 0 so body = NED
            pos = pos + self.fleet.p[self.i]
        self.guided_submode = "pos" if use_p else ("vel" if use_v else "accel")
        self.last_sp = (frame, mask, pos, vel, acc)
        self.last_sp_time = self.now
        self.counters.setpoints_ok += 1
        self._apply_setpoint()

    def _values_ok(self, pos, vel, acc, mask) -> bool:
        """Given (non-NaN) components must be finite and in range; ArduPilot: no NaN at all."""
        groups = (
            ("position", pos, MAX_ABS_POS_M),
            ("velocity", vel, MAX_ABS_VEL_M_S),
            ("acceleration", acc, MAX_ABS_ACC_M_S2),
        )
        for name, arr, lim in groups:
            given = arr[~np.isnan(arr)]
            if given.size and not np.all(np.isfinite(given)):
                self._reject(f"non-finite {name} (type_mask {mask})")
                return False
            if given.size and np.any(np.abs(given) > lim):
                self._reject(f"{name} out of range (|value| > {lim:g})")
                return False
            if not self.px4 and 0 < np.isnan(arr).sum() < 3:
                self._reject(f"NaN {name} component (type_mask {mask})")
                return False
        return True

    def _apply_setpoint(self) -> None:
        if self.last_sp is None or not self.armed:
            return
        frame, mask, pos, vel, acc = self.last_sp
        self.fleet.set_target(self.i, pos=pos, vel=vel, acc=acc)
        self.control = "setpoint"
        self.active_target = (frame, mask, pos, vel, acc)

    # ------------------------------------------------------------------ time step
    def update(self, now: float) -> None:
        """Mode logic and failsafes at simulated time ``now`` [s]; call before the physics step."""
        self.now = now
        fleet, i = self.fleet, self.i
        if fleet.frozen[i]:
            return
        landed = bool(fleet.landed[i])
        if self.armed:
            if self.control == "takeoff":
                # the stack believes it is there when it settles at its hold error
                err = abs(fleet.p[i, 2] - fleet.p_sp[i, 2] - fleet.plant.alt_bias_m[i])
                if err < 0.1 and abs(fleet.v[i, 2]) < 0.2:
                    self.control = "hold"
                    if self.px4:
                        self.mode = "hold"
                    log.info("sysid %d: take-off complete", self.sysid)
            elif self.control == "brake":
                if np.linalg.norm(fleet.v[i]) < 0.2:
                    self._do_hold()
            elif self.control == "land" and landed:
                if not self.px4 or now - self.landed_since >= self.param("COM_DISARM_LAND"):
                    self._disarm()
                    if self.px4:
                        self.mode = "hold"
            if not landed or self.control == "takeoff":
                self.landed_since = now
            elif self.control != "land":
                delay = self.param("COM_DISARM_PRFLT") if self.px4 else self.param("DISARM_DELAY")
                if delay > 0 and now - self.landed_since >= delay:
                    log.info("sysid %d: auto-disarm after %.0f s on the ground", self.sysid, delay)
                    self._disarm()
        # setpoint time-outs
        if self.px4 and self.mode == "offboard":
            loss_t = self.param("COM_OF_LOSS_T")
            if now - self.last_sp_time > loss_t:
                # COM_OBL_RC_ACT 0: Position mode; without RC its flight task fails and the
                # vehicle lands in place and disarms (seen on PX4 1.15 SIH), see _px4_failsafe_land
                log.warning(
                    "sysid %d: offboard setpoints lost for %.2f s: Position mode, no RC: landing",
                    self.sysid,
                    loss_t,
                )
                self.mode = "posctl"
                self.failsafe = True
                self.failsafe_since = now
                self.counters.failsafes += 1
                self._statustext(
                    "Failsafe: offboard lost, no RC: landing", mavlink.MAV_SEVERITY_WARNING
                )
                self._do_brake_hold()
        elif (
            self.px4
            and self.failsafe
            and self.mode == "posctl"
            and self.control in ("brake", "hold")
            and now - self.failsafe_since >= self.param("COM_RC_LOSS_T")
        ):
            self._start_land()  # mode stays Position; the failsafe flight task descends
        elif (
            not self.px4
            and self.mode == "guided"
            and self.control == "setpoint"
            and self.guided_submode in ("vel", "accel")
            and now - self.last_sp_time > self.param("GUID_TIMEOUT")
        ):
            # ArduCopter zeroes the targets within the same sub-mode (no hold re-init): the
            # reference brakes from where it is, and stays at velocity zero (still GUIDED)
            log.warning("sysid %d: guided setpoints timed out: braking", self.sysid)
            self.counters.failsafes += 1
            self.fleet.brake(self.i, same_submode=True)
            self.control = "timeout"
            self.active_target = (
                mavlink.MAV_FRAME_LOCAL_NED,
                0x0DC7,
                np.zeros(3),
                np.zeros(3),
                np.zeros(3),
            )
