"""The companion process's sensor input (`python -m companion --sensor-port`): a real process on real
loopback sockets takes good scans, refuses and counts garbage without stopping, and reports its layer's
odcas figures in its exit record; a reactive companion without a sensor port says it has no sensor."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from conftest import wait_until

from companion.odcas import Contact
from companion.sensor_wire import encode
from tests.companion.test_main import free_udp_ports

ROOT = Path(__file__).resolve().parents[2]


def _companion(tmp_path: Path, ports: list[int], *extra: str) -> subprocess.Popen[str]:
    key = tmp_path / "swarm.key"
    key.write_text(os.urandom(32).hex())
    key.chmod(0o600)
    cmd = [sys.executable, "-m", "companion", "--agent", "0", "--scenario", "odcas-head-on",
           "--mesh", f"udp://127.0.0.1:{ports[0]}?peers={ports[0]},{ports[1]}", "--swarm-key", str(key),
           "--duration", "60", "--events", str(tmp_path / "events.jsonl"), "--quiet", *extra]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _events(tmp_path: Path) -> list[dict]:
    try:
        return [json.loads(x) for x in (tmp_path / "events.jsonl").read_text().splitlines() if x.strip()]
    except FileNotFoundError:
        return []


def _refusals(tmp_path: Path) -> list[dict]:
    return [e for e in _events(tmp_path) if e["event"] == "odcas_sensor_refused"]


def _exit_record(p: subprocess.Popen[str]) -> dict:
    os.kill(p.pid, signal.SIGTERM)
    out, err = p.communicate(timeout=30)
    assert p.returncode == 0, err
    return json.loads([x for x in out.splitlines() if x.startswith('{"summary"')][-1])


def test_the_process_takes_scans_refuses_garbage_and_keeps_running(tmp_path: Path) -> None:
    mesh = free_udp_ports(2)
    sensor = free_udp_ports(1)[0]
    p = _companion(tmp_path, mesh, "--sensor-port", str(sensor))
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        end = time.monotonic() + 60
        while time.monotonic() < end and not _events(tmp_path):  # its loop runs: it wrote its first event
            assert p.poll() is None, p.communicate()[1]
            time.sleep(0.1)
        scan = encode(1, 0.1, [Contact(1, (30.0, 0.0, 0.0), (-5.0, 0.0, 0.0))])
        for k in range(10):
            tx.sendto(b"\x00" * 3 if k == 4 else scan, ("127.0.0.1", sensor))
            time.sleep(0.05)
        # Each step waits on the event it is for, however late the companion reads (a loaded machine): the
        # second garbage only once the first is said, so the two are never refused in one read; the scan
        # before it, so it is in (read in order) once the second is said, REFUSAL_EVENT_S after the first.
        assert wait_until(lambda: len(_refusals(tmp_path)) >= 1, 60.0, 0.05), _events(tmp_path)
        tx.sendto(encode(2, 0.1, []), ("127.0.0.1", sensor))
        tx.sendto(b"PXS1" + b"\x00" * 13, ("127.0.0.1", sensor))
        assert wait_until(lambda: len(_refusals(tmp_path)) >= 2, 60.0, 0.05), _events(tmp_path)
        assert p.poll() is None, "garbage on the sensor port stopped the companion"
        record = _exit_record(p)
    finally:
        tx.close()
        if p.poll() is None:
            p.kill()
            p.wait()
    wire = record["odcas"]["feed"]
    assert (wire["refused"], wire["refused_by_kind"]) == (2, {"short": 2}), wire
    assert wire["received"] == 12 and wire["scans"] >= 2 and wire["stale"] == 0, wire
    assert set(record["odcas"]) == {"activations", "setpoints", "bad_contacts", "tau_od_s", "feed"}
    said = _refusals(tmp_path)
    assert [(e["refused"], e["total"]) for e in said] == [(1, 1), (1, 2)], said


def test_a_reactive_companion_without_a_sensor_port_says_it_has_no_sensor(tmp_path: Path) -> None:
    p = _companion(tmp_path, free_udp_ports(2))
    try:
        end = time.monotonic() + 60
        while time.monotonic() < end and not any(e["event"] == "odcas_no_sensor" for e in _events(tmp_path)):
            assert p.poll() is None, p.communicate()[1]
            time.sleep(0.1)
        record = _exit_record(p)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert record["odcas"]["feed"] is None
    assert [e["event"] for e in _events(tmp_path)].count("odcas_no_sensor") == 1


def test_a_sensor_from_name_is_resolved_at_start_and_scans_from_elsewhere_are_refused(tmp_path: Path) -> None:
    """As under compose (`--sensor-from gcs-relay:15491`), by a name: localhost resolves to the feed's address."""
    sensor = free_udp_ports(1)[0]
    feed = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    feed.bind(("127.0.0.1", 0))
    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    p = _companion(tmp_path, free_udp_ports(2), "--sensor-port", str(sensor),
                   "--sensor-from", f"localhost:{feed.getsockname()[1]}")
    try:
        end = time.monotonic() + 60
        while time.monotonic() < end and not _events(tmp_path):
            assert p.poll() is None, p.communicate()[1]
            time.sleep(0.1)
        for k in range(5):
            feed.sendto(encode(k + 1, 0.1, []), ("127.0.0.1", sensor))
            time.sleep(0.05)
        other.sendto(encode(9, 0.1, []), ("127.0.0.1", sensor))
        # its refusal said: the feed's five, sent before it, are read (in order) too, however loaded
        assert wait_until(lambda: _refusals(tmp_path), 60.0, 0.05), _events(tmp_path)
        record = _exit_record(p)
    finally:
        feed.close()
        other.close()
        if p.poll() is None:
            p.kill()
            p.wait()
    wire = record["odcas"]["feed"]
    assert wire["scans"] == 5 and wire["refused_by_kind"] == {"foreign": 1}, wire
    assert not any(e["event"] == "odcas_no_sensor" for e in _events(tmp_path))


def test_a_sensor_from_that_does_not_resolve_leaves_the_layer_without_a_sensor_and_says_so(tmp_path: Path) -> None:
    p = _companion(tmp_path, free_udp_ports(2), "--sensor-port", str(free_udp_ports(1)[0]),
                   "--sensor-from", "no-such-world.invalid:15491")
    try:
        end = time.monotonic() + 60
        while time.monotonic() < end and not any(e["event"] == "odcas_no_sensor" for e in _events(tmp_path)):
            assert p.poll() is None, p.communicate()[1]
            time.sleep(0.1)
        record = _exit_record(p)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert record["odcas"]["feed"] is None  # no port opened: no scan taken from anyone
    [said] = [e for e in _events(tmp_path) if e["event"] == "odcas_no_sensor"]
    assert "no-such-world.invalid:15491 does not resolve" in said["reason"], said


def test_a_sensor_port_off_loopback_needs_allow_remote_and_a_pinned_source(tmp_path: Path) -> None:
    key = tmp_path / "swarm.key"
    key.write_text(os.urandom(32).hex())
    key.chmod(0o600)
    mesh = free_udp_ports(2)
    base = [sys.executable, "-m", "companion", "--agent", "0", "--scenario", "odcas-head-on", "--mesh",
            f"udp://127.0.0.1:{mesh[0]}?peers={mesh[1]}", "--swarm-key", str(key), "--duration", "1", "--quiet",
            "--sensor-port", str(free_udp_ports(1)[0]), "--sensor-host", "0.0.0.0"]
    env = {k: v for k, v in os.environ.items() if k != "SWARM_SITL_ALLOW_REMOTE"}
    r = subprocess.run([*base, "--sensor-from", "127.0.0.1:15491"], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "SWARM_SITL_ALLOW_REMOTE=1" in r.stderr, r.stderr
    r = subprocess.run(base, cwd=ROOT, env={**env, "SWARM_SITL_ALLOW_REMOTE": "1"}, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "needs --sensor-from" in r.stderr, r.stderr
