"""Bad input to the autopilot shim: it answers correctly (ACK result, STATUSTEXT, or silence) and the
vehicle keeps flying. One vehicle hovers at 10 m through the whole module; every test checks it still
holds altitude afterwards."""

from __future__ import annotations

import math
import os
from collections.abc import Iterator

import pytest
from autopilot_harness import Harness
from pymavlink.dialects.v20 import common as mavlink2

from sim_bridge.api import FlightMode

M = mavlink2


@pytest.fixture(scope="module")
def h() -> Harness:
    hh = Harness()
    hh.fly_to(10.0)
    return hh


@pytest.fixture(autouse=True)
def still_flying(h: Harness) -> Iterator[None]:
    yield
    h.run(1.0)
    st = h.vehicle.state
    assert st.armed and not st.crashed and st.mode is FlightMode.AUTO_LOITER
    assert abs(h.alt() - 10.0) < 0.5
    assert h.ap.stats["handler_errors"] == 0 and h.ap.stats["internal_errors"] == 0
    h.inbox.clear()


def test_garbage_and_truncated_frames_are_dropped_and_counted(h: Harness) -> None:
    before = h.ep.counters.rejected_malformed
    good = h.mav.command_long_encode(1, 1, M.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0).pack(h.mav)
    h.wire.send(good[:-5])  # truncated: a LAND that must not happen
    h.wire.send(os.urandom(64))
    corrupted = bytearray(good)
    corrupted[12] ^= 0xFF  # bad CRC
    h.wire.send(bytes(corrupted))
    h.wire.send(b"\xfd")
    h.run(0.5)
    assert h.ep.counters.rejected_malformed >= before + 3
    assert h.take("COMMAND_ACK") == []
    assert any("dropped frames" in t for t in h.texts())


def test_unknown_command_is_unsupported(h: Harness) -> None:
    ack = h.command(31999, 1, 2, 3)
    assert ack.result == M.MAV_RESULT_UNSUPPORTED


def test_bad_command_params_are_denied_with_reason(h: Harness) -> None:
    assert h.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 7).result == M.MAV_RESULT_DENIED
    assert h.command(M.MAV_CMD_DO_SET_MODE, 0, 4, 6).result == M.MAV_RESULT_DENIED  # no custom flag
    assert h.command(M.MAV_CMD_DO_SET_MODE, math.nan, math.nan, math.nan).result == M.MAV_RESULT_DENIED
    assert h.command(M.MAV_CMD_DO_REPOSITION, -1, 0, 0, math.nan, 95.0, 10.0, 500.0).result == M.MAV_RESULT_DENIED
    ack = h.command(M.MAV_CMD_DO_REPOSITION, -1, 0, 0, math.nan, math.inf, 0, 500.0)
    assert ack.result == M.MAV_RESULT_DENIED
    ack = h.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, -1e9)
    assert ack.result == M.MAV_RESULT_DENIED
    assert h.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, math.nan, 1).result == M.MAV_RESULT_DENIED
    texts = h.texts()
    assert any("param1 must be 0 or 1" in t for t in texts)
    assert any("custom flag" in t for t in texts)
    assert any("lat/lon" in t for t in texts)


def test_out_of_range_params_are_refused(h: Harness) -> None:
    for name, value in (("MPC_XY_CRUISE", 1e6), ("MPC_TILTMAX_AIR", -5.0), ("COM_OF_LOSS_T", math.inf)):
        before = h.vehicle.get_params()[name]
        pv = h.set_param(name, value)
        assert pv.param_value == pytest.approx(before)
        assert h.vehicle.get_params()[name] == before
    pv = h.set_param("SYS_FAILURE_EN", 5, int32=True)
    assert h.ap.params.get("SYS_FAILURE_EN") in (0.0, 1.0)
    assert pv is not None
    assert sum("param rejected" in t for t in h.texts()) >= 4


def test_commands_for_another_vehicle_are_ignored_silently(h: Harness) -> None:
    ack = h.command(M.MAV_CMD_NAV_LAND, target=2, seconds=0.5)
    assert ack is None
    h.send(h.mav.param_set_encode(3, 1, b"MIS_TAKEOFF_ALT", 20.0, M.MAV_PARAM_TYPE_REAL32))
    h.send(h.mav.mission_clear_all_encode(9, 1, 0))
    h.send(h.mav.set_position_target_local_ned_encode(0, 2, 1, 1, 0, 100, 100, -50, 0, 0, 0, 0, 0, 0, 0, 0))
    h.run(0.5)
    assert h.take("PARAM_VALUE") == [] and h.take("MISSION_ACK") == [] and h.take("STATUSTEXT") == []
    assert h.vehicle.get_params()["MIS_TAKEOFF_ALT"] == 10.0
    assert h.ap.stats["ignored_other_target"] >= 4


def test_bad_setpoints_are_refused(h: Harness) -> None:
    h.send(h.mav.set_position_target_local_ned_encode(0, 1, 1, 1, 0, math.nan, 0, -10, 0, 0, 0, 0, 0, 0, 0, 0))
    h.send(h.mav.set_position_target_local_ned_encode(0, 1, 1, 1, 0, 1e6, 0, -10, 0, 0, 0, 0, 0, 0, 0, 0))
    h.send(h.mav.set_position_target_local_ned_encode(0, 1, 1, 99, 0, 0, 0, -10, 0, 0, 0, 0, 0, 0, 0, 0))
    h.send(h.mav.set_position_target_global_int_encode(0, 1, 1, 6, 0, 2_000_000_000, 0, 10, 0, 0, 0, 0, 0, 0, 0, 0))
    h.run(0.3)
    assert h.ap.stats["setpoint_rejected"] >= 4
    assert any("setpoint refused" in t for t in h.texts())


def test_bad_mission_traffic_does_not_disturb_the_flight(h: Harness) -> None:
    h.send(h.mav.mission_item_int_encode(1, 1, 5, 6, 16, 0, 1, 0, 0, 0, 0, 0, 0, 10, 0))  # no upload running
    h.send(h.mav.mission_request_int_encode(1, 1, 40, 0))  # nothing stored
    h.send(h.mav.mission_count_encode(1, 1, 65535, 0))
    h.send(h.mav.mission_set_current_encode(1, 1, 12))
    h.run(0.5)
    acks = h.take("MISSION_ACK")
    assert {a.type for a in acks} == {M.MAV_MISSION_INVALID_SEQUENCE, M.MAV_MISSION_NO_SPACE}


def test_statustext_replies_are_rate_limited(h: Harness) -> None:
    for _ in range(10):  # 20 a tick: under the receive bound (RX_FRAMES_PER_POLL), so all 200 are handled
        for _ in range(20):
            h.send(h.mav.param_set_encode(1, 1, b"NOPE", 1.0, M.MAV_PARAM_TYPE_REAL32))
        h.step()
    h.run(0.2)
    assert len(h.take("STATUSTEXT")) <= 12
    assert h.ap.stats["texts_suppressed"] > 100


# ----------------------------------------------------------------- receive bounds (issue 12)
UNKNOWN_CMD = 31999  # answered MAV_RESULT_UNSUPPORTED: one COMMAND_ACK per frame handled


def _flood_datagram(h: Harness) -> tuple[bytes, int]:
    """One maximal UDP datagram (65,507 bytes) of valid COMMAND_LONGs, as many as fit (1,488)."""
    one = h.mav.command_long_encode(1, 1, UNKNOWN_CMD, 0, 0, 0, 0, 0, 0, 0, 0).pack(h.mav)
    n = 65_507 // len(one)
    return one * n, n


def _acks(h: Harness) -> int:
    return sum(1 for m in h.take("COMMAND_ACK") if m.command == UNKNOWN_CMD)


def test_one_64kb_datagram_of_commands_is_cut_to_the_frame_budget(h: Harness) -> None:
    from sim_bridge.autopilot import RX_FRAMES_PER_POLL

    datagram, n = _flood_datagram(h)
    assert n == 1488
    dropped0, handled0 = h.ap.stats["rx_dropped_frames"], h.ap.stats["handled"]
    h.inbox.clear()
    h.wire.send(datagram)
    h.step()  # one physics step, one poll
    assert h.ap.links[0].rx_last_poll == RX_FRAMES_PER_POLL
    assert h.ap.stats["handled"] - handled0 == RX_FRAMES_PER_POLL
    assert h.ap.stats["rx_dropped_frames"] - dropped0 == n - RX_FRAMES_PER_POLL
    h.step(3)
    assert _acks(h) == RX_FRAMES_PER_POLL  # the rest was dropped, not queued for later polls
    h.run(1.0)
    assert any("over_budget" in t for t in h.texts())  # and the GCS is told, in the dropped-frames line


def test_many_datagrams_in_one_poll_are_bounded_by_frames_not_datagrams(h: Harness) -> None:
    from sim_bridge.autopilot import RX_FRAMES_PER_POLL

    one = h.mav.command_long_encode(1, 1, UNKNOWN_CMD, 0, 0, 0, 0, 0, 0, 0, 0).pack(h.mav)
    dropped0, unread0 = h.ap.stats["rx_dropped_frames"], h.ap.stats["rx_dropped_datagrams"]
    h.inbox.clear()
    for _ in range(100):
        h.wire.send(one)
    h.step(4)
    assert _acks(h) == RX_FRAMES_PER_POLL
    assert h.ap.stats["rx_dropped_datagrams"] - unread0 == 100 - RX_FRAMES_PER_POLL
    assert h.ap.stats["rx_dropped_frames"] - dropped0 == 100 - RX_FRAMES_PER_POLL


def test_a_spent_time_budget_still_takes_one_chunk_and_counts_the_rest(h: Harness) -> None:
    from sim_bridge.autopilot import RX_CHUNK_FRAMES

    datagram, n = _flood_datagram(h)
    h.inbox.clear()
    h.ap.rx_budget_s = -1.0  # already spent when the poll starts: only the first chunk is parsed
    try:
        before = h.ap.stats["rx_dropped_frames"]
        h.wire.send(datagram)
        h.step()
        assert h.ap.links[0].rx_last_poll == RX_CHUNK_FRAMES
        assert h.ap.stats["rx_dropped_frames"] - before == n - RX_CHUNK_FRAMES  # estimated: same-size frames
    finally:
        h.ap.rx_budget_s = None
    h.step(3)
    assert _acks(h) == RX_CHUNK_FRAMES


def test_frame_prefix_walks_headers_and_skips_garbage() -> None:
    from sim_bridge.autopilot import count_frames, frame_prefix

    mav = M.MAVLink(None, srcSystem=255, srcComponent=190)
    a = mav.heartbeat_encode(6, 8, 0, 0, 0).pack(mav)
    b = mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav)
    buf = a + b"\x00\x11junk" + b + a
    assert count_frames(buf) == 3
    end, k = frame_prefix(buf, 2)
    assert k == 2 and buf[end:] == a
    assert frame_prefix(buf, 5) == (len(buf), 3)
    assert count_frames(b"\x00" * 50) == 0
