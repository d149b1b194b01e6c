"""The pack's open-circuit voltage against the charge its gauge and the FMU's count report (SOC_MISMATCH's
voltage witness, FHA F5): a real JSBSim vehicle, SmiNode, SafetyMonitor and ScmPort on one SMI (fmu_rig).

A pack that lost a cell at high charge stays above V_CRIT until it drains (the 3,400-run campaign's three late
battery_cell_loss runs, 4.8-18.7 s against 0.6 s); its voltage is a sixth short of what its charge gives.
"""

from __future__ import annotations

import pytest
from fmu_rig import Rig

from fmu_gateway.params import FmuParams
from sim_bridge.api import FlightMode
from swarm_proto.faults import FaultKind
from swarm_proto.supervision import Action
from swarm_sitl.faultmodel import load_fault_model

P = FmuParams()
BOUND = {name: c.bound_for(1.0) for name, c in load_fault_model().by_name().items()}  # scenarios/faults/default.toml


def _first(rig: Rig, fault: str) -> float | None:
    return next((d.detected_s for d in rig.fmu.detections if d.fault == fault), None)


def _fly_a_second(rig: Rig) -> float:
    """One simulated second; the pack's lowest voltage until the FMU detected anything."""
    v_min = 99.0
    for _ in range(int(round(1.0 / rig.v.dt))):
        rig.tick()
        if not rig.fmu.detections:
            v_min = min(v_min, rig.v.battery.voltage)
    return v_min

def test_a_cell_lost_at_full_charge_is_detected_within_the_class_bound() -> None:
    rig = Rig().fly()  # a full pack
    onset = rig.t
    rig.v.inject_fault(FaultKind.BATTERY_CELL_LOSS, 1, 0.0)
    v_min = _fly_a_second(rig)
    detected = _first(rig, "SOC_MISMATCH")
    assert detected is not None and detected - onset <= BOUND["battery_cell_loss"], rig.fmu.detections
    assert rig.fmu.health.ocv_tripped  # the voltage, not the charge count (the gauge and the count agree)
    assert v_min > P.V_CRIT and _first(rig, "V_CRIT") is None  # the case V_CRIT cannot see
    assert rig.fmu.supervision.mode is Action.RTB and rig.v.state.mode is FlightMode.AUTO_RTL
    assert rig.v.state.velocity_limit == pytest.approx(P.V_SAFE)
    rig.close()


def test_a_sag_that_keeps_the_pack_above_v_crit_is_detected_within_the_class_bound() -> None:
    # battery_sag 0.33 as the campaign's late one: R x 2.3 and a sixth of the charge gone, 9 % of the pack here
    # (under SOC_DIFF_MAX), ~20 V at hover (above V_CRIT)
    rig = Rig()
    rig.v.battery.soc = 0.55
    rig.fly()
    onset = rig.t
    rig.v.inject_fault(FaultKind.BATTERY_SAG, 0, 0.33)
    v_min = _fly_a_second(rig)
    detected = _first(rig, "SOC_MISMATCH")
    assert detected is not None and detected - onset <= BOUND["battery_sag"], rig.fmu.detections
    assert rig.fmu.health.ocv_tripped and v_min > P.V_CRIT
    # The return's climb draws ~105 A from the sagging pack: below V_CRIT during the RTB, which lands (C_prop)
    v_crit = _first(rig, "V_CRIT")
    assert v_crit is None or (v_crit > detected and rig.fmu.contracts.causes["LAND"] == "V_CRIT during RTB")
    rig.close()


@pytest.mark.parametrize("soc", [1.0, 0.15])
def test_climbs_at_full_and_low_charge_stay_far_inside_the_tolerance(soc: float) -> None:
    # 10 <-> 40 m climbs in 8.5 m/s wind and 3 m/s gusts: the current swings from ~40 to ~160 A
    rig = Rig()
    rig.v.battery.soc = soc
    rig.v.set_wind(6.0, -6.0, 3.0)
    rig.fly()
    i_max = 0.0
    for k in range(4):
        rig.v.reposition(15.0 * k, -10.0 * k, 40.0 if k % 2 == 0 else 10.0)
        for _ in range(int(round(8.0 / rig.v.dt))):
            rig.tick()
            i_max = max(i_max, rig.v.battery.current)
    h = rig.fmu.health
    assert i_max > 100.0  # the climbs did draw a high current
    assert rig.fmu.detections == [] and not h.ocv_tripped
    assert h.max_ocv_ratio < 0.1  # the simulated pack is the FMU's model: only rounding is left (bench_ocv_nominal)
    rig.close()
