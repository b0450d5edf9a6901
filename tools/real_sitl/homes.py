"""Homes of a scenario's vehicles for real SITL instances: one line per vehicle.

``python -m tools.real_sitl.homes CONFIG`` prints ``id lat_deg lon_deg alt_m``, one line per
vehicle in the config's order (instance i flies vehicle i+1 in the fleet files): the vehicle's
configured start, north/east in the team frame on its ground (down 0), through the config's
``[team_frame]`` origin. That is where our emulator puts each vehicle's home
(``sitl.world.World``), so the real instances start where the emulated ones do and the
pre-flight start-offset check passes. ``--e7`` prints latitude and longitude in integer 1e-7
degrees instead (PX4 v1.15's SIH parameters SIH_LOC_LAT0/LON0, which ``PX4_HOME_LAT/LON`` set,
are integers in that unit).
"""

from __future__ import annotations

import argparse

import numpy as np

from companion.config import ConfigError, Scenario, load_scenario
from mavlink_bridge.geo import GeoOrigin


def homes(scenario: Scenario) -> list[tuple[int, float, float, float]]:
    """(id, lat_deg, lon_deg, alt_m) of every vehicle's start on the ground, in config order."""
    tf = scenario.team_frame
    origin = GeoOrigin(tf.lat_deg, tf.lon_deg, tf.alt_m)
    out = []
    for v in scenario.vehicles:
        lat, lon, alt = origin.to_geodetic(np.array([v.position_m[0], v.position_m[1], 0.0]))
        out.append((v.id, lat, lon, alt))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.real_sitl.homes", description=__doc__)
    ap.add_argument("config", help="scenario TOML")
    ap.add_argument("--e7", action="store_true", help="lat/lon in integer 1e-7 degrees")
    a = ap.parse_args(argv)
    try:
        sc = load_scenario(a.config)
    except ConfigError as e:
        ap.exit(2, f"error: {e}\n")
    for vid, lat, lon, alt in homes(sc):
        if a.e7:
            print(f"{vid} {round(lat * 1e7)} {round(lon * 1e7)} {alt:.3f}")
        else:
            print(f"{vid} {lat:.8f} {lon:.8f} {alt:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
