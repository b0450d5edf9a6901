"""Pre-flight check of a fleet (``formation launch --fleet``), before anything is armed.

Every autopilot of the fleet is checked at once, each on its own link and thread, the way
``formation companion --check`` checks one (:func:`companion.runtime.check_autopilot`): its
heartbeat, its sysid against the fleet file's, its streams, its local origin, and its
team-frame position against the vehicle's configured start
(:func:`companion.preflight.start_position_report`: the limits and why they are what they are).
The links are closed again before the companions open them: a serial port or a UDP port can
have only one reader, and each companion then opens its own.

A stack that was just started has no origin yet (PX4 and ArduPilot set it when the EKF uses
GPS, 27-41 s after boot): the check waits up to ``timeout_s`` for it instead of failing.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

from companion.config import Scenario
from companion.preflight import start_position_report
from companion.sets import SetsDesign
from tools.fleet import Fleet, FleetVehicle

log = logging.getLogger(__name__)

__all__ = ["VehicleCheck", "check_fleet"]

_AUTOPILOT_TYPE = {"px4": 12, "ardupilot": 3}  # MAV_AUTOPILOT_PX4, MAV_AUTOPILOT_ARDUPILOTMEGA
_AUTOPILOT_NAME = {12: "PX4", 3: "ArduPilot"}


@dataclass(frozen=True)
class VehicleCheck:
    """What the pre-flight found for one vehicle (``lines`` in ``--check``'s format)."""

    vehicle: int
    url: str
    ok: bool
    lines: tuple[str, ...]
    sysid: int | None = None
    offset_m: float | None = None  # horizontal distance from the configured start [m]
    limit_m: float | None = None

    @property
    def failures(self) -> list[str]:
        return [ln[5:] for ln in self.lines if ln.startswith("FAIL")]

    def as_dict(self) -> dict:
        return {
            "url": self.url,
            "ok": self.ok,
            "sysid": self.sysid,
            "offset_m": self.offset_m,
            "limit_m": self.limit_m,
            "lines": list(self.lines),
        }


def _check_one(
    scenario: Scenario,
    design: SetsDesign,
    fleet: Fleet,
    fv: FleetVehicle,
    timeout_s: float,
) -> VehicleCheck:
    from companion.runtime import ScaledClock, check_autopilot, make_adapter, team_origin_of
    from mavlink_bridge.autopilot import AutopilotError
    from mavlink_bridge.connection import ConnectionError_, open_connection

    key = f"vehicles[{fleet.vehicles.index(fv)}]"
    try:
        link = open_connection(fv.url, source_system=fv.id)
    except (ConnectionError_, OSError) as e:
        return VehicleCheck(fv.id, fv.url, False, (f"FAIL vehicle {fv.id}: cannot open {e}",))
    clock = ScaledClock(1.0)
    try:
        ap = make_adapter(fv.flavour, link, team_origin_of(scenario), clock=clock.now)
        end = time.monotonic() + timeout_s
        try:
            sysid, _ = ap.wait_heartbeat(max(1.0, timeout_s))
        except AutopilotError as e:
            return VehicleCheck(
                fv.id, fv.url, False, (f"FAIL vehicle {fv.id}: no autopilot at {fv.url}: {e}",)
            )
        if sysid != fv.sysid:
            return VehicleCheck(
                fv.id,
                fv.url,
                False,
                (
                    f"FAIL vehicle {fv.id}: the autopilot at {fv.url} has sysid {sysid}, "
                    f"{fleet.source} {key}.sysid expects {fv.sysid} (wrong link, or set "
                    "MAV_SYS_ID / SYSID_THISMAV)",
                ),
                sysid,
            )
        reported = int(ap._hb.autopilot)  # noqa: SLF001 - the adapter keeps the last heartbeat
        if reported != _AUTOPILOT_TYPE[fv.flavour]:
            return VehicleCheck(
                fv.id,
                fv.url,
                False,
                (
                    f"FAIL vehicle {fv.id}: {fleet.source} {key}.flavour is {fv.flavour!r}, but "
                    f"the autopilot at {fv.url} reports MAV_AUTOPILOT {reported} "
                    f"({_AUTOPILOT_NAME.get(reported, 'another stack')})",
                ),
                sysid,
            )
        # a freshly started stack has no origin yet: wait for it rather than fail
        while ap.local_origin() is None and time.monotonic() < end:
            ap.request_origin(timeout_s=min(2.0, max(0.1, end - time.monotonic())))
        rep = check_autopilot(ap, clock, timeout_s=max(1.0, min(10.0, end - time.monotonic())))
        lines = [f"{ln[:5]}vehicle {fv.id}: {ln[5:]}" for ln in rep.lines]
        if not rep.ok:
            return VehicleCheck(fv.id, fv.url, False, tuple(lines), sysid)
        st = start_position_report(
            scenario,
            design,
            fv.id,
            ap.state().pos_ned_m,
            on_ground=not ap.armed(),
            max_offset_m=fleet.max_start_offset_m,
        )
        return VehicleCheck(
            fv.id,
            fv.url,
            st.ok,
            tuple(lines) + st.lines,
            sysid,
            st.offset_m,
            st.limits.max_offset_m,
        )
    except Exception as e:  # noqa: BLE001 - a check that broke is a failed check, named
        log.exception("pre-flight of vehicle %d", fv.id)
        return VehicleCheck(fv.id, fv.url, False, (f"FAIL vehicle {fv.id}: check broke: {e!r}",))
    finally:
        link.close()


def check_fleet(
    scenario: Scenario, fleet: Fleet, design: SetsDesign, *, timeout_s: float = 60.0
) -> dict[int, VehicleCheck]:
    """Check every autopilot of ``fleet`` in parallel; returns {vehicle id: result}, in the
    scenario's order. Never arms, never sends a setpoint."""
    out: dict[int, VehicleCheck] = {}

    def run(fv: FleetVehicle) -> None:
        out[fv.id] = _check_one(scenario, design, fleet, fv, timeout_s)

    threads = [threading.Thread(target=run, args=(fv,), daemon=True) for fv in fleet.vehicles]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout_s + 30.0)
    return {
        fv.id: out.get(fv.id)
        or VehicleCheck(fv.id, fv.url, False, (f"FAIL vehicle {fv.id}: check did not finish",))
        for fv in fleet.vehicles
    }
