"""The proximity sensor each agent carries for its reactive OD&CAS (`companion.odcas`): a model of a
360° short-range radar / camera ring, driven by the world's ground truth, never by the mesh.

Per scan (`rate_hz`), every other airborne agent within `range_m` and inside the field of view
(`fov_deg` around the heading; 360 = all round) is detected with probability 1 − `dropout`; the
detection's relative position carries Gaussian noise `sigma_m` per axis and its velocity (the track
filter's estimate) `sigma_v`. A scan reaches the companion `latency_s` after it was taken. Track ids
are the sensor's own numbers in order of first detection: the sensor does not know who a contact is.
Seeded (one numpy Generator per agent), so a lockstep run stays bit-identical.

Scenario-settable as `[odcas]` (docs/operations.md): `range_m`, `fov_deg`, `sigma_m`, `sigma_v`,
`dropout`, `latency_s`, `rate_hz`.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from companion.odcas import Contact

Vec3 = tuple[float, float, float]


# Each parameter's accepted range: the one table the scenario loader and the sensor both check against.
RANGES: dict[str, tuple[float, float]] = {
    "range_m": (1.0, 500.0), "fov_deg": (1.0, 360.0), "sigma_m": (0.0, 10.0), "sigma_v": (0.0, 10.0),
    "dropout": (0.0, 1.0), "latency_s": (0.0, 2.0), "rate_hz": (1.0, 100.0),
}


@dataclass(frozen=True)
class ProximityParams:
    range_m: float = 40.0
    fov_deg: float = 360.0
    sigma_m: float = 0.3
    sigma_v: float = 0.3
    dropout: float = 0.05
    latency_s: float = 0.1
    rate_hz: float = 20.0

    def __post_init__(self) -> None:
        for name, (lo, hi) in RANGES.items():
            x = getattr(self, name)
            if not isinstance(x, int | float) or not math.isfinite(x) or not lo <= x <= hi:
                raise ValueError(f"odcas.{name} must be {lo:g}..{hi:g}, got {x!r}")


class ProximitySensor:
    def __init__(self, params: ProximityParams, rng: np.random.Generator) -> None:
        self.p = params
        self.rng = rng
        self._next_scan = -math.inf
        self._tracks: dict[int, int] = {}  # truth id -> track id
        self._pipe: deque[tuple[float, list[Contact]]] = deque()
        self._out: list[Contact] = []
        self.delivered_t = -float("inf")  # when the scan `contacts()` returns was taken
        self.scans = 0
        self.detections = 0

    def scan(self, now: float, own_pos: Vec3, heading: float, others: Iterable[tuple[int, Vec3, Vec3]]) -> None:
        """Take a scan if one is due. `own_pos` and `others` are ground truth (n, e, up), velocities (n, e, up)."""
        if now < self._next_scan:
            return
        period = 1.0 / self.p.rate_hz  # on its own schedule, not drifting with the caller's step
        self._next_scan = now + period if self._next_scan == -math.inf else max(self._next_scan + period, now)
        self.scans += 1
        half_fov = math.radians(self.p.fov_deg) / 2.0
        found: list[Contact] = []
        for truth, pos, vel in others:
            rel = (pos[0] - own_pos[0], pos[1] - own_pos[1], pos[2] - own_pos[2])
            rng_m = math.sqrt(rel[0] ** 2 + rel[1] ** 2 + rel[2] ** 2)
            if rng_m > self.p.range_m:
                continue
            if self.p.fov_deg < 360.0:
                off = (math.atan2(rel[1], rel[0]) - heading + math.pi) % (2.0 * math.pi) - math.pi
                if abs(off) > half_fov:
                    continue
            noise = self.rng.standard_normal(6)  # drawn for every target in range: dropout never shifts the stream
            if self.rng.random() < self.p.dropout:
                continue
            track = self._tracks.setdefault(truth, len(self._tracks) + 1)
            s, sv = self.p.sigma_m, self.p.sigma_v
            found.append(Contact(
                track,
                (rel[0] + s * noise[0], rel[1] + s * noise[1], rel[2] + s * noise[2]),
                (vel[0] + sv * noise[3], vel[1] + sv * noise[4], vel[2] + sv * noise[5]),
            ))
        self.detections += len(found)
        self._pipe.append((now, found))

    def contacts(self, now: float) -> list[Contact]:
        """The newest scan that has come through the latency by `now` (empty before the first)."""
        while self._pipe and self._pipe[0][0] <= now - self.p.latency_s + 1e-9:
            self.delivered_t, self._out = self._pipe.popleft()
        return self._out
