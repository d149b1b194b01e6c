"""Flight-computer output faults (docs/campaign.md finding 1): the FMU's CMD/MON check and its containment.

A frozen, saturated, inverted or mis-allocated output is obeyed by the ESCs, so the RPM check matches it
and the rotor-torque check finds the rotation explained. On main all four go undetected (18 of 25 trials
hazardous). The MON replica of the rate law disagrees with the torque the output commands; the FMU then
hands the motors to the standby flight computer of the dual-redundant flight core and lands: an RTB or
LAND flown by the failed computer would be flown by its failed output.
"""

from __future__ import annotations

import pytest
from fmu_rig import Rig

from fmu_gateway.contracts import ContractState, evaluate_contracts
from fmu_gateway.health import CmdMon, HealthReport, RotorTorque, Sigma
from fmu_gateway.params import FmuParams
from sim_bridge.api import FlightMode
from swarm_proto.faults import FaultKind
from swarm_proto.health import Fault, HealthVector
from swarm_proto.supervision import Action

P = FmuParams()
P_DRIFT = P.with_updates(N_PERSIST_HOLD=10**6)  # the frozen test's drift rules alone


@pytest.mark.parametrize(
    ("kind", "instance", "magnitude", "bound_s"),
    [
        (FaultKind.FC_OUTPUT_SATURATED, 2, 1.0, 0.05),
        (FaultKind.FC_ALLOC_WRONG, 4, 0.5, 0.05),
        (FaultKind.FC_ALLOC_WRONG, 4, 2.0, 0.05),
        (FaultKind.FC_OUTPUT_INVERTED, 0, 0.0, P.TAU_MAX),  # small at hover, but against the command at once
        (FaultKind.FC_OUTPUT_FROZEN, 0, 0.0, P.TAU_MAX),  # at the hover output: held while the demand moves on
    ],
)
def test_flight_computer_output_fault_is_detected_switched_and_landed(
    kind: FaultKind, instance: int, magnitude: float, bound_s: float
) -> None:
    rig = Rig().fly()
    onset = rig.t
    rig.v.inject_fault(kind, instance, magnitude)
    rig.run(2.0)
    det = next(d for d in rig.fmu.detections if d.fault == "FC_OUTPUT")
    assert det.detected_s - onset <= bound_s
    assert det.enforced_s is not None and det.enforced_s - det.detected_s <= 0.02
    assert "SWITCH_FC" in det.actions and "LAND" in det.actions
    assert rig.v.fc_channel == 1 and rig.v.state.mode is FlightMode.AUTO_LAND
    assert rig.fmu.vector == HealthVector(Sigma.NOMINAL, Sigma.DEGRADED, Sigma.NOMINAL)
    rig.run(20.0)
    st = rig.v.state
    assert st.landed and not st.crashed and rig.max_tilt_deg < 10.0
    rig.close()


def test_a_motor_fault_is_no_flight_computer_fault() -> None:
    rig = Rig().fly()
    rig.v.inject_fault(FaultKind.MOTOR_EFFICIENCY, 5, 0.4)
    rig.run(2.0)
    assert [d.fault for d in rig.fmu.detections] == ["RPM_MISMATCH"]
    assert rig.v.fc_channel == 0
    rig.close()


def test_mon_agrees_with_an_output_that_realises_the_rate_law() -> None:
    rt = RotorTorque(P)
    mon = CmdMon(P, rt)
    hover = [3840.0] * 6
    assert mon.update((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), hover, 0.004) == pytest.approx((0.0, 0.0), abs=1e-9)
    # an output whose roll torque is the opposite of what the rate error asks for
    rpm = [3840.0 * (1.0 + 0.05 * (1 if c[0] < 0 else -1)) for c in rt.coeff]
    dp, _ = mon.update((0.0, 0.0, 0.0), (0.5, 0.0, 0.0), rpm, 0.004)
    assert abs(dp) > P.EPS_CMDMON


def test_contract_switches_before_it_lands_and_nothing_undoes_it() -> None:
    rep = HealthReport(HealthVector(prop=Sigma.DEGRADED), Fault.FC_OUTPUT, Fault.FC_OUTPUT, frozenset())
    state, changed = evaluate_contracts(1.0, rep, None, ContractState(), P)
    sup = state.supervision
    assert sup.fc_backup and sup.mode is Action.LAND and sup.envelope
    assert {d.action for d in changed} == {Action.SWITCH_FC, Action.LAND, Action.ENFORCE_SAFE_ENVELOPE}
    again, changed = evaluate_contracts(1.1, rep, None, state, P)
    assert again.supervision == sup and changed == []


# ------------------------------------------------------------ a masked motor that keeps turning (finding 2)


@pytest.mark.parametrize(("motor", "stuck", "bound_s"), [
    (3, 0.7, 0.03),  # above its command (hover ~0.64): a runaway, cut with the RPM check's own 12 ms
    (5, 0.82, 0.03),  # the campaign's 41 hazardous ones: 73-85 % tilted past 30 deg in the 200 ms before the cut
    (2, 0.3, 0.3),  # below: masked, commanded 0, and still turning after N_PERSIST_STUCK
])
def test_stuck_motor_gets_its_esc_cut_and_lands(motor: int, stuck: float, bound_s: float) -> None:
    rig = Rig().fly()
    onset = rig.t
    rig.v.inject_fault(FaultKind.MOTOR_STUCK, motor, stuck)  # turns at stuck x rpm_max, even commanded off
    rig.run(1.0)
    faults = [d.fault for d in rig.fmu.detections]
    assert faults[:2] == ["RPM_MISMATCH", "MOTOR_STUCK_ON"]
    det = rig.fmu.detections[1]
    assert det.motor == motor and det.detected_s - onset <= bound_s
    assert det.enforced_s is not None and det.enforced_s - det.detected_s <= 0.02
    sup = rig.fmu.supervision
    assert sup.esc_cut == 1 << (motor - 1) and sup.mode is Action.LAND
    assert rig.v.esc_cut == 1 << (motor - 1) and rig.v.state.motors.rpm_meas[motor - 1] < 100.0
    rig.run(20.0)
    st = rig.v.state
    assert st.landed and not st.crashed and rig.max_tilt_deg < 30.0
    rig.close()


def test_a_released_masked_motor_is_no_stuck_motor() -> None:
    rig = Rig().fly()
    rig.v.inject_fault(FaultKind.MOTOR_OFF, 4, 1.0)
    rig.run(2.0)
    assert [d.fault for d in rig.fmu.detections] == ["RPM_MISMATCH"]  # its opposite spun down in time
    assert rig.fmu.supervision.esc_cut == 0
    rig.close()


def _mon_on(rpm: list[float], rate_sp: tuple[float, float, float], n: int, mon: CmdMon) -> None:
    for _ in range(n):
        mon.update((0.0, 0.0, 0.0), rate_sp, rpm, 0.004)


def test_mon_sign_test_tells_an_inverted_command_from_a_live_one() -> None:
    rt = RotorTorque(P)
    mon = CmdMon(P, rt)
    # a roll torque of ~0.2 rad/s^2 the rate error (0.2/14 rad/s) asks for: the output follows it
    along = [3840.0 * (1.0 - 0.0005 * (1 if c[0] < 0 else -1)) for c in rt.coeff]
    against = [3840.0 * (1.0 + 0.0005 * (1 if c[0] < 0 else -1)) for c in rt.coeff]
    sp = (0.2 / P.MON_RATE_P, 0.0, 0.0)
    _mon_on(along, sp, 1, mon)
    assert mon.bias is not None and mon.inner > 0.0
    mon.reset()
    _mon_on([3840.0] * 6, (0.0, 0.0, 0.0), 1, mon)  # offset learnt at a level hover: 0
    mon.update((0.0, 0.0, 0.0), sp, against, 0.004)
    assert mon.inner < -P.EPS_INV  # a small torque, but against the command
    assert abs(mon.disagreement[0]) < P.EPS_CMDMON  # which the 3 rad/s^2 disagreement does not see


def _deriver_on(h: object, rpm: list[float], rate_sp: tuple[float, float, float], n: int, t0: float) -> float:
    from fmu_gateway.health import HealthDeriver
    assert isinstance(h, HealthDeriver)
    t = t0
    for _ in range(n):
        t += 0.004
        h.on_rate_sample(t, (0.0, 0.0, 0.0), rpm, 0.004, False, rate_sp, list(rpm))
    return t


def test_a_held_output_airborne_is_frozen_after_n_persist_hold_unless_a_rotor_is_at_a_limit() -> None:
    from fmu_gateway.health import HealthDeriver, Signals
    hover, up = [3840.0] * 6, [3841.0] * 6
    h = HealthDeriver(P, 0.0)
    t = 0.0
    for k in range(500):  # a live output moves every sample or two (2 s): never frozen
        t = _deriver_on(h, up if k % 3 == 0 else hover, (0.0, 0.0, 0.0), 1, t)
    assert not h.evaluate(t, Signals()).faults & Fault.FC_OUTPUT and h.max_held == 1
    t = _deriver_on(h, up, (0.0, 0.0, 0.0), P.N_PERSIST_HOLD, t)  # the first of these is a change
    assert not h.evaluate(t, Signals()).faults & Fault.FC_OUTPUT
    t = _deriver_on(h, up, (0.0, 0.0, 0.0), 1, t)  # held N_PERSIST_HOLD samples, the demand where it is
    assert h.evaluate(t, Signals()).new & Fault.FC_OUTPUT
    # at a limit a live command holds too (idle floor in a fast descent, the maximum in a hard climb; a
    # rotor commanded off counts for neither): the other rules judge it
    for held in ([P.MOTOR_RPM_IDLE] * 6, [P.MOTOR_RPM_MAX] * 6):  # level: no torque for the other rules to see
        h = HealthDeriver(P, 0.0)
        t = _deriver_on(h, held, (0.0, 0.0, 0.0), 10 * P.N_PERSIST_HOLD, 0.0)
        assert not h.evaluate(t, Signals()).faults & Fault.FC_OUTPUT
    h = HealthDeriver(P, 0.0)
    assert h._inside_limits([0.0] + [3900.0] * 5)  # a rotor the allocation switched off
    assert not h._inside_limits([P.MOTOR_RPM_MAX] + [3900.0] * 5)
    assert not h._inside_limits([float("nan")] * 6)


def test_a_held_output_trips_only_while_the_demand_moves_away_from_it() -> None:
    # the drift rules on their own, as before a live loop flew its gyro (the hold rule out of reach)
    from fmu_gateway.health import HealthDeriver, Signals
    hover = [3840.0] * 6
    h = HealthDeriver(P_DRIFT, 0.0)
    t = _deriver_on(h, hover, (0.0, 0.0, 0.0), 3 * P.N_PERSIST_FROZEN, 0.0)  # held, and so is the demand
    assert not h.evaluate(t, Signals()).faults & Fault.FC_OUTPUT and h.max_held == 0
    # the demand 0.03 rad/s^2 off: inside what the 1-rpm rounding of the held output hides (a live loop
    # whose own command wanders below half an rpm), however long it lasts
    t = _deriver_on(h, hover, (0.03 / P.MON_RATE_P, 0.0, 0.0), 10 * P.N_PERSIST_FROZEN, t)
    assert not h.evaluate(t, Signals()).faults & Fault.FC_OUTPUT
    # the same held output while the demand drifts 0.2 rad/s^2 (a gust the frozen output does not answer):
    # the disagreement's mean over the last N_PERSIST_FROZEN samples passes the rounding + EPS_FROZEN_DRIFT
    # within a few samples
    t = _deriver_on(h, hover, (0.2 / P.MON_RATE_P, 0.0, 0.0), 8, t)
    assert h.evaluate(t, Signals()).new & Fault.FC_OUTPUT
    # a short hold with the demand far from the output trips after N_PERSIST_CMDMON samples
    h = HealthDeriver(P_DRIFT, 0.0)
    t = _deriver_on(h, hover, (0.0, 0.0, 0.0), 1, 0.0)
    t = _deriver_on(h, hover, (0.6 / P.MON_RATE_P, 0.0, 0.0), P.N_PERSIST_CMDMON - 1, t)
    assert not h.evaluate(t, Signals()).faults & Fault.FC_OUTPUT
    t = _deriver_on(h, hover, (0.6 / P.MON_RATE_P, 0.0, 0.0), 1, t)
    assert h.evaluate(t, Signals()).new & Fault.FC_OUTPUT


def test_the_offset_is_learnt_as_a_mean_first_so_a_noisy_first_sample_is_no_frozen_output() -> None:
    # the 120-run campaign (seed 5, run 18): an FMU that joined in flight took one noisy sample as the offset
    # and, learning it at 1/MON_BIAS_TAU, called a calm hover's held output frozen 0.3 s later
    from fmu_gateway.health import HealthDeriver, Signals
    h = HealthDeriver(P_DRIFT, 0.0)
    hover, up = [3840.0] * 6, [3841.0] * 6  # a collective step: no roll or pitch torque
    t = _deriver_on(h, hover, (-0.1 / P.MON_RATE_P, 0.0, 0.0), 1, 0.0)  # gyro noise: 0.1 rad/s^2 off
    for k in range(20):  # a live output (it moves every sample), the demand where the output is
        t = _deriver_on(h, up if k % 2 == 0 else hover, (0.0, 0.0, 0.0), 1, t)
    t = _deriver_on(h, hover, (0.0, 0.0, 0.0), 3 * P.N_PERSIST_FROZEN, t)  # then held, with its demand
    assert not h.evaluate(t, Signals()).faults & Fault.FC_OUTPUT
