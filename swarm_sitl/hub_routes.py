"""The launcher binds each agent's radio address at the Mesh Hub (trust boundaries, docs/realtime.md).

Every companion holds the swarm key, so the hub cannot tell agent Y's signed frames from a forger's that
signs in Y's name with newer timestamps from a second socket on the host. The launcher can: it started
agent i's vehicle (sim_bridge), whose radio (`--radio`, sim_bridge.radio_port) is what transmits agent
i's mesh frames to the hub, from a socket the vehicle bound itself (an ephemeral loopback port). The
launcher reads that process's own UDP sockets from the kernel (`/proc/PID/fd`, `/proc/PID/net/udp`) and
tells the hub over its control channel (companion.mesh_hub control "bind", under the launcher's
hub-control key, which no companion holds) that those addresses are agent i's radio; the hub, started
with `--bound-routes`, learns agent i's route from nothing else.

What is bound: the vehicle's loopback sockets on ports the run does not fix (its udpout links: the radio's
air socket, the GCS and API links, none of which another process can bind while the vehicle holds them;
the fixed udpin ports are left out: they never transmit to the hub, and the radio's listening port
takes datagrams from its own companion only, sim_bridge.radio_port). All of them are the vehicle's own, so binding the few that never talk to the hub gives nobody
else a voice. A vehicle that exits is bound to nothing (its ports are free for anyone again); one that
is started again (a new pid) is bound anew once its sockets exist. Each binding is resent until the hub
answers it ("bound"), at most `MAX_TRIES` times per binding.
"""

from __future__ import annotations

import contextlib
import os
import socket
import struct
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from companion.mesh_hub import CONTROL_MAGIC, control_body, control_datagram, valid_control_tag

Addr = tuple[str, int]
MAX_TRIES = 50  # per binding; the launcher's housekeeping retries every 0.1 s


def udp_addresses(pid: int, proc: Path = Path("/proc")) -> list[Addr]:
    """The IPv4 (host, port) every UDP socket of process `pid` is bound to, from the kernel's tables
    (empty if the process is gone or not ours). Unbound sockets (port 0) are left out."""
    try:
        inodes = set()
        for fd in (proc / str(pid) / "fd").iterdir():
            with contextlib.suppress(OSError):
                target = os.readlink(fd)
                if target.startswith("socket:["):
                    inodes.add(target[8:-1])
        table = (proc / str(pid) / "net" / "udp").read_text().splitlines()[1:]
    except OSError:
        return []
    out = []
    for line in table:
        f = line.split()
        if len(f) < 10 or f[9] not in inodes:
            continue
        host_hex, port_hex = f[1].split(":")
        port = int(port_hex, 16)
        if port:
            out.append((socket.inet_ntoa(struct.pack("=I", int(host_hex, 16))), port))
    return sorted(out)


def radio_addresses(pid: int, fixed_ports: Iterable[int]) -> list[Addr]:
    """Agent's radio addresses as the hub will see them: the vehicle's loopback sockets on ports the
    run does not fix (module doc)."""
    fixed = set(fixed_ports)
    return [a for a in udp_addresses(pid) if a[0] == "127.0.0.1" and a[1] not in fixed]


class RouteBinder:
    """The launcher's bindings at the hub: `step()` from the launcher's housekeeping (and until every agent is
    bound before the companions speak). `vehicle_pid(i)`: agent i's vehicle process, None once it exited;
    `on_bound(i, addrs, acked)`: the hub confirmed agent i's binding (acked), or never answered (MAX_TRIES)."""

    def __init__(self, hub_port: int, control_key: bytes, agents: int, vehicle_pid: Callable[[int], int | None],
                 fixed_ports: Callable[[int], Iterable[int]], mesh_sysid: Callable[[int], int],
                 on_bound: Callable[[int, list[Addr], bool], None]) -> None:
        self.hub = ("127.0.0.1", hub_port)
        self.key = control_key
        self.agents = agents
        self.vehicle_pid = vehicle_pid
        self.fixed_ports = fixed_ports
        self.mesh_sysid = mesh_sysid
        self.on_bound = on_bound
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.bound_pid: dict[int, int | None] = {}  # agent -> the vehicle pid its binding is for (None: exited)
        self.pending: dict[int, tuple[int | None, list[Addr], int, int]] = {}  # agent -> (pid, addrs, n, tries)
        self.addrs: dict[int, list[Addr]] = {}  # agent -> what the hub confirmed
        self.gave_up: set[int] = set()

    def all_bound(self) -> bool:
        return not self.pending and len(self.bound_pid) == self.agents

    def step(self) -> None:
        self._read_answers()
        for i in range(self.agents):
            pid = self.vehicle_pid(i)
            if i in self.gave_up or (i not in self.pending and self.bound_pid.get(i, -1) == pid):
                continue
            addrs = [] if pid is None else radio_addresses(pid, self.fixed_ports(i))
            if pid is not None and not addrs:
                continue  # started, its radio not bound yet: next step
            _, _, _, tries = self.pending.get(i, (pid, addrs, 0, 0))
            if tries >= MAX_TRIES:
                self.gave_up.add(i)  # the hub never answered: agent i has no route (fail closed), said once
                self.pending.pop(i, None)
                self.on_bound(i, addrs, False)
                continue
            n = time.time_ns()
            self.pending[i] = (pid, addrs, n, tries + 1)
            with contextlib.suppress(OSError):  # the hub not up yet: the next step resends
                self.sock.sendto(control_datagram(self.key, {"op": "bind", "sysid": self.mesh_sysid(i),
                                                             "addrs": [list(a) for a in addrs], "n": n}), self.hub)

    def _read_answers(self) -> None:
        for _ in range(256):
            try:
                data, _ = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue
            body = _answer(self.key, data)
            if body is None:
                continue
            for i, (pid, addrs, n, _) in list(self.pending.items()):
                if body.get("n") == n and body.get("sysid") == self.mesh_sysid(i):
                    del self.pending[i]
                    self.bound_pid[i] = pid
                    self.addrs[i] = addrs
                    self.on_bound(i, addrs, True)

    def close(self) -> None:
        self.sock.close()


def _answer(key: bytes, data: bytes) -> dict[str, Any] | None:
    """The hub's "bound" answer, authenticated with the control key, else None."""
    if not data.startswith(CONTROL_MAGIC) or not valid_control_tag(key, data):
        return None
    body = control_body(data)
    return body if isinstance(body, dict) and body.get("op") == "bound" else None
