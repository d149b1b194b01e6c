"""The one scenario executor (swarm_sitl/executor.py): which port method each fault kind calls and when,
in simulated time; the one security sum and the one summary assembly every mode uses."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import pytest

from swarm_sitl.executor import (
    SECURITY_KEYS,
    AgentEnd,
    ScenarioExecutor,
    assemble_summary,
    companion_security,
    fmu_security,
    security_block,
    vehicle_security,
)
from swarm_sitl.metrics import SafetyWatch
from swarm_sitl.runfolder import validate_summary
from swarm_sitl.scenario import FaultSpec, load_scenario
from swarm_sitl.summarize import SILENT_KINDS


class RecordingPort:
    def __init__(self) -> None:
        self.calls: list[tuple[Any, ...]] = []

    def emit(self, t: float, agent: int | None, event: str, **fields: Any) -> None:
        self.calls.append(("emit", t, agent, event, fields.get("kind")))

    def inject_vehicle_fault(self, f: FaultSpec) -> None:
        self.calls.append(("vehicle", f.agent, f.kind))

    def set_mesh_loss(self, f: FaultSpec) -> None:
        self.calls.append(("mesh_loss", f.agent, f.magnitude))

    def silence(self, f: FaultSpec) -> None:
        self.calls.append(("silence", f.agent, f.kind))

    def start_attack(self, f: FaultSpec) -> None:
        self.calls.append(("attack", f.agent, f.kind))


def _fault(kind: str, t: float, agent: int = 0, magnitude: float = 0.5) -> FaultSpec:
    base = load_scenario("conops-motor-fault").faults[0]
    return replace(base, kind=kind, t_s=t, agent=agent, magnitude=magnitude)


def test_each_fault_fires_once_at_its_simulated_time_in_time_order_through_its_port_method() -> None:
    port = RecordingPort()
    ex = ScenarioExecutor([_fault("forged_bid", 3.0, 1), _fault("motor_efficiency", 1.0),
                           _fault("radio_loss", 2.0, 2, 0.7), _fault("scm_freeze", 2.0, 3)], port)
    assert ex.step(0.9) == []
    assert [f.kind for f in ex.step(2.0)] == ["motor_efficiency", "radio_loss", "scm_freeze"]
    assert ex.step(2.5) == []
    ex.step(10.0)
    assert port.calls == [
        ("emit", 2.0, 0, "fault_onset", "motor_efficiency"), ("vehicle", 0, "motor_efficiency"),
        ("emit", 2.0, 2, "fault_onset", "radio_loss"), ("vehicle", 2, "radio_loss"), ("mesh_loss", 2, 0.7),
        ("emit", 2.0, 3, "fault_onset", "scm_freeze"), ("silence", 3, "scm_freeze"),
        ("emit", 10.0, 1, "fault_onset", "forged_bid"), ("attack", 1, "forged_bid"),
    ]
    assert not ex.pending and len(ex.fired) == 4


@pytest.mark.parametrize("kind", [*SILENT_KINDS, "lying_companion", "mesh_hijack", "gnss_off"])
def test_every_kind_has_exactly_one_port_method(kind: str) -> None:
    port = RecordingPort()
    ScenarioExecutor([_fault(kind, 0.0)], port).step(0.0)
    methods = [c[0] for c in port.calls if c[0] != "emit"]
    want = "silence" if kind in SILENT_KINDS else "vehicle" if kind == "gnss_off" else "attack"
    assert methods == [want]


def test_the_end_of_a_mesh_loss_window_restores_only_its_own_share_of_the_cut() -> None:
    # A radio_loss (p 0.5) and a mesh_loss window (p 0.8, 10-20 s) on the same agent: the port always gets
    # the two together, and the window's end leaves the radio_loss's cut in place (it used to set 0).
    port = RecordingPort()
    window = replace(_fault("mesh_loss", 10.0, 1, 0.8), duration_s=10.0)
    ex = ScenarioExecutor([_fault("radio_loss", 5.0, 1, 0.5), window], port)
    for t in (5.0, 10.0, 20.0):
        ex.step(t)
    cuts = [c for c in port.calls if c[0] == "mesh_loss"]
    assert cuts == [("mesh_loss", 1, 0.5), ("mesh_loss", 1, pytest.approx(0.9)), ("mesh_loss", 1, 0.5)]
    assert ("emit", 20.0, 1, "fault_end", "mesh_loss") in port.calls


def test_a_lost_agent_stays_silent_when_a_mesh_loss_window_on_it_ends() -> None:
    port = RecordingPort()
    ex = ScenarioExecutor([replace(_fault("mesh_loss", 1.0, 2, 0.3), duration_s=5.0), _fault("agent_loss", 2.0, 2)], port)
    for t in (1.0, 2.0, 6.0):
        ex.step(t)
    assert [c for c in port.calls if c[0] in ("mesh_loss", "silence")] == [
        ("mesh_loss", 2, 0.3), ("silence", 2, "agent_loss"), ("mesh_loss", 2, 1.0)]
    assert ex.mesh_cut(2) == 1.0 and ex.mesh_cut(0) == 0.0


def test_a_node_executor_plays_only_its_own_agents_faults() -> None:
    port = RecordingPort()
    ex = ScenarioExecutor([_fault("motor_off", 1.0, 0), _fault("motor_off", 1.0, 2)], port, agents=[2])
    ex.step(5.0)
    assert [c for c in port.calls if c[0] == "vehicle"] == [("vehicle", 2, "motor_off")]


def test_security_parts_sum_to_the_fixed_keys_then_the_gateways_own_sorted() -> None:
    link = {"rejected_bad_signature": 3, "rejected_replay": 1, "received": 99, "sent": 7}
    parts = [vehicle_security([link], smi_rejected=2),
             fmu_security({"rejected_smi_auth": 5}, {"rejected_unsigned": 4, "denied_speed": 1, "clamped": 2}),
             companion_security({"rejected_identity": 6, "rejected_replay": 100, "state": "x"}, [link, link],
                                smi_rejected=1, aead_rejected=0)]
    sec = security_block(parts)
    assert list(sec)[:len(SECURITY_KEYS)] == list(SECURITY_KEYS)
    assert list(sec)[len(SECURITY_KEYS):] == ["clamped", "denied_speed"]
    # links counted once each (the SCM's own copy of its mesh counters is not added again); no "received"/"sent"
    assert sec["rejected_bad_signature"] == 9 and sec["rejected_replay"] == 3
    assert sec["rejected_smi_auth"] == 8 and sec["rejected_identity"] == 6 and sec["rejected_unsigned"] == 4
    assert "received" not in sec and "sent" not in sec


def test_one_summary_from_events_and_agent_ends() -> None:
    sc = load_scenario("conops-motor-fault")
    watch = SafetyWatch(sc, sc.homes())
    from companion.config import SwarmConfig
    from companion.mission import build_mission

    mission = build_mission(SwarmConfig.from_scenario(sc).mission)
    events = [{"t": 1.0, "agent": 0, "event": "cell_searched", "source": "scm", "cell": 0},
              {"t": 1.5, "agent": 1, "event": "cell_searched", "source": "scm", "cell": 0},
              {"t": 2.0, "agent": 1, "event": "target_found", "source": "scm", "target": 3},
              {"t": 50.0, "agent": 3, "event": "fault_onset", "source": "world", "kind": "motor_efficiency",
               "instance": 5, "magnitude": 0.4}]
    ends = {i: AgentEnd(live=True, bundle=[], auctions=i, security={"rejected_replay": 1}) for i in range(4)}
    s = assemble_summary(sc, "realtime", events, watch, mission, ends, 60.0, 61.0, 0.98)
    validate_summary(s)
    assert s["coverage"]["cells_searched"] == 1 and s["tasks"]["duplicated"] == 1
    assert s["tasks"]["orphaned"] == mission.cells_total - 1 and s["tasks"]["auctions"] == 3
    assert s["targets"]["found"] == 1 and s["targets"]["first_found_s"] == 2.0
    assert s["security"]["rejected_replay"] == 4 and s["complete"] and s["reason"] is None
    assert [f["kind"] for f in s["faults"]] == ["motor_efficiency"]
    no_reports = {i: AgentEnd(live=True) for i in range(4)}  # --vehicles-only: no companion ever said
    assert assemble_summary(sc, "realtime", events, watch, mission, no_reports, 1, 1, 1, "x")["tasks"]["orphaned"] == 0
