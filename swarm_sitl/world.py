"""The lockstep world: every agent's components on one simulated clock, in one or more processes.

Per agent, the same component classes the real-time processes run (DESIGN §3):

    SwarmCoordinator --(MemoryLink, signed)--> LockFilterGateway --(MemoryLink, signed)--> Autopilot -> Vehicle
          |  ScmPort                               SafetyMonitor                         SmiNode   |
          +---------------------------- SMI: local:// CAN FD bus, SecOC ---------------------------+
    companions <--- the mesh (radio model: range, loss, delay; signed with the swarm key) --->

One tick is one physics step (1/250 s). Agents are split into `AgentGroup`s, one per worker process
(`workers=1`: one group in this process); a group steps its agents tick by tick, in this order per
tick: its agents' scheduled faults, then per agent vehicle, SMI node, FMU (at FMU_RATE_HZ), gateway and
autopilot, companion (at its rate), then its agents' attacks. Groups meet at every mesh-period boundary
(the companion's step period) and after every simulated second: there the `World` puts what every agent
sent on the air (`companion.mesh.PeriodMesh`) in one fixed order, hands each group the frames now due to
its agents, and feeds the ground-truth observers (separation, crashes, geofence, coverage, assignments),
the recorder and the event log, merging every group's events by (tick, phase, agent, emission order).
Nothing an agent does depends on which group it is in, so a seed gives bit-identical events and summary
with 1 or N workers (docs/lockstep.md says why).
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import pickle
import signal
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any, NamedTuple, cast

import numpy as np

from companion.aead import AeadLink
from companion.config import SwarmConfig
from companion.dialect import load_dialect
from companion.mesh import PeriodMesh, radio_link_model
from companion.mission import Mission, build_mission
from companion.scm import SwarmCoordinator, coverage_audit
from companion.smi_port import ScmPort
from fmu_gateway.gateway import LockFilterGateway
from fmu_gateway.geofence import Geofence
from fmu_gateway.monitor import SafetyMonitor
from fmu_gateway.params import FmuParams
from sim_bridge.api import GeoPoint
from sim_bridge.autopilot import Autopilot
from sim_bridge.smi_node import SmiNode
from sim_bridge.vehicle import Vehicle
from sitl_core import keys as keyfiles
from sitl_core.clock import SimClock
from sitl_core.links import memory_pair
from sitl_core.mav import MavEndpoint
from sitl_core.secoc import SmiAuth
from sitl_core.smi_bus import open_smi_bus
from swarm_sitl import attacks
from swarm_sitl.executor import (
    LockstepPort,
    ScenarioExecutor,
    companion_security,
    fmu_security,
    security_block,
    vehicle_security,
)
from swarm_sitl.metrics import SafetyWatch
from swarm_sitl.proximity import ProximitySensor
from swarm_sitl.runfolder import EventLog, Recorder, RunFolder
from swarm_sitl.scenario import FaultSpec, Scenario, agent_id, vehicle_params
from swarm_sitl.summarize import SILENT_KINDS

PHYSICS_HZ = 250
SAMPLE_HZ = 2.0  # trajectory samples for the report
WATCH_HZ = 50.0  # tilt / geofence / separation checks
STATE_DIGEST_HZ = 50.0  # how often assignment digests are compared
LINK_HZ = 50.0  # MAVLink hops (gateway, autopilot rx/tx): PX4's own offboard/telemetry handling is <= 50 Hz

# Phases of a tick: the merge order of events and of what goes on the air (a key is (tick, phase, agent, seq)).
FAULTS, AGENTS, POSITIONS, WATCH, ASSIGN, ATTACKS = range(6)
NOT_AN_AGENT = -1

EventSink = Callable[[dict[str, Any]], None]
Key = tuple[int, int, int, int]
Keys = Callable[[str, int | None], bytes]
Truth = tuple[int, tuple[float, float, float], tuple[float, float, float]]  # agent, (n, e, up), (vn, ve, vup)


def tick_rates(fmu_params: FmuParams, config: SwarmConfig) -> dict[str, int]:
    """Every how many ticks each part runs (the FMU, the companion = the mesh period, the observers)."""
    return {
        "fmu": max(1, round(PHYSICS_HZ / fmu_params.FMU_RATE_HZ)),
        "scm": max(1, round(PHYSICS_HZ / config.rate_hz)),
        "watch": max(1, round(PHYSICS_HZ / WATCH_HZ)),
        "digest": max(1, round(PHYSICS_HZ / STATE_DIGEST_HZ)),
        "link": max(1, round(PHYSICS_HZ / LINK_HZ)),
    }


def default_workers() -> int:
    """The cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


@dataclass
class Agent:
    index: int
    ident: str
    vehicle: Vehicle
    autopilot: Autopilot
    smi_node: SmiNode
    fmu: SafetyMonitor
    gateway: LockFilterGateway
    scm_port: ScmPort
    scm: SwarmCoordinator
    home_ne: tuple[float, float]
    endpoints: dict[str, MavEndpoint] = field(default_factory=dict)
    scm_running: bool = True  # False after scm_crash / scm_freeze / agent_loss
    silent: bool = False  # agent_loss: no mesh at all

    def pos_swarm(self) -> tuple[float, float, float]:
        n, e, d = self.vehicle.state.pos_ned
        return (n + self.home_ne[0], e + self.home_ne[1], d)


class Snap(NamedTuple):
    """What the world's observers need of one agent at one tick (its ground truth and public state)."""

    agent: int
    pos: tuple[float, float, float]  # swarm frame, NED
    roll: float
    pitch: float
    crashed: bool
    crash_reason: str
    landed: bool
    mode: str
    soc: float
    health: list[str]  # the FMU's health vector
    role: str  # "LOST" once the companion stopped
    scm_running: bool
    epoch: int
    cleared_epoch: int
    digest: int
    new_cells: tuple[int, ...]  # cells this agent searched since its last snap
    bundle: tuple[int, ...]
    vel: tuple[float, float, float]  # NED m/s


@dataclass
class PeriodIn:
    """World -> group at a boundary: the ticks to run, the frames now due to the group's agents."""

    k0: int
    k1: int
    deliveries: list[tuple[int, float, bytes]] = field(default_factory=list)  # (receiver, t, frame)
    taps: list[tuple[int, bytes]] = field(default_factory=list)  # every companion frame of the last period
    epochs: list[int] = field(default_factory=list)  # every agent's market epoch at its last snap
    flush: bool = False
    truth: list[Truth] = field(default_factory=list)  # airborne agents at the last mesh tick (proximity sensors)


@dataclass
class PeriodOut:
    """Group -> world: events, what the group's agents put on the air, snaps at the observers' ticks."""

    events: list[tuple[Key, float, Any, str, dict[str, Any]]]
    air: list[tuple[Any, ...]]  # (key, "send", t, src, frame) | (key, "inject", t, frame, to, delay) | (key, "loss", node, p)
    snaps: list[tuple[int, list[Snap]]]


# ------------------------------------------------------------------------------------ one group of agents
class _EventBuffer:
    """EventLog.emit's signature; keeps each event with its merge key until the boundary."""

    def __init__(self, group: AgentGroup) -> None:
        self.group = group
        self.items: list[tuple[Key, float, Any, str, dict[str, Any]]] = []
        self._seq = 0

    def emit(self, t: float, agent: str | int | None, event: str, **fields: Any) -> None:
        g = self.group
        owner = g.owner if g.owner is not None else (agent if isinstance(agent, int) else NOT_AN_AGENT)
        self.items.append(((g.k, g.phase, owner, self._seq), t, agent, event, fields))
        self._seq += 1


class _AirLink:
    """One companion's radio inside a group: what it sends waits for the boundary; what it receives
    was handed over at the last one."""

    def __init__(self, air: _GroupAir, node: int) -> None:
        self.air = air
        self.node = node
        self.inbox: list[bytes] = []
        self.closed = False

    def send(self, data: bytes) -> None:
        if not self.closed:
            g = self.air.group
            self.air.items.append((g.key(), "send", g.clock.now, self.node, bytes(data)))

    def recv(self) -> list[bytes]:
        if self.closed or not self.inbox:
            return []
        out, self.inbox = self.inbox, []
        return out

    def close(self) -> None:
        self.closed = True


class _GroupAir:
    """The mesh as a group's agents and attackers see it (LockstepMesh's surface)."""

    def __init__(self, group: AgentGroup) -> None:
        self.group = group
        self.items: list[tuple[Any, ...]] = []
        self.links: dict[int, _AirLink] = {}
        self.heard: dict[int, float] = {}  # node -> when its radio last received a frame
        self.taps: list[Callable[[int, bytes], None]] = []

    def attach(self, node: int) -> _AirLink:
        link = _AirLink(self, node)
        self.links[node] = link
        return link

    def radio_age(self, node: int, now: float) -> float | None:
        t = self.heard.get(node)
        return None if t is None else max(0.0, now - t)

    def set_node_loss(self, node: int, loss: float) -> None:
        self.items.append((self.group.key(node), "loss", node, loss))

    def inject(self, data: bytes, to: Sequence[int] | None = None, delay_s: float = 0.0) -> None:
        g = self.group
        self.items.append((g.key(), "inject", g.clock.now, bytes(data), None if to is None else tuple(to), delay_s))

    def tap(self, callback: Callable[[int, bytes], None]) -> None:
        self.taps.append(callback)

    def take(self, deliveries: list[tuple[int, float, bytes]], taps: list[tuple[int, bytes]]) -> None:
        for dst, t, data in deliveries:
            link = self.links.get(dst)
            if link is not None and not link.closed:
                link.inbox.append(data)
                self.heard[dst] = t
        for cb in self.taps:
            for src, data in taps:
                cb(src, data)


class AttackerView:
    """What one agent's attacker sees of the world: its own agent whole, the others only by the public
    state of their last snap (so where the others run does not matter)."""

    def __init__(self, group: AgentGroup, me: int) -> None:
        self.group = group
        self.me = me
        self.mesh = group.mesh
        self.clock = group.clock
        self.config = group.config
        self.dialect = group.dialect
        self.keys = group.keys
        self.sc = group.sc
        self.events = group.events
        self.agents = _PeerList(group, me)


class _PeerList:
    def __init__(self, group: AgentGroup, me: int) -> None:
        self.group = group
        self.me = me

    def __len__(self) -> int:
        return self.group.sc.agents.count

    def __getitem__(self, i: int) -> Any:
        if i == self.me:
            return self.group.agent(i)
        return SimpleNamespace(index=i, scm=SimpleNamespace(epoch=self.group.peer_epochs[i]))


class _PortView:
    """What the executor's LockstepPort reaches in a group: its event buffer, air, attacks and agents."""

    def __init__(self, group: AgentGroup) -> None:
        self.events = group.events
        self.mesh = group.mesh
        self.attacks = group.attacks
        self.agents = _Members(group)


class _Members:
    def __init__(self, group: AgentGroup) -> None:
        self.group = group

    def __getitem__(self, i: int) -> Agent:
        return self.group.agent(i)


class _Attacks:
    """The scenario's attacks on a group's agents: one attacker (and one seeded generator) per attacked
    agent, stepped in agent order."""

    def __init__(self, group: AgentGroup, attacked: Sequence[int]) -> None:
        self.group = group
        self.by_agent = {
            i: attacks.Attacker(AttackerView(group, i),
                                np.random.default_rng([group.sc.seed, 104729, i]))
            for i in sorted(set(attacked))
        }

    def start(self, f: FaultSpec) -> None:
        self.by_agent[f.agent].start(f)

    def step(self, now: float) -> None:
        g = self.group
        for i, attacker in self.by_agent.items():
            g.owner = i
            attacker.step(now)


def is_attack(f: FaultSpec) -> bool:
    return not f.is_vehicle_fault and f.kind not in SILENT_KINDS


class AgentGroup:
    """Some of the scenario's agents, stepped tick by tick between two boundaries (`run_period`)."""

    def __init__(self, scenario: Scenario, folder: RunFolder, keys: Keys, members: Sequence[int],
                 capture: bool = True) -> None:
        self.sc = scenario
        self.folder = folder
        self.keys = keys
        self.capture = capture
        self.clock = SimClock()
        self.dt = 1.0 / PHYSICS_HZ
        self.dialect = load_dialect()
        self.config = SwarmConfig.from_scenario(scenario)
        self.fmu_params = FmuParams().with_updates(**scenario.params.fmu)
        self.every = tick_rates(self.fmu_params, self.config)
        self.k = 0
        self.phase = FAULTS
        self.owner: int | None = None
        self._seq = 0
        self.events = _EventBuffer(self)
        self.mesh = _GroupAir(self)
        self.tlogs: list[Any] = []
        self._public_keys: dict[str, dict[int, Any]] = {}
        self.peer_epochs = [0] * scenario.agents.count
        self.agents = [self._build_agent(i) for i in members]
        self._by_index = {a.index: a for a in self.agents}
        self.attacks = _Attacks(self, [f.agent for f in attacks_of(scenario, members)])
        # the one fault dispatcher (swarm_sitl/executor.py), for this group's agents only
        self.executor = ScenarioExecutor(scenario.faults, LockstepPort(cast("World", _PortView(self))), agents=members)
        self._cells_sent = dict.fromkeys(self._by_index, 0)
        self._snaps: list[tuple[int, list[Snap]]] = []
        # Reactive OD&CAS: each agent's proximity sensor sees the others' ground truth as of the last mesh
        # tick (at most one mesh period old, part of its latency), whichever worker they run in.
        od = scenario.odcas
        self.sensors = {i: ProximitySensor(od.sensor, np.random.default_rng([scenario.seed, 7727, i]))
                        for i in members} if od.reactive else {}
        self.truth: list[Truth] = []

    def agent(self, index: int) -> Agent:
        return self._by_index[index]

    def key(self, default_owner: int = NOT_AN_AGENT) -> Key:
        owner = self.owner if self.owner is not None else default_owner
        self._seq += 1
        return (self.k, self.phase, owner, self._seq)

    # ------------------------------------------------------------------ construction
    def _emit(self, source: str) -> EventSink:
        def sink(ev: dict[str, Any]) -> None:
            fields = {k: v for k, v in ev.items() if k not in ("t", "agent", "event")}
            self.events.emit(ev.get("t", self.clock.now), ev.get("agent"), ev["event"], source=source, **fields)

        return sink

    def _endpoint(self, link: Any, sysid: int, compid: int, key: bytes, name: str, agent: int,
                  dialect: Any = None) -> MavEndpoint:
        tlog = None
        if name == "autopilot":
            tlog = open(self.folder.tlog(agent_id(agent)), "wb")  # noqa: SIM115 - closed in close()
            self.tlogs.append(tlog)
        kwargs: dict[str, Any] = {"dialect": dialect} if dialect is not None else {}
        return MavEndpoint(link, sysid, compid, key=key, clock=self.clock.unix, tlog=tlog, **kwargs)

    def _build_agent(self, i: int) -> Agent:
        sc = self.sc
        ident = agent_id(i)
        lat, lon, alt = sc.home_geo(i)
        home_ne = sc.homes()[i]
        vehicle = Vehicle(sysid=i + 1, home=GeoPoint(lat, lon, alt), seed=sc.seed * 1000 + i, dt=self.dt,
                          params=vehicle_params(sc, i))
        vehicle.set_wind(sc.wind.n, sc.wind.e, sc.wind.gust)
        core, scm_key = self.keys("smi-core", i), self.keys("smi-scm", i)  # one key per trust boundary
        link_scm, link_ap = self.keys("link-scm", i), self.keys("link-ap", i)
        capture = str(self.folder.smi_log(ident)) if self.capture else None
        # One local:// bus per agent; each node has its own handle on it, as on a real CAN bus.
        bus_v = open_smi_bus(f"local://run{id(self)}-agent{i}", i, capture=capture)
        bus_f = open_smi_bus(f"local://run{id(self)}-agent{i}", i)
        bus_c = open_smi_bus(f"local://run{id(self)}-agent{i}", i)
        smi_node = SmiNode(vehicle, bus_v, SmiAuth({"smi-core": core}, i), i, self.fmu_params.FMU_HB_TIMEOUT,
                           on_event=self._emit("vehicle"))
        fence = self._geofence(home_ne)  # one fence: the FMU's run-time containment (C_fence) and the gateway's filter
        fmu = SafetyMonitor(i, bus_f, SmiAuth({"smi-core": core, "smi-scm": scm_key}, i), self.fmu_params,
                            on_event=self._emit("fmu"), attest_key=keyfiles.signer(self.keys("fmu-sign", i)),
                            epoch_unix=self.clock.epoch_unix, fence=fence)
        scm_port = ScmPort(bus_c, SmiAuth({"smi-scm": scm_key}, i), i)
        # companion <-> gateway <-> autopilot, each hop signed with its own key: the autopilot takes only the gateway's.
        scm_end, gw_up = memory_pair()
        gw_down, ap_end = memory_pair()
        ap_ep = self._endpoint(ap_end, i + 1, 1, link_ap, "autopilot", i)
        autopilot = Autopilot(vehicle, i + 1, [ap_ep], profiles=["fmu"], epoch_unix=self.clock.epoch_unix)
        autopilot.telemetry.fmu_health = lambda: smi_node.fmu_health
        gateway = LockFilterGateway(i, gw_up, gw_down, fmu, params=self.fmu_params, fence=fence,
                                    key=link_scm, ap_key=link_ap, clock=self.clock.unix, on_event=self._emit("gateway"))
        scm_fmu_ep = self._endpoint(scm_end, i + 1, self.config.mesh_compid, link_scm, "scm", i)
        air: Any = self.mesh.attach(i)
        if sc.mesh.aead:  # members only can read the air (paper H-07); off by default
            air = AeadLink(air, self.keys("swarm", None), i)
        mesh_ep = self._endpoint(air, SwarmConfig.mesh_sysid(i), self.config.mesh_compid,
                                 self.keys("swarm", None), "mesh", i, dialect=self.dialect)
        scm = SwarmCoordinator(i, self.config, mesh=mesh_ep, fmu=scm_fmu_ep, smi=scm_port,
                               on_event=self._emit("scm"), rng=np.random.default_rng(sc.seed * 1000 + 500 + i),
                               identity=keyfiles.signer(self.keys("id-sign", i)), peer_ids=self._public("id-pub"),
                               fmu_keys=self._public("fmu-pub"), epoch_unix=self.clock.epoch_unix)
        return Agent(i, ident, vehicle, autopilot, smi_node, fmu, gateway, scm_port, scm, home_ne,
                     endpoints={"autopilot": ap_ep, "gw_scm": gateway.scm, "gw_ap": gateway.ap, "scm": scm_fmu_ep,
                                "mesh": mesh_ep})

    def _public(self, kind: str) -> dict[int, Any]:
        """Every agent's public key of `kind` (what each companion is given to check its peers): read once
        and shared by every companion (they are public)."""
        if kind not in self._public_keys:
            self._public_keys[kind] = {j: keyfiles.verifier(self.keys(kind, j)) for j in range(self.sc.agents.count)}
        return self._public_keys[kind]

    def _geofence(self, home_ne: tuple[float, float]) -> Geofence:
        """The scenario's geofence in this agent's local frame (the gateway checks vehicle-local setpoints)."""
        g = self.sc.geofence
        poly = tuple((n - home_ne[0], e - home_ne[1]) for n, e in self.sc.geofence_polygon())
        return Geofence(poly, g.alt_min_m, g.alt_max_m)

    # ------------------------------------------------------------------------ running
    def run_period(self, pin: PeriodIn) -> PeriodOut:
        """Take what the boundary delivered, run ticks k0..k1-1, hand back what the world needs."""
        if pin.flush:
            self.flush()
        if pin.epochs:
            self.peer_epochs = pin.epochs
        if self.sensors:
            self.truth = pin.truth
        self.mesh.take(pin.deliveries, pin.taps)
        for k in range(pin.k0, pin.k1):
            self._tick(k)
        out = PeriodOut(self.events.items, self.mesh.items, self._snaps)
        self.events.items, self.mesh.items, self._snaps = [], [], []
        return out

    def _tick(self, k: int) -> None:
        now = self.clock.advance(self.dt)
        every = self.every
        self.k, self.phase, self.owner = k, FAULTS, None
        self._apply_faults(now)
        self.phase = AGENTS
        run_fmu = k % every["fmu"] == 0
        run_scm = k % every["scm"] == 0
        run_link = k % every["link"] == 0
        for a in self.agents:
            self.owner = a.index
            a.vehicle.step()
            a.smi_node.set_link_heartbeat_age(self.mesh.radio_age(a.index, now))  # the COM module's own view
            a.smi_node.step(now)
            if run_fmu:
                a.fmu.step(now)
            if run_link:
                a.gateway.poll(now)
                a.autopilot.poll(now)
            if run_scm and a.scm_running:
                if self.sensors:
                    self._sense(a, now)
                a.scm.step(now)
        if run_scm or k % every["watch"] == 0 or k % every["digest"] == 0:
            self._snaps.append((k, [self._snap(a) for a in self.agents]))
        self.phase = ATTACKS
        self.attacks.step(now)

    def _sense(self, a: Agent, now: float) -> None:
        """Agent a's proximity sensor scans (its own state live, the others' from the boundary's truth)
        and its companion gets the newest picture that has come through the sensor's latency."""
        sensor = self.sensors[a.index]
        n, e, d = a.pos_swarm()
        sensor.scan(now, (n, e, -d), a.vehicle.fdm.psi, [t for t in self.truth if t[0] != a.index])
        a.scm.sense(sensor.delivered_t, sensor.contacts(now))

    def _snap(self, a: Agent) -> Snap:
        st, scm = a.vehicle.state, a.scm
        searched = scm.searched_by_me
        sent = self._cells_sent[a.index]
        new: tuple[int, ...] = ()
        if len(searched) != sent:
            new = tuple(list(searched)[sent:])
            self._cells_sent[a.index] = len(searched)
        return Snap(a.index, a.pos_swarm(), st.euler[0], st.euler[1], st.crashed, st.crash_reason, st.landed,
                    st.mode.name, st.battery.soc, a.fmu.vector.as_list(), scm.role.name if a.scm_running else "LOST",
                    a.scm_running, scm.epoch, scm.cleared_epoch, scm.digest, new, scm.bundle, st.vel_ned)

    def _apply_faults(self, now: float) -> None:
        """The scenario's due faults, through the executor every mode shares (swarm_sitl/executor.py)."""
        self.executor.step(now)

    # ---------------------------------------------------------------------- results
    def reports(self) -> list[dict[str, Any]]:
        """Per agent, what summary.json takes from the components at the end."""
        return [{"index": a.index, "security": agent_security(a), "targets_found": dict(a.scm.targets_found),
                 "clearings": a.scm.market.stats.clearings, "scm_running": a.scm_running,
                 "crashed": a.vehicle.state.crashed, "searched": list(a.scm.searched_by_me),
                 "bundle": a.scm.bundle, "odcas": odcas_report(a, self.sensors.get(a.index))} for a in self.agents]

    def flush(self) -> None:
        """Push the group's streaming files (tlogs, SMI captures) to the OS."""
        for f in self.tlogs:
            f.flush()
        for a in self.agents:
            writer = getattr(getattr(a.smi_node.ep, "bus", None), "_writer", None)  # the SMI capture, if any
            f = getattr(writer, "file", None)
            if f is not None and not f.closed:
                f.flush()

    def close(self) -> OSError | None:
        """Close every bus and tlog, going on past a failure; return the first OSError."""
        attempt = Closer()
        for a in self.agents:
            for part in (a.smi_node, a.fmu, a.scm_port):
                attempt(part.close)
                raw = getattr(getattr(getattr(part, "ep", None), "bus", None), "bus", None)  # the python-can bus
                if raw is not None:
                    attempt(raw.shutdown)
        for f in self.tlogs:
            attempt(f.close)
        return attempt.first


def odcas_report(a: Agent, sensor: ProximitySensor | None) -> dict[str, Any]:
    """The reactive layer's figures: its proximity sensor's scans and detections, the layer's activations,
    τ_OD per activation, avoiding setpoints, refused contacts."""
    return {"scans": sensor.scans if sensor else 0, "detections": sensor.detections if sensor else 0,
            **a.scm.odcas.figures()}


def agent_security(a: Agent) -> dict[str, int]:
    """One agent's refusals, every layer, from the same per-component parts as real time's
    (swarm_sitl.executor; summed over the agents for summary.json `security`, DESIGN §5)."""
    ep = a.endpoints
    return security_block([
        vehicle_security([ep["autopilot"].counters], a.smi_node.ep.rejected_total),
        fmu_security(a.fmu.summary_security(), a.gateway.security()),  # the gateway's links gw_scm, gw_ap
        companion_security(a.scm.security(), [ep["scm"].counters, ep["mesh"].counters], a.scm_port.ep.rejected_total,
                           getattr(ep["mesh"].link, "rejected_aead", 0))])


class Closer:
    """Calls close functions, going on past a failure (closing must go on); `first` is the first OSError
    one raised or returned."""

    def __init__(self) -> None:
        self.first: OSError | None = None

    def __call__(self, fn: Callable[[], object]) -> None:
        try:
            result = fn()
        except OSError as e:
            result = e
        except Exception:  # noqa: BLE001 - closing must go on
            return
        if isinstance(result, OSError) and self.first is None:
            self.first = result


# ------------------------------------------------------------------------ where a group runs
class _Local:
    """A group in this process (workers=1): the same calls, no pipe."""

    def __init__(self, group: AgentGroup) -> None:
        self.group = group
        self._pin: PeriodIn | None = None

    def send(self, pin: PeriodIn) -> None:
        self._pin = pin

    def recv(self) -> PeriodOut:
        assert self._pin is not None
        pin, self._pin = self._pin, None
        return self.group.run_period(pin)

    def call(self, name: str) -> Any:
        return getattr(self.group, name)()

    def close(self) -> OSError | None:
        return self.group.close()


class _Remote:
    """A group in a worker process, spoken to over a pipe (fork: the scenario, folder and key loader are
    inherited, not pickled)."""

    def __init__(self, ctx: Any, scenario: Scenario, folder: RunFolder, keys: Keys, members: Sequence[int],
                 capture: bool) -> None:
        self.members = list(members)
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, scenario, folder, keys, self.members, capture),
                                daemon=True, name=f"lockstep-agents-{self.members[0]}-{self.members[-1]}")
        self.proc.start()
        child.close()
        self._open = True

    def ready(self) -> None:
        self._answer()

    def _answer(self) -> Any:
        try:
            status, value = self.conn.recv()
        except EOFError:
            raise RuntimeError(f"lockstep worker of agents {self.members} died (exit code {self.proc.exitcode})") \
                from None
        if status == "error":
            raise value
        return value

    def send(self, pin: PeriodIn) -> None:
        self.conn.send(("period", pin))

    def recv(self) -> PeriodOut:
        return cast(PeriodOut, self._answer())

    def call(self, name: str) -> Any:
        self.conn.send((name, None))
        return self._answer()

    def close(self) -> OSError | None:
        if not self._open:
            return None
        self._open = False
        result: OSError | None = None
        try:
            self.conn.send(("close", None))
            result = self._answer()
        except Exception as e:  # noqa: BLE001 - the worker is gone or broken: stop it below
            result = e if isinstance(e, OSError) else None
        self.proc.join(timeout=10.0)
        if self.proc.is_alive():
            self.proc.terminate()  # this process's own child, by its pid
            self.proc.join(timeout=5.0)
        self.conn.close()
        return result


def _worker_main(conn: Any, scenario: Scenario, folder: RunFolder, keys: Keys, members: list[int],
                 capture: bool) -> None:
    """A worker: build the group, then answer the world's calls until "close" or the pipe closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the world decides when to stop (a signal stops at a boundary)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    group: AgentGroup | None = None
    try:
        group = AgentGroup(scenario, folder, keys, members, capture=capture)
        conn.send(("ok", None))
    except BaseException as e:  # noqa: BLE001 - reported to the world, which raises it
        conn.send(("error", _picklable(e)))
        return
    while True:
        try:
            cmd, arg = conn.recv()
        except (EOFError, OSError):
            group.close()
            return
        try:
            if cmd == "period":
                conn.send(("ok", group.run_period(arg)))
            elif cmd == "close":
                conn.send(("ok", group.close()))
                return
            elif cmd in ("reports", "flush"):
                conn.send(("ok", getattr(group, cmd)()))
            else:
                raise ValueError(f"unknown lockstep worker call {cmd!r}")
        except BaseException as e:  # noqa: BLE001 - reported to the world, which raises it
            conn.send(("error", _picklable(e)))


def _picklable(e: BaseException) -> BaseException:
    try:
        pickle.loads(pickle.dumps(e))
        return e
    except Exception:  # noqa: BLE001 - any exception that does not travel becomes a RuntimeError saying what it was
        return RuntimeError(f"in a lockstep worker: {type(e).__name__}: {e}\n{traceback.format_exc()}")


# --------------------------------------------------------------------------------- the world
@dataclass
class ScmView:
    """An agent's companion as the world's coverage audit sees it (companion.scm.coverage_audit)."""

    mission: Mission
    agent_id: int
    searched_by_me: dict[int, None] = field(default_factory=dict)
    bundle: tuple[int, ...] = ()


class World:
    """Builds the swarm of a scenario and runs it in lockstep; see the module docstring.

    `workers=1`: every agent in this process (`world.agents` are the components); more: the agents are
    split over that many worker processes (`world.agents` are then the groups' last snaps, `world.scm`
    views). Same seed, same events and summary either way."""

    attacks: Any  # only an AgentGroup has attacks; the executor's LockstepPort is handed a group's view typed World

    def __init__(self, scenario: Scenario, folder: RunFolder, keys: Keys, capture: bool = True,
                 workers: int = 1) -> None:
        """`capture=False` skips the SMI captures (~40 kB per agent per simulated second): campaigns."""
        self.sc = scenario
        self.capture = capture
        self.folder = folder
        self.keys = keys
        self.clock = SimClock()
        self.dt = 1.0 / PHYSICS_HZ
        count = scenario.agents.count
        self.config = SwarmConfig.from_scenario(scenario)
        self.fmu_params = FmuParams().with_updates(**scenario.params.fmu)
        self.every = tick_rates(self.fmu_params, self.config)
        self.workers = max(1, min(int(workers), count))
        parts = [list(map(int, p)) for p in np.array_split(np.arange(count), self.workers)]
        self._groups: list[Any] = []
        local: AgentGroup | None = None
        if self.workers == 1:
            local = AgentGroup(scenario, folder, keys, parts[0], capture=capture)
            self._groups = [_Local(local)]
        else:  # fork before this process opens any file of the run
            ctx = multiprocessing.get_context("fork")
            try:
                self._groups = [_Remote(ctx, scenario, folder, keys, p, capture) for p in parts]
                for g in self._groups:
                    g.ready()
            except BaseException:
                for g in self._groups:
                    g.close()
                raise
        self._members = parts
        self.events = EventLog(folder.events)
        self.recorder = Recorder(folder, min_interval_s=1.0 / SAMPLE_HZ)
        folder.save_scenario(scenario)
        self.mesh = PeriodMesh(
            np.random.default_rng(scenario.seed + 7919), count,
            link_model=radio_link_model(base_delay_s=scenario.mesh.delay_s, range_m=scenario.mesh.range_m),
            extra_loss=scenario.mesh.loss,
        )
        self.mission = build_mission(self.config.mission)
        self.scm = [ScmView(self.mission, i) for i in range(count)]
        self.snaps: list[Snap | None] = [None] * count
        self.homes = [scenario.homes()[i] for i in range(count)]
        self.idents = [agent_id(i) for i in range(count)]
        self.recorder.geometry_from_scenario(
            scenario, sector_cells=[[self.mission.grid.centres[c] for c in cells] for cells in self.mission.sector_cells],
            cell_m=self.mission.grid.size)
        self.watch = SafetyWatch(scenario, self.homes)
        self.agents: list[Any] = local.agents if local is not None else [
            SimpleNamespace(index=i, ident=self.idents[i], home_ne=self.homes[i]) for i in range(count)]
        self.tlogs: list[Any] = local.tlogs if local is not None else []
        self.ticks = 0
        self._last_digest: list[tuple[int, int] | None] = [None] * count
        self._deliveries: list[tuple[int, float, bytes]] = []
        self._taps: list[tuple[int, bytes]] = []
        self._flush_due = False
        self._reports: list[dict[str, Any]] | None = None
        self._attacked = [bool(attacks_of(scenario, p)) for p in parts]
        self._seq = 0
        self._truth: list[Truth] = []  # airborne agents at the last mesh tick, for the proximity sensors

    # ------------------------------------------------------------------------ running
    def run(self, duration_s: float | None = None, progress: Callable[[float], None] | None = None,
            until: Callable[[float, Sequence[Snap | None]], bool] | None = None) -> float:
        """Run `duration_s` more simulated seconds (default: the scenario's); return wall seconds taken.
        `progress(now)` is called after the first tick of every simulated second (it may raise to stop);
        `until(now, snaps)` there too, on the agents' last snaps: True ends the run (complete) at that second."""
        end = self.ticks + int(round((self.sc.duration_s if duration_s is None else duration_s) * PHYSICS_HZ))
        wall0 = time.perf_counter()
        if self.ticks < end:
            self._send(self.ticks, self._period_end(self.ticks, end))
        while self.ticks < end:
            k0 = self.ticks
            k1 = self._period_end(k0, end)
            outs = [g.recv() for g in self._groups]
            times = [self.clock.advance(self.dt) for _ in range(k0, k1)]
            self.ticks = k1
            self._air(outs, k0, times)
            second = (progress is not None or until is not None) and (k1 - 1) % PHYSICS_HZ == 0
            sent = False
            if k1 < end and not second:  # the workers go on while this process writes what they did
                self._send(k1, self._period_end(k1, end))
                sent = True
            self._observe(outs, k0, times)
            if second and progress is not None:
                progress(self.clock.now)
            if second and until is not None and until(self.clock.now, self.snaps):
                break  # nothing of the next period was sent: the groups stop at this boundary
            if k1 < end and not sent:
                self._send(k1, self._period_end(k1, end))
        return time.perf_counter() - wall0

    def _period_end(self, k0: int, end: int) -> int:
        """The next boundary after tick k0: the end of the mesh period, or just after the tick that
        starts a simulated second (progress, flush and stop are taken there), or the end."""
        p = self.every["scm"]
        k1 = (k0 // p + 1) * p
        s = (k0 // PHYSICS_HZ) * PHYSICS_HZ
        if s < k0:
            s += PHYSICS_HZ
        return min(k1, s + 1, end)

    def _send(self, k0: int, k1: int) -> None:
        epochs = [s.epoch if s is not None else 0 for s in self.snaps]
        flush, self._flush_due = self._flush_due, False
        truth = self._truth if self.sc.odcas.reactive else []
        for g, members, attacked in zip(self._groups, self._members, self._attacked, strict=True):
            lo, hi = members[0], members[-1]
            mine = self._deliveries if len(self._groups) == 1 else [d for d in self._deliveries if lo <= d[0] <= hi]
            g.send(PeriodIn(k0, k1, mine, self._taps if attacked else [], epochs if attacked else [], flush, truth))
        self._deliveries, self._taps = [], []

    def _air(self, outs: list[PeriodOut], k0: int, times: list[float]) -> None:
        """Put the period's frames on the air in (tick, phase, agent, order); take what is due next tick."""
        items: list[tuple[Any, ...]] = [it for o in outs for it in o.air]
        scm_every = self.every["scm"]
        truth: dict[int, Truth | None] = {}  # each agent's state at its last mesh tick of the period
        for o in outs:
            for k, snaps in o.snaps:
                if k % scm_every == 0:
                    for s in snaps:
                        items.append(((k, POSITIONS, s.agent, 0), "pos", s.pos))
                        airborne = not s.landed and not s.crashed
                        truth[s.agent] = (s.agent, (s.pos[0], s.pos[1], -s.pos[2]),
                                          (s.vel[0], s.vel[1], -s.vel[2])) if airborne else None
        if truth:
            self._truth = [t for i in sorted(truth) if (t := truth[i]) is not None]
        items.sort(key=lambda it: it[0])
        mesh, taps = self.mesh, self._taps
        for it in items:
            what = it[1]
            if what == "send":
                mesh.broadcast(it[2], it[3], it[4])
                taps.append((it[3], it[4]))
            elif what == "inject":
                mesh.inject(it[2], it[3], it[4], it[5])
            elif what == "pos":
                mesh.set_position(it[0][2], it[2])
            else:
                mesh.set_node_loss(it[2], it[3])
        self._deliveries = mesh.deliver(times[-1] + self.dt)

    def _observe(self, outs: list[PeriodOut], k0: int, times: list[float]) -> None:
        """The world's observers on the period's snaps, then every event of the period in merge order."""
        events = [ev for o in outs for ev in o.events]
        by_tick: dict[int, list[Snap]] = {}
        for o in outs:
            for k, snaps in o.snaps:
                by_tick.setdefault(k, []).extend(snaps)
        for k in sorted(by_tick):
            snaps = sorted(by_tick[k], key=lambda s: s.agent)
            now = times[k - k0]
            for s in snaps:
                self.snaps[s.agent] = s
                view = self.scm[s.agent]
                for c in s.new_cells:
                    view.searched_by_me[c] = None
                view.bundle = s.bundle
            if k % self.every["watch"] == 0:
                self._watch(now, k, snaps, events)
            if k % self.every["digest"] == 0:
                self._track_assignments(now, k, snaps, events)
        events.sort(key=lambda ev: ev[0])
        emit = self.events.emit
        for _key, t, agent, event, fields in events:
            emit(t, agent, event, **fields)

    def _event(self, events: list[Any], key: tuple[int, int, int], t: float, agent: int, event: str,
               **fields: Any) -> None:
        self._seq += 1
        events.append(((*key, self._seq), t, agent, event, fields))

    def _watch(self, now: float, k: int, snaps: list[Snap], events: list[Any]) -> None:
        for s in snaps:
            st = cast(Any, SimpleNamespace(euler=(s.roll, s.pitch, 0.0), crashed=s.crashed,
                                           crash_reason=s.crash_reason, landed=s.landed))
            for ev in self.watch.observe(now, s.agent, s.pos, st):
                self._event(events, (k, WATCH, s.agent), now, s.agent, ev.pop("event"), source="world", **ev)
            self.recorder.sample(now, self.idents[s.agent], *s.pos[:2], -s.pos[2], s.mode, s.health, s.role, s.soc)
        if len(snaps) == len(self.snaps):
            self.watch.separation(now, [(s.agent, s.pos, s.landed) for s in snaps])
        audit = coverage_audit(cast(Any, self.scm))
        total = max(1, audit["cells_total"])
        fraction = audit["cells_searched"] / total
        self.recorder.coverage(now, fraction)

    def _track_assignments(self, now: float, k: int, snaps: list[Snap], events: list[Any]) -> None:
        for s in snaps:
            if not s.scm_running:
                continue
            view = (s.cleared_epoch, s.digest)
            if view != self._last_digest[s.agent]:
                self._last_digest[s.agent] = view
                self._event(events, (k, ASSIGN, s.agent), now, s.agent, "assignment", source="scm",
                            epoch=view[0], digest=f"{view[1]:x}")

    # ---------------------------------------------------------------------- results
    def reports(self) -> list[dict[str, Any]]:
        """Every agent's end-of-run figures (AgentGroup.reports), in agent order; fetched once."""
        if self._reports is None:
            got = [r for g in self._groups for r in g.call("reports")]
            self._reports = sorted(got, key=lambda r: r["index"])
            for r in self._reports:
                view = self.scm[r["index"]]
                view.searched_by_me = dict.fromkeys(r["searched"])
                view.bundle = tuple(r["bundle"])
        return self._reports

    def live_agents(self) -> list[int]:
        return [r["index"] for r in self.reports() if r["scm_running"] and not r["crashed"]]

    def flush(self) -> None:
        """Push every streaming file of the run to the OS (the workers' at their next boundary)."""
        self.recorder.flush()
        if self.workers == 1:
            self._groups[0].call("flush")
        else:
            self._flush_due = True

    def close(self) -> None:
        """Close every part (the agents' buses and tlogs in whichever process they run, the event log, the
        recorder), going on past a failure (a full disk); raise the first OSError at the end."""
        with contextlib.suppress(Exception):  # a broken worker: the searched cells are what the snaps said
            self.reports()
        searched = {c for v in self.scm for c in v.searched_by_me}
        attempt = Closer()
        attempt(lambda: self.recorder.searched_cells([self.mission.grid.centres[c] for c in sorted(searched)]))
        for g in self._groups:
            attempt(g.close)
        attempt(self.events.close)
        attempt(self.recorder.close)
        if attempt.first is not None:
            raise attempt.first


def attacks_of(sc: Scenario, members: Sequence[int]) -> list[FaultSpec]:
    return [f for f in sc.faults if f.agent in members and is_attack(f)]
