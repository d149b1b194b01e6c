"""Fault injection into the vehicle's models (sim_bridge.vehicle_faults): every kind reaches its model and
`state.faults`, CLEAR undoes one group, bad arguments are refused and change nothing, the FC output faults,
and the FMU's two remedies (standby flight computer, ESC supply cut)."""

from __future__ import annotations

import math

import pytest
from test_vehicle import hovering

from sim_bridge.vehicle import Vehicle
from swarm_proto.faults import CLEAR_ALL, CLEAR_BATTERY, CLEAR_FC, CLEAR_GNSS, CLEAR_RADIO, MOTORS, FaultKind

# One valid (instance, magnitude) per kind, and the state.faults text it shows.
VALID: dict[FaultKind, tuple[int, float, str]] = {
    FaultKind.MOTOR_EFFICIENCY: (5, 0.4, "motor_efficiency:5:0.40"),
    FaultKind.MOTOR_OFF: (2, 1.0, "motor_off:2:1.00"),
    FaultKind.BATTERY_SAG: (0, 0.2, "battery_sag:0.20"),
    FaultKind.GNSS_DEGRADE: (0, 6.0, "gnss_degrade:6.0"),
    FaultKind.GNSS_OFF: (2, 1.0, "gnss_off:2"),
    FaultKind.RADIO_LOSS: (0, 0.5, "radio_loss:0.50"),
    FaultKind.MOTOR_STUCK: (3, 0.7, "motor_stuck:3:0.70"),
    FaultKind.ESC_STALE: (4, 0.0, "esc_stale:4:0.00"),
    FaultKind.BATTERY_CELL_LOSS: (1, 1.0, "battery_cell_loss:1"),
    FaultKind.SOC_WRONG: (0, 0.6, "soc_wrong:0.60"),
    FaultKind.GNSS_BIAS: (72 + 9, 1.0, "gnss_bias:81:1.00"),
    FaultKind.FC_OUTPUT_FROZEN: (0, 0.0, "fc_output_frozen:0:0.00"),
    FaultKind.FC_ALLOC_WRONG: (1, 0.5, "fc_alloc_wrong:1:0.50"),
    FaultKind.FC_OUTPUT_SATURATED: (6, 1.0, "fc_output_saturated:6:1.00"),
    FaultKind.FC_OUTPUT_INVERTED: (0, 0.0, "fc_output_inverted:0:0.00"),
    FaultKind.PROP_DAMAGE: (5, 0.3, "prop_damage:5:0.30"),
}


def test_every_kind_but_clear_has_a_case() -> None:
    assert set(VALID) == set(FaultKind) - {FaultKind.CLEAR}


@pytest.mark.parametrize("kind", list(VALID), ids=lambda k: k.value)
def test_each_kind_is_listed_and_clear_all_removes_it(kind: FaultKind) -> None:
    v = Vehicle(seed=1)
    instance, magnitude, text = VALID[kind]
    v.inject_fault(kind, instance, magnitude)
    assert v.state.faults == (text,)
    assert any(t.startswith(f"Fault {kind.value}") for _, t in v.drain_messages())
    v.inject_fault(FaultKind.CLEAR, CLEAR_ALL)
    assert v.state.faults == ()


def test_each_model_suffers_its_fault() -> None:
    v = Vehicle(seed=1)
    v.inject_fault(FaultKind.MOTOR_EFFICIENCY, 5, 0.4)
    v.inject_fault(FaultKind.RADIO_LOSS, 0, 0.5)
    v.inject_fault(FaultKind.SOC_WRONG, 0, 0.6)
    v.inject_fault(FaultKind.GNSS_BIAS, 36 + 9, 2.0)  # receiver 2, towards 90 deg (east)
    v.inject_fault(FaultKind.GNSS_OFF, 1)
    assert v.radio.fault_loss == 0.5 and v.battery.soc_report == 0.6
    assert not v.gnss.enabled and v.gnss2.enabled
    assert v.gnss2.drift_ne[0] == pytest.approx(0.0, abs=1e-12) and v.gnss2.drift_ne[1] == pytest.approx(2.0)
    assert v.gnss.drift_ne == (0.0, 0.0)
    assert set(v.state.faults) == {"motor_efficiency:5:0.40", "radio_loss:0.50", "soc_wrong:0.60",
                                   "gnss_bias:45:2.00", "gnss_off:1"}  # fmt: skip


def test_clear_undoes_one_group_only() -> None:
    v = Vehicle(seed=1)
    for kind in (FaultKind.MOTOR_EFFICIENCY, FaultKind.MOTOR_STUCK, FaultKind.BATTERY_SAG, FaultKind.GNSS_DEGRADE,
                 FaultKind.RADIO_LOSS, FaultKind.FC_ALLOC_WRONG):
        instance, magnitude, _ = VALID[kind]
        v.inject_fault(kind, instance, magnitude)
    v.inject_fault(FaultKind.SOC_WRONG, 0, 0.6)
    assert len(v.state.faults) == 7
    steps = [(5, "motor_efficiency"), (3, "motor_stuck"), (CLEAR_BATTERY, "battery_sag"),
             (CLEAR_GNSS, "gnss_degrade"), (CLEAR_RADIO, "radio_loss"), (CLEAR_FC, "fc_alloc_wrong")]
    for target, gone in steps:
        before = set(v.state.faults)
        v.inject_fault(FaultKind.CLEAR, target)
        removed = {f.split(":")[0] for f in before - set(v.state.faults)}
        assert gone in removed and removed <= {gone, "soc_wrong"}, (target, removed)
    assert v.state.faults == ()
    assert v.radio.fault_loss == 0.0 and v.battery.soc_report is None and v._fc_fault is None
    assert all(g.enabled and g.drift_ne == (0.0, 0.0) for g in (v.gnss, v.gnss2))


@pytest.mark.parametrize("kind, instance, magnitude", [
    (FaultKind.MOTOR_EFFICIENCY, 0, 0.4), (FaultKind.MOTOR_EFFICIENCY, MOTORS + 1, 0.4),
    (FaultKind.MOTOR_EFFICIENCY, 1, 1.5), (FaultKind.MOTOR_EFFICIENCY, 1, math.nan),
    (FaultKind.BATTERY_SAG, 0, -0.1), (FaultKind.GNSS_DEGRADE, 0, 0.1), (FaultKind.GNSS_DEGRADE, 3, 5.0),
    (FaultKind.GNSS_OFF, 3, 1.0), (FaultKind.RADIO_LOSS, 0, math.inf), (FaultKind.PROP_DAMAGE, 7, 0.3),
    (FaultKind.MOTOR_STUCK, 1, 1.2), (FaultKind.ESC_STALE, 0, 0.0), (FaultKind.BATTERY_CELL_LOSS, 3, 1.0),
    (FaultKind.SOC_WRONG, 0, 1.1), (FaultKind.GNSS_BIAS, 108, 1.0), (FaultKind.GNSS_BIAS, 0, 25.0),
    (FaultKind.FC_ALLOC_WRONG, 0, 0.5), (FaultKind.FC_ALLOC_WRONG, 1, 3.5), (FaultKind.FC_OUTPUT_SATURATED, 1, 1.5),
    (FaultKind.CLEAR, CLEAR_FC + 1, 0.0), (FaultKind.CLEAR, -1, 0.0),
])  # fmt: skip
def test_an_argument_out_of_range_is_refused_and_changes_nothing(kind: FaultKind, instance: int,
                                                                 magnitude: float) -> None:
    v = Vehicle(seed=1)
    v.inject_fault(FaultKind.RADIO_LOSS, 0, 0.25)
    v.drain_messages()
    with pytest.raises(ValueError):
        v.inject_fault(kind, instance, magnitude)
    assert v.state.faults == ("radio_loss:0.25",) and v.drain_messages() == []
    assert all(e == 1.0 for e in v.motors.efficiency) and v._fc_fault is None


def test_a_bare_string_is_no_fault_kind() -> None:
    v = Vehicle()
    with pytest.raises(ValueError, match="unknown fault kind"):
        v.inject_fault("motor_off", 1)  # type: ignore[arg-type]
    assert v.state.faults == ()


def test_fc_output_faults_rewrite_the_controllers_demand() -> None:
    v = hovering(seed=2)
    demand = [10.0, 11.0, 12.0, 13.0, 14.0, 15.0]
    v.inject_fault(FaultKind.FC_ALLOC_WRONG, 2, 0.5)
    assert v._fc_output(demand) == [10.0, 5.5, 12.0, 13.0, 14.0, 15.0]
    v.inject_fault(FaultKind.FC_OUTPUT_SATURATED, 4, 1.0)
    assert v._fc_output(demand)[3] == v.ctrl.thrust_max and v._fc_output(demand)[:3] == demand[:3]
    v.inject_fault(FaultKind.FC_OUTPUT_INVERTED, 0, 0.0)
    inv = v._fc_output(demand)
    assert sum(inv) == pytest.approx(sum(demand))  # the collective is kept, the differential turned over
    assert [a - 12.5 for a in inv] == pytest.approx([12.5 - d for d in demand])
    v.inject_fault(FaultKind.FC_OUTPUT_FROZEN, 0, 0.0)
    held = v._fc_output(demand)
    assert held == demand and v._fc_output([0.0] * 6) == demand  # the first output after the fault, kept
    assert demand == [10.0, 11.0, 12.0, 13.0, 14.0, 15.0]  # the controller's own list is not changed


def test_the_standby_flight_computer_leaves_an_fc_fault_behind() -> None:
    v = hovering(seed=2)
    v.inject_fault(FaultKind.FC_OUTPUT_INVERTED, 0, 0.0)
    v.inject_fault(FaultKind.RADIO_LOSS, 0, 0.3)
    assert v.fc_channel == 0 and len(v.state.faults) == 2
    v.switch_flight_computer()
    assert v.state.faults == ("radio_loss:0.30",)  # the snapshot of this step already says so
    v.step()
    assert v.fc_channel == 1 and v._fc_fault is None and v.state.faults == ("radio_loss:0.30",)
    v.advance(3.0)
    assert not v.state.crashed and abs(-v.state.pos_ned[2] - 10.0) < 1.0


def test_cutting_an_esc_stops_a_stuck_motor() -> None:
    v = hovering(seed=2)
    v.inject_fault(FaultKind.MOTOR_STUCK, 3, 0.8)
    v.advance(0.5)
    assert v.motors.rpm[2] > 0.6 * v.motors.params.rpm_max
    v.cut_motor_power(3)
    assert v.esc_cut == 1 << 2
    v.advance(1.0)
    assert v.motors.rpm[2] < 0.05 * v.motors.params.rpm_max
    for bad in (0, MOTORS + 1):
        with pytest.raises(ValueError):
            v.cut_motor_power(bad)
    assert v.esc_cut == 1 << 2


def test_faults_show_in_state_and_clear() -> None:
    v = hovering()
    v.inject_fault(FaultKind.RADIO_LOSS, magnitude=1.0)
    v.inject_fault(FaultKind.BATTERY_SAG, magnitude=0.2)
    v.inject_fault(FaultKind.GNSS_DEGRADE, magnitude=6.0)
    v0 = v.state.battery.voltage_v
    v.advance(12.0)
    st = v.state
    assert st.radio.loss == 1.0
    assert st.gnss.hdop == pytest.approx(6.0) and st.gnss.eph_m > 3.0
    assert st.battery.voltage_v < v0 - 1.0
    assert len(st.faults) == 3
    v.inject_fault(FaultKind.CLEAR)
    v.advance(15.0)
    st = v.state
    assert st.faults == () and st.radio.loss < 0.01 and st.gnss.hdop == pytest.approx(0.8)
