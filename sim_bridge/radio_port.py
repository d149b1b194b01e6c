"""The vehicle's COM module as the companion's mesh modem (real time).

On the vehicle the companion reaches the swarm through the radio; the radio, not the companion, knows
when it last heard anything from the air. In lockstep the world reads that from the mesh medium
(`companion.mesh.LockstepMesh.radio_age`); in real time this port sits on the companion's mesh path:

    companion --hub://127.0.0.1:LISTEN--> RadioPort (vehicle process) --udp--> mesh hub (the air)

It forwards datagrams both ways unchanged (it holds no key and judges nothing, like a modem) and keeps
the time the last datagram arrived from the air, which the SMI node sends as LINK.HbAgeMs so that
C_comm's heartbeat timeout rests on the radio and not on the SCM's own report (issue 8). Bounded: at
most `max_frames` datagrams each way per poll; a burst beyond that is dropped and counted (`dropped`),
as a modem's buffer would. The first local writer is the companion for good: datagrams from any other
address are dropped and counted (`foreign`), as nothing but its own companion is wired to a modem.
"""

from __future__ import annotations

from sitl_core.links import UdpLink

MAX_FRAMES_PER_POLL = 256


class RadioPort:
    def __init__(self, listen: str, air: str, max_frames: int = MAX_FRAMES_PER_POLL) -> None:
        # The companion writes here; the first writer is its companion for good (the modem's wire), so
        # another local process can neither speak through this radio nor take its downlink (`foreign`).
        self.local = UdpLink(f"udpin://{listen}", pin_first=True)
        self.air = UdpLink(f"udpout://{air}")
        self.max_frames = max_frames
        self.last_rx: float | None = None
        self.up = 0
        self.down = 0
        self.dropped = 0

    def poll(self, now: float) -> None:
        out = self.local.recv()
        for d in out[: self.max_frames]:
            self.air.send(d)
        self.up += min(len(out), self.max_frames)
        heard = self.air.recv()
        self.dropped += max(0, len(out) - self.max_frames) + max(0, len(heard) - self.max_frames)
        heard = heard[: self.max_frames]
        for d in heard:
            self.local.send(d)
        if heard:
            self.last_rx = now
            self.down += len(heard)

    @property
    def foreign(self) -> int:
        """Datagrams from a local address other than its companion's, dropped."""
        return self.local.foreign

    def heartbeat_age(self, now: float) -> float | None:
        """Seconds since the radio last heard the air (None: never)."""
        return None if self.last_rx is None else max(0.0, now - self.last_rx)

    def close(self) -> None:
        self.local.close()
        self.air.close()
