"""The Mesh Hub learns routes and positions only from frames signed with the swarm key, an agent's radio
speaks for that agent only, and the hub survives any authenticated control body (issue #8, probes B1-B3),
which only its own control key authenticates. Real UDP sockets on 127.0.0.1, free ports."""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import json
import math
import os
import socket
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from companion.dialect import load_dialect
from companion.mesh import open_mesh_link
from companion.mesh_hub import CONTROL_MAGIC, MeshHub, control_datagram, main, valid_control_tag
from sitl_core.links import memory_pair
from sitl_core.mav import MavEndpoint

D = load_dialect()
COMP = 191
FAR = 50_000.0


def in_range(d: float) -> tuple[float, float]:
    """No loss and no delay within 1 km, nothing beyond."""
    return (0.0, 0.0) if d <= 1000.0 else (1.0, 0.0)


def state(ep: MavEndpoint, x: float) -> Any:
    return ep.mav.swarm_agent_state_encode(
        time_ms=0, epoch=0, digest=0, cleared_epoch=0, lat=0, lon=0, x=x, y=0.0, z=-20.0, vx=0.0, vy=0.0,
        vz=0.0, task_id=65535, health_seq=0, cells_searched=0, agent_id=ep.mav.srcSystem - 1, sigma_nav=0,
        sigma_prop=0, sigma_comm=0, fsm_state=0, role=0, battery=-1)


def report(ep: MavEndpoint, k: int) -> Any:
    return ep.mav.swarm_target_report_encode(k, 1.0, 2.0, 0.5, 9, 0)


class Net:
    """A hub with the swarm key and signed agents on hub links; an attacker's plain UDP socket."""

    def __init__(self, link_model: Callable[[float], tuple[float, float]] = in_range, agents: int = 2,
                 control: bool = False, **hub_kwargs: Any) -> None:
        self.key = os.urandom(32)  # the swarm key every agent holds
        self.control_key = os.urandom(32)  # the launcher's, not an agent's
        hub_kwargs.setdefault("swarm_key", self.key)
        if control:
            hub_kwargs["control_key"] = self.control_key
        self.hub = MeshHub(0, link_model, **hub_kwargs)
        self.links = [open_mesh_link(f"hub://127.0.0.1:{self.hub.port}") for _ in range(agents)]
        self.eps = [MavEndpoint(lk, i + 1, COMP, dialect=D, key=self.key, clock=time.time)
                    for i, lk in enumerate(self.links)]
        self.attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.attacker.bind(("127.0.0.1", 0))
        self.attacker.setblocking(False)
        self.got: list[list[Any]] = [[] for _ in self.eps]

    def addr(self, i: int) -> tuple[str, int]:
        return ("127.0.0.1", self.links[i].local_port)

    def attack(self, data: bytes) -> None:
        self.attacker.sendto(data, ("127.0.0.1", self.hub.port))

    def attacker_heard(self) -> int:
        n = 0
        for _ in range(10_000):
            try:
                self.attacker.recvfrom(65535)
                n += 1
            except BlockingIOError:
                return n
        return n

    def pump(self, until: Callable[[], bool], rounds: int = 400) -> bool:
        """Poll the hub and the agents until `until()` (at most `rounds` × 5 ms)."""
        for _ in range(rounds):
            self.hub.poll()
            for i, ep in enumerate(self.eps):
                self.got[i] += ep.recv()
            if until():
                return True
            time.sleep(0.005)
        return False

    def received(self, n: int) -> bool:
        return self.pump(lambda: self.hub.stats["received"] >= n)

    def announce(self, xs: tuple[float, ...] = (0.0, 100.0)) -> None:
        for ep, x in zip(self.eps, xs, strict=False):
            ep.send(state(ep, x))
        assert self.pump(lambda: len(self.hub.addr_of) == len(self.eps))
        assert self.hub.addr_of == {i + 1: self.addr(i) for i in range(len(self.eps))}

    def reports_heard(self, i: int) -> int:
        return len([m for m in self.got[i] if m.get_type() == "SWARM_TARGET_REPORT"])

    def close(self) -> None:
        self.hub.close()
        self.attacker.close()
        for lk in self.links:
            lk.close()


@pytest.fixture
def net() -> Iterator[Net]:
    n = Net()
    yield n
    n.close()


def plain(sysid: int) -> Any:
    """A pymavlink object of the project dialect, without a key."""
    return D.MAVLink(None, srcSystem=sysid, srcComponent=COMP)


def send_ten(net: Net, frm: int = 0, to: int = 1) -> int:
    before = net.reports_heard(to)
    for k in range(10):
        net.eps[frm].send(report(net.eps[frm], k))
    net.pump(lambda: net.reports_heard(to) - before >= 10)
    net.pump(lambda: False, rounds=10)  # and nothing more arrives
    return net.reports_heard(to) - before


def test_unsigned_heartbeat_in_an_agents_name_diverts_nothing(net: Net) -> None:
    """B1: before, one unsigned HEARTBEAT claiming sysid 2 routed all of agent 2's traffic to the attacker."""
    net.announce()
    received = net.hub.stats["received"]
    net.attack(bytes(plain(2).heartbeat_encode(13, 12, 0, 0, 0).pack(plain(2))))
    assert net.received(received + 1)
    assert net.hub.addr_of[2] == net.addr(1)
    assert net.hub.stats["unverified"] == 1
    assert send_ten(net) == 10
    assert net.attacker_heard() == 0


def test_unsigned_agent_state_far_away_moves_no_position(net: Net) -> None:
    """B2: before, an unsigned SWARM_AGENT_STATE at 50 km moved agent 1 out of range: 0/10 delivered."""
    net.announce()
    assert send_ten(net) == 10
    received = net.hub.stats["received"]
    forger = MavEndpoint(memory_pair()[0], 1, COMP, dialect=D)
    net.attack(state(forger, FAR).pack(forger.mav))
    assert net.received(received + 1)
    assert net.hub.pos[1] == (0.0, 0.0, -20.0)
    assert net.hub.stats["unverified"] == 1
    assert send_ten(net) == 10


def test_frame_signed_with_another_key_is_relayed_but_teaches_nothing(net: Net) -> None:
    net.announce()
    received = net.hub.stats["received"]
    forger = MavEndpoint(memory_pair()[0], 2, COMP, dialect=D, key=os.urandom(32), clock=time.time)
    net.attack(state(forger, FAR).pack(forger.mav))
    assert net.received(received + 1)
    assert net.hub.addr_of[2] == net.addr(1) and net.hub.pos[2] == (100.0, 0.0, -20.0)
    assert net.hub.stats["unverified"] == 1
    # Carried like a radio carries it: agent 1 got it, and its endpoint refused it.
    assert net.pump(lambda: net.eps[0].counters.rejected_bad_signature == 1)


def test_replayed_genuine_frames_from_a_new_address_do_not_steal_the_route(net: Net) -> None:
    """A replay of the same stream fails the stream check; an older genuine frame of another stream of
    the same sysid (never seen by the hub) verifies but is not newer than what agent 2 last sent."""
    side, _ = memory_pair()
    other_stream = MavEndpoint(side, 2, COMP + 1, dialect=D, key=net.key, clock=time.time)
    older = other_stream.send(state(other_stream, FAR))  # captured off the air, never reached the hub
    net.announce()
    recorded = net.eps[1].send(state(net.eps[1], 100.0))
    assert net.pump(lambda: net.hub.stats["received"] >= 3)
    received = net.hub.stats["received"]
    for frame in (recorded, older):
        net.attack(frame)
    assert net.received(received + 2)
    assert net.hub.addr_of[2] == net.addr(1)
    assert net.hub.pos[2] == (100.0, 0.0, -20.0)
    assert net.hub.stats["unverified"] == 2
    assert send_ten(net) == 10


def test_an_agent_that_comes_back_on_a_new_address_is_followed() -> None:
    """A restarted companion (new socket, newer timestamps) takes its route back."""
    net = Net()
    try:
        net.announce()
        net.links[1].close()
        net.links[1] = open_mesh_link(f"hub://127.0.0.1:{net.hub.port}")
        net.eps[1] = MavEndpoint(net.links[1], 2, COMP, dialect=D, key=net.key, clock=time.time)
        net.eps[1].send(state(net.eps[1], 200.0))
        assert net.pump(lambda: net.hub.addr_of[2] == net.addr(1))
        assert net.hub.pos[2] == (200.0, 0.0, -20.0)
        assert send_ten(net) == 10
    finally:
        net.close()


def test_an_agent_lying_in_anothers_name_is_heard_from_its_own_radio_and_steals_nothing() -> None:
    """Agent 3 holds the swarm key and speaks as agent 2 on its own link (a newer stream of 2's sysid): the
    hub relays it from 3's radio to 1 and to 2, never back to 3; 2's route and position stay 2's. A loss on
    3's radio takes the lie too (it is 3's transmission), while 2's own frames still get through."""
    net = Net(agents=3, control=True)
    try:
        net.announce((0.0, 100.0, 200.0))
        liar = MavEndpoint(net.links[2], 2, COMP, dialect=D, key=net.key, link_id=102, clock=lambda: time.time() + 1)

        def lies_heard(i: int) -> int:
            return len([m for m in net.got[i] if m.get_type() == "SWARM_TARGET_REPORT" and m.time_ms >= 1000])

        liar.send(state(liar, FAR))
        for k in range(10):
            liar.send(liar.mav.swarm_target_report_encode(1000 + k, 1.0, 2.0, 0.5, 9, 1))
        assert net.pump(lambda: lies_heard(0) == lies_heard(1) == 10)
        net.pump(lambda: False, rounds=10)
        assert (lies_heard(0), lies_heard(1), lies_heard(2)) == (10, 10, 0)
        assert net.hub.addr_of == {i + 1: net.addr(i) for i in range(3)}
        assert net.hub.pos[2] == (100.0, 0.0, -20.0) and net.hub.stats["foreign"] == 11
        net.attack(control_datagram(net.control_key, {"op": "loss", "sysid": 3, "p": 1.0, "n": 1}))
        assert net.pump(lambda: net.hub.node_loss == {3: 1.0})
        for k in range(10):
            liar.send(liar.mav.swarm_target_report_encode(2000 + k, 1.0, 2.0, 0.5, 9, 1))
        assert net.pump(lambda: net.hub.stats["foreign"] == 21)
        net.pump(lambda: False, rounds=10)
        assert (lies_heard(0), lies_heard(1)) == (10, 10) and net.hub.stats["node_loss_dropped"] == 20
        assert send_ten(net, frm=1, to=0) == 10
    finally:
        net.close()


class Launcher:
    """The launcher's control socket at the hub: binds agent i's radio and waits for the hub's answer."""

    def __init__(self, net: Net) -> None:
        self.net = net
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.n = 0

    def bind(self, sysid: int, addrs: list[tuple[str, int]]) -> None:
        self.n += 1
        self.sock.sendto(control_datagram(self.net.control_key, {"op": "bind", "sysid": sysid, "n": self.n,
                                                                 "addrs": [list(a) for a in addrs]}),
                         ("127.0.0.1", self.net.hub.port))
        answers: list[bytes] = []

        def answered() -> bool:
            with contextlib.suppress(BlockingIOError):
                answers.append(self.sock.recvfrom(65535)[0])
            return bool(answers)

        assert self.net.pump(answered)
        body = json.loads(answers[0][len(CONTROL_MAGIC) + 32:])
        assert valid_control_tag(self.net.control_key, answers[0])
        assert body == {"op": "bound", "sysid": sysid, "n": self.n}

    def close(self) -> None:
        self.sock.close()


def test_bound_routes_a_forger_signed_with_the_swarm_key_moves_no_route_and_hears_nothing() -> None:
    """The launcher binds agents 1 and 2 to their radios; a third socket holding the swarm key sends frames
    in 2's name with newer timestamps (today's rule would let it take 2's route as a restarted companion).
    The hub drops them (`unbound`), 2 still hears what 1 sends, the forger nothing; a rebind (2 restarted
    on a new address) moves the route, and only then."""
    net = Net(control=True, bound_routes=True)
    launcher = Launcher(net)
    try:
        for i in range(2):
            launcher.bind(i + 1, [net.addr(i)])
        net.announce()
        forger = MavEndpoint(_SocketLink(net.attacker, net.hub.port), 2, COMP, dialect=D, key=net.key, link_id=77,
                             clock=lambda: time.time() + 1)
        received, forwarded = net.hub.stats["received"], net.hub.stats["forwarded"]
        forger.send(state(forger, FAR))
        for k in range(10):
            forger.send(report(forger, 500 + k))
        assert net.received(received + 11)
        assert net.hub.stats["unbound"] == 11 and net.hub.stats["forwarded"] == forwarded
        assert net.hub.addr_of[2] == net.addr(1) and net.hub.pos[2] == (100.0, 0.0, -20.0)
        assert send_ten(net) == 10
        assert net.attacker_heard() == 0
        assert not [m for m in net.got[0] if m.get_type() == "SWARM_TARGET_REPORT" and m.time_ms >= 500]
        # Agent 2 restarts on a new address: its newer frames alone do not move the route ...
        net.links[1].close()
        net.links[1] = open_mesh_link(f"hub://127.0.0.1:{net.hub.port}")
        net.eps[1] = MavEndpoint(net.links[1], 2, COMP, dialect=D, key=net.key, clock=time.time)
        net.eps[1].send(state(net.eps[1], 200.0))
        assert net.pump(lambda: net.hub.stats["unbound"] == 12)
        assert net.hub.addr_of[2] != net.addr(1) and net.hub.pos[2] == (100.0, 0.0, -20.0)
        # ... the launcher's rebind does: the old address speaks for nobody, the new one is 2's.
        launcher.bind(2, [net.addr(1)])
        assert 2 not in net.hub.addr_of  # until 2's new radio speaks
        net.eps[1].send(state(net.eps[1], 200.0))
        assert net.pump(lambda: net.hub.addr_of.get(2) == net.addr(1))
        assert net.hub.pos[2] == (200.0, 0.0, -20.0)
        assert send_ten(net) == 10
        assert net.hub.control_stats["bind"] == 3
    finally:
        launcher.close()
        net.close()


def test_bound_routes_an_agents_radio_in_anothers_name_is_foreign_and_an_unbound_sysid_has_no_route() -> None:
    """With bindings, agent 1's own radio speaking as 2 is 1's transmission (`foreign`, as without them);
    an agent bound to nothing (its vehicle exited) has no route and its old address no voice."""
    net = Net(control=True, bound_routes=True)
    launcher = Launcher(net)
    try:
        for i in range(2):
            launcher.bind(i + 1, [net.addr(i)])
        net.announce()
        liar = MavEndpoint(net.links[0], 2, COMP, dialect=D, key=net.key, link_id=101, clock=lambda: time.time() + 1)
        liar.send(state(liar, FAR))
        assert net.pump(lambda: net.hub.stats["foreign"] == 1)
        assert net.hub.addr_of[2] == net.addr(1) and net.hub.pos[2] == (100.0, 0.0, -20.0)
        launcher.bind(2, [])
        assert net.hub.addr_of == {1: net.addr(0)} and net.hub.bound[2] == frozenset()
        net.eps[1].send(state(net.eps[1], 300.0))
        assert net.pump(lambda: net.hub.stats["unbound"] == 1)
        assert send_ten(net, frm=1, to=0) == 0 and 2 not in net.hub.addr_of
    finally:
        launcher.close()
        net.close()


def test_before_its_binding_a_bound_routes_hub_learns_nothing() -> None:
    """Fail closed: a hub started with --bound-routes learns no route before the launcher binds one."""
    net = Net(control=True, bound_routes=True)
    try:
        for ep in net.eps:
            ep.send(state(ep, 0.0))
        assert net.pump(lambda: net.hub.stats["unbound"] == 2)
        assert net.hub.addr_of == {} and net.hub.stats["forwarded"] == 0
    finally:
        net.close()


class _SocketLink:
    """A Link sending from a plain socket straight to the hub (a second socket on the host)."""

    def __init__(self, sock: socket.socket, hub_port: int) -> None:
        self.sock, self.hub = sock, ("127.0.0.1", hub_port)

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.hub)

    def recv(self) -> list[bytes]:
        return []

    def close(self) -> None:
        pass


def test_with_the_agents_clock_a_frame_far_ahead_teaches_nothing() -> None:
    net = Net(signing_clock=time.time)
    try:
        net.announce()
        ahead = MavEndpoint(memory_pair()[0], 2, COMP, dialect=D, key=net.key, clock=lambda: time.time() + 86_400)
        received = net.hub.stats["received"]
        net.attack(ahead.send(state(ahead, FAR)))
        assert net.received(received + 1)
        assert net.hub.addr_of[2] == net.addr(1) and net.hub.stats["unverified"] == 1
        assert send_ten(net, frm=1, to=0) == 10
    finally:
        net.close()


def raw_control(key: bytes, payload: bytes) -> bytes:
    return CONTROL_MAGIC + hmac.new(key, payload, hashlib.sha256).digest() + payload


MALFORMED = [
    b"not json", b"\xff\xfe", b"[]", b"null", b"42", b'"loss"', b"[" * 60_000,
    b'{"op":"loss","sysid":2,"p":NaN,"n":5}', b'{"op":"loss","sysid":2,"p":Infinity,"n":5}',
    *(json.dumps(b).encode() for b in (
        {"op": "loss", "p": 0.5, "n": 5},
        {"op": "loss", "sysid": "2", "p": 0.5, "n": 5},
        {"op": "loss", "sysid": 2.0, "p": 0.5, "n": 5},
        {"op": "loss", "sysid": True, "p": 0.5, "n": 5},
        {"op": "loss", "sysid": 0, "p": 0.5, "n": 5},
        {"op": "loss", "sysid": 300, "p": 0.5, "n": 5},
        {"op": "loss", "sysid": 2, "p": 1.5, "n": 5},
        {"op": "loss", "sysid": 2, "p": -0.1, "n": 5},
        {"op": "loss", "sysid": 2, "p": "0.5", "n": 5},
        {"op": "loss", "sysid": 2, "p": [0.5], "n": 5},
        {"op": "loss", "sysid": 2, "p": 0.5},
        {"op": "loss", "sysid": 2, "p": 0.5, "n": "5"},
        {"op": "loss", "sysid": 2, "p": 0.5, "n": 5.5},
        {"op": "loss", "sysid": 2, "p": 0.5, "n": -1},
        {"op": "loss", "sysid": 2, "p": 0.5, "n": 5, "extra": 1},
        {"op": "tap", "on": "yes", "n": 5},
        {"op": "bind", "sysid": 2, "n": 5},
        {"op": "bind", "sysid": 2, "addrs": "127.0.0.1:9", "n": 5},
        {"op": "bind", "sysid": 2, "addrs": [["127.0.0.1", 0]], "n": 5},
        {"op": "bind", "sysid": 2, "addrs": [["127.0.0.1", 70000]], "n": 5},
        {"op": "bind", "sysid": 2, "addrs": [["localhost", 9]], "n": 5},
        {"op": "bind", "sysid": 2, "addrs": [["::1", 9]], "n": 5},
        {"op": "bind", "sysid": 2, "addrs": [["127.0.0.1", 9, 1]], "n": 5},
        {"op": "bind", "sysid": 2, "addrs": [["127.0.0.1", True]], "n": 5},
        {"op": "bind", "sysid": 2, "addrs": [["127.0.0.1", p] for p in range(1, 18)], "n": 5},
        {"op": "bind", "sysid": 0, "addrs": [], "n": 5},
        {"op": "reboot", "n": 5},
        {"op": ["tap"], "n": 5},
        {"n": 5},
    )),
]


def test_malformed_authenticated_control_is_refused_never_raised() -> None:
    """B3: before, e.g. a loss command without sysid or a deeply nested body raised out of poll."""
    net = Net(control=True)
    try:
        for payload in MALFORMED:
            net.attack(raw_control(net.control_key, payload))
            assert net.pump(lambda: False, rounds=2) is False  # polled, did not raise
        assert net.pump(lambda: net.hub.stats["control_rejected"] == len(MALFORMED))
        assert net.hub.node_loss == {} and net.hub.taps == []
        assert net.hub.control_stats["control"] == 0 and net.hub.stats["forwarded"] == 0
        # The channel still works, and `n` was not advanced by what was refused.
        net.attack(control_datagram(net.control_key, {"op": "loss", "sysid": 2, "p": 0.25, "n": 1}))
        net.attack(control_datagram(net.control_key, {"op": "tap", "n": 2}))
        assert net.pump(lambda: net.hub.control_stats["control"] == 2)
        assert net.hub.node_loss == {2: 0.25} and len(net.hub.taps) == 1
        assert math.isclose(net.hub.node_loss[2], 0.25)
    finally:
        net.close()


def test_cli_swarm_key_and_control_key_are_two_keys(tmp_path: Any, capsys: Any) -> None:
    """--swarm-key verifies mesh frames; --control-key is the launcher's own key and is never taken for
    the swarm key (nor may it be the swarm key: every companion holds that one)."""
    swarm, control = tmp_path / "swarm.key", tmp_path / "hub-control.key"
    for f in (swarm, control):
        f.write_text(os.urandom(32).hex())
        f.chmod(0o600)  # a key file must not be group/world-readable
    assert main(["--port", "0", "--duration", "0", "--swarm-key", str(swarm), "--control-key", str(control)]) == 0
    assert "learning only from signed frames" in capsys.readouterr().out
    assert main(["--port", "0", "--duration", "0", "--control-key", str(control)]) == 0
    assert "no swarm key" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="is the swarm key"):
        main(["--port", "0", "--duration", "0", "--swarm-key", str(swarm), "--control-key", str(swarm)])
    with pytest.raises(SystemExit, match="--bound-routes needs --control-key"):  # nobody could bind a route
        main(["--port", "0", "--duration", "0", "--swarm-key", str(swarm), "--bound-routes"])
    assert main(["--port", "0", "--duration", "0", "--swarm-key", str(swarm), "--control-key", str(control),
                 "--bound-routes"]) == 0
    assert "routes only as the launcher binds them" in capsys.readouterr().out
