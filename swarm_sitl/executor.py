"""The scenario executor and the summary, written once for lockstep, real time and compose (issue 9).

A run's driver implements `ScenarioPort`: how to put a scenario element into ITS swarm. The executor
decides *what* happens *when*: at each fault's `t_s` (simulated) it logs `world/fault_onset` and hands
the fault to the one port method its kind calls for:

    vehicle fault kinds (swarm_proto FaultKind)     -> port.inject_vehicle_fault(f)
        radio_loss also                             -> port.set_mesh_loss(f)   (the mesh side, both ways)
    mesh_loss (the mesh only, the vehicle's radio up) -> port.set_mesh_loss(f), and at t_s + duration_s
                                                       port.set_mesh_loss(...) again without it (restored)
    agent_loss, scm_crash, scm_freeze               -> port.silence(f)
    every other kind (attacks, rogue companions)    -> port.start_attack(f)

One agent's mesh can be cut by several faults at once (a radio_loss, a mesh_loss window, an agent_loss):
the port is always handed the loss of all the cuts active on that agent together, 1 - Π(1 - p), so the end
of one (a mesh_loss window) restores only its own share and never heals another's (`mesh_cut`).

The ports: `LockstepPort` below (in-process, calls into swarm_sitl.world.World), `RealtimeRun`
(swarm_sitl/realtime.py: MAV_CMD_INJECT_FAILURE over the GCS link, signals to the processes, the
attacker's sockets) and `ComposeWorld` (swarm_sitl/compose_world.py: control files to the nodes).
A port says what it did (or could not do) in its own `world/fault_injection` events.

`assemble_summary` is the one summary.json: every driver gives it the merged events, the world's
ground truth (`metrics.SafetyWatch`) and, per agent, what only the end of the run knows (`AgentEnd`:
alive, final bundle, auctions, security refusals). Coverage, targets and faults come from the events
alone; `security` is `security_block` over the same per-component parts in every mode
(`vehicle_security`, `fmu_security`, `companion_security`).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Protocol

from swarm_proto.faults import SwarmFaultKind
from swarm_sitl.classify import MIN_SEPARATION_M
from swarm_sitl.runfolder import validate_summary
from swarm_sitl.scenario import FaultSpec, Scenario, agent_id
from swarm_sitl.summarize import SILENT_KINDS, fault_records, spurious_enforcements

if TYPE_CHECKING:
    from swarm_sitl.metrics import SafetyWatch

Event = dict[str, Any]
SECURITY_LINK_COUNTERS = ("rejected_unsigned", "rejected_bad_signature", "rejected_replay", "rejected_timestamp",
                          "rejected_malformed")
SECURITY_SCM_COUNTERS = ("rejected_identity", "rejected_attestation", "attested_overrides", "rejected_inconsistent",
                         "rejected_charge", "rejected_position")
SECURITY_KEYS = SECURITY_LINK_COUNTERS + ("rejected_smi_auth", "rejected_aead") + SECURITY_SCM_COUNTERS


class ScenarioPort(Protocol):
    """What a driver offers the executor. Every method acts at once; `emit` stamps the world's events."""

    def emit(self, t: float, agent: int | None, event: str, **fields: Any) -> None: ...

    def inject_vehicle_fault(self, f: FaultSpec) -> None: ...

    def set_mesh_loss(self, f: FaultSpec) -> None: ...

    def silence(self, f: FaultSpec) -> None: ...

    def start_attack(self, f: FaultSpec) -> None: ...


class ScenarioExecutor:
    """The scenario's faults in time order, fired through a port; `agents` limits it to those agents'
    faults (a node that plays only its own agent's)."""

    def __init__(self, faults: Iterable[FaultSpec], port: ScenarioPort, agents: Iterable[int] | None = None) -> None:
        only = None if agents is None else set(agents)
        self.pending = sorted((f for f in faults if only is None or f.agent in only), key=lambda f: f.t_s)
        self.port = port
        self.fired: list[FaultSpec] = []
        self.restores: list[tuple[float, FaultSpec]] = []  # (when, fault): mesh_loss ends
        self.cuts: dict[int, list[FaultSpec]] = {}  # agent -> the active faults that cut its mesh

    def mesh_cut(self, agent: int) -> float:
        """The loss of every active cut on `agent`'s mesh together: 1 - Π(1 - p) (an agent_loss is 1)."""
        ps = [1.0 if f.kind == SwarmFaultKind.AGENT_LOSS else min(1.0, max(0.0, f.magnitude)) for f in self.cuts.get(agent, ())]
        if len(ps) <= 1:  # one cut: its own value, exactly (1 - (1 - p) is not p in floating point)
            return ps[0] if ps else 0.0
        keep = 1.0
        for p in ps:
            keep *= 1.0 - p
        return 1.0 - keep

    def _cut(self, f: FaultSpec, on: bool) -> None:
        active = self.cuts.setdefault(f.agent, [])
        if on:
            active.append(f)
        else:
            active.remove(f)
        self.port.set_mesh_loss(replace(f, magnitude=self.mesh_cut(f.agent)))

    def step(self, now: float) -> list[FaultSpec]:
        """Fire every fault due at simulated `now`; returns them (in time order)."""
        while self.restores and self.restores[0][0] <= now:
            f = self.restores.pop(0)[1]
            self.port.emit(now, f.agent, "fault_end", kind=f.kind)
            self._cut(f, on=False)
        due: list[FaultSpec] = []
        while self.pending and self.pending[0].t_s <= now:
            f = self.pending.pop(0)
            due.append(f)
            self.port.emit(now, f.agent, "fault_onset", kind=f.kind, instance=f.instance, magnitude=f.magnitude)
            self.dispatch(f)
        self.fired += due
        return due

    def dispatch(self, f: FaultSpec) -> None:
        if f.is_vehicle_fault:
            self.port.inject_vehicle_fault(f)
            if f.kind == "radio_loss":
                self._cut(f, on=True)
        elif f.kind == SwarmFaultKind.MESH_LOSS:
            self._cut(f, on=True)
            if f.duration_s is not None:
                self.restores = sorted([*self.restores, (f.t_s + f.duration_s, f)], key=lambda r: r[0])
        elif f.kind in SILENT_KINDS:
            self.port.silence(f)  # an agent_loss silences the agent's mesh itself (the port's way)
            if f.kind == SwarmFaultKind.AGENT_LOSS:
                self.cuts.setdefault(f.agent, []).append(f)  # so a later restore keeps it silent
        else:
            self.port.start_attack(f)


class LockstepWorld(Protocol):
    """What the lockstep port drives (`swarm_sitl.world.World` is one)."""

    events: Any
    agents: Any
    mesh: Any
    attacks: Any


class LockstepPort:
    """The executor's port into the lockstep world (one process, one clock)."""

    def __init__(self, world: LockstepWorld) -> None:
        self.world = world

    def emit(self, t: float, agent: int | None, event: str, **fields: Any) -> None:
        self.world.events.emit(t, agent, event, source="world", **fields)

    def inject_vehicle_fault(self, f: FaultSpec) -> None:
        kind = f.vehicle_kind
        assert kind is not None
        self.world.agents[f.agent].vehicle.inject_fault(kind, f.instance, f.magnitude)

    def set_mesh_loss(self, f: FaultSpec) -> None:
        self.world.mesh.set_node_loss(f.agent, f.magnitude)

    def silence(self, f: FaultSpec) -> None:
        a = self.world.agents[f.agent]
        a.scm_running = False  # in one process a crash and a freeze look the same: nothing more comes
        if f.kind == SwarmFaultKind.AGENT_LOSS:
            a.silent = True
            self.world.mesh.set_node_loss(f.agent, 1.0)

    def start_attack(self, f: FaultSpec) -> None:
        self.world.attacks.start(f)


# ---------------------------------------------------------------------------- security
def _ints(d: Mapping[str, Any]) -> dict[str, int]:
    return {k: v for k, v in d.items() if isinstance(v, int) and not isinstance(v, bool)}


def _sum(*parts: Mapping[str, Any]) -> dict[str, int]:
    out: dict[str, int] = {}
    for p in parts:
        for k, v in _ints(p).items():
            out[k] = out.get(k, 0) + v
    return out


def link_refusals(counters: Any) -> dict[str, int]:
    """One MAVLink endpoint's refusals (sitl_core.mav.LinkCounters, or its as_dict())."""
    get = counters.get if isinstance(counters, Mapping) else lambda k, d: getattr(counters, k, d)
    return {k: int(get(k, 0)) for k in SECURITY_LINK_COUNTERS}


def vehicle_security(links: Iterable[Any], smi_rejected: int) -> dict[str, int]:
    """The vehicle's part: its autopilot links' refusals and what its SMI node refused."""
    return _sum(*(link_refusals(c) for c in links), {"rejected_smi_auth": smi_rejected})


def fmu_security(monitor: Mapping[str, Any], gateway: Mapping[str, Any]) -> dict[str, int]:
    """The FMU's part: the monitor's SMI refusals (`summary_security()`) and the gateway's `security()`
    (both its links' rejected_*, denied_*, clamped)."""
    return _sum(monitor, gateway)


def companion_security(scm: Mapping[str, Any], links: Iterable[Any], smi_rejected: int, aead_rejected: int) -> dict[str, int]:
    """The companion's part: its mesh and FMU links' refusals, the SCM's own checks (identity,
    attestation, consistency), its SMI port's refusals and the mesh AEAD's."""
    own = {k: scm.get(k, 0) for k in SECURITY_SCM_COUNTERS}
    return _sum(*(link_refusals(c) for c in links), own, {"rejected_smi_auth": smi_rejected,
                                                           "rejected_aead": aead_rejected})


def security_block(parts: Iterable[Mapping[str, Any]]) -> dict[str, int]:
    """summary.json `security`: every refusal of every layer, summed over the parts (DESIGN §5); the
    fixed keys first, then the gateway's own (denied_*, clamped) sorted."""
    total = _sum(*parts)
    out = {k: total.pop(k, 0) for k in SECURITY_KEYS}
    out.update(sorted(total.items()))
    return out


# ---------------------------------------------------------------------------- summary
@dataclass
class AgentEnd:
    """What a driver knows of one agent at the end of a run that no event holds."""

    live: bool  # its companion still runs and the vehicle did not crash
    bundle: list[int] | None = None  # its companion's final tasks (None: it never said)
    auctions: int = 0  # auctions its companion cleared
    security: dict[str, int] = field(default_factory=dict)  # its refusals: the sum of its parts (security_block)
    odcas: Mapping[str, Any] | None = None  # its reactive layer's figures (world.odcas_report; None: not reported)

    @classmethod
    def from_report(cls, r: Mapping[str, Any]) -> AgentEnd:
        """From a lockstep agent's end-of-run report (swarm_sitl.world: index, scm_running, crashed, bundle,
        clearings, security)."""
        return cls(live=bool(r["scm_running"]) and not r["crashed"], bundle=list(r["bundle"]),
                   auctions=int(r["clearings"]), security=dict(r["security"]), odcas=r.get("odcas"))


def coverage_from_events(events: Sequence[Event], cells_total: int) -> tuple[dict[Any, set[int]], float | None]:
    """Who searched each cell (scm/cell_searched), and when the last unsearched cell was searched."""
    searched: dict[Any, set[int]] = {}
    complete: float | None = None
    for e in events:
        if e["event"] == "cell_searched" and e.get("source") == "scm":
            searched.setdefault(e.get("cell"), set()).add(e["agent"])
            if complete is None and cells_total > 0 and len(searched) >= cells_total:
                complete = round(float(e["t"]), 3)
    return searched, complete


def odcas_block(sc: Scenario, watch: SafetyWatch, ends: Mapping[int, AgentEnd]) -> dict[str, Any]:
    """summary.json `odcas`: the avoidance layers and the paper's requirement τ_OD ≪ d_min / v_rel_max (§V-D)
    with both sides measured: τ_OD from the reactive layers' activations (scan to the first avoiding
    setpoint), v_rel_max the fastest closing of any pair within PairWatch.CLOSE_RANGE_M of each other, d_min
    the hazardous separation (classify.MIN_SEPARATION_M); and each pair's closest approach."""
    tau = sorted(float(t) for e in ends.values() if e.odcas for t in e.odcas.get("tau_od_s", ()))
    v_rel = max((w.closing_max_mps for w in watch.pairs.values()), default=0.0)
    budget = MIN_SEPARATION_M / v_rel if v_rel > 0.0 else None
    return {
        "reactive": sc.odcas.reactive, "strategic": sc.odcas.strategic,
        "reported": sum(1 for e in ends.values() if e.odcas is not None),
        "activations": sum(int(e.odcas.get("activations", 0)) for e in ends.values() if e.odcas),
        "setpoints": sum(int(e.odcas.get("setpoints", 0)) for e in ends.values() if e.odcas),
        "tau_od_p50_s": round(tau[len(tau) // 2], 4) if tau else None,
        "tau_od_max_s": round(tau[-1], 4) if tau else None,
        "d_min_m": MIN_SEPARATION_M, "v_rel_max_mps": round(v_rel, 3),
        "d_min_over_v_rel_s": round(budget, 4) if budget is not None else None,
        "pairs": [{"a": agent_id(i), "b": agent_id(j), "min_separation_m": round(w.min_m, 2),
                   "at_s": round(w.min_t, 3) if w.min_t is not None else None,
                   "closing_max_mps": round(w.closing_max_mps, 3)}
                  for (i, j), w in sorted(watch.pairs.items())],
    }


def assemble_summary(sc: Scenario, mode: str, events: Sequence[Event], watch: SafetyWatch, mission: Any,
                     ends: Mapping[int, AgentEnd], sim_s: float, wall_s: float, real_time_factor: float,
                     reason: str | None = None) -> dict[str, Any]:
    """summary.json, the same derivation in every mode; `reason` marks it incomplete."""
    agents = sorted(ends)
    total = mission.cells_total
    searched, complete_s = coverage_from_events(events, total)
    found: dict[Any, float] = {}
    for e in events:
        if e["event"] == "target_found" and e.get("source") == "scm":
            found[e.get("target")] = min(float(e["t"]), found.get(e.get("target"), float("inf")))
    reported = [x for x in ends.values() if x.bundle is not None]
    assigned = {c for x in reported if x.live for t in x.bundle or [] if t in mission.tasks
                for c in mission.tasks[t].cells}
    summary = {
        "scenario": sc.name, "mode": mode, "seed": sc.seed, "agents": len(agents),
        "sim_time_s": round(sim_s, 3), "wall_time_s": round(wall_s, 3), "real_time_factor": round(real_time_factor, 3),
        "faults": fault_records(events, agents, watch.tilt, sim_s),
        "coverage": {"cells_total": total, "cells_searched": len(searched),
                     "fraction": round(min(1.0, len(searched) / max(1, total)), 4), "complete_s": complete_s},
        "tasks": {"auctions": max((x.auctions for x in ends.values()), default=0),
                  "orphaned": sum(1 for c in range(total) if c not in searched and c not in assigned) if reported else 0,
                  "duplicated": sum(1 for v in searched.values() if len(v) > 1)},
        "targets": {"total": len(sc.target_positions()), "found": len(found),
                    "first_found_s": round(min(found.values()), 3) if found else None},
        "safety": {"crashes": len(watch.crashed), "geofence_breaches": watch.breaches,
                   "min_separation_m": round(watch.min_separation_m, 2)
                   if watch.min_separation_m != float("inf") else -1.0,
                   "spurious_enforcements": spurious_enforcements(events)},
        "security": security_block(x.security for x in ends.values()),
        "odcas": odcas_block(sc, watch, ends),
        "complete": reason is None, "reason": reason,
    }
    validate_summary(summary)
    return summary
