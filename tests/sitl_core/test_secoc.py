"""SecOC-like SMI authentication: what is accepted, what is refused and why."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from sitl_core import secoc
from swarm_proto.errors import SmiConfigError

KEY = bytes(range(16))
AUTH_LEN = 10
CAN_ID = 0x110


def _pair(**kw: object) -> tuple[secoc.SmiAuth, secoc.SmiAuth]:
    return secoc.SmiAuth(KEY, 3), secoc.SmiAuth(KEY, 3, **kw)  # type: ignore[arg-type]


def test_authentic_frames_pass_and_carry_the_payload() -> None:
    tx, rx = _pair()
    payload = b"0123456789"
    frame = tx.protect(CAN_ID, payload)
    assert len(frame) == AUTH_LEN + secoc.TRAILER_LEN
    assert rx.verify(CAN_ID, frame, AUTH_LEN) == payload
    assert rx.accepted == 1 and rx.rejected_total == 0


def test_replayed_frame_is_refused_and_counted() -> None:
    tx, rx = _pair()
    frame = tx.protect(CAN_ID, b"A" * AUTH_LEN)
    assert rx.verify(CAN_ID, frame, AUTH_LEN) is not None
    assert rx.verify(CAN_ID, frame, AUTH_LEN) is None
    older = tx.protect(CAN_ID, b"B" * AUTH_LEN), tx.protect(CAN_ID, b"C" * AUTH_LEN)
    assert rx.verify(CAN_ID, older[1], AUTH_LEN) is not None
    assert rx.verify(CAN_ID, older[0], AUTH_LEN) is None  # out-of-order old frame = replay
    assert rx.rejected["replay"] == 2


@pytest.mark.parametrize("byte", [0, 5, AUTH_LEN, AUTH_LEN + 3, AUTH_LEN + secoc.FV_LEN, AUTH_LEN + 13])
def test_any_flipped_bit_is_refused(byte: int) -> None:
    tx, rx = _pair()
    frame = bytearray(tx.protect(CAN_ID, b"Z" * AUTH_LEN))
    frame[byte] ^= 0x01
    assert rx.verify(CAN_ID, bytes(frame), AUTH_LEN) is None
    assert rx.rejected["bad_mac"] == 1
    # The refused frame changed nothing: the genuine one still passes afterwards.
    frame[byte] ^= 0x01
    assert rx.verify(CAN_ID, bytes(frame), AUTH_LEN) is not None


def test_forgery_without_the_key_fails() -> None:
    rx = secoc.SmiAuth(KEY, 3)
    forger = secoc.SmiAuth(bytes(16), 3, freshness_start=10**9)
    assert rx.verify(CAN_ID, forger.protect(CAN_ID, b"F" * AUTH_LEN), AUTH_LEN) is None
    assert rx.rejected["bad_mac"] == 1


def test_a_forged_future_freshness_cannot_block_the_genuine_stream() -> None:
    tx, rx = _pair()
    forged = bytearray(tx.protect(CAN_ID, b"x" * AUTH_LEN))
    forged[AUTH_LEN : AUTH_LEN + secoc.FV_LEN] = (secoc.FV_MAX).to_bytes(secoc.FV_LEN, "little")
    assert rx.verify(CAN_ID, bytes(forged), AUTH_LEN) is None
    assert rx.verify(CAN_ID, tx.protect(CAN_ID, b"y" * AUTH_LEN), AUTH_LEN) is not None


def test_frames_are_bound_to_their_id_and_agent() -> None:
    tx, rx = _pair()
    frame = tx.protect(CAN_ID, b"q" * AUTH_LEN)
    assert rx.verify(CAN_ID + 1, frame, AUTH_LEN) is None
    other_agent = secoc.SmiAuth(KEY, 4)
    assert other_agent.verify(CAN_ID, frame, AUTH_LEN) is None


def test_lost_frames_never_desynchronise() -> None:
    tx, rx = _pair()
    for i in range(5000):
        frame = tx.protect(CAN_ID, i.to_bytes(AUTH_LEN, "big"))
        if i % 97 < 60:  # long bursts lost
            continue
        assert rx.verify(CAN_ID, frame, AUTH_LEN) == i.to_bytes(AUTH_LEN, "big")
    assert rx.rejected_total == 0


def test_short_frame_is_refused_by_length() -> None:
    _, rx = _pair()
    assert rx.verify(CAN_ID, b"\x00" * (AUTH_LEN + 3), AUTH_LEN) is None
    assert rx.rejected["length"] == 1


def test_restarted_sender_seeded_from_wall_clock_stays_ahead() -> None:
    rx = secoc.SmiAuth(KEY, 3)
    first = secoc.SmiAuth(KEY, 3, freshness_start=secoc.wallclock_freshness(1_800_000_000.0))
    for _ in range(1000):  # 4 s at 250 Hz
        assert rx.verify(CAN_ID, first.protect(CAN_ID, b"a" * AUTH_LEN), AUTH_LEN)
    restarted = secoc.SmiAuth(KEY, 3, freshness_start=secoc.wallclock_freshness(1_800_000_004.0))
    assert rx.verify(CAN_ID, restarted.protect(CAN_ID, b"b" * AUTH_LEN), AUTH_LEN)


def test_new_receiver_refuses_an_old_recording_when_given_a_floor() -> None:
    old = secoc.SmiAuth(KEY, 3, freshness_start=1000).protect(CAN_ID, b"o" * AUTH_LEN)
    rx = secoc.SmiAuth(KEY, 3, min_first_freshness=lambda: 50_000)
    assert rx.verify(CAN_ID, old, AUTH_LEN) is None
    assert rx.rejected["stale_first"] == 1


def test_key_file_is_created_private_and_loads(tmp_path: Path) -> None:
    path = secoc.generate_key_file(tmp_path / "agent0.smi.key")
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    key = secoc.load_key(path)
    assert len(key) == 16
    with pytest.raises(SmiConfigError, match="exists"):
        secoc.generate_key_file(path)
    assert secoc.load_key(secoc.generate_key_file(path, overwrite=True)) != key


def test_key_file_checks(tmp_path: Path) -> None:
    loose = tmp_path / "loose.key"
    loose.write_text("00" * 16)
    os.chmod(loose, 0o644)
    with pytest.raises(SmiConfigError, match="chmod 600"):
        secoc.load_key(loose)
    short = tmp_path / "short.key"
    short.write_text("abcd")
    os.chmod(short, 0o600)
    with pytest.raises(SmiConfigError, match="hex digits"):
        secoc.load_key(short)
    with pytest.raises(SmiConfigError, match="swarm-sitl keys"):
        secoc.load_key(tmp_path / "missing.key")
    with pytest.raises(SmiConfigError):
        secoc.SmiAuth(b"short", 0)
