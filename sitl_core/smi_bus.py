"""SMI transports: a python-can bus chosen by URL, plus an optional capture file.

URLs (python-can interface in brackets):
- ``virtual://<channel>`` [virtual]: in-process, for lockstep; every node of an agent opens the same
  channel (e.g. ``virtual://agent0``).
- ``local://<channel>`` [sitl_core.localbus.LocalBus]: the same in one thread, without virtual's
  per-receiver deep copies (5-10x cheaper per frame); the lockstep world's choice.
- ``udpmc://[ff11:…]:PORT`` [udp_multicast]: between processes on one host. The group must be IPv6
  *interface-local* (scope nibble 1, ff11::/16): the kernel loops it back and never transmits it.
  ``udpmc://`` alone means `DEFAULT_GROUP` on port ``DEFAULT_PORT + agent_id``. Any other scope and any
  IPv4 group is refused unless ``allow_wider_scope=True`` (python-can's own default, ff15::, is site-local
  and would reach the LAN). udp_multicast drops frames in bursts: the SMI protocol tolerates loss.
- ``socketcan://<ifname>`` [socketcan]: vcan/can where the kernel has AF_CAN; otherwise a typed error.

`SmiBus` adds what every node needs on top of python-can: non-blocking bounded drain, dropping the
node's own frames (udp_multicast loops them back), and a capture writer (`can.Logger`: .blf, .asc, .log)
recording every frame sent and received, decodable with `smi.dbc`.
"""

from __future__ import annotations

import contextlib
import ipaddress
import socket
from typing import Any
from urllib.parse import parse_qs, urlsplit

import can

from sitl_core.localbus import LocalBus
from swarm_proto.errors import SmiBackendUnavailable, SmiConfigError

DEFAULT_GROUP = "ff11:7079:7468:6f6e:6465:6d6f:6d63:6173"  # python-can's group, interface-local scope
DEFAULT_PORT = 43200
MAX_DRAIN = 1024  # frames per poll: bounds the work a flood can cause in one FMU tick
UDP_RCVBUF = 1 << 20  # python-can leaves the kernel default (~200 kB), which overflows on bursts


def check_multicast_group(group: str, allow_wider_scope: bool = False) -> str:
    """Return `group` if it is an IPv6 interface-local multicast address; raise SmiConfigError otherwise."""
    try:
        addr = ipaddress.ip_address(group)
    except ValueError:
        raise SmiConfigError(f"SMI multicast group {group!r} is not an IP address") from None
    if not addr.is_multicast:
        raise SmiConfigError(f"SMI group {group} is not a multicast address")
    if allow_wider_scope:
        return group
    if addr.version == 4:
        raise SmiConfigError(
            f"SMI group {group} is IPv4 multicast, which leaves the host; use an ff11:: group "
            "(or pass allow_wider_scope=True deliberately)"
        )
    scope = (int(addr) >> 112) & 0xF
    if scope != 1:
        raise SmiConfigError(
            f"SMI group {group} has multicast scope {scope:x}, not 1 (interface-local); frames could leave "
            "the host. Use e.g. udpmc://[" + DEFAULT_GROUP + "]:43200 or pass allow_wider_scope=True"
        )
    return group


class SmiBus:
    """One node's attachment to an SMI: send/drain raw CAN FD frames, optionally captured to a file."""

    def __init__(self, bus: can.BusABC, url: str, capture: str | None = None) -> None:
        self.bus = bus
        self.url = url
        self._writer: can.Listener | None = can.Logger(capture) if capture else None
        # A .log capture is written line by line here (python-can's writer costs ~4x more per frame);
        # same bytes as can.CanutilsLogWriter for the frames SMI nodes send, the rest goes through it.
        self._log_line = None
        if isinstance(self._writer, can.CanutilsLogWriter):
            ch = self._writer.channel
            self._log_channel = f"can{ch}" if isinstance(ch, int) or (isinstance(ch, str) and ch.isdigit()) else ch
            self._log_line = self._writer.file.write
        self.own_ids: set[int] = set()
        self.sent = 0
        self.received = 0
        self.dropped_own = 0
        self.send_errors = 0
        self._closed = False

    def send(self, frame_id: int, data: bytes, now: float = 0.0) -> bool:
        # can.Message(timestamp=now, arbitration_id=frame_id, is_extended_id=False, data=data, is_fd=True,
        # is_rx=False), positionally (keywords cost a third of the call); dlc None = len(data)
        msg = can.Message(now, frame_id, False, False, False, None, None, data, True, False)
        self.own_ids.add(frame_id)
        try:
            self.bus.send(msg)
        except can.CanError:
            self.send_errors += 1  # a full queue or a dead socket must not stop the FMU loop
            return False
        self.sent += 1
        if self._writer is not None:
            self._capture(msg)
        return True

    def _capture(self, msg: can.Message) -> None:
        w = self._writer
        assert w is not None
        if self._log_line is None or msg.channel is not None or msg.is_extended_id or msg.is_error_frame \
                or msg.is_remote_frame or not msg.is_fd or msg.bitrate_switch or msg.error_state_indicator:
            w.on_message_received(msg)
            return
        first = w.last_timestamp  # type: ignore[attr-defined]  # CanutilsLogWriter: the first frame's time
        if first is None:
            first = w.last_timestamp = msg.timestamp or 0.0  # type: ignore[attr-defined]
        ts = msg.timestamp if msg.timestamp is not None and msg.timestamp >= first else first
        rx = " R\n" if msg.is_rx else " T\n"
        self._log_line(f"({ts:f}) {self._log_channel} {msg.arbitration_id:03X}##0{msg.data.hex().upper()}{rx}")

    def accept_only(self, drop: frozenset[int]) -> bool:
        """Set an acceptance filter dropping these frame ids before they are queued, where the bus has
        one (local://) and nothing is captured here (a capture records every frame received); True if set."""
        if isinstance(self.bus, LocalBus) and self._writer is None:
            self.bus.set_acceptance(drop)
            return True
        return False

    @property
    def filtered(self) -> int:
        """Frames the acceptance filter kept from this node (see accept_only)."""
        return self.bus.filtered if isinstance(self.bus, LocalBus) else 0

    def drain(self, max_frames: int = MAX_DRAIN) -> list[can.Message]:
        """Every frame waiting (at most `max_frames`), oldest first; never blocks."""
        if isinstance(self.bus, LocalBus) and not self.bus.filters:
            frames = self.bus.drain_nowait(max_frames)
            if self._writer is None or not frames:
                return frames  # own frames are never looped back there
            return self._drained(frames)
        out: list[can.Message] = []
        recv = self.bus.recv
        for _ in range(max_frames):
            msg = recv(0.0)
            if msg is None:
                break
            if msg.arbitration_id in self.own_ids:
                self.dropped_own += 1  # our own frame looped back (udp_multicast)
                continue
            self.received += 1
            if self._writer is not None:
                self._capture(msg)
            out.append(msg)
        return out

    def _drained(self, frames: list[can.Message]) -> list[can.Message]:
        """The capture side of a LocalBus drain: what the recv() loop above does per frame."""
        out: list[can.Message] = []
        own = self.own_ids
        for msg in frames:
            if msg.arbitration_id in own:
                self.dropped_own += 1
                continue
            self.received += 1
            self._capture(msg)
            out.append(msg)
        return out

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._writer is not None:
            self._writer.stop()
        self.bus.shutdown()

    def __enter__(self) -> SmiBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _open_udpmc(host: str | None, port: int | None, agent_id: int, allow_wider_scope: bool) -> can.BusABC:
    group = check_multicast_group(host or DEFAULT_GROUP, allow_wider_scope)
    port = port if port is not None else DEFAULT_PORT + agent_id
    bus = can.Bus(interface="udp_multicast", channel=group, port=port, hop_limit=1, fd=True)
    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    if isinstance(sock, socket.socket):
        # The kernel caps it at rmem_max; the default still works, with more loss.
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RCVBUF)
    return bus


def _open_socketcan(ifname: str) -> can.BusABC:
    if not hasattr(socket, "AF_CAN"):
        raise SmiBackendUnavailable("socketcan: this Python/OS has no AF_CAN; use udpmc:// or virtual://")
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as exc:
        raise SmiBackendUnavailable(
            f"socketcan: the kernel refuses CAN sockets ({exc.strerror}); load vcan (modprobe vcan) or use "
            "udpmc:// between processes"
        ) from None
    try:
        return can.Bus(interface="socketcan", channel=ifname, fd=True)
    except (OSError, can.CanError) as exc:
        raise SmiBackendUnavailable(f"socketcan://{ifname}: {exc}; create it with `ip link add dev {ifname} type vcan`") from None


def open_smi_bus(
    url: str, agent_id: int = 0, *, allow_wider_scope: bool = False, capture: str | None = None, **kw: Any
) -> SmiBus:
    """Open an SMI bus from a URL (see module doc). `capture`: a .blf/.asc/.log path to record frames."""
    parts = urlsplit(url)
    query = {k: v[-1] for k, v in parse_qs(parts.query).items()}
    allow_wider_scope = allow_wider_scope or query.get("allow_wider_scope") == "1"
    scheme = parts.scheme
    if scheme == "virtual":
        channel = (parts.netloc + parts.path).strip("/") or f"agent{agent_id}"
        bus: can.BusABC = can.Bus(
            interface="virtual", channel=channel, receive_own_messages=False, preserve_timestamps=True, **kw
        )
    elif scheme == "local":
        bus = LocalBus(channel=(parts.netloc + parts.path).strip("/") or f"agent{agent_id}")
    elif scheme == "udpmc":
        try:
            port = parts.port
        except ValueError:
            raise SmiConfigError(f"SMI URL {url!r}: bad port") from None
        bus = _open_udpmc(parts.hostname, port, agent_id, allow_wider_scope)
    elif scheme == "socketcan":
        bus = _open_socketcan(parts.netloc or "vcan0")
    else:
        raise SmiConfigError(f"SMI URL {url!r}: expected virtual://CHANNEL, local://CHANNEL, udpmc://[ff11::…]:PORT or socketcan://IF")
    return SmiBus(bus, url, capture=capture)
