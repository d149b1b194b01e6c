"""Datagram links: the one transport seam every MAVLink path goes through.

A link moves whole datagrams (one or more MAVLink frames each). Two implementations share one
interface so that the same component runs in both modes (DESIGN §3):

- `MemoryLink` pairs for lockstep: in-process, deterministic, no sockets;
- `UdpLink` for real time: a real UDP socket on loopback, PX4/MAVSDK URL conventions:
  `udpin://HOST:PORT` binds and answers whoever wrote last (like a GCS), `udpout://HOST:PORT` sends
  to a fixed peer from an ephemeral (or given) local port (like PX4 SITL towards 14550/14540+i).

Endpoints are URLs (MAVSDK style). Non-loopback hosts are refused unless explicitly allowed, since on
this project nothing may leave the host by accident (a docker network opts in with allow_remote).
A udpout link binds the loopback when its destination is loopback and the wildcard otherwise (a
socket bound to 127.0.0.1 cannot send to another host or container: EINVAL); either way it sends
only to the destination of its URL.

Send failures are counted (`send_errors`, `last_send_error`) and the first one of a link is logged
(logger ``sitl_core.links``, WARNING, with the destination and errno), so a link that never delivers
is not silent.
"""

from __future__ import annotations

import argparse
import errno
import ipaddress
import logging
import os
import socket
from collections import deque
from typing import Protocol
from urllib.parse import urlsplit

from swarm_proto.errors import UserError

log = logging.getLogger(__name__)


class LinkError(UserError):
    """A link URL that cannot be opened, with what to do about it."""


class Link(Protocol):
    def send(self, data: bytes) -> None: ...

    def recv(self) -> list[bytes]:
        """Every datagram that arrived since the last call, oldest first; never blocks."""
        ...

    def close(self) -> None: ...


class MemoryLink:
    """One end of an in-process datagram pipe. Create ends with `memory_pair()`."""

    def __init__(self) -> None:
        self._inbox: deque[bytes] = deque()
        self.peer: MemoryLink | None = None
        self.closed = False
        self.sent = 0

    def send(self, data: bytes) -> None:
        if self.closed or self.peer is None or self.peer.closed:
            return
        self.sent += 1
        self.peer._inbox.append(bytes(data))

    def recv(self) -> list[bytes]:
        out = list(self._inbox)
        self._inbox.clear()
        return out

    def close(self) -> None:
        self.closed = True
        self._inbox.clear()


def memory_pair() -> tuple[MemoryLink, MemoryLink]:
    a, b = MemoryLink(), MemoryLink()
    a.peer, b.peer = b, a
    return a, b


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def host_port_arg(text: str) -> tuple[str, int]:
    """An argparse `type`: "HOST:PORT" strictly (a host, a port 1..65535), else a one-line error naming it."""
    host, _, port = text.strip().rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"{text.strip()!r}: expected HOST:PORT")
    return host, int(port)


def udpout_bind_host(dest_host: str, family: int = socket.AF_INET) -> str:
    """Local address a udpout socket binds for destination `dest_host` (an IP address): the loopback
    for a loopback destination (it is then unreachable from elsewhere), else the wildcard, since a
    socket bound to the loopback cannot send off it (EINVAL)."""
    if family == socket.AF_INET6:
        return "::1" if _is_loopback(dest_host) else "::"
    return "127.0.0.1" if _is_loopback(dest_host) else "0.0.0.0"


class UdpSocketLink:
    """A non-blocking UDP socket as a Link: sends each datagram to every peer in `peers`; with
    `learn_peers` (udpin), a new sender becomes a peer, so replies reach whoever wrote last."""

    MAX_DRAIN = 512  # datagrams per recv() call, so one flood cannot starve a control loop

    def __init__(self, sock: socket.socket, peers: list[tuple[str, int]], learn_peers: bool) -> None:
        sock.setblocking(False)
        self._sock = sock
        self.peers = peers
        self._learn = learn_peers
        self.sent = 0
        self.send_errors = 0
        self._last_send_error: str | None = None
        self._only_from: set[tuple[str, int]] | None = None  # drop datagrams from anyone else
        self._pin_first = False  # udpin: the first sender becomes the only peer (a wired port)
        self.foreign = 0  # datagrams dropped because they came from anyone but the peer(s) allowed
        self.name = "udp link"  # shown in the send-failure warning; UdpLink uses its URL

    @property
    def local_port(self) -> int:
        return int(self._sock.getsockname()[1])

    @property
    def local_address(self) -> tuple[str, int]:
        """The address the socket is bound to (host, port)."""
        addr = self._sock.getsockname()
        return str(addr[0]), int(addr[1])

    @property
    def last_send_error(self) -> str | None:
        """The most recent failed send as "HOST:PORT: [Errno N] reason" (None while every send went out)."""
        return self._last_send_error

    @property
    def stats(self) -> dict[str, object]:
        """What a process can report about this link: datagrams sent, sends that failed, the last failure."""
        return {"sent": self.sent, "send_errors": self.send_errors, "last_send_error": self._last_send_error}

    def send(self, data: bytes) -> None:
        for peer in self.peers:
            try:
                self._sock.sendto(data, peer)
                self.sent += 1
            except OSError as exc:
                # Counted, never raised: a control loop must not stop because one peer is unreachable.
                self.send_errors += 1
                code = errno.errorcode.get(exc.errno or 0, str(exc.errno))
                self._last_send_error = f"{peer[0]}:{peer[1]}: [{code}] {exc.strerror or exc}"
                if self.send_errors == 1:
                    log.warning(
                        "%s: send to %s:%s from %s failed: %s (errno %s); further failures are only counted "
                        "(send_errors)", self.name, peer[0], peer[1], self._bound(), exc.strerror or exc, code,
                    )  # fmt: skip

    def _bound(self) -> str:
        try:
            host, port = self.local_address
        except OSError:
            return "?"
        return f"{host}:{port}"

    def recv(self) -> list[bytes]:
        out: list[bytes] = []
        for _ in range(self.MAX_DRAIN):
            try:
                data, addr = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                continue  # ICMP error from an earlier send; the next datagram may be fine
            if self._only_from is not None and (addr[0], addr[1]) not in self._only_from:
                self.foreign += 1
                continue
            if self._learn:
                peer = (addr[0], addr[1])
                if self._pin_first:
                    self._only_from = {peer}
                if peer not in self.peers:
                    self.peers.append(peer)
                    del self.peers[:-8]  # answer at most the 8 most recent clients
            out.append(data)
        return out

    def fileno(self) -> int:
        return self._sock.fileno()

    def close(self) -> None:
        self._sock.close()


class UdpLink(UdpSocketLink):
    """A UDP link from a URL: udpin binds and answers whoever wrote last, udpout sends to a fixed peer."""

    def __init__(self, url: str, allow_remote: bool | None = None, local_port: int = 0, pin_first: bool = False) -> None:
        """`pin_first` (udpin only): the first sender is the one peer for good, as on a wire; datagrams
        from any other address are dropped and counted (`foreign`)."""
        parts = urlsplit(url)
        if parts.scheme not in ("udpin", "udpout") or parts.hostname is None or parts.port is None:
            raise LinkError(f"link URL {url!r}: expected udpin://HOST:PORT or udpout://HOST:PORT")
        if allow_remote is None:
            allow_remote = os.environ.get("SWARM_SITL_ALLOW_REMOTE", "") == "1"
        host = parts.hostname
        if not allow_remote and not _is_loopback(host):
            raise LinkError(
                f"link URL {url!r}: {host} is not loopback; set SWARM_SITL_ALLOW_REMOTE=1 to send off-host"
            )
        self.url = url
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        addr = socket.getaddrinfo(host, parts.port, family, socket.SOCK_DGRAM)[0][4]
        dest = (str(addr[0]), int(addr[1]))
        if not allow_remote and not _is_loopback(dest[0]):  # e.g. "localhost" resolving elsewhere
            raise LinkError(f"link URL {url!r}: {host} resolves to {dest[0]}, not loopback")
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            if parts.scheme == "udpin":
                # No SO_REUSEADDR: with it a second local process could bind the same port and be handed
                # the datagrams meant for this one (a UDP port has no TIME_WAIT to wait out anyway).
                sock.bind(addr)
            else:
                sock.bind((udpout_bind_host(dest[0], family), local_port))
        except OSError:
            sock.close()
            raise
        super().__init__(sock, [] if parts.scheme == "udpin" else [dest], learn_peers=parts.scheme == "udpin")
        self._pin_first = pin_first and parts.scheme == "udpin"
        self.name = url
        if parts.scheme == "udpout":
            # Listen only to the peer we send to. Off the host the socket is bound to the wildcard and so
            # reachable from the network; on the loopback any local process can write to its port (and the
            # OS picks that port from the ephemeral range, where another link's fixed destination may lie:
            # a vehicle's unsigned API stream once landed on a signed link that way). Dropped and counted.
            self._only_from = {dest}


def open_link(url: str, allow_remote: bool | None = None) -> UdpLink:
    """Open a real-time link from a URL (`udpin://127.0.0.1:14540`, `udpout://127.0.0.1:14550`)."""
    return UdpLink(url, allow_remote=allow_remote)
