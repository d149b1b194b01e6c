"""`swarm-sitl run`: the swarm in real time, one OS process per component per agent (docs/realtime.md).

Per agent i, wired like the lockstep world (swarm_sitl/world.py), with real sockets:

    companion --udp, signed (link key)--> fmu_gateway --udp, signed--> sim_bridge (FMU link, low-rate profile)
        |                                      |                            |  GCS link --> GcsRelay --> 14550
        +------ SMI: udp_multicast on ff11:: (interface-local), a port per agent, SecOC -------+  API link --> 14540+i
    companions <--- mesh over UDP loopback through the Mesh Hub (radio model + scenario loss) --->

Every process writes its events to its own JSON-lines file under `<run>/events/`; all share one start
epoch ($SWARM_SITL_START_UNIX, read by sitl_core.clock.Pacer), so their times are simulated seconds on
one axis (simulated = speed × wall seconds since the epoch). At the end the launcher merges them with
its own `world` events into events.jsonl (sorted by t) and derives summary.json with the SAME functions
as lockstep (swarm_sitl.summarize). The launcher itself is the `world`: it injects the scenario's faults
at their times and watches the vehicles' ground truth through the GCS relay (swarm_sitl.gcs_relay).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as M

from companion.config import SwarmConfig
from companion.mission import build_mission
from sim_bridge.api import VehicleState
from sitl_core import keys as keystore
from sitl_core.clock import START_FILE_ENV
from sitl_core.custody import HUB, PARTS, Custody, Holder, PartDir, part_files, seal
from sitl_core.keys import HOLDERS, KeyMaterialError, key_name
from sitl_core.smi_bus import DEFAULT_GROUP
from swarm_sitl.companion_lie import COMPANION_LIES, write_lie
from swarm_sitl.executor import (
    AgentEnd,
    ScenarioExecutor,
    assemble_summary,
    companion_security,
    fmu_security,
    security_block,
    vehicle_security,
)
from swarm_sitl.gcs_relay import GcsRelay, Telemetry
from swarm_sitl.hub_routes import RouteBinder
from swarm_sitl.metrics import SafetyWatch
from swarm_sitl.rt_attacks import ATTACKS, TAP_KINDS, RtAttacker
from swarm_sitl.runfolder import EventLog, Recorder, RunFolder, write_summary
from swarm_sitl.runner import key_loader, scenario_from_args
from swarm_sitl.scenario import FaultSpec, Scenario, agent_id, vehicle_params
from swarm_sitl.sensor_feed import SensorFeed, Truth, agent_odcas
from swarm_sitl.supervisor import ProcSpec, Supervisor, python_module

PORT_OFFSET_ENV = "SWARM_SITL_PORT_OFFSET"  # shifts EVERY port (also 14550/14540+i): runs beside a live swarm
EPHEMERAL_RANGE_FILE = Path("/proc/sys/net/ipv4/ip_local_port_range")
READY_TIMEOUT_S = 90.0  # how long the start barrier waits for every process to finish setting up
ROUTE_BIND_TIMEOUT_S = 5.0  # then how long for the hub to confirm every vehicle's radio (swarm_sitl.hub_routes)
GCS_PORT, API_PORT_BASE = 14550, 14540  # PX4 SITL conventions
INTERNAL_BASE, PORTS_PER_AGENT, HUB_PORT = 15500, 10, 15490  # clear of 14540-14559, 14560+, 18570, 4560
HUB_PROCESS = "mesh_hub"
# What a part under its own uid must manage (sitl_core.custody probe): the interpreter, the sources, the
# generated mesh dialect and the run folder's scenario copy, from the run folder as its cwd; cheap (no jsbsim).
PROBE = ("import companion.dialect as d, fmu_gateway, sim_bridge; open(d.GENERATED_DIR / (d.MODULE_NAME + '.py'), "
         "'rb').close(); open({!r}, 'rb').close()")
MAX_AGENTS = 10  # API port 14540+10 would be the GCS port
GATEWAY_EVENTS = {"filter", "rejection"}  # the fmu_gateway process writes monitor and gateway events to one file
# FaultSpec.kind -> (FAILURE_UNIT, FAILURE_TYPE) of MAV_CMD_INJECT_FAILURE (sim_bridge/autopilot_commands.py)
INJECT = {
    "motor_efficiency": (M.FAILURE_UNIT_SYSTEM_MOTOR, M.FAILURE_TYPE_WRONG),
    "motor_off": (M.FAILURE_UNIT_SYSTEM_MOTOR, M.FAILURE_TYPE_OFF),
    "battery_sag": (M.FAILURE_UNIT_SYSTEM_BATTERY, M.FAILURE_TYPE_WRONG),
    "gnss_degrade": (M.FAILURE_UNIT_SENSOR_GPS, M.FAILURE_TYPE_WRONG),
    "gnss_off": (M.FAILURE_UNIT_SENSOR_GPS, M.FAILURE_TYPE_OFF),
    "radio_loss": (M.FAILURE_UNIT_SYSTEM_MAVLINK_SIGNAL, M.FAILURE_TYPE_OFF),
}
SIGNAL_FAULTS = {"scm_crash": signal.SIGKILL, "scm_freeze": signal.SIGSTOP, "agent_loss": signal.SIGKILL}
INJECT_RETRY_WALL_S, INJECT_MAX_TRIES = 0.3, 10  # MAV_CMD_INJECT_FAILURE: resent until a COMMAND_ACK
SHOWN_EVENTS = {"fault_onset", "detection", "supervisory_applied", "health_change", "agent_lost", "award",
                "target_found", "process_exit", "crash", "geofence_breach", "fault_injection", "attack_end"}


@dataclass(frozen=True)
class Ports:
    """Every UDP port of a run; `offset` shifts all of them (docs/realtime.md has the table)."""

    offset: int = 0

    @property
    def gcs(self) -> int:
        return GCS_PORT + self.offset

    @property
    def hub(self) -> int:
        return HUB_PORT + self.offset

    @property
    def feed(self) -> int:  # the launcher's proximity-sensor feed sends from here (companion --sensor-from)
        return HUB_PORT + 1 + self.offset

    def api(self, i: int) -> int:
        return API_PORT_BASE + self.offset + i

    def _agent(self, i: int, k: int) -> int:
        return INTERNAL_BASE + self.offset + PORTS_PER_AGENT * i + k

    def relay(self, i: int) -> int:  # the vehicle's GCS link lands here
        return self._agent(i, 0)

    def fmu_ap(self, i: int) -> int:  # sim_bridge --fmu-link udpin (gateway -> autopilot)
        return self._agent(i, 1)

    def gw_scm(self, i: int) -> int:  # fmu_gateway --scm-link udpin (companion -> gateway)
        return self._agent(i, 2)

    def radio(self, i: int) -> int:  # sim_bridge --radio: the companion's mesh modem (to the hub)
        return self._agent(i, 3)

    def smi(self, i: int) -> int:  # udp_multicast port of agent i's SMI on the ff11:: group
        return self._agent(i, 4)

    def sensor(self, i: int) -> int:  # companion --sensor-port: its proximity sensor's scans (swarm_sitl.sensor_feed)
        return self._agent(i, 5)

    def smi_url(self, i: int) -> str:
        return f"udpmc://[{DEFAULT_GROUP}]:{self.smi(i)}"


def ephemeral_ports() -> tuple[int, int]:
    """The ports the kernel hands a socket bound to port 0 or sending unbound (Linux's setting; IANA's range
    where it cannot be read)."""
    try:
        lo, hi = (int(x) for x in EPHEMERAL_RANGE_FILE.read_text().split())
    except (OSError, ValueError):
        return 49152, 65535
    return lo, hi


def max_port_offset() -> int:
    """The largest offset whose every port (14540+N .. 15599+N) lies below the ephemeral range. Above it the
    OS may hand one of the run's fixed ports, e.g. the API link's 14540+i, which the vehicle streams to whether
    or not a client is bound there, to any socket as its source port (the run's own udpout links too): that
    socket then takes the stream (a signed link counted a vehicle's whole API stream as rejected_unsigned)."""
    return ephemeral_ports()[0] - 1 - (INTERNAL_BASE + PORTS_PER_AGENT * MAX_AGENTS - 1)


def ports_from_env() -> Ports:
    raw = os.environ.get(PORT_OFFSET_ENV, "0")
    try:
        off = int(raw)
    except ValueError:
        raise ValueError(f"${PORT_OFFSET_ENV}={raw!r}: expected an integer port offset") from None
    top = max_port_offset()
    if not 0 <= off <= top:
        lo, hi = ephemeral_ports()
        raise ValueError(f"${PORT_OFFSET_ENV}={off}: expected 0..{top} (ports from {lo} to {hi} are the kernel's "
                         "ephemeral range, which it hands any socket as its source port mid-run)")
    return Ports(off)


def failure_args(f: FaultSpec) -> tuple[int, int, int, float]:
    """MAV_CMD_INJECT_FAILURE's (unit, type, instance, param4) for a vehicle fault in INJECT."""
    unit, ftype = INJECT[f.kind]
    if f.kind == "radio_loss" and f.magnitude < 1.0:
        ftype = M.FAILURE_TYPE_WRONG  # the shim's partial loss (50 %)
    return unit, ftype, f.instance if unit == M.FAILURE_UNIT_SYSTEM_MOTOR else 0, f.magnitude


class InjectionRetry:
    """Vehicle faults as MAV_CMD_INJECT_FAILURE: `send(f)` once, then again every INJECT_RETRY_WALL_S (wall)
    until `ack(f)` gives the vehicle's result, at most INJECT_MAX_TRIES; each ends in one
    `world/fault_injection` (result None: never acknowledged). Shared by the launcher and a compose node."""

    def __init__(self, send: Any, ack: Any, emit: Any, speed: float) -> None:
        self.send, self.ack, self.emit, self.speed = send, ack, emit, speed
        self.pending: list[tuple[FaultSpec, float, int]] = []  # (f, t_sent, tries)

    def start(self, f: FaultSpec, now: float) -> None:
        self.send(f)
        self.pending.append((f, now, 1))

    def step(self, now: float) -> None:
        keep = []
        for f, t_sent, tries in self.pending:
            result = self.ack(f)
            if result is not None or tries >= INJECT_MAX_TRIES:
                self.emit(now, f.agent, "fault_injection", kind=f.kind, via="MAV_CMD_INJECT_FAILURE", result=result,
                          tries=tries)
            elif now - t_sent >= INJECT_RETRY_WALL_S * self.speed:
                self.send(f)
                keep.append((f, now, tries + 1))
            else:
                keep.append((f, t_sent, tries))
        self.pending = keep


# ---------------------------------------------------------------------------- process specs
def _fence_arg(sc: Scenario, i: int) -> str:
    """The scenario's geofence in agent i's local frame, as the lockstep world gives its gateway."""
    hn, he = sc.homes()[i]
    return ";".join(f"{n - hn:.2f},{e - he:.2f}" for n, e in sc.geofence_polygon())


def run_holders(sc: Scenario, vehicles_only: bool = False) -> list[Holder]:
    """Every process of a run and the key files its part holds (sitl_core.custody; the hub: swarm + hub-control)."""
    n = sc.agents.count
    out = [] if vehicles_only else [Holder(HUB_PROCESS, HUB, None, part_files(HUB, None, n))]
    for i in range(n):
        for part in ("vehicle",) if vehicles_only else PARTS:
            out.append(Holder(f"{agent_id(i)}.{part}", part, i, () if vehicles_only else part_files(part, i, n)))
    return out


def _spec(name: str, argv: list[str], folder: RunFolder, d: PartDir) -> ProcSpec:
    """A process in the run folder (its files named relative to it: the chdir happens before the uid change,
    so a folder whose parents only the launcher can pass is still the child's), with its own dir and uid."""
    env = {START_FILE_ENV: str(d.start_file), "HOME": str(d.path), "PYTHONSAFEPATH": "1"}  # no cwd on sys.path
    return ProcSpec(name, argv, folder.path / "logs" / f"{name}.log", env=env, cwd=folder.path, user=d.uid,
                    group=d.gid)


def _rel(folder: RunFolder, path: Path) -> str:
    return os.path.relpath(path, folder.path)


def agent_specs(sc: Scenario, i: int, folder: RunFolder, dirs: Mapping[str, PartDir], ports: Ports, speed: float,
                vehicles_only: bool) -> list[ProcSpec]:
    """Agent i's processes; each is given only its own key files (`dirs`, sitl_core.custody)."""
    ident, ev = agent_id(i), Path("events")
    veh = dirs[f"{ident}.vehicle"]
    bound = str(sc.duration_s + 30.0)  # a safety bound: children end even if the launcher is SIGKILLed
    lat, lon, alt = sc.home_geo(i)
    w = sc.wind
    vehicle = ["--id", str(i), "--speed", f"{speed:g}", "--gcs", f"udpout://127.0.0.1:{ports.relay(i)}",
               "--api", f"udpout://127.0.0.1:{ports.api(i)}", "--tlog", _rel(folder, folder.tlog(ident)),
               f"--home={lat:.7f},{lon:.7f},{alt:.2f}", "--seed", str(sc.seed * 1000 + i),
               f"--wind={w.n:g},{w.e:g},{w.gust:g}", "--duration", bound,
               "--events", str(ev / f"{ident}.vehicle.jsonl")]
    vehicle += [f"--param={k}={v:g}" for k, v in vehicle_params(sc, i).items()]
    if vehicles_only:
        return [_spec(f"{ident}.vehicle", python_module("sim_bridge", *vehicle), folder, veh)]
    fmu_d, scm_d = dirs[f"{ident}.fmu"], dirs[f"{ident}.companion"]
    vehicle += ["--fmu-link", f"udpin://127.0.0.1:{ports.fmu_ap(i)}", "--fmu-key", veh.key("link-ap", i),
                "--smi", ports.smi_url(i), "--smi-key", veh.key("smi-core", i),
                *(f"--fmu-hb-timeout={v:g}" for k, v in sc.params.fmu.items() if k == "FMU_HB_TIMEOUT"),  # as lockstep's
                # The companion's mesh goes through the vehicle's radio, which reports when it last heard the air.
                "--radio", f"127.0.0.1:{ports.radio(i)}", "--radio-air", f"127.0.0.1:{ports.hub}"]
    g = sc.geofence
    k = {kind: fmu_d.key(kind, i) for kind in HOLDERS["fmu"]}
    fmu = ["--agent", str(i), "--smi", ports.smi_url(i), "--key", k["smi-core"], "--scm-key", k["smi-scm"],
           "--attest-key", k["fmu-sign"],
           "--scm-link", f"udpin://127.0.0.1:{ports.gw_scm(i)}", "--ap-link", f"udpout://127.0.0.1:{ports.fmu_ap(i)}",
           "--scm-link-key", k["link-scm"], "--ap-link-key", k["link-ap"], f"--fence-poly={_fence_arg(sc, i)}", f"--fence-alt={g.alt_min_m:g},{g.alt_max_m:g}",
           "--speed", f"{speed:g}", "--duration", bound, "--events", str(ev / f"{ident}.fmu.jsonl"),
           "--capture", _rel(folder, folder.smi_log(ident))]
    fmu += [x for k, v in sc.params.fmu.items() for x in (f"--param={k}={v:g}",)]
    # The companion's directory holds its own kinds and every agent's public keys (sitl_core.custody).
    scm = ["--agent", str(i), "--scenario", _rel(folder, folder.scenario_copy), "--mesh", f"hub://127.0.0.1:{ports.radio(i)}",
           "--fmu-link", f"udpout://127.0.0.1:{ports.gw_scm(i)}", "--keys", str(scm_d.keys), "--smi", ports.smi_url(i),
           "--speed", f"{speed:g}", "--duration", bound, "--events", str(ev / f"{ident}.scm.jsonl"), "--quiet"]
    if sc.odcas.reactive:  # the launcher plays its proximity sensor (swarm_sitl.sensor_feed)
        scm += ["--sensor-port", str(ports.sensor(i)), "--sensor-from", f"127.0.0.1:{ports.feed}"]
    if any(f.agent == i and f.kind in COMPANION_LIES for f in sc.faults):  # its own lies, switched at run time
        scm += ["--lie-control", str(rt_lie_control(scm_d, i))]  # told with its own keys and radio
    return [_spec(f"{ident}.vehicle", python_module("sim_bridge", *vehicle), folder, veh),
            _spec(f"{ident}.fmu", python_module("fmu_gateway", *fmu), folder, fmu_d),
            _spec(f"{ident}.companion", python_module("companion", *scm), folder, scm_d)]


def part_outputs(folder: RunFolder, i: int, vehicles_only: bool) -> dict[str, list[Path]]:
    """The run-folder files agent i's processes write (pre-created for them: none may write the folder itself)."""
    ident, ev = agent_id(i), folder.path / "events"
    out = {f"{ident}.vehicle": [ev / f"{ident}.vehicle.jsonl", folder.tlog(ident)]}
    if not vehicles_only:
        out[f"{ident}.fmu"] = [ev / f"{ident}.fmu.jsonl", folder.smi_log(ident)]
        out[f"{ident}.companion"] = [ev / f"{ident}.scm.jsonl"]
    return out


def part_folder(run_dir: Path, sub: str, name: str) -> Path:
    """Where process `name` of a compose or stack run writes its files under <run>/<sub> (logs, control): its
    own folder <sub>/<name>/ when its agent made one for its uid (the stack's one-container agent as root,
    swarm_sitl.node.open_run_for_children), else <sub> itself (compose: a container per part, flat names)."""
    own = run_dir / sub / name
    return own if own.is_dir() else run_dir / sub


def lie_control(run_dir: Path, i: int) -> Path:
    """The control file that switches agent i's companion process to a scenario's lie (swarm_sitl.companion_lie)."""
    name = f"{agent_id(i)}.companion"
    return part_folder(run_dir, "control", name) / f"{name}.lie"


def rt_lie_control(d: PartDir, i: int) -> Path:
    """In real time the lie control file is in the companion's own directory, which it consumes it from."""
    return d.path / lie_control(d.path, i).name


def hub_spec(sc: Scenario, folder: RunFolder, ports: Ports, speed: float, keys: Path | PartDir) -> ProcSpec:
    """The Mesh Hub's process; `keys`: its own directory (sitl_core.custody) or one with swarm.key and hub-control.key."""
    d = keys if isinstance(keys, PartDir) else None
    keys = keys.keys if isinstance(keys, PartDir) else keys
    # --control-key: the launcher's own hub-control key (no companion holds it): the launcher taps the hub and
    # sets per-node loss for the scenario's attacks and radio_loss; --swarm-key: the hub learns routes and
    # positions only from frames that verify under it (every companion holds it: it commands nothing);
    # --bound-routes: and each agent's only from its vehicle's radio, as the launcher binds it (swarm_sitl.hub_routes).
    argv = python_module("companion.mesh_hub", "--port", str(ports.hub), "--loss", f"{sc.mesh.loss:g}",
                         "--range", f"{sc.mesh.range_m:g}", "--delay", f"{sc.mesh.delay_s / speed:g}",
                         "--seed", str(sc.seed + 7919), "--duration", str(sc.duration_s / speed + 60.0),
                         "--control-key", str(keys / key_name("hub-control")), "--swarm-key", str(keys / key_name("swarm")),
                         "--bound-routes")
    if d is None:
        return ProcSpec(HUB_PROCESS, argv, folder.path / "logs" / "mesh_hub.log")
    return _spec(HUB_PROCESS, argv, folder, d)


# ---------------------------------------------------------------------------- event files
class EventTail:
    """Reads the complete lines appended to a JSON-lines file since the last call."""

    def __init__(self, path: Path, source: str) -> None:
        self.path, self.source, self._pos = path, source, 0

    def read(self) -> list[dict[str, Any]]:
        try:
            with self.path.open("rb") as f:
                f.seek(self._pos)
                data = f.read()
        except FileNotFoundError:
            return []
        end = data.rfind(b"\n") + 1
        self._pos += end
        return [e for e in (_parse(line, self.source) for line in data[:end].splitlines()) if e is not None]


def _parse(line: bytes, source: str) -> dict[str, Any] | None:
    try:
        e = json.loads(line)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None
    if not isinstance(e, dict) or "event" not in e or "t" not in e:
        return None
    # The file says whose an event is, never the line: each part writes only its own file (key custody), and
    # a companion's line that says "gateway" would be the FMU's evidence forged.
    e["source"] = "gateway" if source == "fmu" and e["event"] in GATEWAY_EVENTS else source
    return e


def merge_events(folder: RunFolder) -> list[dict[str, Any]]:
    """All processes' events and the launcher's, sorted by time, written as events.jsonl."""
    events: list[dict[str, Any]] = []
    for f in sorted((folder.path / "events").glob("*.jsonl")):  # <agent>.<source>.jsonl, launcher.world.jsonl
        events += EventTail(f, f.name.split(".")[1]).read()
    events.sort(key=lambda e: float(e["t"]))
    with folder.events.open("w", encoding="utf-8") as out:
        for e in events:
            out.write(json.dumps(e, separators=(",", ":"), default=str) + "\n")
    return events


# ---------------------------------------------------------------------------- the run
class RealtimeRun:
    """Starts the processes, plays the `world` (faults, ground truth, trajectory) and writes the folder."""

    def __init__(self, sc: Scenario, folder: RunFolder, keys: Path, ports: Ports, speed: float,
                 vehicles_only: bool = False, log: Any = None, isolate: bool = True) -> None:
        self.sc, self.folder, self.keys, self.ports = sc, folder, keys, ports  # keys: the source, the launcher's
        self.speed, self.vehicles_only, self.isolate = speed, vehicles_only, isolate
        self.n = sc.agents.count
        self.log = log or (lambda line: print(line, flush=True))
        self.homes = sc.homes()
        (folder.path / "events").mkdir(exist_ok=True)
        (folder.path / "logs").mkdir(exist_ok=True)
        # A reused --out folder: the processes append.
        for old in [*(folder.path / "events").glob("*.jsonl"), *(folder.path / "logs").glob("*"),
                    *folder.path.glob("agent_*.tlog")]:
            old.unlink()
        self.world_file = folder.path / "events" / "launcher.world.jsonl"
        self.events = EventLog(self.world_file)
        self.recorder = Recorder(folder, min_interval_s=0.5)
        self.recorder.geometry_from_scenario(sc)
        self.watch = SafetyWatch(sc, self.homes)
        self.sup = Supervisor(on_event=self._process_event)
        self.relay = self._make_relay()
        self.mission = build_mission(SwarmConfig.from_scenario(sc).mission)
        self.executor = ScenarioExecutor(sc.faults, self)  # this run is the executor's port (the methods below)
        self.injections = InjectionRetry(self._send_failure, self._inject_ack, self.emit, speed)
        self.killed: set[str] = set()  # processes stopped on purpose by a fault
        self.tails = [EventTail(f, f.name.split(".")[1]) for f in
                      (folder.path / "events" / f"{agent_id(i)}.{s}.jsonl" for i in range(self.n)
                       for s in ("vehicle", "fmu", "scm"))]
        self.view: dict[str, Any] = {"health": {}, "task": {}, "cells": {}, "recent": []}
        self.cpu: dict[str, float] = {}
        self._enable_tries = [0] * self.n
        self.failure_enable_tries = 50  # SYS_FAILURE_EN over each GCS link, once per 0.1 s until confirmed
        self.stop_requested = False
        self.echo = False  # print notable events as lines (no dashboard)
        self.epoch_unix = math.inf  # set by start() once every process is ready
        self.started = False
        self.attacker: RtAttacker | None = None  # set by start() when the scenario has attacks or radio_loss
        self.feed: SensorFeed | None = None  # set by start() when the scenario flies the reactive layer
        self.routes: RouteBinder | None = None  # set by start(): each agent's radio bound at the hub
        self.custody: Custody | None = None  # set by start(): each process's own keys (sitl_core.custody)
        self.outputs: list[Path] = []  # the run-folder files handed to the processes (given back at the end)

    def _make_relay(self) -> GcsRelay:
        """The vehicles' GCS links land here (127.0.0.1, a port each); the GCS listens on ports.gcs."""
        return GcsRelay([self.ports.relay(i) for i in range(self.n)], ("127.0.0.1", self.ports.gcs),
                        on_attitude=self._attitude)

    def process_logs(self) -> dict[str, Path]:
        """Each component process's stdout/stderr log, by process name (`A.companion`, `A.fmu`, ...)."""
        return {name: p.spec.log for name, p in self.sup.procs.items()}

    def process_report(self, wall_s: float) -> list[dict[str, Any]]:
        return process_report(self, wall_s)

    # ------------------------------------------------------------------ time
    def now(self) -> float:
        """Simulated seconds since the shared epoch (negative before it)."""
        return (time.time() - self.epoch_unix) * self.speed

    def _emit(self, agent: int | None, event: str, **fields: Any) -> None:
        self.emit(self.now(), agent, event, **fields)

    # ------------------------------------------------------------------ start
    def start(self) -> None:
        """Hand each process its own keys, spawn them, wait until each one's loop is ready (the start
        barrier: a file in each one's own directory), then set the epoch."""
        custody = self._open_custody()
        dirs = custody.dirs
        specs = [] if self.vehicles_only else [hub_spec(self.sc, self.folder, self.ports, self.speed, dirs[HUB_PROCESS])]
        for i in range(self.n):
            specs += agent_specs(self.sc, i, self.folder, dirs, self.ports, self.speed, self.vehicles_only)
        for s in specs:
            self.sup.start(s)
        paced = [p for name, p in self.sup.procs.items() if name != HUB_PROCESS]  # the hub has no Pacer
        t0, deadline = time.monotonic(), time.monotonic() + READY_TIMEOUT_S
        while time.monotonic() < deadline and not self.stop_requested:
            ready = custody.ready_pids()
            if all(p.popen.pid in ready or p.popen.poll() is not None for p in paced):
                break
            self.relay.poll(0.05)
        if not self.vehicles_only:  # every vehicle's radio bound at the hub before its companion speaks
            self.routes = self._route_binder()
            bind_deadline = time.monotonic() + ROUTE_BIND_TIMEOUT_S
            while not self.routes.all_bound() and time.monotonic() < bind_deadline and not self.stop_requested:
                self.routes.step()
                self.relay.poll(0.02)
        self.epoch_unix = time.time() + 0.2
        custody.publish("start_epoch", f"{self.epoch_unix:.6f}")
        self.started = True
        if self.sc.odcas.reactive and not self.vehicles_only:
            self.feed = SensorFeed(self.sc, {i: ("127.0.0.1", self.ports.sensor(i)) for i in range(self.n)},
                                   self.ports.feed)
        if not self.vehicles_only and any(f.kind in ATTACKS | TAP_KINDS for f in self.executor.pending):
            try:
                self.attacker = self._attacker()
            except (OSError, ValueError, KeyMaterialError) as exc:  # the run goes on; those faults say why
                self.log(f"attacks disabled: {exc}")
        self.log(f"{len(specs)} processes started and ready in {time.monotonic() - t0:.1f} s; simulated time 0 now")

    def _open_custody(self) -> Custody:
        """Each process's private key directory (and, as root, its uid), the run-folder files it writes handed
        to it; said once, as a line and a key_custody event."""
        from companion.dialect import load_dialect

        load_dialect()  # generated now, by the launcher, if it must be: no part may write the sources
        self.custody = custody = Custody.open(self.keys, run_holders(self.sc, self.vehicles_only), self.isolate,
                                              avoid=self.folder.path)
        if custody.mode == "uid":  # can a part's uid run this interpreter and read the run folder? else say why
            why = custody.probe(self.folder.path, [sys.executable, "-c", PROBE.format(_rel(self.folder, self.folder.scenario_copy))])
            if why is not None:
                custody.demote(why)
        if custody.mode == "uid":  # a part writes only the files handed to it, whatever this process's umask
            seal(self.folder.path)
        for i in range(self.n):
            for name, paths in part_outputs(self.folder, i, self.vehicles_only).items():
                for path in paths:
                    custody.give(path, name)
                    self.outputs.append(path)
        if custody.mode == "uid":
            uids = sorted(d.uid for d in custody.dirs.values() if d.uid is not None)
            self.log(f"key custody: a uid per process ({uids[0]}..{uids[-1]}), each with only its part's keys")
        else:
            self.log(f"key custody: a directory per process, one uid ({custody.reason}): the boundary between "
                     "the processes is the code's, not the OS's")
        self._emit(None, "key_custody", **custody.record())
        return custody

    def _attacker(self) -> RtAttacker:
        import numpy as np

        p = self.ports
        return RtAttacker(self.keys, p.hub, p.gw_scm, p.smi_url, lambda i: self._pos(i, self.relay.telemetry[i]),
                          lambda: self.epoch_unix + self.now(), np.random.default_rng(self.sc.seed + 104729),
                          SwarmConfig.from_scenario(self.sc),
                          on_end=lambda f, n: self._emit(f.agent, "attack_end", kind=f.kind, sent=n))

    def _route_binder(self) -> RouteBinder:
        p = self.ports

        def vehicle_pid(i: int) -> int | None:
            proc = self.sup.procs.get(f"{agent_id(i)}.vehicle")
            return proc.popen.pid if proc is not None and proc.popen.poll() is None else None

        def fixed(i: int) -> list[int]:
            return [p.gcs, p.hub, p.feed, p.api(i), p.relay(i), p.fmu_ap(i), p.gw_scm(i), p.radio(i), p.smi(i),
                    p.sensor(i)]

        def bound(i: int, addrs: list[tuple[str, int]], acked: bool) -> None:
            self._emit(i, "hub_route", addrs=[f"{h}:{port}" for h, port in addrs], acked=acked)

        return RouteBinder(p.hub, keystore.load(self.keys, "hub-control"), self.n, vehicle_pid, fixed,
                           SwarmConfig.mesh_sysid, bound)

    def endpoints_text(self) -> str:
        p = self.ports
        lines = [f"GCS endpoints ({self.n} agents, sysid 1..{self.n}):",
                 f"  QGroundControl / any GCS: listen on UDP {p.gcs} (all agents, via the launcher's relay)",
                 f"  MAVProxy: mavproxy.py --master=udpin:127.0.0.1:{p.gcs}   (one vehicle: --master=udpin:127.0.0.1:{p.api(0)})"]
        lines += [f"  MAVSDK agent {agent_id(i)} (sysid {i + 1}): udpin://127.0.0.1:{p.api(i)}" for i in range(self.n)]
        lines.append(f"  run folder: {self.folder.path}")
        return "\n".join(lines)

    # ------------------------------------------------------------------ loop
    def run(self, end_s: float) -> float:
        """Until `end_s` simulated seconds (or a stop request); returns wall seconds since the epoch."""
        last_house, last_slow = 0.0, 0.0
        while not self.stop_requested and self.now() < end_s:
            self.relay.poll(0.01)
            if self.attacker is not None:
                self.attacker.step(self.now())
            if self.feed is not None:
                self.feed.step(self.now(), self._truth())
            mono = time.monotonic()
            if mono - last_house >= 0.1:
                last_house = mono
                self._housekeeping(self.now())
            if mono - last_slow >= 0.5:
                last_slow = mono
                self.sup.poll()
                self._tail_events()
                self._sample_cpu()
        return time.time() - self.epoch_unix

    def _housekeeping(self, now: float) -> None:
        if now < 0:
            return
        self.executor.step(now)
        self.injections.step(now)
        if self.routes is not None:  # a vehicle that exits is bound to nothing, one started again anew
            self.routes.step()
        for i, tm in enumerate(self.relay.telemetry):
            enable = tm.heard_wall is not None and not tm.failure_injection_enabled
            if enable and self._enable_tries[i] < self.failure_enable_tries:
                self._enable_tries[i] += 1  # bounded: once per 0.1 s until confirmed
                self.relay.enable_failure_injection(i, i + 1)
            pos = self._pos(i, tm)
            if pos is not None:
                ident = agent_id(i)
                self.recorder.sample(now, ident, pos[0], pos[1], -pos[2], tm.mode,
                                     self.view["health"].get(i, ["NOMINAL"] * 3), self.view["task"].get(i), tm.battery_soc)
        self.watch.separation(now, [(i, p, tm.landed) for i, tm in enumerate(self.relay.telemetry)
                                    if (p := self._pos(i, tm)) is not None])

    def _truth(self) -> list[Truth | None]:
        """Every vehicle as last heard (swarm frame), for the proximity sensors (None: not heard yet)."""
        out: list[Truth | None] = []
        for i, tm in enumerate(self.relay.telemetry):
            pos = self._pos(i, tm)
            out.append(None if pos is None else
                       Truth(pos, tm.vel_ned, tm.yaw, not tm.landed and not tm.emergency, tm.ned_t))
        return out

    def _pos(self, i: int, tm: Telemetry) -> tuple[float, float, float] | None:
        if tm.ned is None:
            return None
        return (tm.ned[0] + self.homes[i][0], tm.ned[1] + self.homes[i][1], tm.ned[2])

    def _attitude(self, i: int, tm: Telemetry) -> None:
        """Every ATTITUDE message: tilt, crash and geofence ground truth (as SafetyWatch.observe in lockstep)."""
        now, pos = self.now(), self._pos(i, tm)
        if pos is None or now < 0:
            return
        st = VehicleState(euler=(tm.roll, tm.pitch, 0.0), crashed=tm.emergency, landed=tm.landed,
                          crash_reason=next((t for t in reversed(tm.texts) if "crash" in t.lower()), "emergency"))
        for ev in self.watch.observe(now, i, pos, st):
            self._emit(i, ev.pop("event"), **ev)

    # ------------------------------------------------------------------ faults: the executor's port
    def emit(self, t: float, agent: int | None, event: str, **fields: Any) -> None:
        t = max(0.0, t)
        self.events.emit(t, agent, event, source="world", **fields)
        self._remember({"t": t, "agent": agent, "event": event, "source": "world", **fields})

    def inject_vehicle_fault(self, f: FaultSpec) -> None:
        """MAV_CMD_INJECT_FAILURE over the vehicle's GCS link, resent until a COMMAND_ACK (InjectionRetry)."""
        if f.kind not in INJECT:
            self._emit(f.agent, "fault_injection", kind=f.kind, via="none",
                       result="not supported in real time (no MAV_CMD_INJECT_FAILURE unit for it)")
            return
        self.injections.start(f, self.now())

    def set_mesh_loss(self, f: FaultSpec) -> None:
        """radio_loss's mesh side and mesh_loss (its onset, and its end with magnitude 0) as lockstep's node
        loss: a hub control datagram for the agent's frames."""
        if self.attacker is None:
            self._emit(f.agent, "fault_injection", kind=f.kind, via="none", result="no mesh hub tap")
            return
        self._start_attack(f, self.now(), p=f.magnitude)

    def silence(self, f: FaultSpec) -> None:
        """scm_crash, agent_loss: SIGKILL of the agent's companion; scm_freeze: SIGSTOP."""
        if self.vehicles_only:
            self._emit(f.agent, "fault_injection", kind=f.kind, via="none", result="no companion (--vehicles-only)")
            return
        name, sig = f"{agent_id(f.agent)}.companion", SIGNAL_FAULTS[f.kind]
        self.killed.add(name)
        self.sup.signal(name, sig)
        self._emit(f.agent, "fault_injection", kind=f.kind, via=f"signal {sig.name} to {name}")

    def start_attack(self, f: FaultSpec) -> None:
        if f.kind in COMPANION_LIES and not self.vehicles_only:  # the companion process itself lies
            assert self.custody is not None
            path = rt_lie_control(self.custody.dirs[f"{agent_id(f.agent)}.companion"], f.agent)
            write_lie(path, f)
            self._emit(f.agent, "fault_injection", kind=f.kind, via=f"control file {path.name} to {agent_id(f.agent)}.companion",
                       duration_s=f.duration_s)
        elif f.kind in ATTACKS and self.attacker is not None:
            self._start_attack(f, self.now(), rate_hz=10, duration_s=f.duration_s)
        else:
            self._emit(f.agent, "fault_injection", kind=f.kind, via="none", result="not supported in real time")

    def _start_attack(self, f: FaultSpec, now: float, **fields: Any) -> None:
        assert self.attacker is not None
        try:
            self._emit(f.agent, "fault_injection", kind=f.kind, via=self.attacker.start(f, now), **fields)
        except (OSError, ValueError, KeyMaterialError) as exc:  # e.g. the SMI group cannot be joined
            self._emit(f.agent, "fault_injection", kind=f.kind, via="none", result=f"error: {exc}")

    def _send_failure(self, f: FaultSpec) -> None:
        self.relay.inject_failure(f.agent, f.agent + 1, *failure_args(f))

    def _inject_ack(self, f: FaultSpec) -> int | None:
        return self.relay.telemetry[f.agent].acks.get(M.MAV_CMD_INJECT_FAILURE)

    # ------------------------------------------------------------------ processes and events
    def _process_event(self, ev: dict[str, Any]) -> None:
        """The supervisor's process_exit (with its code) and process_restart (a spec with restart=True)."""
        name = ev["process"]
        agent = next((i for i in range(self.n) if name.startswith(agent_id(i) + ".")), None)
        if ev.get("event") == "process_restart":
            self._emit(agent, "process_restart", process=name, restarts=ev.get("restarts"))
            self.log(f"process {name} restarted ({ev.get('restarts')} restarts)")
            return
        expected = name in self.killed
        spec = self.sup.procs.get(name)
        restarted = spec is not None and spec.spec.restart and ev.get("code") != 0
        self._emit(agent, "process_exit", process=name, code=ev.get("code"), expected=expected)
        if not expected:
            again = "restarting" if restarted else "not restarted"
            self.log(f"process {name} exited with code {ev.get('code')} ({again}; log {ev.get('log')})")

    def _tail_events(self) -> None:
        for tail in self.tails:
            for e in tail.read():
                self._remember(e)

    def _remember(self, e: dict[str, Any]) -> None:
        a, name = e.get("agent"), e["event"]
        if name == "health_change" and e.get("source") == "fmu":
            self.view["health"][a] = e.get("health_vector")
        elif name == "fsm":
            self.view["task"][a] = e.get("state")
        elif name == "cell_searched":
            self.view["cells"].setdefault(e.get("cell"), set()).add(a)
            frac = len(self.view["cells"]) / max(1, self.mission.cells_total)
            self.recorder.coverage(float(e["t"]), frac)
        if name in SHOWN_EVENTS:
            who = agent_id(a) if isinstance(a, int) else "-"
            extra = {k: v for k, v in e.items() if k not in ("t", "agent", "event", "source")}
            line = f"{float(e['t']):7.2f} {who} {e.get('source', '?')}/{name} {json.dumps(extra, default=str)[:70]}"
            self.view["recent"] = (self.view["recent"] + [line])[-8:]
            if self.echo:
                self.log(line)

    def _sample_cpu(self) -> None:
        tick = os.sysconf("SC_CLK_TCK")
        for name, p in self.sup.procs.items():
            try:
                fields = Path(f"/proc/{p.popen.pid}/stat").read_text().rsplit(")", 1)[1].split()
                self.cpu[name] = (int(fields[11]) + int(fields[12])) / tick
            except (OSError, IndexError, ValueError):
                continue

    # ------------------------------------------------------------------ dashboard
    def snapshot(self) -> Any:
        from swarm_sitl.dashboard import AgentView, SwarmView

        agents = []
        for i, tm in enumerate(self.relay.telemetry):
            age = None if tm.heard_wall is None else time.monotonic() - tm.heard_wall
            link = "—" if age is None else ("ok" if age < 2 else "LOST") + f" {age * 1000:.0f} ms"
            pos = self._pos(i, tm)
            scm = self.sup.procs.get(f"{agent_id(i)}.companion")
            alive = age is not None and age < 3 and (scm is None or (scm.exit_code is None and f"{agent_id(i)}.companion" not in self.killed))
            agents.append(AgentView(agent_id(i), tm.mode, self.view["health"].get(i, ["NOMINAL"] * 3),
                                    str(self.view["task"].get(i) or "—"), tm.battery_soc, link, tm.armed, alive,
                                    None if pos is None else (pos[0], pos[1], -pos[2])))
        cov = len(self.view["cells"]) / max(1, self.mission.cells_total)
        return SwarmView(max(0.0, self.now()), agents, cov, tuple(self.view["recent"]),
                         title=f"{self.sc.name} (real time ×{self.speed:g})")

    # ------------------------------------------------------------------ end
    def stop(self) -> None:
        if self.attacker is not None:
            self.attacker.close()
        if self.routes is not None:
            self.routes.close()
        self.sup.stop_all(timeout_s=8.0)
        self._tail_events()
        if self.feed is not None:  # what each sensor did, with the age of the truth it scanned (docs/swarm.md)
            for i in self.feed.sensors:
                r = self.feed.report(i)
                self._emit(i, "odcas_sensor", scans=r["scans"], detections=r["detections"], **r["feed"])
            self.feed.close()
        self.relay.close()
        self.events.close()
        self.recorder.close()
        if self.custody is not None:  # the keys go; the files the processes wrote are the launcher's again
            for path in self.outputs:
                with contextlib.suppress(OSError):
                    os.chown(path, os.getuid(), os.getgid(), follow_symlinks=False)
            self.custody.close()


# ---------------------------------------------------------------------------- outputs
def read_part_file(path: Path) -> str:
    """A file from a part's own folder (part_folder: its log, its exit record), opened O_NOFOLLOW: a link the
    part put there in its place (to another part's record, a key) raises OSError (ELOOP), never read through."""
    fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    with os.fdopen(fd, "r", encoding="utf-8", errors="replace") as f:
        return f.read()


def _last_json(log: Path) -> dict[str, Any]:
    """The JSON summary line a process prints on exit (its last line that parses); none from a link
    (read_part_file)."""
    try:
        lines = read_part_file(log).splitlines()
    except OSError:
        return {}
    for line in reversed(lines):
        if line.startswith("{"):
            try:
                out = json.loads(line)
                return out if isinstance(out, dict) else {}
            except json.JSONDecodeError:
                continue
    return {}


def log_figures(log: Path) -> dict[str, Any]:
    """What a process's exit record (its last JSON line) says: the vehicle's physics time and late ticks,
    a loop's overruns."""
    js = _last_json(log)
    return {k: js[k] for k in ("sim_s", "late_ticks", "overruns") if k in js}


def launcher_record(wall_s: float, name: str = "launcher") -> dict[str, Any]:
    """processes.json's line for this process itself."""
    import resource

    me = resource.getrusage(resource.RUSAGE_SELF)
    return {"process": name, "pid": os.getpid(), "exit_code": None, "killed_by_fault": False,
            "cpu_s": round(me.ru_utime + me.ru_stime, 2),
            "cpu_pct": round(100 * (me.ru_utime + me.ru_stime) / max(wall_s, 1e-9), 1)}


def process_report(run: RealtimeRun, wall_s: float) -> list[dict[str, Any]]:
    out = []
    for name, p in run.sup.procs.items():
        rec: dict[str, Any] = {"process": name, "pid": p.popen.pid, "exit_code": p.exit_code,
                               "killed_by_fault": name in run.killed, "cpu_s": round(run.cpu.get(name, 0.0), 2),
                               "cpu_pct": round(100 * run.cpu.get(name, 0.0) / max(wall_s, 1e-9), 1)}
        out.append({**rec, **log_figures(p.spec.log)})
    return [*out, launcher_record(wall_s)]


def build_summary(run: RealtimeRun, events: list[dict[str, Any]], sim_s: float, wall_s: float,
                  procs: list[dict[str, Any]], reason: str | None = None) -> dict[str, Any]:
    """summary.json; `reason` (a signal, an error) marks the run incomplete (`"complete": false`)."""
    logs = {name: _last_json(log) for name, log in run.process_logs().items()}
    ends = {i: agent_end(run, i, logs) for i in range(run.n)}
    # What "keeps up" means: the slowest vehicle's physics time at the end over the wall time since the
    # epoch (its own x-factor counts the wait for the epoch too). Without vehicle lines: the nominal speed.
    veh_rtf = [p["sim_s"] / max(wall_s, 1e-9) for p in procs if "sim_s" in p]
    return assemble_summary(run.sc, "realtime", events, run.watch, run.mission, ends, sim_s, wall_s,
                            min(veh_rtf) if veh_rtf else sim_s / max(wall_s, 1e-9), reason=reason)


def agent_end(run: RealtimeRun, i: int, logs: dict[str, dict[str, Any]]) -> AgentEnd:
    """Agent i at the end, from its processes' exit lines: the companion's summary (bundle, auctions, its
    links' and checks' refusals), the FMU's security and the vehicle's links and SMI node (the same parts
    as lockstep's, swarm_sitl.executor)."""
    ident = agent_id(i)
    comp, fmu, veh = (logs.get(f"{ident}.{p}", {}) for p in ("companion", "fmu", "vehicle"))
    scm = comp.get("summary", {})
    links = comp.get("links") or {"mesh": scm.get("security", {})}  # an older companion: its mesh counters only
    parts = [vehicle_security(veh.get("links", []), int(veh.get("smi_rejected", 0))),
             fmu_security(fmu.get("security", {}), {}),
             companion_security(scm.get("security", {}), links.values(),
                                int(comp.get("smi_security", {}).get("rejected_smi_auth", 0)),
                                int(comp.get("rejected_aead", 0)))]
    live = f"{ident}.companion" not in run.killed and i not in run.watch.crashed
    return AgentEnd(live=live, bundle=list(scm["bundle"]) if "bundle" in scm else None,
                    auctions=int(scm.get("auctions", 0)), security=security_block(parts),
                    odcas=agent_odcas(comp.get("odcas"), run.feed, i))


def finish(run: RealtimeRun, wall_s: float, report: bool = True, reason: str | None = None) -> dict[str, Any]:
    sim_s = max(0.0, wall_s * run.speed)
    events = merge_events(run.folder)
    procs = run.process_report(wall_s)
    (run.folder.path / "processes.json").write_text(json.dumps(procs, indent=1), encoding="utf-8")
    summary = build_summary(run, events, sim_s, wall_s, procs, reason=reason)
    write_summary(run.folder, summary)
    if report:
        from swarm_sitl.report import write_report

        write_report(run.folder.path)
    return summary


# ---------------------------------------------------------------------------- CLI
def run_main(args: argparse.Namespace) -> int:
    from swarm_proto.errors import UserError

    sc = scenario_from_args(args)
    if not 1 <= sc.agents.count <= MAX_AGENTS:
        raise UserError(f"--agents {sc.agents.count}: real time supports 1..{MAX_AGENTS} (API ports 14540+i stop at 14549)")
    if not 0.05 <= args.speed <= 20:
        raise UserError(f"--speed {args.speed}: expected 0.05..20")
    key_loader(args.keys, sc.agents.count)  # generates missing keys in --keys (0600)
    try:
        ports = ports_from_env()
    except ValueError as exc:
        raise UserError(str(exc)) from None
    folder = RunFolder.create(args.out, sc.name)
    folder.save_scenario(sc)
    try:
        run = RealtimeRun(sc, folder, Path(args.keys).resolve(), ports, args.speed, args.vehicles_only,
                          isolate=not getattr(args, "no_isolate", False))
    except OSError as exc:
        raise UserError(f"cannot bind the GCS relay ports {ports.relay(0)}..: {exc} (another run? set ${PORT_OFFSET_ENV})") from None

    stopped_by: list[int] = []

    def on_signal(signum: int, frame: Any) -> None:
        stopped_by.append(signum)
        run.stop_requested = True

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    dash: threading.Thread | None = None
    failure: Exception | None = None
    try:
        run.start()
        print(run.endpoints_text(), flush=True)
        if not args.no_dashboard and sys.stdout.isatty():
            from swarm_sitl.dashboard import run_dashboard

            dash = threading.Thread(target=run_dashboard, args=(run.snapshot, lambda: run.stop_requested),
                                    daemon=True)
            dash.start()
            run.log = lambda line: None  # the dashboard shows process exits among its events; no prints under it
        else:
            run.echo = True  # plain lines instead of the dashboard
        wall = run.run(sc.duration_s)
    except Exception as exc:  # e.g. a write error: the folder still gets its (incomplete) summary, then it goes on
        failure = exc
    finally:
        interrupted = run.stop_requested
        run.stop_requested = True
        if dash is not None:
            dash.join(timeout=2.0)
        run.stop()
        for s, h in previous.items():
            signal.signal(s, h)
    wall = max(0.0, time.time() - run.epoch_unix) if interrupted or failure else wall
    reason = None
    if failure is not None:
        reason = f"stopped by {type(failure).__name__}: {failure}"
    elif interrupted:
        reason = f"interrupted by {signal.Signals(stopped_by[0]).name}" if stopped_by else "stopped before the end"
    summary = finish(run, wall, reason=reason)
    if failure is not None:
        raise failure
    _print_end(run, summary, interrupted)
    return 128 + stopped_by[0] if stopped_by else (130 if interrupted else 0)


def _print_end(run: RealtimeRun, s: dict[str, Any], interrupted: bool) -> None:
    print(("interrupted: " if interrupted else "") + f"{s['scenario']}: {s['sim_time_s']:.1f} s simulated in "
          f"{s['wall_time_s']:.1f} s at speed {run.speed:g}; slowest vehicle x{s['real_time_factor']:.2f} real time")
    for p in json.loads((run.folder.path / "processes.json").read_text()):
        print(f"  {p['process']:<14} exit {p['exit_code']!s:<4} cpu {p['cpu_pct']:5.1f} %"
              + (f"  late ticks {p['late_ticks']}" if "late_ticks" in p else "")
              + ("  (killed by fault)" if p["killed_by_fault"] else ""))
    for f in s["faults"]:
        d, t0 = f["detected_s"], f["onset_s"]
        detect = "-" if d is None else f"{(d - t0) * 1000:.0f} ms"
        print(f"fault {f['kind']} on agent {agent_id(f['agent'])} at {t0:.2f} s: detected {detect}, "
              f"H={'/'.join(f['health_vector'])}, max tilt {f['max_tilt_deg']:.1f} deg, contained={f['contained']}")
    print(f"run folder: {run.folder.path}")
