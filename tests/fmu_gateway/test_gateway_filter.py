"""The fail-closed rules of the Lock and Filter gateway, one by one, over signed in-memory links.

The autopilot side is a bare signed endpoint (what reaches it is what the gateway forwarded); the
Safety Monitor is the fake view of test_gateway. End-to-end probes: test_gateway_breakout.py.
"""

from __future__ import annotations

import math
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as M
from test_gateway import AP_KEY, HOME, KEY, SCM_COMP, SYS, Setup, _pos_sp, _vel_sp

from fmu_gateway.gateway import (
    DENY_RULES,
    FMU_COMPID,
    GW_V_MAX,
    POSE_MAX_AGE_S,
    Context,
    LockFilterGateway,
    Pose,
    check_mission_item,
    resign_frame,
)
from fmu_gateway.geofence import Geofence
from sitl_core.links import memory_pair
from sitl_core.mav import MavEndpoint, signing_timestamp
from swarm_proto.supervision import Action, Supervision

NAN = math.nan


def _denied(s: Setup, msg: Any) -> list[str]:
    """Send; assert nothing reached the autopilot; return the SCM's "FMU denied" texts."""
    assert s.to_ap(msg) == []
    return [m.text for m in s.scm_inbox() if m.get_type() == "STATUSTEXT" and m.text.startswith("FMU denied")]


def _long(s: Setup, cmd: int, *p: float) -> Any:
    ps = list(p) + [0.0] * (7 - len(p))
    return s.scm.mav.command_long_encode(SYS, 1, cmd, 0, *ps)


def test_keys_both_and_different_or_neither() -> None:
    a, b = memory_pair()
    view = Setup().view
    with pytest.raises(ValueError, match="both"):
        LockFilterGateway(0, a, b, view, key=KEY)
    with pytest.raises(ValueError, match="both"):
        LockFilterGateway(0, a, b, view, ap_key=AP_KEY)
    with pytest.raises(ValueError, match="differ"):
        LockFilterGateway(0, a, b, view, key=KEY, ap_key=KEY)
    LockFilterGateway(0, a, b, view)  # unsigned both ways: tests only


def test_the_scm_key_does_not_open_the_autopilot_hop() -> None:
    s = Setup()
    forged = MavEndpoint(s.gw.ap.link, SYS, SCM_COMP, key=KEY, clock=lambda: s.clock_t)  # the SCM on the autopilot's wire
    forged.send(_vel_sp(forged, 1.0))
    s.step()
    assert s.ap.recv() == [] and s.ap.counters.rejected_bad_signature == 1
    (fwd,) = s.to_ap(_vel_sp(s.scm, 1.0))  # the same through the gateway: re-signed under the autopilot key
    assert fwd.vx == pytest.approx(1.0) and fwd.get_msgbuf()[-13] == 7


@pytest.mark.parametrize("make", [
    lambda m: m.set_attitude_target_encode(0, SYS, 1, 0, [1, 0, 0, 0], 0, 0, 0, 0.9),
    lambda m: m.manual_control_encode(SYS, 1000, 0, 500, 0, 0),
    lambda m: m.file_transfer_protocol_encode(0, SYS, 1, [0] * 251),
    lambda m: m.statustext_encode(M.MAV_SEVERITY_INFO, b"FMU H=NNN none"),
    lambda m: m.rc_channels_override_encode(SYS, 1, *[1500] * 8),
    lambda m: m.param_ext_set_encode(SYS, 1, b"SYS_FAILURE_EN", b"1", M.MAV_PARAM_EXT_TYPE_REAL32),
    lambda m: m.mission_item_encode(SYS, 1, 0, 6, 16, 0, 1, 0, 0, 0, 0, 47.4, 8.5, 20, 0),
])
def test_what_is_not_on_the_allow_list_is_denied_and_counted(make: Any) -> None:
    s = Setup()
    msg = make(s.scm.mav)
    texts = _denied(s, msg)
    assert texts and "not allowed" in texts[0]
    sec = s.gw.security()
    assert sec["denied_commands"] == 1 and sec["denied_not_allowed"] == 1


@pytest.mark.parametrize("cmd", [M.MAV_CMD_DO_FLIGHTTERMINATION, M.MAV_CMD_INJECT_FAILURE, M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN,
                                 M.MAV_CMD_DO_SET_PARAMETER, M.MAV_CMD_DO_SET_HOME, M.MAV_CMD_DO_CHANGE_SPEED,
                                 M.MAV_CMD_NAV_WAYPOINT, 31000, 0])
def test_commands_off_the_list_get_a_denied_ack(cmd: int) -> None:
    s = Setup()
    for kind in ("long", "int"):
        msg = _long(s, cmd, 1) if kind == "long" else s.scm.mav.command_int_encode(SYS, 1, 0, cmd, 0, 0, 1, 0, 0, 0, 0, 0, 0)
        assert s.to_ap(msg) == []
        (ack,) = [m for m in s.scm_inbox() if m.get_type() == "COMMAND_ACK"]
        assert (ack.command, ack.result, ack.target_component) == (cmd, M.MAV_RESULT_DENIED, SCM_COMP)
    assert s.gw.security()["denied_commands"] == 2


@pytest.mark.parametrize("src", [(SYS, 1), (SYS, FMU_COMPID), (SYS, 0), (2, SCM_COMP)])
def test_the_scm_cannot_speak_for_anyone_else(src: tuple[int, int]) -> None:
    s = Setup()
    liar = MavEndpoint(s.scm_raw, src[0], src[1], key=KEY, clock=lambda: s.clock_t)
    liar.send(liar.mav.statustext_encode(M.MAV_SEVERITY_CRITICAL, b"FMU H=FFF LAND"))
    liar.send(liar.mav.heartbeat_encode(M.MAV_TYPE_GENERIC, 8, 0, 0, 4))
    s.step()
    assert s.ap.recv() == []
    assert s.gw.security()["denied_source"] == 2


def test_frames_addressed_elsewhere_are_denied() -> None:
    s = Setup()
    other = s.scm.mav.set_position_target_local_ned_encode(0, 7, 1, 1, 0b110111111000, 10, 10, -20, 0, 0, 0, 0, 0, 0, 0, 0)
    gimbal = s.scm.mav.command_long_encode(SYS, 154, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0)
    for msg in (other, gimbal):
        assert s.to_ap(msg) == []
    assert s.gw.security()["denied_target"] == 2


def test_a_signed_frame_of_another_dialect_is_refused_as_undecodable() -> None:
    s = Setup()
    frame = bytearray(s.scm.send(s.scm.mav.heartbeat_encode(2, 12, 0, 0, 4)))
    s.step()
    s.ap.recv()
    frame[7:10] = (60123).to_bytes(3, "little")  # not a common.xml message (a swarm-dialect id)
    s.scm_raw.send(resign_frame(bytes(frame), KEY, 0, signing_timestamp(s.clock_t) + 10))  # genuinely the SCM's
    s.step()
    assert s.ap.recv() == []
    texts = [m.text for m in s.scm_inbox() if m.get_type() == "STATUSTEXT"]
    assert texts == ["FMU denied: message 60123 not in common dialect"]
    assert s.gw.security()["denied_undecodable"] == 1 and s.gw.security()["denied_commands"] == 1
    frame[7:10] = bytes(3)  # a HEARTBEAT again, but its CRC is wrong: never gets that far
    frame[-15] ^= 0xFF
    s.scm_raw.send(resign_frame(bytes(frame), KEY, 0, signing_timestamp(s.clock_t) + 20))
    s.step()
    assert s.ap.recv() == [] and s.gw.security()["denied_undecodable"] == 1
    assert s.gw.security()["rejected_malformed"] == 1


def test_disarm_only_on_the_ground_and_never_forced() -> None:
    s = Setup()
    disarm = _long(s, M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    assert _denied(s, disarm) == ["FMU denied: disarm while airborne"]  # landed state unknown
    s.ap.send(s.ap.mav.extended_sys_state_encode(0, M.MAV_LANDED_STATE_IN_AIR))
    assert _denied(s, disarm) == ["FMU denied: disarm while airborne"]
    s.ap.send(s.ap.mav.extended_sys_state_encode(0, M.MAV_LANDED_STATE_ON_GROUND))
    s.step()
    assert len(s.to_ap(disarm)) == 1
    assert _denied(s, _long(s, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)) == ["FMU denied: forced arm/disarm"]
    assert _denied(s, _long(s, M.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196)) == ["FMU denied: forced arm/disarm"]
    assert len(s.to_ap(_long(s, M.MAV_CMD_COMPONENT_ARM_DISARM, 1))) == 1
    s.clock_t += POSE_MAX_AGE_S + 0.5  # the on-ground report is stale now
    assert _denied(s, disarm) == ["FMU denied: disarm while airborne"]


def test_a_nan_takeoff_altitude_is_the_autopilots_default_which_is_checked() -> None:
    s = Setup()
    nan_takeoff = _long(s, M.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, NAN)
    assert _denied(s, nan_takeoff) == ["FMU denied: takeoff: default altitude unknown"]
    s.clock_t += 1.0
    s.step()  # the gateway asks the autopilot for MIS_TAKEOFF_ALT while it does not know it
    asks = [m for m in s.ap.recv() if m.get_type() == "PARAM_REQUEST_READ"]
    assert asks and asks[0].param_id == "MIS_TAKEOFF_ALT" and asks[0].get_srcComponent() == FMU_COMPID
    s.ap.send(s.ap.mav.param_value_encode(b"MIS_TAKEOFF_ALT", 150.0, M.MAV_PARAM_TYPE_REAL32, 1, 0))
    s.step()
    assert _denied(s, nan_takeoff) == ["FMU denied: takeoff alt 150 m outside fence"]
    s.ap.send(s.ap.mav.param_value_encode(b"MIS_TAKEOFF_ALT", 10.0, M.MAV_PARAM_TYPE_REAL32, 1, 0))
    s.step()
    assert len(s.to_ap(nan_takeoff)) == 1
    assert _denied(s, _long(s, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, math.inf)) == [
        "FMU denied: takeoff: infinite param"]
    assert len(s.to_ap(_long(s, M.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, HOME[2] + 30))) == 1
    # DO_SET_MODE AUTO.TAKEOFF climbs to the same default
    assert len(s.to_ap(_long(s, M.MAV_CMD_DO_SET_MODE, 129, 4, 2))) == 1


def test_modes_outside_the_list_are_denied() -> None:
    s = Setup()
    for main, sub in ((1, 0), (3, 0), (4, 1), (2, 0), (7, 0)):  # manual, position, ready, altitude, stabilized
        assert _denied(s, _long(s, M.MAV_CMD_DO_SET_MODE, 129, main, sub))
    assert _denied(s, _long(s, M.MAV_CMD_DO_SET_MODE, 0, 6, 0)) == ["FMU denied: set mode: custom flag missing"]
    assert _denied(s, s.scm.mav.set_mode_encode(SYS, 129, 1 << 16))  # SET_MODE to MANUAL
    assert len(s.to_ap(s.scm.mav.set_mode_encode(SYS, 129, (4 << 16) | (3 << 24)))) == 1  # SET_MODE to hold
    assert len(s.to_ap(_long(s, M.MAV_CMD_DO_SET_MODE, 129, 6, 0))) == 1


def test_while_hold_is_imposed_the_scm_may_only_escalate() -> None:
    s = Setup()
    s.view.supervision = Supervision(mode=Action.HOLD)
    assert _denied(s, _vel_sp(s.scm, 1.0)) == ["FMU denied: HOLD enforced by FMU"]
    assert _denied(s, _long(s, M.MAV_CMD_DO_SET_MODE, 129, 6, 0))
    assert _denied(s, _long(s, M.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    for escalation in (_long(s, M.MAV_CMD_NAV_RETURN_TO_LAUNCH), _long(s, M.MAV_CMD_DO_SET_MODE, 129, 4, 5),
                       _long(s, M.MAV_CMD_DO_SET_MODE, 129, 4, 3), _long(s, M.MAV_CMD_NAV_LAND, 0, 0, 0, NAN, NAN, NAN, NAN)):
        assert len(s.to_ap(escalation)) == 1
    s.view.supervision = Supervision(mode=Action.LAND)
    assert _denied(s, _long(s, M.MAV_CMD_NAV_RETURN_TO_LAUNCH)) == ["FMU denied: LAND enforced by FMU"]


def test_stale_telemetry_is_unknown_and_setpoints_need_a_position() -> None:
    s = Setup()
    assert len(s.to_ap(_pos_sp(s.scm, 50.0, 50.0, -20.0))) == 1
    s.clock_t += POSE_MAX_AGE_S + 0.1
    assert _denied(s, _pos_sp(s.scm, 50.0, 50.0, -20.0)) == ["FMU denied: setpoint: position unknown"]
    assert _denied(s, _vel_sp(s.scm, 1.0)) == ["FMU denied: setpoint: position unknown"]
    s.ap.send(s.ap.mav.local_position_ned_encode(0, 10.0, 20.0, -15.0, 0, 0, 0))
    s.step()
    assert len(s.to_ap(_vel_sp(s.scm, 1.0))) == 1


def test_velocity_setpoints_must_keep_the_vehicle_inside_for_the_look_ahead() -> None:
    s = Setup()  # at n=10, e=20, 15 m up; fence ±500 m, 0..100 m
    s.ap.send(s.ap.mav.local_position_ned_encode(0, 490.0, 20.0, -15.0, 0, 0, 0))
    s.step()
    assert _denied(s, _vel_sp(s.scm, 8.0)) == ["FMU denied: velocity leaves geofence"]  # 16 m north in 2 s
    assert len(s.to_ap(_vel_sp(s.scm, -8.0))) == 1  # back in
    s.ap.send(s.ap.mav.local_position_ned_encode(0, 10.0, 20.0, -95.0, 0, 0, 0))
    s.step()
    assert _denied(s, _vel_sp(s.scm, 0.0, 0.0, -4.0)) == ["FMU denied: velocity leaves the altitude band"]
    assert len(s.to_ap(_vel_sp(s.scm, 0.0, 0.0, 4.0))) == 1  # descending is fine


@pytest.mark.parametrize("mask, fields, why", [
    (0b110111000110, {}, "partial type_mask"),  # x ignored, y and z used
    (0b110000000111, {"afx": 30.0}, "acceleration beyond"),
    (0b010111000111, {"yaw_rate": math.inf}, "yaw rate out of range"),
    (0b100111000111, {"yaw": math.nan}, "yaw not a finite angle"),
    (0b110111111111, {}, "setpoint without position or velocity"),
    (0b111111000111 | 512, {}, "force setpoints"),
])
def test_setpoint_fields_beyond_position_and_velocity_are_checked(mask: int, fields: dict[str, float], why: str) -> None:
    s = Setup()
    v: dict[str, float] = {"x": 0, "y": 0, "z": -20, "vx": 1, "vy": 0, "vz": 0, "afx": 0, "afy": 0, "afz": 0,
                           "yaw": 0, "yaw_rate": 0, **fields}
    msg = s.scm.mav.set_position_target_local_ned_encode(0, SYS, 1, M.MAV_FRAME_LOCAL_NED, mask, v["x"], v["y"], v["z"],
                                                         v["vx"], v["vy"], v["vz"], v["afx"], v["afy"], v["afz"],
                                                         v["yaw"], v["yaw_rate"])
    texts = _denied(s, msg)
    assert texts and why in texts[0]


def test_unsupported_frames_are_denied() -> None:
    s = Setup()
    msg = s.scm.mav.set_position_target_local_ned_encode(0, SYS, 1, M.MAV_FRAME_LOCAL_FLU, 0b110111111000, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0)
    assert _denied(s, msg) == ["FMU denied: setpoint frame 21 not supported"]
    glob = s.scm.mav.set_position_target_global_int_encode(0, SYS, 1, M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, 0b110111111000,
                                                           int(HOME[0] * 1e7), int(HOME[1] * 1e7), 20, 0, 0, 0, 0, 0, 0, 0, 0)
    assert _denied(s, glob) == ["FMU denied: setpoint frame 11 not supported"]
    s.ap.send(s.ap.mav.attitude_encode(0, 0, 0, 0.5, 0, 0, 0))
    s.step()
    body = s.scm.mav.set_position_target_local_ned_encode(0, SYS, 1, M.MAV_FRAME_BODY_NED, 0b110111000111, 0, 0, 0, 3, 0, 0, 0, 0, 0, 0, 0)
    assert len(s.to_ap(body)) == 1


def test_global_setpoints_at_0_0_are_in_the_sea() -> None:
    s = Setup()
    sea = s.scm.mav.set_position_target_global_int_encode(0, SYS, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0b110111111000,
                                                          0, 0, 20.0, 0, 0, 0, 0, 0, 0, 0, 0)
    assert _denied(s, sea) == ["FMU denied: setpoint outside geofence"]
    near = s.scm.mav.set_position_target_global_int_encode(0, SYS, 1, M.MAV_FRAME_GLOBAL_INT, 0b110111111000,
                                                           int(HOME[0] * 1e7), int(HOME[1] * 1e7), HOME[2] + 20.0,
                                                           0, 0, 0, 0, 0, 0, 0, 0)
    assert len(s.to_ap(near)) == 1


def test_the_scm_cannot_starve_the_fmu_of_telemetry() -> None:
    s = Setup()
    for msgid in (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE):
        assert _denied(s, _long(s, M.MAV_CMD_SET_MESSAGE_INTERVAL, msgid, -1))  # off
        assert _denied(s, _long(s, M.MAV_CMD_SET_MESSAGE_INTERVAL, msgid, 5e6))  # 0.2 Hz
        assert len(s.to_ap(_long(s, M.MAV_CMD_SET_MESSAGE_INTERVAL, msgid, 1e5))) == 1  # faster is fine
    assert len(s.to_ap(_long(s, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_VFR_HUD, -1))) == 1


def _item(s: Setup, seq: int, x: int, y: int, z: float, cmd: int = 16, frame: int = 6, mtype: int = 0) -> Any:
    return s.scm.mav.mission_item_int_encode(SYS, 1, seq, frame, cmd, 0, 1, 0, 0, 0, NAN, x, y, z, mtype)


def test_mission_protocol_of_the_normal_mission_only() -> None:
    s = Setup()
    lat, lon = int(HOME[0] * 1e7), int(HOME[1] * 1e7)
    assert _denied(s, _item(s, 0, lat, lon, 20.0)) == ["FMU denied: item 0 outside an upload"]
    fence_upload = s.scm.mav.mission_count_encode(SYS, 1, 4, M.MAV_MISSION_TYPE_FENCE)
    assert _denied(s, fence_upload) == ["FMU denied: mission type 1 not allowed"]
    assert _denied(s, s.scm.mav.mission_clear_all_encode(SYS, 1, M.MAV_MISSION_TYPE_ALL))
    assert len(s.to_ap(s.scm.mav.mission_count_encode(SYS, 1, 3, 0))) == 1
    assert len(s.to_ap(_item(s, 0, 0, 0, 20.0, cmd=M.MAV_CMD_NAV_TAKEOFF))) == 1  # here, 20 m
    assert len(s.to_ap(_item(s, 1, lat + 10_000, lon, 30.0))) == 1  # ~111 m north
    assert len(s.to_ap(_item(s, 2, 0, 0, 40.0, cmd=M.MAV_CMD_NAV_LOITER_UNLIM))) == 1  # item 1's position, 40 m
    assert s.gw.security()["denied_commands"] == 3


def test_a_refused_item_cancels_the_upload_on_the_autopilot() -> None:
    s = Setup()
    assert len(s.to_ap(s.scm.mav.mission_count_encode(SYS, 1, 2, 0))) == 1
    (cancel,) = s.to_ap(_item(s, 0, 0, 0, 400.0))  # not the item: a MISSION_ACK from "the SCM", ending the transfer
    assert cancel.get_type() == "MISSION_ACK" and cancel.type == M.MAV_MISSION_DENIED
    assert (cancel.get_srcSystem(), cancel.get_srcComponent(), cancel.target_system, cancel.target_component) == (
        SYS, SCM_COMP, SYS, 1)
    (ack,) = [m for m in s.scm_inbox() if m.get_type() == "MISSION_ACK"]
    assert ack.type == M.MAV_MISSION_DENIED and ack.target_component == SCM_COMP
    assert _denied(s, _item(s, 1, 0, 0, 20.0)) == ["FMU denied: item 1 outside an upload"]


def test_mission_items_with_unusable_fields_are_denied() -> None:
    s = Setup()
    lat, lon = int(HOME[0] * 1e7), int(HOME[1] * 1e7)
    cases = [
        (_item(s, 0, lat, lon, NAN), "non-finite field"),
        (_item(s, 0, lat, lon, 20.0, cmd=M.MAV_CMD_DO_FLIGHTTERMINATION), "command 185 not allowed"),
        (_item(s, 0, lat, lon, 20.0, cmd=M.MAV_CMD_DO_CHANGE_SPEED), "command 178 not allowed"),
        (_item(s, 0, lat, lon, 20.0, frame=M.MAV_FRAME_GLOBAL_TERRAIN_ALT), "frame 10 not supported"),
        (_item(s, 0, lat, lon, 20.0, frame=M.MAV_FRAME_BODY_FRD), "frame 12 not supported"),
        (_item(s, 0, 910_000_000, lon, 20.0), "lat/lon out of range"),
    ]
    for msg, why in cases:
        assert len(s.to_ap(s.scm.mav.mission_count_encode(SYS, 1, 1, 0))) == 1
        assert [m.get_type() for m in s.to_ap(msg)] == ["MISSION_ACK"]  # the cancel, not the item
        texts = [m.text for m in s.scm_inbox() if m.get_type() == "STATUSTEXT"]
        assert texts and why in texts[0], (why, texts)


def test_mission_legs_across_a_non_convex_fence_are_denied() -> None:
    fence = Geofence(((-50.0, -50.0), (50.0, -50.0), (50.0, -10.0), (0.0, -10.0), (0.0, 10.0), (50.0, 10.0),
                      (50.0, 50.0), (-50.0, 50.0)), 0.0, 60.0)
    ctx = Context(fence=fence, pose=Pose(0.0, 0.0, -10.0, 0.0, HOME))
    lat_per_m = 1 / 111_319.49
    lon_per_m = lat_per_m / math.cos(math.radians(HOME[0]))

    def item(n: float, e: float) -> Any:
        return M.MAVLink_mission_item_int_message(SYS, 1, 1, 6, 16, 0, 1, 0, 0, 0, NAN, int((HOME[0] + n * lat_per_m) * 1e7),
                                                  int((HOME[1] + e * lon_per_m) * 1e7), 20.0, 0)

    assert check_mission_item(item(30.0, 30.0), ctx, (-20.0, 30.0))[0].action == "forward"  # up the east arm
    verdict, point = check_mission_item(item(30.0, 30.0), ctx, (30.0, -30.0))  # from the west arm: over the gap
    assert verdict.action == "reject" and verdict.rule == "geofence" and point is None


def test_a_clamped_setpoint_keeps_every_other_field_and_the_target() -> None:
    s = Setup()
    msg = s.scm.mav.set_position_target_local_ned_encode(4242, SYS, 1, M.MAV_FRAME_LOCAL_NED, 0b100111000111, 0, 0, 0,
                                                         30.0, 0.0, 0.0, 0, 0, 0, 0, 0.25)
    (fwd,) = s.to_ap(msg)
    assert (fwd.vx, fwd.vy, fwd.vz) == pytest.approx((GW_V_MAX, 0.0, 0.0))
    assert (fwd.time_boot_ms, fwd.target_system, fwd.target_component, fwd.coordinate_frame, fwd.type_mask) == (
        4242, SYS, 1, M.MAV_FRAME_LOCAL_NED, 0b100111000111)
    assert fwd.yaw_rate == pytest.approx(0.25) and (fwd.get_srcSystem(), fwd.get_srcComponent()) == (SYS, SCM_COMP)
    assert fwd.get_seq() == msg.get_seq()


def test_security_reports_every_rule() -> None:
    sec = Setup().gw.security()
    assert {f"denied_{r}" for r in DENY_RULES} | {"denied_commands", "clamped"} <= set(sec)
    assert {"rejected_unsigned", "rejected_bad_signature", "rejected_replay", "rejected_malformed"} <= set(sec)
    assert all(v == 0 for v in sec.values())


def test_fmu_parameter_writes_count_as_denied_too() -> None:
    s = Setup()
    s.scm.send(s.scm.mav.param_set_encode(SYS, FMU_COMPID, b"V_SAFE", 30.0, M.MAV_PARAM_TYPE_REAL32))
    s.scm.send(s.scm.mav.param_set_encode(SYS, 1, b"MPC_XY_VEL_MAX", 30.0, M.MAV_PARAM_TYPE_REAL32))
    s.step()
    got = s.ap.recv()
    assert [m for m in got if m.get_type() == "PARAM_SET"] == []
    (ask,) = [m for m in got if m.get_type() == "PARAM_REQUEST_READ"]  # the autopilot is asked for the value in force
    assert ask.param_id == "MPC_XY_VEL_MAX"
    sec = s.gw.security()
    assert sec["denied_param_set"] == 2 and s.gw.counters["param_set_refused"] == 2 and s.gw.params.V_SAFE == 2.0
