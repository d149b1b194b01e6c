"""The proximity sensors of a real-time run: the launcher plays each agent's sensor and wires it to its
companion (issue 13: the reactive OD&CAS in real time).

Lockstep's world runs one `swarm_sitl.proximity.ProximitySensor` per agent on the vehicles' ground truth
(`world.World._sense`). Here the launcher does the same with the same class, the scenario's `[odcas]`
parameters and the same seeding rule (`default_rng([seed, 7727, i])`), on what it already watches of
every vehicle through the GCS relay (`swarm_sitl.gcs_relay`: LOCAL_POSITION_NED position and velocity,
ATTITUDE yaw, EXTENDED_SYS_STATE landed), never on the mesh. Each scan, once it has come through the
sensor's latency, goes to the agent's companion as one datagram on 127.0.0.1 (`companion.sensor_wire`),
carrying its age, so the companion puts it on its own clock. Under compose the world service
(swarm_sitl.compose_world) runs the same feed and sends over the compose bridge network to each agent's
container (its sim service, whose namespace the companion shares), from its fixed feed port.

What the feed adds to what lockstep's sensor sees: the truth a scan is taken on is the vehicles'
telemetry as last received, up to one LOCAL_POSITION_NED period old (25 Hz on the GCS link: <= 40 ms,
plus the vehicle's own lag and the relay's poll), where lockstep's is at most one mesh period (20 ms).
τ_OD is measured as in lockstep, from the scan to the first avoiding setpoint; the truth's age is
measured here per scan (`truth_age_mean_s`, `truth_age_max_s`) and comes on top of it.

Bounded: at most one datagram per agent per delivered scan (the sensor's `rate_hz`), each at most
`sensor_wire.MAX_DATAGRAM` bytes, sent non-blocking; a send that fails is counted, not retried.
"""

from __future__ import annotations

import math
import socket
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from companion.odcas import ReactiveLayer
from companion.sensor_wire import encode
from swarm_sitl.proximity import ProximitySensor
from swarm_sitl.scenario import Scenario

SENSOR_SEED = 7727  # the lockstep world's: agent i's sensor draws from default_rng([seed, 7727, i])


@dataclass(frozen=True)
class Truth:
    """One vehicle as the launcher last heard it: position (n, e, down) in the swarm frame, velocity
    (n, e, down), yaw (rad), whether it is airborne, and the vehicle's time of that position (s)."""

    pos: tuple[float, float, float]
    vel: tuple[float, float, float]
    yaw: float
    airborne: bool
    t: float | None


class SensorFeed:
    """Agent i's ProximitySensor for every i in `targets`, each scan sent to targets[i] once delivered."""

    def __init__(self, sc: Scenario, targets: Mapping[int, tuple[str, int]], source_port: int = 0,
                 bind_host: str = "127.0.0.1") -> None:
        """`source_port`: the port the feed sends from (the companions accept scans from it alone;
        bound without SO_REUSEADDR, so no other process can send from it while the feed holds it).
        `bind_host`: loopback in `swarm-sitl run`; under compose the world's interface on the swarm
        network (targets are then the agents' containers, by address: resolve names before, not per send)."""
        self.targets = dict(targets)
        self.sensors = {i: ProximitySensor(sc.odcas.sensor, np.random.default_rng([sc.seed, SENSOR_SEED, i]))
                        for i in self.targets}
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((bind_host, source_port))
        self.sock.setblocking(False)
        self._seq = dict.fromkeys(self.targets, 0)
        self._sent_t = dict.fromkeys(self.targets, -math.inf)
        self.sent = dict.fromkeys(self.targets, 0)
        self.send_errors = dict.fromkeys(self.targets, 0)
        self._age_sum = dict.fromkeys(self.targets, 0.0)
        self._age_max = dict.fromkeys(self.targets, 0.0)
        self._aged = dict.fromkeys(self.targets, 0)

    def step(self, now: float, truth: Sequence[Truth | None]) -> None:
        """Every agent's sensor scans if one is due (on the truth as of now), and a scan that has come
        through its latency since the last step goes to the companion. An agent whose own vehicle has
        not been heard yet takes no scan (the sensor is on the vehicle: no pose, no picture)."""
        others = [(j, (s.pos[0], s.pos[1], -s.pos[2]), (s.vel[0], s.vel[1], -s.vel[2]))
                  for j, s in enumerate(truth) if s is not None and s.airborne]
        for i, sensor in self.sensors.items():
            own = truth[i] if i < len(truth) else None
            if own is None:
                continue
            scans = sensor.scans
            sensor.scan(now, (own.pos[0], own.pos[1], -own.pos[2]), own.yaw, [o for o in others if o[0] != i])
            if sensor.scans != scans:
                self._note_age(i, now, [s for s in truth if s is not None and (s is own or s.airborne)])
            contacts = sensor.contacts(now)
            if sensor.delivered_t > self._sent_t[i]:
                self._sent_t[i] = sensor.delivered_t
                self._send(i, max(0.0, now - sensor.delivered_t), contacts)

    def _note_age(self, i: int, now: float, used: list[Truth]) -> None:
        ages = [now - s.t for s in used if s.t is not None]
        if ages:
            age = max(0.0, max(ages))
            self._age_sum[i] += age
            self._age_max[i] = max(self._age_max[i], age)
            self._aged[i] += 1

    def _send(self, i: int, age_s: float, contacts: list[Any]) -> None:
        self._seq[i] += 1
        try:
            self.sock.sendto(encode(self._seq[i], age_s, contacts), self.targets[i])
            self.sent[i] += 1
        except OSError:  # nobody bound yet, or the companion is gone (ICMP): the scan is lost, as on a cut wire
            self.send_errors[i] += 1

    def report(self, i: int) -> dict[str, Any]:
        """The sensor's side of agent i's `odcas` figures (world.odcas_report's scans and detections) and
        the feed's own: datagrams sent, failed sends, the age of the truth its scans were taken on."""
        s = self.sensors[i]
        n = self._aged[i]
        return {"scans": s.scans, "detections": s.detections,
                "feed": {"sent": self.sent[i], "send_errors": self.send_errors[i],
                         "truth_age_mean_s": round(self._age_sum[i] / n, 4) if n else None,
                         "truth_age_max_s": round(self._age_max[i], 4) if n else None}}

    def close(self) -> None:
        self.sock.close()


LAYER_KEYS = ReactiveLayer.FIGURES


def agent_odcas(layer: Mapping[str, Any] | None, feed: SensorFeed | None, i: int) -> dict[str, Any] | None:
    """Agent i's `odcas` end figures in real time, the same keys as lockstep's `world.odcas_report`: the
    layer's (from its companion's exit record) with the sensor's scans and detections (from the launcher's
    sensor; 0 where the launcher ran none). None when the companion reported no layer (it was killed)."""
    if not isinstance(layer, Mapping):
        return None
    sensor = feed.report(i) if feed is not None and i in feed.sensors else {"scans": 0, "detections": 0, "feed": None}
    out: dict[str, Any] = {"scans": sensor["scans"], "detections": sensor["detections"]}
    out.update({k: layer[k] for k in LAYER_KEYS if k in layer})
    out["feed"] = {"launcher": sensor["feed"], "companion": layer.get("feed")}
    return out
