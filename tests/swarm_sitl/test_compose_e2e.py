"""The compose launch for real: the image built from this tree, 2 agents in 7 containers (docker-compose),
a pymavlink ground station on the host, the scenario's motor fault on B played by B's own vehicle node
(the scenario executor inside B's container, on the run's clock), rogue setpoints from A's own companion
node to A's gateway, and the run folder in a bind-mounted runs directory after `docker-compose down`.

Skipped, with the reason, where no Docker engine answers or docker-compose is missing (CI without
dockerd). Everything started here is removed in a finally (`down --volumes`); the project name and the
published host ports are this test's own, so a live swarm on 14550 is not disturbed.
"""

from __future__ import annotations

import json
import os
import subprocess
import time
import uuid
from dataclasses import replace
from pathlib import Path

import pytest
from pymavlink import mavutil

from sitl_core.keys import generate_keys
from swarm_sitl.compose import GCS_PORT, render_compose
from swarm_sitl.runfolder import read_events, read_summary
from swarm_sitl.scenario import load_scenario, parse_scenario, scenario_to_toml, with_agents, with_overrides
from tests.swarm_sitl.test_compose import DOCKER, DOCKER_COMPOSE, NO_ENGINE, REPO

pytestmark = [pytest.mark.slow, pytest.mark.skipif(NO_ENGINE is not None or DOCKER_COMPOSE is None,
                                                   reason=str(NO_ENGINE or "docker-compose not installed"))]

HOST_PORT_OFFSET = 21000  # GCS on 127.0.0.1:35550, agent i's API on 35540+i
IMAGE = "swarm-sitl:latest"
FAULT_T_S = 35.0
ROGUE_T_S = 30.0  # A's companion software goes rogue for 3 s (scm_rogue_setpoint at 30 m/s)
HOST_USER = 4242  # owner of the runs directory when the test runs as root


def _scenario() -> tuple[str, str]:
    """The ConOps for 2 agents: motor 5 of agent B loses 40 % at 35 s, while both search; A's companion sends
    rogue setpoints from 30 s to 33 s."""
    sc = with_overrides(with_agents(load_scenario("conops-motor-fault"), 2), duration_s=120.0)
    text = scenario_to_toml(sc) + (f'\n[[faults]]\nt_s = {FAULT_T_S}\nagent = "B"\nkind = "motor_efficiency"\n'
                                   "instance = 5\nmagnitude = 0.4\n"
                                   f'\n[[faults]]\nt_s = {ROGUE_T_S}\nagent = "A"\nkind = "scm_rogue_setpoint"\n'
                                   "magnitude = 30.0\nduration_s = 3.0\n")  # fmt: skip
    return parse_scenario(text).name, text


def _compose(project: str, workdir: Path, *args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("COMPOSE_")}
    return subprocess.run([str(DOCKER_COMPOSE), "-p", project, *args], cwd=workdir, capture_output=True, text=True,
                          timeout=timeout, env=env)  # fmt: skip


def _fmu_detected(runs: Path) -> bool:
    return any('"detection"' in f.read_text(errors="replace") for f in runs.glob("*/events/B.fmu.jsonl"))


def test_two_agents_in_containers_fault_enforced_and_run_folder_kept_after_down(tmp_path: Path) -> None:
    build = subprocess.run([str(DOCKER), "build", "-q", "-f", "docker/Dockerfile", "-t", IMAGE, "."], cwd=REPO,
                           capture_output=True, text=True, timeout=900, env={**os.environ, "DOCKER_BUILDKIT": "0"})  # fmt: skip
    assert build.returncode == 0, build.stderr[-2000:]
    name, toml = _scenario()
    generate_keys(tmp_path / "keys", 2)
    runs = tmp_path / "runs"
    runs.mkdir()
    if os.geteuid() == 0:  # stand in for a host user who is not root: the world hands the folder to them
        os.chown(runs, HOST_USER, HOST_USER)
    (tmp_path / "docker-compose.yml").write_text(render_compose(
        2, image=IMAGE, scenario=name, scenario_toml=toml, keys_dir=str(tmp_path / "keys"), context=str(REPO),
        runs_dir=str(runs), host_port_offset=HOST_PORT_OFFSET))  # fmt: skip
    project = f"swe2e{uuid.uuid4().hex[:8]}"
    heard: dict[int, float] = {}
    gcs = None
    t_up = time.monotonic()
    try:
        up = _compose(project, tmp_path, "up", "-d", "--no-build")
        assert up.returncode == 0, up.stderr[-3000:]
        gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{GCS_PORT + HOST_PORT_OFFSET}", source_system=255)
        deadline = time.monotonic() + 240.0  # bounded: containers start, the barrier, then the fault and 10 s more
        last_hb = 0.0
        while time.monotonic() < deadline and not (len(heard) == 2 and _fmu_detected(runs)):
            if time.monotonic() - last_hb > 1.0:  # the world learns a ground station from what it sends
                gcs.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                last_hb = time.monotonic()
            m = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if m is not None and m.get_srcComponent() == 1:
                heard.setdefault(m.get_srcSystem(), time.monotonic() - t_up)
        print(f"first heartbeat per sysid, s after `up -d`: {json.dumps({k: round(v, 1) for k, v in heard.items()})}")
        t_detect = time.monotonic()
        while time.monotonic() - t_detect < 10.0:  # the reallocation after the fault, then down mid-run
            gcs.recv_match(blocking=True, timeout=0.5)
    finally:
        if gcs is not None:
            gcs.close()
        logs = _compose(project, tmp_path, "logs", "--no-color", "gcs-relay", "agent-b-fmu", timeout=120).stdout
        down = _compose(project, tmp_path, "down", "--volumes", "--remove-orphans", timeout=400)
    assert down.returncode == 0, down.stderr[-2000:]
    assert set(heard) == {1, 2}, logs[-4000:]
    folders = [p for p in runs.iterdir() if p.is_dir()]
    assert len(folders) == 1, logs[-4000:]
    run = folders[0]
    summary = read_summary(run)  # validated against DESIGN.md §5
    assert summary["mode"] == "realtime" and summary["agents"] == 2
    # down stopped one node first; the world stopped the rest at once (not one after another).
    assert summary["complete"] is False and summary["reason"].startswith("SIGTERM to "), summary["reason"]
    faults = {(f["agent"], f["kind"]): f for f in summary["faults"]}
    assert set(faults) == {(1, "motor_efficiency"), (0, "scm_rogue_setpoint")}, summary["faults"]
    fault = faults[(1, "motor_efficiency")]
    assert fault["onset_s"] >= FAULT_T_S
    assert fault["detected_s"] is not None and fault["enforced_s"] is not None and fault["contained"], fault
    # B's own node fired it (its world events), not the world service; the vehicle accepted the command.
    mine = read_events(run / "events" / "B.world.jsonl")
    assert [(e["event"], e["kind"]) for e in mine] == [("fault_onset", "motor_efficiency"),
                                                       ("fault_injection", "motor_efficiency")], mine
    assert mine[1]["via"] == "MAV_CMD_INJECT_FAILURE" and mine[1]["result"] == 0, mine
    assert not (run / "events" / "A.world.jsonl").exists() and not (run / "events" / "B-scm.world.jsonl").exists()
    # A's rogue setpoints came from A's own companion node (its link key) and A's gateway filtered them.
    rogue = read_events(run / "events" / "A-scm.world.jsonl")
    assert [e["event"] for e in rogue] == ["fault_onset", "fault_injection", "attack_end"], rogue
    assert rogue[1]["via"] == "gateway SCM port" and 1 <= rogue[2]["sent"] <= 30, rogue
    assert not [e for e in read_events(run / "events" / "launcher.world.jsonl") if e["event"].startswith("fault")]
    events = read_events(run / "events.jsonl")
    assert any(e["event"] == "detection" and e["agent"] == 1 and e.get("fault") == "RPM_MISMATCH" for e in events)
    assert any(e["event"] == "supervisory_applied" and e["agent"] == 1 and e["action"] == "DEGRADED_ALLOCATION"
               for e in events)  # fmt: skip
    assert [e["reason"] for e in events if e["event"] == "run_end"] == [summary["reason"]]
    verdicts = {e["verdict"] for e in events if e["event"] == "filter" and e["source"] == "gateway"
                and e["agent"] == 0 and ROGUE_T_S <= e["t"] <= ROGUE_T_S + 4.0}  # fmt: skip
    assert verdicts and verdicts <= {"clamped", "rejected"}, verdicts
    assert summary["safety"]["geofence_breaches"] == 0 and summary["safety"]["crashes"] == 0
    # ... so no FMU outlived its companion (an SCM-lost HOLD) nor a vehicle its FMU (a LAND) during down.
    assert not [e for e in events if e.get("cause") == "scm heartbeat timeout" or e["event"] == "fmu_lost"], [
        e for e in events if e["t"] > FAULT_T_S + 5 and e["source"] in ("fmu", "vehicle")]
    # down stops the world last: every node had written how it ended.
    procs = {p["process"]: p for p in json.loads((run / "processes.json").read_text())}
    assert all(procs[f"{a}.{c}"]["exit_code"] == 0 for a in "AB" for c in ("vehicle", "fmu", "companion")), procs
    for f in ("agent_A.tlog", "agent_B.tlog", "smi_A.log", "smi_B.log", "report.html", "trajectory.csv"):
        assert (run / f).stat().st_size > 0, f
    owner = runs.stat()
    for p in [run, *run.rglob("*")]:
        st = p.lstat()
        assert (st.st_uid, st.st_gid) == (owner.st_uid, owner.st_gid) and st.st_mode & 0o444 == 0o444, p
    # The enforcement's reasons are in the FMU container's own log (docker-compose logs).
    assert '"event":"detection"' in logs and "RPM_MISMATCH" in logs


ODCAS_DURATION_S = 34.0  # the tracks meet a few seconds after the 16 s retask
# Run in B's companion container mid-flight: a well-formed empty picture to A's sensor port (blinding A's
# layer), sent from B's own address; then a raw socket, with which it could forge the world's (refused).
HOSTILE_PEER = """
import socket, struct
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.sendto(struct.pack("<4sIdH", b"PXS1", 1, 0.0, 0), ("agent-a-sim", 15505))
try:
    socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_UDP)
    print("raw socket opened")
except PermissionError:
    print("raw socket refused")
"""


def _flying(runs: Path, agent: str) -> bool:
    """The agent's companion has logged an event at t >= 4 s (its layer is running)."""
    for f in runs.glob(f"*/events/{agent}.scm.jsonl"):
        for line in f.read_text(errors="replace").splitlines():
            try:
                if float(json.loads(line).get("t", 0.0)) >= 4.0:
                    return True
            except (ValueError, AttributeError):
                continue
    return False


def test_head_on_under_compose_the_world_feeds_every_companions_proximity_sensor(tmp_path: Path) -> None:
    """odcas-head-on with the reactive layer alone, 2 agents in 7 containers: the world service plays both
    proximity sensors on the telemetry it relays and sends each scan over the compose network to the agent's
    companion, which takes it (from the world's address only) and acts on it; B's companion container sends an
    empty picture to A's sensor port mid-run (refused: foreign) and cannot open a raw socket to forge the source."""
    build = subprocess.run([str(DOCKER), "build", "-q", "-f", "docker/Dockerfile", "-t", IMAGE, "."], cwd=REPO,
                           capture_output=True, text=True, timeout=900, env={**os.environ, "DOCKER_BUILDKIT": "0"})  # fmt: skip
    assert build.returncode == 0, build.stderr[-2000:]
    sc = load_scenario("odcas-head-on")
    sc = with_overrides(replace(sc, name="odcas-head-on-reactive", odcas=replace(sc.odcas, strategic=False)),
                        duration_s=ODCAS_DURATION_S)
    generate_keys(tmp_path / "keys", 2)
    runs = tmp_path / "runs"
    runs.mkdir()
    (tmp_path / "docker-compose.yml").write_text(render_compose(
        2, image=IMAGE, scenario=sc.name, scenario_toml=scenario_to_toml(sc), keys_dir=str(tmp_path / "keys"),
        context=str(REPO), runs_dir=str(runs), host_port_offset=HOST_PORT_OFFSET + 100))  # fmt: skip
    project = f"swod{uuid.uuid4().hex[:8]}"
    try:
        up = _compose(project, tmp_path, "up", "-d", "--no-build")
        assert up.returncode == 0, up.stderr[-3000:]
        deadline = time.monotonic() + 240.0  # containers start, the barrier, the scenario, the world's folder
        hostile = None
        while time.monotonic() < deadline and not list(runs.glob("*/summary.json")):
            if hostile is None and _flying(runs, "A"):
                hostile = _compose(project, tmp_path, "exec", "-T", "agent-b-scm", "python", "-c", HOSTILE_PEER, timeout=60)
            time.sleep(1.0)
        logs = _compose(project, tmp_path, "logs", "--no-color", "gcs-relay", "agent-a-scm", timeout=120).stdout
    finally:
        down = _compose(project, tmp_path, "down", "--volumes", "--remove-orphans", timeout=400)
    assert down.returncode == 0, down.stderr[-2000:]
    [run] = [p for p in runs.iterdir() if p.is_dir()]
    summary = read_summary(run)
    assert summary["complete"] is True, (summary.get("reason"), logs[-4000:])
    od = summary["odcas"]
    assert (od["reactive"], od["strategic"]) == (True, False)
    assert od["reported"] == 2, od
    assert od["activations"] > 0 and od["tau_od_p50_s"] is not None, (od, logs[-4000:])
    events = read_events(run / "events.jsonl")
    assert not any(e["event"] == "odcas_no_sensor" for e in events), logs[-4000:]
    sensors = {e["agent"]: e for e in events if e["event"] == "odcas_sensor" and e["source"] == "world"}
    assert sorted(sensors) == [0, 1] and all(e["sent"] > 0 and e["send_errors"] == 0 for e in sensors.values()), sensors
    # B's companion container could not open a raw socket, and its empty picture on A's port was refused.
    assert hostile is not None and hostile.returncode == 0, hostile
    assert hostile.stdout.strip() == "raw socket refused", hostile.stdout
    for a, refused in (("A", {"foreign": 1}), ("B", {})):  # each companion took the world's scans, nothing else
        exit_line = json.loads(next(x for x in reversed((run / "logs" / f"{a}.companion.log").read_text().splitlines())
                                    if x.startswith("{")))
        wire = exit_line["odcas"]["feed"]
        assert wire["scans"] > 0 and wire["refused_by_kind"] == refused, (a, wire)
    [pair] = od["pairs"]
    print("compose odcas:", json.dumps(od), "sensors:", json.dumps(sensors))
    assert pair["min_separation_m"] > 3.0, od
