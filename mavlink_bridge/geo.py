"""Team frame: a shared geodetic origin and flat-earth conversion to and from local NED.

Each autopilot's LOCAL_NED origin is its own (its EKF origin / take-off point), so positions
are exchanged geodetically (lat/lon/alt, as in GLOBAL_POSITION_INT and UTM_GLOBAL_POSITION) and
converted through the team's common origin. A local tangent plane on the WGS-84 ellipsoid is
exact enough at formation scales: against the exact tangent plane the horizontal error grows as
d^2 tan(lat) / 2R, about 2 cm at 500 m from the origin at 47 deg (tests/test_geo.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["GeoOrigin", "WGS84_A", "WGS84_E2"]

WGS84_A = 6378137.0  # [m] semi-major axis
WGS84_E2 = 6.69437999014e-3  # first eccentricity squared


@dataclass(frozen=True)
class GeoOrigin:
    """Geodetic origin of a local NED frame.

    Parameters
    ----------
    lat_deg, lon_deg : float
        Origin latitude and longitude [deg].
    alt_m : float
        Origin altitude [m] (AMSL; the same datum must be used on both sides).
    """

    lat_deg: float
    lon_deg: float
    alt_m: float

    def _radii(self) -> tuple[float, float]:
        """Meridional and prime-vertical radii of curvature at the origin [m]."""
        phi = math.radians(self.lat_deg)
        s2 = math.sin(phi) ** 2
        w = math.sqrt(1.0 - WGS84_E2 * s2)
        r_n = WGS84_A * (1.0 - WGS84_E2) / w**3  # north-south
        r_e = WGS84_A / w  # east-west
        # the origin's height above the ellipsoid scales both arcs (8e-5 at 500 m)
        return r_n + self.alt_m, r_e + self.alt_m

    def to_ned(self, lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
        """Geodetic -> local NED [m], shape (3,)."""
        r_n, r_e = self._radii()
        dlat = math.radians(lat_deg - self.lat_deg)
        dlon = math.radians(lon_deg - self.lon_deg)
        north = dlat * r_n
        # mid-latitude scaling of longitude removes the first-order error of a fixed cos(lat0)
        east = dlon * r_e * math.cos(math.radians(0.5 * (lat_deg + self.lat_deg)))
        return np.array([north, east, self.alt_m - alt_m])

    def to_geodetic(self, ned_m: np.ndarray) -> tuple[float, float, float]:
        """Local NED [m] (3,) -> (lat_deg, lon_deg, alt_m)."""
        r_n, r_e = self._radii()
        n, e, d = (float(v) for v in ned_m)
        lat = self.lat_deg + math.degrees(n / r_n)
        mid = math.radians(0.5 * (lat + self.lat_deg))
        lon = self.lon_deg + math.degrees(e / (r_e * math.cos(mid)))
        return lat, lon, self.alt_m - d

    def offset_of(self, other: GeoOrigin) -> np.ndarray:
        """Position of ``other``'s origin in this frame [m, NED], shape (3,)."""
        return self.to_ned(other.lat_deg, other.lon_deg, other.alt_m)
