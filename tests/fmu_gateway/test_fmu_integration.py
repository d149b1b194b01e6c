"""Vehicle + SmiNode + SafetyMonitor + ScmPort in lockstep over a real python-can bus (virtual/local).

Each test flies a real JSBSim hexacopter, injects a fault and checks the FMU's verdict, the command
on the SMI and the vehicle's reaction, in simulated time.
"""

from __future__ import annotations

import os

import can
import pytest
from fmu_rig import KEY, Rig

from fmu_gateway.health import Sigma
from fmu_gateway.params import FmuParams
from sim_bridge.api import Allocation, FlightMode
from sitl_core.secoc import SmiAuth
from sitl_core.smi_bus import open_smi_bus
from sitl_core.smi_endpoint import SmiEndpoint
from swarm_proto import smi
from swarm_proto.faults import FaultKind
from swarm_proto.health import HealthVector
from swarm_proto.supervision import Action

P = FmuParams()


def _detection(rig: Rig, fault: str) -> tuple[float, float | None]:
    d = next(d for d in rig.fmu.detections if d.fault == fault)
    return d.detected_s, d.enforced_s


@pytest.mark.parametrize("scheme", ["virtual", "local"])
def test_motor5_loses_40pct_hex_to_quad_and_speed_cap(scheme: str) -> None:
    rig = Rig(scheme).fly()
    onset = rig.t
    rig.v.inject_fault(FaultKind.MOTOR_EFFICIENCY, 5, 0.4)
    rig.run(2.0)
    detected, enforced = _detection(rig, "RPM_MISMATCH")
    assert detected - onset <= 0.050  # paper §V-D: detection ≤ 50 ms
    assert enforced is not None and enforced - onset <= P.TAU_MAX  # detect + enforce ≤ 100 ms
    st = rig.v.state
    assert st.allocation is Allocation.HEX_TO_QUAD and st.failed_motor == 5
    assert st.velocity_limit == pytest.approx(P.V_SAFE)
    assert rig.fmu.vector == HealthVector(Sigma.NOMINAL, Sigma.DEGRADED, Sigma.NOMINAL)
    assert rig.scm.health == rig.fmu.vector and rig.scm.failed_motor == 5  # the SCM knows
    assert rig.scm.health_changed_t is not None and rig.scm.health_changed_t - onset <= 0.2  # propagate budget
    assert rig.max_tilt_deg < 30.0 and not st.crashed
    assert [d.fault for d in rig.fmu.detections] == ["RPM_MISMATCH"]
    rig.close()


def test_hdop_rise_fails_nav_and_lands() -> None:
    rig = Rig().fly()
    rig.v.inject_fault(FaultKind.GNSS_DEGRADE, 0, 8.0)  # ramps over 10 s
    rig.run(12.0)
    assert rig.fmu.vector.nav == Sigma.FAILED
    assert rig.fmu.supervision.mode is Action.LAND
    faults = {d.fault for d in rig.fmu.detections}
    assert faults & {"HDOP", "GNSS_FIX"}
    assert rig.v.state.mode is FlightMode.AUTO_LAND
    rig.run(15.0)
    assert rig.v.state.landed and not rig.v.state.crashed
    rig.close()


def test_battery_sag_degrades_prop_and_returns() -> None:
    rig = Rig().fly()
    onset = rig.t
    rig.v.inject_fault(FaultKind.BATTERY_SAG, 0, 1.0)  # R x5: ~16.5 V at hover
    rig.run(1.5)
    detected, enforced = _detection(rig, "V_CRIT")
    assert detected - onset <= P.N_PERSIST_BATT_HARD * P.dt + 0.1  # 16.5 V: past V_CRIT - V_CRIT_HARD, 0.2 s
    assert enforced is not None
    assert rig.fmu.vector.prop == Sigma.DEGRADED
    assert rig.v.state.mode is FlightMode.AUTO_RTL and rig.v.state.velocity_limit == pytest.approx(P.V_SAFE)
    assert "RPM_MISMATCH" not in {d.fault for d in rig.fmu.detections}  # saturation is not a motor fault
    rig.close()


def test_scm_heartbeat_stops_hold_then_return() -> None:
    rig = Rig(params=P.with_updates(SCM_GRACE_S=2.0)).fly()
    rig.scm_alive = False  # SCM crash (or SIGSTOP): no more heartbeats
    stop = rig.t
    rig.run(P.TAU_TIMEOUT + 0.3)
    assert rig.fmu.supervision.mode is Action.HOLD
    assert rig.v.state.mode is FlightMode.AUTO_LOITER
    detected, enforced = _detection(rig, "SCM_LOST")
    assert detected - stop == pytest.approx(P.TAU_TIMEOUT, abs=0.15) and enforced is not None
    rig.run(2.0)
    assert rig.fmu.supervision.mode is Action.RTB
    assert rig.v.state.mode is FlightMode.AUTO_RTL
    rtb = next(e for e in rig.fmu.events if e["event"] == "enforcement" and e.get("action") == "RTB")
    assert rtb["t"] - stop == pytest.approx(P.TAU_TIMEOUT + 2.0, abs=0.15)
    rig.scm_alive = True  # it comes back: the return stands
    rig.run(1.0)
    assert rig.fmu.supervision.mode is Action.RTB
    rig.close()


def test_mesh_heartbeat_lost_fails_comm_and_returns() -> None:
    rig = Rig()
    rig.mesh_age = 0.1
    rig.fly()
    rig.mesh_age = 2.5  # the SCM reports no mesh heartbeat for 2.5 s
    rig.run(0.5)
    assert rig.fmu.vector.comm == Sigma.FAILED
    assert rig.v.state.mode is FlightMode.AUTO_RTL
    rig.close()


def _attacker(rig: Rig, key: bytes) -> SmiEndpoint:
    return SmiEndpoint(open_smi_bus(rig.url), SmiAuth(key, 0, freshness_start=10**12))


def test_forged_tampered_and_replayed_frames_change_nothing() -> None:
    rig = Rig().fly()
    forger = _attacker(rig, bytes(16))  # no key
    recorded: list[can.Message] = []
    sniff = open_smi_bus(rig.url)
    genuine_check = SmiAuth(KEY, 0)  # only to pick the vehicle's own frames out of the recording

    def attack(t: float) -> None:
        # forged: motor 2 at 0 rpm, pack at 10 V, GNSS without fix
        forger.send(smi.MOTOR_RPM, {"RpmCmd2": 4000, "RpmMeas2": 0, "VBus": 22.0}, t)
        forger.send(smi.BATTERY, {"Voltage": 10.0, "Soc": 1.0}, t)
        forger.send(smi.FMU_SUPERVISORY, {"ModeCmd": int(Action.LAND)}, t)  # at the vehicle
        for msg in sniff.drain():
            if msg.arbitration_id == 0x110 and len(recorded) < 50 and genuine_check.verify(0x110, bytes(msg.data), 10):
                recorded.append(msg)
        if len(recorded) >= 2:
            genuine = recorded[0]
            tampered = bytearray(genuine.data)
            tampered[0] ^= 0xFF  # voltage low byte
            sniff.send(0x110, bytes(tampered), t)
            sniff.send(0x110, bytes(genuine.data), t)  # replay of an old authentic frame

    rig.extra.append(attack)
    rig.run(3.0)
    assert rig.fmu.detections == []
    assert rig.fmu.vector == HealthVector()
    assert rig.fmu.signals.v_batt > 20.0
    assert rig.v.state.mode is FlightMode.AUTO_LOITER  # the forged LAND did nothing
    rej = rig.fmu.counters.rejected
    assert rej["bad_mac"] >= 2 * 700 and rej["replay"] >= 700
    assert rig.node.ep.rejected["bad_mac"] >= 700
    assert rig.fmu.summary_security()["rejected_smi_auth"] == sum(rej.values())
    # A flood is reported once a second per reason, never one event per frame.
    rejection_events = [e for e in rig.fmu.events if e["event"] == "rejection"]
    assert 2 <= len(rejection_events) <= 3 * 4
    rig.close()
    forger.close()
    sniff.close()


@pytest.mark.skipif(os.environ.get("FMU_SKIP_FLOOD") == "1", reason="disabled")
def test_smi_flood_does_not_delay_detection() -> None:
    def detect_latency(flood: bool) -> tuple[float, int]:
        rig = Rig().fly()
        flooder = _attacker(rig, bytes(16))
        sent = 0

        def flood_tick(t: float) -> None:
            nonlocal sent
            for i in range(32):  # 32 frames per 4 ms = 8,000 frames/s, a 1 Mbit/s bus's worth
                name = (smi.FMU_SUPERVISORY, smi.MOTOR_RPM, smi.BATTERY, smi.SCM_HEARTBEAT)[i % 4]
                flooder.send(name, {}, t)
                sent += 1

        if flood:
            rig.extra.append(flood_tick)
        onset = rig.t
        rig.v.inject_fault(FaultKind.MOTOR_EFFICIENCY, 5, 0.4)
        rig.run(0.5)
        detected, enforced = _detection(rig, "RPM_MISMATCH")
        assert enforced is not None and enforced - onset <= P.TAU_MAX
        rejected = rig.fmu.counters.rejected_smi_auth
        rig.close()
        flooder.close()
        assert rejected == (sent * 3) // 4  # the FMU drops all but its own outputs' ids (ignored)
        return detected - onset, sent

    base, _ = detect_latency(False)
    flooded, sent = detect_latency(True)
    assert sent >= 3900
    assert flooded == pytest.approx(base, abs=0.0041)  # at most one tick later


def test_low_battery_during_a_swarm_rtb_lands() -> None:
    rig = Rig().fly()
    rig.v.reposition(30.0, 0.0, 10.0)
    rig.run(8.0)
    rig.v.return_to_launch()  # the swarm's RTB, not the FMU's
    rig.run(1.0)
    assert rig.v.state.mode is FlightMode.AUTO_RTL
    rig.v.inject_fault(FaultKind.BATTERY_SAG, 0, 1.0)
    rig.run(1.5)
    assert "V_CRIT" in {d.fault for d in rig.fmu.detections}
    assert rig.fmu.supervision.mode is Action.LAND and rig.fmu.contracts.causes["LAND"] == "V_CRIT during RTB"
    assert rig.v.state.mode is FlightMode.AUTO_LAND
    rig.close()


def test_a_state_of_charge_report_that_disagrees_with_the_charge_drawn_returns() -> None:
    rig = Rig().fly()
    rig.v.inject_fault(FaultKind.SOC_WRONG, 0, 0.6)  # the gauge jumps to 60 % of a nearly full pack (F5)
    rig.run(2.0)
    assert "SOC_MISMATCH" in {d.fault for d in rig.fmu.detections}
    assert rig.fmu.supervision.mode is Action.RTB and rig.v.state.mode is FlightMode.AUTO_RTL
    rig.close()
