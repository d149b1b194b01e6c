"""The reactive OD&CAS in real time (issue 13): the launcher plays each agent's proximity sensor on the
vehicles' telemetry and sends its scans to the companion's --sensor-port (swarm_sitl.sensor_feed,
companion.sensor_wire). The fast tests check the wiring; the slow one flies odcas-head-on with the reactive
layer alone in real OS processes and real sockets, with garbage sent to agent A's sensor port mid-run."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from procs import stop
from rt_ports import claim_port_offset

from sitl_core.custody import plan
from swarm_sitl.proximity import ProximitySensor
from swarm_sitl.realtime import MAX_AGENTS, Ports, agent_specs, run_holders
from swarm_sitl.runfolder import RunFolder, read_summary
from swarm_sitl.scenario import load_scenario, scenario_to_toml
from swarm_sitl.sensor_feed import SENSOR_SEED, SensorFeed, Truth, agent_odcas

ROOT = Path(__file__).resolve().parents[2]


def _reactive_only(tmp_path: Path) -> Path:
    sc = load_scenario("odcas-head-on")
    sc = replace(sc, name="odcas-head-on-reactive", odcas=replace(sc.odcas, strategic=False))
    path = tmp_path / "odcas-head-on-reactive.toml"
    path.write_text(scenario_to_toml(sc))
    return path


# ------------------------------------------------------------------------------ fast: the wiring
def test_the_sensor_ports_are_clear_of_every_other_port_of_the_run() -> None:
    p = Ports(0)
    others = [p.gcs, p.hub, p.feed] + [f(i) for i in range(MAX_AGENTS) for f in (p.api, p.relay, p.fmu_ap, p.gw_scm, p.radio, p.smi)]
    sensors = [p.sensor(i) for i in range(MAX_AGENTS)]
    assert len(set(sensors)) == MAX_AGENTS and not set(sensors) & set(others)


def test_a_companion_gets_a_sensor_port_exactly_when_its_scenario_flies_the_reactive_layer(tmp_path: Path) -> None:
    folder = RunFolder.create(tmp_path / "run", "x")
    reactive = load_scenario("odcas-head-on")
    for sc, want in ((reactive, True), (replace(reactive, odcas=replace(reactive.odcas, reactive=False)), False)):
        for i in range(2):
            dirs = plan(tmp_path / "custody", run_holders(sc), None)
            scm = agent_specs(sc, i, folder, dirs, Ports(0), 1.0, vehicles_only=False)[2].argv
            assert ("--sensor-port" in scm) is want
            if want:
                assert scm[scm.index("--sensor-port") + 1] == str(Ports(0).sensor(i))
                assert scm[scm.index("--sensor-from") + 1] == f"127.0.0.1:{Ports(0).feed}"  # the feed's address only


def test_the_launchers_sensor_is_lockstep_s_sensor_and_each_scan_reaches_the_companion_once() -> None:
    """Same class, same parameters, same seed stream as world.World's; one datagram per delivered scan."""
    sc = load_scenario("odcas-head-on")
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    feed = SensorFeed(sc, {0: rx.getsockname(), 1: ("127.0.0.1", 9)})  # 1: nobody listens (a send may fail)
    twin = ProximitySensor(sc.odcas.sensor, np.random.default_rng([sc.seed, SENSOR_SEED, 0]))
    try:
        a = Truth((40.0, -10.0, -10.0), (0.0, 2.0, 0.0), 0.0, True, 0.0)
        b = Truth((40.0, 10.0, -10.0), (0.0, -2.0, 0.0), 0.0, True, 0.0)
        now = 0.0
        for _ in range(100):  # 1 s in 10 ms steps
            feed.step(now, [a, b])
            twin.scan(now, (40.0, -10.0, 10.0), 0.0, [(1, (40.0, 10.0, 10.0), (0.0, -2.0, 0.0))])
            twin.contacts(now)
            now += 0.01
        assert (feed.sensors[0].scans, feed.sensors[0].detections) == (twin.scans, twin.detections)
        got = []
        while True:
            try:
                got.append(rx.recv(4096))
            except BlockingIOError:
                break
        delivered = feed.sensors[0].scans - round(sc.odcas.sensor.latency_s * sc.odcas.sensor.rate_hz)
        assert len(got) == feed.sent[0] and abs(len(got) - delivered) <= 1
        report = agent_odcas({"activations": 1, "setpoints": 2, "bad_contacts": 0, "tau_od_s": [0.2]}, feed, 0)
        assert report is not None
        assert list(report)[:6] == ["scans", "detections", "activations", "setpoints", "bad_contacts", "tau_od_s"]
        assert report["feed"]["launcher"]["truth_age_max_s"] == pytest.approx(0.95, abs=0.02)  # truth stamped at 0, last scan at 0.95 s
        assert agent_odcas(None, feed, 0) is None  # a companion that printed no exit record reported no layer
    finally:
        feed.close()
        rx.close()


# ------------------------------------------------------------------------------ slow: real processes
def _events(path: Path) -> list[dict]:
    try:
        return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    except (OSError, json.JSONDecodeError):
        return []


@pytest.mark.slow
def test_head_on_in_real_time_with_the_reactive_layer_alone_keeps_d_min_and_refuses_garbage(tmp_path: Path) -> None:
    scenario = _reactive_only(tmp_path)
    off = claim_port_offset()
    env = dict(os.environ, SWARM_SITL_PORT_OFFSET=str(off), PYTHONUNBUFFERED="1")
    out = open(tmp_path / "launcher.out", "wb")  # noqa: SIM115 - the child owns it
    folder = tmp_path / "run"
    cmd = [sys.executable, "-m", "swarm_sitl", "run", "--no-dashboard", "--out", str(folder), "--keys",
           str(tmp_path / "keys"), "--scenario", str(scenario), "--duration", "36", "--speed", "1"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    garbage = [b"\x00" * 5, b"PXS1" + b"\xff" * 30, b"not a scan at all"]
    try:
        deadline = time.monotonic() + 150
        while time.monotonic() < deadline and proc.poll() is None:  # A's companion is flying: t >= 4 s
            if any(e.get("t", 0) >= 4.0 for e in _events(folder / "events" / "A.scm.jsonl")):
                break
            time.sleep(0.5)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for g in garbage:
                s.sendto(g, ("127.0.0.1", Ports(off).sensor(0)))
        rc = proc.wait(200)
    finally:
        stop(proc, 20.0, group=True)
        out.close()
    assert rc == 0, (tmp_path / "launcher.out").read_text()[-3000:]
    od = read_summary(folder)["odcas"]
    assert (od["reactive"], od["strategic"]) == (True, False)
    assert od["reported"] == 2, od
    assert od["activations"] > 0 and od["tau_od_p50_s"] is not None, od
    [pair] = od["pairs"]
    assert pair["min_separation_m"] > 3.0, od
    # A's companion refused the garbage, counted it, said so once, and kept flying: its layer acted after.
    events = _events(folder / "events.jsonl")
    refused = [e for e in events if e["event"] == "odcas_sensor_refused" and e["agent"] == 0]
    assert [e["total"] for e in refused] == [len(garbage)], refused
    assert any(e["event"] == "odcas" and e["agent"] == 0 and e["t"] > refused[0]["t"] for e in events)
    procs = {p["process"]: p for p in json.loads((folder / "processes.json").read_text())}
    assert procs["A.companion"]["exit_code"] == 0
    exit_line = json.loads(next(x for x in reversed((folder / "logs" / "A.companion.log").read_text().splitlines())
                                if x.startswith("{")))
    wire = exit_line["odcas"]["feed"]
    assert wire["refused"] == len(garbage) and wire["scans"] > 0, wire
    assert not any(e["event"] == "odcas_no_sensor" for e in events)
    # The launcher's sensors say what they did, with the age of the telemetry their scans were taken on.
    sensors = {e["agent"]: e for e in events if e["event"] == "odcas_sensor" and e["source"] == "world"}
    assert sorted(sensors) == [0, 1] and all(e["scans"] > 0 and e["sent"] > 0 for e in sensors.values()), sensors
    assert all(e["truth_age_max_s"] is not None for e in sensors.values())
    print("rt odcas:", json.dumps(od), "A wire:", json.dumps(wire), "sensors:", json.dumps(sensors))
