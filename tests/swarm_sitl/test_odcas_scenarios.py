"""The three OD&CAS scenarios the study lacked (issue 13), on the real stack (lockstep world: JSBSim vehicles,
FMU, gateway, companions, mesh): a peer whose mesh reports lie about its position, a mass RTB with the
corridors off, and a mesh blackout during a reallocation. Each test shows that the encounter really happens
(the fault does what it says, the tracks meet) and that both layers keep the pair >= 3 m; and the two fault
kinds they add (lying_position, mesh_loss) are checked by name and dispatched to the right port method."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from swarm_sitl.classify import MIN_SEPARATION_M
from swarm_sitl.executor import ScenarioExecutor
from swarm_sitl.runner import run_lockstep
from swarm_sitl.scenario import FaultSpec, ScenarioError, load_scenario, parse_scenario
from swarm_sitl.separation_study import SCENARIOS, variant

FAULT = '[agents]\ncount = 2\n[[faults]]\nt_s = 1.0\nagent = "A"\nkind = "{kind}"\nmagnitude = {mag}\ninstance = {inst}\n'


def _fly(name: str, mode: str, seed: int, tmp: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    s = run_lockstep(variant(load_scenario(name), mode, seed), out=tmp / mode, keys_dir=tmp / "keys", report=False,
                     capture=False)  # fmt: skip
    assert s["complete"], s["reason"]
    events = [json.loads(line) for line in (Path(s["_folder"]) / "events.jsonl").read_text().splitlines()]
    return s, events


def test_the_new_kinds_are_checked_by_name() -> None:
    ok = parse_scenario(FAULT.format(kind="lying_position", mag=20.0, inst=9), "ok.toml")
    assert (ok.faults[0].kind, ok.faults[0].magnitude, ok.faults[0].instance) == ("lying_position", 20.0, 9)
    with pytest.raises(ScenarioError, match=r"faults\[0\]\.instance"):
        parse_scenario(FAULT.format(kind="lying_position", mag=20.0, inst=36), "bad.toml")
    with pytest.raises(ScenarioError, match=r"faults\[0\]\.magnitude"):
        parse_scenario(FAULT.format(kind="mesh_loss", mag=2.0, inst=0), "bad.toml")
    assert {"odcas-lying-peer", "odcas-mass-rtb", "odcas-mesh-blackout"} <= set(SCENARIOS)


class _Port:
    """Records what the executor asks a driver to do (the executor's decision, not a vehicle's behaviour)."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, str, float]] = []

    def emit(self, t: float, agent: int | None, event: str, **fields: Any) -> None:
        self.calls.append(("emit", event, t))

    def inject_vehicle_fault(self, f: FaultSpec) -> None:
        self.calls.append(("vehicle", f.kind, f.magnitude))

    def set_mesh_loss(self, f: FaultSpec) -> None:
        self.calls.append(("mesh", f.kind, f.magnitude))

    def silence(self, f: FaultSpec) -> None:
        self.calls.append(("silence", f.kind, f.magnitude))

    def start_attack(self, f: FaultSpec) -> None:
        self.calls.append(("attack", f.kind, f.magnitude))


def test_mesh_loss_cuts_only_the_mesh_and_is_restored_after_its_duration() -> None:
    port = _Port()
    ex = ScenarioExecutor([FaultSpec(2.0, 0, "mesh_loss", 0, 1.0, 3.0), FaultSpec(2.0, 1, "lying_position", 0, 20.0)],
                          port)  # fmt: skip
    for k in range(80):
        ex.step(k * 0.1)
    assert [c for c in port.calls if c[0] != "emit"] == [("mesh", "mesh_loss", 1.0), ("attack", "lying_position", 20.0),
                                                         ("mesh", "mesh_loss", 0.0)]  # fmt: skip
    ends = [c for c in port.calls if c[1] == "fault_end"]
    assert len(ends) == 1 and ends[0][2] == pytest.approx(5.0)  # no vehicle radio_loss: sigma_comm untouched


def test_a_peer_lying_about_its_position_blinds_the_strategic_layer_not_the_reactive(tmp_path: Path) -> None:
    """A (the lower id, whom B yields to) reports itself 20 m north of its track: with the strategic layer
    alone B never yields and the pair meets head-on; with both, the reactive layer (own sensor) acts."""
    alone, ev_alone = _fly("odcas-lying-peer", "strategic", 1, tmp_path)
    both, ev_both = _fly("odcas-lying-peer", "both", 1, tmp_path)
    assert not [e for e in ev_alone if e["event"] == "yield" and e["t"] > 16.0]  # the lie works on the mesh
    assert alone["safety"]["min_separation_m"] < 6.0  # inside the reactive layer's protected radius
    assert both["safety"]["min_separation_m"] >= MIN_SEPARATION_M
    assert both["odcas"]["activations"] > 0 or any(e["event"] == "odcas_slow" for e in ev_both)


def test_mass_rtb_with_one_corridor_every_companion_flies_home_at_once(tmp_path: Path) -> None:
    """Every companion returns at 96 % battery: all four RETURN within a second (in offboard, flying it
    themselves: no AUTO_RTL) at one return altitude, the layers act on the way home, and the four keep >= 3 m."""
    s, events = _fly("odcas-mass-rtb", "both", 1, tmp_path)
    returns = {e["agent"]: e["t"] for e in events if e["event"] == "fsm" and e["state"] == "RETURN"}
    assert set(returns) == {0, 1, 2, 3} and max(returns.values()) - min(returns.values()) < 1.0
    t0 = min(returns.values())
    assert t0 > 20.0  # mid-search, after the climb
    rtl = [e for e in events if e["event"] == "mode_change" and e.get("mode") == "AUTO_RTL"]
    assert not rtl  # the companion flies the return: the layers apply
    acted = [e for e in events if e["event"] in ("yield", "odcas_slow", "odcas") and e["t"] > t0]
    assert acted  # the returning agents do meet
    assert s["safety"]["min_separation_m"] >= MIN_SEPARATION_M


def test_mesh_blackout_during_a_reallocation_is_a_comm_loss_the_fmu_answers(tmp_path: Path) -> None:
    """A and B hear nobody from 14 s (mesh_loss, the vehicle's radio model untouched) while C is lost and its
    sector re-auctioned: each clears the market alone, and ~2 s in, each FMU imposes RTB on HB_TIMEOUT (the
    COM module's heartbeat age is the mesh's, world.py): the autopilot flies AUTO_RTL and the companion,
    with both of its layers, is out of the loop: the head-on is never flown. What this scenario shows is
    that a mesh blackout longer than the heartbeat timeout is a C_comm RTB, not a reactive-layer encounter."""
    s, events = _fly("odcas-mesh-blackout", "both", 1, tmp_path)
    lost = {(e["agent"], e["peer"]) for e in events if e["event"] == "agent_lost" and 14.0 < e["t"] < 34.0}
    assert {(0, 1), (1, 0)} <= lost  # the blackout is real: A and B drop each other
    alone = {e["agent"] for e in events if e["event"] == "award" and 14.0 < e["t"] < 34.0 and len(e["participants"]) == 1}
    assert {0, 1} <= alone  # the reallocation during it: each clears its own market
    rtb = {e["agent"]: e["t"] for e in events if e["event"] == "enforcement" and e.get("cause") == "HB_TIMEOUT"}
    assert {0, 1} <= set(rtb) and all(14.0 < rtb[i] < 17.0 for i in (0, 1))
    assert [e for e in events if e["event"] == "fault_end" and e["kind"] == "mesh_loss"]  # restored at 34 s
    assert s["safety"]["min_separation_m"] >= MIN_SEPARATION_M
