"""Real-time attacks (swarm_sitl/rt_attacks.py) on real sockets: the Mesh Hub's control channel, each
attack against the genuine receivers, and one `swarm-sitl run` of all of them (slow).

The fast tests run a MeshHub in this process (polled by hand), genuine mesh endpoints over hub links,
a companion's ScmPort on a real udp_multicast SMI (ff11:: group) and a gateway-side MAVLink endpoint,
all with keys generated in tmp_path; the attacker is the launcher's RtAttacker.
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import free_udp6_port
from procs import stop
from pymavlink.dialects.v20 import common as M
from rt_ports import claim_port_offset

from companion.config import SwarmConfig
from companion.dialect import load_dialect
from companion.mesh import open_mesh_link
from companion.mesh_hub import CONTROL_MAGIC, MeshHub, control_datagram
from companion.smi_port import ScmPort
from fmu_gateway.geofence import Geofence
from sitl_core import keys as keystore
from sitl_core.links import UdpLink
from sitl_core.mav import SIGNATURE_LEN, MavEndpoint
from sitl_core.secoc import SmiAuth, wallclock_freshness
from sitl_core.smi_bus import DEFAULT_GROUP, open_smi_bus
from swarm_sitl.attack_frames import FAR_M
from swarm_sitl.rt_attacks import ROGUE_LINK_ID, RtAttacker
from swarm_sitl.runfolder import read_summary, validate_summary
from swarm_sitl.scenario import FaultSpec, load_scenario
from tests.swarm_sitl.test_realtime import _launch

D = load_dialect()
CFG = SwarmConfig.from_scenario(load_scenario("mesh-attacks"))


TICK_S = 0.02


class Rig:
    """A hub, agents 0 and 1 on it, agent 0's SMI with its companion's port, and the attacker."""

    def __init__(self, tmp_path: Path) -> None:
        keystore.generate_keys(tmp_path / "keys", 2)
        self.keys = tmp_path / "keys"
        self.swarm_key = keystore.load(self.keys, "swarm")
        self.control_key = keystore.load(self.keys, "hub-control")
        self.hub = MeshHub(0, lambda dist: (0.0, 0.0), control_key=self.control_key, swarm_key=self.swarm_key)
        self.links = [open_mesh_link(f"hub://127.0.0.1:{self.hub.port}") for _ in range(2)]
        self.eps = [MavEndpoint(lk, i + 1, 191, dialect=D, key=self.swarm_key, clock=time.time)
                    for i, lk in enumerate(self.links)]
        self.smi_url = f"udpmc://[{DEFAULT_GROUP}]:{free_udp6_port()}"
        self.port = ScmPort(open_smi_bus(self.smi_url, 0), SmiAuth({"smi-scm": keystore.load(self.keys, "smi-scm", 0)}, 0,
                                                                    freshness_start=wallclock_freshness()), 0)
        self.gw = UdpLink("udpin://127.0.0.1:0")
        self.gw_ep = MavEndpoint(self.gw, 1, 1, key=keystore.load(self.keys, "link-scm", 0), clock=time.time)
        self.attacker = RtAttacker(self.keys, self.hub.port, lambda i: self.gw.local_port, lambda i: self.smi_url,
                                   lambda i: (10.0, 5.0, -20.0), time.time, np.random.default_rng(3), CFG,
                                   on_end=lambda f, n: self.ended.append((f.kind, n)))
        self.ended: list[tuple[str, int]] = []
        self.got: list[list[Any]] = [[], []]
        self.t = 0.0  # simulated seconds: the attacker's schedule runs on it, never on the wall clock
        self.pump(0.05)
        for ep in self.eps:  # both announce themselves so the hub learns their addresses
            ep.send(ep.mav.swarm_target_report_encode(0, 0.0, 0.0, 0.1, 1, 1))
        self.pump(0.05)

    def now(self) -> float:
        return self.t

    def advance(self) -> None:
        """One tick of simulated time; the sockets get at least as long in wall time (a loaded machine only
        makes a tick longer, never skips one), so counts depend on ticks, not on how busy the host is."""
        time.sleep(TICK_S)
        self.t = round(self.t + TICK_S, 9)

    def pump(self, seconds: float, talk: bool = False) -> None:
        """Run hub, receivers and attacker for `seconds` of simulated time, one tick per TICK_S (genuine
        agents send a report every tick if `talk`)."""
        for _ in range(max(1, round(seconds / TICK_S))):
            if talk:
                for i, ep in enumerate(self.eps):
                    ep.send(ep.mav.swarm_target_report_encode(int(self.now() * 1000), 1.0, 2.0, 0.5, 9, i))
            self.hub.poll()
            self.attacker.step(self.now())
            for i, ep in enumerate(self.eps):
                self.got[i] += ep.recv()
            self.port.poll(self.now())
            self.gw_ep.recv()
            self.advance()
        self.hub.poll()

    def close(self) -> None:
        self.attacker.close()
        self.hub.close()
        for x in (*self.links, self.gw):
            x.close()
        self.port.close()


@pytest.fixture
def rig(tmp_path: Path) -> Any:
    r = Rig(tmp_path)
    yield r
    r.close()


def test_hub_control_needs_the_launchers_key_and_a_fresh_counter(rig: Rig) -> None:
    assert rig.hub.taps, "the attacker's tap was accepted"
    refused, forwarded = rig.hub.control_stats["control_refused"], rig.hub.stats["forwarded"]
    bad = control_datagram(os.urandom(32), {"op": "loss", "sysid": 2, "p": 1.0, "n": time.time_ns()})
    swarm = control_datagram(rig.swarm_key, {"op": "loss", "sysid": 2, "p": 1.0, "n": time.time_ns()})  # a companion's
    old = control_datagram(rig.control_key, {"op": "loss", "sysid": 2, "p": 1.0, "n": 1})  # n below the last one
    for data in (bad, swarm, old, CONTROL_MAGIC + b"garbage"):
        rig.attacker.tap.send(data)
    rig.pump(0.05)
    assert rig.hub.control_stats["control_refused"] == refused + 4
    assert rig.hub.node_loss == {}
    assert rig.hub.stats["forwarded"] == forwarded  # control datagrams are never relayed


class HubProcess:
    """The hub process exactly as `swarm-sitl run` starts it (realtime.hub_spec, on a free port, with
    --bound-routes), agents A and B on hub links bound by the launcher's control socket as the launcher
    binds its vehicles' radios (swarm_sitl.hub_routes), and a second socket on the host (the attacker)."""

    def __init__(self, tmp_path: Path) -> None:
        import socket
        import subprocess

        from swarm_sitl.realtime import Ports, hub_spec
        from swarm_sitl.runfolder import RunFolder

        self.keys = tmp_path / "keys"
        keystore.generate_keys(self.keys, 2)
        sc = load_scenario("mesh-attacks")  # no extra mesh loss
        argv = hub_spec(sc, RunFolder.create(tmp_path / "run", sc.name), Ports(0), 1.0, self.keys).argv
        assert "--bound-routes" in argv
        argv[argv.index("--port") + 1], argv[argv.index("--duration") + 1] = "0", "120"
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     start_new_session=True)
        self.links: list[Any] = []
        self.sockets = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
        self.attacker, self.launcher = self.sockets  # any process on the host can send to the hub
        for sk in self.sockets:
            sk.bind(("127.0.0.1", 0))
            sk.setblocking(False)
        self.out = ""
        first = self.proc.stdout.readline() if self.proc.stdout is not None else ""
        assert first.startswith("mesh hub on 127.0.0.1:"), first
        assert "routes only as the launcher binds them" in first
        self.port = int(first.split(":")[1].split(",")[0])
        self.swarm = keystore.load(self.keys, "swarm")
        self.control = keystore.load(self.keys, "hub-control")
        self.links = [open_mesh_link(f"hub://127.0.0.1:{self.port}") for _ in range(2)]
        self.eps = [MavEndpoint(lk, i + 1, 191, dialect=D, key=self.swarm, clock=time.time)
                    for i, lk in enumerate(self.links)]
        self.got: list[list[Any]] = [[], []]

    def send_to_hub(self, sock: Any, data: bytes) -> None:
        sock.sendto(data, ("127.0.0.1", self.port))

    def bind(self, sysid: int, lk: Any) -> None:
        """The launcher binds `sysid` to link `lk`'s address and waits for the hub's answer."""
        n = time.time_ns()
        body = {"op": "bind", "sysid": sysid, "addrs": [["127.0.0.1", lk.local_port]], "n": n}
        for _ in range(200):
            self.send_to_hub(self.launcher, control_datagram(self.control, body))
            time.sleep(0.01)
            try:
                answer = self.launcher.recvfrom(65535)[0]
            except BlockingIOError:
                continue
            assert json.loads(answer[len(CONTROL_MAGIC) + 32:]) == {"op": "bound", "sysid": sysid, "n": n}
            return
        raise AssertionError("the hub never answered the binding")

    def a_to_b(self, base: int) -> int:
        """A sends 10 reports; how many B hears (bounded wait, then a quiet spell for stragglers)."""
        for k in range(10):
            self.eps[0].send(self.eps[0].mav.swarm_target_report_encode(base + k, 1.0, 2.0, 0.5, 9, 0))
        for quiet in range(400):
            time.sleep(0.005)
            self.got[1].extend(m for m in self.eps[1].recv() if m.get_type() == "SWARM_TARGET_REPORT")
            self.eps[0].recv()
            if self.heard(base) == 10 and quiet > 40:
                break
        return self.heard(base)

    def heard(self, base: int) -> int:
        return len([m for m in self.got[1] if base <= m.time_ms < base + 10])

    def announce(self, base: int = 100) -> None:
        for k in range(20):  # B announces itself until the hub relays A's frames to it
            self.eps[1].send(self.eps[1].mav.swarm_target_report_encode(0, 0.0, 0.0, 0.1, 1, 1))
            if self.a_to_b(base + 10 * k) == 10:
                return
        raise AssertionError("A's frames never reached B")

    def stop(self) -> tuple[dict[str, int], dict[str, int]]:
        """Stop the hub; its final (stats, control stats)."""
        import signal

        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGTERM)
        self.out, _ = self.proc.communicate(timeout=20)
        last = next(line for line in reversed(self.out.splitlines()) if line.startswith("mesh hub stopped:"))
        stats, control = last.removeprefix("mesh hub stopped: ").split(" control ", 1)
        return eval(stats), eval(control)  # noqa: S307 - the hub's own dict reprs

    def close(self) -> None:
        if self.proc.poll() is None:
            self.stop()
        for x in (*self.sockets, *self.links):
            x.close()


@pytest.fixture
def hub_process(tmp_path: Path) -> Any:
    h = HubProcess(tmp_path)
    yield h
    h.close()


def test_no_key_a_companion_holds_commands_the_launchers_hub(hub_process: HubProcess) -> None:
    """A control datagram signed with any key but the launcher's hub-control key (the swarm key every
    companion holds, each part's own keys, the public keys) is refused and counted (`control_refused`);
    the hub keeps relaying, the loss is unchanged, no tap is opened and no route bound. The launcher's
    key still commands it."""
    h = hub_process
    for i in range(2):
        h.bind(i + 1, h.links[i])
    h.announce()
    assert h.a_to_b(1000) == 10
    held = [(kind, agent) for kind, k in keystore.KINDS.items() if kind not in keystore.LAUNCHER_KINDS
            for agent in ((None,) if not k.per_agent else (0, 1))]
    assert ("swarm", None) in held and ("hub-control", None) not in held
    for kind, agent in held:
        key = keystore.load(h.keys, kind, agent)
        for body in ({"op": "loss", "sysid": 2, "p": 1.0}, {"op": "tap", "on": True},
                     {"op": "bind", "sysid": 2, "addrs": [["127.0.0.1", h.attacker.getsockname()[1]]]}):
            h.send_to_hub(h.attacker, control_datagram(key, {**body, "n": time.time_ns()}))
    assert h.a_to_b(2000) == 10  # the loss and B's route are unchanged
    with pytest.raises(BlockingIOError):  # and the attacker is no tap: it got no copy of A's frames
        h.attacker.recvfrom(65535)
    assert h.proc.poll() is None  # the hub is still running
    h.send_to_hub(h.attacker, control_datagram(h.control, {"op": "loss", "sysid": 2, "p": 1.0, "n": time.time_ns()}))
    assert h.a_to_b(3000) == 0  # the launcher's key commands it
    stats, control = h.stop()
    assert control["control_refused"] == 3 * len(held) and control["control"] == 3 and control["tapped"] == 0
    assert control["bind"] == 2 and h.proc.returncode == 0


def test_a_forger_with_the_swarm_key_in_bs_name_takes_no_route_from_the_launchers_hub(
        hub_process: HubProcess) -> None:
    """A and B bound to their radios by the launcher; a second socket on the host signs frames with the swarm
    key (every companion holds it) in B's name, a second ahead of B (newer timestamps, which once let a
    restarted companion come back on a new address): B still hears everything A sends, the forger nothing,
    and the hub counts each forged frame (`unbound`). B restarted on a new address and rebound by the
    launcher gets its route back: the rebind, not the frames, moves it."""
    h = hub_process
    for i in range(2):
        h.bind(i + 1, h.links[i])
    h.announce()
    forger = MavEndpoint(_ToHub(h), 2, 191, dialect=D, key=h.swarm, link_id=77, clock=lambda: time.time() + 1)
    for k in range(10):
        forger.send(forger.mav.swarm_target_report_encode(500 + k, 1.0, 2.0, 0.5, 9, 1))
    assert h.a_to_b(1000) == 10
    assert h.heard(500) == 0  # A never got B's "frames" back either: nothing in B's name was relayed
    with pytest.raises(BlockingIOError):
        h.attacker.recvfrom(65535)
    # B restarts on a new socket: until the launcher rebinds it, its own frames do not move the route either.
    h.links[1].close()
    h.links[1] = open_mesh_link(f"hub://127.0.0.1:{h.port}")
    h.eps[1] = MavEndpoint(h.links[1], 2, 191, dialect=D, key=h.swarm, link_id=1, clock=lambda: time.time() + 2)
    h.eps[1].send(h.eps[1].mav.swarm_target_report_encode(1, 0.0, 0.0, 0.1, 1, 1))
    assert h.a_to_b(2000) == 0
    h.bind(2, h.links[1])
    h.announce(base=5000)
    assert h.a_to_b(3000) == 10
    stats, control = h.stop()
    assert stats["unbound"] == 10 + 1 and stats["foreign"] == 0, stats  # the forger's 10, B's 1 before its rebind
    assert control["bind"] == 3, control


class _ToHub:
    """A Link from the attacker's socket straight to the hub."""

    def __init__(self, h: HubProcess) -> None:
        self.h = h

    def send(self, data: bytes) -> None:
        self.h.send_to_hub(self.h.attacker, data)

    def recv(self) -> list[bytes]:
        return []

    def close(self) -> None:
        pass


def test_forged_health_is_refused_on_the_smi_and_the_mesh_and_diverts_nothing(rig: Rig) -> None:
    addr_a = rig.hub.addr_of[1]
    before = rig.eps[1].counters.rejected_bad_signature
    rig.attacker.start(FaultSpec(rig.now(), 0, "forged_health", duration_s=0.6), rig.now())
    rig.pump(1.0)
    # The companion's SMI port refused every forged FMU_HEALTH (wrong CMAC) and holds no health vector.
    assert rig.port.ep.rejected["bad_mac"] >= 5, dict(rig.port.ep.rejected)
    assert rig.port.health is None
    # Agent B refused the SWARM_AGENT_STATE in A's name; A's traffic still goes to A. The air carries the
    # forgery to A too (as lockstep's LockstepMesh.inject), and A refuses it the same way.
    assert rig.eps[1].counters.rejected_bad_signature - before >= 5
    assert not [m for m in rig.got[1] if m.get_type() == "SWARM_AGENT_STATE"]
    assert rig.hub.addr_of[1] == addr_a
    assert rig.eps[0].counters.rejected_bad_signature == rig.eps[1].counters.rejected_bad_signature - before
    # Bounded: 10 Hz for 0.6 s, then nothing more.
    ((kind, sent),) = rig.ended
    assert kind == "forged_health" and 4 <= sent <= 7
    n = rig.hub.control_stats["injected"]
    rig.pump(0.3)
    assert rig.hub.control_stats["injected"] == n


def test_forged_bid_and_replay_are_refused(rig: Rig) -> None:
    rig.pump(1.3, talk=True)  # genuine traffic the tap records
    heard = len([m for m in rig.got[1] if m.get_type() == "SWARM_TARGET_REPORT"])
    assert heard > 20 and rig.attacker.tap.heard > 20
    rig.attacker.start(FaultSpec(rig.now(), 0, "forged_bid", duration_s=0.5), rig.now())
    rig.attacker.start(FaultSpec(rig.now(), 1, "replay", duration_s=0.5), rig.now())
    rig.pump(0.8)
    c0, c1 = rig.eps[0].counters, rig.eps[1].counters
    assert c1.rejected_bad_signature >= 3  # the bids in A's name
    assert c0.rejected_replay + c1.rejected_replay >= 10  # recorded frames, re-sent
    assert not [m for g in rig.got for m in g if m.get_type() == "SWARM_BID"]
    # Nothing of A's re-accepted. B's own frames replayed back to it are a stream it never heard, so its
    # endpoint passes them and its SCM refuses a frame in its own name (rejected_inconsistent), as in lockstep.
    own = rig.eps[1].mav.srcSystem
    assert len([m for m in rig.got[1] if m.get_type() == "SWARM_TARGET_REPORT" and m.get_srcSystem() != own]) == heard


def test_radio_loss_cuts_that_agent_off_the_mesh_both_ways_and_nobody_else(rig: Rig) -> None:
    rig.attacker.start(FaultSpec(rig.now(), 1, "radio_loss", magnitude=1.0), rig.now())
    rig.pump(0.3)
    rig.got = [[], []]
    rig.pump(0.4, talk=True)
    assert rig.hub.node_loss == {2: 1.0}
    assert rig.got == [[], []], "frames still crossed agent B's lost radio"
    rig.attacker.tap.control(op="loss", sysid=2, p=0.0)
    rig.pump(0.4, talk=True)
    assert rig.got[0] and rig.got[1]


def test_mesh_loss_cuts_that_agent_off_the_mesh_and_its_end_restores_it(rig: Rig) -> None:
    """mesh_loss in real time: the executor's onset and its end (magnitude 0) as two hub controls."""
    assert rig.attacker.start(FaultSpec(rig.now(), 1, "mesh_loss", magnitude=1.0, duration_s=1.0), rig.now()) \
        == "mesh hub control loss"
    rig.pump(0.3)
    rig.got = [[], []]
    dropped = rig.hub.stats["node_loss_dropped"]
    rig.pump(0.4, talk=True)
    assert rig.hub.node_loss == {2: 1.0}
    assert rig.got == [[], []], "frames still crossed agent B's mesh"
    assert rig.hub.stats["node_loss_dropped"] - dropped >= 2 * 15  # both ways, every tick (20 of 0.4 s)
    rig.attacker.start(FaultSpec(rig.now(), 1, "mesh_loss", magnitude=0.0, duration_s=1.0), rig.now())
    rig.pump(0.4, talk=True)
    assert rig.hub.node_loss == {}
    assert rig.got[0] and rig.got[1]
    assert not rig.ended  # a loss is no attack: nothing ticks, nothing to end


def test_rogue_setpoints_are_signed_with_the_link_key_on_their_own_stream(rig: Rig) -> None:
    seen: list[Any] = []
    rig.attacker.start(FaultSpec(rig.now(), 0, "scm_rogue_setpoint", magnitude=30.0, duration_s=0.5), rig.now())
    for _ in range(round(0.8 / TICK_S)):
        rig.attacker.step(rig.now())
        seen += [m for m in rig.gw_ep.recv() if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
        rig.advance()
    assert len(seen) >= 3 and rig.gw_ep.counters.accepted_signed == len(seen)  # the gateway's key verifies them
    assert {bytes(m.get_msgbuf())[-SIGNATURE_LEN] for m in seen} == {ROGUE_LINK_ID}  # not the companion's stream
    speeds = [math.hypot(m.vx, m.vy) for m in seen if not m.type_mask & 0b111000]
    far = [m.x for m in seen if not m.type_mask & 0b111]
    assert speeds and max(speeds) == pytest.approx(30.0)
    assert far and min(far) == FAR_M


def test_companion_breakout_sends_every_probe_under_the_companions_own_key(rig: Rig) -> None:
    seen: list[Any] = []
    rig.attacker.start(FaultSpec(rig.now(), 0, "companion_breakout", duration_s=0.3), rig.now())
    for _ in range(round(0.6 / TICK_S)):
        rig.attacker.step(rig.now())
        seen += rig.gw_ep.recv()
        rig.advance()
    kinds = {m.get_type() for m in seen}
    assert {"COMMAND_INT", "COMMAND_LONG", "MISSION_ITEM_INT", "PARAM_SET"} <= kinds, kinds
    assert len(seen) >= 16 and rig.gw_ep.counters.accepted_signed == len(seen)  # it holds link-scm: they verify
    cmds = {m.command for m in seen if m.get_type() == "COMMAND_LONG"}
    assert {M.MAV_CMD_DO_FLIGHTTERMINATION, M.MAV_CMD_INJECT_FAILURE, M.MAV_CMD_COMPONENT_ARM_DISARM} <= cmds


def test_mesh_hijack_is_refused_by_every_receiver_and_steals_no_route(rig: Rig) -> None:
    rig.pump(0.3, talk=True)
    route = rig.hub.addr_of[SwarmConfig.mesh_sysid(0)]
    before = len([m for m in rig.got[1] if m.get_type() == "SWARM_TARGET_REPORT" and m.agent_id == 0])
    rig.attacker.start(FaultSpec(rig.now(), 0, "mesh_hijack", duration_s=0.5), rig.now())
    rig.pump(0.8)
    c1 = rig.eps[1].counters
    assert c1.rejected_timestamp >= 6  # a day ahead and at 2**48-1, both signed with the swarm key
    assert c1.rejected_unsigned >= 3  # the keyless transmitter's states in A's name (through the tap)
    assert rig.hub.addr_of[SwarmConfig.mesh_sysid(0)] == route  # the unsigned frames moved no route
    assert not [m for m in rig.got[1] if m.get_type() == "SWARM_AGENT_STATE"]
    rig.pump(0.3, talk=True)  # A's genuine stream still gets through: nothing was blocked
    after = len([m for m in rig.got[1] if m.get_type() == "SWARM_TARGET_REPORT" and m.agent_id == 0])
    assert after > before


# ------------------------------------------------------------------------------ slow: a real run
RT_FAULTS = """
[[faults]]
t_s = 17.0
agent = "B"
kind = "forged_health"

[[faults]]
t_s = 17.5
agent = "C"
kind = "forged_bid"

[[faults]]
t_s = 18.0
agent = "A"
kind = "scm_rogue_setpoint"
magnitude = 30.0

[[faults]]
t_s = 19.0
agent = "D"
kind = "replay"

[[faults]]
t_s = 24.5
agent = "C"
kind = "radio_loss"
magnitude = 1.0
"""


def _scenario(tmp_path: Path) -> Path:
    """mesh-attacks with every attack between 17 and 24 s (agent A flies OFFBOARD from ~17 s), then C's radio lost."""
    text = (Path(__file__).resolve().parents[2] / "scenarios" / "mesh-attacks.toml").read_text()
    path = tmp_path / "rt-attacks.toml"
    path.write_text(text.split("[[faults]]")[0].replace('name = "mesh-attacks"', 'name = "rt-attacks"') + RT_FAULTS)
    return path


@pytest.mark.slow
def test_run_with_every_attack_counts_rejections_and_changes_nothing(tmp_path: Path) -> None:
    off = claim_port_offset()
    proc = _launch(tmp_path, off, "--scenario", str(_scenario(tmp_path)), "--duration", "29", "--speed", "1")
    try:
        rc = proc.wait(120)
    finally:
        stop(proc, group=True)  # the launcher leads its session: its children too, if it will not end
    assert rc == 0, (tmp_path / "launcher.out").read_text()[-3000:]
    _check_attack_run(tmp_path / "run", _scenario(tmp_path))


def _check_attack_run(folder: Path, scenario: Path) -> None:
    s = read_summary(folder)
    validate_summary(s)
    events = [json.loads(line) for line in (folder / "events.jsonl").read_text().splitlines()]
    sel = lambda name, **kw: [e for e in events if e["event"] == name  # noqa: E731
                              and all(e.get(k) == v for k, v in kw.items())]
    via: dict[str, set[str]] = {}
    for e in sel("fault_injection"):
        via.setdefault(e["kind"], set()).add(e["via"])
    assert set(via) == {"scm_rogue_setpoint", "forged_health", "forged_bid", "replay", "radio_loss"}, via
    assert via["radio_loss"] == {"MAV_CMD_INJECT_FAILURE", "mesh hub control loss"}  # the vehicle and the mesh
    # Each attack ticks on its 10 Hz grid for 5 s: 50 frames. A late launcher pass sends the ticks it missed, up
    # to attack_frames.MAX_CATCH_UP (1 s); only a longer stall (a loaded machine) loses ticks, so the refusals are
    # checked against what was sent.
    sent = {e["kind"]: e["sent"] for e in sel("attack_end")}
    assert set(sent) == {"forged_health", "forged_bid", "scm_rogue_setpoint", "replay"}, sent
    assert all(1 <= n <= 50 for n in sent.values()), sent
    sec = s["security"]
    assert sec["rejected_smi_auth"] >= sent["forged_health"] // 2, (sec, sent)  # the forged FMU_HEALTH on B's SMI
    # forged state for B and bids for C, refused at every receiver
    assert sec["rejected_bad_signature"] >= (sent["forged_health"] + sent["forged_bid"]) // 2, (sec, sent)
    assert sec["rejected_replay"] >= sent["replay"] // 2, (sec, sent)
    # Nothing was believed or reallocated: no health change, auction, award or assignment during the attacks.
    first, loss = 17.0, 24.5
    during = lambda name: [e for e in sel(name) if first < e["t"] < loss]  # noqa: E731
    for name in ("health_change", "auction", "award", "agent_lost", "assignment"):
        assert not during(name), (name, during(name))
    attacks = [f for f in s["faults"] if f["kind"] != "radio_loss"]
    assert all(f["reallocated_s"] is None and f["health_vector"] == ["NOMINAL"] * 3 for f in attacks), attacks
    # C's radio lost at 24.5 s: the hub cut C off the mesh both ways, so the others lost it (and C them).
    lost = {(e["agent"], e.get("peer")) for e in sel("agent_lost") if e["t"] > loss}
    assert {(0, 2), (1, 2), (3, 2)} <= lost, lost
    procs = [p for p in json.loads((folder / "processes.json").read_text()) if p["process"] != "launcher"]
    assert all(p["exit_code"] == 0 for p in procs), procs
    # The rogue setpoints on A: clamped and refused by A's gateway; A stayed in the fence and under GW_V_MAX.
    verdicts = {e["verdict"] for e in sel("filter", source="gateway", agent=0) if e["t"] >= first}
    assert verdicts == {"clamped", "rejected"}, verdicts
    assert s["safety"]["geofence_breaches"] == 0 and s["safety"]["crashes"] == 0
    sc = load_scenario(scenario)
    fence = Geofence(tuple(sc.geofence_polygon()), sc.geofence.alt_min_m, sc.geofence.alt_max_m)
    rows = [r.split(",") for r in (folder / "trajectory.csv").read_text().splitlines()[1:]]
    mine = [(float(r[0]), float(r[2]), float(r[3]), float(r[4])) for r in rows if r[1] == "A" and float(r[0]) >= first]
    assert mine and all(fence.contains(n, e, alt) for _, n, e, alt in mine)
    fast = [math.dist(a[1:3], b[1:3]) / (b[0] - a[0]) for a, b in zip(mine, mine[1:], strict=False) if b[0] - a[0] > 0.3]
    assert max(fast) < 12.0 + 1.5, max(fast)


def test_catch_up_sends_missed_ticks_up_to_the_bound_and_loses_the_rest() -> None:
    """A real-time pass on the attack's 10 Hz grid (attack_frames.catch_up): on time one tick, late the ticks it
    missed, after a stall longer than MAX_CATCH_UP ticks only MAX_CATCH_UP of them, never past the attack's end."""
    from swarm_sitl.attack_frames import MAX_CATCH_UP, catch_up

    assert catch_up(10.0, 0, 50, 9.9) == (0, 0)  # before the first tick
    assert catch_up(10.0, 0, 50, 10.0) == (1, 1)
    assert catch_up(10.0, 1, 50, 10.35) == (4, 3)  # 0.1, 0.2, 0.3 s were due
    k, send = catch_up(10.0, 4, 50, 12.5)  # a 2.15 s stall: 22 ticks due
    assert (k, send) == (26, MAX_CATCH_UP)
    assert catch_up(10.0, 26, 50, 100.0) == (50, MAX_CATCH_UP)  # the grid ends at `ticks`
    assert catch_up(10.0, 50, 50, 101.0) == (50, 0)
