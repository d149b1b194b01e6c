"""Ground-truth safety measurements the world takes: tilt, crash, geofence, separation.

These are the simulator's view, not any component's: a component can be wrong, the world cannot.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from sim_bridge.api import VehicleState
from sitl_core.geometry import point_in_polygon
from swarm_sitl.scenario import Scenario

Vec3 = tuple[float, float, float]


def tilt_deg(roll: float, pitch: float) -> float:
    """Angle between body z and vertical."""
    c = max(-1.0, min(1.0, math.cos(roll) * math.cos(pitch)))
    return math.degrees(math.acos(c))


class SafetyWatch:
    def __init__(self, scenario: Scenario, homes: Sequence[tuple[float, float]]) -> None:
        self.fence = scenario.geofence_polygon()
        self.alt_min = scenario.geofence.alt_min_m
        self.alt_max = scenario.geofence.alt_max_m
        self.tilt: dict[int, list[tuple[float, float]]] = {i: [] for i in range(len(homes))}
        self.crashed: dict[int, float] = {}
        self.breached: dict[int, float] = {}
        self.breaches = 0
        self._outside: set[int] = set()
        self.min_separation_m = math.inf
        self.pairs: dict[tuple[int, int], PairWatch] = {}  # (i, j), i < j: each pair's closest approach

    def observe(self, now: float, agent: int, pos: Vec3, st: VehicleState) -> list[dict[str, Any]]:
        """Record one agent's state; return events for what just went wrong."""
        out: list[dict[str, Any]] = []
        self.tilt[agent].append((now, tilt_deg(st.euler[0], st.euler[1])))
        if st.crashed and agent not in self.crashed:
            self.crashed[agent] = now
            out.append({"event": "crash", "reason": st.crash_reason})
        alt = -pos[2]
        inside = point_in_polygon((pos[0], pos[1]), self.fence) and (
            st.landed or self.alt_min - 0.5 <= alt <= self.alt_max
        )
        if not inside and agent not in self._outside:
            self._outside.add(agent)
            self.breaches += 1
            self.breached.setdefault(agent, now)
            out.append({"event": "geofence_breach", "north": round(pos[0], 2), "east": round(pos[1], 2),
                        "alt": round(alt, 2)})
        elif inside:
            self._outside.discard(agent)
        return out

    def separation(self, now: float, agents: Sequence[tuple[int, Vec3, bool]]) -> None:
        """Closest approach between airborne agents (on the ground, neighbours at home are not a risk), per
        pair too, with the pair's closing speed (the range rate between two samples)."""
        flying = sorted((i, p) for (i, p, landed) in agents if not landed)
        for n, (i, pi) in enumerate(flying):
            for j, pj in flying[n + 1:]:
                d = math.dist(pi, pj)
                if d < self.min_separation_m:
                    self.min_separation_m = d
                w = self.pairs.get((i, j))
                if w is None:
                    w = self.pairs[(i, j)] = PairWatch()
                w.sample(now, d)


class PairWatch:
    """One pair of agents: the closest approach (and when), and the fastest closing while they were within
    `CLOSE_RANGE_M` of each other (an encounter: the v_rel of the paper's τ_OD ≪ d_min / v_rel_max)."""

    CLOSE_RANGE_M = 30.0

    def __init__(self) -> None:
        self.min_m = math.inf
        self.min_t: float | None = None
        self.closing_max_mps = 0.0
        self._last: tuple[float, float] | None = None

    def sample(self, now: float, d: float) -> None:
        if d < self.min_m:
            self.min_m, self.min_t = d, now
        if self._last is not None and now > self._last[0] and min(d, self._last[1]) <= self.CLOSE_RANGE_M:
            closing = (self._last[1] - d) / (now - self._last[0])
            if closing > self.closing_max_mps:
                self.closing_max_mps = closing
        self._last = (now, d)
