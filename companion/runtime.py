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

Layout: this module holds the loop itself (:class:`CompanionRuntime`: set-up, the phases, the
step schedule, link loss and mode changes, shutdown) and :func:`open_runtime`. Its bases hold
the rest: the MAVLink I/O (reads, setpoints, broadcast, tlog notes) in
:mod:`companion.runtime_links`, start-up and staging in :mod:`companion.runtime_startup`, the
status file in :mod:`companion.runtime_status`; the options in :mod:`companion.runtime_options`.
The names listed in ``__all__`` (and ``make_adapter``, ``open_connection``) stay importable here.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import signal
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from companion.check import CheckReport, check_autopilot
from companion.clock import Clock, ManualClock, MonotonicClock, ScaledClock, quantize_time
from companion.config import Scenario
from companion.keepalive import VELACCEL, KeeperParams, SetpointKeeper, keeper_gap_s
from companion.runtime_links import RuntimeLinks, _LockedTlog
from companion.runtime_options import (
    ExitCode,
    Phase,
    RuntimeOptions,
    setpoint_mode_for,
)
from companion.runtime_startup import RuntimeStartup, _StartupFailed, _Stop
from companion.runtime_status import RuntimeStatus, _Stats
from companion.scheme import StepResult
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
from mavlink_bridge.autopilot import AutopilotError, make_adapter
from mavlink_bridge.connection import Link, open_connection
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


class CompanionRuntime(RuntimeLinks, RuntimeStartup, RuntimeStatus):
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
    def _set_phase(self, p: Phase, why: str = "") -> None:
        if p is not self.phase:
            log.info("vehicle %d: %s -> %s %s", self.id, self.phase.value, p.value, why)
            self.phase = p
            self._note(f"{p.value} {why}".strip())
            self.write_status()

    def request_stop(self, why: str) -> None:
        """Ask the loop to stop (signal handlers call this; safe at any time)."""
        if self.stop_requested is None:
            self.stop_requested = why

    def install_signal_handlers(self) -> None:
        def handler(signum: int, _frame: Any) -> None:
            self.request_stop(signal.Signals(signum).name)

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)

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
                gave_up = self._link_lost_gave_up(now, lost_since, hb_age)
                if gave_up is not None:
                    self.stats.exit_reason = gave_up
                    self.keeper.disable()
                    log.error("vehicle %d: %s", self.id, gave_up)
                    return ExitCode.AUTOPILOT_LOST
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

    def _link_lost_gave_up(self, now: float, lost_since: float | None, hb_age: float) -> str | None:
        """Why the companion stops waiting for a silent autopilot, or None to keep braking.

        It waits (sending the brake, in case only the autopilot's side of the link is down) as
        long as the run would have lasted: until t0 + ``duration_s`` when the loss interrupted
        the flight, or ``startup_timeout_s`` when it came before. Without a duration a flying
        companion waits until it is stopped (SIGINT/SIGTERM), as it would have flown."""
        o = self.o
        if self._resume_phase is Phase.FLYING and self.t0 is not None:
            if o.duration_s is not None and now >= self.t0 + o.duration_s - 1e-9:
                return (
                    f"the {o.duration_s:g} s flight ended with the autopilot link lost "
                    f"(no heartbeat for {hb_age:.1f} s): stopped"
                )
            return None
        if lost_since is not None and now - lost_since >= o.startup_timeout_s:
            return (
                f"autopilot link lost before the flight (no heartbeat for {hb_age:.1f} s, "
                f"waited {o.startup_timeout_s:g} s): stopped"
            )
        return None

    def _peers_at(self, t_s: float) -> bool:
        """Every peer that is not stale has sent its state for ``t_s`` (this step's)."""
        views = self.core.peers.snapshot(t_s)
        return all(v.stale or v.state.time_s >= t_s - 1e-6 for v in views)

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
