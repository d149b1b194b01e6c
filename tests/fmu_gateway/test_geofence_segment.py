"""Geofence.contains_segment_ne: a straight path wholly inside the polygon (the gateway's path checks)."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from fmu_gateway.geofence import Geofence

# A U: two arms (east < -10 and east > 10) joined in the south (north < 0).
U = Geofence(((-50.0, -50.0), (50.0, -50.0), (50.0, -10.0), (0.0, -10.0), (0.0, 10.0), (50.0, 10.0),
              (50.0, 50.0), (-50.0, 50.0)))


def test_a_path_across_the_gap_of_a_u_leaves_the_fence() -> None:
    assert U.contains_ne(30.0, -30.0) and U.contains_ne(30.0, 30.0)
    assert not U.contains_segment_ne(30.0, -30.0, 30.0, 30.0)  # both ends inside, the middle in the gap
    assert U.contains_segment_ne(-20.0, -30.0, -20.0, 30.0)  # across the base
    assert U.contains_segment_ne(30.0, -30.0, -20.0, -30.0)  # along an arm


def test_edges_vertices_and_degenerate_paths() -> None:
    sq = Geofence.square(100.0)
    assert sq.contains_segment_ne(100.0, -100.0, 100.0, 100.0)  # along an edge: boundary counts as inside
    assert sq.contains_segment_ne(-100.0, -100.0, 100.0, 100.0)  # corner to corner
    assert sq.contains_segment_ne(5.0, 5.0, 5.0, 5.0)
    assert not sq.contains_segment_ne(5.0, 5.0, 150.0, 5.0)
    assert U.contains_segment_ne(0.0, -10.0, 0.0, 10.0)  # the gap's bottom edge: on the boundary
    assert U.contains_segment_ne(0.0, -20.0, 0.0, 20.0)  # the same line on into the arms: still all inside
    assert not U.contains_segment_ne(10.0, -20.0, 10.0, 20.0)  # 10 m further north it crosses the gap
    assert not U.contains_segment_ne(-10.0, 0.0, 10.0, 0.0)  # from the base up into the gap


def test_non_finite_is_outside() -> None:
    sq = Geofence.square(100.0)
    for bad in (math.nan, math.inf, -math.inf):
        assert not sq.contains_segment_ne(bad, 0.0, 0.0, 0.0)
        assert not sq.contains_segment_ne(0.0, 0.0, 0.0, bad)


coord = st.integers(-80, 80).map(float)  # whole metres: on edges and vertices often, never 1e-9 off them


@settings(max_examples=200, deadline=None)
@given(coord, coord, coord, coord)
def test_never_inside_when_a_point_of_the_path_is_outside(n1: float, e1: float, n2: float, e2: float) -> None:
    if U.contains_segment_ne(n1, e1, n2, e2):
        assert all(U.contains_ne(n1 + (n2 - n1) * k / 200, e1 + (e2 - e1) * k / 200) for k in range(201))
