"""Team frame conversion: round trip, and the flat-earth error bound against an exact
ECEF tangent plane."""

import math

import numpy as np

from mavlink_bridge.geo import WGS84_A, WGS84_E2, GeoOrigin


def _ecef(lat, lon, alt):
    phi, lam = math.radians(lat), math.radians(lon)
    n = WGS84_A / math.sqrt(1 - WGS84_E2 * math.sin(phi) ** 2)
    return np.array(
        [
            (n + alt) * math.cos(phi) * math.cos(lam),
            (n + alt) * math.cos(phi) * math.sin(lam),
            (n * (1 - WGS84_E2) + alt) * math.sin(phi),
        ]
    )


def _ned_exact(o: GeoOrigin, lat, lon, alt):
    d = _ecef(lat, lon, alt) - _ecef(o.lat_deg, o.lon_deg, o.alt_m)
    phi, lam = math.radians(o.lat_deg), math.radians(o.lon_deg)
    R = np.array(
        [
            [-math.sin(phi) * math.cos(lam), -math.sin(phi) * math.sin(lam), math.cos(phi)],
            [-math.sin(lam), math.cos(lam), 0.0],
            [-math.cos(phi) * math.cos(lam), -math.cos(phi) * math.sin(lam), -math.sin(phi)],
        ]
    )
    return R @ d


def test_round_trip():
    o = GeoOrigin(47.397742, 8.545594, 488.0)
    p = np.array([123.4, -56.7, -10.0])
    np.testing.assert_allclose(o.to_ned(*o.to_geodetic(p)), p, atol=1e-9)


def test_flat_earth_error_bound_at_formation_scale():
    o = GeoOrigin(47.397742, 8.545594, 488.0)
    for ned in ([500.0, 0, -20], [0, 500.0, -20], [-700.0, 700.0, -50]):
        lat, lon, alt = o.to_geodetic(np.array(ned))
        exact = _ned_exact(o, lat, lon, alt)
        dist = np.linalg.norm(ned[:2])
        # horizontal: the meridians converge, d^2 tan(lat) / 2R (2 cm at 500 m at 47 deg)
        bound = dist**2 * (1 + math.tan(math.radians(o.lat_deg))) / (2 * 6.37e6) + 1e-3
        assert np.linalg.norm(exact[:2] - np.array(ned[:2])) < bound, exact
        # vertical: the earth's curvature drop d^2 / 2R (~4 cm at 700 m) is the known limit
        assert abs(exact[2] - ned[2]) < dist**2 / (2 * 6.3e6) + 0.01
