"""The vehicle facade (sim_bridge.vehicle) through the VehicleAPI: modes, missions, offboard, limits, refusals."""

from __future__ import annotations

import math

import pytest

from sim_bridge.api import (
    Allocation,
    CommandRefused,
    FlightMode,
    MissionItem,
    VehicleAPI,
    VehicleState,
)
from sim_bridge.vehicle import Vehicle
from sim_bridge.vehicle_params import PARAM_SPECS
from swarm_proto.faults import FaultKind


def hovering(seed: int = 0, alt: float = 10.0) -> Vehicle:
    v = Vehicle(seed=seed)
    v.arm()
    v.takeoff(alt)
    v.advance(12.0)
    return v


def horiz_err(st: VehicleState, n: float, e: float, estimate: bool = True) -> float:
    p = st.pos_est_ned if estimate else st.pos_ned
    return math.hypot(p[0] - n, p[1] - e)


def run_until(v: Vehicle, cond, timeout_s: float) -> float:
    """Step until cond(state) holds; returns the simulated seconds it took (fails on timeout)."""
    t0 = v.state.t
    while not cond(v.state):
        assert v.state.t - t0 < timeout_s, f"timed out after {timeout_s} s in {v.state.mode}"
        v.advance(0.1)
    return v.state.t - t0


def test_vehicle_implements_the_api() -> None:
    v: VehicleAPI = Vehicle()
    assert v.dt == pytest.approx(1 / 250)
    for name in VehicleAPI.__dict__:
        if not name.startswith("_"):
            assert hasattr(v, name), name


def test_takeoff_to_10m_and_hold() -> None:
    v = Vehicle()
    v.arm()
    v.takeoff()  # MIS_TAKEOFF_ALT = 10
    assert v.state.mode is FlightMode.AUTO_TAKEOFF
    took = run_until(v, lambda s: s.mode is FlightMode.AUTO_LOITER, 15.0)
    assert 5.0 < took < 10.0  # climbs at MPC_TKO_SPEED 1.5 m/s
    assert not v.state.landed
    v.advance(2.0)  # takeoff completes 0.8 m below the target, like PX4; let it settle
    worst = 0.0
    for _ in range(50):
        v.advance(0.1)
        worst = max(worst, abs(-v.state.pos_est_ned[2] - 10.0))
    assert worst < 0.5


def test_start_airborne_hovers_in_offboard_without_a_take_off() -> None:
    v = Vehicle(seed=3)
    v.start_airborne(20.0)
    s = v.state
    assert s.armed and not s.landed and s.mode is FlightMode.OFFBOARD and -s.pos_ned[2] == pytest.approx(20.0, abs=0.01)
    worst = 0.0
    for k in range(int(3.0 / v.dt)):
        if k % 12 == 0:  # the offboard stream, ~20 Hz
            v.set_position_setpoint(0.0, 0.0, -20.0)
        v.step()
        if k * v.dt > 1.5:  # rotors spun up, settled
            worst = max(worst, abs(-v.state.pos_ned[2] - 20.0))
    s = v.state
    assert s.mode is FlightMode.OFFBOARD and s.armed and not s.landed and not s.crashed
    assert worst < 0.5 and math.hypot(s.pos_ned[0], s.pos_ned[1]) < 0.5 and max(map(abs, s.euler[:2])) < 0.05
    with pytest.raises(RuntimeError, match="before the first step"):
        v.start_airborne(20.0)


def test_reposition_50m_reaches_and_holds_within_1m() -> None:
    v = hovering()
    v.reposition(50.0, 0.0, 10.0)
    took = run_until(v, lambda s: horiz_err(s, 50.0, 0.0) < 1.0 and abs(s.vel_ned[0]) < 0.5, 30.0)
    assert took < 20.0  # 5 m/s cruise
    worst_est = worst_true = 0.0
    for _ in range(100):  # hold for 10 s
        v.advance(0.1)
        worst_est = max(worst_est, horiz_err(v.state, 50.0, 0.0))
        worst_true = max(worst_true, horiz_err(v.state, 50.0, 0.0, estimate=False))
    assert worst_est < 1.0
    assert worst_true < 1.5  # truth differs from the estimate by the GNSS error
    assert abs(-v.state.pos_est_ned[2] - 10.0) < 0.5


def test_mission_of_four_waypoints_is_flown_in_order() -> None:
    v = Vehicle()
    wps = [(20.0, 0.0, 10.0), (20.0, 20.0, 12.0), (0.0, 20.0, 12.0), (0.0, 0.0, 10.0)]
    v.set_mission([MissionItem(i, 16, n, e, a) for i, (n, e, a) in enumerate(wps)])
    v.set_mode(FlightMode.AUTO_MISSION)
    v.arm()
    reached_order: list[int] = []
    while not v.state.mission_finished:
        assert v.state.t < 80.0
        v.advance(0.1)
        st = v.state
        if st.mission_reached >= 0 and (not reached_order or reached_order[-1] != st.mission_reached):
            reached_order.append(st.mission_reached)
            n, e, a = wps[st.mission_reached]
            assert horiz_err(st, n, e) < 1.5 and abs(-st.pos_est_ned[2] - a) < 1.0
    assert reached_order == [0, 1, 2, 3]
    st = v.state
    assert st.mission_current == 3 and st.mission_count == 4 and st.mode is FlightMode.AUTO_MISSION
    v.advance(3.0)  # then loiters at the last waypoint
    assert horiz_err(v.state, 0.0, 0.0) < 1.0


def test_mission_progress_uses_item_seqs_with_gaps_and_jumps() -> None:
    """The shim drops DO_* items and keeps the original seqs: progress is reported in those seqs."""
    v = hovering()
    v.set_mission([MissionItem(1, 16, 10.0, 0.0, 10.0), MissionItem(3, 16, 10.0, 10.0, 10.0),
                   MissionItem(4, 16, 0.0, 10.0, 10.0)])  # fmt: skip
    v.set_mode(FlightMode.AUTO_MISSION)
    assert v.state.mission_current == 1
    run_until(v, lambda s: s.mission_reached == 1, 20.0)
    assert v.state.mission_current == 3
    v.set_mission_current(2)  # a skipped DO_* seq: continue with the next NAV item
    assert v.state.mission_current == 3
    v.set_mission_current(4)
    run_until(v, lambda s: s.mission_finished, 30.0)
    assert v.state.mission_reached == 4 and horiz_err(v.state, 0.0, 10.0) < 1.5
    with pytest.raises(ValueError):
        v.set_mission_current(9)
    v.set_mission([])  # clear
    assert v.state.mission_count == 0 and v.state.mode is FlightMode.AUTO_LOITER


def test_clearing_the_mission_while_flying_it_holds() -> None:
    v = hovering()
    v.set_mission([MissionItem(0, 16, 30.0, 0.0, 10.0)])
    v.set_mode(FlightMode.AUTO_MISSION)
    v.advance(3.0)
    v.set_mission([])
    assert v.state.mode is FlightMode.AUTO_LOITER
    with pytest.raises(CommandRefused):
        v.set_mode(FlightMode.AUTO_MISSION)
    n_stop = v.state.pos_ned[0]
    v.advance(5.0)
    assert abs(v.state.pos_ned[0] - n_stop) < 4.0 and v.state.pos_ned[0] < 25.0


def test_mission_with_land_item_lands_and_disarms() -> None:
    v = hovering()
    v.set_mission([MissionItem(0, 16, 10.0, 0.0, 10.0), MissionItem(1, 21, 10.0, 5.0, 0.0)])
    v.set_mode(FlightMode.AUTO_MISSION)
    run_until(v, lambda s: not s.armed, 40.0)
    st = v.state
    assert st.landed and st.mission_finished and st.mission_reached == 1
    assert horiz_err(st, 10.0, 5.0) < 1.0


def test_rtl_returns_lands_and_disarms() -> None:
    v = hovering()
    v.reposition(30.0, -20.0, 10.0)
    v.advance(15.0)
    v.return_to_launch()  # RTL_RETURN_ALT = 30 m: climbs first
    max_alt = 0.0
    while v.state.armed:
        assert v.state.t < 120.0
        v.advance(0.1)
        max_alt = max(max_alt, -v.state.pos_ned[2])
    st = v.state
    assert max_alt == pytest.approx(30.0, abs=1.5)
    assert st.landed and not st.crashed
    assert horiz_err(st, 0.0, 0.0) < 1.0
    assert abs(st.pos_ned[2]) < 0.05


def test_rtl_with_explicit_altitude_and_land_in_place() -> None:
    v = hovering()
    v.reposition(40.0, 0.0, 10.0)
    v.advance(12.0)
    v.return_to_launch(12.0)
    v.advance(4.0)
    st = v.state
    assert st.mode is FlightMode.AUTO_RTL
    assert -st.pos_est_ned[2] == pytest.approx(12.0, abs=0.8)
    assert st.vel_ned[0] < -2.0  # on its way home
    v.land()  # land where it is now, not at home
    run_until(v, lambda s: not s.armed, 30.0)
    st = v.state
    assert st.landed and st.mode is FlightMode.AUTO_LAND
    assert 15.0 < st.pos_ned[0] < 40.0


def test_offboard_velocity_then_stream_loss_holds() -> None:
    v = hovering()
    with pytest.raises(CommandRefused):
        v.set_mode(FlightMode.OFFBOARD)  # no setpoints yet
    v.set_velocity_setpoint(2.0, 0.0, 0.0)
    v.set_mode(FlightMode.OFFBOARD)
    n0 = v.state.pos_ned[0]
    for _ in range(100):  # 5 s of a 20 Hz stream
        v.set_velocity_setpoint(2.0, 0.0, 0.0)
        v.advance(0.05)
    st = v.state
    assert st.mode is FlightMode.OFFBOARD
    assert st.vel_ned[0] == pytest.approx(2.0, abs=0.2)
    assert st.pos_ned[0] - n0 == pytest.approx(9.0, abs=1.5)
    v.advance(1.0)  # stream stops: hold after COM_OF_LOSS_T
    assert v.state.mode is FlightMode.AUTO_LOITER
    v.advance(4.0)
    assert abs(v.state.vel_ned[0]) < 0.3
    assert any("Offboard" in text for _, text in v.drain_messages())


def test_offboard_position_setpoint() -> None:
    v = hovering()
    v.set_position_setpoint(5.0, 5.0, -15.0, yaw=math.radians(90))
    v.set_mode(FlightMode.OFFBOARD)
    for _ in range(200):
        v.set_position_setpoint(5.0, 5.0, -15.0, yaw=math.radians(90))
        v.advance(0.05)
    st = v.state
    assert horiz_err(st, 5.0, 5.0) < 0.5 and st.pos_est_ned[2] == pytest.approx(-15.0, abs=0.3)
    assert st.euler[2] == pytest.approx(math.radians(90), abs=math.radians(3))


def test_velocity_limit_caps_speed() -> None:
    v = hovering()
    v.set_velocity_limit(2.0)
    v.reposition(40.0, 0.0, 10.0)
    vmax = 0.0
    for _ in range(100):
        v.advance(0.1)
        vmax = max(vmax, math.hypot(v.state.vel_ned[0], v.state.vel_ned[1]))
    assert vmax < 2.3 and v.state.velocity_limit == 2.0
    v.set_velocity_limit(None)
    v.advance(4.0)
    assert math.hypot(*v.state.vel_ned[:2]) > 3.0


def test_lowered_velocity_limit_brakes_gently() -> None:
    """V_SAFE imposed at cruise speed: brake at ~1 m/s^2 (a few degrees), not at the tilt limit."""
    v = hovering()
    v.reposition(200.0, 0.0, 10.0)
    v.advance(15.0)
    assert v.state.vel_ned[0] > 4.5
    v.set_velocity_limit(2.0)
    max_pitch = 0.0
    for _ in range(40):
        v.advance(0.1)
        max_pitch = max(max_pitch, math.degrees(v.state.euler[1]))
    assert max_pitch < 8.0
    assert v.state.vel_ned[0] == pytest.approx(2.0, abs=0.2)


def test_offboard_velocity_step_under_supervision_is_slewed() -> None:
    """The FMU clamps SCM setpoints to V_SAFE: the step 5.7 -> 2 m/s must not become a hard stop."""
    v = hovering()
    v.set_velocity_setpoint(5.7, 0.0, 0.0)
    v.set_mode(FlightMode.OFFBOARD)
    for _ in range(160):
        v.set_velocity_setpoint(5.7, 0.0, 0.0)
        v.advance(0.05)
    v.set_velocity_limit(2.0)
    max_tilt = 0.0
    for _ in range(160):  # 3.7 s of slew at 1 m/s^2, then the integrator unwinds the drag trim
        v.set_velocity_setpoint(2.0, 0.0, 0.0)
        v.advance(0.05)
        max_tilt = max(max_tilt, math.degrees(abs(v.state.euler[1])))
    assert max_tilt < 8.0
    assert v.state.vel_ned[0] == pytest.approx(2.0, abs=0.2)


@pytest.mark.parametrize("quad", [False, True])
def test_velocity_cap_5_to_2_mid_flight_keeps_tilt_under_30(quad: bool) -> None:
    """The FMU's V_SAFE cap arriving at cruise, with or without the motor fault and hex-to-quad."""
    v = hovering()
    v.set_velocity_setpoint(5.0, 0.0, 0.0)
    v.set_mode(FlightMode.OFFBOARD)
    max_tilt = 0.0
    for _ in range(120):
        v.set_velocity_setpoint(5.0, 0.0, 0.0)
        v.advance(0.05)
        max_tilt = max(max_tilt, _tilt(v.state))
    if quad:
        v.inject_fault(FaultKind.MOTOR_EFFICIENCY, instance=5, magnitude=0.4)
        v.advance(0.02)
        v.set_allocation(Allocation.HEX_TO_QUAD, failed_motor=5)
    v.set_velocity_limit(2.0)
    cap_tilt = 0.0
    for _ in range(120):
        v.set_velocity_setpoint(2.0 if quad else 5.0, 0.0, 0.0)  # clamped upstream, or not
        for _ in range(12):
            v.step()
            cap_tilt = max(cap_tilt, _tilt(v.state))
    print(f"\nV cap 5 -> 2 m/s, quad={quad}: max tilt {max_tilt:.1f} deg accelerating, {cap_tilt:.1f} deg capped")
    assert max_tilt < 30.0  # the 0 -> 5 m/s step runs into MPC_TILTMAX_AIR (28 deg)
    assert cap_tilt < 10.0  # the cap itself is a gentle 1 m/s^2 deceleration
    assert math.hypot(*v.state.vel_ned[:2]) == pytest.approx(2.0, abs=0.25)
    assert not v.state.crashed


def _tilt(st: VehicleState) -> float:
    return math.degrees(math.acos(math.cos(st.euler[0]) * math.cos(st.euler[1])))


def test_tilt_limit_holds_in_a_hard_descending_turn() -> None:
    """Lift-relative tilt limit: reversing at 8 m/s while descending stays at MPC_TILTMAX_AIR."""
    v = hovering(alt=30.0)
    v.advance(8.0)
    v.set_velocity_setpoint(8.0, 0.0, 0.0)
    v.set_mode(FlightMode.OFFBOARD)
    for _ in range(120):
        v.set_velocity_setpoint(8.0, 0.0, 0.0)
        v.advance(0.05)
    max_tilt = 0.0
    for _ in range(100):
        v.set_velocity_setpoint(-8.0, 0.0, 1.5)
        for _ in range(12):
            v.step()
            max_tilt = max(max_tilt, _tilt(v.state))
    assert max_tilt < v.get_params()["MPC_TILTMAX_AIR"] + 2.0


def test_bad_commands_are_refused_and_vehicle_keeps_flying() -> None:
    v = Vehicle()
    with pytest.raises(CommandRefused):
        v.takeoff()  # disarmed
    with pytest.raises(CommandRefused):
        v.land()
    with pytest.raises(CommandRefused):
        v.set_mode(FlightMode.AUTO_MISSION)  # no mission
    with pytest.raises(CommandRefused):
        v.set_mode(FlightMode.POSCTL)  # no RC
    v.arm()
    v.takeoff()
    v.advance(12.0)
    with pytest.raises(ValueError):
        v.takeoff(-3.0)
    with pytest.raises(ValueError):
        v.reposition(float("nan"), 0.0, 10.0)
    with pytest.raises(ValueError):
        v.reposition(1e6, 0.0, 10.0)
    with pytest.raises(ValueError):
        v.set_param("MPC_XY_VEL_MAX", 1000.0)
    with pytest.raises(ValueError):
        v.set_param("NO_SUCH_PARAM", 1.0)
    with pytest.raises(ValueError):
        v.set_allocation(Allocation.HEX_TO_QUAD)  # which motor?
    with pytest.raises(ValueError):
        v.set_velocity_setpoint(100.0, 0.0, 0.0)
    with pytest.raises(ValueError):
        v.inject_fault(FaultKind.MOTOR_EFFICIENCY, instance=9, magnitude=0.4)
    with pytest.raises(ValueError):
        v.set_mission([MissionItem(3, 16, 0, 0, 10), MissionItem(1, 16, 0, 0, 10)])  # seqs must increase
    with pytest.raises(ValueError):
        v.set_velocity_limit(-1.0)
    with pytest.raises(ValueError):
        v.set_mode("AUTO_RTL")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        v.inject_fault("motor_off", 1)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        v.set_wind(100.0, 0.0)
    with pytest.raises(CommandRefused):
        v.disarm()  # in the air
    v.advance(3.0)
    st = v.state
    assert st.armed and not st.landed and st.mode is FlightMode.AUTO_LOITER
    assert abs(-st.pos_est_ned[2] - 10.0) < 0.5 and horiz_err(st, 0.0, 0.0) < 1.0


def test_arm_refused_when_crashed_or_without_fix() -> None:
    v = Vehicle()
    v.inject_fault(FaultKind.GNSS_OFF)
    v.advance(0.2)
    with pytest.raises(CommandRefused, match="GNSS"):
        v.arm()
    v.inject_fault(FaultKind.CLEAR, instance=8)
    v.advance(0.2)
    v.arm()
    v.takeoff(10.0)
    v.advance(10.0)
    v.disarm(force=True)
    v.advance(4.0)
    assert v.state.crashed
    with pytest.raises(CommandRefused) as exc:
        v.arm()
    assert not exc.value.temporarily


def test_auto_disarm_when_armed_but_never_taking_off() -> None:
    v = Vehicle(params={"COM_DISARM_PRFLT": 3.0})
    v.arm()
    v.advance(2.0)
    assert v.state.armed and v.state.motors.rpm_meas[0] > 500.0  # idling
    v.advance(1.5)
    assert not v.state.armed


def test_params_round_trip_and_affect_the_model() -> None:
    v = Vehicle(params={"MIS_TAKEOFF_ALT": 6.0})
    p = v.get_params()
    assert set(PARAM_SPECS) <= set(p) and p["MIS_TAKEOFF_ALT"] == 6.0
    v.set_param("SIM_MOTOR_TAU", 0.1)
    assert v.motors.params.tau_s == 0.1
    v.arm()
    v.takeoff()
    run_until(v, lambda s: s.mode is FlightMode.AUTO_LOITER, 15.0)
    assert -v.state.pos_est_ned[2] == pytest.approx(6.0, abs=0.8)
    with pytest.raises(ValueError):
        Vehicle(params={"MIS_TAKEOFF_ALT": -1.0})
