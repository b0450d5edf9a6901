"""Autopilot adapters: PX4 OFFBOARD and ArduPilot Copter GUIDED behind one interface.

Only what a real flight stack does is relied on (MAVLINK_NOTES sections 0-2): the autopilot is
learned from its HEARTBEAT (compid 1, autopilot != INVALID); every command is a COMMAND_LONG
confirmed by COMMAND_ACK with retries and a deadline; acceleration setpoints are
SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED with type_mask 3135; the control mode is
read from the live HEARTBEAT custom_mode; positions come from LOCAL_POSITION_NED relative to the
autopilot's own origin (GPS_GLOBAL_ORIGIN, or HOME_POSITION) and are converted into the team
frame.

Single-threaded: the adapter reads its link only inside :meth:`AutopilotAdapter.pump` and the
blocking calls (:meth:`~AutopilotAdapter.command`, :meth:`~AutopilotAdapter.wait_heartbeat`),
and every message read there updates the adapter's state. Every wait is bounded twice: by the
injected ``clock`` and by real time, so a frozen simulated clock cannot hang it.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .connection import Link, mavlink
from .geo import GeoOrigin

__all__ = [
    "AP_COMPID",
    "MASK_ACCEL",
    "MASK_VEL_ACCEL",
    "MASK_VEL",
    "ArduPilotAdapter",
    "AutopilotAdapter",
    "AutopilotCounters",
    "AutopilotError",
    "CommandRejected",
    "CommandResult",
    "CommandTimeout",
    "HeartbeatTimeout",
    "Px4Adapter",
    "SetpointStreamNotFlowing",
    "StateUnavailable",
    "VehicleState",
    "ZHold",
    "make_adapter",
]

log = logging.getLogger(__name__)

AP_COMPID = mavlink.MAV_COMP_ID_AUTOPILOT1  # 1
FRAME_LOCAL_NED = mavlink.MAV_FRAME_LOCAL_NED  # 1
MASK_ACCEL = 3135  # accel only (pos, vel, yaw, yaw_rate ignored; FORCE_SET clear)
MASK_VEL_ACCEL = 3079  # velocity + accel feed-forward (pos, yaw, yaw_rate ignored)
MASK_VEL = 3527  # velocity only (pos, accel, yaw, yaw_rate ignored)
_ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED  # 128
_CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED  # 1
_MAX_POS_M = 1.0e5
_MAX_VEL_M_S = 100.0
_REAL_POLL_S = 0.01


# ---------------------------------------------------------------------------------------------
# results and failures
# ---------------------------------------------------------------------------------------------
class AutopilotError(RuntimeError):
    """Base of the adapter's named failures."""


class HeartbeatTimeout(AutopilotError):
    """No autopilot HEARTBEAT (compid 1) within the deadline."""


class CommandTimeout(AutopilotError):
    """No COMMAND_ACK for a command after all retries, within its deadline."""

    def __init__(self, command: int, attempts: int, elapsed_s: float) -> None:
        super().__init__(
            f"command {command}: no COMMAND_ACK after {attempts} sends, {elapsed_s:.2f} s"
        )
        self.command = command
        self.attempts = attempts
        self.elapsed_s = elapsed_s


class CommandRejected(AutopilotError):
    """COMMAND_ACK with a result other than ACCEPTED.

    Attributes
    ----------
    result : int
        MAV_RESULT (1 TEMPORARILY_REJECTED, 2 DENIED, 3 UNSUPPORTED, 4 FAILED, ...).
    """

    def __init__(self, command: int, result: int) -> None:
        name = (
            mavlink.enums["MAV_RESULT"][result].name
            if result in mavlink.enums["MAV_RESULT"]
            else str(result)
        )
        super().__init__(f"command {command} rejected: {name}")
        self.command = command
        self.result = result
        self.result_name = name


class StateUnavailable(AutopilotError):
    """No valid LOCAL_POSITION_NED yet, or the autopilot's local origin is unknown."""


class SetpointStreamNotFlowing(AutopilotError):
    """PX4 refuses OFFBOARD unless setpoints are already streaming (>= 2 Hz)."""


@dataclass(frozen=True)
class CommandResult:
    """An accepted command: id, MAV_RESULT (0), sends used, time to the ACK [s, clock]."""

    command: int
    result: int
    attempts: int
    elapsed_s: float


@dataclass(frozen=True)
class VehicleState:
    """Own state from the autopilot.

    Attributes
    ----------
    pos_ned_m, vel_ned_m_s : ndarray, shape (3,)
        Position [m] and velocity [m/s] in the team NED frame.
    local_pos_ned_m : ndarray, shape (3,)
        Position in the autopilot's own LOCAL_NED frame.
    time_boot_ms : int
        Autopilot time of the sample.
    received_at_s : float
        When it was read, on the adapter's clock [s].
    """

    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    local_pos_ned_m: np.ndarray
    time_boot_ms: int
    received_at_s: float


@dataclass(frozen=True)
class AutopilotCounters:
    """Adapter counters (a snapshot)."""

    heartbeats: int
    commands_sent: int
    acks: int
    state_ok: int
    state_invalid: int
    origin_invalid: int
    setpoints_sent: int
    reboots_detected: int
    z_hold_without_state: int


@dataclass(frozen=True)
class ZHold:
    """Altitude hold for planar plans (afz = 0 alone lets a real vehicle drift: MAVLINK_NOTES 1).

    ``accel = kp_accel e + ki_accel int(e) - kd_accel vz`` with e = z_ref - z (clipped to
    +-max_accel_m_s2) for the acceleration-only mode: the integral takes out a stack's steady
    thrust error (an acceleration applied open loop, as PX4 does, leaves a PD with a steady
    altitude error); ``vz = kp_vel (z_ref - z)`` (clipped to +-max_vel_m_s) for the velocity +
    feed-forward mode, where the stack's own velocity loop has the integrator. NED: z positive
    down.
    """

    kp_accel: float = 1.0  # [1/s^2]
    kd_accel: float = 1.8  # [1/s]
    ki_accel: float = 0.3  # [1/s^3]
    max_integral_m_s2: float = 1.0  # anti-windup bound of ki_accel int(e)
    kp_vel: float = 2.0  # [1/s] (1.0 left 0.32-0.34 m peaks on PX4 SIH while it manoeuvres)
    max_accel_m_s2: float = 2.0
    max_vel_m_s: float = 1.0

    def accel(self, z_m: float, vz_m_s: float, z_ref_m: float, integral: float = 0.0) -> float:
        """Down acceleration command [m/s^2] (``integral``: the ki term, kept by the adapter)."""
        a = self.kp_accel * (z_ref_m - z_m) - self.kd_accel * vz_m_s + integral
        return float(np.clip(a, -self.max_accel_m_s2, self.max_accel_m_s2))

    def velocity(self, z_m: float, z_ref_m: float) -> float:
        """Down velocity command [m/s]."""
        return float(np.clip(self.kp_vel * (z_ref_m - z_m), -self.max_vel_m_s, self.max_vel_m_s))


def _finite3(name: str, v: Sequence[float] | np.ndarray) -> np.ndarray:
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 3 finite numbers, got {v!r}")
    return a


# ---------------------------------------------------------------------------------------------
# the adapter
# ---------------------------------------------------------------------------------------------
class AutopilotAdapter:
    """Common part of the PX4 and ArduPilot adapters (use a subclass).

    Parameters
    ----------
    link : Link
        The companion's link to its autopilot (sysid = vehicle id, compid 191).
    team_origin : GeoOrigin
        The team frame.
    clock : callable
        Monotonic seconds for ages and deadlines; default ``time.monotonic``.
    target_system : int, optional
        Expected autopilot sysid; default: the first autopilot HEARTBEAT seen.
    heartbeat_timeout_s : float
        An autopilot silent for longer is not "in control mode".
    z_hold : ZHold
        Gains of the optional altitude hold.
    """

    FLAVOUR = "generic"
    CONTROL_MODE_NAME = ""
    SETPOINT_TIMEOUT_S = 1.0  # autopilot's setpoint loss timeout [s]
    UNUSED_PARAM = 0.0

    def __init__(
        self,
        link: Link,
        team_origin: GeoOrigin,
        *,
        clock: Callable[[], float] = time.monotonic,
        target_system: int | None = None,
        heartbeat_timeout_s: float = 3.0,
        z_hold: ZHold | None = None,
    ) -> None:
        self.link = link
        # sends may come from the companion's keep-alive thread too: one frame at a time
        self._tx = getattr(link, "lock", None) or contextlib.nullcontext()
        self.team_origin = team_origin
        self.clock = clock
        self.target_system = target_system
        self.target_component = AP_COMPID
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.z_hold = z_hold or ZHold()
        self._hb: Any = None
        self._hb_at: float | None = None
        self._lpn: Any = None
        self._lpn_at = 0.0
        self._origin: GeoOrigin | None = None
        self._home: Any = None
        self._last_setpoint_at: float | None = None
        self._zi = 0.0  # ki int(e) of the acceleration-mode altitude hold [m/s^2]
        self._zi_at: float | None = None
        self._setpoints_in_window: list[float] = []
        self._n = dict.fromkeys(AutopilotCounters.__dataclass_fields__, 0)

    # -- reading ----------------------------------------------------------------------------
    def _is_autopilot(self, m: Any) -> bool:
        if m.get_srcComponent() != AP_COMPID:
            return False
        if self.target_system is not None and m.get_srcSystem() != self.target_system:
            return False
        return True

    def process(self, m: Any) -> None:
        """Update the adapter from one received message (others are ignored)."""
        if not self._is_autopilot(m):
            return
        t = m.get_type()
        now = self.clock()
        if t == "HEARTBEAT":
            if m.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                return
            if self.target_system is None:
                self.target_system = m.get_srcSystem()
            self._hb, self._hb_at = m, now
            self._n["heartbeats"] += 1
        elif t == "LOCAL_POSITION_NED":
            vals = (m.x, m.y, m.z, m.vx, m.vy, m.vz)
            if (
                not all(math.isfinite(v) for v in vals)
                or max(map(abs, vals[:3])) > _MAX_POS_M
                or max(map(abs, vals[3:])) > _MAX_VEL_M_S
            ):
                self._n["state_invalid"] += 1
                return
            if self._lpn is not None and m.time_boot_ms + 1000 < self._lpn.time_boot_ms:
                # time went backwards: the autopilot rebooted; its origin may have moved
                self._n["reboots_detected"] += 1
                log.warning(
                    "autopilot %s: time_boot_ms went back, reboot assumed", self.target_system
                )
                self._origin = None
                self._home = None
            self._lpn, self._lpn_at = m, now
            self._n["state_ok"] += 1
        elif t == "GPS_GLOBAL_ORIGIN":
            lat, lon = m.latitude * 1e-7, m.longitude * 1e-7
            if not (-90 <= lat <= 90 and -180 <= lon <= 180) or (
                m.latitude == 0 and m.longitude == 0
            ):
                self._n["origin_invalid"] += 1
                return
            self._origin = GeoOrigin(lat, lon, m.altitude * 1e-3)
        elif t == "HOME_POSITION":
            lat, lon = m.latitude * 1e-7, m.longitude * 1e-7
            vals = (m.x, m.y, m.z)
            if not (-90 <= lat <= 90 and -180 <= lon <= 180) or not all(
                math.isfinite(v) for v in vals
            ):
                self._n["origin_invalid"] += 1
                return
            self._home = m
        elif t == "COMMAND_ACK":
            self._n["acks"] += 1

    def pump(self, timeout_s: float = 0.0, max_messages: int = 500) -> int:
        """Read and process what the link has (waiting up to ``timeout_s`` for the first)."""
        n = 0
        m = self.link.recv(None, timeout_s)
        while m is not None and n < max_messages:
            self.process(m)
            n += 1
            m = self.link.recv(None, 0.0)
        return n

    def _wait(self, pred: Callable[[Any], bool], timeout_s: float) -> Any | None:
        t_end = self.clock() + timeout_s
        r_end = time.monotonic() + timeout_s
        while True:
            m = self.link.recv(None, _REAL_POLL_S)
            if m is not None:
                self.process(m)
                if pred(m):
                    return m
            if self.clock() >= t_end or time.monotonic() >= r_end:
                return None

    def wait_heartbeat(self, timeout_s: float = 5.0) -> tuple[int, int]:
        """Wait for the autopilot's HEARTBEAT and learn its sysid/compid.

        Raises
        ------
        HeartbeatTimeout
        """
        if self._hb is not None and self.heartbeat_age_s() <= self.heartbeat_timeout_s:
            return self.target_system, self.target_component  # type: ignore[return-value]
        m = self._wait(
            lambda m: (
                m.get_type() == "HEARTBEAT"
                and self._is_autopilot(m)
                and m.autopilot != mavlink.MAV_AUTOPILOT_INVALID
            ),
            timeout_s,
        )
        if m is None:
            raise HeartbeatTimeout(f"no autopilot HEARTBEAT on {self.link.url} in {timeout_s} s")
        if self.FLAVOUR == "px4" and m.autopilot != mavlink.MAV_AUTOPILOT_PX4:
            log.warning("PX4 adapter: autopilot field is %d", m.autopilot)
        if self.FLAVOUR == "ardupilot" and m.autopilot != mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
            log.warning("ArduPilot adapter: autopilot field is %d", m.autopilot)
        return self.target_system, self.target_component  # type: ignore[return-value]

    # -- commands ---------------------------------------------------------------------------
    def _require_target(self) -> int:
        if self.target_system is None:
            raise HeartbeatTimeout("no autopilot known yet: call wait_heartbeat() first")
        return self.target_system

    def command(
        self, cmd_id: int, params: Sequence[float] = (), *, timeout_s: float = 2.0, retries: int = 3
    ) -> CommandResult:
        """Send COMMAND_LONG ``cmd_id`` and wait for its COMMAND_ACK.

        Sent up to ``retries + 1`` times (confirmation 0, 1, ...), each waiting
        ``timeout_s / (retries + 1)``; an IN_PROGRESS ack extends the wait (no re-send) up to
        ``timeout_s`` overall.

        Parameters
        ----------
        cmd_id : int
            MAV_CMD.
        params : sequence of float
            Up to 7 params; missing ones are the flavour's unused value (PX4 NaN, ArduPilot 0).

        Raises
        ------
        CommandRejected
            ACK with a result other than ACCEPTED / IN_PROGRESS.
        CommandTimeout
            No final ACK in time.
        """
        target = self._require_target()
        p = [float(x) for x in params] + [self.UNUSED_PARAM] * (7 - len(params))
        if len(p) != 7:
            raise ValueError("at most 7 params")
        per_try = timeout_s / (retries + 1)
        t0 = self.clock()
        r0 = time.monotonic()
        attempts = 0
        in_progress = False

        def is_ack(m: Any) -> bool:
            if m.get_type() != "COMMAND_ACK" or not self._is_autopilot(m) or m.command != cmd_id:
                return False
            ts = getattr(m, "target_system", 0)
            tc = getattr(m, "target_component", 0)
            return ts in (0, self.link.source_system) and tc in (0, self.link.source_component)

        while True:
            elapsed = max(self.clock() - t0, time.monotonic() - r0)
            if elapsed >= timeout_s:
                raise CommandTimeout(cmd_id, attempts, elapsed)
            if not in_progress:
                if attempts > retries:
                    raise CommandTimeout(cmd_id, attempts, elapsed)
                with self._tx:
                    self.link.mav.command_long_send(
                        target, self.target_component, cmd_id, min(attempts, 255), *p
                    )
                attempts += 1
                self._n["commands_sent"] += 1
                wait = min(per_try, timeout_s - elapsed)
            else:
                wait = timeout_s - elapsed
            ack = self._wait(is_ack, wait)
            if ack is None:
                if in_progress:
                    elapsed = max(self.clock() - t0, time.monotonic() - r0)
                    raise CommandTimeout(cmd_id, attempts, elapsed)
                continue
            if ack.result == mavlink.MAV_RESULT_ACCEPTED:
                return CommandResult(cmd_id, int(ack.result), attempts, self.clock() - t0)
            if ack.result == mavlink.MAV_RESULT_IN_PROGRESS:
                in_progress = True
                continue
            raise CommandRejected(cmd_id, int(ack.result))

    def request_message(self, msg_id: int, timeout_s: float = 1.0) -> CommandResult:
        """MAV_CMD_REQUEST_MESSAGE (512) for one message (e.g. 49 GPS_GLOBAL_ORIGIN, 242 HOME)."""
        return self.command(mavlink.MAV_CMD_REQUEST_MESSAGE, [msg_id], timeout_s=timeout_s)

    def request_streams(
        self, rates_hz: Mapping[str, float], *, timeout_s: float = 1.0
    ) -> dict[str, CommandResult | AutopilotError]:
        """Set message rates with MAV_CMD_SET_MESSAGE_INTERVAL (511).

        Parameters
        ----------
        rates_hz : mapping of message name -> rate [Hz]
            e.g. ``{"LOCAL_POSITION_NED": 30, "HEARTBEAT": 1}``; 0 or less turns a message off.

        Returns
        -------
        dict
            Per message: the CommandResult, or the CommandRejected/CommandTimeout it produced
            (a stack that ignores one rate request still flies; the caller decides).
        """
        out: dict[str, CommandResult | AutopilotError] = {}
        for name, hz in rates_hz.items():
            msg_id = getattr(mavlink, f"MAVLINK_MSG_ID_{name}", None)
            if msg_id is None:
                raise ValueError(f"unknown message {name!r}")
            interval_us = -1.0 if hz <= 0 else 1e6 / float(hz)
            try:
                out[name] = self.command(
                    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, [msg_id, interval_us], timeout_s=timeout_s
                )
            except (CommandRejected, CommandTimeout) as exc:
                log.warning("stream %s at %.1f Hz: %s", name, hz, exc)
                out[name] = exc
        return out

    def request_origin(self, timeout_s: float = 1.0) -> bool:
        """Ask for GPS_GLOBAL_ORIGIN and HOME_POSITION; True once a local origin is known."""
        for msg_id in (
            mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION,
        ):
            try:
                self.request_message(msg_id, timeout_s=timeout_s)
            except (CommandRejected, CommandTimeout) as exc:
                log.info("request message %d: %s", msg_id, exc)
        self._wait(lambda m: self.local_origin() is not None, timeout_s)
        return self.local_origin() is not None

    def arm(self, timeout_s: float = 2.0) -> CommandResult:
        """MAV_CMD_COMPONENT_ARM_DISARM (400) p1=1 (succeeds on ACK ACCEPTED, like MAVSDK)."""
        return self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1], timeout_s=timeout_s)

    def disarm(self, timeout_s: float = 2.0) -> CommandResult:
        """MAV_CMD_COMPONENT_ARM_DISARM (400) p1=0."""
        return self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [0], timeout_s=timeout_s)

    def _base_mode(self) -> float:
        return float(_CUSTOM | (_ARMED if self.armed() else 0))

    def _set_mode(self, main: float, sub: float, timeout_s: float) -> CommandResult:
        return self.command(
            mavlink.MAV_CMD_DO_SET_MODE, [self._base_mode(), main, sub], timeout_s=timeout_s
        )

    def set_offboard_mode(self, timeout_s: float = 2.0) -> CommandResult:
        """Enter the companion-control mode (PX4 OFFBOARD / ArduPilot GUIDED)."""
        raise NotImplementedError

    def hold(self, timeout_s: float = 2.0) -> CommandResult:
        """Leave companion control for the stack's own hold (PX4 AUTO.LOITER / Copter BRAKE)."""
        raise NotImplementedError

    def takeoff(self, alt_m: float, timeout_s: float = 3.0) -> CommandResult:
        """MAV_CMD_NAV_TAKEOFF (22) to ``alt_m`` above home."""
        raise NotImplementedError

    def home_amsl_m(self) -> float | None:
        """Home altitude AMSL [m] (HOME_POSITION, else the local origin's), if known."""
        if self._home is not None:
            return self._home.altitude * 1e-3
        origin = self.local_origin()
        return None if origin is None else origin.alt_m

    def takeoff_to_team_altitude(self, h_m: float, timeout_s: float = 3.0) -> CommandResult:
        """Take off to ``h_m`` above the *team frame's* origin (``-z`` in the team frame): the
        altitude the companion then holds and waits for, in one frame. Home may sit higher or
        lower than the team origin (uneven ground, a GPS altitude offset): the height above
        home is then h_m + team origin AMSL - home AMSL."""
        home = self.home_amsl_m()
        if home is None:
            return self.takeoff(h_m, timeout_s=timeout_s)
        rel = h_m + self.team_origin.alt_m - home
        if rel < 1.0:
            raise ValueError(
                f"take-off target {h_m:.1f} m in the team frame is {rel:.1f} m above home "
                f"(home {home:.1f} m AMSL, team origin {self.team_origin.alt_m:.1f} m)"
            )
        return self.takeoff(rel, timeout_s=timeout_s)

    # -- setpoints --------------------------------------------------------------------------
    def _send_target(self, time_boot_ms: int, mask: int, vel: np.ndarray, acc: np.ndarray) -> None:
        target = self._require_target()
        with self._tx:
            self.link.mav.set_position_target_local_ned_send(
                int(time_boot_ms) & 0xFFFFFFFF,
                target,
                self.target_component,
                FRAME_LOCAL_NED,
                mask,
                0.0,
                0.0,
                0.0,
                float(vel[0]),
                float(vel[1]),
                float(vel[2]),
                float(acc[0]),
                float(acc[1]),
                float(acc[2]),
                0.0,
                0.0,
            )
        now = self.clock()
        self._last_setpoint_at = now
        self._setpoints_in_window = [t for t in self._setpoints_in_window if now - t <= 1.0] + [now]
        self._n["setpoints_sent"] += 1

    def _z_now(self) -> tuple[float, float] | None:
        try:
            st = self.state()
        except StateUnavailable:
            self._n["z_hold_without_state"] += 1
            return None
        return float(st.pos_ned_m[2]), float(st.vel_ned_m_s[2])

    def send_accel_setpoint(
        self,
        accel_ned_m_s2: Sequence[float] | np.ndarray,
        time_boot_ms: int,
        *,
        z_hold_ned_m: float | None = None,
    ) -> None:
        """Acceleration-only SET_POSITION_TARGET_LOCAL_NED (mask 3135, frame LOCAL_NED 1).

        Parameters
        ----------
        accel_ned_m_s2 : array_like, shape (3,)
            NED acceleration [m/s^2] (the plan's u, paper (1)).
        time_boot_ms : int
            Companion time stamp [ms].
        z_hold_ned_m : float, optional
            Team-frame down position to hold: replaces afz by the :class:`ZHold` PD output from
            the latest state (afz = 0 if no state is known, counted).
        """
        acc = _finite3("accel_ned_m_s2", accel_ned_m_s2)
        if z_hold_ned_m is not None:
            z = self._z_now()
            if z is None:
                acc[2] = 0.0
            else:
                zi = self._z_integral(z_hold_ned_m - z[0])
                acc[2] = self.z_hold.accel(z[0], z[1], z_hold_ned_m, zi)
        self._send_target(time_boot_ms, MASK_ACCEL, np.zeros(3), acc)

    def _z_integral(self, err_m: float) -> float:
        """The altitude hold's integral term, advanced to now (restarts after a 1 s pause)."""
        now = self.clock()
        zh = self.z_hold
        if self._zi_at is None or not 0.0 <= now - self._zi_at <= 1.0:
            self._zi = 0.0
        else:
            self._zi += zh.ki_accel * err_m * (now - self._zi_at)
            self._zi = float(np.clip(self._zi, -zh.max_integral_m_s2, zh.max_integral_m_s2))
        self._zi_at = now
        return self._zi

    def send_velocity_accel_setpoint(
        self,
        vel_ned_m_s: Sequence[float] | np.ndarray,
        accel_ned_m_s2: Sequence[float] | np.ndarray,
        time_boot_ms: int,
        *,
        z_hold_ned_m: float | None = None,
    ) -> None:
        """Velocity target with acceleration feed-forward (mask 3079), DESIGN section 4.

        For stacks that apply accelerations open loop (PX4): the plan's next velocity with its
        acceleration as feed-forward. ``z_hold_ned_m`` replaces vz by the ZHold velocity and
        zeroes afz.
        """
        vel = _finite3("vel_ned_m_s", vel_ned_m_s)
        acc = _finite3("accel_ned_m_s2", accel_ned_m_s2)
        if z_hold_ned_m is not None:
            z = self._z_now()
            vel[2] = 0.0 if z is None else self.z_hold.velocity(z[0], z_hold_ned_m)
            acc[2] = 0.0
        self._send_target(time_boot_ms, MASK_VEL_ACCEL, vel, acc)

    def send_velocity_zero(self, time_boot_ms: int | None = None) -> None:
        """Brake: velocity target zero (mask 3527). Streaming afx = 0 does not brake."""
        tb = int(self.clock() * 1000) if time_boot_ms is None else time_boot_ms
        self._send_target(tb, MASK_VEL, np.zeros(3), np.zeros(3))

    def setpoint_rate_hz(self) -> float:
        """Setpoints sent in the last second (clock)."""
        now = self.clock()
        return float(sum(1 for t in self._setpoints_in_window if now - t <= 1.0))

    def setpoint_gap_s(self) -> float:
        """Since the last setpoint sent [s] (inf if none)."""
        return math.inf if self._last_setpoint_at is None else self.clock() - self._last_setpoint_at

    # -- state ------------------------------------------------------------------------------
    def local_origin(self) -> GeoOrigin | None:
        """Geodetic origin of the autopilot's LOCAL_NED frame, if known (not an error: a query)."""
        if self._origin is not None:
            return self._origin
        if self._home is not None:
            h = self._home
            home = GeoOrigin(h.latitude * 1e-7, h.longitude * 1e-7, h.altitude * 1e-3)
            lat, lon, alt = home.to_geodetic(np.array([-h.x, -h.y, -h.z]))
            return GeoOrigin(lat, lon, alt)
        return None

    def state(self) -> VehicleState:
        """Latest own state in the team frame.

        Raises
        ------
        StateUnavailable
            No valid LOCAL_POSITION_NED yet, or no GPS_GLOBAL_ORIGIN/HOME_POSITION.
        """
        m = self._lpn
        if m is None:
            raise StateUnavailable("no valid LOCAL_POSITION_NED received")
        origin = self.local_origin()
        if origin is None:
            raise StateUnavailable(
                "autopilot local origin unknown (GPS_GLOBAL_ORIGIN/HOME_POSITION)"
            )
        local = np.array([m.x, m.y, m.z], dtype=float)
        pos = self.team_origin.to_ned(*origin.to_geodetic(local))
        return VehicleState(
            pos_ned_m=pos,
            vel_ned_m_s=np.array([m.vx, m.vy, m.vz], dtype=float),
            local_pos_ned_m=local,
            time_boot_ms=int(m.time_boot_ms),
            received_at_s=self._lpn_at,
        )

    def state_age_s(self) -> float:
        """Since the last valid LOCAL_POSITION_NED was read [s, clock] (inf if none)."""
        return math.inf if self._lpn is None else self.clock() - self._lpn_at

    def heartbeat_age_s(self) -> float:
        """Since the last autopilot HEARTBEAT [s, clock] (inf if none)."""
        return math.inf if self._hb_at is None else self.clock() - self._hb_at

    @property
    def custom_mode(self) -> int | None:
        """custom_mode of the last autopilot HEARTBEAT."""
        return None if self._hb is None else int(self._hb.custom_mode)

    def armed(self) -> bool:
        """Armed bit of the last HEARTBEAT (False if none or too old)."""
        if self._hb is None or self.heartbeat_age_s() > self.heartbeat_timeout_s:
            return False
        return bool(self._hb.base_mode & _ARMED)

    def _mode_is_control(self, custom_mode: int) -> bool:
        raise NotImplementedError

    def in_control_mode(self) -> bool:
        """Live HEARTBEAT (not older than heartbeat_timeout_s) shows OFFBOARD / GUIDED."""
        if self._hb is None or self.heartbeat_age_s() > self.heartbeat_timeout_s:
            return False
        return bool(self._hb.base_mode & _CUSTOM) and self._mode_is_control(
            int(self._hb.custom_mode)
        )

    def counters(self) -> AutopilotCounters:
        """Counter snapshot."""
        return AutopilotCounters(**self._n)


class Px4Adapter(AutopilotAdapter):
    """PX4 in OFFBOARD (custom_mode main mode 6: 393216)."""

    FLAVOUR = "px4"
    CONTROL_MODE_NAME = "OFFBOARD"
    SETPOINT_TIMEOUT_S = 1.0  # COM_OF_LOSS_T default
    UNUSED_PARAM = math.nan
    OFFBOARD_CUSTOM_MODE = 6 << 16

    def _mode_is_control(self, custom_mode: int) -> bool:
        return (custom_mode >> 16) & 0xFF == 6

    def set_offboard_mode(self, timeout_s: float = 2.0) -> CommandResult:
        """DO_SET_MODE [1(+128), 6, 0]; setpoints must already flow at >= 2 Hz.

        Raises
        ------
        SetpointStreamNotFlowing
            Fewer than 2 setpoints in the last second, or none in the last 0.5 s.
        """
        if self.setpoint_rate_hz() < 2.0 or self.setpoint_gap_s() > 0.5:
            raise SetpointStreamNotFlowing(
                "PX4 needs the setpoint stream flowing (>= 2 Hz) before OFFBOARD"
            )
        return self._set_mode(6, 0, timeout_s)

    def hold(self, timeout_s: float = 2.0) -> CommandResult:
        """DO_SET_MODE [1(+128), 4, 3] = AUTO.LOITER (MAVSDK "Hold")."""
        return self._set_mode(4, 3, timeout_s)

    def takeoff(self, alt_m: float, timeout_s: float = 3.0) -> CommandResult:
        """NAV_TAKEOFF: PX4 reads param7 as AMSL; it is home AMSL + alt_m when home (or the
        local origin) is known, else NaN so that PX4 uses MIS_TAKEOFF_ALT."""
        origin = self.local_origin()
        if self._home is not None:
            amsl = self._home.altitude * 1e-3 + alt_m
        elif origin is not None:
            amsl = origin.alt_m + alt_m
        else:
            log.warning("PX4 takeoff without a known home: PX4 uses MIS_TAKEOFF_ALT")
            amsl = math.nan
        nan = math.nan
        return self.command(
            mavlink.MAV_CMD_NAV_TAKEOFF, [nan, nan, nan, nan, nan, nan, amsl], timeout_s=timeout_s
        )


class ArduPilotAdapter(AutopilotAdapter):
    """ArduCopter in GUIDED (custom_mode 4)."""

    FLAVOUR = "ardupilot"
    CONTROL_MODE_NAME = "GUIDED"
    SETPOINT_TIMEOUT_S = 3.0  # GUID_TIMEOUT default
    UNUSED_PARAM = 0.0
    GUIDED = 4
    LOITER = 5
    BRAKE = 17

    def _mode_is_control(self, custom_mode: int) -> bool:
        return custom_mode == self.GUIDED

    def set_offboard_mode(self, timeout_s: float = 2.0) -> CommandResult:
        """DO_SET_MODE [1(+128), 4, 0] = GUIDED."""
        return self._set_mode(self.GUIDED, 0, timeout_s)

    def hold(self, timeout_s: float = 2.0, *, mode: int = BRAKE) -> CommandResult:
        """DO_SET_MODE to BRAKE (17, default) or LOITER (5)."""
        return self._set_mode(mode, 0, timeout_s)

    def takeoff(self, alt_m: float, timeout_s: float = 3.0) -> CommandResult:
        """NAV_TAKEOFF param7 = alt_m relative to home (must follow ARM promptly)."""
        return self.command(
            mavlink.MAV_CMD_NAV_TAKEOFF, [0, 0, 0, 0, 0, 0, alt_m], timeout_s=timeout_s
        )

    def request_streams(
        self, rates_hz: Mapping[str, float], *, timeout_s: float = 1.0
    ) -> dict[str, CommandResult | AutopilotError]:
        """REQUEST_DATA_STREAM for the POSITION / EXTENDED_STATUS / EXTRA1 groups (older
        firmware), then SET_MESSAGE_INTERVAL per message."""
        target = self._require_target()
        groups = {
            "LOCAL_POSITION_NED": mavlink.MAV_DATA_STREAM_POSITION,
            "GLOBAL_POSITION_INT": mavlink.MAV_DATA_STREAM_POSITION,
            "SYS_STATUS": mavlink.MAV_DATA_STREAM_EXTENDED_STATUS,
            "ATTITUDE": mavlink.MAV_DATA_STREAM_EXTRA1,
        }
        best: dict[int, float] = {}
        for name, hz in rates_hz.items():
            if name in groups and hz > 0:
                best[groups[name]] = max(best.get(groups[name], 0.0), float(hz))
        for stream, hz in best.items():
            with self._tx:
                self.link.mav.request_data_stream_send(
                    target, self.target_component, stream, max(1, min(65535, round(hz))), 1
                )
        return super().request_streams(rates_hz, timeout_s=timeout_s)


def make_adapter(
    flavour: str, link: Link, team_origin: GeoOrigin, **kwargs: Any
) -> AutopilotAdapter:
    """``"px4"`` -> :class:`Px4Adapter`, ``"ardupilot"`` -> :class:`ArduPilotAdapter`."""
    classes: dict[str, type[AutopilotAdapter]] = {"px4": Px4Adapter, "ardupilot": ArduPilotAdapter}
    try:
        cls = classes[flavour.lower()]
    except KeyError as exc:
        raise ValueError(f"flavour must be px4 or ardupilot, got {flavour!r}") from exc
    return cls(link, team_origin, **kwargs)
