"""docker-compose.yml: generated, committed byte for byte, valid for docker-compose; `swarm-sitl compose`'s
--scenario/--agents; the entrypoint's SMI choice; the build context (.dockerignore); the GCS relay's
listening side that fans MAVLink out between vehicles and ground stations (on loopback); and how the world
and the nodes meet through the runs root (session, control file, hand-over of the files). Tests that need
a Docker engine skip, with the reason, where none answers; the real launch is in test_compose_e2e.py."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import time
import uuid
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink2
from rt_ports import claim_port_offset

from swarm_sitl.cli import main as cli_main
from swarm_sitl.compose import RUNS_MOUNT, SCENARIO_FILE, api_port, plan_compose, render_compose
from swarm_sitl.compose_world import SESSION, SESSION_FRESH_S, WorldError, hand_over, join_run
from swarm_sitl.gcs_relay import MAX_GCS_PEERS, GcsRelay
from swarm_sitl.node import obey_control
from swarm_sitl.runfolder import read_events, read_summary
from swarm_sitl.scenario import load_scenario, parse_scenario, scenario_to_toml, with_agents

REPO = Path(__file__).resolve().parents[2]
DOCKER_COMPOSE = shutil.which("docker-compose")
DOCKER = shutil.which("docker")


def _docker_engine_answers() -> str | None:
    """None when a Docker engine answers, else why not (the skip reason)."""
    if DOCKER is None:
        return "no docker CLI installed"
    try:
        r = subprocess.run([DOCKER, "version", "--format", "{{.Server.Version}}"], capture_output=True, text=True,
                           timeout=20)  # fmt: skip
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"docker engine does not answer: {exc}"
    return None if r.returncode == 0 else f"docker engine does not answer: {(r.stderr or r.stdout).strip()[:200]}"


NO_ENGINE = _docker_engine_answers()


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
    # Each container gets only the keys of its own trust boundaries (sitl_core.keys.HOLDERS).
    targets = {c: set(re.findall(r"target: (\S+)", svc[f"agent-b-{c}"])) for c in ("sim", "fmu", "scm")}
    assert targets["sim"] == {"agent1.smi-core.key", "agent1.link-ap.key"}
    assert targets["fmu"] == {"agent1.smi-core.key", "agent1.smi-scm.key", "agent1.link-scm.key", "agent1.link-ap.key",
                              "agent1.fmu-sign.key"}
    # The companion never holds a key of the layers that police it, only its own identity, and every agent's
    # public keys to check attestations and claims.
    assert not {"agent1.smi-core.key", "agent1.link-ap.key", "agent1.fmu-sign.key"} & targets["scm"]
    assert {"swarm.key", "agent1.smi-scm.key", "agent1.link-scm.key", "agent1.id-sign.key"} <= targets["scm"]
    assert {f"agent{j}.{k}.key" for j in range(3) for k in ("fmu-pub", "id-pub")} <= targets["scm"]
    assert not any(".id-sign." in t and "agent1" not in t for t in targets["scm"])


def test_keys_are_referenced_files_never_inline() -> None:
    text = render_compose(4)
    secrets = text.split("\nsecrets:\n", 1)[1]
    files = re.findall(r"file: (\S+)", secrets)
    assert len(files) == 1 + 8 * 4 and all(f.startswith("./keys/") for f in files)  # swarm + 8 per agent
    assert not re.search(r"[0-9a-f]{32}", text)  # no key material in the file


def test_api_ports_never_collide_with_the_gcs_port() -> None:
    ports = [api_port(i) for i in range(40)]
    assert ports[:10] == list(range(14540, 14550)) and 14550 not in ports and len(set(ports)) == 40
    assert '"127.0.0.1:14710:14710/udp"' in render_compose(12)


def test_sim_services_turn_ipv6_on_for_the_ff11_smi() -> None:
    """Docker sets net.ipv6.conf.{all,lo}.disable_ipv6=1 on a bridge without IPv6: the udpmc:// SMI died."""
    svc = _services(render_compose(2))
    want = '    sysctls:\n      net.ipv6.conf.all.disable_ipv6: "0"\n      net.ipv6.conf.lo.disable_ipv6: "0"\n'
    for a in "ab":
        assert want in svc[f"agent-{a}-sim"]
        # The fmu/scm containers join the sim's namespace: its sysctls are theirs (compose refuses theirs).
        assert "sysctls" not in svc[f"agent-{a}-fmu"] and "sysctls" not in svc[f"agent-{a}-scm"]
        assert "      - gcs-relay" in svc[f"agent-{a}-sim"]  # the GCS link resolves the relay's name at start
    # A companion resolves its mesh peers' names at start: it waits for their sims.
    assert "      - agent-a-fmu\n      - agent-b-sim\n" in svc["agent-a-scm"]
    assert "      - agent-b-fmu\n      - agent-a-sim\n" in svc["agent-b-scm"]
    assert "sysctls" not in svc["gcs-relay"]


def _compose_cli(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    rc = cli_main(["compose", *args])
    out, err = capsys.readouterr()
    return rc, out, err


def test_compose_refuses_a_scenario_whose_agent_count_differs(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, err = _compose_cli(capsys, "--agents", "2", "--scenario", "conops-motor-fault")
    assert rc == 2 and out == ""
    assert len(err.strip().splitlines()) == 1, err
    assert "agents.count" in err and "conops-motor-fault" in err and "4 agents" in err and "--agents is 2" in err


def test_compose_takes_the_count_of_a_scenario_given_alone(tmp_path: Path) -> None:
    plan = plan_compose("link-loss")
    assert plan.agents == load_scenario("link-loss").agents.count and plan.scenario == "link-loss"
    assert plan.scenario_toml is None  # a built-in as is: the containers load it by name
    two = tmp_path / "two.toml"
    two.write_text(scenario_to_toml(with_agents(load_scenario("conops-motor-fault"), 2)), encoding="utf-8")
    plan = plan_compose(str(two))
    assert plan.agents == 2 and plan.scenario_toml is not None  # a file: embedded, the image does not have it
    assert plan_compose(str(two), 2).agents == 2  # both, agreeing


@pytest.mark.parametrize("scenario", ["lying-companion", "odcas-lying-peer"])
def test_compose_takes_the_companions_own_lies(scenario: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """lying_companion / lying_position are told by the agent's own companion process under compose too (its
    companion node switches it: tests/swarm_sitl/test_node.py): `swarm-sitl compose` writes the file."""
    out_file = tmp_path / "c.yml"
    rc, out, err = _compose_cli(capsys, "--scenario", scenario, "-o", str(out_file))
    assert rc == 0 and out_file.exists(), err
    assert plan_compose(scenario).scenario == scenario


def test_compose_with_only_agents_adapts_the_default_and_says_what_it_dropped(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:  # fmt: skip
    out_file = tmp_path / "c.yml"
    rc, out, err = _compose_cli(capsys, "--agents", "2", "-o", str(out_file))
    assert rc == 0 and "2 agents" in out
    assert "agent D dropped" in err  # the ConOps fault on D, who does not exist with 2 agents
    text = out_file.read_text(encoding="utf-8")
    svc = _services(text)
    assert set(svc) == {f"agent-{a}-{c}" for a in "ab" for c in ("sim", "fmu", "scm")} | {"gcs-relay"}
    assert f'"{SCENARIO_FILE}"' in svc["agent-a-sim"] and "SWARM_SITL_SCENARIO_TOML: *scenario" in svc["agent-b-scm"]
    flown = parse_scenario(_embedded_scenario(text))
    assert flown.agents.count == 2 and flown.faults == ()


def _embedded_scenario(text: str) -> str:
    block = text.split("x-scenario: &scenario |\n", 1)[1].split("\nservices:\n", 1)[0]
    return textwrap.dedent(block)


def test_the_default_compose_loads_the_built_in_by_name() -> None:
    plan = plan_compose()
    assert (plan.agents, plan.scenario, plan.scenario_toml) == (4, "conops-motor-fault", None)
    text = render_compose(4)
    assert "x-scenario" not in text and '"conops-motor-fault"' in text


def test_an_embedded_scenario_is_the_scenario_flown() -> None:
    sc = with_agents(load_scenario("conops-motor-fault"), 3)
    text = render_compose(3, scenario=sc.name, scenario_toml=scenario_to_toml(sc))
    assert text == render_compose(3, scenario=sc.name, scenario_toml=scenario_to_toml(sc))  # deterministic
    assert parse_scenario(_embedded_scenario(text)) == parse_scenario(scenario_to_toml(sc))


def test_compose_help_documents_every_option(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        cli_main(["compose", "--help"])
    text = capsys.readouterr().out
    for opt in ("--agents N", "--scenario NAME|PATH", "--output FILE", "-o FILE", "agents.count", "--stack", "--k8s"):
        assert opt in text, opt


@pytest.mark.skipif(DOCKER_COMPOSE is None, reason="docker-compose (Debian package, 1.29) not installed")
def test_docker_compose_reads_the_sysctls_and_the_embedded_scenario(tmp_path: Path) -> None:
    sc = with_agents(load_scenario("conops-motor-fault"), 2)
    (tmp_path / "docker-compose.yml").write_text(render_compose(2, scenario=sc.name, scenario_toml=scenario_to_toml(sc)))
    env = {k: v for k, v in os.environ.items() if not k.startswith("COMPOSE_")}
    r = subprocess.run([str(DOCKER_COMPOSE), "config"], cwd=tmp_path, capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 0, r.stderr
    assert "net.ipv6.conf.lo.disable_ipv6: '0'" in r.stdout or 'net.ipv6.conf.lo.disable_ipv6: "0"' in r.stdout
    assert r.stdout.count("SWARM_SITL_SCENARIO_TOML:") == 7 and "count = 2" in r.stdout  # 6 nodes and the world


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
    assert "network_mode: service:agent-d-sim" in r.stdout and "target: agent3.smi-core.key" in r.stdout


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


def test_entrypoint_writes_an_embedded_scenario(tmp_path: Path) -> None:
    toml = scenario_to_toml(with_agents(load_scenario("conops-motor-fault"), 2))
    target = tmp_path / "run" / "scenario.toml"
    env = {**_fake_ip(tmp_path, True), "SWARM_SITL_COMPONENT": "fmu", "SWARM_SITL_AGENT": "0",
           "SWARM_SITL_SCENARIO_TOML": toml, "SWARM_SITL_SCENARIO_FILE": str(target)}  # fmt: skip
    r = subprocess.run(["sh", str(REPO / "docker" / "entrypoint.sh"), "echo", "run"], env=env, capture_output=True,
                       text=True, timeout=30)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert parse_scenario(target.read_text(encoding="utf-8")) == parse_scenario(toml)


@pytest.mark.parametrize("disabled", ["1", "0"])
def test_entrypoint_says_when_ipv6_is_off_for_the_udpmc_smi(tmp_path: Path, disabled: str) -> None:
    conf = tmp_path / "sys" / "net" / "ipv6" / "conf" / "lo"
    conf.mkdir(parents=True)
    (conf / "disable_ipv6").write_text(disabled + "\n")
    env = {**_fake_ip(tmp_path, False), "SWARM_SITL_COMPONENT": "sim", "SWARM_SITL_AGENT": "1",
           "SWARM_SITL_SYSCTL_DIR": str(tmp_path / "sys")}  # fmt: skip
    r = subprocess.run(["sh", str(REPO / "docker" / "entrypoint.sh"), "echo", "run"], env=env, capture_output=True,
                       text=True, timeout=30)  # fmt: skip
    assert r.returncode == 0 and r.stdout.strip() == "run --smi udpmc://"
    assert ("IPv6 is disabled" in r.stderr) == (disabled == "1"), r.stderr


def test_entrypoint_leaves_the_world_alone(tmp_path: Path) -> None:
    env = {**_fake_ip(tmp_path, False), "SWARM_SITL_COMPONENT": "world"}
    r = subprocess.run(["sh", str(REPO / "docker" / "entrypoint.sh"), "echo", "world"], env=env, capture_output=True,
                       text=True, timeout=30)  # fmt: skip
    assert r.stdout.strip() == "world"


def _udp() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(2.0)
    return s


def _heartbeat(sysid: int) -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
    return bytes(mav.heartbeat_encode(13, 12, 0, 0, 4).pack(mav))


def _listening_relay(vehicles: int) -> GcsRelay:
    """The world's relay as compose runs it: a port per vehicle, ground stations learnt on a listening port."""
    return GcsRelay([0] * vehicles, None, bind_host="127.0.0.1", listen=("127.0.0.1", 0))


def test_gcs_relay_listening_side_fans_out_both_ways_on_loopback() -> None:
    relay = _listening_relay(2)
    v1, v2, gcs = _udp(), _udp(), _udp()
    try:
        gcs.sendto(b"gcs-heartbeat", relay.up.getsockname())  # QGC speaks first on a UDP link with a server address
        deadline = time.monotonic() + 2.0
        while not relay.gcs_peers and time.monotonic() < deadline:
            relay.poll(0.05)
        v1.sendto(_heartbeat(1), relay.down[0].getsockname())
        v2.sendto(_heartbeat(2), relay.down[1].getsockname())
        got = set()
        for _ in range(2):
            relay.poll(0.5)
            got.add(gcs.recvfrom(300)[0])
        assert got == {_heartbeat(1), _heartbeat(2)}  # the GCS sees every vehicle, byte for byte
        assert relay.telemetry[0].datagrams == 1 and relay.telemetry[1].mode != "—"  # and the world reads them
        gcs.sendto(b"cmd", relay.up.getsockname())
        relay.poll(1.0)
        assert v1.recvfrom(100)[0] == b"cmd" and v2.recvfrom(100)[0] == b"cmd"  # and commands reach all of them
    finally:
        relay.close()
        for s in (v1, v2, gcs):
            s.close()


def test_gcs_relay_bounds_its_ground_station_table() -> None:
    relay = _listening_relay(1)
    socks = [_udp() for _ in range(MAX_GCS_PEERS + 6)]
    try:
        for s in socks:
            s.sendto(b"x", relay.up.getsockname())
        deadline = time.monotonic() + 5.0
        while len(relay.gcs_peers) < MAX_GCS_PEERS and time.monotonic() < deadline:
            relay.poll(0.05)
        relay.poll(0.2)
        assert len(relay.gcs_peers) == MAX_GCS_PEERS
        assert list(relay.gcs_peers) == [s.getsockname() for s in socks[-MAX_GCS_PEERS:]]  # the oldest forgotten first
    finally:
        relay.close()
        for s in socks:
            s.close()


def test_secret_files_are_the_names_swarm_sitl_keys_writes(tmp_path: Path) -> None:
    from sitl_core.keys import generate_keys
    from swarm_sitl.compose import secret_names

    written = {p.name for p in generate_keys(tmp_path, 3)}
    wanted = {f for i in range(3) for f in secret_names(i).values()}
    assert wanted == written - {"hub-control.key"}  # the launcher's own: no container is ever given it
    text = render_compose(3, keys_dir=str(tmp_path))
    assert all(f"file: {tmp_path}/{name}" in text for name in wanted) and "hub-control" not in text
    assert "hub_control" not in text


def test_world_command_publishes_its_session_and_keeps_a_valid_run_folder_on_sigterm(tmp_path: Path) -> None:
    """No node ever comes: SIGTERM at the start barrier (`docker-compose down` early) still leaves a folder."""
    runs = tmp_path / "runs"
    p = subprocess.Popen([sys.executable, "-m", "swarm_sitl", "node", "world", "--scenario", "conops-motor-fault",
                          "--runs", str(runs), "--gcs-listen", "127.0.0.1:0", "--bind-host", "127.0.0.1",
                          "--no-report"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         env={**os.environ, "SWARM_SITL_PORT_OFFSET": str(claim_port_offset())})  # fmt: skip
    try:
        deadline = time.monotonic() + 60.0
        while not (runs / SESSION).exists() and time.monotonic() < deadline and p.poll() is None:
            time.sleep(0.1)
        assert (runs / SESSION).exists(), p.communicate(timeout=30)[0] if p.poll() is not None else "no session"
        run = join_run(runs, "test", timeout_s=5.0)
        p.send_signal(signal.SIGTERM)
        out, _ = p.communicate(timeout=60)
        assert p.returncode == 0, out
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert not (runs / SESSION).exists()  # a node that comes later does not join a finished run
    summary = read_summary(run)  # validated against DESIGN §5
    assert summary["mode"] == "realtime" and summary["agents"] == 4
    assert summary["complete"] is False and summary["reason"].startswith("SIGTERM")
    ends = [e for e in read_events(run / "events.jsonl") if e["event"] == "run_end"]
    assert len(ends) == 1 and ends[0]["reason"].startswith("SIGTERM")
    procs = json.loads((run / "processes.json").read_text())
    assert {r["process"] for r in procs} == {f"{a}.{c}" for a in "ABCD" for c in ("vehicle", "fmu", "companion")} | {"world"}


def test_a_node_never_joins_the_session_of_a_world_that_is_gone(tmp_path: Path) -> None:
    (tmp_path / "run-1").mkdir()
    session = tmp_path / SESSION
    session.write_text(json.dumps({"run": "run-1"}))
    old = time.time() - 3 * SESSION_FRESH_S
    os.utime(session, (old, old))  # a killed world stopped refreshing it
    with pytest.raises(WorldError, match="not refreshed"):
        join_run(tmp_path, "A.vehicle", timeout_s=0.5)
    os.utime(session)  # a live world touches it every second
    assert join_run(tmp_path, "A.vehicle", timeout_s=0.5) == tmp_path / "run-1"


def test_a_node_suffers_the_signal_the_world_writes_into_its_control_file(tmp_path: Path) -> None:
    control = tmp_path / "A.companion"
    code = ("import sys, time; from pathlib import Path; from swarm_sitl.node import obey_control\n"
            f"check = obey_control(Path({str(control)!r}))\n"
            "for _ in range(600):\n    check(); time.sleep(0.05)\nsys.exit(3)\n")  # fmt: skip
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        time.sleep(0.5)
        assert p.poll() is None
        control.write_text("SIGKILL")
        p.wait(20)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == -signal.SIGKILL and not control.exists()
    control.write_text("SIGHUP")  # only the faults' signals and SIGTERM (the run ends): anything else is ignored
    obey_control(control)()
    assert control.exists()


def test_a_node_stopped_from_outside_makes_the_world_stop_every_other_node(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:  # fmt: skip
    """down stops containers one by one: the first node's stop request ends the run for all at once."""
    from swarm_sitl.compose_world import ComposeWorld
    from swarm_sitl.node import SignalWatch, request_stop
    from swarm_sitl.runfolder import RunFolder

    monkeypatch.setenv("SWARM_SITL_PORT_OFFSET", str(claim_port_offset()))
    sc = with_agents(load_scenario("conops-motor-fault"), 2)
    folder = RunFolder.create(None, sc.name, root=tmp_path)
    world = ComposeWorld(sc, folder, tmp_path, ("127.0.0.1", 0), bind_host="127.0.0.1")
    try:
        # The node sees a signal whatever handler its component installed (as each installs its SIGTERM one).
        previous = signal.signal(signal.SIGUSR1, lambda signum, frame: None)
        watch = SignalWatch()
        try:
            os.kill(os.getpid(), signal.SIGUSR1)
            assert signal.SIGUSR1 in watch.received()
        finally:
            watch.close()
            signal.signal(signal.SIGUSR1, previous)
        (folder.path / "logs" / "B.vehicle.exit.json").write_text("{}")  # B's vehicle has already ended
        request_stop(folder.path, "A.companion")
        world._stop_all_if_asked()
        assert world.stop_requested and world.end_reason == "SIGTERM to A.companion (docker-compose down or stop)"
        ordered = {p.name for p in (folder.path / "control").iterdir() if p.read_text() == "SIGTERM"}
        assert ordered == {f"{a}.{c}" for a in "AB" for c in ("vehicle", "fmu", "companion")} - {"B.vehicle"}
    finally:
        world.stop()


@pytest.mark.skipif(os.geteuid() != 0, reason="hand_over changes owners: needs root, as in the world container")
def test_the_world_hands_the_run_folder_to_the_owner_of_the_runs_root(tmp_path: Path) -> None:
    run = tmp_path / "run"
    (run / "logs").mkdir(parents=True)
    f = run / "logs" / "A.fmu.log"
    f.write_text("x")
    f.chmod(0o600)
    assert hand_over(run, 12345, 23456) == 3
    for p in (run, run / "logs", f):
        st = p.stat()
        assert (st.st_uid, st.st_gid) == (12345, 23456)
    assert f.stat().st_mode & 0o444 == 0o444 and hand_over(run, 12345, 23456) == 0


@pytest.mark.skipif(os.geteuid() != 0, reason="hand_over changes owners: needs root, as in the world container")
def test_the_hand_over_never_follows_a_link_a_part_planted(tmp_path: Path) -> None:
    """A hostile part's folder holds links to a file and a folder outside the run: root's hand-over changes
    neither target (owner, mode), nor the link, and still hands over the part's real files."""
    secret_dir = tmp_path / "outside"
    secret_dir.mkdir(mode=0o700)
    secret = secret_dir / "hub-control.key"
    secret.write_text("k")
    secret.chmod(0o600)
    run = tmp_path / "run"
    part = run / "logs" / "A.companion"
    part.mkdir(parents=True)
    (part / "A.companion.log").write_text("x")
    (part / "key").symlink_to(secret)
    (part / "dir").symlink_to(secret_dir, target_is_directory=True)
    os.mkfifo(part / "fifo")
    before = [(p.stat().st_uid, p.stat().st_gid, p.stat().st_mode) for p in (secret, secret_dir)]
    assert hand_over(run, 12345, 23456) == 4  # run, logs, the part's folder and its log; no link, no fifo
    assert [(p.stat().st_uid, p.stat().st_gid, p.stat().st_mode) for p in (secret, secret_dir)] == before
    assert (part / "key").lstat().st_uid == 0 and (part / "A.companion.log").stat().st_uid == 12345


def test_every_container_mounts_the_runs_root_and_the_world_is_stopped_last() -> None:
    text = render_compose(2)
    svc = _services(text)
    for name, body in svc.items():
        assert f'      - "./runs:{RUNS_MOUNT}"' in body, name
    for a, i in (("a", 0), ("b", 1)):
        for c in ("sim", "fmu", "scm"):
            assert '"--runs"\n      - "/runs"' in svc[f"agent-{a}-{c}"]
        assert f'"udpout://gcs-relay:{15500 + 10 * i}"' in svc[f"agent-{a}-sim"]  # a port per vehicle: the world tells them apart
        assert "      - gcs-relay" in svc[f"agent-{a}-sim"]  # down stops the world after every agent
    world = svc["gcs-relay"]
    assert '"node"\n      - "world"' in world and "stop_grace_period:" in world and "secrets:" not in world
    shifted = _services(render_compose(2, host_port_offset=3000, runs_dir="/tmp/r", context="/src"))
    assert '"127.0.0.1:17550:14550/udp"' in shifted["gcs-relay"] and '"127.0.0.1:17541:14541/udp"' in shifted["agent-b-sim"]
    assert '"/tmp/r:/runs"' in shifted["agent-a-fmu"] and "context: /src" in shifted["agent-a-fmu"]


# ---------------------------------------------------------------- build context (.dockerignore)


def _dockerignore_patterns(path: Path) -> list[tuple[bool, str]]:
    out = []
    for raw in path.read_text(encoding="utf-8").splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        neg = line.startswith("!")
        out.append((neg, os.path.normpath(line.lstrip("!").strip()).lstrip("/")))
    return out


def _pattern_matches(pattern: str, path: str) -> bool:
    """Docker's rule: a pattern matches a path or any of its parent directories; ** spans directories."""
    rx = re.escape(pattern).replace(r"\*\*/", "(.*/)?").replace(r"\*\*", ".*").replace(r"\*", "[^/]*")
    rx = rx.replace(r"\?", "[^/]")
    parts = path.split("/")
    return any(re.fullmatch(rx, "/".join(parts[:i])) for i in range(1, len(parts) + 1))


def _excluded(patterns: list[tuple[bool, str]], path: str) -> bool:
    excluded = False
    for neg, pat in patterns:  # the last matching line wins
        if _pattern_matches(pat, path):
            excluded = not neg
    return excluded


NEVER_IN_CONTEXT = ["keys/swarm.key", "keys/agent0.link.key", ".venv/bin/python", ".venv/lib/python3.11/site-packages/x.py",
                    "runs/conops-motor-fault-1/summary.json", ".git/HEAD", "tests/swarm_sitl/test_compose.py",
                    ".pytest_cache/v/x", ".mypy_cache/3.11/x.json", "swarm_sitl/__pycache__/cli.cpython-311.pyc",
                    "companion/_generated/swarm_mesh.py", "swarm_sitl.egg-info/PKG-INFO", "sitl_core/keys/a.key",
                    "swarm_sitl/agent0.smi.key", ".hypothesis/examples/x", "my-notes.txt"]  # fmt: skip
ALWAYS_IN_CONTEXT = ["pyproject.toml", "sitl_core/links.py", "swarm_sitl/compose.py", "companion/dialect/swarm_mesh.xml",
                     "swarm_proto/smi.dbc", "sim_bridge/__init__.py", "scenarios/conops-motor-fault.toml",
                     "docker/entrypoint.sh"]  # fmt: skip


def test_dockerignore_keeps_keys_and_the_venv_out_of_the_build_context() -> None:
    patterns = _dockerignore_patterns(REPO / ".dockerignore")
    for p in NEVER_IN_CONTEXT:
        assert _excluded(patterns, p), p
    for p in ALWAYS_IN_CONTEXT:
        assert not _excluded(patterns, p), p
    # BuildKit reads docker/Dockerfile.dockerignore instead: the same rules.
    assert _dockerignore_patterns(REPO / "docker" / "Dockerfile.dockerignore") == patterns


def test_everything_the_dockerfile_copies_is_in_the_context() -> None:
    patterns = _dockerignore_patterns(REPO / ".dockerignore")
    sources = re.findall(r"^COPY (?!--from)(\S+) ", (REPO / "docker" / "Dockerfile").read_text(), flags=re.M)
    assert sources and all(not _excluded(patterns, s) and (REPO / s).exists() for s in sources), sources


def test_the_pattern_matcher_follows_dockers_rules() -> None:
    assert _pattern_matches("*", "keys/swarm.key") and _pattern_matches("**/*.key", "a/b/c.key")
    assert _pattern_matches("**/keys", "keys") and not _pattern_matches("*.key", "a/x.key")


@pytest.mark.skipif(NO_ENGINE is not None, reason=str(NO_ENGINE))
def test_docker_sends_no_keys_and_no_venv_to_the_builder(tmp_path: Path) -> None:
    """The real engine's reading of .dockerignore: a FROM-scratch image of the context, listed."""
    ctx = tmp_path / "ctx"
    for p in NEVER_IN_CONTEXT + ALWAYS_IN_CONTEXT:
        (ctx / p).parent.mkdir(parents=True, exist_ok=True)
        (ctx / p).write_text("x")
    shutil.copy(REPO / ".dockerignore", ctx / ".dockerignore")
    tag = f"swarm-sitl-context-probe:{uuid.uuid4().hex[:8]}"
    env = {**os.environ, "DOCKER_BUILDKIT": "0"}  # docker-compose 1.29's legacy builder
    r = subprocess.run([str(DOCKER), "build", "-q", "-t", tag, "-f", "-", str(ctx)], input="FROM scratch\nCOPY . /ctx/\n",
                       capture_output=True, text=True, timeout=300, env=env)  # fmt: skip
    assert r.returncode == 0, r.stderr
    cid = ""
    try:
        cid = subprocess.run([str(DOCKER), "create", tag, "none"], capture_output=True, text=True, check=True).stdout.strip()
        listing = subprocess.run(f"{DOCKER} export {cid} | tar -t", shell=True, capture_output=True, text=True, check=True)
        files = {f.removeprefix("ctx/") for f in listing.stdout.split() if f.startswith("ctx/") and not f.endswith("/")}
        assert files == set(ALWAYS_IN_CONTEXT), sorted(files)
    finally:
        if cid:
            subprocess.run([str(DOCKER), "rm", cid], capture_output=True)
        subprocess.run([str(DOCKER), "rmi", tag], capture_output=True)


@pytest.mark.skipif(NO_ENGINE is not None, reason=str(NO_ENGINE))
def test_the_built_image_has_no_keys_and_no_compiler() -> None:
    """On the image `docker-compose build` made (skips when there is none: building takes minutes)."""
    probe = subprocess.run([str(DOCKER), "image", "inspect", "swarm-sitl:latest"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip("image swarm-sitl:latest not built (docker-compose build)")
    script = ("find / -xdev \\( -name '*.key' -o -name keys -o -name .venv -o -name .git \\) -print 2>/dev/null; "
              "for c in gcc cc g++ make; do command -v $c; done; "
              "python -B -c 'import sim_bridge.process, fmu_gateway.__main__, companion.__main__, swarm_sitl.node'")  # fmt: skip
    r = subprocess.run([str(DOCKER), "run", "--rm", "--network", "none", "--entrypoint", "sh", "swarm-sitl:latest", "-c",
                        script], capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "", r.stdout


def test_python_m_compose_is_the_same_command() -> None:
    r = subprocess.run([sys.executable, "-m", "swarm_sitl.compose", "--agents", "3", "--scenario", "conops-motor-fault"],
                       capture_output=True, text=True, timeout=60, cwd=REPO)  # fmt: skip
    assert r.returncode == 2 and "agents.count" in r.stderr


# ---------------------------------------------------------------- many hosts: swarm-mode stack, Kubernetes


def _yaml() -> object:
    return pytest.importorskip("yaml", reason="PyYAML not installed")


def test_stack_file_runs_one_container_per_agent_on_an_overlay_network() -> None:
    from swarm_sitl.deploy import agent_secrets, render_stack

    yaml = _yaml()
    text = render_stack(3)
    doc = yaml.safe_load(text)  # type: ignore[attr-defined]
    assert doc["version"] == "3.8" and doc["networks"]["swarm"]["driver"] == "overlay"
    assert set(doc["services"]) == {"agent-a", "agent-b", "agent-c", "gcs-relay"}
    for i, x in enumerate("abc"):
        svc = doc["services"][f"agent-{x}"]
        assert svc["command"][:3] == ["swarm-sitl", "node", "agent"] and "network_mode" not in svc
        assert f"udpout://gcs-relay:{15500 + 10 * i}" in svc["command"]
        assert svc["environment"]["SWARM_SITL_MESH_PEERS"] == ",".join(f"agent-{y}:14600" for y in "abc" if y != x)
        targets = {s["target"] for s in svc["secrets"]}
        assert targets == {f for fs in agent_secrets(i, 3).values() for f in fs}
        assert all(s["mode"] == 0o400 and s["source"] in doc["secrets"] for s in svc["secrets"])
        assert svc["deploy"]["replicas"] == 1 and svc["volumes"][0]["target"] == RUNS_MOUNT
        # The one-container agent needs no capability (udpmc:// SMI, never vcan): without NET_ADMIN and NET_RAW
        # a hostile agent cannot put the world's address on its interface or forge it to pass a peer's pin.
        assert "cap_add" not in svc and set(svc["cap_drop"]) == {"NET_ADMIN", "NET_RAW"}
    assert doc["services"]["gcs-relay"]["command"][:3] == ["swarm-sitl", "node", "world"]
    assert all(v["file"].startswith("./keys/") for v in doc["secrets"].values())
    assert not re.search(r"[0-9a-f]{32}", text)


@pytest.mark.skipif(DOCKER_COMPOSE is None, reason="docker-compose (Debian package, 1.29) not installed")
def test_docker_compose_validates_the_stack_file(tmp_path: Path) -> None:
    from swarm_sitl.deploy import render_stack

    (tmp_path / "docker-compose.yml").write_text(render_stack(2))
    env = {k: v for k, v in os.environ.items() if not k.startswith("COMPOSE_")}
    r = subprocess.run([str(DOCKER_COMPOSE), "config", "--services"], cwd=tmp_path, capture_output=True, text=True,
                       timeout=60, env=env)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert set(r.stdout.split()) == {"agent-a", "agent-b", "gcs-relay"}


def test_the_agent_node_starts_the_three_component_nodes() -> None:
    from swarm_sitl.node import _parser, agent_children

    a = _parser().parse_args(["sim_bridge", "--agent", "2", "--smi", "udpmc://", "--runs", "/runs", "--gcs-url",
                              "udpout://gcs-relay:15520", "--mesh-bind", "0.0.0.0:14600"])  # fmt: skip
    children = agent_children(a)
    assert [c[4] for c in children] == ["sim_bridge", "fmu_gateway", "companion"]
    for c in children:
        ns = _parser().parse_args(c[4:])  # each is a `swarm-sitl node COMPONENT` the same parser accepts
        assert (ns.agent, ns.runs, ns.smi) == (2, "/runs", "udpmc://")
    assert "udpout://gcs-relay:15520" in children[0] and "0.0.0.0:14600" in children[2]


def test_kubernetes_manifests_a_pod_per_agent_a_secret_per_trust_boundary() -> None:
    from swarm_sitl.deploy import agent_secrets, render_k8s

    yaml = _yaml()
    sc = with_agents(load_scenario("conops-motor-fault"), 3)
    files = render_k8s(3, scenario=sc.name, scenario_toml=scenario_to_toml(sc))
    docs = [d for d in yaml.safe_load_all(files["swarm-sitl.yaml"]) if d]  # type: ignore[attr-defined]
    for d in docs:
        assert {"apiVersion", "kind", "metadata"} <= set(d) and d["metadata"]["name"], d
    by = {(d["kind"], d["metadata"]["name"]): d for d in docs}
    headless = by[("Service", "swarm")]["spec"]
    assert headless["clusterIP"] == "None" and headless["selector"] == {"app": "swarm-sitl", "role": "agent"}
    assert by[("PersistentVolumeClaim", "swarm-sitl-runs")]["spec"]["accessModes"] == ["ReadWriteMany"]
    assert parse_scenario(by[("ConfigMap", "swarm-sitl-scenario")]["data"]["scenario.toml"]).agents.count == 3
    kust = yaml.safe_load(files["kustomization.yaml"])  # type: ignore[attr-defined]
    assert kust["resources"] == ["swarm-sitl.yaml"] and kust["generatorOptions"]["disableNameSuffixHash"] is True
    generated = {g["name"]: [f.split("=", 1)[0] for f in g["files"]] for g in kust["secretGenerator"]}
    for i, x in enumerate("abc"):
        sts = by[("StatefulSet", f"agent-{x}")]["spec"]
        assert sts["serviceName"] == "swarm" and sts["replicas"] == 1
        assert sts["selector"]["matchLabels"] == sts["template"]["metadata"]["labels"]
        pod = sts["template"]["spec"]
        assert [c["name"] for c in pod["containers"]] == ["sim", "fmu", "scm"]
        secret_of = {v["name"]: v["secret"]["secretName"] for v in pod["volumes"] if "secret" in v}
        for c, part in (("sim", "vehicle"), ("fmu", "fmu"), ("scm", "companion")):
            (cont,) = [k for k in pod["containers"] if k["name"] == c]
            mounts = {m["mountPath"]: m["name"] for m in cont["volumeMounts"]}
            assert set(mounts) == {"/run/secrets", RUNS_MOUNT}
            # Only this container's trust boundaries, exactly sitl_core.keys.HOLDERS.
            assert generated[secret_of[mounts["/run/secrets"]]] == agent_secrets(i, 3)[part]
            assert cont["args"][:3] == ["swarm-sitl", "node", {"sim": "sim_bridge", "fmu": "fmu_gateway",
                                                                "scm": "companion"}[c]]  # fmt: skip
        scm_env = {e["name"]: e.get("value") for e in pod["containers"][2]["env"]}
        assert scm_env["SWARM_SITL_MESH_PEERS"] == ",".join(f"agent-{y}-0.swarm:14600" for y in "abc" if y != x)
        assert pod["containers"][0]["securityContext"]["capabilities"]["add"] == ["NET_ADMIN"]
    relay = by[("Service", "gcs-relay")]["spec"]
    assert {p["port"] for p in relay["ports"]} == {14550, 15500, 15510, 15520}
    assert all(p["protocol"] == "UDP" for p in relay["ports"])
    assert by[("StatefulSet", "gcs-relay")]["spec"]["template"]["spec"]["containers"][0]["args"][:3] == [
        "swarm-sitl", "node", "world"]
    # Each Secret key is the file name `swarm-sitl keys` writes, read from ./keys beside the kustomization.
    assert all(f == "{0}=keys/{0}".format(f.split("=")[0]) for g in kust["secretGenerator"] for f in g["files"])
    assert not re.search(r"[0-9a-f]{32}", files["swarm-sitl.yaml"] + files["kustomization.yaml"])


def test_compose_k8s_and_stack_write_their_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "k8s"
    rc, text, _ = _compose_cli(capsys, "--agents", "2", "--k8s", "-o", str(out))
    assert rc == 0 and "kubectl apply -k" in text
    assert {p.name for p in out.iterdir()} == {"swarm-sitl.yaml", "kustomization.yaml"}
    stack = tmp_path / "stack.yml"
    rc, text, _ = _compose_cli(capsys, "--agents", "2", "--stack", "-o", str(stack))
    assert rc == 0 and '"agent-b"' in stack.read_text() and "docker stack deploy" in text
    with pytest.raises(SystemExit):
        cli_main(["compose", "--stack", "--k8s"])  # one kind of file at a time


def test_a_part_log_that_is_a_link_is_read_as_no_record(tmp_path: Path) -> None:
    """The world reads each part's exit line from the part's own folder: a link planted there in place of
    the log (here to another part's record) is not read through."""
    from swarm_sitl.realtime import log_figures

    other = tmp_path / "A.fmu.log"
    other.write_text('{"sim_s": 36.0, "late_ticks": 0}\n')
    planted = tmp_path / "A.companion.log"
    planted.symlink_to(other)
    assert log_figures(other) == {"sim_s": 36.0, "late_ticks": 0} and log_figures(planted) == {}


def test_the_world_refuses_a_port_offset_in_the_ephemeral_range_in_one_line(tmp_path: Path,
                                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    from swarm_sitl.compose_world import world_main

    monkeypatch.setenv("SWARM_SITL_PORT_OFFSET", "40000")
    with pytest.raises(WorldError, match=r"SWARM_SITL_PORT_OFFSET=40000: expected 0\.\."):
        world_main(["--scenario", "conops-motor-fault", "--runs", str(tmp_path / "runs")])
    assert not (tmp_path / "runs").exists()  # refused before any run folder is made
