"""`swarm-sitl run`: the swarm in real OS processes, watched by a real MAVSDK client and a pymavlink GCS.

The slow tests start the launcher as a subprocess in its own session (stopped by its pid whatever
happens) with every port shifted by $SWARM_SITL_PORT_OFFSET, so they cannot clash with a live swarm
on 14550/14540+i or with another test run. The fast tests check the launcher's pieces on their own:
port layout, the geofence argument, event tailing and merging, the shared start epoch.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from procs import stop
from rt_ports import claim_port_offset

from sitl_core.clock import START_ENV, START_FILE_ENV, Pacer
from swarm_sitl.realtime import (
    API_PORT_BASE,
    GCS_PORT,
    MAX_AGENTS,
    EventTail,
    Ports,
    _fence_arg,
    merge_events,
)
from swarm_sitl.runfolder import RunFolder, read_summary, validate_summary
from swarm_sitl.scenario import agent_id, load_scenario

ROOT = Path(__file__).resolve().parents[2]
SOURCES = {"world", "fmu", "gateway", "vehicle", "scm"}
MAVSDK_MODE = {"HOLD": "AUTO_LOITER", "TAKEOFF": "AUTO_TAKEOFF", "OFFBOARD": "OFFBOARD", "LAND": "AUTO_LAND",
               "RETURN_TO_LAUNCH": "AUTO_RTL", "MISSION": "AUTO_MISSION", "READY": "AUTO_READY",
               "POSCTL": "POSCTL", "ALTCTL": "ALTCTL", "MANUAL": "MANUAL", "STABILIZED": "STABILIZED"}


# ------------------------------------------------------------------------------ fast: the pieces
def test_ports_do_not_collide_with_each_other_or_the_px4_ports() -> None:
    for p in (Ports(0), Ports(7000)):
        px4 = {p.gcs} | {p.api(i) for i in range(MAX_AGENTS)}
        internal = [p.hub] + [f(i) for i in range(MAX_AGENTS) for f in (p.relay, p.fmu_ap, p.gw_scm, p.smi)]
        assert len(set(internal)) == len(internal), "two internal links share a port"
        assert not px4 & set(internal)
        assert p.gcs == GCS_PORT + p.offset and p.api(3) == API_PORT_BASE + 3 + p.offset
        assert p.smi_url(0).startswith("udpmc://[ff11:"), "the SMI must stay interface-local"


def test_geofence_argument_is_the_scenario_fence_in_the_agents_local_frame() -> None:
    sc = load_scenario("conops-motor-fault")
    for i in (0, 3):
        hn, he = sc.homes()[i]
        got = [float(x) for v in _fence_arg(sc, i).split(";") for x in v.split(",")]
        want = [c for n, e in sc.geofence_polygon() for c in (n - hn, e - he)]
        assert got == pytest.approx(want, abs=0.01)
        assert he != 0.0  # agents A and D sit off the origin, so the shift is really applied


def test_the_vehicles_smi_node_gets_the_scenarios_fmu_parameters_as_the_fmu_does(tmp_path: Path) -> None:
    from dataclasses import replace

    from sim_bridge.process import build_parser
    from sitl_core.custody import plan
    from swarm_sitl.realtime import agent_specs, run_holders

    sc = load_scenario("conops-motor-fault")
    sc = replace(sc, params=replace(sc.params, fmu={"FMU_HB_TIMEOUT": 0.8}))
    folder = RunFolder.create(tmp_path / "run", sc.name)
    vehicle, fmu, _ = agent_specs(sc, 1, folder, plan(tmp_path / "c", run_holders(sc), None), Ports(0), 1.0,
                                  vehicles_only=False)
    assert "--fmu-hb-timeout=0.8" in vehicle.argv and "--param=FMU_HB_TIMEOUT=0.8" in fmu.argv
    i = vehicle.argv.index("sim_bridge") + 1
    assert build_parser().parse_args(vehicle.argv[i:]).fmu_hb_timeout == 0.8


def test_a_process_reports_to_the_launcher_by_its_exit_record_not_its_text(tmp_path: Path) -> None:
    from swarm_sitl.realtime import log_figures

    log = tmp_path / "A.vehicle.log"
    log.write_text('vehicle 0 stopped: 9.0 s simulated in 9.1 s (x0.99, 7 late ticks)\n'
                   '{"sim_s": 36.004, "late_ticks": 812, "links": [], "smi_rejected": 3}\n')
    assert log_figures(log) == {"sim_s": 36.004, "late_ticks": 812}
    log.write_text('{"summary": {}, "overruns": 4}\nnot json\n')
    assert log_figures(log) == {"overruns": 4}
    assert log_figures(tmp_path / "missing.log") == {}


def test_event_tail_reads_only_complete_lines_and_tags_gateway_events(tmp_path: Path) -> None:
    f = tmp_path / "A.fmu.jsonl"
    f.write_text('{"t": 1.0, "agent": 0, "event": "detection"}\n{"t": 1.1, "agent": 0, "event": "filt')
    tail = EventTail(f, "fmu")
    assert [e["event"] for e in tail.read()] == ["detection"]
    with f.open("a") as w:
        w.write('er", "verdict": "clamped"}\nnot json\n')
    got = tail.read()
    assert [(e["event"], e["source"]) for e in got] == [("filter", "gateway")]
    assert tail.read() == []


def test_merge_sorts_every_file_by_time_and_names_the_source(tmp_path: Path) -> None:
    folder = RunFolder.create(tmp_path / "run", "x")
    ev = folder.path / "events"
    ev.mkdir()
    (ev / "A.vehicle.jsonl").write_text('{"t": 2.0, "agent": 0, "event": "supervisory_applied"}\n')
    (ev / "A.scm.jsonl").write_text('{"t": 3.0, "agent": 0, "event": "award"}\n{"t": 0.5, "agent": 0, "event": "fsm"}\n')
    (ev / "launcher.world.jsonl").write_text('{"t": 1.0, "agent": 0, "event": "fault_onset", "source": "world"}\n')
    merged = merge_events(folder)
    assert [(e["t"], e["source"]) for e in merged] == [(0.5, "scm"), (1.0, "world"), (2.0, "vehicle"), (3.0, "scm")]
    assert len(folder.events.read_text().splitlines()) == 4


@pytest.mark.parametrize(("scenario", "liar"), [("lying-companion", 3), ("odcas-lying-peer", 0)])
def test_the_liars_companion_process_gets_its_lie_control_file_and_no_hub_key(scenario: str, liar: int,
                                                                           tmp_path: Path) -> None:
    """The companion's own lies run in its process (swarm_sitl.companion_lie): the liar's companion, and only
    it, is started with --lie-control (the file the launcher writes at the onset); its claims in another
    agent's name go out on its own mesh link. No companion is given the hub's port or its control key, and the
    hub's control key is the launcher's hub-control key, not the swarm key every companion holds."""
    from companion.__main__ import _parser
    from sitl_core.custody import plan
    from swarm_sitl.realtime import agent_specs, hub_spec, rt_lie_control, run_holders

    sc = load_scenario(scenario)
    folder = RunFolder.create(tmp_path / "run", sc.name)
    ports = Ports(3000)
    dirs = plan(tmp_path / "custody", run_holders(sc), None)
    for i in range(sc.agents.count):
        d = dirs[f"{agent_id(i)}.companion"]
        spec = agent_specs(sc, i, folder, dirs, ports, 1.0, False)[2]
        argv = spec.argv
        assert argv[:3] == [sys.executable, "-m", "companion"]
        args = _parser().parse_args(argv[3:])
        assert args.lie_control == (str(rt_lie_control(d, i)) if i == liar else None)
        assert args.keys == str(d.keys) and "hub-control.key" not in d.holder.files
        assert str(ports.hub) not in argv and not any("hub-control" in a for a in argv), argv
        assert spec.cwd == folder.path and (folder.path / args.scenario) == folder.scenario_copy
    hub = hub_spec(sc, folder, ports, 1.0, dirs["mesh_hub"]).argv
    assert hub[hub.index("--control-key") + 1] == str(dirs["mesh_hub"].keys / "hub-control.key")
    assert hub[hub.index("--swarm-key") + 1] == str(dirs["mesh_hub"].keys / "swarm.key")


def test_shared_start_epoch_holds_time_at_zero_until_the_epoch(monkeypatch: pytest.MonkeyPatch) -> None:
    start = time.time() + 0.4
    monkeypatch.setenv(START_ENV, f"{start:.6f}")
    mapping = time.time()
    p = Pacer(100.0, speed=2.0)
    mapped = time.time() - mapping  # the Pacer read both clocks in this span
    assert p.now == 0.0 and p.epoch_unix == pytest.approx(start)
    p.wait()  # the barrier: the first tick comes after the epoch
    assert time.time() >= start
    _assert_now_is_speed_times_wall_since(p, start, mapped)


def _assert_now_is_speed_times_wall_since(p: Pacer, epoch: float, mapped_within_s: float) -> None:
    """`now` = speed x (wall - epoch). Its origin: bracketed by wall readings on either side, give or take how
    long the Pacer took to map Unix onto monotonic time (two reads, somewhere in `mapped_within_s` of wall
    time: a loaded machine that preempts it there widens that span, and the bound with it). Its rate: exactly
    speed x the monotonic time between two readings, each bracketed by monotonic readings (the Pacer's clock)."""
    before = time.time()
    now = p.now
    after = time.time()
    assert now > 0.0
    slack = p.speed * mapped_within_s
    assert p.speed * (before - epoch) - slack <= now <= p.speed * (after - epoch) + slack
    m0 = time.monotonic()
    n0 = p.now
    m1 = time.monotonic()
    time.sleep(0.05)
    m2 = time.monotonic()
    n1 = p.now
    m3 = time.monotonic()
    assert p.speed * (m2 - m1) - 1e-9 <= n1 - n0 <= p.speed * (m3 - m0) + 1e-9


def test_start_barrier_waits_for_the_launchers_epoch_after_the_process_says_ready(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    start_file = tmp_path / "start_epoch"
    monkeypatch.setenv(START_FILE_ENV, str(start_file))
    p = Pacer(100.0)
    assert p.now == 0.0
    epoch: list[float] = []
    written: list[float] = []

    def launcher() -> None:  # sees the ready marker, then announces the epoch
        while not list(tmp_path.glob("start_epoch.ready.*")):
            time.sleep(0.01)
        time.sleep(0.2)
        epoch.append(time.time() + 0.1)
        written.append(time.time())  # the Pacer maps its clocks after it reads the file, so after this
        start_file.write_text(f"{epoch[0]:.6f}")

    th = threading.Thread(target=launcher)
    th.start()
    p.wait()
    passed = time.time()
    th.join()
    assert passed >= epoch[0] and p.epoch_unix == pytest.approx(epoch[0])
    assert (tmp_path / f"start_epoch.ready.{os.getpid()}").exists()
    _assert_now_is_speed_times_wall_since(p, epoch[0], passed - written[0])


# ------------------------------------------------------------------------------ slow: real processes
def _launch(tmp_path: Path, offset: int, *args: str) -> subprocess.Popen[bytes]:
    env = dict(os.environ, SWARM_SITL_PORT_OFFSET=str(offset), PYTHONUNBUFFERED="1")
    out = open(tmp_path / "launcher.out", "wb")  # noqa: SIM115 - the child owns it
    cmd = [sys.executable, "-m", "swarm_sitl", "run", "--no-dashboard", "--out", str(tmp_path / "run"),
           "--keys", str(tmp_path / "keys"), *args]
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)


class GcsListener(threading.Thread):
    """A pymavlink GCS on the run's GCS port: which sysids sent a HEARTBEAT, and which answered its
    PARAM_REQUEST_READ addressed to them (the relay's way back to each vehicle); bounded by `until`."""

    PARAM = "MIS_TAKEOFF_ALT"  # nobody else asks for it, so its PARAM_VALUE answers this GCS

    def __init__(self, port: int, until: float) -> None:
        super().__init__(daemon=True)
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
        self.until = until
        self.sysids: set[int] = set()
        self.answered: set[int] = set()
        self._asked: dict[int, float] = {}

    def run(self) -> None:
        while time.monotonic() < self.until and len(self.answered) < 4:
            m = self.conn.recv_match(type=["HEARTBEAT", "PARAM_VALUE"], blocking=True, timeout=0.5)
            if m is not None and m.get_srcComponent() == 1:
                sysid = m.get_srcSystem()
                if m.get_type() == "HEARTBEAT":
                    self.sysids.add(sysid)
                elif str(m.param_id).rstrip("\x00") == self.PARAM:
                    self.answered.add(sysid)
            for sysid in self.sysids - self.answered:  # ask each vehicle, again every second
                if time.monotonic() - self._asked.get(sysid, -1e9) > 1.0:
                    self._asked[sysid] = time.monotonic()
                    self.conn.mav.param_request_read_send(sysid, 1, self.PARAM.encode(), -1)
        self.conn.close()


async def _mavsdk_watch(port: int, timeout_s: float) -> dict[str, Any]:
    """MAVSDK-Python 4.1 on agent A's API port: position, armed, flight mode while the swarm flies."""
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    from mavsdk.plugins.telemetry import FlightMode

    seen: dict[str, Any] = {"armed": set(), "modes": set(), "positions": []}
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:
        await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await mavsdk.first_autopilot(timeout_s=timeout_s)
        assert system is not None, "MAVSDK did not discover agent A"
        t = TelemetryAsync(system)

        async def first(gen: Any) -> Any:
            async for x in gen:
                return x

        end = time.monotonic() + timeout_s
        while time.monotonic() < end and not (True in seen["armed"] and "OFFBOARD" in seen["modes"]):
            try:  # the vehicles are quiet until the shared start epoch: keep asking until the deadline
                seen["positions"].append(await asyncio.wait_for(first(t.subscribe_position()), 3))
                seen["armed"].add(await asyncio.wait_for(first(t.subscribe_armed()), 3))
                seen["modes"].add(FlightMode(await asyncio.wait_for(first(t.subscribe_flight_mode()), 3)).name)
            except TimeoutError:
                seen["timeouts"] = seen.get("timeouts", 0) + 1
            await asyncio.sleep(0.5)
    return seen


def _send_unsigned_setpoints(port: int, n: int = 5) -> None:
    """An intruder on loopback writes unsigned setpoints straight to agent A's gateway companion port."""
    import socket

    from pymavlink.dialects.v20 import common as mavlink2

    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    frame = mav.set_position_target_local_ned_encode(0, 1, 1, 1, 0b110111111000, 0, 0, -30, 0, 0, 0, 0, 0, 0, 0, 0)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for _ in range(n):
            s.sendto(frame.pack(mav), ("127.0.0.1", port))
            time.sleep(0.05)


@pytest.mark.slow
def test_run_in_real_processes_mavsdk_watches_agent_a_and_a_gcs_sees_all(tmp_path: Path) -> None:
    off = claim_port_offset()
    ports = Ports(off)
    gcs = GcsListener(ports.gcs, time.monotonic() + 60)
    gcs.start()
    # Speed 1: at 2x this shared 2-core machine starves the vehicles now and then, and the FMU then
    # (rightly) sees stale SMI signals and lands the agent. The fault is at 50 s.
    proc = _launch(tmp_path, off, "--scenario", "conops-motor-fault", "--duration", "53", "--speed", "1")
    try:
        seen = asyncio.run(_mavsdk_watch(ports.api(0), timeout_s=40))
        _send_unsigned_setpoints(ports.gw_scm(0))
        rc = proc.wait(100)
    finally:
        stop(proc, group=True)  # the launcher leads its session: its children too, if it will not end
    gcs.join(5)
    log = (tmp_path / "launcher.out").read_text()
    assert rc == 0, log[-3000:]
    # MAVSDK read agent A's telemetry while the companion flew it.
    sc = load_scenario("conops-motor-fault")
    lat0, lon0, _ = sc.home_geo(0)
    assert seen["positions"] and all(abs(p.latitude_deg - lat0) < 0.003 and abs(p.longitude_deg - lon0) < 0.003
                                     for p in seen["positions"])
    assert True in seen["armed"], seen
    # MAVSDK's flight modes are the ones the vehicle really flew (its GCS stream, recorded by the launcher).
    flown = {row.split(",")[5] for row in (tmp_path / "run" / "trajectory.csv").read_text().splitlines()[1:]
             if row.split(",")[1] == "A"}
    assert seen["modes"] - {"HOLD"}, f"MAVSDK never saw agent A leave HOLD: {seen['modes']}"
    assert {MAVSDK_MODE.get(m, m) for m in seen["modes"]} <= flown, (seen["modes"], flown)
    # The GCS port saw all four vehicles.
    assert gcs.sysids == {1, 2, 3, 4}, gcs.sysids
    assert gcs.answered == {1, 2, 3, 4}, f"GCS requests did not reach every vehicle: {gcs.answered}"
    folder = tmp_path / "run"
    summary = read_summary(folder)
    validate_summary(summary)
    assert summary["mode"] == "realtime" and summary["agents"] == 4
    assert summary["sim_time_s"] == pytest.approx(53, abs=1.0)
    procs = [p for p in json.loads((folder / "processes.json").read_text()) if p["process"] != "launcher"]
    assert len(procs) == 13 and all(p["exit_code"] == 0 and not p["killed_by_fault"] for p in procs), procs
    events = [json.loads(line) for line in (folder / "events.jsonl").read_text().splitlines()]
    assert {e["source"] for e in events} >= SOURCES
    assert [e["t"] for e in events] == sorted(e["t"] for e in events)
    # Every vehicle's radio was bound at the hub before the epoch (swarm_sitl.hub_routes), and the hub, which
    # learns routes from nothing else, never saw a datagram from an address bound to nobody.
    routes = [e for e in events if e["event"] == "hub_route"]
    assert sorted(e["agent"] for e in routes) == [0, 1, 2, 3], routes
    assert all(e["acked"] and e["addrs"] and e["t"] == 0.0 for e in routes), routes
    hub = (folder / "logs" / "mesh_hub.log").read_text().splitlines()[-1]
    assert "'unbound': 0," in hub and "'foreign': 0," in hub and "'bind': 4" in hub, hub
    # The motor fault at 50 s reached agent D in real time and the FMU caught it.
    (fault,) = summary["faults"]
    assert fault["agent"] == 3 and fault["kind"] == "motor_efficiency"
    assert fault["detected_s"] is not None and fault["health_vector"][1] == "DEGRADED", fault
    assert summary["security"]["rejected_unsigned"] >= 1, "the intruder's unsigned setpoints were not counted"
    assert any(e["source"] == "gateway" and e["event"] == "rejection" for e in events)
    for a in "ABCD":
        assert (folder / f"agent_{a}.tlog").stat().st_size > 10_000
        assert (folder / f"smi_{a}.log").stat().st_size > 10_000
        # C_comm's heartbeat age comes from the vehicle's radio on the companion's mesh path (issue 8),
        # not from the SCM: the COM module's LINK frames carry it.
        ages = _link_hb_ages(folder / f"smi_{a}.log")
        assert ages and sum(age < 65535 for age in ages) >= 0.9 * len(ages), ages[:20]
    assert (folder / "report.html").stat().st_size > 10_000


def _link_hb_ages(capture: Path) -> list[float]:
    import can

    from swarm_proto.smi import SmiCodec

    codec = SmiCodec()
    lay = codec.layout("LINK")
    return [codec.decode(m.arbitration_id, bytes(m.data[: lay.auth_len]))[1]["HbAgeMs"]
            for m in can.LogReader(str(capture)) if m.arbitration_id == lay.frame_id]


@pytest.mark.slow
def test_sigint_mid_run_stops_every_process_and_still_writes_the_run_folder(tmp_path: Path) -> None:
    off = claim_port_offset()
    proc = _launch(tmp_path, off, "--agents", "2", "--duration", "300", "--speed", "1")
    folder = tmp_path / "run"
    try:
        deadline = time.monotonic() + 40
        # Mid-run: some simulated time has passed and the companions are talking.
        while time.monotonic() < deadline and not any("award" in f.read_text() for f in
                                                      (folder / "events").glob("*.scm.jsonl")):
            time.sleep(0.5)
        os.kill(proc.pid, signal.SIGINT)
        rc = proc.wait(40)
    finally:
        stop(proc, group=True)  # the launcher leads its session: its children too, if it will not end
    log = (tmp_path / "launcher.out").read_text()
    assert rc == 130, log[-3000:]
    summary = read_summary(folder)
    validate_summary(summary)
    assert summary["mode"] == "realtime" and 0 < summary["sim_time_s"] < 100
    procs = [p for p in json.loads((folder / "processes.json").read_text()) if p["process"] != "launcher"]
    assert len(procs) == 7 and all(p["exit_code"] == 0 for p in procs), procs
    for p in procs:
        with pytest.raises(ProcessLookupError):
            os.kill(p["pid"], 0)  # gone, not left behind
    assert (folder / "events.jsonl").stat().st_size > 0 and (folder / "report.html").exists()
    assert (folder / "agent_A.tlog").stat().st_size > 0


MESH_LOSS = """
[[faults]]
t_s = 14.0
agent = "A"
kind = "mesh_loss"
magnitude = 1.0
duration_s = 10.0
"""


@pytest.mark.slow
def test_mesh_loss_in_real_time_cuts_the_agent_off_the_hub_and_its_end_restores_it(tmp_path: Path) -> None:
    """2 agents of the ConOps, A's mesh lost (1.0) from 14 s for 10 s, at speed 1 for 30 s: the hub's loss set at
    the onset and cleared at the end, frames dropped for it, and A's FMU sees its radio's silence (HB_TIMEOUT,
    as in lockstep's odcas-mesh-blackout finding) while the loss lasts."""
    import ast

    from swarm_sitl.scenario import scenario_to_toml, with_agents

    scenario = tmp_path / "mesh-loss.toml"
    base = scenario_to_toml(with_agents(load_scenario("conops-motor-fault"), 2)).split("[[faults]]")[0]
    scenario.write_text(base.replace('name = "conops-motor-fault"', 'name = "rt-mesh-loss"') + MESH_LOSS)
    off = claim_port_offset()
    proc = _launch(tmp_path, off, "--scenario", str(scenario), "--duration", "30", "--speed", "1")
    try:
        rc = proc.wait(200)
    finally:
        stop(proc, group=True)  # the launcher leads its session: its children too, if it will not end
    folder = tmp_path / "run"
    assert rc == 0, (tmp_path / "launcher.out").read_text()[-3000:]
    events = [json.loads(line) for line in (folder / "events.jsonl").read_text().splitlines()]
    world = [e for e in events if e["source"] == "world" and e.get("kind") == "mesh_loss"]
    assert [(e["agent"], e["event"], e.get("via"), e.get("p")) for e in world] == [
        (0, "fault_onset", None, None), (0, "fault_injection", "mesh hub control loss", 1.0),
        (0, "fault_end", None, None), (0, "fault_injection", "mesh hub control loss", 0.0)], world
    onset, end = world[0]["t"], world[2]["t"]
    assert onset >= 14.0 and end >= 24.0  # simulated time: t_s + duration_s on the executor's schedule
    assert any(e["event"] == "detection" and e["agent"] == 0 and e["source"] == "fmu" and e.get("fault") == "HB_TIMEOUT"
               and onset < e["t"] < end for e in events)  # fmt: skip
    hub = (folder / "logs" / "mesh_hub.log").read_text().splitlines()
    stats = ast.literal_eval(next(x for x in reversed(hub) if x.startswith("mesh hub stopped:"))
                             .split(":", 1)[1].split(" control ")[0].strip())  # fmt: skip
    assert stats["node_loss_dropped"] > 0, stats
    summary = read_summary(folder)
    assert [(f["agent"], f["kind"]) for f in summary["faults"]] == [(0, "mesh_loss")]


class _AirTap(threading.Thread):
    """The test's own tap at the run's Mesh Hub (with the launcher's hub-control key): every SWARM_AGENT_STATE
    agent A puts on the air, as its peers receive it: (time_ms / 1000, x, y). Bounded by `until`."""

    def __init__(self, keys: Path, hub_port: int, until: float) -> None:
        super().__init__(daemon=True)
        self.keys, self.hub_port, self.until = keys, hub_port, until
        self.states: list[tuple[float, float, float]] = []

    def run(self) -> None:
        from companion.dialect import load_dialect
        from sitl_core import keys as keystore
        from swarm_sitl.rt_attacks import HubTap

        while not (self.keys / "swarm.key").exists() and time.monotonic() < self.until:
            time.sleep(0.2)
        time.sleep(0.5)  # the file is written whole before the hub starts; let it come up
        tap = HubTap(self.hub_port, keystore.load(self.keys, "hub-control"))
        parser = load_dialect().MAVLink(None)
        parser.robust_parsing = True
        asked = -1e9
        try:
            while time.monotonic() < self.until:
                if not self.states and time.monotonic() - asked > 1.0:  # until the hub has it as a tap
                    asked = time.monotonic()
                    tap.control(op="tap", on=True)
                for data in tap.drain():
                    for m in parser.parse_buffer(data) or []:
                        if m.get_type() == "SWARM_AGENT_STATE" and m.get_srcSystem() == 1:
                            self.states.append((m.time_ms / 1000.0, float(m.x), float(m.y)))
                time.sleep(0.01)
        finally:
            tap.close()


def _true_ne(rows: list[dict[str, str]], t: float) -> tuple[float, float] | None:
    """Agent A's ground-truth (north, east) at `t`, linear between the trajectory's samples."""
    for a, b in zip(rows, rows[1:], strict=False):
        ta, tb = float(a["t"]), float(b["t"])
        if ta <= t <= tb and tb > ta:
            w = (t - ta) / (tb - ta)
            return (float(a["north"]) + w * (float(b["north"]) - float(a["north"])),
                    float(a["east"]) + w * (float(b["east"]) - float(a["east"])))
    return None


@pytest.mark.slow
def test_lying_position_in_real_time_is_what_the_peers_receive_from_the_companion_process(tmp_path: Path) -> None:
    """odcas-lying-peer's lie, 10 s from 5 s, at speed 1 for 24 s: A's companion process (switched by its
    control file) reports itself 20 m north of where it flies in what reaches its peers through the hub
    (the test's own tap on the air), where it is before and after; the lie's 100 ticks in world/attack_end."""
    import csv
    import statistics

    text = (ROOT / "scenarios" / "odcas-lying-peer.toml").read_text()
    text = text.replace("duration_s = 60.0", "duration_s = 24.0", 1).replace("duration_s = 55.0", "duration_s = 10.0")
    scenario = tmp_path / "rt-lying-position.toml"
    scenario.write_text(text.replace('name = "odcas-lying-peer"', 'name = "rt-lying-position"'))
    off = claim_port_offset()
    tap = _AirTap(tmp_path / "keys", Ports(off).hub, time.monotonic() + 200)
    tap.start()
    proc = _launch(tmp_path, off, "--scenario", str(scenario), "--speed", "1")
    try:
        rc = proc.wait(200)
    finally:
        stop(proc, group=True)  # the launcher leads its session: its children too, if it will not end
        tap.until = 0.0
        tap.join(5)
    folder = tmp_path / "run"
    assert rc == 0, (tmp_path / "launcher.out").read_text()[-3000:]
    events = [json.loads(line) for line in (folder / "events.jsonl").read_text().splitlines()]
    # the launcher starts the lie; A's companion process, which tells it, says its end (source: its own file)
    world = [e for e in events if e.get("kind") == "lying_position"]
    assert [(e["agent"], e["source"], e["event"]) for e in world] == [
        (0, "world", "fault_onset"), (0, "world", "fault_injection"), (0, "scm", "attack_end")], world
    assert world[1]["via"] == "control file A.companion.lie to A.companion" and world[2]["sent"] == 100
    onset, end = world[0]["t"], world[2]["t"]
    assert onset >= 5.0 and end >= onset + 10.0  # simulated time
    with (folder / "trajectory.csv").open() as f:
        rows = [r for r in csv.DictReader(f) if r["agent"] == "A"]
    lie, honest = [], []
    for t, x, y in tap.states:
        truth = _true_ne(rows, t)
        if truth is None or t < 1.0:
            continue
        d = (x - truth[0], y - truth[1])
        if onset + 0.5 <= t <= end - 0.5:
            lie.append(d)
        elif t < onset - 0.3 or t > end + 0.5:
            honest.append(d)
    assert len(lie) > 50 and len(honest) > 30, (len(lie), len(honest), len(tap.states))
    for ds, want in ((lie, (20.0, 0.0)), (honest, (0.0, 0.0))):
        got = (statistics.median(d[0] for d in ds), statistics.median(d[1] for d in ds))
        print(f"reported - true (median of {len(ds)} states): north {got[0]:+.2f} m, east {got[1]:+.2f} m")
        assert abs(got[0] - want[0]) < 3.0 and abs(got[1] - want[1]) < 3.0, (got, want)


def test_a_restarted_process_is_a_process_restart_event_not_a_key_error(tmp_path: Path) -> None:
    """supervisor.py reports a restart=True child that crashed as process_exit then process_restart (no code):
    the launcher records both as world events."""
    from swarm_sitl.realtime import RealtimeRun
    from swarm_sitl.supervisor import ProcSpec

    sc = load_scenario("conops-motor-fault")
    folder = RunFolder.create(tmp_path / "run", sc.name)
    lines: list[str] = []
    run = RealtimeRun(sc, folder, tmp_path / "keys", Ports(claim_port_offset()), 1.0, log=lines.append)
    try:
        p = run.sup.start(ProcSpec("A.companion", [sys.executable, "-c", "raise SystemExit(5)"],
                                   folder.path / "logs" / "A.companion.log", restart=True))
        p.popen.wait(10)
        run.sup.poll()
    finally:
        run.stop()
    world = [json.loads(x) for x in run.world_file.read_text().splitlines()]
    got = [(e["event"], e["agent"], e.get("code"), e.get("restarts")) for e in world if e["event"].startswith("process_")]
    assert got == [("process_exit", 0, 5, None), ("process_restart", 0, None, 1)], world
    assert any("restarting" in x for x in lines) and any("restarted (1 restarts)" in x for x in lines), lines
