"""The one geodesy of the project: a WGS-84 local tangent plane (NED) around a home point.

Vehicle (sim_bridge), geofence (fmu_gateway), scenario (swarm_sitl) and SCM (companion) all convert
with these functions, so a point the fence calls 1000.0 m north is the point the vehicle flies to.

The plane is tangent at `home` and uses the WGS-84 meridian and prime-vertical radii at the home
latitude. Over the few kilometres a swarm mission covers, the error against a full ellipsoidal
solution is centimetres horizontally; altitude is kept exactly as AMSL = home AMSL - d, which is also
how JSBSim's height above the (flat, home-elevation) terrain maps to d.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

WGS84_A = 6378137.0  # semi-major axis, m
WGS84_E2 = 6.69437999014e-3  # first eccentricity squared


@dataclass(frozen=True)
class GeoPoint:
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float


def metres_per_radian(lat_deg: float) -> tuple[float, float]:
    """(metres per radian of latitude, metres per radian of longitude) at `lat_deg`."""
    phi = math.radians(lat_deg)
    s = math.sin(phi)
    w = math.sqrt(1.0 - WGS84_E2 * s * s)
    meridian = WGS84_A * (1.0 - WGS84_E2) / (w * w * w)
    prime_vertical = WGS84_A / w
    return meridian, prime_vertical * math.cos(phi)


def ne_to_latlon(home_lat: float, home_lon: float, north: float, east: float) -> tuple[float, float]:
    """(lat, lon) degrees of the point `north`/`east` metres from home (degrees)."""
    m_lat, m_lon = metres_per_radian(home_lat)
    return home_lat + math.degrees(north / m_lat), home_lon + math.degrees(east / m_lon)


def latlon_to_ne(home_lat: float, home_lon: float, lat: float, lon: float) -> tuple[float, float]:
    """North/east metres of (lat, lon) from home (degrees); inverse of `ne_to_latlon`."""
    m_lat, m_lon = metres_per_radian(home_lat)
    dlon = (lon - home_lon + 180.0) % 360.0 - 180.0  # across the antimeridian
    return math.radians(lat - home_lat) * m_lat, math.radians(dlon) * m_lon


def ned_to_geo(home: GeoPoint, n: float, e: float, d: float) -> GeoPoint:
    """Geodetic point of local NED (n, e, d) metres around `home`."""
    lat, lon = ne_to_latlon(home.lat_deg, home.lon_deg, n, e)
    return GeoPoint(lat, lon, home.alt_amsl_m - d)


def geo_to_ned(home: GeoPoint, point: GeoPoint) -> tuple[float, float, float]:
    """Local NED (n, e, d) metres of `point` around `home` (inverse of ned_to_geo)."""
    n, e = latlon_to_ne(home.lat_deg, home.lon_deg, point.lat_deg, point.lon_deg)
    return n, e, home.alt_amsl_m - point.alt_amsl_m
