"""One geodesy (issue 9): the vehicle, the FMU's fence, the scenario and the SCM use the same WGS-84
tangent plane, so a point on the edge of a 1 km area is on the edge for all of them."""

from __future__ import annotations

import math

import pytest

from fmu_gateway.gateway import _latlon_ne
from fmu_gateway.geofence import Geofence
from swarm_proto import geo
from swarm_sitl.scenario import Origin, geo_to_local, local_to_geo

ORIGIN = Origin()  # PX4 SITL's Zurich home, 47.4 deg N
HOME = geo.GeoPoint(ORIGIN.lat, ORIGIN.lon, ORIGIN.alt)
EDGE_M = 1000.0
FENCE = Geofence(((EDGE_M, EDGE_M), (EDGE_M, -EDGE_M), (-EDGE_M, -EDGE_M), (-EDGE_M, EDGE_M)), 0.0, 120.0)


def _sphere_ne(lat: float, lon: float) -> tuple[float, float]:
    """The fence's and the scenario's former projection: a sphere of the equatorial radius."""
    r = 6_378_137.0
    return (math.radians(lat - ORIGIN.lat) * r,
            math.radians(lon - ORIGIN.lon) * r * math.cos(math.radians(ORIGIN.lat)))


@pytest.mark.parametrize("n,e", [(EDGE_M, 0.0), (0.0, EDGE_M), (-EDGE_M, -EDGE_M), (EDGE_M, -EDGE_M)])
def test_the_vehicle_fence_scenario_and_scm_agree_at_the_edge_of_a_1km_area(n: float, e: float) -> None:
    at = geo.ned_to_geo(HOME, n, e, -30.0)  # where the vehicle reports itself (GLOBAL_POSITION_INT)
    assert _latlon_ne(at.lat_deg, at.lon_deg, (HOME.lat_deg, HOME.lon_deg, HOME.alt_amsl_m)) == pytest.approx((n, e), abs=1e-6)
    assert geo_to_local(ORIGIN, at.lat_deg, at.lon_deg) == pytest.approx((n, e), abs=1e-6)  # scenario
    assert geo.geo_to_ned(HOME, at)[:2] == pytest.approx((n, e), abs=1e-6)  # SCM (companion/scm.py)
    assert local_to_geo(ORIGIN, n, e) == pytest.approx((at.lat_deg, at.lon_deg), abs=1e-12)
    fn, fe = _latlon_ne(at.lat_deg, at.lon_deg, (HOME.lat_deg, HOME.lon_deg, HOME.alt_amsl_m)) or (math.nan, math.nan)
    assert FENCE.contains(fn, fe, 30.0)  # on the edge counts as inside
    out = geo.ned_to_geo(HOME, n * 1.0005, e * 1.0005, -30.0)  # 0.5 m beyond the edge
    on, oe = _latlon_ne(out.lat_deg, out.lon_deg, (HOME.lat_deg, HOME.lon_deg, HOME.alt_amsl_m)) or (0.0, 0.0)
    assert not FENCE.contains(on, oe, 30.0)


def test_the_former_sphere_put_the_fence_metres_away_from_the_vehicle() -> None:
    """The figure issue 9 names: the sphere and WGS-84 disagree by more than a metre at 1 km here."""
    for n, e in ((EDGE_M, 0.0), (0.0, EDGE_M)):
        at = geo.ned_to_geo(HOME, n, e, 0.0)
        sn, se = _sphere_ne(at.lat_deg, at.lon_deg)
        assert math.hypot(sn - n, se - e) > 1.0


def test_round_trip_and_antimeridian() -> None:
    home = geo.GeoPoint(-33.9, 179.9995, 10.0)
    p = geo.ned_to_geo(home, 250.0, 120.0, -5.0)  # east across 180 deg
    n, e, d = geo.geo_to_ned(home, geo.GeoPoint(p.lat_deg, p.lon_deg - 360.0, p.alt_amsl_m))
    assert (n, e, d) == pytest.approx((250.0, 120.0, -5.0), abs=1e-6)
