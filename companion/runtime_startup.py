"""Start-up and staging of the companion loop (:class:`RuntimeStartup`, a base of
:class:`companion.runtime.CompanionRuntime`).

Start-up: the autopilot's HEARTBEAT, its streams, the local origin, a valid state, then arm and
take-off to the team frame's altitude unless already airborne, each with its timeout. Staging:
velocity setpoints towards the hold point (``run_up_s`` before the start position, along the
start velocity), the start time ``t0`` from the start file, and the "ready" test. Start-up
failures raise :class:`_StartupFailed`, a stop request while it waits :class:`_Stop` (the loop
in :mod:`companion.runtime` handles both).
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from companion.runtime_options import Phase
from mavlink_bridge.autopilot import AutopilotError

__all__ = ["RuntimeStartup"]

log = logging.getLogger("companion.runtime")  # one logger for the whole companion loop


class _Stop(Exception):
    pass


class _StartupFailed(Exception):
    pass


class RuntimeStartup:
    """Start-up (:meth:`startup`) and staging (:meth:`_staging_setpoint`) of
    :class:`CompanionRuntime`; uses its ``clock``, ``o``, ``ap``, ``core``, ``t0``, ``id``, ``n``
    and the link methods of :class:`companion.runtime_links.RuntimeLinks`.
    """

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
