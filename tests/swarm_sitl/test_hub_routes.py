"""The launcher binds each agent's radio at the Mesh Hub (swarm_sitl.hub_routes): a real child process plays
the vehicle's radio (a udpout link to the hub, signing as agent B, and a fixed udpin port as the vehicle's
own links have); the launcher finds the radio's address from the kernel by the child's pid, the hub
confirms the binding, learns B's route from it, and forgets it when the child exits; a new child (a
restarted vehicle) is bound anew. Real sockets on 127.0.0.1, an in-process MeshHub polled by hand."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from companion.mesh_hub import MeshHub
from sitl_core import keys as keystore
from swarm_sitl.hub_routes import RouteBinder, radio_addresses, udp_addresses

ROOT = Path(__file__).resolve().parents[2]
RADIO = """
import sys, time
from companion.dialect import load_dialect
from sitl_core.links import UdpLink
from sitl_core.mav import MavEndpoint
air = UdpLink("udpout://127.0.0.1:" + sys.argv[1])
own = UdpLink("udpin://127.0.0.1:0")  # a fixed udpin port of the vehicle's (SO_REUSEADDR): never bound
print(air.local_port, own.local_port, flush=True)
ep = MavEndpoint(air, 2, 191, dialect=load_dialect(), key=bytes.fromhex(open(sys.argv[2]).read().strip()), clock=time.time)
end = time.monotonic() + 60
while time.monotonic() < end:
    ep.send(ep.mav.swarm_target_report_encode(int(time.time() * 1000) % 60000, 1.0, 2.0, 0.5, 9, 1))
    time.sleep(0.02)
"""


class Radio:
    def __init__(self, hub_port: int, key_file: Path) -> None:
        self.proc = subprocess.Popen([sys.executable, "-c", RADIO, str(hub_port), str(key_file)], cwd=ROOT,
                                     stdout=subprocess.PIPE, text=True, start_new_session=True)
        line = self.proc.stdout.readline() if self.proc.stdout is not None else ""
        self.air, self.own = (int(x) for x in line.split())

    def pid(self) -> int | None:
        return self.proc.pid if self.proc.poll() is None else None

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
        self.proc.wait(10)


@pytest.fixture
def keys(tmp_path: Path) -> Path:
    keystore.generate_keys(tmp_path / "keys", 2)
    return tmp_path / "keys"


def pump(hub: MeshHub, binder: RouteBinder, until: Callable[[], bool], rounds: int = 6000) -> bool:
    """Hub and binder polled until `until()`: at least `rounds` x 5 ms (30 s), for a radio process a loaded
    machine starves; it returns as soon as the condition holds."""
    for _ in range(rounds):
        hub.poll()
        binder.step()
        if until():
            return True
        time.sleep(0.005)
    return False


def test_udp_addresses_are_the_processes_own_bound_sockets() -> None:
    a, b, c = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(3))
    try:
        a.bind(("127.0.0.1", 0))
        b.bind(("127.0.0.2", 0))  # c is never bound: it has no address
        mine = udp_addresses(os.getpid())
        assert a.getsockname() in mine and b.getsockname() in mine
        assert radio_addresses(os.getpid(), [a.getsockname()[1]]) == [x for x in mine if x[0] == "127.0.0.1"
                                                                       and x != a.getsockname()]
        assert udp_addresses(2**22 + 7) == []  # no such process
    finally:
        for s in (a, b, c):
            s.close()


def test_the_launcher_binds_the_vehicles_radio_forgets_it_at_exit_and_binds_a_restarted_one(keys: Path) -> None:
    hub = MeshHub(0, lambda d: (0.0, 0.0), control_key=keystore.load(keys, "hub-control"),
                  swarm_key=keystore.load(keys, "swarm"), bound_routes=True)
    radios: list[Radio] = []
    said: list[tuple[int, list[Any], bool]] = []
    binder: RouteBinder | None = None
    try:
        radios.append(Radio(hub.port, keys / keystore.key_name("swarm")))
        binder = RouteBinder(hub.port, keystore.load(keys, "hub-control"), 1, lambda i: radios[-1].pid(),
                             lambda i: [radios[-1].own], lambda i: 2, lambda *a: said.append(a))
        b = binder
        assert pump(hub, b, lambda: b.all_bound() and hub.addr_of.get(2) == ("127.0.0.1", radios[0].air))
        assert said == [(0, [("127.0.0.1", radios[0].air)], True)]
        assert hub.bound[2] == frozenset({("127.0.0.1", radios[0].air)}) and hub.stats["unbound"] == 0
        radios[0].stop()  # the vehicle exits: its ports are anyone's now, so B is bound to nothing
        assert pump(hub, b, lambda: len(said) == 2)
        assert said[1] == (0, [], True) and hub.bound[2] == frozenset() and 2 not in hub.addr_of
        radios.append(Radio(hub.port, keys / keystore.key_name("swarm")))  # started again: a new pid, a new port
        assert pump(hub, b, lambda: hub.addr_of.get(2) == ("127.0.0.1", radios[1].air))
        assert said[2] == (0, [("127.0.0.1", radios[1].air)], True)
        assert hub.control_stats["bind"] == 3 and hub.stats["foreign"] == 0
    finally:
        for r in radios:
            r.stop()
        if binder is not None:
            binder.close()
        hub.close()


def test_a_hub_that_never_answers_leaves_the_agent_unbound_and_says_so_once(keys: Path) -> None:
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # a port nobody answers on
    silent.bind(("127.0.0.1", 0))
    radio = Radio(silent.getsockname()[1], keys / keystore.key_name("swarm"))
    said: list[Any] = []
    binder = RouteBinder(silent.getsockname()[1], keystore.load(keys, "hub-control"), 1, lambda i: radio.pid(),
                         lambda i: [radio.own], lambda i: 2, lambda *a: said.append(a))
    try:
        for _ in range(200):
            binder.step()
        assert said == [(0, [("127.0.0.1", radio.air)], False)] and not binder.all_bound()
    finally:
        radio.stop()
        binder.close()
        silent.close()
