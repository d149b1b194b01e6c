"""Optional mesh encryption (companion/aead.py): members read the air, nobody else, and nothing is reused."""

from __future__ import annotations

from companion.aead import MAGIC, NONCE_LEN, AeadLink
from sitl_core.links import memory_pair

KEY = bytes(range(32))


def test_members_read_each_other_and_outsiders_read_nothing() -> None:
    a_end, b_end = memory_pair()
    a, b = AeadLink(a_end, KEY, 0), AeadLink(b_end, KEY, 1)
    frame = b"\xfd\x10" + bytes(30)
    a.send(frame)
    a.send(frame)
    assert b.recv() == [frame, frame]
    # On the air: neither the plaintext nor a repeated nonce (the same frame twice gives two ciphertexts).
    c_end, d_end = memory_pair()
    spy = AeadLink(c_end, KEY, 0)
    spy.send(frame)
    spy.send(frame)
    wire = d_end.recv()
    assert all(frame not in w for w in wire) and wire[0][: 2 + NONCE_LEN] != wire[1][: 2 + NONCE_LEN]


def test_what_does_not_open_is_dropped_and_counted() -> None:
    a_end, b_end = memory_pair()
    b = AeadLink(b_end, KEY, 1)
    outsider = AeadLink(a_end, bytes(32), 0)  # another key
    outsider.send(b"\xfd" + bytes(20))
    a_end.send(b"\xfd" + bytes(40))  # a plain MAVLink frame
    a_end.send(MAGIC + bytes(5))  # too short
    sealed, plain = memory_pair()
    member = AeadLink(sealed, KEY, 0)
    member.send(b"\xfd" + bytes(20))
    tampered = bytearray(plain.recv()[0])
    tampered[-1] ^= 1
    a_end.send(bytes(tampered))
    assert b.recv() == [] and b.rejected_aead == 4
