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


def test_two_processes_agree_and_stop_on_sigterm(tmp_path: Path) -> None:
    key = tmp_path / "swarm.key"
    key.write_text(os.urandom(32).hex())
    key.chmod(0o600)  # a key file must not be group/world-readable
    ports = free_udp_ports(2)
    procs = [_spawn(0, key, ports, 120.0, quiet=False), _spawn(1, key, ports, 120.0, quiet=False)]
    # start-up (imports) + roster grace (2 of the 4 agents never come) + one auction, however loaded
    heads = [_wait_for(p, "award") for p in procs]
    time.sleep(0.5)  # let the awards cross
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
