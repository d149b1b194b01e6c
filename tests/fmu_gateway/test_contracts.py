"""C_prop, C_nav, C_comm and the SCM watchdog as fault stories on a stepped clock."""

from __future__ import annotations

from fmu_story import Story

from fmu_gateway.contracts import C_comm, C_nav, C_prop, ContractState, opposite_motor, scm_watchdog
from fmu_gateway.health import HealthReport, health_vector
from fmu_gateway.params import FmuParams
from swarm_proto.health import Fault, HealthVector
from swarm_proto.supervision import Action, Supervision

P = FmuParams()


def _report(faults: Fault, failed: frozenset[int] = frozenset()) -> HealthReport:
    return HealthReport(health_vector(faults), faults, faults, failed)


def test_nominal_flight_demands_nothing() -> None:
    st = Story(rpm_noise=15.0, manoeuvre=True).run(30.0)
    assert st.state.supervision == Supervision()
    assert all(not changed for _, _, changed in st.log)


def test_c_prop_motor_fault_caps_speed_and_switches_to_hex_to_quad() -> None:
    st = Story().run(3.0)
    onset = st.t
    st.eff[4] = 0.6  # motor 5, -40 % thrust (paper §V-D)
    st.run(0.3)
    sup = st.state.supervision
    assert sup.envelope and sup.v_safe == P.V_SAFE
    assert sup.allocation and sup.motor_mask == 1 << 4 and sup.failed_motor == 5
    assert sup.mode is Action.NONE  # the agent keeps flying, degraded
    t_enf = st.first_time(lambda _r, changed: any(d.action is Action.DEGRADED_ALLOCATION for d in changed))
    assert t_enf is not None and t_enf - onset <= 0.05
    assert sup.actions() == [Action.DEGRADED_ALLOCATION, Action.ENFORCE_SAFE_ENVELOPE]
    assert st.state.causes["DEGRADED_ALLOCATION"] == "motor:5"


def test_c_prop_opposite_pair_stays_a_quad_two_other_motors_land() -> None:
    assert opposite_motor(2) == 5 and opposite_motor(6) == 3
    state, _ = C_prop(0.0, _report(Fault.RPM_MISMATCH, frozenset({2, 5})), ContractState(), P)
    assert state.supervision.allocation and state.supervision.mode is Action.NONE
    state, _ = C_prop(0.0, _report(Fault.RPM_MISMATCH, frozenset({1, 2})), ContractState(), P)
    assert state.supervision.mode is Action.LAND


def test_c_prop_battery_sag_caps_speed_and_returns() -> None:
    st = Story().run(3.0)
    st.v_batt = 18.0
    st.run(1.0)
    sup = st.state.supervision
    assert sup.envelope and sup.mode is Action.RTB and not sup.allocation
    assert st.state.causes["RTB"] == "V_CRIT"


def test_c_prop_silent_flight_core_lands() -> None:
    st = Story().run(3.0)
    st.silent = {"motors"}
    st.run(0.5)
    assert st.state.supervision.mode is Action.LAND and st.state.supervision.envelope


def test_c_nav_hdop_lands_and_recovery_does_not_undo_it() -> None:
    st = Story().run(3.0)
    st.hdop = 6.5
    st.run(1.0)
    assert st.state.supervision.mode is Action.LAND
    st.hdop = 0.8
    st.run(5.0)
    assert st.state.supervision.mode is Action.LAND
    # Even a clean report (as if the health were reset) cannot lower a latched LAND.
    state, changed = C_nav(st.t, _report(Fault.NONE), st.state, P)
    assert state.supervision.mode is Action.LAND and changed == []


def test_c_comm_low_snr_returns_then_nav_failure_escalates_to_land() -> None:
    st = Story().run(3.0)
    st.snr = 2.0
    st.run(1.5)
    assert st.state.supervision.mode is Action.RTB
    st.hdop = 8.0
    st.run(1.0)
    assert st.state.supervision.mode is Action.LAND  # more severe wins
    state, changed = C_comm(st.t, _report(Fault.SNR), st.state, P)
    assert state.supervision.mode is Action.LAND and changed == []


def test_c_comm_mesh_heartbeat_timeout_returns() -> None:
    st = Story().run(3.0)
    st.mesh_age = 0.6
    st.run(2.5)
    assert st.state.supervision.mode is Action.RTB and st.state.causes["RTB"] == "HB_TIMEOUT"


def test_scm_crash_holds_then_returns_after_grace() -> None:
    st = Story().run(3.0)
    st.silent = {"scm"}
    last = st.scm_last
    assert last is not None
    st.run(P.TAU_TIMEOUT + 0.1)
    assert st.state.supervision.mode is Action.HOLD
    t_hold = st.first_time(lambda _r, c: any(d.action is Action.HOLD for d in c))
    assert t_hold is not None and abs(t_hold - (last + P.TAU_TIMEOUT)) <= 0.01
    st.run(P.SCM_GRACE_S)
    assert st.state.supervision.mode is Action.RTB
    st.silent = set()  # the SCM comes back: the RTB stays
    st.run(1.0)
    assert st.state.supervision.mode is Action.RTB


def test_scm_freeze_shorter_than_grace_is_released() -> None:
    st = Story().run(3.0)
    st.silent = {"scm"}
    st.run(P.TAU_TIMEOUT + 1.0)
    assert st.state.supervision.mode is Action.HOLD
    st.silent = set()  # SIGCONT / watchdog restart within the grace
    st.run(0.2)
    assert st.state.supervision.mode is Action.NONE
    assert st.state.scm_lost_at is None


def test_scm_watchdog_is_armed_by_the_first_heartbeat() -> None:
    state, demands = scm_watchdog(100.0, None, ContractState(), P)
    assert state.supervision.mode is Action.NONE and demands == []


def test_hold_never_hides_a_latched_return() -> None:
    state, _ = C_comm(0.0, _report(Fault.SNR), ContractState(), P)
    state, demands = scm_watchdog(10.0, 1.0, state, P)
    assert state.supervision.mode is Action.RTB and not state.hold


def test_actions_are_ordered_by_severity() -> None:
    order = [Action.NONE, Action.ENFORCE_SAFE_ENVELOPE, Action.DEGRADED_ALLOCATION, Action.HOLD, Action.RTB, Action.LAND]
    assert sorted(order) == order
    state, _ = C_prop(0.0, _report(Fault.V_CRIT), ContractState(), P)
    state, _ = C_nav(0.0, _report(Fault.HDOP), state, P)
    assert state.supervision.actions() == [Action.LAND, Action.ENFORCE_SAFE_ENVELOPE]


def test_a_module_still_booting_demands_nothing() -> None:
    st = Story()
    st.silent = {"motors", "battery", "gnss", "link", "fcs"}
    st.run(P.STARTUP_GRACE_S + 2.0)
    assert st.report.missing and st.report.vector.prop >= 1
    assert st.state.supervision == Supervision()  # no latched LAND waiting for the takeoff
    st.silent = set()
    st.run(1.0)
    assert st.report.vector == HealthVector() and st.state.supervision == Supervision()


def test_v_crit_demands_rtb_but_during_an_rtb_a_landing() -> None:
    # paper §IV-C: "a low-battery condition detected during RTB triggers a controlled transition to
    # mission termination" (on main V_CRIT demanded RTB in every state)
    state, _ = C_prop(0.0, _report(Fault.V_CRIT), ContractState(), P)
    assert state.supervision.mode is Action.RTB  # hovering on the mission: return
    state, _ = C_prop(0.0, _report(Fault.V_CRIT), ContractState(), P, returning=True)
    assert state.supervision.mode is Action.LAND and state.causes["LAND"] == "V_CRIT during RTB"
    comm, _ = C_comm(0.0, _report(Fault.HB_TIMEOUT), ContractState(), P)  # an RTB the FMU latched for C_comm
    both = Fault.HB_TIMEOUT | Fault.V_CRIT
    state, _ = C_prop(1.0, HealthReport(health_vector(both), both, Fault.V_CRIT, frozenset()), comm, P)
    assert state.supervision.mode is Action.LAND
    # its own RTB (V_CRIT first) stays an RTB on the next evaluations, whatever the flight core reports
    own, _ = C_prop(0.0, _report(Fault.V_CRIT), ContractState(), P)
    later = HealthReport(health_vector(Fault.V_CRIT), Fault.V_CRIT, Fault.NONE, frozenset())
    own, _ = C_prop(0.5, later, own, P, returning=True)
    assert own.supervision.mode is Action.RTB
