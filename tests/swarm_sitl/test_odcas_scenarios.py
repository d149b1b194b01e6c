"""The three OD&CAS scenarios the study lacked (issue 13), on the real stack (lockstep world: JSBSim vehicles,
FMU, gateway, companions, mesh): a peer whose mesh reports lie about its position, a mass RTB with the
corridors off, and a mesh blackout (shorter than tau_timeout) during a reallocation and a head-on. Each test shows that the encounter really happens
(the fault does what it says, the tracks meet) and that both layers keep the pair >= 3 m; and the two fault
kinds they add (lying_position, mesh_loss) are checked by name and dispatched to the right port method."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import pytest

from fmu_gateway.params import FmuParams
from swarm_sitl.classify import MIN_SEPARATION_M
from swarm_sitl.executor import ScenarioExecutor
from swarm_sitl.runner import run_lockstep
from swarm_sitl.scenario import FaultSpec, Scenario, ScenarioError, load_scenario, parse_scenario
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
    """Every companion returns at 97 % battery: all four RETURN within a second (in offboard, flying it
    themselves: no AUTO_RTL) at one return altitude, from the corner diagonal to their home; with neither layer
    the tracks cross below 3 m on the way home; with both the layers act on the way home and the four keep >= 3 m."""
    none, _ = _fly("odcas-mass-rtb", "none", 1, tmp_path)
    low = [p for p in none["odcas"]["pairs"] if p["min_separation_m"] < MIN_SEPARATION_M]
    assert len(low) >= 2 and all(p["at_s"] > 20.0 for p in low)  # an encounter, and on the way home
    s, events = _fly("odcas-mass-rtb", "both", 1, tmp_path)
    returns = {e["agent"]: e["t"] for e in events if e["event"] == "fsm" and e["state"] == "RETURN"}
    assert set(returns) == {0, 1, 2, 3} and max(returns.values()) - min(returns.values()) < 1.0
    t0 = min(returns.values())
    assert t0 > 15.0  # after the climb, on the way out
    rtl = [e for e in events if e["event"] == "mode_change" and e.get("mode") == "AUTO_RTL"]
    assert not rtl  # the companion flies the return: the layers apply
    acted = [e for e in events if e["event"] in ("yield", "odcas_slow", "odcas") and e["t"] > t0]
    assert acted  # the returning agents do meet
    assert s["safety"]["min_separation_m"] >= MIN_SEPARATION_M


def _blackout(sc: Scenario) -> tuple[float, float]:
    loss = [f for f in sc.faults if f.kind == "mesh_loss"]
    assert {f.agent for f in loss} == {0, 1} and len({(f.t_s, f.duration_s) for f in loss}) == 1
    assert loss[0].duration_s is not None
    return loss[0].t_s, loss[0].t_s + loss[0].duration_s


def test_mesh_blackout_shorter_than_tau_timeout_across_the_encounter_is_the_reactive_layers(tmp_path: Path) -> None:
    """A and B hear nobody for 1.6 s (mesh_loss, the vehicles' radios up), under the FMU's tau_timeout, and
    are re-tasked head-on inside it while C's sector is re-auctioned: each drops the other and awards C's
    sector alone; the strategic layer, which only plans on peer states younger than 1 s, starts no yield
    while it holds none; the reactive layer (own sensor) slows both to V_ENC; no FMU imposes RTB on A or B
    (the C_comm timeout is not reached). Strategic alone flies into the pair's protected radius; both keep >= 3 m."""
    sc = variant(load_scenario("odcas-mesh-blackout"), "both", 1)
    t0, t1 = _blackout(sc)
    tau = FmuParams().with_updates(**sc.params.fmu).TAU_TIMEOUT
    assert t1 - t0 <= tau - 0.3  # the heartbeat age stays under tau_timeout: the last frame before, the first after
    assert all(t0 < r.t_s < t1 for r in sc.retasks if r.t_s > 0.0)  # the head-on begins in the blackout
    both, ev = _fly("odcas-mesh-blackout", "both", 1, tmp_path)
    lost = {(e["agent"], e["peer"]) for e in ev if e["event"] == "agent_lost" and t0 < e["t"] <= t1}
    assert {(0, 1), (1, 0), (0, 2), (1, 2)} <= lost  # the blackout is real, and C is lost in it
    alone = {e["agent"] for e in ev if e["event"] == "award" and t0 < e["t"] <= t1 and len(e["participants"]) == 1}
    assert alone == {0, 1}  # the reallocation during it: each clears its own market
    rejoined = {e["agent"] for e in ev if e["event"] == "agent_rejoined" and t1 <= e["t"] < t1 + 0.5}
    assert rejoined == {0, 1}
    assert not [e for e in ev if e["event"] == "yield" and e["agent"] in (0, 1) and t0 + 1.0 < e["t"] < t1]
    slowed = {e["agent"] for e in ev if e["event"] in ("odcas_slow", "odcas") and t0 < e["t"] <= t1}
    assert {0, 1} <= slowed  # the reactive layer acts while the strategic one is blind
    comm = ("HB_TIMEOUT", "SNR", "STALE_LINK")  # C_comm's rows
    enforced = [e for e in ev if e["event"] == "enforcement" and e["agent"] in (0, 1)
                and (e.get("cause") in comm or e.get("fault") in comm)]  # fmt: skip
    assert not enforced and not [e for e in ev if e["event"] == "mode_change" and e["agent"] in (0, 1)
                                 and e.get("mode") == "AUTO_RTL"]  # fmt: skip
    assert [e["t"] for e in ev if e["event"] == "fault_end" and e["kind"] == "mesh_loss"] == pytest.approx([t1, t1], abs=0.01)
    assert both["safety"]["min_separation_m"] >= MIN_SEPARATION_M
    alone_s, _ = _fly("odcas-mesh-blackout", "strategic", 1, tmp_path)
    assert alone_s["safety"]["min_separation_m"] < 6.0  # without the reactive layer: inside R_PROT


def test_a_blackout_longer_than_tau_timeout_is_the_c_comm_rtb(tmp_path: Path) -> None:
    """The documented long variant (the same file, the blackout 20 s): the paper's C_comm, "loss of mesh
    triggers independent return-to-base": ~2 s in, each FMU imposes RTB on HB_TIMEOUT (the COM module's
    heartbeat age is the mesh's, world.py) and the autopilot flies AUTO_RTL, both layers out of the loop."""
    base = load_scenario("odcas-mesh-blackout")
    long = dataclasses.replace(base, faults=tuple(dataclasses.replace(f, duration_s=20.0) if f.kind == "mesh_loss"
                                                  else f for f in base.faults))  # fmt: skip
    t0, _ = _blackout(long)
    s = run_lockstep(variant(long, "both", 1), out=tmp_path / "long", keys_dir=tmp_path / "keys", report=False,
                     capture=False)  # fmt: skip
    assert s["complete"], s["reason"]
    events = [json.loads(line) for line in (Path(s["_folder"]) / "events.jsonl").read_text().splitlines()]
    tau = FmuParams().with_updates(**long.params.fmu).TAU_TIMEOUT
    rtb = {e["agent"]: e["t"] for e in events if e["event"] == "enforcement" and e.get("cause") == "HB_TIMEOUT"}
    assert {0, 1} <= set(rtb) and all(t0 + tau - 0.2 < rtb[i] < t0 + tau + 0.2 for i in (0, 1))
    rtl = {e["agent"] for e in events if e["event"] == "mode_change" and e.get("mode") == "AUTO_RTL"}
    assert {0, 1} <= rtl
    assert s["safety"]["min_separation_m"] >= MIN_SEPARATION_M
