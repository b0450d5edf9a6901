"""The companion loop: clock, MAVLink bridge, scheme (DESIGN sections 4, 6, 7).

One companion per vehicle. Every control period, for a state time s_k = t0 + k Ts and starting
``lead_s`` before it, it predicts its own state to s_k from the autopilot's (LOCAL_NED converted
to the team frame through the autopilot's GPS_GLOBAL_ORIGIN/HOME and the config's team frame),
broadcasts it (UTM_GLOBAL_POSITION every period, HEARTBEAT at 1 Hz; sysid = vehicle id, compid
191), waits briefly for the peers' states at s_k, runs one step of the scheme
(:class:`companion.scheme.VehicleScheme`) and sends the setpoint at s_k (acceleration only, mask
3135, with its own altitude hold for planar plans): the team plans from one instant's states, as
the scheme assumes (:class:`RuntimeOptions`, ``lead_s``).

Time is injected (:class:`companion.clock.Clock`); the autopilot's boot clock is tracked by
:class:`companion.clock.BootClock` (rate and offset, TIMESYNC where the stack answers it). The
per-step computation lives in :class:`companion.step.StepCore`, shared with the re-run from a
tlog; the setpoint stream is kept alive by :class:`companion.keepalive.SetpointKeeper`, a
sender thread with its own deadline, whatever the solver or the reads are doing.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import select
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from companion.check import CheckReport, check_autopilot
from companion.clock import Clock, ManualClock, MonotonicClock, ScaledClock, quantize_time
from companion.config import Scenario
from companion.keepalive import (
    BRAKE,
    VELACCEL,
    VELOCITY,
    CommandPlan,
    KeeperParams,
    SetpointKeeper,
    keeper_gap_s,
)
from companion.runtime_options import (
    ExitCode,
    Phase,
    RuntimeOptions,
    setpoint_mode_for,
)
from companion.scheme import Mode, StepResult
from companion.sets import SetsDesign
from companion.step import (
    REASONS,
    STEP_FIELDS,
    STEP_NAME,
    StepCore,
    StepRecord,
    decode_step_record,
    team_origin_of,
)
from mavlink_bridge.autopilot import AutopilotError, StateUnavailable, make_adapter
from mavlink_bridge.connection import Link, mavlink, open_connection
from mavlink_bridge.peers import encode_companion_heartbeat, encode_utm_global_position
from mavlink_bridge.tlog import TlogWriter

__all__ = [
    "Clock",
    "MonotonicClock",
    "ScaledClock",
    "ManualClock",
    "ExitCode",
    "Phase",
    "RuntimeOptions",
    "StepCore",
    "StepRecord",
    "CompanionRuntime",
    "CheckReport",
    "check_autopilot",
    "decode_step_record",
    "quantize_time",
    "STEP_NAME",
    "STEP_FIELDS",
    "REASONS",
    "team_origin_of",
    "open_runtime",
]

log = logging.getLogger(__name__)
_HEAVY_MODULES = ("cvxpy", "matplotlib", "tqdm", "hypothesis", "pytest")


def _vm_rss_kb() -> int | None:
    try:
        with open(f"/proc/{os.getpid()}/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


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


# ---------------------------------------------------------------------------------------------
# the live loop
# ---------------------------------------------------------------------------------------------
@dataclass
class _Stats:
    late_ms: list[float] = field(default_factory=list)
    first_heartbeat_wall: float | None = None
    first_setpoint_wall: float | None = None
    steps: int = 0
    late_commands: int = 0  # commands sent after their state time (the solve ran late)
    exit_reason: str = ""


class CompanionRuntime:
    """One companion: start-up, staging, the control loop, faults, shutdown.

    Parameters
    ----------
    scenario : Scenario
    options : RuntimeOptions
    ap_link, team_link : Link
        Links to the autopilot and to the team (both with ``source_system`` = vehicle id,
        compid 191).
    clock : Clock
    tlog : TlogWriter, optional
        Records both links (set on them here) and the step records.
    design : SetsDesign, optional
    """

    def __init__(
        self,
        scenario: Scenario,
        options: RuntimeOptions,
        ap_link: Link,
        team_link: Link,
        clock: Clock,
        tlog: TlogWriter | None = None,
        design: SetsDesign | None = None,
    ) -> None:
        self.s = scenario
        self.o = options
        self.clock = clock
        self.ap_link = ap_link
        self.team_link = team_link
        self.tlog = _LockedTlog(tlog) if tlog is not None else None
        if self.tlog is not None:
            ap_link.set_tlog(self.tlog)
            team_link.set_tlog(self.tlog)
        self.setpoint_mode = setpoint_mode_for(options.setpoint_mode, options.flavour)
        self.origin = team_origin_of(scenario)
        self._rx_t: float | None = None
        self.ap = make_adapter(options.flavour, ap_link, self.origin, clock=self._adapter_now)
        self.core = StepCore(
            scenario, options.vehicle_index, self.ap, design, options.max_state_age_s
        )
        self.id = self.core.id
        self.n = self.core.n
        self.period_s = scenario.model.period_s
        ts = self.period_s
        self.peer_wait_s = (
            min(0.03, ts / 5) if options.peer_wait_s is None else float(options.peer_wait_s)
        )
        # the scenario's solver limit is wall time (launch scales it by 1 / speedup)
        limit_clock = scenario.rhc.time_limit_s * getattr(clock, "speedup", 1.0)
        self.lead_s = (
            min(0.9 * ts, self.peer_wait_s + limit_clock + 0.03)
            if options.lead_s is None
            else float(options.lead_s)
        )
        if not 0.0 <= self.peer_wait_s < self.lead_s < ts:
            raise ValueError(
                f"need 0 <= peer_wait_s < lead_s < period: {self.peer_wait_s}, {self.lead_s}, {ts}"
            )
        self.phase = Phase.CONNECTING
        self.stop_requested: str | None = None
        self.t0: float | None = None
        self.stats = _Stats()
        self._last_hb_sent = -math.inf
        self._last_result: StepResult | None = None
        self._fds = [f for f in (self._fd(ap_link), self._fd(team_link)) if f is not None]
        self._control_confirmed = False
        self.ready = False
        kp = options.keeper or KeeperParams(
            max_gap_s=keeper_gap_s(ts, self.ap.SETPOINT_TIMEOUT_S), row_grace_s=min(0.02, ts / 10)
        )
        self.keeper = SetpointKeeper(
            self._send_plan_row, clock.now, clock.wall_s, kp, allowed=self._may_command
        )
        self._last_timesync = -math.inf
        self._settled_since: float | None = None
        self.priority: dict = {}

    # -- helpers ----------------------------------------------------------------------------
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

    def _set_phase(self, p: Phase, why: str = "") -> None:
        if p is not self.phase:
            log.info("vehicle %d: %s -> %s %s", self.id, self.phase.value, p.value, why)
            self.phase = p
            self._note(f"{p.value} {why}".strip())
            self.write_status()

    def _note(self, text: str) -> None:
        """A STATUSTEXT in the tlog only (what the companion decided and why)."""
        if self.tlog is None:
            return
        enc = self.core._enc  # noqa: SLF001
        m = enc.statustext_encode(mavlink.MAV_SEVERITY_NOTICE, text.encode()[:50])
        m.pack(enc)
        self.tlog.write_msg(m)

    def request_stop(self, why: str) -> None:
        """Ask the loop to stop (signal handlers call this; safe at any time)."""
        if self.stop_requested is None:
            self.stop_requested = why

    def install_signal_handlers(self) -> None:
        def handler(signum: int, _frame: Any) -> None:
            self.request_stop(signal.Signals(signum).name)

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)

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

    def status(self) -> dict:
        lat = np.array(self.stats.late_ms) if self.stats.late_ms else np.zeros(0)
        c = self.ap.counters()
        fs = None
        if self.stats.first_setpoint_wall is not None and self.stats.first_heartbeat_wall:
            fs = self.stats.first_setpoint_wall - self.stats.first_heartbeat_wall
        return {
            "vehicle": self.id,
            "pid": os.getpid(),
            "phase": self.phase.value,
            "ready": self.ready,
            "exit_reason": self.stats.exit_reason,
            "t0_s": self.t0,
            "steps": self.stats.steps,
            "late_commands": self.stats.late_commands,
            "lead_s": self.lead_s,
            "late_ms": {
                "p50": float(np.percentile(lat, 50)) if lat.size else None,
                "p99": float(np.percentile(lat, 99)) if lat.size else None,
                "max": float(lat.max()) if lat.size else None,
            },
            "first_setpoint_after_heartbeat_s": fs,
            "bad_state_steps": self.core.bad_state_steps,
            "setpoint_mode": self.setpoint_mode,
            "keepalive": {
                "sends": self.keeper.sends,
                "brakes": self.keeper.brakes,
                "errors": self.keeper.errors,
                "realtime": self.keeper.realtime,
                "max_gap_s": self.keeper.p.max_gap_s,
            },
            "priority": self.priority,
            "boot_clock": {
                "rate": self.core.boot_clock.rate,
                "timesync": self.core.boot_clock.using_timesync,
                "resets": self.core.boot_clock.resets,
            },
            "velocity_projections": self.core.velocity_projections,
            "heavy_modules": sorted(m for m in _HEAVY_MODULES if m in sys.modules),
            "vm_rss_kb": _vm_rss_kb(),
            "autopilot": c.__dict__,
            "team_link": self.team_link.counters().__dict__,
            "autopilot_link": self.ap_link.counters().__dict__,
            "peers": self.core.peers.counters().counts,
            "stale_transitions": self.core.peers.counters().stale_transitions,
            "scheme": {r.value: n for r, n in self.core.scheme.counters.items()},
        }

    def write_status(self) -> None:
        if not self.o.status_path:
            return
        tmp = self.o.status_path + ".tmp"
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(self.status(), fh)
        os.replace(tmp, self.o.status_path)

    # -- start-up ---------------------------------------------------------------------------
    def _wait_for(self, pred: Callable[[], bool], timeout_s: float, what: str) -> None:
        end = self.clock.now() + timeout_s
        r_end = time.monotonic() + max(timeout_s / getattr(self.clock, "speedup", 1.0), 1) + 5
        while not pred():
            if self.stop_requested:
                raise _Stop(self.stop_requested)
            if self.clock.now() >= end or time.monotonic() >= r_end:
                raise _StartupFailed(f"timed out waiting for {what}")
            self.pump_until(self.clock.now() + 0.05)

    def startup(self) -> None:
        """Heartbeat, streams, origin, valid state, arm + take-off (unless airborne)."""
        ap, o = self.ap, self.o
        self._wait_for(
            lambda: ap._hb is not None,
            o.startup_timeout_s,  # noqa: SLF001
            "the autopilot HEARTBEAT",
        )
        ap.wait_heartbeat(1.0)
        ap.request_streams(dict(o.stream_rates_hz, LOCAL_POSITION_NED=o.state_lpn_hz))
        if not ap.request_origin(timeout_s=2.0):
            self._wait_for(
                lambda: ap.local_origin() is not None,
                o.startup_timeout_s,
                "GPS_GLOBAL_ORIGIN / HOME_POSITION",
            )
        self._wait_for(
            lambda: (
                self.core.own_state() is not None and self.core.own_state()[2] < o.max_state_age_s
            ),
            o.startup_timeout_s,
            "a valid LOCAL_POSITION_NED",
        )
        pos, _, _ = self.core.own_state()
        alt_m = -self.core.z_hold_ned_m
        airborne = ap.armed() and -pos[2] > 0.5 * alt_m
        if not airborne:
            self._set_phase(Phase.TAKEOFF)
            if o.flavour == "ardupilot":
                ap.set_offboard_mode()  # GUIDED before arming: NAV_TAKEOFF needs it
                self._wait_for(ap.in_control_mode, 5.0, "GUIDED in the HEARTBEAT")
            self._command_retry(ap.arm, "arm")
            # the take-off target and the wait band in one frame: the team frame's altitude
            self._command_retry(lambda: ap.takeoff_to_team_altitude(alt_m), "take-off")
            self._wait_for(self._takeoff_done, o.startup_timeout_s, f"take-off to {alt_m:.1f} m")

    def _takeoff_done(self) -> bool:
        """Within 0.5 m of the hold altitude (team frame), or the stack's take-off is over (no
        climb for 2 s) within 3 m of it: a stack's own altitude hold may sit off by its own
        error (0.2-0.9 m on PX4 SIH); the staging setpoints' altitude hold, in the team frame,
        takes out the rest before the vehicle counts as ready."""
        st = self.core.own_state()
        if st is None:
            return False
        err = abs(float(st[0][2]) - self.core.z_hold_ned_m)
        if err < 0.5:
            return True
        now = self.clock.now()
        if err < 3.0 and abs(float(st[1][2])) < 0.2:
            if self._settled_since is None:
                self._settled_since = now
            return now - self._settled_since >= 2.0
        self._settled_since = None
        return False

    def _command_retry(self, fn: Callable[[], Any], what: str, tries: int = 5) -> None:
        for i in range(tries):
            try:
                fn()
                return
            except AutopilotError as e:
                log.warning("vehicle %d: %s failed (%s), try %d/%d", self.id, what, e, i + 1, tries)
                if self.stop_requested:
                    raise _Stop(self.stop_requested) from e
                self.pump_until(self.clock.now() + 1.0)
        raise _StartupFailed(f"{what} failed {tries} times")

    # -- staging ----------------------------------------------------------------------------
    def _staging_ref(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        v = self.core.vehicle
        n = self.n
        p0, v0 = np.asarray(v.position_m[:n], float), np.asarray(v.velocity_m_s[:n], float)
        if self.t0 is None or now < self.t0 - self.o.run_up_s:
            return p0 - v0 * self.o.run_up_s, np.zeros(n)
        return p0 + v0 * (now - self.t0), v0

    def _read_start_file(self) -> None:
        if self.t0 is not None or not self.o.start_file:
            return
        try:
            with open(self.o.start_file, encoding="utf-8") as fh:
                self.t0 = float(json.load(fh)["t0_s"])
            log.info("vehicle %d: t0 = %.3f", self.id, self.t0)
            self.write_status()
        except (OSError, ValueError, KeyError):
            pass

    def _staging_setpoint(self, now: float) -> bool:
        """One staging setpoint; True when at the hold point and slow (ready)."""
        st = self.core.own_state()
        n = self.n
        ref, vref = self._staging_ref(now)
        if st is None:
            self._send_brake()
            return False
        pos, vel, _ = st
        err = ref - pos[:n]
        cmd = vref + self.o.staging_kp * err
        sp = float(np.linalg.norm(cmd))
        if sp > self.o.staging_v_max_m_s:
            cmd *= self.o.staging_v_max_m_s / sp
        v3 = np.zeros(3)
        v3[:n] = cmd
        self._send_velocity(v3)
        alt_ok = n == 3 or abs(float(pos[2]) - self.core.z_hold_ned_m) < self.o.ready_tolerance_m
        return bool(
            np.max(np.abs(err)) < self.o.ready_tolerance_m
            and np.linalg.norm(vel[:n] - vref) < 0.2
            and alt_ok
        )

    # -- the loop ---------------------------------------------------------------------------
    def run(self) -> ExitCode:
        """Fly; returns the exit code (the tlog is flushed on every path)."""
        self.write_status()
        self.keeper.start()
        try:
            return self._run()
        except _Stop as e:
            self.stats.exit_reason = f"stopped by {e}"
            self._stop_vehicle()
            return ExitCode.OK
        except _StartupFailed as e:
            log.error("vehicle %d: start-up failed: %s", self.id, e)
            self.stats.exit_reason = f"start-up failed: {e}"
            return ExitCode.STARTUP_FAILED
        finally:
            self.keeper.stop()
            self._set_phase(Phase.DONE, self.stats.exit_reason)
            self.write_status()
            if self.tlog is not None:
                self.tlog.flush()

    def _run(self) -> ExitCode:
        o, ap = self.o, self.ap
        self.startup()
        # the warm-up solve (building the HiGHS model can take a period or more) before any
        # setpoint streams and before the mode switch: nothing waits on it here
        t_w = quantize_time(self.clock.now())
        self._note(f"warmup {round(t_w * 1e6)}")
        self.core.warm_up(t_w)
        self._set_phase(Phase.STAGING)
        ts = self.period_s
        lead, wait = self.lead_s, self.peer_wait_s
        next_t = self.clock.now()
        mode_cmd_at: float | None = None
        ready_since: float | None = None
        ready_printed = False
        k_last = -1
        lost_since: float | None = None
        while True:
            self.pump_until(next_t)
            if self.stop_requested:
                raise _Stop(self.stop_requested)
            now = self.clock.now()
            hb_age = ap.heartbeat_age_s()
            # -- autopilot link lost / back ------------------------------------------------
            if hb_age > o.heartbeat_lost_s:
                if self.phase is not Phase.LINK_LOST:
                    self._resume_phase = self.phase
                    lost_since = now
                    self._set_phase(Phase.LINK_LOST, f"no autopilot heartbeat for {hb_age:.1f} s")
                self._send_brake()  # harmless if nobody listens
                next_t = now + ts
                continue
            if self.phase is Phase.LINK_LOST:
                if not ap.in_control_mode():
                    self.stats.exit_reason = (
                        f"autopilot back after link loss but not in "
                        f"{ap.CONTROL_MODE_NAME} (custom_mode "
                        f"{ap.custom_mode}): not commanding"
                    )
                    self.keeper.disable()
                    log.error("vehicle %d: %s", self.id, self.stats.exit_reason)
                    return ExitCode.AUTOPILOT_LOST
                st = self.core.own_state()
                if (
                    st is None
                    or st[2] > 2 * ts
                    or (lost_since is not None and now - st[2] < lost_since)
                ):
                    if ap.local_origin() is None:
                        ap.request_origin(timeout_s=1.0)
                    self._send_brake()
                    next_t = now + ts
                    continue
                self.core.reset_plan()
                self._set_phase(self._resume_phase, "autopilot back, fresh state, plan reset")
            # -- control mode ---------------------------------------------------------------
            in_ctrl = ap.in_control_mode()
            if in_ctrl and not self._control_confirmed:
                self._control_confirmed = True
                self._note(f"in {ap.CONTROL_MODE_NAME}")
            if self._control_confirmed and not in_ctrl:
                self.stats.exit_reason = (
                    f"autopilot left {ap.CONTROL_MODE_NAME} (custom_mode {ap.custom_mode}, "
                    f"armed {ap.armed()}): companion stops commanding"
                )
                self.keeper.disable()
                log.error("vehicle %d: %s", self.id, self.stats.exit_reason)
                self._note(f"left {ap.CONTROL_MODE_NAME}: stop")
                return ExitCode.LEFT_CONTROL_MODE
            # -- staging --------------------------------------------------------------------
            if self.phase is Phase.STAGING:
                self._read_start_file()
                ready = self._staging_setpoint(now)
                self._broadcast(now)
                if not self._control_confirmed:
                    if ap.counters().setpoints_sent >= 3 and (
                        mode_cmd_at is None or now - mode_cmd_at > 3.0
                    ):
                        try:
                            ap.set_offboard_mode()
                        except AutopilotError as e:
                            log.warning("vehicle %d: mode switch: %s", self.id, e)
                        mode_cmd_at = now
                elif ready:
                    ready_since = ready_since if ready_since is not None else now
                    if not ready_printed:
                        ready_printed = True
                        self.write_status_ready()
                        if not o.start_file and self.t0 is None:
                            self.t0 = now + o.settle_s + o.run_up_s
                if self.t0 is not None and now >= self.t0 - lead - 1e-6:
                    self._set_phase(Phase.FLYING)
                    next_t = self.t0 - lead
                    continue
                next_t = now + ts if self.t0 is None else min(now + ts, self.t0 - lead)
                continue
            # -- flying ---------------------------------------------------------------------
            # step k: its state time (and command) at s_k = t0 + k Ts; it starts `lead` before:
            # own state predicted to s_k and broadcast, the peers' states at s_k awaited, then
            # the solve, and the command is sent at s_k (see RuntimeOptions.lead_s)
            base = self.t0 - lead
            k = int(round((next_t - base) / ts))
            if k <= k_last:
                k = k_last + 1
            sched = base + k * ts
            if now < sched - 1e-6:
                next_t = sched
                continue
            if o.duration_s is not None and k * ts >= o.duration_s - 1e-9:
                self.stats.exit_reason = f"flew {o.duration_s:g} s"
                self._stop_vehicle()
                return ExitCode.OK
            late = now - sched
            if late > ts:  # overran one or more periods: skip to the current one
                k = int(math.floor((now - base) / ts + 1e-9))
                sched = base + k * ts
                late = now - sched
            # a step that starts too late to be ready by its state time is computed for the
            # moment its command can act (a plan from a state that is already history is wrong)
            t_state = max(self.t0 + k * ts, now + 0.5 * lead)
            t_us = int(round(quantize_time(t_state) * 1e6))
            t_ref = t_us * 1e-6
            x_a, _ = self.core.predict_own(t_ref)
            # robust mode: the peers predict this vehicle from the nominal state it plans from
            self._broadcast(t_ref, self.core.scheme.broadcast_state(x_a))
            if late < wait:
                self.pump_until(sched + wait, until=lambda t=t_ref: self._peers_at(t))
            res, x, age = self.core.step(k, t_ref)
            self._last_result = res
            accel = self.core.accel_ned(res)
            if self.clock.now() < t_ref:
                self.clock.sleep_until(t_ref)  # no reads: the re-run must see what the step saw
            else:
                self.stats.late_commands += 1
            if ap.heartbeat_age_s() > o.heartbeat_lost_s:
                # the autopilot fell silent while the step ran: no plan into a lost link
                self.core.discard_command()
                next_t = self.clock.now()
                continue
            late_ms = 1e3 * self.clock.wall_s(late)
            plan = self.core.plan_in_force
            with self.keeper.lock:  # the setpoint and its step record, nothing between them
                if not self._may_command():
                    # a heartbeat read during the step's peer wait shows another mode (pilot,
                    # failsafe): not one more setpoint; the loop's top stops commanding
                    self.core.discard_command()
                    next_t = self.clock.now()
                    continue
                if plan is None or not np.all(np.isfinite(accel)):
                    self._send_brake()
                elif self.setpoint_mode == "velaccel":
                    self.keeper.send_plan(dataclasses.replace(plan, kind=VELACCEL))
                else:
                    self.keeper.send_plan(plan)
                if self.tlog is not None:
                    self.tlog.write_msg(self.core.record(k, t_us, res, x, age, late_ms))
            self.stats.late_ms.append(late_ms)
            self.stats.steps += 1
            k_last = k
            next_t = base + (k + 1) * ts

    def _peers_at(self, t_s: float) -> bool:
        """Every peer that is not stale has sent its state for ``t_s`` (this step's)."""
        views = self.core.peers.snapshot(t_s)
        return all(v.stale or v.state.time_s >= t_s - 1e-6 for v in views)

    def _zh(self) -> float | None:
        return self.core.z_hold_ned_m if self.n == 2 else None

    def write_status_ready(self) -> None:
        self.ready = True
        self._note("ready")
        self.write_status()
        print(f"companion {self.id}: ready", flush=True)

    def _stop_vehicle(self) -> None:
        """Brake (velocity zero; ArduPilot would keep the last accel 3 s), then the stack's
        hold mode. Only while we are the one in control."""
        was = self.phase
        self._set_phase(Phase.STOPPING, self.stats.exit_reason)
        if was is Phase.LINK_LOST or not self._control_confirmed:
            self.keeper.disable()
            return
        end = self.clock.now() + self.o.stop_s
        r_end = time.monotonic() + 3.0
        while self.clock.now() < end and time.monotonic() < r_end:
            try:
                self._send_brake()
            except (OSError, ValueError, AutopilotError):
                break
            self.pump_until(self.clock.now() + min(self.period_s, 0.1), max_wall_s=0.2)
        self.keeper.disable()  # the stack's hold mode from here: no more setpoints
        try:
            if self.ap.in_control_mode():
                self.ap.hold(timeout_s=1.0)
        except AutopilotError as e:
            log.warning("vehicle %d: hold mode: %s", self.id, e)


class _Stop(Exception):
    pass


class _StartupFailed(Exception):
    pass


def open_runtime(
    scenario: Scenario,
    options: RuntimeOptions,
    *,
    autopilot_url: str,
    peers_url: str,
    clock: Clock,
    tlog_path: str | None,
    key: bytes | None = None,
    design: SetsDesign | None = None,
) -> CompanionRuntime:
    """Open both links (signing on the team link when ``key`` is given) and the tlog."""
    from mavlink_bridge.signing import SigningConfig

    vid = scenario.vehicles[options.vehicle_index].id
    stamp: list[Callable[[], float]] = [clock.now]
    tlog = TlogWriter(tlog_path, wall_clock=lambda: stamp[0]()) if tlog_path else None
    ap_link = open_connection(autopilot_url, source_system=vid)
    team_link = open_connection(
        peers_url, source_system=vid, signing=SigningConfig(key) if key is not None else None
    )
    rt = CompanionRuntime(scenario, options, ap_link, team_link, clock, tlog, design)
    stamp[0] = rt.tlog_now
    return rt
