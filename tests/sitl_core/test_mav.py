"""The signed endpoint refuses what pymavlink's own checks would let through (FACTS.md pitfalls)."""

from __future__ import annotations

import os
import time
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sitl_core.links import UdpLink, memory_pair
from sitl_core.mav import (
    MAX_TIMESTAMP,
    SIGNING_EPOCH_UNIX,
    SIGNING_TICKS_PER_S,
    MavEndpoint,
    load_key,
    signature_fields,
    signing_timestamp,
)


class Clock:
    def __init__(self) -> None:
        self.t = 1.8e9

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def pair():
    a, b = memory_pair()
    key = os.urandom(32)
    clock = Clock()
    tx = MavEndpoint(a, 1, 1, key=key, clock=clock)
    rx = MavEndpoint(b, 2, 1, key=key, clock=clock)
    return tx, rx, a, b, clock


def heartbeat(ep: MavEndpoint):
    return ep.mav.heartbeat_encode(13, 12, 0, 0, 0)


def test_signed_frame_is_accepted(pair):
    tx, rx, *_ = pair
    tx.send(heartbeat(tx))
    msgs = rx.recv()
    assert [m.get_type() for m in msgs] == ["HEARTBEAT"]
    assert rx.counters.accepted_signed == 1


def test_replayed_frame_is_rejected_and_genuine_stream_continues(pair):
    tx, rx, _, b, clock = pair
    buf = tx.send(heartbeat(tx))
    assert len(rx.recv()) == 1
    b._inbox.append(buf)
    assert rx.recv() == []
    assert rx.counters.rejected_replay == 1
    clock.t += 0.01
    tx.send(heartbeat(tx))
    assert len(rx.recv()) == 1


def test_forged_signature_does_not_advance_the_stream_timestamp(pair):
    """A forger's far-future timestamp must not block the genuine stream (pymavlink pitfall)."""
    tx, rx, a, _, clock = pair
    forger = MavEndpoint(a, 1, 1, key=os.urandom(32), clock=lambda: clock.t + 3600)
    forger.send(heartbeat(forger))
    assert rx.recv() == []
    assert rx.counters.rejected_bad_signature == 1
    tx.send(heartbeat(tx))
    assert len(rx.recv()) == 1


def test_unsigned_frames_rejected_unless_allowed(pair):
    _, rx, a, _, _ = pair
    plain = MavEndpoint(a, 1, 1)
    plain.send(heartbeat(plain))
    assert rx.recv() == []
    assert rx.counters.rejected_unsigned == 1
    rx.allow_unsigned = frozenset({0})
    plain.send(heartbeat(plain))
    assert len(rx.recv()) == 1


def test_tampered_payload_with_fixed_crc_fails_signature(pair):
    tx, rx, _, b, _ = pair
    from pymavlink.dialects.v20.common import x25crc

    buf = bytearray(heartbeat(tx).pack(tx.mav))
    buf[12] ^= 0x01  # flip a payload bit, then recompute CRC so only the signature can catch it
    n = 10 + buf[1]
    crc = x25crc(bytes(buf[1:n]))
    crc.accumulate(bytes([50]))  # HEARTBEAT crc_extra
    buf[n : n + 2] = crc.crc.to_bytes(2, "little")
    b._inbox.append(bytes(buf))
    assert rx.recv() == []
    assert rx.counters.rejected_bad_signature == 1


def test_garbage_and_truncated_frames_are_counted_not_raised(pair):
    tx, rx, _, b, clock = pair
    b._inbox.extend([b"\xfd\x09\x00", os.urandom(64), b""])
    assert rx.recv() == []
    assert rx.counters.rejected_malformed >= 2
    tx.send(heartbeat(tx))
    assert len(rx.recv()) == 1


def test_udp_loopback_round_trip():
    server = UdpLink("udpin://127.0.0.1:0")
    port = server.local_port
    client = UdpLink(f"udpout://127.0.0.1:{port}")
    try:
        client.send(b"ping")
        for _ in range(200):
            got = server.recv()
            if got:
                break
            time.sleep(0.005)
        assert got == [b"ping"]
        server.send(b"pong")  # udpin answers the peer it heard from
        for _ in range(200):
            back = client.recv()
            if back:
                break
            time.sleep(0.005)
        assert back == [b"pong"]
    finally:
        server.close()
        client.close()


def test_non_loopback_hosts_are_refused():
    from sitl_core.links import LinkError

    with pytest.raises(LinkError, match="not loopback"):
        UdpLink("udpout://10.1.2.3:14550", allow_remote=False)


def test_load_key_accepts_hex_and_rejects_wrong_length_and_open_files(tmp_path):
    good = tmp_path / "k"
    good.write_text(os.urandom(32).hex())
    good.chmod(0o600)
    assert len(load_key(str(good))) == 32
    bad = tmp_path / "bad"
    bad.write_bytes(b"short")
    bad.chmod(0o600)
    with pytest.raises(ValueError, match="64 hex digits or 32 raw bytes"):
        load_key(str(bad))
    good.chmod(0o644)  # the one rule for every key kind (issue 12): group/world-readable is refused
    with pytest.raises(ValueError, match="chmod 600"):
        load_key(str(good))


# ------------------------------------------------------------ signing timestamps (issue #8, probes A1-A4)
DAY_S = 86_400.0


def signed_frame(key: bytes, timestamp: int, sysid: int = 1, compid: int = 1) -> bytes:
    """A HEARTBEAT signed by a key holder with any timestamp it likes (pymavlink's own signing)."""
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.signing.secret_key, mav.signing.sign_outgoing, mav.signing.timestamp = key, True, timestamp
    return bytes(mav.heartbeat_encode(13, 12, 0, 0, 0).pack(mav))


def sent_timestamp(buf: bytes) -> int:
    return signature_fields(buf)[1]


def test_future_timestamp_of_a_key_holder_is_refused_and_blocks_nothing(pair):
    """A1: one frame a day ahead neither blocks the stream it impersonates nor moves our send clock."""
    tx, rx, a, _, clock = pair
    ahead = MavEndpoint(a, 1, 1, key=rx.mav.signing.secret_key, clock=lambda: clock.t + DAY_S)
    ahead.send(heartbeat(ahead))
    assert rx.recv() == []
    assert rx.counters.rejected_timestamp == 1 and rx.counters.rejected_replay == 0
    tx.send(heartbeat(tx))
    assert len(rx.recv()) == 1  # the genuine stream goes on
    assert sent_timestamp(rx.send(heartbeat(rx))) == signing_timestamp(clock.t)


def test_received_timestamps_never_move_our_send_clock(pair):
    """A1: even an accepted frame a little ahead of our clock (within the skew bound) leaves it alone."""
    _, rx, a, _, clock = pair
    ahead = MavEndpoint(a, 1, 1, key=rx.mav.signing.secret_key, clock=lambda: clock.t + 2.0)
    ahead.send(heartbeat(ahead))
    assert len(rx.recv()) == 1
    first = sent_timestamp(rx.send(heartbeat(rx)))
    assert first == signing_timestamp(clock.t)
    assert sent_timestamp(rx.send(heartbeat(rx))) == first + 1  # same clock reading: last sent + 1


def test_ahead_bound_is_a_keyword():
    clock, key, (_, b) = Clock(), os.urandom(32), memory_pair()
    strict = MavEndpoint(b, 2, 1, key=key, clock=clock, max_ahead_s=0.5)
    b._inbox.append(signed_frame(key, signing_timestamp(clock.t + 1.0)))
    assert strict.recv() == [] and strict.counters.rejected_timestamp == 1


def test_top_timestamp_cannot_wrap_our_clock(pair):
    """A2: a frame at 2**48-1 is refused, and our next frames still carry our clock, not 0."""
    _, rx, _, b, clock = pair
    b._inbox.append(signed_frame(rx.mav.signing.secret_key, MAX_TIMESTAMP))
    assert rx.recv() == [] and rx.counters.rejected_timestamp == 1
    assert sent_timestamp(rx.send(heartbeat(rx))) == signing_timestamp(clock.t)


def test_sending_clamps_at_48_bits_instead_of_wrapping():
    """A2: a clock past the 48-bit range signs 2**48-1 (repeats are refused as replays), never 0."""
    top = SIGNING_EPOCH_UNIX + (MAX_TIMESTAMP + 10**6) / SIGNING_TICKS_PER_S
    a, _ = memory_pair()
    ep = MavEndpoint(a, 1, 1, key=os.urandom(32), clock=lambda: top)
    assert [sent_timestamp(ep.send(heartbeat(ep))) for _ in range(3)] == [MAX_TIMESTAMP] * 3


def test_new_stream_lag_is_measured_against_our_clock_and_a_resynchronised_peer_is_accepted(pair):
    """A3: a key holder far ahead cannot poison our notion of now; a peer 70 s behind is refused while
    it lags and accepted once its clock is corrected."""
    _, rx, a, _, clock = pair
    key = rx.mav.signing.secret_key
    poison = MavEndpoint(a, 9, 1, key=key, clock=lambda: clock.t + DAY_S)
    poison.send(heartbeat(poison))
    assert rx.recv() == []
    offset = [-70.0]
    late = MavEndpoint(a, 3, 1, key=key, clock=lambda: clock.t + offset[0])
    late.send(heartbeat(late))
    assert rx.recv() == []
    assert rx.counters.rejected_replay == 1
    offset[0] = 0.0  # its clock catches up (NTP, GNSS time)
    for _ in range(3):
        clock.t += 0.1
        late.send(heartbeat(late))
        assert len(rx.recv()) == 1
    assert rx.counters.accepted_signed == 3


def test_acceptance_window_moves_on_while_idle(pair):
    """A4: a receiver idle for 10 min refuses a 630 s old capture, of a stream it never recorded and of
    one it did."""
    tx, rx, _, b, clock = pair
    key = rx.mav.signing.secret_key
    other = MavEndpoint(memory_pair()[0], 4, 1, key=key, clock=clock)
    unseen = other.send(heartbeat(other))  # captured off the air, never delivered to rx
    tx.send(heartbeat(tx))
    assert len(rx.recv()) == 1  # stream (0, 1, 1) recorded
    clock.t += 0.01
    known = tx.send(heartbeat(tx))
    b._inbox.clear()  # ...and this one captured but lost
    clock.t += 630.0
    b._inbox.extend([unseen, known])
    assert rx.recv() == []
    assert rx.counters.rejected_replay == 2 and rx.counters.accepted_signed == 1
    clock.t += 0.01
    tx.send(heartbeat(tx))
    assert len(rx.recv()) == 1  # fresh frames still pass


def test_keyed_endpoint_without_clock_signs_with_unix_time():
    a, b = memory_pair()
    key = os.urandom(32)
    tx, rx = MavEndpoint(a, 1, 1, key=key), MavEndpoint(b, 2, 1, key=key)
    before = signing_timestamp(time.time())
    ts = sent_timestamp(tx.send(heartbeat(tx)))
    assert before <= ts <= signing_timestamp(time.time())
    assert len(rx.recv()) == 1


def test_a_given_clock_is_the_only_time_read(pair, monkeypatch):
    """Lockstep determinism: with `clock=` the wall clock is never consulted, sending or receiving."""
    tx, rx, *_ = pair

    def no_wall_clock() -> float:
        raise AssertionError("wall clock read")

    monkeypatch.setattr(time, "time", no_wall_clock)
    tx.send(heartbeat(tx))
    assert len(rx.recv()) == 1


def test_a_datagram_of_one_frame_parses_as_pymavlinks_stream_parser_does():
    """`parse` hands a datagram that is exactly one MAVLink 2 frame straight to pymavlink's `decode`;
    the same datagrams through the byte-wise parser (`_parse_stream`) give the same messages, the same
    counters and the same rejections: genuine, tampered, bad-CRC, unknown-id, unsigned, replayed and
    reserved-flag frames, signed and not."""
    import random

    rng = random.Random(7)
    key = os.urandom(32)
    clock = Clock()
    a, wire = memory_pair()
    tx = MavEndpoint(a, 1, 1, key=key, clock=clock)
    plain = MavEndpoint(a, 1, 2)
    datagrams: list[bytes] = []
    for i in range(400):
        clock.t += 0.01
        ep = tx if i % 5 else plain
        msg = rng.choice([
            heartbeat(ep),
            ep.mav.global_position_int_encode(i, 1, 2, 3, 4, 5, 6, 7, 8),
            ep.mav.statustext_encode(3, b"x" * rng.randrange(1, 50)),
            ep.mav.set_position_target_local_ned_encode(i, 1, 1, 1, 0x0DF8, 1.0, 2.0, -3.0, 0, 0, 0, 0, 0, 0, 0, 0),
            ep.mav.param_value_encode(b"FMU_V_SAFE", rng.uniform(0, 9), 9, 40, i),  # a string
            ep.mav.gps_status_encode(3, bytes(range(20)), bytes(20), bytes(20), bytes(20), bytes(20)),  # arrays
            ep.mav.attitude_quaternion_cov_encode(i, [1.0, 0.0, 0.0, 0.0], 0.1, 0.2, 0.3, [0.0] * 9),
            ep.mav.heartbeat_encode(13, 12, 0, 0, 0),
        ])
        ep.send(msg)
        (sent,) = wire.recv()
        buf = bytearray(sent)
        kind = rng.randrange(8)
        if kind == 1:
            buf[rng.randrange(10, len(buf))] ^= 1 << rng.randrange(8)  # payload, CRC or signature
        elif kind == 2:
            buf[7] = 0xEE  # an id this dialect does not know (CRC then wrong as well)
        elif kind == 3:
            buf[2] |= 0x02  # a reserved incompatibility flag
        elif kind == 4 and datagrams:
            datagrams.append(datagrams[-1])  # a replay
        datagrams.append(bytes(buf))

    def run(fast: bool) -> tuple[list[tuple[Any, ...]], dict[str, int], list[tuple[str, int | None]]]:
        _, b = memory_pair()
        seen: list[tuple[str, int | None]] = []
        rx = MavEndpoint(b, 2, 1, key=key, clock=clock, allow_unsigned={0},
                         on_reject=lambda r: seen.append((r.reason, r.msgid)))
        if not fast:
            rx._parse_one = rx._parse_stream  # type: ignore[method-assign]
        got = [(m.get_type(), bytes(m.get_msgbuf()), m.to_dict(), vars(m._header), bytes(m._payload), m._crc,
                m._signed) for dg in datagrams for m in rx.parse(dg)]
        return got, rx.counters.as_dict(), seen

    fast, slow = run(True), run(False)
    assert fast == slow
    assert fast[1]["accepted_signed"] > 100 and fast[1]["rejected_malformed"] > 20 and fast[1]["rejected_replay"] > 10


@pytest.mark.parametrize("signed", [True, False])
def test_frames_sent_are_pymavlinks_own_bytes(signed: bool) -> None:
    """MavEndpoint.send packs through `_pack_v2`; pymavlink's own pack of the same message, from the
    same sequence number and signing state, gives the same frame and leaves the same attributes (common
    and the swarm mesh dialect; payloads with trailing zeros, all zeros, strings)."""
    import random

    from companion.dialect import load_dialect

    rng = random.Random(3)
    for dialect in (mavlink2, load_dialect()):
        a, wire = memory_pair()
        clock = Clock()
        ep = MavEndpoint(a, 7, 191, dialect=dialect, key=os.urandom(32) if signed else None, clock=clock, link_id=3)
        ref = dialect.MAVLink(None, srcSystem=7, srcComponent=191)
        if signed:
            ref.signing.secret_key, ref.signing.sign_outgoing, ref.signing.link_id = ep.mav.signing.secret_key, True, 3
        for i in range(300):
            clock.t += rng.choice([0.0, 1e-6, 0.02])
            name, args = rng.choice([
                ("heartbeat", (18, 8, 0, 0, 4)),
                ("heartbeat", (0, 0, 0, 0, 0)),
                ("set_position_target_local_ned", (i, 1, 1, 1, 0x0DF8, rng.uniform(-9, 9), 0.0, -20.0, *[0] * 8)),
                ("command_long", (1, 1, 400, 0, 1.0, 0, 0, 0, 0, 0, 0)),
                ("statustext", (rng.randrange(8), b"y" * rng.randrange(1, 50))),
                ("global_position_int", (i, rng.randrange(-2**31, 2**31), *[0] * 7)),
            ])
            msg, twin = (getattr(m, f"{name}_encode")(*args) for m in (ep.mav, ref))
            seq0 = ep.mav.seq
            ref.seq = seq0
            buf = ep.send(msg)
            if signed:
                ref.signing.timestamp = signature_fields(buf)[1]
            assert buf == twin.pack(ref) == wire.recv()[0]
            assert msg.get_msgbuf() == twin.get_msgbuf() and msg._payload == twin._payload and msg._crc == twin._crc
            assert vars(msg._header) == vars(twin._header)
            assert "_pack" not in vars(msg)
            if signed:
                assert ep.mav.signing.timestamp == ref.signing.timestamp
