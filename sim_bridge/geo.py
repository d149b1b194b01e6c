"""Flat-earth conversion between the local NED frame of a vehicle and WGS-84 geodetic points.

The local frame is tangent at `home` and uses the WGS-84 meridian and prime-vertical radii at the
home latitude. Over the few kilometres a swarm mission covers, the error against a full ellipsoidal
solution is centimetres horizontally; altitude is kept exactly as AMSL = home AMSL - d, which is also
how JSBSim's height above the (flat, home-elevation) terrain maps to d.
"""

from __future__ import annotations

import math

from sim_bridge.api import GeoPoint

WGS84_A = 6378137.0
WGS84_E2 = 6.69437999014e-3


def metres_per_radian(lat_deg: float) -> tuple[float, float]:
    """(metres per radian of latitude, metres per radian of longitude) at `lat_deg`."""
    phi = math.radians(lat_deg)
    s = math.sin(phi)
    w = math.sqrt(1.0 - WGS84_E2 * s * s)
    meridian = WGS84_A * (1.0 - WGS84_E2) / (w * w * w)
    prime_vertical = WGS84_A / w
    return meridian, prime_vertical * math.cos(phi)


def ned_to_geo(home: GeoPoint, n: float, e: float, d: float) -> GeoPoint:
    """Geodetic point of local NED (n, e, d) metres around `home`."""
    m_lat, m_lon = metres_per_radian(home.lat_deg)
    return GeoPoint(
        home.lat_deg + math.degrees(n / m_lat),
        home.lon_deg + math.degrees(e / m_lon),
        home.alt_amsl_m - d,
    )


def geo_to_ned(home: GeoPoint, point: GeoPoint) -> tuple[float, float, float]:
    """Local NED (n, e, d) metres of `point` around `home` (inverse of ned_to_geo)."""
    m_lat, m_lon = metres_per_radian(home.lat_deg)
    dlon = point.lon_deg - home.lon_deg
    dlon = (dlon + 180.0) % 360.0 - 180.0  # across the antimeridian
    return (
        math.radians(point.lat_deg - home.lat_deg) * m_lat,
        math.radians(dlon) * m_lon,
        home.alt_amsl_m - point.alt_amsl_m,
    )


def distance_m(a: tuple[float, float, float], b: tuple[float, float, float]) -> float:
    """Straight-line distance between two local NED points."""
    return math.sqrt((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 + (a[2] - b[2]) ** 2)
