"""Geofence: a polygon in the vehicle's local frame (north/east metres from home) and an altitude band.

PURE. `Geofence.contains(north, east, alt_rel)`; a point on the edge counts as inside.
`contains_segment_ne` asks the same of a straight path (a non-convex polygon can have both ends of a
leg inside and the middle outside); anything non-finite is outside (fail closed). Global points
are brought into the local frame with the vehicle's own WGS-84 tangent plane (`swarm_proto.geo`), so
the fence and the vehicle agree on where its edge is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from swarm_proto.errors import SmiConfigError


@dataclass(frozen=True)
class Geofence:
    polygon: tuple[tuple[float, float], ...]  # (north, east) vertices, any orientation
    alt_min: float = 0.0  # m above home; below it only landing is allowed (the caller's rule)
    alt_max: float = 120.0  # EU open category ceiling
    # margin()'s last (north, east, alt_rel) and answer: the FMU asks it every tick, about a NAV fix
    # that changes every 25th. Exact memo (same arguments, same answer), not part of the fence's value.
    _last_margin: tuple[float, float, float, float] = field(
        default=(math.nan, math.nan, math.nan, math.nan), init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if len(self.polygon) < 3:
            raise SmiConfigError("geofence polygon needs at least 3 vertices")
        if not self.alt_min < self.alt_max:
            raise SmiConfigError(f"geofence altitude band empty: {self.alt_min} .. {self.alt_max}")

    @classmethod
    def square(cls, half_side_m: float = 2000.0, alt_min: float = 0.0, alt_max: float = 120.0) -> Geofence:
        h = half_side_m
        return cls(((h, h), (h, -h), (-h, -h), (-h, h)), alt_min, alt_max)

    def contains_ne(self, north: float, east: float) -> bool:
        """Even-odd ray casting, boundary inclusive."""
        inside = False
        pts = self.polygon
        j = len(pts) - 1
        for i in range(len(pts)):
            (ni, ei), (nj, ej) = pts[i], pts[j]
            if _on_segment(north, east, ni, ei, nj, ej):
                return True
            if (ei > east) != (ej > east):
                n_cross = ni + (east - ei) * (nj - ni) / (ej - ei)
                if north < n_cross:
                    inside = not inside
            j = i
        return inside

    def contains(self, north: float, east: float, alt_rel: float) -> bool:
        if not all(math.isfinite(v) for v in (north, east, alt_rel)):
            return False
        return self.alt_min <= alt_rel <= self.alt_max and self.contains_ne(north, east)

    def margin(self, north: float, east: float, alt_rel: float) -> float:
        """Signed distance (m) to the nearest limit: positive inside (to the nearest edge or the
        ceiling), negative outside; -inf for a non-finite point (fail closed). For the FMU's run-time
        containment: a vehicle drifting towards the edge is seen before it crosses."""
        last = self._last_margin
        if north == last[0] and east == last[1] and alt_rel == last[2]:  # never true for a NaN
            return last[3]
        if not all(math.isfinite(v) for v in (north, east, alt_rel)):
            return -math.inf
        d = math.inf
        pts = self.polygon
        for i in range(len(pts)):
            (an, ae), (bn, be) = pts[i - 1], pts[i]
            en, ee = bn - an, be - ae
            length2 = en * en + ee * ee
            t = 0.0 if length2 == 0.0 else max(0.0, min(1.0, ((north - an) * en + (east - ae) * ee) / length2))
            d = min(d, math.hypot(north - an - t * en, east - ae - t * ee))
        horizontal = d if self.contains_ne(north, east) else -d
        m = min(horizontal, self.alt_max - alt_rel)  # the floor is where it lands: no limit here
        object.__setattr__(self, "_last_margin", (north, east, alt_rel, m))
        return m

    def contains_segment_ne(self, n1: float, e1: float, n2: float, e2: float) -> bool:
        """The whole straight segment (n1, e1) -> (n2, e2) inside the polygon (boundary inclusive).

        The segment is cut where it meets any edge; every piece between two cuts is wholly inside or
        wholly outside, so testing each piece's midpoint (and the ends) decides."""
        if not all(math.isfinite(v) for v in (n1, e1, n2, e2)):
            return False
        if not (self.contains_ne(n1, e1) and self.contains_ne(n2, e2)):
            return False
        dn, de = n2 - n1, e2 - e1
        length2 = dn * dn + de * de
        if length2 == 0.0:
            return True
        cuts = [0.0, 1.0]
        pts = self.polygon
        for i in range(len(pts)):
            (an, ae), (bn, be) = pts[i - 1], pts[i]
            en, ee = bn - an, be - ae
            denom = dn * ee - de * en
            wn, we = an - n1, ae - e1
            if abs(denom) > 1e-12 * math.sqrt(length2 * (en * en + ee * ee)):
                t = (wn * ee - we * en) / denom
                s = (wn * de - we * dn) / denom
                if 0.0 <= t <= 1.0 and -1e-12 <= s <= 1.0 + 1e-12:
                    cuts.append(t)
            elif abs(wn * de - we * dn) <= 1e-9 * math.sqrt(length2):  # collinear: the overlap's ends
                for qn, qe in ((an, ae), (bn, be)):
                    t = ((qn - n1) * dn + (qe - e1) * de) / length2
                    if 0.0 < t < 1.0:
                        cuts.append(t)
        cuts.sort()
        return all(self.contains_ne(n1 + dn * (a + b) / 2, e1 + de * (a + b) / 2)
                   for a, b in zip(cuts, cuts[1:], strict=False) if b - a > 1e-12)


def _on_segment(n: float, e: float, n1: float, e1: float, n2: float, e2: float) -> bool:
    cross = (n2 - n1) * (e - e1) - (e2 - e1) * (n - n1)
    if abs(cross) > 1e-9 * max(1.0, abs(n2 - n1) + abs(e2 - e1)):
        return False
    return min(n1, n2) - 1e-9 <= n <= max(n1, n2) + 1e-9 and min(e1, e2) - 1e-9 <= e <= max(e1, e2) + 1e-9
