"""MAVSDK-Python 4.x client run as its own process by tests/test_sitl_clients.py.

Connects to a PX4-flavour SITL vehicle, waits for telemetry and health, arms, takes off, starts
offboard with acceleration setpoints and flies a known sequence. Writes a JSON result.

usage: python mavsdk_offboard.py URL OUT.json [ALT_M]
"""

from __future__ import annotations

import asyncio
import json
import sys
import time

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.offboard import AccelerationNed
from mavsdk.plugins.telemetry import FlightMode


def _mode_name(fm) -> str:
    try:
        return FlightMode(int(fm)).name
    except (TypeError, ValueError):
        return getattr(fm, "name", str(fm))


SEQUENCE = [(1.0, 2.0), (-1.0, 2.0), (0.0, 1.0)]  # (north accel [m/s^2], duration [s])


async def run(url: str, alt_m: float) -> dict:
    out: dict = {"steps": []}
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    await sdk.add_any_connection(url)
    system = await sdk.first_autopilot(10.0)
    if system is None:
        return {"error": "no autopilot"}
    tel = TelemetryAsync(system)
    action = ActionAsync(system)
    offboard = OffboardAsync(system)
    t_end = time.monotonic() + 10.0
    health = None
    while time.monotonic() < t_end:
        try:
            health = await tel.health()
            if health.is_global_position_ok and health.is_home_position_ok and health.is_armable:
                break
        except Exception:  # noqa: BLE001
            pass
        await asyncio.sleep(0.2)
    out["health"] = (
        None
        if health is None
        else {
            "global": health.is_global_position_ok,
            "home": health.is_home_position_ok,
            "armable": health.is_armable,
            "local": health.is_local_position_ok,
        }
    )
    pos = await tel.position()
    out["position"] = [
        pos.latitude_deg,
        pos.longitude_deg,
        pos.absolute_altitude_m,
        pos.relative_altitude_m,
    ]
    await action.set_takeoff_altitude(alt_m)
    await action.arm()
    out["armed_ack"] = True
    await action.takeoff()
    t_end = time.monotonic() + 15.0
    while time.monotonic() < t_end:
        pv = await tel.position_velocity_ned()
        v = pv.velocity
        if (
            abs(pv.position.down_m + alt_m) < 0.15
            and abs(v.down_m_s) < 0.1
            and abs(v.north_m_s) < 0.05
        ):
            break
        await asyncio.sleep(0.1)
    out["after_takeoff_down_m"] = pv.position.down_m
    out["in_air"] = bool(await tel.in_air())
    await offboard.set_acceleration_ned(AccelerationNed(0.0, 0.0, 0.0))
    await offboard.start()
    await asyncio.sleep(1.0)
    out["offboard_active"] = bool(await offboard.is_active())
    pv = await tel.position_velocity_ned()
    out["start_ned"] = [pv.position.north_m, pv.position.east_m, pv.position.down_m]
    for a, dur in SEQUENCE:
        t0 = time.monotonic()
        await offboard.set_acceleration_ned(AccelerationNed(a, 0.0, 0.0))
        out["steps"].append([a, dur, t0])
        await asyncio.sleep(max(0.0, t0 + dur - time.monotonic()))
    pv = await tel.position_velocity_ned()
    out["end_ned"] = [pv.position.north_m, pv.position.east_m, pv.position.down_m]
    out["end_vel"] = [pv.velocity.north_m_s, pv.velocity.east_m_s, pv.velocity.down_m_s]
    out["offboard_active_end"] = bool(await offboard.is_active())
    fm = await tel.flight_mode()
    out["flight_mode"] = _mode_name(fm)
    await offboard.stop()
    t_end = time.monotonic() + 3.0  # the mode shows in the next HEARTBEAT (1 Hz)
    while time.monotonic() < t_end:
        out["flight_mode_after_stop"] = _mode_name(await tel.flight_mode())
        if out["flight_mode_after_stop"] != "OFFBOARD":
            break
        await asyncio.sleep(0.1)
    out["ok"] = True
    return out


def main() -> int:
    url, path = sys.argv[1], sys.argv[2]
    alt = float(sys.argv[3]) if len(sys.argv) > 3 else 3.0
    try:
        res = asyncio.run(asyncio.wait_for(run(url, alt), 60.0))
    except Exception as e:  # noqa: BLE001 - the test reads the reason
        res = {"error": f"{type(e).__name__}: {e}"}
    with open(path, "w", encoding="utf-8") as f:
        json.dump(res, f)
    return 0 if res.get("ok") else 1


if __name__ == "__main__":
    sys.exit(main())
