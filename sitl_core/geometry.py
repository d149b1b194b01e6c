"""Plane geometry on (north, east) metres shared by the scenario loader, the mission planner and the
world's ground truth. (The FMU's geofence keeps its own, boundary-inclusive test: a DAL B check that
must not change when planning code does.)"""

from __future__ import annotations

from collections.abc import Sequence

Point = tuple[float, float]


def point_in_polygon(p: Point, poly: Sequence[Point]) -> bool:
    """Even-odd rule; a point exactly on a lower/left edge counts as inside."""
    x, y = p
    inside = False
    n = len(poly)
    for i in range(n):
        x1, y1 = poly[i]
        x2, y2 = poly[(i + 1) % n]
        if (y1 > y) != (y2 > y):
            xc = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
            if x < xc:
                inside = not inside
    return inside
