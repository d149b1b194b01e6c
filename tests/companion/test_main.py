"""Real-time processes: two `python -m companion` over a UDP loopback mesh agree; SIGTERM stops cleanly;
the Mesh Hub relays frames and applies loss."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from companion.dialect import load_dialect
from companion.mesh import open_mesh_link
from companion.mesh_hub import MeshHub
from sitl_core.mav import MavEndpoint

ROOT = Path(__file__).resolve().parents[2]


def free_udp_ports(n: int) -> list[int]:
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [int(s.getsockname()[1]) for s in socks]
    finally:
        for s in socks:
            s.close()


def _spawn(i: int, key: Path, ports: list[int], duration: float, quiet: bool = True) -> subprocess.Popen[str]:
    peers = ",".join(str(p) for p in ports)
    cmd = [sys.executable, "-m", "companion", "--agent", str(i), "--scenario", "conops-motor-fault",
           "--mesh", f"udp://127.0.0.1:{ports[i]}?peers={peers}", "--swarm-key", str(key),
           "--duration", str(duration)] + (["--quiet"] if quiet else [])
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _summary(p: subprocess.Popen[str], head: str = "") -> dict:
    out, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    line = [x for x in (head + out).splitlines() if x.startswith('{"summary"')][-1]
    return json.loads(line)["summary"]


def _wait_for(p: subprocess.Popen[str], event: str, timeout_s: float = 90.0) -> str:
    """Read p's event lines until one is `event` (so the process is up and running its loop)."""
    assert p.stdout is not None
    seen = ""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        line = p.stdout.readline()
        if not line:
            break
        seen += line
        if f'"event": "{event}"' in line:
            return seen
    raise AssertionError(f"no {event} event from the companion: {seen[-500:]}")


def _last_award(seen: str) -> tuple[int, str]:
    """The (epoch, digest) of the last award event among a companion's printed lines."""
    e = json.loads([x for x in seen.splitlines() if '"event": "award"' in x][-1])
    return int(e["epoch"]), str(e["digest"])


def test_two_processes_agree_and_stop_on_sigterm(tmp_path: Path) -> None:
    key = tmp_path / "swarm.key"
    key.write_text(os.urandom(32).hex())
    key.chmod(0o600)  # a key file must not be group/world-readable
    ports = free_udp_ports(2)
    procs = [_spawn(0, key, ports, 120.0, quiet=False), _spawn(1, key, ports, 120.0, quiet=False)]
    # start-up (imports) + roster grace (2 of the 4 agents never come) + one auction, however loaded; then
    # until both have cleared the same epoch (the one behind reads on: its award comes when the frames cross)
    heads = [_wait_for(p, "award") for p in procs]
    while (epochs := [_last_award(h)[0] for h in heads])[0] != epochs[1]:
        behind = epochs.index(min(epochs))
        heads[behind] += _wait_for(procs[behind], "award")
    for p in procs:
        os.kill(p.pid, signal.SIGTERM)
    s0, s1 = (_summary(p, h) for p, h in zip(procs, heads, strict=True))
    assert s0["cleared_epoch"] >= 1 and (s0["cleared_epoch"], s0["digest"]) == (s1["cleared_epoch"], s1["digest"])
    assert set(s0["bundle"]).isdisjoint(s1["bundle"])  # conflict-free across processes
    assert s0["security"]["rejected_bad_signature"] == 0


def test_bad_key_file_is_refused_with_a_message(tmp_path: Path) -> None:
    key = tmp_path / "swarm.key"
    key.write_text("too short")
    key.chmod(0o600)
    p = _spawn(0, key, free_udp_ports(2), 1.0)
    out, err = p.communicate(timeout=30)
    assert p.returncode == 2 and f"key {key}: expected 64 hex digits or 32 raw bytes" in err, err


def test_mesh_hub_relays_between_agents_and_applies_loss() -> None:
    d = load_dialect()
    key = os.urandom(32)
    for loss, expect_some in ((0.0, True), (1.0, False)):
        hub = MeshHub(0, lambda dist: (0.0, 0.0), extra_loss=loss)
        a, b = open_mesh_link(f"hub://127.0.0.1:{hub.port}"), open_mesh_link(f"hub://127.0.0.1:{hub.port}")
        ea = MavEndpoint(a, 1, 191, dialect=d, key=key, clock=time.time)
        eb = MavEndpoint(b, 2, 191, dialect=d, key=key, clock=time.time)
        try:
            got = []
            for k in range(60):
                if k < 5:  # both announce themselves so the hub learns their addresses
                    eb.send(eb.mav.swarm_target_report_encode(0, 0.0, 0.0, 0.1, 1, 1))
                ea.send(ea.mav.swarm_target_report_encode(k, 1.0, 2.0, 0.5, 9, 0))
                hub.poll()
                time.sleep(0.005)
                hub.poll()
                got += [m for m in eb.recv() if m.target_id == 9]
            assert bool(got) == expect_some
            assert (hub.stats["dropped"] > 0) == (loss > 0)
        finally:
            hub.close()
            a.close()
            b.close()


def test_mesh_hub_keeps_each_senders_frames_in_order() -> None:
    """A link's delay follows the distance, which changes between frames; a later frame with a shorter
    delay must still not overtake an earlier one (signing would refuse the overtaken frame as a replay)."""
    d = load_dialect()
    key = os.urandom(32)
    delays = iter([0.2, 0.0] * 40)  # every second frame would arrive first without the FIFO rule
    hub = MeshHub(0, lambda dist: (0.0, next(delays, 0.0)))
    a, b = open_mesh_link(f"hub://127.0.0.1:{hub.port}"), open_mesh_link(f"hub://127.0.0.1:{hub.port}")
    ea = MavEndpoint(a, 1, 191, dialect=d, key=key, clock=time.time)
    eb = MavEndpoint(b, 2, 191, dialect=d, key=key, clock=time.time)
    try:
        for _ in range(3):  # b announces itself so the hub learns its address
            eb.send(eb.mav.swarm_target_report_encode(0, 0.0, 0.0, 0.1, 1, 1))
            time.sleep(0.01)
            hub.poll()
        got: list[int] = []
        for k in range(20):
            ea.send(ea.mav.swarm_target_report_encode(k, 1.0, 2.0, 0.5, 9, 0))
            time.sleep(0.01)
            hub.poll()
            got += [int(m.time_ms) for m in eb.recv() if m.target_id == 9]
        for _ in range(40):
            time.sleep(0.01)
            hub.poll()
            got += [int(m.time_ms) for m in eb.recv() if m.target_id == 9]
        assert got == sorted(got) and len(got) == 20
        assert eb.counters.rejected_replay == 0
    finally:
        hub.close()
        a.close()
        b.close()


class _Peer:
    """A mesh peer on `port` (swarm key `key`): every frame it hears, by `listen(seconds)`."""

    def __init__(self, port: int, key: bytes) -> None:
        from sitl_core.links import UdpSocketLink

        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", port))
        self.ep = MavEndpoint(UdpSocketLink(sock, [], learn_peers=False), 9, 191, dialect=load_dialect(), key=key,
                              clock=time.time)
        self.heard: list = []

    def listen(self, seconds: float) -> None:
        until = time.monotonic() + seconds
        while time.monotonic() < until:
            self.heard += self.ep.recv()
            time.sleep(0.01)


def test_the_companion_process_tells_the_lie_its_control_file_asks_for(tmp_path: Path) -> None:
    """`python -m companion --lie-control FILE` (what `swarm-sitl run` and a compose companion node switch): a
    lying_position of 20 m towards 90 deg moves A's reported position 20 m east for the lie's 2 s (the same
    CompanionLie lockstep's Attacker runs), then it reports where it is again; a lying_companion speaking for
    C (instance 3) puts bids and states in C's sysid on A's mesh; each ends in one world/attack_end with the
    scenario's tick count (duration x 10 Hz)."""
    from swarm_sitl.companion_lie import write_lie
    from swarm_sitl.scenario import FaultSpec

    raw = os.urandom(32)
    key = tmp_path / "swarm.key"
    key.write_text(raw.hex())
    key.chmod(0o600)
    ports, control, events = free_udp_ports(2), tmp_path / "A.companion.lie", tmp_path / "A.scm.jsonl"
    cmd = [sys.executable, "-m", "companion", "--agent", "0", "--scenario", "conops-motor-fault",
           "--mesh", f"udp://127.0.0.1:{ports[0]}?peers={ports[1]}", "--swarm-key", str(key), "--duration", "60",
           "--lie-control", str(control), "--events", str(events), "--quiet"]
    peer = _Peer(ports[1], raw)
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def own() -> list[Any]:  # A's own states, as heard
        return [m for m in peer.heard if m.get_type() == "SWARM_AGENT_STATE" and m.get_srcSystem() == 1]

    def changes() -> int:
        xy = [(round(m.x, 3), round(m.y, 3)) for m in own()]
        return sum(a != b for a, b in zip(xy, xy[1:], strict=False))

    def ended() -> int:
        return sum('"attack_end"' in line for line in events.read_text().splitlines()) if events.exists() else 0

    def listen_until(done: Any) -> None:  # each step waits on what it is for, however loaded (bounded)
        deadline = time.monotonic() + 60
        while not done() and time.monotonic() < deadline:
            peer.listen(0.1)

    try:
        listen_until(lambda: events.exists() and len(own()) >= 10)  # its loop runs; where it is, heard
        write_lie(control, FaultSpec(1.0, 0, "lying_position", 9, 20.0, 2.0))
        listen_until(lambda: changes() >= 2 and ended() >= 1)  # east for the lie, then home again
        write_lie(control, FaultSpec(5.0, 0, "lying_companion", 3, 1.0, 1.0))
        listen_until(lambda: ended() >= 2)
        peer.listen(0.3)  # the lie's last frames, sent before its end was written
    finally:
        p.send_signal(signal.SIGTERM)
        p.communicate(timeout=30)
        peer.ep.close()
    heard = peer.heard
    assert p.returncode == 0
    assert not list(tmp_path.glob("A.companion.lie*"))  # each consumed
    states = own()
    xy = [(round(m.x, 3), round(m.y, 3)) for m in states]
    home = xy[0]
    lied = (home[0], round(home[1] + 20.0, 3))
    runs = [k for k, (a, b) in enumerate(zip(xy, xy[1:], strict=False)) if a != b]  # where the report changes
    assert set(xy) == {home, lied} and len(runs) == 2, xy  # home, 20 m east for the lie, home again
    lie_ms = states[runs[1] + 1].time_ms - states[runs[0] + 1].time_ms  # in the sender's own time
    assert 1500 <= lie_ms <= 2500, lie_ms  # the 2 s lie (was 15..25 states at 10 Hz: fewer when one is dropped)
    in_c = [m for m in heard if m.get_srcSystem() == 3]
    assert {m.get_type() for m in in_c} == {"SWARM_BID", "SWARM_AGENT_STATE"}
    assert all(m.agent_id == 2 for m in in_c)  # claims in C's name, on A's link
    ends = [json.loads(line) for line in events.read_text().splitlines() if '"attack_end"' in line]
    assert [(e["source"], e["kind"], e["sent"]) for e in ends] == [("world", "lying_position", 20),
                                                                   ("world", "lying_companion", 10)]
