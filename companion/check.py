"""``formation companion --check``: an autopilot's heartbeat, mode, streams and frames, without
arming (docs/DEPLOYMENT.md section 5)."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from companion.clock import Clock
from mavlink_bridge.autopilot import AutopilotAdapter, AutopilotError, StateUnavailable

__all__ = ["CheckReport", "check_autopilot"]


@dataclass(frozen=True)
class CheckReport:
    """What ``formation companion --check`` found (no arming, no setpoints)."""

    ok: bool
    lines: tuple[str, ...]


def check_autopilot(
    ap: AutopilotAdapter, clock: Clock, timeout_s: float = 10.0, lpn_hz: float = 50.0
) -> CheckReport:
    """Heartbeat, mode, streams and frames of an autopilot, without arming.

    Checks: an autopilot HEARTBEAT (compid 1) and its sysid, autopilot type and current mode;
    SET_MESSAGE_INTERVAL accepted for LOCAL_POSITION_NED; LOCAL_POSITION_NED arriving (rate
    measured); a local origin (GPS_GLOBAL_ORIGIN or HOME_POSITION); the team-frame position.
    """
    lines: list[str] = []
    ok = True
    try:
        sysid, compid = ap.wait_heartbeat(timeout_s)
    except AutopilotError as e:
        return CheckReport(False, (f"FAIL heartbeat: {e}",))
    hb = ap._hb  # noqa: SLF001 - the adapter keeps the last heartbeat
    lines.append(
        f"ok   heartbeat sysid={sysid} compid={compid} autopilot={hb.autopilot} "
        f"type={hb.type} custom_mode={hb.custom_mode} armed={ap.armed()} "
        f"in {ap.CONTROL_MODE_NAME}={ap.in_control_mode()}"
    )
    if sysid != ap.link.source_system:
        lines.append(
            f"WARN autopilot sysid {sysid} != companion sysid {ap.link.source_system} "
            "(set MAV_SYS_ID / SYSID_THISMAV = vehicle id)"
        )
    res = ap.request_streams({"LOCAL_POSITION_NED": lpn_hz, "HEARTBEAT": 1.0})
    for name, r in res.items():
        good = not isinstance(r, Exception)
        lines.append(f"{'ok  ' if good else 'WARN'} stream {name}: {r}")
    have_origin = ap.request_origin(timeout_s=min(3.0, timeout_s))
    lines.append(
        ("ok   local origin " + str(ap.local_origin()))
        if have_origin
        else "FAIL no GPS_GLOBAL_ORIGIN / HOME_POSITION"
    )
    ok &= have_origin
    n0 = ap.counters().state_ok
    t0 = clock.now()
    r0 = time.monotonic()
    while clock.now() - t0 < 1.0 and time.monotonic() - r0 < 5.0:
        ap.pump(0.05)
    rate = (ap.counters().state_ok - n0) / max(clock.now() - t0, 1e-6)
    good = rate >= 5.0
    ok &= good
    lines.append(
        f"{'ok  ' if good else 'FAIL'} LOCAL_POSITION_NED (frame LOCAL_NED) at "
        f"{rate:.1f} Hz; invalid {ap.counters().state_invalid}"
    )
    try:
        st = ap.state()
        lines.append(
            f"ok   team-frame position NED {np.round(st.pos_ned_m, 2).tolist()} m, "
            f"velocity {np.round(st.vel_ned_m_s, 2).tolist()} m/s"
        )
    except StateUnavailable as e:
        ok = False
        lines.append(f"FAIL state: {e}")
    lines.append(
        f"info setpoint timeout of this stack: {ap.SETPOINT_TIMEOUT_S} s; the companion "
        "streams every control period and brakes on exit"
    )
    return CheckReport(ok, tuple(lines))
