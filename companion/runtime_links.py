"""The companion loop's MAVLink I/O (:class:`RuntimeLinks`, a base of
:class:`companion.runtime.CompanionRuntime`): reading both links into the step core, TIMESYNC
requests, the setpoints sent through the keep-alive, the team broadcast, and the tlog notes.

Reads are bounded in real time (``drain_budget_s``) and every message's receive time is frozen
on the 4 us grid, for its tlog stamp and for what the adapter and the peer table store, so that
a re-run from the tlog sees the very same times. Setpoints go out only through
:class:`companion.keepalive.SetpointKeeper`, which calls :meth:`RuntimeLinks._send_plan_row`
under its lock.
"""

from __future__ import annotations

import logging
import select
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from companion.clock import quantize_time
from companion.keepalive import BRAKE, VELACCEL, VELOCITY, CommandPlan
from companion.scheme import Mode
from mavlink_bridge.autopilot import StateUnavailable
from mavlink_bridge.connection import Link, mavlink
from mavlink_bridge.peers import encode_companion_heartbeat, encode_utm_global_position
from mavlink_bridge.tlog import TlogWriter

__all__ = ["RuntimeLinks"]

log = logging.getLogger("companion.runtime")  # one logger for the whole companion loop


class _LockedTlog:
    """The tlog shared by the loop and the keep-alive thread: one record at a time."""

    def __init__(self, writer: TlogWriter) -> None:
        self.writer = writer
        self._lock = threading.Lock()

    def write_frame(self, frame: bytes) -> None:
        with self._lock:
            self.writer.write_frame(frame)

    def write_msg(self, msg: Any) -> None:
        with self._lock:
            self.writer.write_msg(msg)

    def flush(self) -> None:
        with self._lock:
            self.writer.flush()

    def close(self) -> None:
        with self._lock:
            self.writer.close()


class RuntimeLinks:
    """Link reads, setpoints, broadcast and tlog notes of :class:`CompanionRuntime`.

    Uses the runtime's ``clock``, ``o`` (options), ``ap`` (the autopilot adapter), ``ap_link``,
    ``team_link``, ``tlog``, ``core`` (the step core), ``keeper``, ``stats``, ``id``, ``n``,
    ``period_s``, ``origin`` and the loop state it sets up in ``__init__``.
    """

    # -- receive times, descriptors ---------------------------------------------------------
    def _adapter_now(self) -> float:
        return self.clock.now() if self._rx_t is None else self._rx_t

    def tlog_now(self) -> float:
        """Stamp for tlog records (a hair above the frozen receive time: int() in the writer)."""
        return self.clock.now() if self._rx_t is None else self._rx_t + 1e-7

    @staticmethod
    def _fd(link: Link) -> int | None:
        fd = getattr(link.conn, "fd", None)
        if fd is None and hasattr(link.conn, "port") and hasattr(link.conn.port, "fileno"):
            fd = link.conn.port.fileno()
        return fd if isinstance(fd, int) and fd >= 0 else None

    # -- tlog notes -------------------------------------------------------------------------
    def _note(self, text: str) -> None:
        """A STATUSTEXT in the tlog only (what the companion decided and why)."""
        if self.tlog is None:
            return
        enc = self.core._enc  # noqa: SLF001
        m = enc.statustext_encode(mavlink.MAV_SEVERITY_NOTICE, text.encode()[:50])
        m.pack(enc)
        self.tlog.write_msg(m)

    # -- reads ------------------------------------------------------------------------------
    def pump_until(
        self,
        deadline: float,
        max_wall_s: float = 1.0,
        until: Callable[[], bool] | None = None,
    ) -> None:
        """Read both links (feeding the core) until the clock reaches ``deadline`` (or, with
        ``until``, as soon as it holds after a read)."""
        r_end = time.monotonic() + max_wall_s
        while True:
            self._drain()
            if until is not None and until():
                return
            rem = deadline - self.clock.now()
            if rem <= 0 or self.stop_requested or time.monotonic() >= r_end:
                return
            wait = min(self.clock.wall_s(rem), 0.05)
            if self._fds:
                try:
                    select.select(self._fds, [], [], wait)
                except (OSError, ValueError):
                    self.clock.sleep_until(min(deadline, self.clock.now() + rem))
            else:
                self.clock.sleep_until(deadline)

    def _drain(self) -> None:
        """Read what both links have, one message of each in turn, for at most
        ``drain_budget_s`` of real time (a flood cannot hold the loop).

        The receive time of each message is frozen (4 us grid) for both its tlog stamp and
        what the adapter / peer table store, so that a re-run sees the very same times. Each
        read and its intake happen under the keep-alive's lock: the keeper never sends on a
        message that is recorded but not yet taken in (a heartbeat showing another mode)."""
        r_end = time.monotonic() + self.o.drain_budget_s
        links = [self.ap_link, self.team_link]
        while links:
            for link in list(links):
                with self.keeper.lock:
                    try:
                        self._rx_t = quantize_time(self.clock.now())
                        m = link.recv(None, 0.0)
                        if m is not None:
                            self.core.feed(m, self._rx_t)
                    finally:
                        self._rx_t = None
                if m is None:
                    links.remove(link)
            if time.monotonic() >= r_end:
                break
        if self.stats.first_heartbeat_wall is None and self.ap._hb is not None:  # noqa: SLF001
            self.stats.first_heartbeat_wall = time.monotonic()
        self._timesync()

    def _timesync(self) -> None:
        """A TIMESYNC request (tc1 = 0, ts1 = team time [ns]) every 1 / timesync_hz."""
        hz = self.o.timesync_hz
        now = self.clock.now()
        if hz <= 0 or self.ap.target_system is None or now - self._last_timesync < 1.0 / hz:
            return
        self._last_timesync = now
        try:
            with self.ap_link.lock:
                self.ap_link.mav.timesync_send(0, int(now * 1e9))
        except (OSError, ValueError) as e:
            log.debug("vehicle %d: TIMESYNC: %s", self.id, e)

    # -- setpoints --------------------------------------------------------------------------
    def _may_command(self) -> bool:
        """The keep-alive may send: not once the autopilot has shown it left control mode."""
        return not self._control_confirmed or self.ap.in_control_mode()

    def _send_plan_row(self, plan: CommandPlan, row: int) -> None:
        """One setpoint of ``plan`` (called by the keeper, under its lock)."""
        tb = self._time_boot_ms()
        n = self.n
        if plan.kind == BRAKE or row >= plan.rows:
            self.ap.send_velocity_zero(tb)
        else:
            a3, v3 = np.zeros(3), np.zeros(3)
            a3[:n] = plan.sent_accel(row)
            v3[:n] = plan.vel[row]
            if plan.kind == VELOCITY:
                self.ap.send_velocity_accel_setpoint(
                    v3, np.zeros(3), tb, z_hold_ned_m=self.core.z_hold_ned_m
                )
            elif plan.kind == VELACCEL and np.all(np.isfinite(v3)):
                self.ap.send_velocity_accel_setpoint(v3, a3, tb, z_hold_ned_m=self._zh())
            else:
                self.ap.send_accel_setpoint(a3, tb, z_hold_ned_m=self._zh())
        self._mark_setpoint()

    def _send_brake(self) -> None:
        self.keeper.send_plan(CommandPlan.brake(self.clock.now(), self.period_s, self.n))

    def _time_boot_ms(self) -> int:
        return int(self.clock.now() * 1000) & 0xFFFFFFFF

    def _mark_setpoint(self) -> None:
        if self.stats.first_setpoint_wall is None:
            self.stats.first_setpoint_wall = time.monotonic()

    def _send_velocity(self, vel_ned: np.ndarray) -> None:
        """A staging velocity target, in force for two periods (then a brake)."""
        n = self.n
        # a hold-point P controller: good for a second period too if the next one is late
        v = np.repeat(np.asarray(vel_ned, dtype=float)[:n].reshape(1, n), 2, axis=0)
        plan = CommandPlan(self.clock.now(), self.period_s, VELOCITY, np.zeros((2, n)), v)
        self.keeper.send_plan(plan)

    def _zh(self) -> float | None:
        return self.core.z_hold_ned_m if self.n == 2 else None

    # -- team broadcast ---------------------------------------------------------------------
    def _broadcast(self, now: float, x: np.ndarray | None = None) -> None:
        """UTM_GLOBAL_POSITION (+ HEARTBEAT at 1 Hz). With ``x`` (2 n,) the state at ``now``
        (a step's); else the latest autopilot state stamped with its receive time."""
        try:
            st = self.ap.state()
        except StateUnavailable:
            return
        pos, vel = st.pos_ned_m.copy(), st.vel_ned_m_s.copy()
        if x is None:
            now = st.received_at_s
        elif np.all(np.isfinite(x)):
            pos[: self.n], vel[: self.n] = x[: self.n], x[self.n :]
        else:
            return
        r = self._last_result
        emergency = r is not None and r.mode is Mode.EMERGENCY
        nxt = pos.copy()
        if r is not None:
            src = r.r_e_pos_m if emergency and r.r_e_pos_m is not None else r.next_pos_m
            if np.all(np.isfinite(src)):
                nxt[: self.n] = src
        try:
            self.team_link.send(
                encode_utm_global_position(
                    self.team_link.mav,
                    time_utc_us=int(now * 1e6),
                    sysid=self.id,
                    origin=self.origin,
                    pos_ned_m=pos,
                    vel_ned_m_s=vel,
                    emergency=emergency,
                    next_pos_ned_m=nxt,
                    period_s=self.period_s,
                )
            )
            if now - self._last_hb_sent >= 1.0:
                self.team_link.send(
                    encode_companion_heartbeat(self.team_link.mav, emergency=emergency)
                )
                self._last_hb_sent = now
        except (OSError, ValueError) as e:
            log.warning("vehicle %d: team broadcast failed: %s", self.id, e)
