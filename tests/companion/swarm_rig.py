"""TEST-ONLY rig: N SwarmCoordinators over a LockstepMesh with real signed MAVLink on every link, each
flying a KinematicAutopilot (a moving point, see swarm_kinematic.py). A logic test of the coordination layer."""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from swarm_kinematic import KinematicAutopilot

from companion.config import SwarmConfig
from companion.dialect import load_dialect
from companion.fsm import FsmParams
from companion.health import Health
from companion.mesh import LockstepMesh
from companion.mission import MissionSpec, Target
from companion.scm import SwarmCoordinator, coverage_audit
from sim_bridge.api import GeoPoint
from sitl_core.clock import SimClock
from sitl_core.links import memory_pair
from sitl_core.mav import MavEndpoint

SQUARE = ((20.0, -40.0), (20.0, 40.0), (100.0, 40.0), (100.0, -40.0))


class Rig:
    def __init__(self, n: int = 4, seed: int = 1, loss: float = 0.0, polygon: Any = SQUARE, sectors: int | None = None,
                 targets: tuple[Target, ...] = (), dt: float = 0.05, swarm_key: bytes | None = None) -> None:
        self.clock = SimClock()
        self.dt = dt
        self.key = swarm_key or os.urandom(32)
        self.dialect = load_dialect()
        self.mesh = LockstepMesh(np.random.default_rng(seed), lambda: self.clock.now, extra_loss=loss)
        homes = {i: (0.0, (i - (n - 1) / 2) * 6.0) for i in range(n)}
        self.config = SwarmConfig(
            agents=tuple(range(n)), mission=MissionSpec(tuple(polygon), sectors or n, footprint_m=10.0),
            origin=(47.397742, 8.545594, 488.0), homes=homes, targets=targets,
            fsm=FsmParams(search_alt_m=20.0, rtb_base_alt_m=25.0, rtb_step_m=5.0),
        )
        origin = GeoPoint(*self.config.origin)
        self.health: dict[int, Health] = {i: Health() for i in range(n)}
        self.events: list[dict[str, Any]] = []
        self.silent: set[int] = set()
        self.min_sep = float("inf")
        self.coords: list[SwarmCoordinator] = []
        self.aps: list[KinematicAutopilot] = []
        for i in range(n):
            a, b = memory_pair()
            link_key = os.urandom(32)
            fmu = MavEndpoint(a, 1 + i, 191, key=link_key, clock=self.clock.unix)
            self.aps.append(KinematicAutopilot(i + 1, homes[i], origin, b, link_key, self.clock.unix))
            mesh_ep = MavEndpoint(self.mesh.attach(i), i + 1, 191, dialect=self.dialect, key=self.key,
                                  clock=self.clock.unix)
            self.coords.append(SwarmCoordinator(
                i, self.config, mesh_ep, fmu, health_fn=lambda now, i=i: self.health[i],
                on_event=self.events.append, rng=np.random.default_rng(seed * 100 + i),
            ))

    def run(self, seconds: float, until: Any = None) -> float:
        steps = round(seconds / self.dt)
        for _ in range(steps):
            now = self.clock.advance(self.dt)
            for i, (c, ap) in enumerate(zip(self.coords, self.aps, strict=True)):
                if i in self.silent:
                    continue
                ap.step(now, self.dt)
                self.mesh.set_position(i, (ap.n, ap.e, -ap.alt))
                c.step(now)
            self.min_sep = min(self.min_sep, self.min_separation())
            if until is not None and until(self):
                return now
        return self.clock.now

    def silence(self, i: int) -> None:
        """Agent power loss: no more mesh frames, no more steps."""
        self.silent.add(i)
        self.mesh.set_node_loss(i, 1.0)

    def live(self) -> list[SwarmCoordinator]:
        return [c for c in self.coords if c.agent_id not in self.silent]

    def audit(self) -> dict[str, int]:
        return coverage_audit(self.coords, live=[c.agent_id for c in self.live()])

    def min_separation(self) -> float:
        best = float("inf")
        # A silenced agent's point freezes where it was (no more steps); it would have fallen, so it
        # does not count.
        aps = [ap for i, ap in enumerate(self.aps) if i not in self.silent]
        for i, a in enumerate(aps):
            for b in aps[i + 1:]:
                if a.alt > 1.0 and b.alt > 1.0:
                    best = min(best, float(np.linalg.norm([a.n - b.n, a.e - b.e, a.alt - b.alt])))
        return best
