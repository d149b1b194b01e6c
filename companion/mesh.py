"""Mesh transports: how signed mesh frames travel between companions.

Every transport hands out `Link`s (sitl_core.links: `send`, `recv`, `close`), so a companion wraps
its link in a `MavEndpoint(dialect=load_dialect(), key=swarm_key)` whatever the medium is: the
endpoint signs, checks signatures the safe way and counts rejections.

- `LockstepMesh`: an in-process broadcast medium for lockstep runs and benchmarks. Per ordered pair
  (sender, receiver) a frame is lost with 1 - (1 - p_link)(1 - extra_loss)(1 - node loss) and
  otherwise delivered after the link's delay, where (p_link, delay) = `link_model(distance_m)` from
  the nodes' positions (the world sets them from the vehicles each step). Loss draws come from the
  seeded numpy Generator in send order, so a run is repeatable for a seed.
- `UdpMeshLink`: real time, each agent binds 127.0.0.1:port and unicasts every frame to its peers'
  ports (no radio model: loopback delivers everything).
- `companion.mesh_hub`: real time with the radio model, a ground relay process that every agent sends
  to and that forwards with loss and delay from the positions in SWARM_AGENT_STATE.
`open_mesh_link(url)` opens either real-time form from a URL (see its docstring).
"""

from __future__ import annotations

import heapq
import math
import os
import socket
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from urllib.parse import parse_qs, urlsplit

import numpy as np

from sitl_core.links import LinkError, UdpLink, UdpSocketLink, _is_loopback
from sitl_core.radio import radio_link

LinkModel = Callable[[float], tuple[float, float]]  # distance_m -> (loss probability, delay s)
Vec3 = tuple[float, float, float]


def radio_link_model(base_delay_s: float = 0.002, range_m: float | None = None) -> LinkModel:
    """The vehicles' radio model (sitl_core.radio.radio_link) as a mesh link model; optionally a hard
    range beyond which nothing arrives. Delay = base + time of flight (negligible) + 1 ms per 300 m."""
    def model(d: float) -> tuple[float, float]:
        if range_m is not None and d > range_m:
            return 1.0, base_delay_s
        return radio_link(d)[1], base_delay_s + d / 300_000.0

    return model


def ideal_link(d: float) -> tuple[float, float]:
    return 0.0, 0.0


@dataclass
class MeshStats:
    sent: int = 0  # frames handed to the medium (one per sender, before fan-out)
    delivered: int = 0  # (frame, receiver) pairs delivered
    dropped: int = 0  # (frame, receiver) pairs lost
    injected: int = 0


class LockstepMesh:
    """Deterministic in-process broadcast medium. `clock()` is simulated time in seconds."""

    def __init__(
        self,
        rng: np.random.Generator,
        clock: Callable[[], float],
        link_model: LinkModel | None = None,
        extra_loss: float = 0.0,
    ) -> None:
        if not 0.0 <= extra_loss <= 1.0:
            raise ValueError(f"extra_loss {extra_loss} outside 0..1")
        self.rng = rng
        self.clock = clock
        self.link_model: LinkModel = link_model or ideal_link
        self.extra_loss = extra_loss
        self.stats = MeshStats()
        self._nodes: dict[int, MeshLink] = {}
        self._pos: dict[int, Vec3] = {}
        self._node_loss: dict[int, float] = {}
        self._queue: list[tuple[float, int, int, bytes]] = []
        self._seq = 0
        self._taps: list[Callable[[int, bytes], None]] = []
        self._heard: dict[int, float] = {}  # node -> when its radio last received any frame

    def radio_age(self, node: int, now: float) -> float | None:
        """Seconds since node's radio last received a frame from the air (None: never): what the vehicle's
        COM module reports as LINK.HbAgeMs, so C_comm does not rest on the companion's own report."""
        t = self._heard.get(node)
        return None if t is None else max(0.0, now - t)

    def attach(self, node: int) -> MeshLink:
        if node in self._nodes:
            raise ValueError(f"mesh node {node} attached twice")
        link = MeshLink(self, node)
        self._nodes[node] = link
        return link

    def detach(self, node: int) -> None:
        self._nodes.pop(node, None)

    def set_position(self, node: int, pos_ned: Vec3) -> None:
        self._pos[node] = pos_ned

    def set_node_loss(self, node: int, loss: float) -> None:
        """Radio trouble at one node (1.0 = silent in both directions, e.g. agent power loss)."""
        self._node_loss[node] = min(1.0, max(0.0, loss))

    def tap(self, callback: Callable[[int, bytes], None]) -> None:
        """See every frame sent (an eavesdropper for replay scenarios, a capture for logs)."""
        self._taps.append(callback)

    def inject(self, data: bytes, to: Iterable[int] | None = None, delay_s: float = 0.0) -> None:
        """Put a frame on the air that no companion sent (forged or replayed), lossless."""
        self.stats.injected += 1
        for dst in sorted(self._nodes if to is None else to):
            self._push(self.clock() + delay_s, dst, data)

    def distance(self, a: int, b: int) -> float:
        pa, pb = self._pos.get(a), self._pos.get(b)
        return math.dist(pa, pb) if pa is not None and pb is not None else 0.0

    def _push(self, t: float, dst: int, data: bytes) -> None:
        heapq.heappush(self._queue, (t, self._seq, dst, data))
        self._seq += 1

    def _broadcast(self, src: int, data: bytes) -> None:
        self.stats.sent += 1
        for cb in self._taps:
            cb(src, data)
        now = self.clock()
        src_loss = self._node_loss.get(src, 0.0)
        for dst in sorted(self._nodes):
            if dst == src:
                continue
            p_link, delay = self.link_model(self.distance(src, dst))
            keep = (1 - p_link) * (1 - self.extra_loss) * (1 - src_loss) * (1 - self._node_loss.get(dst, 0.0))
            if keep < 1.0 and self.rng.random() >= keep:
                self.stats.dropped += 1
                continue
            self._push(now + delay, dst, data)

    def _collect(self, node: int) -> list[bytes]:
        now = self.clock()
        while self._queue and self._queue[0][0] <= now:
            t, _, dst, data = heapq.heappop(self._queue)
            link = self._nodes.get(dst)
            if link is not None:
                link._inbox.append(data)
                self._heard[dst] = t
                self.stats.delivered += 1
        out = self._nodes[node]._inbox if node in self._nodes else []
        if node in self._nodes:
            self._nodes[node]._inbox = []
        return out


class PeriodMesh:
    """The lockstep world's medium when agents step in workers (swarm_sitl.world, docs/lockstep.md).

    Same radio model as `LockstepMesh`, driven at the mesh-period boundary instead of at each send:
    the world hands it, in one fixed order, what every agent put on the air during the period
    (`broadcast`, `inject`, `set_node_loss`, `set_position`), then asks `deliver(cutoff)` for every frame
    due by the first tick of the next period, in (delivery time, push order). Loss draws come from the
    seeded Generator in that fixed order, so the result does not depend on which worker ran whom."""

    def __init__(self, rng: np.random.Generator, nodes: int, link_model: LinkModel | None = None,
                 extra_loss: float = 0.0) -> None:
        if not 0.0 <= extra_loss <= 1.0:
            raise ValueError(f"extra_loss {extra_loss} outside 0..1")
        self.rng = rng
        self.nodes = list(range(nodes))
        self.link_model: LinkModel = link_model or ideal_link
        self.extra_loss = extra_loss
        self.stats = MeshStats()
        self._pos: list[Vec3 | None] = [None] * nodes
        self._node_loss = [0.0] * nodes
        self._queue: list[tuple[float, int, int, bytes]] = []
        self._seq = 0

    def set_position(self, node: int, pos_ned: Vec3) -> None:
        self._pos[node] = pos_ned

    def set_node_loss(self, node: int, loss: float) -> None:
        self._node_loss[node] = min(1.0, max(0.0, loss))

    def _push(self, t: float, dst: int, data: bytes) -> None:
        heapq.heappush(self._queue, (t, self._seq, dst, data))
        self._seq += 1

    def inject(self, t: float, data: bytes, to: Iterable[int] | None = None, delay_s: float = 0.0) -> None:
        """A frame no companion sent (forged, replayed), put on the air at `t`, lossless."""
        self.stats.injected += 1
        for dst in sorted(self.nodes if to is None else to):
            self._push(t + delay_s, dst, data)

    def broadcast(self, t: float, src: int, data: bytes) -> None:
        """A companion's frame sent at `t`: one loss draw per receiver whose link can lose it."""
        self.stats.sent += 1
        src_loss = self._node_loss[src]
        ps = self._pos[src]
        model, extra, rng = self.link_model, self.extra_loss, self.rng
        for dst in self.nodes:
            if dst == src:
                continue
            pd = self._pos[dst]
            p_link, delay = model(math.dist(ps, pd) if ps is not None and pd is not None else 0.0)
            keep = (1 - p_link) * (1 - extra) * (1 - src_loss) * (1 - self._node_loss[dst])
            if keep < 1.0 and rng.random() >= keep:
                self.stats.dropped += 1
                continue
            self._push(t + delay, dst, data)

    def deliver(self, cutoff: float) -> list[tuple[int, float, bytes]]:
        """Every (receiver, delivery time, frame) due at `cutoff`, in delivery order."""
        out: list[tuple[int, float, bytes]] = []
        q = self._queue
        while q and q[0][0] <= cutoff:
            t, _, dst, data = heapq.heappop(q)
            out.append((dst, t, data))
        self.stats.delivered += len(out)
        return out


class MeshLink:
    """One node's end of a LockstepMesh (a sitl_core `Link`)."""

    def __init__(self, mesh: LockstepMesh, node: int) -> None:
        self.mesh = mesh
        self.node = node
        self._inbox: list[bytes] = []
        self.closed = False

    def send(self, data: bytes) -> None:
        if not self.closed:
            self.mesh._broadcast(self.node, bytes(data))

    def recv(self) -> list[bytes]:
        return [] if self.closed else self.mesh._collect(self.node)

    def close(self) -> None:
        self.closed = True
        self.mesh.detach(self.node)


class UdpMeshLink(UdpSocketLink):
    """Real-time mesh without a hub: bind host:port, unicast each frame to every peer (host, port).

    Only loopback unless `allow_remote` (or SWARM_SITL_ALLOW_REMOTE=1, e.g. on a docker network where
    each agent has its own address): nothing leaves the host by accident."""

    def __init__(self, port: int, peers: Iterable[int | tuple[str, int]], host: str = "127.0.0.1",
                 allow_remote: bool | None = None) -> None:
        if allow_remote is None:
            allow_remote = os.environ.get("SWARM_SITL_ALLOW_REMOTE", "") == "1"
        plist = [(host if host not in ("0.0.0.0", "::") else "127.0.0.1", p) if isinstance(p, int) else p
                 for p in peers]
        for h in [host] + [h for h, _ in plist]:
            if not allow_remote and not _is_loopback(h):
                raise LinkError(f"mesh host {h}: not loopback; set SWARM_SITL_ALLOW_REMOTE=1 to use a network")
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind((host, port))  # no SO_REUSEADDR: no second process may share this agent's mesh port
        me = sock.getsockname()[1]
        peer_addrs = [(socket.gethostbyname(h), p) for h, p in plist if not (p == me and _is_loopback(h))]
        super().__init__(sock, peer_addrs, learn_peers=False)


def parse_peers(text: str) -> list[int | tuple[str, int]]:
    """"14601,14602" (ports on the bind host) or "host:port,host:port"."""
    out: list[int | tuple[str, int]] = []
    for item in (x.strip() for x in text.split(",")):
        if not item:
            continue
        if ":" in item:
            h, _, p = item.rpartition(":")
            out.append((h, int(p)))
        else:
            out.append(int(item))
    return out


def open_mesh_link(url: str) -> UdpMeshLink | UdpLink:
    """`udp://127.0.0.1:PORT?peers=P1,P2,...` or `...?peers=HOST:PORT,...` (peer-to-peer), or
    `hub://127.0.0.1:PORT` (every frame to a Mesh Hub, which relays it through the radio model)."""
    parts = urlsplit(url)
    if parts.hostname is None or parts.port is None:
        raise LinkError(f"mesh URL {url!r}: expected udp://HOST:PORT?peers=... or hub://HOST:PORT")
    if parts.scheme == "udp":
        peers = parse_peers(",".join(parse_qs(parts.query).get("peers", [])))
        return UdpMeshLink(parts.port, peers, parts.hostname)
    if parts.scheme == "hub":
        return UdpLink(f"udpout://{parts.hostname}:{parts.port}")
    raise LinkError(f"mesh URL {url!r}: scheme must be udp or hub")
