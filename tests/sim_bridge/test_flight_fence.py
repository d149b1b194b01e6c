"""The flight core's own geofence (PX4 GF_ACTION / GF_MAX_HOR_DIST / GF_MAX_VER_DIST): the pure rule, then
the real vehicle behind the autopilot, configured and flown over MAVLink (in-process link, simulated time)."""

from __future__ import annotations

import math

import pytest
from autopilot_harness import NAN, Harness
from pymavlink.dialects.v20 import common as mavlink2

from sim_bridge.api import FlightMode
from sim_bridge.flight_fence import CBRK_FLIGHTTERM_ENGAGED, GfAction, breach, respond
from sim_bridge.vehicle import Vehicle

M = mavlink2
_VEL_ONLY = 0b0000_1111_1100_0111  # SET_POSITION_TARGET_LOCAL_NED: velocity only


# ------------------------------------------------------------------------------------------ the rule
def test_breach_is_outside_the_cylinder_and_off_at_zero() -> None:
    assert breach(30.0, 40.0, 10.0, 49.0, 0.0) == "max distance 49 m exceeded"
    assert breach(30.0, 40.0, 10.0, 51.0, 0.0) is None
    assert breach(0.0, 0.0, 21.0, 0.0, 20.0) == "max altitude 20 m exceeded"
    assert breach(1e4, 1e4, 1e3, 0.0, 0.0) is None  # both limits off


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_position_that_is_not_finite_is_a_breach(bad: float) -> None:
    assert breach(bad, 0.0, 5.0, 100.0, 0.0) == "position not finite"
    assert breach(0.0, 0.0, bad, 0.0, 0.0) == "position not finite"  # even with the fence off


def test_response_warns_once_and_holds_the_action_while_outside() -> None:
    first = respond("x", False, GfAction.RTL, FlightMode.OFFBOARD, CBRK_FLIGHTTERM_ENGAGED)
    assert first.mode is FlightMode.AUTO_RTL and first.texts == ("Geofence: x",)
    again = respond("x", True, GfAction.RTL, FlightMode.OFFBOARD, CBRK_FLIGHTTERM_ENGAGED)  # re-entered offboard
    assert again.mode is FlightMode.AUTO_RTL and again.texts == ()
    assert respond(None, True, GfAction.RTL, FlightMode.OFFBOARD, CBRK_FLIGHTTERM_ENGAGED).mode is None
    assert respond("x", False, GfAction.NONE, FlightMode.OFFBOARD, CBRK_FLIGHTTERM_ENGAGED).texts == ()
    warn = respond("x", False, GfAction.WARN, FlightMode.OFFBOARD, CBRK_FLIGHTTERM_ENGAGED)
    assert warn.mode is None and warn.texts == ("Geofence: x",)


def test_an_outranking_mode_is_left_alone() -> None:
    """An FMU-imposed LAND is never turned into a hold or a return by the fence."""
    for action in (GfAction.LOITER, GfAction.RTL, GfAction.LAND):
        r = respond("x", False, action, FlightMode.AUTO_LAND, CBRK_FLIGHTTERM_ENGAGED)
        assert r.mode is None and r.texts  # still warned
    assert respond("x", False, GfAction.LOITER, FlightMode.AUTO_RTL, CBRK_FLIGHTTERM_ENGAGED).mode is None
    assert respond("x", False, GfAction.LAND, FlightMode.AUTO_RTL, CBRK_FLIGHTTERM_ENGAGED).mode is FlightMode.AUTO_LAND


def test_termination_needs_the_circuit_breaker_released() -> None:
    engaged = respond("x", False, GfAction.TERMINATE, FlightMode.OFFBOARD, CBRK_FLIGHTTERM_ENGAGED)
    assert not engaged.terminate and engaged.mode is FlightMode.AUTO_LAND
    assert engaged.texts == ("Geofence: x", "Geofence: termination disabled, landing")
    released = respond("x", False, GfAction.TERMINATE, FlightMode.OFFBOARD, 0.0)
    assert released.terminate and released.texts == ("Geofence: x", "Geofence: flight termination")


def test_parameters_are_px4_ints_in_range() -> None:
    v = Vehicle()
    assert v.param("GF_ACTION") == 1.0 and v.param("GF_MAX_HOR_DIST") == 0.0  # PX4 defaults: warn, off
    for bad in (2.5, 6.0, -1.0, math.nan):
        with pytest.raises(ValueError, match="GF_ACTION"):
            v.set_param("GF_ACTION", bad)
    with pytest.raises(ValueError, match="GF_MAX_HOR_DIST"):
        v.set_param("GF_MAX_HOR_DIST", -5.0)


# --------------------------------------------------------------------- the vehicle, over MAVLink
def _offboard_north(h: Harness, speed: float, seconds: float, until: object = None) -> None:
    """Stream velocity setpoints north at 20 Hz (as a companion would) for `seconds`, entering OFFBOARD."""
    sp = h.mav.set_position_target_local_ned_encode(0, h.sysid, 1, M.MAV_FRAME_LOCAL_NED, _VEL_ONLY,
                                                    0, 0, 0, speed, 0, 0, 0, 0, 0, 0, 0)
    h.send(sp)
    h.run(0.05)
    assert h.command(M.MAV_CMD_DO_SET_MODE, 129, 6, 0).result == M.MAV_RESULT_ACCEPTED  # PX4 OFFBOARD
    for _ in range(int(seconds * 20)):
        h.send(sp)
        h.run(0.05)
        if h.vehicle.state.mode is not FlightMode.OFFBOARD and callable(until) and until():
            break
    h.run(0.2)  # the autopilot's STATUSTEXT goes out on its next transmit tick


def _configure(h: Harness, action: GfAction, hor: float = 0.0, ver: float = 0.0) -> None:
    assert h.set_param("GF_ACTION", int(action), int32=True) is not None
    assert h.set_param("GF_MAX_HOR_DIST", hor).param_value == pytest.approx(hor)
    assert h.set_param("GF_MAX_VER_DIST", ver).param_value == pytest.approx(ver)
    h.inbox.clear()


def test_return_action_brings_a_vehicle_flown_out_by_offboard_home() -> None:
    h = Harness()
    _configure(h, GfAction.RTL, hor=25.0)
    h.fly_to(10.0)
    _offboard_north(h, 5.0, 20.0, until=lambda: True)
    st = h.vehicle.state
    assert st.mode is FlightMode.AUTO_RTL
    assert "Geofence: max distance 25 m exceeded" in h.texts()
    assert h.wait("HEARTBEAT", lambda m: m.custom_mode == FlightMode.AUTO_RTL.custom_mode) is not None
    # the breach is noticed within one guidance step of crossing 25 m (plus the braking distance)
    assert 25.0 < st.pos_ned[0] < 25.0 + 5.0 * 1.0
    assert h.run(120.0, lambda: not h.vehicle.state.armed)
    end = h.vehicle.state
    assert end.landed and math.hypot(end.pos_ned[0], end.pos_ned[1]) < 1.5


def test_hold_action_is_held_while_outside_and_a_reposition_brings_it_back() -> None:
    h = Harness()
    _configure(h, GfAction.LOITER, hor=20.0)
    h.fly_to(10.0)
    _offboard_north(h, 4.0, 15.0, until=lambda: True)
    assert h.vehicle.state.mode is FlightMode.AUTO_LOITER
    h.run(3.0)
    out = h.vehicle.state.pos_ned[0]
    assert 20.0 < out < 25.0  # held where it crossed, not carried on
    # the companion re-enters offboard and pushes on: the flight core takes it back at once
    _offboard_north(h, 4.0, 2.0, until=lambda: True)
    assert h.vehicle.state.mode is FlightMode.AUTO_LOITER and h.vehicle.state.pos_ned[0] < out + 2.0
    assert sum(t.startswith("Geofence:") for t in h.texts()) == 1  # one warning per breach
    st = h.vehicle.state
    ack = h.command_int(M.MAV_CMD_DO_REPOSITION, M.MAV_FRAME_GLOBAL, (-1, 1, 0, NAN),
                        round((st.home.lat_deg + 5.0 / 111_200.0) * 1e7), round(st.home.lon_deg * 1e7),
                        st.home.alt_amsl_m + 10.0)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    assert h.run(20.0, lambda: abs(h.vehicle.state.pos_ned[0] - 5.0) < 0.5)
    assert h.vehicle.state.mode is FlightMode.AUTO_LOITER


def test_vertical_limit_lands() -> None:
    h = Harness()
    _configure(h, GfAction.LAND, ver=12.0)
    h.fly_to(10.0)
    st = h.vehicle.state
    h.command_int(M.MAV_CMD_DO_REPOSITION, M.MAV_FRAME_GLOBAL, (-1, 1, 0, NAN),
                  round(st.home.lat_deg * 1e7), round(st.home.lon_deg * 1e7), st.home.alt_amsl_m + 20.0)
    assert h.run(20.0, lambda: h.vehicle.state.mode is FlightMode.AUTO_LAND)
    assert 12.0 < h.alt() < 13.5
    h.run(0.2)
    assert any("max altitude 12 m" in t for t in h.texts())
    assert h.run(60.0, lambda: not h.vehicle.state.armed)


def test_terminate_action_kills_the_motors_only_with_the_breaker_released() -> None:
    h = Harness()
    _configure(h, GfAction.TERMINATE, hor=15.0)
    h.fly_to(5.0)
    _offboard_north(h, 4.0, 10.0, until=lambda: True)
    assert h.vehicle.state.mode is FlightMode.AUTO_LAND and h.vehicle.state.armed  # breaker engaged: lands
    assert any("termination disabled" in t for t in h.texts())

    h2 = Harness()
    _configure(h2, GfAction.TERMINATE, hor=15.0)
    assert h2.set_param("CBRK_FLIGHTTERM", 0, int32=True).param_value == 0.0
    h2.fly_to(5.0)
    _offboard_north(h2, 4.0, 10.0, until=lambda: not h2.vehicle.state.armed)
    assert not h2.vehicle.state.armed
    assert any("flight termination" in t for t in h2.texts())


def test_fence_off_by_default_lets_the_vehicle_fly_far() -> None:
    h = Harness()
    h.fly_to(10.0)
    _offboard_north(h, 8.0, 10.0)
    st = h.vehicle.state
    assert st.mode is FlightMode.OFFBOARD and st.pos_ned[0] > 60.0
