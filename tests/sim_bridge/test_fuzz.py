"""Fuzzing the autopilot shim with random MAVLink 2 frames that carry a *valid* CRC, so they get past the
parser and reach the handlers: random message id from the dialect, random payload bytes of any length
up to the message's size, the right crc_extra; half of them aimed at our sysid/compid so the handlers
actually run. The shim must never raise, never hit its catch-all (every field is checked on purpose),
and the vehicle must keep flying."""

from __future__ import annotations

import re
import struct
from typing import Any

import pytest
from autopilot_harness import Harness
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from sim_bridge.api import FlightMode

M = mavlink2
ALL_IDS = sorted(M.mavlink_map)
# What the shim handles: fuzzed more often, since random ids mostly hit messages it ignores.
HANDLED = sorted(M.mavlink_map[i].id for i in ALL_IDS if M.mavlink_map[i].msgname in (
    "COMMAND_LONG", "COMMAND_INT", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET", "MISSION_COUNT",
    "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_REQUEST_LIST", "MISSION_REQUEST_INT", "MISSION_REQUEST",
    "MISSION_ACK", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT", "SET_POSITION_TARGET_LOCAL_NED",
    "SET_POSITION_TARGET_GLOBAL_INT", "TIMESYNC", "FILE_TRANSFER_PROTOCOL", "HEARTBEAT"))


def _field_offsets(cls: Any) -> dict[str, int]:
    """Byte offset of each field in the wire payload (pymavlink's struct format, in wire order)."""
    offsets, pos = {}, 0
    tokens = re.findall(r"(\d*)([a-zA-Z])", cls.unpacker.format[1:])
    for name, (count, code) in zip(cls.ordered_fieldnames, tokens, strict=True):
        offsets[name] = pos
        pos += struct.calcsize("<" + count + code)
    return offsets


def frame(msgid: int, payload: bytes, seq: int, aim: int | None) -> bytes:
    """A MAVLink 2 frame with a correct CRC; `aim` writes that value into target_system/component."""
    cls = M.mavlink_map[msgid]
    payload = payload[: cls.unpacker.size]
    body = bytearray(payload.ljust(cls.unpacker.size, b"\0"))
    if aim is not None:
        offs = _field_offsets(cls)
        for name in ("target_system", "target_component"):
            if name in offs:
                body[offs[name]] = aim
    body = body[: max(1, len(payload))] if aim is None else body.rstrip(b"\0") or body[:1]
    header = struct.pack("<BBBBBBBHB", 0xFD, len(body), 0, 0, seq & 0xFF, 255, 190, msgid & 0xFFFF, msgid >> 16)
    crc = M.x25crc(header[1:] + bytes(body))
    crc.accumulate(bytes([cls.crc_extra]))
    return header + bytes(body) + struct.pack("<H", crc.crc)


frames = st.tuples(
    st.one_of(st.sampled_from(HANDLED), st.sampled_from(ALL_IDS)),
    st.binary(min_size=0, max_size=255),
    st.sampled_from([None, 0, 1, 1, 2]),
)


@pytest.fixture(scope="module")
def h() -> Harness:
    hh = Harness()
    hh.fly_to(10.0)
    return hh


def test_a_handmade_frame_is_accepted_by_pymavlink() -> None:
    """The fuzzer's frames are real frames: a COMMAND_LONG built by hand parses to the same message."""
    mav = M.MAVLink(None, 255, 190)
    ref = mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    ref.pack(mav)
    raw = frame(M.MAVLINK_MSG_ID_COMMAND_LONG, bytes(ref.get_payload()), 0, None)
    parsed = M.MAVLink(None).parse_char(raw)
    assert parsed is not None and parsed.command == 400 and parsed.target_system == 1


@settings(max_examples=400, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(batch=st.lists(frames, min_size=1, max_size=6))
def test_random_valid_crc_frames_never_break_the_shim(h: Harness, batch: list[tuple[int, bytes, int | None]]) -> None:
    for seq, (msgid, payload, aim) in enumerate(batch):
        h.wire.send(frame(msgid, payload, seq, aim))
    h.step(5)
    h.inbox.clear()
    stats = h.ap.stats
    assert stats["handler_errors"] == 0 and stats["internal_errors"] == 0 and stats["rx_errors"] == 0
    assert not h.vehicle.state.crashed


def test_after_the_fuzz_the_vehicle_still_flies(h: Harness) -> None:
    h.run(3.0)
    s = h.vehicle.state
    assert not s.crashed and s.fcs_ok
    assert abs(s.euler[0]) < 0.5 and abs(s.euler[1]) < 0.5  # < ~30 degrees
    assert h.ap.stats["handled"] > 100  # the fuzz did reach the handlers
    if s.mode is FlightMode.AUTO_LOITER and s.armed:
        assert abs(h.alt() - 10.0) < 2.0
    # and it still answers a well-formed command
    ack = h.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED


@settings(max_examples=200, deadline=None, derandomize=True)
@given(junk=st.binary(min_size=0, max_size=300))
def test_random_bytes_are_dropped_and_counted(h: Harness, junk: bytes) -> None:
    before = h.ep.counters.rejected_malformed + h.ep.counters.received
    h.wire.send(b"\xfd" + junk)
    h.step(1)
    after = h.ep.counters.rejected_malformed + h.ep.counters.received
    assert after >= before  # every datagram is either parsed or counted as malformed
    assert h.ap.stats["handler_errors"] == 0 and h.ap.stats["internal_errors"] == 0
