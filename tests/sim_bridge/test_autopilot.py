"""The autopilot shim in process: telemetry, command protocol and parameter protocol over a MemoryLink,
with the real JSBSim vehicle behind it."""

from __future__ import annotations

import math
import struct

import pytest
from autopilot_harness import GCS_COMP, GCS_SYS, NAN, Harness
from pymavlink.dialects.v20 import common as mavlink2

from sim_bridge.api import FlightMode
from sim_bridge.autopilot_streams import SENSOR_GPS, SENSOR_PREARM
from sitl_core.links import memory_pair
from sitl_core.mav import MavEndpoint

M = mavlink2


@pytest.fixture
def h() -> Harness:
    return Harness()


@pytest.fixture(scope="module")
def flying() -> Harness:
    """One vehicle hovering at 10 m, shared by the tests that only need it in the air."""
    hh = Harness()
    hh.fly_to(10.0)
    return hh


def test_heartbeat_is_a_px4_hexarotor(h: Harness) -> None:
    hb = h.wait("HEARTBEAT")
    assert hb is not None
    assert hb.type == M.MAV_TYPE_HEXAROTOR and hb.autopilot == M.MAV_AUTOPILOT_PX4
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == (4 << 16) | (3 << 24)  # AUTO.LOITER
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1


def test_streams_arrive_at_their_rates(h: Harness) -> None:
    h.run(2.0)
    counts: dict[str, int] = {}
    for m in h.inbox:
        counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    for name in ("SYS_STATUS", "GPS_RAW_INT", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "ATTITUDE",
                 "ATTITUDE_QUATERNION", "EXTENDED_SYS_STATE", "HOME_POSITION", "BATTERY_STATUS", "VFR_HUD"):
        assert counts.get(name, 0) >= 1, name
    assert 95 <= counts["ATTITUDE"] <= 105  # 50 Hz for 2 s
    assert 3 <= counts["SYS_STATUS"] <= 5  # 2 Hz


def test_telemetry_values_match_the_vehicle(h: Harness) -> None:
    h.run(1.5)
    st = h.vehicle.state
    gp = h.take("GLOBAL_POSITION_INT")[-1]
    assert abs(gp.lat / 1e7 - st.home.lat_deg) < 1e-4 and abs(gp.lon / 1e7 - st.home.lon_deg) < 1e-4
    assert abs(gp.alt / 1000 - st.home.alt_amsl_m) < 2.0
    home = h.take("HOME_POSITION")[-1]
    assert home.latitude == round(st.home.lat_deg * 1e7) and home.altitude == round(st.home.alt_amsl_m * 1000)
    ss = h.take("SYS_STATUS")[-1]
    present_healthy = ss.onboard_control_sensors_present & ss.onboard_control_sensors_health
    assert present_healthy & SENSOR_GPS and present_healthy & SENSOR_PREARM  # MAVSDK: position ok, armable
    assert 20_000 < ss.voltage_battery < 27_000 and ss.battery_remaining > 90
    bat = h.take("BATTERY_STATUS")[-1]
    assert bat.voltages[0] < 65535 and bat.voltages[6] == 65535  # six cells, the rest unused
    ext = h.take("EXTENDED_SYS_STATE")[-1]
    assert ext.landed_state == M.MAV_LANDED_STATE_ON_GROUND
    q = h.take("ATTITUDE_QUATERNION")[-1]
    assert abs(math.sqrt(q.q1**2 + q.q2**2 + q.q3**2 + q.q4**2) - 1.0) < 1e-3


def test_autopilot_version_on_request_message_and_ack_to_sender(h: Harness) -> None:
    ack = h.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    assert (ack.target_system, ack.target_component) == (GCS_SYS, GCS_COMP)
    av = h.wait("AUTOPILOT_VERSION")
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    assert h.command(M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1).result == M.MAV_RESULT_ACCEPTED
    assert h.wait("AUTOPILOT_VERSION") is not None


def test_message_interval_changes_one_stream(h: Harness) -> None:
    assert h.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 100_000).result == M.MAV_RESULT_ACCEPTED
    h.inbox.clear()
    h.run(2.0)
    assert 18 <= len(h.take("ATTITUDE")) <= 22  # 10 Hz
    assert h.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, -1).result == M.MAV_RESULT_ACCEPTED
    h.inbox.clear()
    h.run(1.0)
    assert h.take("ATTITUDE") == []
    assert h.command(M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT).result == M.MAV_RESULT_ACCEPTED
    mi = h.wait("MESSAGE_INTERVAL")
    assert mi.message_id == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT and mi.interval_us == 20_000
    # a message the shim does not produce: refused with a reason
    ack = h.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HIGHRES_IMU, 10_000)
    assert ack.result == M.MAV_RESULT_DENIED


def test_param_list_is_complete_and_ints_are_bytewise(h: Harness) -> None:
    h.send(h.mav.param_request_list_encode(1, 1))
    h.run(1.0)
    values = h.take("PARAM_VALUE")
    count = values[0].param_count
    assert count == len(h.ap.params) >= 20
    assert sorted(v.param_index for v in values) == list(range(count))
    by_name = {v.param_id: v for v in values}
    for name in ("SYS_FAILURE_EN", "MIS_TAKEOFF_ALT", "MAV_SYS_ID", "RTL_RETURN_ALT", "COM_OF_LOSS_T"):
        assert name in by_name, name
    fe = by_name["SYS_FAILURE_EN"]
    assert fe.param_type == M.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", fe.param_value))[0] == 0
    sysid = by_name["MAV_SYS_ID"]
    assert struct.unpack("<i", struct.pack("<f", sysid.param_value))[0] == 1
    assert by_name["MIS_TAKEOFF_ALT"].param_type == M.MAV_PARAM_TYPE_REAL32
    assert by_name["MIS_TAKEOFF_ALT"].param_value == pytest.approx(10.0)


def test_param_read_and_set(h: Harness) -> None:
    h.send(h.mav.param_request_read_encode(1, 1, b"MIS_TAKEOFF_ALT", -1))
    assert h.wait("PARAM_VALUE").param_value == pytest.approx(10.0)
    pv = h.set_param("SYS_FAILURE_EN", 1, int32=True)
    assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 1
    assert h.ap.params.get("SYS_FAILURE_EN") == 1.0
    # a client that casts ints to float (MAVProxy does) is understood too
    pv = h.set_param("SYS_FAILURE_EN", 0.0)
    assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 0
    assert h.set_param("MIS_TAKEOFF_ALT", 12.5).param_value == pytest.approx(12.5)
    assert h.vehicle.get_params()["MIS_TAKEOFF_ALT"] == 12.5


def test_param_out_of_range_keeps_value_and_says_why(h: Harness) -> None:
    pv = h.set_param("MIS_TAKEOFF_ALT", 9999.0)
    assert pv.param_value == pytest.approx(10.0)
    assert any("MIS_TAKEOFF_ALT" in t for t in h.texts())
    pv = h.set_param("MAV_SYS_ID", 7, int32=True)
    assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 1
    assert any("read-only" in t for t in h.texts())
    h.send(h.mav.param_set_encode(1, 1, b"NO_SUCH_PARAM", 1.0, M.MAV_PARAM_TYPE_REAL32))
    h.run(0.2)
    assert any("unknown" in t for t in h.texts())


def test_arm_takeoff_reposition_rtl_land(h: Harness) -> None:
    h.fly_to(10.0)
    hb = h.wait("HEARTBEAT")
    assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert h.wait("EXTENDED_SYS_STATE").landed_state == M.MAV_LANDED_STATE_IN_AIR
    st = h.vehicle.state
    lat = st.home.lat_deg + 20.0 / 111_200.0  # ~20 m north
    ack = h.command_int(M.MAV_CMD_DO_REPOSITION, M.MAV_FRAME_GLOBAL, (-1, 1, 0, NAN),
                        round(lat * 1e7), round(st.home.lon_deg * 1e7), st.home.alt_amsl_m + 15.0)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    assert h.run(20.0, lambda: abs(h.vehicle.state.pos_ned[0] - 20.0) < 0.5 and abs(h.alt() - 15.0) < 0.5)
    # RTL the way MAVSDK asks for it: DO_SET_MODE AUTO.RTL
    assert h.command(M.MAV_CMD_DO_SET_MODE, 129, 4, 5).result == M.MAV_RESULT_ACCEPTED
    assert h.wait("HEARTBEAT", lambda m: m.custom_mode == FlightMode.AUTO_RTL.custom_mode) is not None
    assert h.run(90.0, lambda: not h.vehicle.state.armed)
    st = h.vehicle.state
    assert st.landed and math.hypot(st.pos_ned[0], st.pos_ned[1]) < 1.5


def test_land_then_disarm_and_refusals(h: Harness) -> None:
    assert h.command(M.MAV_CMD_NAV_TAKEOFF, NAN, NAN, NAN, NAN, NAN, NAN, NAN).result == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert any("not armed" in t for t in h.texts())
    h.fly_to(5.0)
    ack = h.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    assert ack.result == M.MAV_RESULT_TEMPORARILY_REJECTED  # in the air, not forced
    assert h.command(M.MAV_CMD_DO_SET_MODE, 129, 6, 0).result == M.MAV_RESULT_TEMPORARILY_REJECTED  # no setpoints
    assert h.command(M.MAV_CMD_DO_SET_MODE, 129, 9, 0).result == M.MAV_RESULT_DENIED
    assert h.command(M.MAV_CMD_NAV_LAND).result == M.MAV_RESULT_ACCEPTED
    assert h.run(30.0, lambda: not h.vehicle.state.armed)
    assert h.vehicle.state.landed


def test_failure_injection_needs_sys_failure_en(h: Harness) -> None:
    motor, off = M.FAILURE_UNIT_SYSTEM_MOTOR, M.FAILURE_TYPE_OFF
    assert h.command(M.MAV_CMD_INJECT_FAILURE, motor, off, 1).result == M.MAV_RESULT_DENIED
    assert any("SYS_FAILURE_EN" in t for t in h.texts())
    h.set_param("SYS_FAILURE_EN", 1, int32=True)
    assert h.command(M.MAV_CMD_INJECT_FAILURE, motor, M.FAILURE_TYPE_SLOW, 2).result == M.MAV_RESULT_ACCEPTED
    assert any(f.startswith("motor_efficiency:2") for f in h.vehicle.state.faults)
    assert h.command(M.MAV_CMD_INJECT_FAILURE, motor, M.FAILURE_TYPE_OK, 2).result == M.MAV_RESULT_ACCEPTED
    assert not h.vehicle.state.faults
    assert h.command(M.MAV_CMD_INJECT_FAILURE, M.FAILURE_UNIT_SENSOR_GPS, off, 0).result == M.MAV_RESULT_ACCEPTED
    assert "gnss_off" in h.vehicle.state.faults
    assert h.command(M.MAV_CMD_INJECT_FAILURE, M.FAILURE_UNIT_SYSTEM_BATTERY, M.FAILURE_TYPE_WRONG, 0).result == M.MAV_RESULT_ACCEPTED
    assert h.command(M.MAV_CMD_INJECT_FAILURE, M.FAILURE_UNIT_SYSTEM_MAVLINK_SIGNAL, off, 0).result == M.MAV_RESULT_ACCEPTED
    assert any(f.startswith("radio_loss") for f in h.vehicle.state.faults)
    assert h.command(M.MAV_CMD_INJECT_FAILURE, M.FAILURE_UNIT_SENSOR_BARO, off, 0).result == M.MAV_RESULT_UNSUPPORTED
    assert h.command(M.MAV_CMD_INJECT_FAILURE, motor, off, 9).result == M.MAV_RESULT_DENIED


def test_motor_failure_in_flight_is_reported_by_gps_health_not_crash(flying: Harness) -> None:
    h = flying
    h.set_param("SYS_FAILURE_EN", 1, int32=True)
    ack = h.command(M.MAV_CMD_INJECT_FAILURE, M.FAILURE_UNIT_SYSTEM_MOTOR, M.FAILURE_TYPE_WRONG, 3)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    h.run(3.0)
    st = h.vehicle.state
    assert not st.crashed and "motor_efficiency:3:0.40" in st.faults
    assert abs(h.alt() - 10.0) < 1.5  # a 40 % loss on one of six is flown through
    h.command(M.MAV_CMD_INJECT_FAILURE, M.FAILURE_UNIT_SYSTEM_MOTOR, M.FAILURE_TYPE_OK, 3)
    assert not h.vehicle.state.faults


def test_timesync_is_answered(h: Harness) -> None:
    h.send(h.mav.timesync_encode(0, 123456789))
    ts = h.wait("TIMESYNC")
    assert ts.ts1 == 123456789 and ts.tc1 > 0


def test_change_speed_sets_the_cruise_speed(h: Harness) -> None:
    assert h.command(M.MAV_CMD_DO_CHANGE_SPEED, 1, 8.0, -1).result == M.MAV_RESULT_ACCEPTED
    assert h.vehicle.get_params()["MPC_XY_CRUISE"] == 8.0
    assert h.command(M.MAV_CMD_DO_CHANGE_SPEED, 1, 99.0, -1).result == M.MAV_RESULT_DENIED
    assert h.command(M.MAV_CMD_DO_CHANGE_SPEED, 1, -1.0, -1).result == M.MAV_RESULT_ACCEPTED
    assert h.vehicle.get_params()["MPC_XY_CRUISE"] == 8.0


def test_gps_failure_clears_the_health_bits(h: Harness) -> None:
    h.set_param("SYS_FAILURE_EN", 1, int32=True)
    assert h.command(M.MAV_CMD_INJECT_FAILURE, M.FAILURE_UNIT_SENSOR_GPS, M.FAILURE_TYPE_OFF, 0).result == M.MAV_RESULT_ACCEPTED
    h.run(1.5)
    ss = h.take("SYS_STATUS")[-1]
    assert ss.onboard_control_sensors_present & SENSOR_GPS
    assert not ss.onboard_control_sensors_health & SENSOR_GPS and not ss.onboard_control_sensors_health & SENSOR_PREARM
    assert h.take("GPS_RAW_INT")[-1].fix_type < 3
    h.command(M.MAV_CMD_INJECT_FAILURE, M.FAILURE_UNIT_SENSOR_GPS, M.FAILURE_TYPE_OK, 0)
    h.run(2.0)
    assert h.take("SYS_STATUS")[-1].onboard_control_sensors_health & SENSOR_GPS


def test_motor_off_without_reallocation_crashes_and_is_reported() -> None:
    """One rotor off under the normal hexa allocation (no FMU to switch to hex-to-quad) flips the
    vehicle (FACTS: ~216 ms to flip); the shim says so and refuses to fly on."""
    h = Harness()
    h.fly_to(10.0)
    h.set_param("SYS_FAILURE_EN", 1, int32=True)
    assert h.command(M.MAV_CMD_INJECT_FAILURE, M.FAILURE_UNIT_SYSTEM_MOTOR, M.FAILURE_TYPE_OFF, 1).result == 0
    assert h.run(10.0, lambda: h.vehicle.state.crashed)
    h.run(1.5)
    texts = h.take("STATUSTEXT")
    assert any(t.severity <= M.MAV_SEVERITY_CRITICAL and "CRASH" in t.text for t in texts)
    assert h.take("HEARTBEAT")[-1].system_status == M.MAV_STATE_EMERGENCY
    assert h.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_DENIED


def test_qgroundcontrol_connect_sequence(h: Harness) -> None:
    """What QGroundControl asks on connect gets an answer it can use (and no waiting on timeouts)."""
    for mtype in (M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY):
        h.send(h.mav.mission_request_list_encode(1, 1, mtype))
        count = h.wait("MISSION_COUNT", lambda m, t=mtype: bool(m.mission_type == t))  # type: ignore[misc]
        assert count is not None and count.count == 0
    assert h.command(M.MAV_CMD_REQUEST_PROTOCOL_VERSION, 1).result == M.MAV_RESULT_UNSUPPORTED
    assert h.command(M.MAV_CMD_REQUEST_MESSAGE, 395).result == M.MAV_RESULT_UNSUPPORTED  # COMPONENT_INFORMATION
    assert h.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION).result == M.MAV_RESULT_ACCEPTED
    assert h.wait("HOME_POSITION") is not None
    h.send(h.mav.file_transfer_protocol_encode(0, 1, 1, list(bytes([7, 0, 0, 4, 1] + [0] * 246))))
    ftp = h.wait("FILE_TRANSFER_PROTOCOL")
    assert ftp is not None and ftp.payload[3] == 129 and ftp.payload[12] == 10  # NAK, file not found


def test_fmu_statustext_is_relayed_to_the_gcs_link_under_the_fmu_compid(h: Harness) -> None:
    fmu_end, fmu_side = memory_pair()
    h.ap.add_endpoint(MavEndpoint(fmu_end, 1, 1), "fmu")
    fmu = MavEndpoint(fmu_side, 1, 25)
    fmu.statustext(M.MAV_SEVERITY_WARNING, "FMU H=NDN HEX2QUAD,VSAFE")
    h.run(0.1)
    relayed = [m for m in h.take("STATUSTEXT") if "FMU H=" in m.text]
    assert len(relayed) == 1 and relayed[0].get_srcComponent() == 25 and relayed[0].severity == M.MAV_SEVERITY_WARNING
    # a GCS's own STATUSTEXT is not echoed anywhere
    h.client.statustext(M.MAV_SEVERITY_INFO, "from the gcs")
    h.run(0.1)
    assert not any(m.get_type() == "STATUSTEXT" and "from the gcs" in m.text for m in fmu.recv())
    assert h.ap.stats["texts_relayed"] == 1


def test_clearing_one_failure_leaves_the_others(h: Harness) -> None:
    h.set_param("SYS_FAILURE_EN", 1, int32=True)
    h.command(M.MAV_CMD_INJECT_FAILURE, M.FAILURE_UNIT_SYSTEM_MOTOR, M.FAILURE_TYPE_WRONG, 4)
    h.command(M.MAV_CMD_INJECT_FAILURE, M.FAILURE_UNIT_SENSOR_GPS, M.FAILURE_TYPE_WRONG, 0)
    assert len(h.vehicle.state.faults) == 2
    assert h.command(M.MAV_CMD_INJECT_FAILURE, M.FAILURE_UNIT_SENSOR_GPS, M.FAILURE_TYPE_OK, 0).result == 0
    assert h.vehicle.state.faults == ("motor_efficiency:4:0.40",)
