"""Geofence.margin's one-entry memo (the FMU asks it every tick about a NAV fix that changes every 25th):
the answer is the one a fence without a memo gives, for repeated, new, non-finite and signed-zero points."""

from __future__ import annotations

import math
import random

from fmu_gateway.geofence import Geofence

POLY = ((60.0, 0.0), (60.0, 80.0), (-10.0, 80.0), (-10.0, 40.0), (20.0, 40.0), (20.0, 0.0))  # non-convex


def test_margin_with_its_memo_is_margin_without_it():
    rng = random.Random(9)
    fence = Geofence(POLY, 0.0, 50.0)
    pts: list[tuple[float, float, float]] = [(0.0, 0.0, 0.0), (-0.0, 0.0, -0.0), (math.nan, 1.0, 1.0),
                                              (math.nan, 1.0, 1.0), (math.inf, 0.0, 5.0), (20.0, 40.0, 50.0)]
    for _ in range(400):
        p = (rng.uniform(-30, 90), rng.uniform(-20, 100), rng.uniform(-5, 60))
        pts += [p] * rng.randrange(1, 4)  # a fix held for a few ticks, then a new one
    for p in pts:
        got = fence.margin(*p)
        fresh = Geofence(POLY, 0.0, 50.0).margin(*p)
        assert got == fresh or (math.isnan(got) and math.isnan(fresh))
        assert math.copysign(1.0, got) == math.copysign(1.0, fresh)


def test_the_memo_is_not_part_of_the_fence():
    a, b = Geofence(POLY, 0.0, 50.0), Geofence(POLY, 0.0, 50.0)
    a.margin(1.0, 2.0, 3.0)
    assert a == b and hash(a) == hash(b) and repr(a) == repr(b)
