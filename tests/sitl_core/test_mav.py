"""The signed endpoint refuses what pymavlink's own checks would let through (FACTS.md pitfalls)."""

from __future__ import annotations

import os

import pytest

from sitl_core.links import UdpLink, memory_pair
from sitl_core.mav import MavEndpoint, load_key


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
            import time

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


def test_load_key_accepts_hex_and_rejects_wrong_length(tmp_path):
    good = tmp_path / "k"
    good.write_text(os.urandom(32).hex())
    assert len(load_key(str(good))) == 32
    bad = tmp_path / "bad"
    bad.write_bytes(b"short")
    with pytest.raises(ValueError, match="expected 32"):
        load_key(str(bad))
