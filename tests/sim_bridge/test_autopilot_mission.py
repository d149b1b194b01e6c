"""Mission protocol (upload, download, clear, set current, progress) and offboard setpoints, in process."""

from __future__ import annotations

import math
from typing import Any

from autopilot_harness import GCS_COMP, GCS_SYS, Harness
from pymavlink.dialects.v20 import common as mavlink2

from sim_bridge.api import FlightMode, GeoPoint
from swarm_proto.geo import ned_to_geo

M = mavlink2
SQUARE = [(0.0, 0.0, 8.0), (15.0, 0.0, 8.0), (15.0, 15.0, 10.0), (0.0, 15.0, 10.0)]


def _items(h: Harness, points: list[tuple[float, float, float]]) -> list[Any]:
    home: GeoPoint = h.vehicle.home
    out = []
    for seq, (n, e, alt) in enumerate(points):
        g = ned_to_geo(home, n, e, 0.0)
        out.append(h.mav.mission_item_int_encode(
            1, 1, seq, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT, int(seq == 0), 1,
            0.0, 1.0, 0.0, math.nan, round(g.lat_deg * 1e7), round(g.lon_deg * 1e7), alt, 0))
    return out


def upload(h: Harness, items: list[Any]) -> Any:
    """Answer the shim's MISSION_REQUEST_INTs until it sends MISSION_ACK; returns the ACK."""
    h.send(h.mav.mission_count_encode(1, 1, len(items), 0))
    for _ in range(len(items) + 2):
        req = h.wait("MISSION_REQUEST_INT", seconds=1.0)
        ack = h.take("MISSION_ACK")
        if ack:
            return ack[0]
        if req is None:
            break
        assert (req.target_system, req.target_component) == (GCS_SYS, GCS_COMP)
        h.send(items[req.seq])
    return h.wait("MISSION_ACK")


def test_upload_then_download_returns_the_same_items() -> None:
    h = Harness()
    items = _items(h, SQUARE)
    ack = upload(h, items)
    assert ack.type == M.MAV_MISSION_ACCEPTED
    assert [i.seq for i in h.vehicle.guidance.mission] == [0, 1, 2, 3]
    assert abs(h.vehicle.guidance.mission[2].east_m - 15.0) < 0.05
    h.send(h.mav.mission_request_list_encode(1, 1, 0))
    count = h.wait("MISSION_COUNT")
    assert count.count == 4
    for seq, sent in enumerate(items):
        h.send(h.mav.mission_request_int_encode(1, 1, seq, 0))
        got = h.wait("MISSION_ITEM_INT")
        assert (got.seq, got.x, got.y, got.z, got.command) == (sent.seq, sent.x, sent.y, sent.z, sent.command)
    h.send(h.mav.mission_clear_all_encode(1, 1, 0))
    assert h.wait("MISSION_ACK").type == M.MAV_MISSION_ACCEPTED
    assert h.vehicle.guidance.mission == []


def test_upload_with_lost_item_is_requested_again() -> None:
    h = Harness()
    items = _items(h, SQUARE)
    h.send(h.mav.mission_count_encode(1, 1, 4, 0))
    first = h.wait("MISSION_REQUEST_INT")
    assert first.seq == 0
    # the client's answer is "lost": the shim asks again after its timeout
    again = h.wait("MISSION_REQUEST_INT", seconds=1.5)
    assert again is not None and again.seq == 0
    for it in items:
        h.send(it)
        h.run(0.05)
    assert h.wait("MISSION_ACK").type == M.MAV_MISSION_ACCEPTED


def test_bad_mission_item_is_refused_with_a_reason() -> None:
    h = Harness()
    bad = h.mav.mission_item_int_encode(1, 1, 0, M.MAV_FRAME_BODY_FRD, M.MAV_CMD_NAV_WAYPOINT, 0, 1,
                                        0, 0, 0, 0, 0, 0, 10.0, 0)
    ack = upload(h, [bad])
    assert ack.type == M.MAV_MISSION_UNSUPPORTED_FRAME
    assert any("frame" in t for t in h.texts())
    # a fence with items is not something this vehicle keeps
    h.send(h.mav.mission_count_encode(1, 1, 3, M.MAV_MISSION_TYPE_FENCE))
    assert h.wait("MISSION_ACK").type == M.MAV_MISSION_UNSUPPORTED


def test_mission_flies_all_waypoints_with_progress() -> None:
    h = Harness()
    assert upload(h, _items(h, SQUARE)).type == M.MAV_MISSION_ACCEPTED
    assert h.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
    assert h.command(M.MAV_CMD_DO_SET_MODE, 129, 4, 4).result == M.MAV_RESULT_ACCEPTED
    reached: list[int] = []

    def done() -> bool:
        reached.extend(m.seq for m in h.take("MISSION_ITEM_REACHED"))
        return 3 in reached

    assert h.run(90.0, done)
    assert sorted(set(reached)) == [0, 1, 2, 3]
    st = h.vehicle.state
    assert math.hypot(st.pos_ned[0] - 0.0, st.pos_ned[1] - 15.0) < 1.5
    assert h.take("MISSION_CURRENT")[-1].seq == 3


def test_offboard_velocity_then_setpoint_loss_holds() -> None:
    h = Harness()
    h.fly_to(8.0)
    vel_only = 0b0000_1100_0111  # ignore position, acceleration, yaw

    def setpoint() -> None:
        h.send(h.mav.set_position_target_local_ned_encode(
            0, 1, 1, M.MAV_FRAME_LOCAL_NED, vel_only | 0x400, 0, 0, 0, 2.0, 0.0, 0.0, 0, 0, 0, 0, 0))

    setpoint()
    h.run(0.05)
    assert h.command(M.MAV_CMD_DO_SET_MODE, 129, 6, 0).result == M.MAV_RESULT_ACCEPTED
    for _ in range(60):  # 3 s at 20 Hz
        setpoint()
        h.run(0.05)
    st = h.vehicle.state
    assert st.mode is FlightMode.OFFBOARD and abs(st.vel_ned[0] - 2.0) < 0.3 and st.pos_ned[0] > 3.0
    h.run(2.0)  # the stream stops: the vehicle holds (COM_OF_LOSS_T)
    st = h.vehicle.state
    assert st.mode is FlightMode.AUTO_LOITER and math.hypot(*st.vel_ned[:2]) < 0.5


def test_global_position_setpoint_in_offboard() -> None:
    h = Harness()
    h.fly_to(8.0)
    home = h.vehicle.home
    g = ned_to_geo(home, 10.0, -5.0, 0.0)
    pos_only = 0b1101_1111_1000

    def setpoint() -> None:
        h.send(h.mav.set_position_target_global_int_encode(
            0, 1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, pos_only, round(g.lat_deg * 1e7), round(g.lon_deg * 1e7),
            12.0, 0, 0, 0, 0, 0, 0, 0, 0))

    setpoint()
    h.run(0.05)
    assert h.command(M.MAV_CMD_DO_SET_MODE, 129, 6, 0).result == M.MAV_RESULT_ACCEPTED
    for _ in range(200):
        setpoint()
        h.run(0.05)
    st = h.vehicle.state
    assert abs(st.pos_ned[0] - 10.0) < 0.7 and abs(st.pos_ned[1] + 5.0) < 0.7 and abs(h.alt() - 12.0) < 0.7


def test_legacy_float_items_upload_and_download() -> None:
    """MISSION_ITEM (float degrees, what older GCSs and MAVProxy's `wp` speak) works both ways."""
    h = Harness()
    home = h.vehicle.home
    g = ned_to_geo(home, 12.0, 0.0, 0.0)
    item = h.mav.mission_item_encode(1, 1, 0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_CMD_NAV_WAYPOINT, 1, 1,
                                     0, 0, 0, 0, g.lat_deg, g.lon_deg, 9.0, 0)
    assert upload(h, [item]).type == M.MAV_MISSION_ACCEPTED
    assert abs(h.vehicle.guidance.mission[0].north_m - 12.0) < 0.05
    h.send(h.mav.mission_request_encode(1, 1, 0, 0))
    back = h.wait("MISSION_ITEM")
    assert abs(back.x - g.lat_deg) < 1e-6 and back.z == 9.0


def test_reposition_by_command_long_in_degrees() -> None:
    h = Harness()
    h.fly_to(6.0)
    g = ned_to_geo(h.vehicle.home, -8.0, 6.0, 0.0)
    ack = h.command(M.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.nan, g.lat_deg, g.lon_deg,
                    h.vehicle.home.alt_amsl_m + 6.0)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    assert h.run(15.0, lambda: math.hypot(h.vehicle.state.pos_ned[0] + 8.0, h.vehicle.state.pos_ned[1] - 6.0) < 0.5)
    # NaN position = stay, only the altitude changes
    ack = h.command(M.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.nan, math.nan, math.nan, h.vehicle.home.alt_amsl_m + 9.0)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    assert h.run(10.0, lambda: abs(h.alt() - 9.0) < 0.3)
    assert math.hypot(h.vehicle.state.pos_ned[0] + 8.0, h.vehicle.state.pos_ned[1] - 6.0) < 1.0
