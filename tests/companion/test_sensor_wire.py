"""The proximity sensor's wire (companion.sensor_wire): what decodes, what is refused whole, and the
companion's end of it on a real loopback socket (refused and counted, never raised, the next good scan
still taken, its time on the receiver's clock)."""

from __future__ import annotations

import math
import socket
import struct
from types import SimpleNamespace

import pytest

from companion import sensor_wire
from companion.odcas import Contact
from companion.sensor_wire import (
    CONTACT,
    HEADER,
    MAGIC,
    MAX_CONTACTS,
    Scan,
    SensorInput,
    SensorPort,
    SensorWireError,
    decode,
    encode,
)
from tests.conftest import free_udp_port

C1 = Contact(1, (12.5, -3.0, 0.4), (-4.9, 0.2, 0.0))
C2 = Contact(7, (-30.0, 20.0, -1.5), (0.0, 5.0, 0.1))


def test_a_scan_round_trips_exactly() -> None:
    assert decode(encode(3, 0.1, [C1, C2])) == Scan(3, 0.1, (C1, C2))
    assert decode(encode(4, 0.0, [])) == Scan(4, 0.0, ())
    assert len(encode(1, 0.1, [C1])) == HEADER.size + CONTACT.size


def _raw(age: float = 0.1, n: int | None = None, contacts: list[tuple[float, ...]] | None = None,
         magic: bytes = MAGIC) -> bytes:
    rows = contacts if contacts is not None else [(1, 1.0, 2.0, 0.0, 0.0, 0.0, 0.0)]
    body = b"".join(CONTACT.pack(int(r[0]), *r[1:]) for r in rows)
    return HEADER.pack(magic, 1, age, len(rows) if n is None else n) + body


@pytest.mark.parametrize(("data", "kind"), [
    (b"", "short"),
    (b"PXS1\x00", "short"),
    (_raw(magic=b"PXS0"), "magic"),
    (_raw(n=MAX_CONTACTS + 1), "count"),
    (_raw(n=2), "length"),  # says two, carries one
    (_raw() + b"\x00", "length"),  # one byte too many
    (_raw(age=math.nan), "age"),
    (_raw(age=-0.01), "age"),
    (_raw(age=math.inf), "age"),
    (_raw(age=60.0), "age"),
    (_raw(contacts=[(0, 1.0, 2.0, 0.0, 0.0, 0.0, 0.0)]), "track"),
    (_raw(contacts=[(1, math.nan, 2.0, 0.0, 0.0, 0.0, 0.0)]), "not_finite"),
    (_raw(contacts=[(1, 1.0, 2.0, 0.0, 0.0, -math.inf, 0.0)]), "not_finite"),
    (_raw(contacts=[(1, 1.0, 2.0, 0.0, 0.0, 0.0, 0.0), (2, 5e3, 0.0, 0.0, 0.0, 0.0, 0.0)]), "range"),
    (_raw(contacts=[(1, 1.0, 2.0, 0.0, 400.0, 0.0, 0.0)]), "range"),
])
def test_a_datagram_that_is_not_a_scan_is_refused_whole_naming_the_check(data: bytes, kind: str) -> None:
    with pytest.raises(SensorWireError) as e:
        decode(data)
    assert e.value.kind == kind, str(e.value)
    assert isinstance(e.value, ValueError)


def test_encode_refuses_more_contacts_than_a_datagram_may_carry() -> None:
    with pytest.raises(SensorWireError):
        encode(1, 0.1, [C1] * (MAX_CONTACTS + 1))


def test_the_port_refuses_and_counts_garbage_and_still_takes_the_next_scan_on_its_own_clock() -> None:
    port_no = free_udp_port()
    port = SensorPort(port_no)
    sensed: list[tuple[float, list[Contact]]] = []
    said: list[tuple[float, str, dict]] = []
    feed = SensorInput(port, lambda t, cs: sensed.append((t, cs)), lambda t, ev, f: said.append((t, ev, f)))
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for junk in (b"\xff" * 7, _raw(contacts=[(1, math.nan, 0.0, 0.0, 0.0, 0.0, 0.0)]), b"PXS1" + b"\x00" * 400):
            tx.sendto(junk, ("127.0.0.1", port_no))
        tx.sendto(encode(9, 0.25, [C1]), ("127.0.0.1", port_no))
        for _ in range(200):  # loopback delivery is immediate; poll until all four are in
            feed.step(100.0)
            if port.stats.received == 4:
                break
        assert port.stats.refused == 3 and port.stats.scans == 1
        assert port.stats.reasons == {"short": 1, "not_finite": 1, "length": 1}
        [(scan_t, contacts)] = sensed
        assert contacts == [C1]
        assert scan_t <= 100.0 - 0.25  # its age, and the wait in the socket only makes it older (exactly: below)
        assert [(ev, f["refused"]) for _, ev, f in said] == [("odcas_sensor_refused", 3)]
        # An older scan than the one the layer has (a replay, a reordering) is not taken.
        tx.sendto(encode(10, 2.0, [C2]), ("127.0.0.1", port_no))
        for _ in range(200):
            feed.step(100.01)
            if port.stats.received == 5:
                break
        assert port.stats.stale == 1 and len(sensed) == 1
        assert feed.report()["refused"] == 3
    finally:
        tx.close()
        feed.close()



def test_the_wait_in_the_socket_counts_by_the_kernels_stamp_at_the_callers_speed(monkeypatch: pytest.MonkeyPatch) -> None:
    """scan_t = now - age - (read - kernel stamp) * speed. The real kernel's SO_TIMESTAMP (peeked at as the
    port reads it); only the port's wall clock is a fixed reading 0.4 s after that stamp, so the figure is
    exact (how long scans really wait is a timing: bench/bench_sensor_wire.py)."""
    if sensor_wire.SO_TIMESTAMP is None:
        pytest.skip("no SO_TIMESTAMP on this platform: the wait is not counted (0)")
    port_no = free_udp_port()
    port = SensorPort(port_no)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        tx.sendto(encode(3, 0.25, [C1]), ("127.0.0.1", port_no))
        port.sock.setblocking(True)
        port.sock.settimeout(30.0)  # a bound on a lost datagram, not on time
        _, anc, _, _ = port.sock.recvmsg(sensor_wire.MAX_DATAGRAM + 1, socket.CMSG_SPACE(16), socket.MSG_PEEK)
        port.sock.setblocking(False)
        [(level, kind, data)] = anc
        assert (level, kind) == (socket.SOL_SOCKET, sensor_wire.SO_TIMESTAMP)
        sec, usec = struct.unpack_from("@ll", data)
        monkeypatch.setattr(sensor_wire, "time", SimpleNamespace(time=lambda: sec + usec / 1e6 + 0.4))
        got = port.poll(100.0, speed=2.0)
        assert got is not None and got[0] == pytest.approx(100.0 - 0.25 - 0.4 * 2.0, abs=1e-6)
        # A stamp "in the future" (the wall clock stepped back) counts no wait, never a negative one.
        monkeypatch.setattr(sensor_wire, "time", SimpleNamespace(time=lambda: sec + usec / 1e6 - 5.0))
        tx.sendto(encode(4, 0.1, [C2]), ("127.0.0.1", port_no))
        got = None
        for _ in range(200):  # loopback delivery is immediate; poll until it is in
            got = port.poll(200.0) or got
            if port.stats.received == 2:
                break
        assert got is not None and got[0] == pytest.approx(200.0 - 0.1, abs=1e-9)
        assert port.stats.scans == 2 and port.stats.refused == 0
    finally:
        tx.close()
        port.close()


def test_a_port_pinned_to_its_sensor_refuses_scans_from_any_other_address() -> None:
    # In real time every companion runs on the same host: without the pin, a hostile peer's companion
    # could send B a picture with no contact in it (or a false one) and B's layer would take it.
    feed_tx, intruder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    feed_tx.bind(("127.0.0.1", 0))
    port_no = free_udp_port()
    port = SensorPort(port_no, only_from=("127.0.0.1", feed_tx.getsockname()[1]))
    try:
        intruder.sendto(encode(50, 0.1, []), ("127.0.0.1", port_no))  # newer and empty: "nobody near"
        feed_tx.sendto(encode(9, 0.2, [C1]), ("127.0.0.1", port_no))
        got = None
        for _ in range(200):
            got = port.poll(100.0) or got
            if port.stats.received == 2:
                break
        assert got is not None and list(got[1]) == [C1]
        assert port.stats.refused == 1 and port.stats.reasons == {"foreign": 1} and port.stats.scans == 1
    finally:
        for s in (feed_tx, intruder):
            s.close()
        port.close()
