"""`swarm-sitl node`: what each docker-compose container runs is accepted by that component's own parser,
matches the compose file, and a node actually starts and stops."""

from __future__ import annotations

import argparse
import subprocess
import sys

import pytest
from conftest import free_udp6_port
from rt_ports import claim_port_offset

from sitl_core.keys import generate_keys
from swarm_sitl.compose import component_command
from swarm_sitl.node import COMPONENTS, component_argv
from swarm_sitl.scenario import load_scenario


def _ns(**kw):
    base = {"scenario": "conops-motor-fault", "api_url": None, "gcs_url": None, "mesh_bind": None, "speed": 1.0}
    return argparse.Namespace(**{**base, **kw})


def _component_parser(component: str) -> argparse.ArgumentParser:
    if component == "sim_bridge":
        from sim_bridge.process import build_parser
    elif component == "fmu_gateway":
        from fmu_gateway.__main__ import build_parser
    else:
        from companion.__main__ import _parser as build_parser
    return build_parser()


@pytest.mark.parametrize("component", COMPONENTS)
def test_component_argv_is_accepted_by_the_components_own_parser(component, tmp_path):
    sc = load_scenario("conops-motor-fault")
    argv = component_argv(component, sc, 3, str(tmp_path), "udpmc://", _ns(
        api_url="udpin://0.0.0.0:14543", gcs_url="udpout://gcs-relay:14560", mesh_bind="0.0.0.0:14600"))
    ns = _component_parser(component).parse_args(argv)  # an unknown or malformed flag exits here
    assert str(tmp_path) in " ".join(argv)
    assert vars(ns)  # parsed into the component's own options


def test_compose_commands_are_node_commands():
    for comp, name in (("sim", "sim_bridge"), ("fmu", "fmu_gateway"), ("scm", "companion")):
        cmd = component_command(comp, 1, "conops-motor-fault")
        assert cmd[:3] == ["swarm-sitl", "node", name] and "--agent" in cmd


def test_unknown_agent_is_refused():
    r = subprocess.run([sys.executable, "-m", "swarm_sitl", "node", "fmu_gateway", "--agent", "9", "--smi", "udpmc://"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--agent 9" in r.stderr


def test_fmu_node_starts_and_stops_on_sigterm(tmp_path):
    generate_keys(tmp_path, 4)
    p = subprocess.Popen([sys.executable, "-m", "swarm_sitl", "node", "fmu_gateway", "--agent", "1", "--keys",
                          str(tmp_path), "--smi", f"udpmc://[ff11:7079:7468:6f6e:6465:6d6f:6d63:6173]:{free_udp6_port()}"],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        import time

        time.sleep(4.0)
        assert p.poll() is None, p.stdout.read() if p.stdout else ""
        p.terminate()
        p.wait(20)
        assert p.returncode in (0, -15)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def _free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


NODE_FAULTS = """
[[faults]]
t_s = 2.0
agent = "B"
kind = "motor_efficiency"
instance = 5
magnitude = 0.4

[[faults]]
t_s = 2.5
agent = "B"
kind = "scm_crash"

[[faults]]
t_s = 2.5
agent = "B"
kind = "forged_bid"

[[faults]]
t_s = 1.0
agent = "A"
kind = "motor_off"
instance = 2
"""


def test_the_vehicle_node_plays_its_own_agents_faults_on_a_real_vehicle(tmp_path):
    """swarm_sitl.node_faults against a real vehicle process: B's motor fault as MAV_CMD_INJECT_FAILURE on
    its API link (after SYS_FAILURE_EN), its companion's crash through the control file, an attack logged
    as not played, and A's fault left to A's node. Asserted on the events and the vehicle's answer."""
    import time

    from swarm_sitl.node_faults import VehicleNodeFaults
    from swarm_sitl.runfolder import read_events
    from swarm_sitl.scenario import parse_scenario, scenario_to_toml, with_agents

    base = scenario_to_toml(with_agents(load_scenario("conops-motor-fault"), 2)).split("[[faults]]")[0]
    sc = parse_scenario(base + NODE_FAULTS)
    port = _free_udp_port()
    vehicle = subprocess.Popen([sys.executable, "-m", "sim_bridge", "--id", "1", "--api", f"udpin://127.0.0.1:{port}",
                                "--gcs", "none", "--duration", "120"], stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)  # fmt: skip
    run = tmp_path / "run"
    for d in ("events", "control", "logs"):
        (run / d).mkdir(parents=True)
    faults = None
    try:
        assert vehicle.stdout is not None
        line = vehicle.stdout.readline()  # "vehicle 1 sysid 2 ready ...": its loop polls the API link now
        assert "ready" in line, line
        start = run / "logs" / "start.B.vehicle"
        start.write_text(f"{time.time():.6f}")
        faults = VehicleNodeFaults(sc, 1, run, start, 1.0, f"udpin://0.0.0.0:{port}")
        deadline = time.monotonic() + 60.0  # bounded; the end is decided by the events, not a time
        while time.monotonic() < deadline and (faults.executor.pending or faults.injections.pending):
            faults.step()
            time.sleep(0.02)
    finally:
        if faults is not None:
            faults.close()
        vehicle.terminate()
        vehicle.wait(30)
    events = read_events(run / "events" / "B.world.jsonl")
    assert {e["agent"] for e in events} == {1} and {e["source"] for e in events} == {"world"}
    onsets = [(e["kind"], e["instance"], e["magnitude"]) for e in events if e["event"] == "fault_onset"]
    assert onsets == [("motor_efficiency", 5, 0.4), ("scm_crash", 0, 1.0), ("forged_bid", 0, 1.0)]
    inj = {e["kind"]: e for e in events if e["event"] == "fault_injection"}
    assert inj["motor_efficiency"]["via"] == "MAV_CMD_INJECT_FAILURE"
    assert inj["motor_efficiency"]["result"] == 0, inj  # MAV_RESULT_ACCEPTED: the vehicle took it
    assert inj["scm_crash"]["process"] == "B.companion" and (run / "control" / "B.companion").read_text() == "SIGKILL"
    assert inj["forged_bid"]["via"] == "none" and "not supported under compose" in inj["forged_bid"]["result"]
    assert not (run / "events" / "A.world.jsonl").exists()


def test_a_vehicle_node_without_a_udpin_api_link_cannot_inject_and_says_so(tmp_path):
    from swarm_proto.errors import UserError
    from swarm_sitl.node_faults import VehicleCommand

    with pytest.raises(UserError, match="udpin://HOST:PORT"):
        VehicleCommand("udpout://127.0.0.1:14541", 2)
    with pytest.raises(UserError, match="udpin://HOST:PORT"):
        VehicleCommand(None, 2)


def test_the_companion_node_plays_its_own_agents_rogue_setpoints_to_its_gateway_port(tmp_path):
    """swarm_sitl.node_faults.CompanionNodeFaults: B's scm_rogue_setpoint from B's companion node, signed with
    B's link-scm key on the rogue's own stream, at 10 Hz for its 1 s (10 ticks), to B's gateway SCM port
    (a verifying endpoint with the gateway's key); the vehicle node leaves it alone."""
    import time

    from sitl_core import keys as keystore
    from sitl_core.links import UdpLink
    from sitl_core.mav import MavEndpoint
    from swarm_sitl.node_faults import CompanionNodeFaults, VehicleNodeFaults
    from swarm_sitl.realtime import Ports
    from swarm_sitl.runfolder import read_events
    from swarm_sitl.scenario import parse_scenario, scenario_to_toml, with_agents

    base = scenario_to_toml(with_agents(load_scenario("conops-motor-fault"), 2)).split("[[faults]]")[0]
    sc = parse_scenario(base + '[[faults]]\nt_s = 0.3\nagent = "B"\nkind = "scm_rogue_setpoint"\nmagnitude = 30.0\n'
                        "duration_s = 1.0\n")  # fmt: skip
    assert not VehicleNodeFaults.wanted(sc, 1) and CompanionNodeFaults.wanted(sc, 1)
    generate_keys(tmp_path / "keys", 2)
    ports = Ports(claim_port_offset())
    gw = UdpLink(f"udpin://127.0.0.1:{ports.gw_scm(1)}")
    gw_ep = MavEndpoint(gw, 2, 1, key=keystore.load(tmp_path / "keys", "link-scm", 1), clock=time.time)
    run = tmp_path / "run"
    for d in ("events", "control", "logs"):
        (run / d).mkdir(parents=True)
    start = run / "logs" / "start.B.companion"
    start.write_text(f"{time.time():.6f}")
    faults = CompanionNodeFaults(sc, 1, run, start, 1.0, str(tmp_path / "keys"), ports)
    seen = []
    try:
        deadline = time.monotonic() + 30.0  # bounded; the end is the attack's own (its ticks), not a time
        while time.monotonic() < deadline and (faults.executor.pending or faults.attacker.running):
            faults.step()
            seen += [m for m in gw_ep.recv() if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
            time.sleep(0.02)
        time.sleep(0.1)
        seen += [m for m in gw_ep.recv() if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    finally:
        faults.close()
        gw.close()
    events = read_events(run / "events" / "B-scm.world.jsonl")
    assert [(e["event"], e["kind"]) for e in events] == [("fault_onset", "scm_rogue_setpoint"),
                                                         ("fault_injection", "scm_rogue_setpoint"),
                                                         ("attack_end", "scm_rogue_setpoint")], events
    assert events[1]["via"] == "gateway SCM port" and events[2]["sent"] == 10
    assert len(seen) == 10 and gw_ep.counters.accepted_signed == 10  # B's link key verifies every one


def test_the_companion_node_switches_its_own_companions_lies_through_its_control_file(tmp_path):
    """Under compose agent X's companion node plays X's lying_companion / lying_position (the vehicle node
    leaves them alone): at the lie's onset it writes <run>/control/<X.companion.lie>, the file X's companion
    process is started to read (--lie-control) and tells the lie from (swarm_sitl.companion_lie; its
    process test: tests/companion/test_main.py)."""
    import time

    from swarm_sitl.companion_lie import pending_lies, read_lie
    from swarm_sitl.node import companion_lie_args
    from swarm_sitl.node_faults import CompanionNodeFaults, VehicleNodeFaults
    from swarm_sitl.runfolder import read_events
    from swarm_sitl.scenario import parse_scenario, scenario_to_toml, with_agents

    base = scenario_to_toml(with_agents(load_scenario("conops-motor-fault"), 2)).split("[[faults]]")[0]
    sc = parse_scenario(base + '[[faults]]\nt_s = 0.1\nagent = "B"\nkind = "lying_position"\nmagnitude = 20.0\n'
                        'instance = 9\nduration_s = 3.0\n'
                        '[[faults]]\nt_s = 0.2\nagent = "B"\nkind = "lying_companion"\ninstance = 1\n')  # fmt: skip
    assert not VehicleNodeFaults.wanted(sc, 1) and CompanionNodeFaults.wanted(sc, 1)
    assert not CompanionNodeFaults.wanted(sc, 0)
    run = tmp_path / "run"
    for d in ("events", "control", "logs"):
        (run / d).mkdir(parents=True)
    control = run / "control" / "B.companion.lie"
    assert companion_lie_args(sc, 1, run) == ["--lie-control", str(control)] and companion_lie_args(sc, 0, run) == []
    generate_keys(tmp_path / "keys", 2)
    start = run / "logs" / "start.B.companion"
    start.write_text(f"{time.time():.6f}")
    faults = CompanionNodeFaults(sc, 1, run, start, 1.0, str(tmp_path / "keys"))
    told = []
    try:
        deadline = time.monotonic() + 10.0  # bounded; the end is the executor's (both faults fired)
        while time.monotonic() < deadline and faults.executor.pending:
            faults.step()
            for lie in pending_lies(control):  # what the companion process would read (and consume)
                told.append(read_lie(lie.read_text(), 1))
                lie.unlink()
            time.sleep(0.01)
    finally:
        faults.close()
    assert told == list(sc.faults)
    events = read_events(run / "events" / "B-scm.world.jsonl")
    assert [(e["event"], e["kind"]) for e in events] == [
        ("fault_onset", "lying_position"), ("fault_injection", "lying_position"),
        ("fault_onset", "lying_companion"), ("fault_injection", "lying_companion")], events
    assert {e["via"] for e in events if e["event"] == "fault_injection"} == {"control file B.companion.lie to B.companion"}
