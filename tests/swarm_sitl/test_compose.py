"""docker-compose.yml: generated, committed byte for byte, valid for docker-compose; the entrypoint's SMI
choice; and the GCS relay that fans MAVLink out between vehicles and ground stations (on loopback)."""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import time
from pathlib import Path

import pytest

from swarm_sitl.compose import GcsRelay, api_port, render_compose

REPO = Path(__file__).resolve().parents[2]
DOCKER_COMPOSE = shutil.which("docker-compose")


def _services(text: str) -> dict[str, str]:
    """Top-level service name -> its block of text."""
    body = text.split("\nservices:\n", 1)[1].split("\nnetworks:\n", 1)[0]
    parts = re.split(r"^  ([a-z0-9-]+):\n", body, flags=re.M)
    return dict(zip(parts[1::2], parts[2::2], strict=True))


def test_committed_compose_file_is_render_compose_4() -> None:
    assert (REPO / "docker-compose.yml").read_text(encoding="utf-8") == render_compose(4)


def test_three_components_per_agent_sharing_the_sims_namespace() -> None:
    text = render_compose(3)
    assert text == render_compose(3)  # deterministic
    svc = _services(text)
    assert set(svc) == {f"agent-{a}-{c}" for a in "abc" for c in ("sim", "fmu", "scm")} | {"gcs-relay"}
    for a in "abc":
        assert 'network_mode: "service:agent-' + a + '-sim"' in svc[f"agent-{a}-fmu"]
        assert 'network_mode: "service:agent-' + a + '-sim"' in svc[f"agent-{a}-scm"]
        assert "network_mode" not in svc[f"agent-{a}-sim"] and "NET_ADMIN" in svc[f"agent-{a}-sim"]
        assert "ports:" not in svc[f"agent-{a}-fmu"]  # only the namespace owner can publish
    assert '"127.0.0.1:14540:14540/udp"' in svc["agent-a-sim"] and '"127.0.0.1:14542:14542/udp"' in svc["agent-c-sim"]
    assert '"127.0.0.1:14550:14550/udp"' in svc["gcs-relay"]
    # The mesh is unicast to the other agents by service name; nobody lists itself.
    assert 'SWARM_SITL_MESH_PEERS: "agent-a-sim:14600,agent-c-sim:14600"' in svc["agent-b-scm"]
    # Each container gets only its agent's keys; only the companion holds the swarm key.
    assert "agent1.link.key" in svc["agent-b-fmu"] and "agent0" not in svc["agent-b-fmu"]
    assert "swarm.key" in svc["agent-b-scm"] and "swarm.key" not in svc["agent-b-sim"]


def test_keys_are_referenced_files_never_inline() -> None:
    text = render_compose(4)
    secrets = text.split("\nsecrets:\n", 1)[1]
    files = re.findall(r"file: (\S+)", secrets)
    assert len(files) == 1 + 2 * 4 and all(f.startswith("./keys/") for f in files)
    assert not re.search(r"[0-9a-f]{32}", text)  # no key material in the file


def test_api_ports_never_collide_with_the_gcs_port() -> None:
    ports = [api_port(i) for i in range(40)]
    assert ports[:10] == list(range(14540, 14550)) and 14550 not in ports and len(set(ports)) == 40
    assert '"127.0.0.1:14710:14710/udp"' in render_compose(12)


@pytest.mark.skipif(DOCKER_COMPOSE is None, reason="docker-compose (Debian package, 1.29) not installed")
@pytest.mark.parametrize("agents", [4, 12])
def test_docker_compose_config_accepts_it(tmp_path: Path, agents: int) -> None:
    (tmp_path / "docker-compose.yml").write_text(render_compose(agents))
    env = {k: v for k, v in os.environ.items() if not k.startswith("COMPOSE_")}
    r = subprocess.run([str(DOCKER_COMPOSE), "config", "--services"], cwd=tmp_path, capture_output=True, text=True,
                       timeout=60, env=env)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert len(r.stdout.split()) == 3 * agents + 1
    r = subprocess.run([str(DOCKER_COMPOSE), "config"], cwd=tmp_path, capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 0, r.stderr
    assert "network_mode: service:agent-d-sim" in r.stdout and "target: agent3.smi.key" in r.stdout


def _fake_ip(tmp_path: Path, vcan_exists: bool) -> dict[str, str]:
    """An `ip` stand-in so the test never touches the host's links: `show vcan0` answers as told, `add` fails."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(exist_ok=True)
    ip = bin_dir / "ip"
    ip.write_text(f"#!/bin/sh\ncase \"$*\" in 'link show vcan0') exit {0 if vcan_exists else 1};; esac\nexit 2\n")
    ip.chmod(0o755)
    sleep = bin_dir / "sleep"  # keep the fmu/scm wait for vcan0 short in the test
    sleep.write_text("#!/bin/sh\nexit 0\n")
    sleep.chmod(0o755)
    return {"PATH": f"{bin_dir}:{os.environ['PATH']}"}


@pytest.mark.parametrize(
    ("component", "vcan", "want"),
    [("sim", False, "udpmc://"), ("sim", True, "socketcan://vcan0"), ("fmu", True, "socketcan://vcan0"),
     ("scm", False, "udpmc://")],  # fmt: skip
)
def test_entrypoint_picks_the_smi_transport(tmp_path: Path, component: str, vcan: bool, want: str) -> None:
    env = {**_fake_ip(tmp_path, vcan), "SWARM_SITL_COMPONENT": component, "SWARM_SITL_AGENT": "0", "SWARM_SITL_SMI": "auto"}
    r = subprocess.run(["sh", str(REPO / "docker" / "entrypoint.sh"), "echo", "run"], env=env, capture_output=True,
                       text=True, timeout=30)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == f"run --smi {want}"


def test_entrypoint_leaves_the_relay_alone(tmp_path: Path) -> None:
    env = {**_fake_ip(tmp_path, False), "SWARM_SITL_COMPONENT": "relay"}
    r = subprocess.run(["sh", str(REPO / "docker" / "entrypoint.sh"), "echo", "relay"], env=env, capture_output=True,
                       text=True, timeout=30)  # fmt: skip
    assert r.stdout.strip() == "relay"


def _udp() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(2.0)
    return s


def test_gcs_relay_fans_out_both_ways_on_loopback() -> None:
    relay = GcsRelay(("127.0.0.1", 0), ("127.0.0.1", 0))
    v1, v2, gcs = _udp(), _udp(), _udp()
    try:
        gcs.sendto(b"gcs-heartbeat", relay.gcs_addr)  # QGC speaks first on a UDP link with a server address
        v1.sendto(b"hb-1", relay.vehicle_addr)
        v2.sendto(b"hb-2", relay.vehicle_addr)
        deadline = time.monotonic() + 2.0
        while (len(relay.vehicles) < 2 or not relay.gcs) and time.monotonic() < deadline:
            relay.poll(0.05)
        got = {gcs.recvfrom(100)[0], gcs.recvfrom(100)[0]}
        assert got == {b"hb-1", b"hb-2"}  # the GCS sees every vehicle
        gcs.sendto(b"cmd", relay.gcs_addr)
        relay.poll(1.0)
        assert v1.recvfrom(100)[0] == b"cmd" and v2.recvfrom(100)[0] == b"cmd"  # and commands reach all of them
    finally:
        relay.close()
        for s in (v1, v2, gcs):
            s.close()


def test_gcs_relay_bounds_its_peer_tables() -> None:
    relay = GcsRelay(("127.0.0.1", 0), ("127.0.0.1", 0), max_peers=3)
    socks = [_udp() for _ in range(6)]
    try:
        for s in socks:
            s.sendto(b"x", relay.vehicle_addr)
        deadline = time.monotonic() + 2.0
        seen = 0
        while seen < 6 and time.monotonic() < deadline:
            seen += relay.poll(0.05)
        assert seen == 6 and len(relay.vehicles) == 3
        assert list(relay.vehicles) == [s.getsockname() for s in socks[-3:]]  # the oldest forgotten first
    finally:
        relay.close()
        for s in socks:
            s.close()


def test_secret_files_are_the_names_swarm_sitl_keys_writes(tmp_path: Path) -> None:
    from sitl_core.keys import generate_keys
    from swarm_sitl.compose import secret_names

    written = {p.name for p in generate_keys(tmp_path, 3)}
    wanted = {f for i in range(3) for f in secret_names(i).values()}
    assert wanted == written
    text = render_compose(3, keys_dir=str(tmp_path))
    assert all(f"file: {tmp_path}/{name}" in text for name in written)


def test_relay_command_starts_and_stops_by_itself() -> None:
    import sys

    r = subprocess.run([sys.executable, "-m", "swarm_sitl.compose", "relay", "--gcs", "127.0.0.1:0", "--vehicles",
                        "127.0.0.1:0", "--max-s", "0.3"], capture_output=True, text=True, timeout=30)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("gcs-relay: vehicles -> 127.0.0.1:")
