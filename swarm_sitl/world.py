"""The lockstep world: every agent's components in one process on one simulated clock.

Per agent, the same component classes the real-time processes run (DESIGN §3):

    SwarmCoordinator --(MemoryLink, signed)--> LockFilterGateway --(MemoryLink, signed)--> Autopilot -> Vehicle
          |  ScmPort                               SafetyMonitor                         SmiNode   |
          +---------------------------- SMI: local:// CAN FD bus, SecOC ---------------------------+
    companions <--- LockstepMesh (radio model: range, loss, delay; signed with the swarm key) --->

One tick is one physics step (1/250 s). Order within a tick, per agent: vehicle, SMI node, FMU
(at FMU_RATE_HZ), gateway and autopilot, companion (at its rate). The order is fixed and every random
draw comes from generators seeded from the scenario seed, so a seed gives the same run every time.

The world measures what needs the ground truth (tilt, crashes, geofence, separation) and writes
every event to the run folder; `swarm_sitl.summarize` turns events into summary.json.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from companion.aead import AeadLink
from companion.config import SwarmConfig
from companion.dialect import load_dialect
from companion.mesh import LockstepMesh, radio_link_model
from companion.scm import SwarmCoordinator, coverage_audit
from fmu_gateway.bus import open_smi_bus
from fmu_gateway.gateway import LockFilterGateway
from fmu_gateway.geofence import Geofence
from fmu_gateway.monitor import SafetyMonitor
from fmu_gateway.params import FmuParams
from fmu_gateway.scm_port import ScmPort
from fmu_gateway.secoc import SmiAuth
from sim_bridge.api import FaultKind, GeoPoint
from sim_bridge.autopilot import Autopilot
from sim_bridge.smi_node import SmiNode
from sim_bridge.vehicle import Vehicle
from sitl_core import keys as keyfiles
from sitl_core.clock import SimClock
from sitl_core.links import memory_pair
from sitl_core.mav import MavEndpoint
from swarm_sitl import attacks
from swarm_sitl.metrics import SafetyWatch
from swarm_sitl.runfolder import EventLog, Recorder, RunFolder
from swarm_sitl.runner import vehicle_params
from swarm_sitl.scenario import FaultSpec, Scenario, agent_id

PHYSICS_HZ = 250
SAMPLE_HZ = 2.0  # trajectory samples for the report
WATCH_HZ = 50.0  # tilt / geofence / separation checks
STATE_DIGEST_HZ = 50.0  # how often assignment digests are compared
LINK_HZ = 50.0  # MAVLink hops (gateway, autopilot rx/tx): PX4's own offboard/telemetry handling is <= 50 Hz

EventSink = Callable[[dict[str, Any]], None]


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
    last_digest: tuple[int, int] | None = None

    def pos_swarm(self) -> tuple[float, float, float]:
        n, e, d = self.vehicle.state.pos_ned
        return (n + self.home_ne[0], e + self.home_ne[1], d)


class World:
    """Builds the swarm of a scenario and runs it in lockstep; see the module docstring."""

    def __init__(self, scenario: Scenario, folder: RunFolder, keys: Callable[[str, int | None], bytes],
                 capture: bool = True) -> None:
        """`capture=False` skips the SMI captures (~40 kB per agent per simulated second): campaigns."""
        self.sc = scenario
        self.capture = capture
        self.folder = folder
        self.clock = SimClock()
        self.dt = 1.0 / PHYSICS_HZ
        self.rng = np.random.default_rng(scenario.seed)
        self.events = EventLog(folder.events)
        self.recorder = Recorder(folder, min_interval_s=1.0 / SAMPLE_HZ)
        folder.save_scenario(scenario)
        self.dialect = load_dialect()
        self.mesh = LockstepMesh(
            np.random.default_rng(scenario.seed + 7919), lambda: self.clock.now,
            link_model=radio_link_model(base_delay_s=scenario.mesh.delay_s, range_m=scenario.mesh.range_m),
            extra_loss=scenario.mesh.loss,
        )
        self.config = SwarmConfig.from_scenario(scenario)
        self.fmu_params = FmuParams().with_updates(**scenario.params.fmu)
        self.keys = keys
        self._public_keys: dict[str, dict[int, Any]] = {}
        self.tlogs: list[Any] = []
        self.agents = [self._build_agent(i) for i in range(scenario.agents.count)]
        mission = self.agents[0].scm.mission
        self.recorder.geometry_from_scenario(
            scenario, sector_cells=[[mission.grid.centres[c] for c in cells] for cells in mission.sector_cells],
            cell_m=mission.grid.size)
        self.watch = SafetyWatch(scenario, [a.home_ne for a in self.agents])
        self.faults = sorted(scenario.faults, key=lambda f: f.t_s)
        self._next_fault = 0
        self.attacks = attacks.Attacker(self, np.random.default_rng(scenario.seed + 104729))
        self.ticks = 0
        self.coverage_complete_s: float | None = None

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
        smi_node = SmiNode(vehicle, bus_v, SmiAuth({"smi-core": core}, i), i, self.fmu_params,
                           on_event=self._emit("vehicle"))
        fmu = SafetyMonitor(i, bus_f, SmiAuth({"smi-core": core, "smi-scm": scm_key}, i), self.fmu_params,
                            on_event=self._emit("fmu"), attest_key=keyfiles.signer(self.keys("fmu-sign", i)),
                            epoch_unix=self.clock.epoch_unix)
        scm_port = ScmPort(bus_c, SmiAuth({"smi-scm": scm_key}, i), i)
        # companion <-> gateway <-> autopilot, each hop signed with its own key: the autopilot takes only the gateway's.
        scm_end, gw_up = memory_pair()
        gw_down, ap_end = memory_pair()
        ap_ep = self._endpoint(ap_end, i + 1, 1, link_ap, "autopilot", i)
        autopilot = Autopilot(vehicle, i + 1, [ap_ep], profiles=["fmu"], epoch_unix=self.clock.epoch_unix)
        autopilot.telemetry.fmu_health = lambda: smi_node.fmu_health
        gateway = LockFilterGateway(i, gw_up, gw_down, fmu, params=self.fmu_params, fence=self._geofence(home_ne),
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
    def run(self, duration_s: float | None = None, progress: Callable[[float], None] | None = None) -> float:
        """Run to the scenario's end; return wall seconds taken."""
        end = self.sc.duration_s if duration_s is None else duration_s
        n_ticks = int(round(end * PHYSICS_HZ))
        every = {
            "fmu": max(1, round(PHYSICS_HZ / self.fmu_params.FMU_RATE_HZ)),
            "scm": max(1, round(PHYSICS_HZ / self.config.rate_hz)),
            "watch": max(1, round(PHYSICS_HZ / WATCH_HZ)),
            "digest": max(1, round(PHYSICS_HZ / STATE_DIGEST_HZ)),
            "link": max(1, round(PHYSICS_HZ / LINK_HZ)),
        }
        wall0 = time.perf_counter()
        for k in range(n_ticks):
            self._tick(k, every)
            if progress is not None and k % PHYSICS_HZ == 0:
                progress(self.clock.now)
        return time.perf_counter() - wall0

    def _tick(self, k: int, every: dict[str, int]) -> None:
        now = self.clock.advance(self.dt)
        self.ticks += 1
        self._apply_faults(now)
        run_fmu = k % every["fmu"] == 0
        run_scm = k % every["scm"] == 0
        run_link = k % every["link"] == 0
        for a in self.agents:
            a.vehicle.step()
            a.smi_node.set_link_heartbeat_age(self.mesh.radio_age(a.index, now))  # the COM module's own view
            a.smi_node.step(now)
            if run_fmu:
                a.fmu.step(now)
            if run_link:
                a.gateway.poll(now)
                a.autopilot.poll(now)
            if run_scm and a.scm_running:
                a.scm.step(now)
        if run_scm:
            for a in self.agents:
                self.mesh.set_position(a.index, a.pos_swarm())
        if k % every["watch"] == 0:
            self._watch(now)
        if k % every["digest"] == 0:
            self._track_assignments(now)
        self.attacks.step(now)

    def _apply_faults(self, now: float) -> None:
        while self._next_fault < len(self.faults) and self.faults[self._next_fault].t_s <= now:
            f = self.faults[self._next_fault]
            self._next_fault += 1
            self.events.emit(now, f.agent, "fault_onset", source="world", kind=f.kind, instance=f.instance,
                             magnitude=f.magnitude)
            self._inject(f)

    def _inject(self, f: FaultSpec) -> None:
        a = self.agents[f.agent]
        kind = f.vehicle_kind
        if kind is not None:
            a.vehicle.inject_fault(kind, f.instance, f.magnitude)
            if kind is FaultKind.RADIO_LOSS:
                self.mesh.set_node_loss(a.index, f.magnitude)
            return
        if f.kind == "agent_loss":
            a.silent = True
            a.scm_running = False
            self.mesh.set_node_loss(a.index, 1.0)
        elif f.kind in ("scm_crash", "scm_freeze"):
            a.scm_running = False  # in one process a crash and a freeze look the same: nothing more comes
        else:
            self.attacks.start(f)

    def _watch(self, now: float) -> None:
        for a in self.agents:
            st = a.vehicle.state
            for ev in self.watch.observe(now, a.index, a.pos_swarm(), st):
                self.events.emit(now, a.index, ev.pop("event"), source="world", **ev)
            h = a.fmu.vector.as_list()
            self.recorder.sample(now, a.ident, *a.pos_swarm()[:2], -st.pos_ned[2], st.mode.name, h,
                                 a.scm.role.name if a.scm_running else "LOST", st.battery.soc)
        self.watch.separation(now, [(a.index, a.pos_swarm(), a.vehicle.state.landed) for a in self.agents])
        audit = coverage_audit([a.scm for a in self.agents])
        total = max(1, audit["cells_total"])
        fraction = audit["cells_searched"] / total
        self.recorder.coverage(now, fraction)
        if fraction >= 1.0 and self.coverage_complete_s is None:
            self.coverage_complete_s = round(now, 3)

    def _track_assignments(self, now: float) -> None:
        for a in self.agents:
            if not a.scm_running:
                continue
            view = (a.scm.cleared_epoch, a.scm.digest)
            if view != a.last_digest:
                a.last_digest = view
                self.events.emit(now, a.index, "assignment", source="scm", epoch=view[0], digest=f"{view[1]:x}")

    # ---------------------------------------------------------------------- results
    def live_agents(self) -> list[int]:
        return [a.index for a in self.agents if a.scm_running and not a.vehicle.state.crashed]

    def close(self) -> None:
        mission = self.agents[0].scm.mission
        searched = {c for a in self.agents for c in a.scm.searched_by_me}
        self.recorder.searched_cells([mission.grid.centres[c] for c in sorted(searched)])
        for a in self.agents:
            for part in (a.smi_node, a.fmu, a.scm_port):
                part.close()
        for f in self.tlogs:
            f.close()
        self.events.close()
        self.recorder.close()
