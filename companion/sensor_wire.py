"""The proximity sensor's wire to the companion in real time: one datagram per scan on a loopback port.

On a real drone the radar / camera ring is wired to the companion computer; in real time the launcher
plays the sensor (`swarm_sitl.sensor_feed`: the same `ProximitySensor` as lockstep, on the vehicles'
telemetry as ground truth) and sends each scan, once it has come through the sensor's latency, to the
companion's `--sensor-port` on 127.0.0.1 (under compose the world service does, over the compose bridge
network to the port on the agent's container interface). The reactive layer (`companion.odcas`) takes only this.

A datagram, little-endian, nothing else in it:

    header   "PXS1"  seq u32  age_s f64  n u16            (18 bytes)
    contact  track u32  rel n, e, up f64 x3  vel n, e, up f64 x3   (52 bytes, n times)

`age_s` is how old the scan is when it is sent (simulated seconds: at least the sensor's latency), so
the companion puts the scan on its own clock (`scan_t = now - age - time queued`) and no two processes
have to agree on an absolute time. `decode` is strict: a datagram that is short, long, of another
magic, with more than MAX_CONTACTS contacts, a non-finite or out-of-range number or a track id 0 is
refused whole (`SensorWireError`), never half-used. `SensorPort` receives on the socket, bounded per
step, and counts what it refused; it never raises on what arrives.
"""

from __future__ import annotations

import math
import platform
import socket
import struct
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from companion.odcas import Contact
from swarm_proto.errors import SwarmError

MAGIC = b"PXS1"
HEADER = struct.Struct("<4sIdH")
CONTACT = struct.Struct("<I6d")
MAX_CONTACTS = 32  # a real time swarm has at most 10 agents; more contacts than this is not a scan
MAX_AGE_S = 5.0  # older than any latency the sensor model allows (2 s) plus a stalled sender
MAX_REL_M = 1000.0  # beyond the longest range (500 m) plus noise: not a detection
MAX_VEL_MS = 100.0
MAX_DATAGRAM = HEADER.size + MAX_CONTACTS * CONTACT.size
MAX_DRAIN = 64  # datagrams read per step: a flood cannot hold the companion's loop
# Linux: the kernel stamps each datagram. CPython's socket module does not export the constant there; its
# value is asm-generic's 29 (SO_TIMESTAMP_OLD: a struct timeval, 16 bytes on 64 bits) on these machines.
_LINUX_SO_TIMESTAMP = 29 if sys.platform == "linux" and platform.machine() in ("x86_64", "aarch64") else None
SO_TIMESTAMP: int | None = getattr(socket, "SO_TIMESTAMP", _LINUX_SO_TIMESTAMP)


class SensorWireError(SwarmError, ValueError):
    """A sensor datagram that is not a scan (refused whole); `kind` names the check it failed."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


@dataclass(frozen=True)
class Scan:
    seq: int
    age_s: float
    contacts: tuple[Contact, ...]


def encode(seq: int, age_s: float, contacts: list[Contact] | tuple[Contact, ...]) -> bytes:
    if len(contacts) > MAX_CONTACTS:
        raise SensorWireError("count", f"{len(contacts)} contacts: at most {MAX_CONTACTS} per scan")
    out = [HEADER.pack(MAGIC, seq & 0xFFFFFFFF, age_s, len(contacts))]
    out += [CONTACT.pack(c.track, *c.rel_pos, *c.vel) for c in contacts]
    return b"".join(out)


def decode(data: bytes) -> Scan:
    """The scan in `data`, or SensorWireError saying what is wrong with it."""
    if len(data) < HEADER.size:
        raise SensorWireError("short", f"{len(data)} bytes: shorter than the {HEADER.size}-byte header")
    magic, seq, age, n = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise SensorWireError("magic", f"magic {magic!r}, expected {MAGIC!r}")
    if n > MAX_CONTACTS:
        raise SensorWireError("count", f"{n} contacts: at most {MAX_CONTACTS}")
    if len(data) != HEADER.size + n * CONTACT.size:
        raise SensorWireError("length", f"{len(data)} bytes for {n} contacts, expected {HEADER.size + n * CONTACT.size}")
    if not (math.isfinite(age) and 0.0 <= age <= MAX_AGE_S):
        raise SensorWireError("age", f"age {age!r} s outside 0..{MAX_AGE_S:g}")
    contacts = []
    for k in range(n):
        track, *xs = CONTACT.unpack_from(data, HEADER.size + k * CONTACT.size)
        if track == 0:
            raise SensorWireError("track", f"contact {k}: track id 0")
        if not all(math.isfinite(x) for x in xs):
            raise SensorWireError("not_finite", f"contact {k} (track {track}): not finite")
        if max(abs(x) for x in xs[:3]) > MAX_REL_M or max(abs(x) for x in xs[3:]) > MAX_VEL_MS:
            raise SensorWireError("range", f"contact {k} (track {track}): out of range")
        contacts.append(Contact(track, (xs[0], xs[1], xs[2]), (xs[3], xs[4], xs[5])))
    return Scan(seq, age, tuple(contacts))


@dataclass
class FeedStats:
    received: int = 0  # datagrams read
    scans: int = 0  # scans handed to the layer
    refused: int = 0  # datagrams decode() refused
    stale: int = 0  # good scans not newer than the one the layer has (reordered, repeated)
    reasons: dict[str, int] = field(default_factory=dict)  # refusals by SensorWireError.kind


class SensorPort:
    """The companion's end of the wire: a UDP socket on `host`:`port` (127.0.0.1 unless under compose). `poll(now, speed)` reads what
    arrived (at most MAX_DRAIN datagrams) and returns the newest good scan as (scan_t, contacts) on the
    caller's clock, or None. The kernel's receive timestamp (SO_TIMESTAMP) says how long a datagram
    waited in the socket for the companion's step, which `scan_t` counts, so τ_OD is not shortened by it."""

    def __init__(self, port: int, host: str = "127.0.0.1", only_from: tuple[str, int] | None = None) -> None:
        """`only_from`: the sensor's own address (the launcher's feed socket); a datagram from any other
        address is refused whole and counted (reason `foreign`): another local process (a hostile peer's
        companion) can neither blind this layer nor feed it a false picture."""
        self.only_from = only_from
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.sock.setblocking(False)
        self._stamped = SO_TIMESTAMP is not None
        if SO_TIMESTAMP is not None:
            self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMP, 1)
        self.stats = FeedStats()
        self.scan_t = -math.inf
        self.last_refusal: str | None = None

    def poll(self, now: float, speed: float = 1.0) -> tuple[float, tuple[Contact, ...]] | None:
        best: tuple[float, tuple[Contact, ...]] | None = None
        for _ in range(MAX_DRAIN):
            try:
                data, anc, _, src = self.sock.recvmsg(MAX_DATAGRAM + 1, socket.CMSG_SPACE(16) if self._stamped else 0)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                continue  # e.g. a stray ICMP error: nothing to read from it
            self.stats.received += 1
            if self.only_from is not None and (src[0], src[1]) != self.only_from:
                self.stats.refused += 1
                self.last_refusal = f"from {src[0]}:{src[1]}, not the sensor's {self.only_from[0]}:{self.only_from[1]}"
                self.stats.reasons["foreign"] = self.stats.reasons.get("foreign", 0) + 1
                continue
            try:
                scan = decode(data)
            except SensorWireError as exc:
                self.stats.refused += 1
                self.last_refusal = str(exc)
                self.stats.reasons[exc.kind] = self.stats.reasons.get(exc.kind, 0) + 1
                continue
            scan_t = now - scan.age_s - _queued_s(anc) * speed
            if scan_t <= self.scan_t or (best is not None and scan_t <= best[0]):
                self.stats.stale += 1
                continue
            best = (scan_t, scan.contacts)
        if best is not None:
            self.scan_t = best[0]
            self.stats.scans += 1
        return best

    def close(self) -> None:
        self.sock.close()


def _queued_s(anc: list[tuple[int, int, bytes]]) -> float:
    """Wall seconds since the kernel received the datagram (0 without a timestamp). The one wall-clock
    read here is an interval against the kernel's own stamp, at the I/O edge; the layer gets `scan_t`."""
    for level, kind, data in anc:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMP and len(data) >= 16:
            sec, usec = struct.unpack_from("@ll", data)
            return max(0.0, time.time() - (sec + usec / 1e6))
    return 0.0


class SensorInput:
    """The companion process's end of the sensor: each step the newest scan goes to the SCM (`sense`, the
    reactive layer's only input); refusals are said as an event `odcas_sensor_refused`, at most once per
    REFUSAL_EVENT_S (a flood of bad datagrams cannot flood the event file), and counted in `report()`."""

    REFUSAL_EVENT_S = 1.0

    def __init__(self, port: SensorPort, sense: Callable[[float, list[Contact]], None],
                 emit: Callable[[float, str, dict[str, Any]], None], speed: float = 1.0) -> None:
        self.port, self.sense, self.emit, self.speed = port, sense, emit, speed
        self._said, self._said_t = 0, -math.inf

    def step(self, now: float) -> None:
        got = self.port.poll(now, self.speed)
        if got is not None:
            self.sense(got[0], list(got[1]))
        refused = self.port.stats.refused
        if refused > self._said and now - self._said_t >= self.REFUSAL_EVENT_S:
            self.emit(now, "odcas_sensor_refused", {"refused": refused - self._said, "total": refused,
                                               "reason": self.port.last_refusal})
            self._said, self._said_t = refused, now

    def report(self) -> dict[str, Any]:
        s = self.port.stats
        return {"received": s.received, "scans": s.scans, "refused": s.refused, "stale": s.stale,
                "refused_by_kind": dict(s.reasons)}

    def close(self) -> None:
        self.port.close()
