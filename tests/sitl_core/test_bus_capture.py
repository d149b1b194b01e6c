"""The SMI capture's own .log writer must write exactly what python-can's CanutilsLogWriter writes."""

from __future__ import annotations

from pathlib import Path

import can

from sitl_core.localbus import LocalBus
from sitl_core.smi_bus import SmiBus


def _frames() -> list[can.Message]:
    fd = dict(is_extended_id=False, is_fd=True)
    return [
        can.Message(timestamp=5.0, arbitration_id=0x101, data=bytes(range(48)), is_rx=False, **fd),
        can.Message(timestamp=4.0, arbitration_id=0x102, data=b"\x01\xff" * 12, is_rx=True, **fd),  # older: clamped
        can.Message(timestamp=6.25, arbitration_id=0x7FF, data=b"", is_rx=False, **fd),
        can.Message(timestamp=7.0, arbitration_id=0x1ABCDE, data=b"\x00" * 8, is_extended_id=True),  # fallback
        can.Message(timestamp=7.5, arbitration_id=0x10, data=b"\x02" * 16, is_fd=True, bitrate_switch=True),
        can.Message(timestamp=8.0, arbitration_id=0x11, data=b"\x03", channel=2, is_fd=True),
    ]


def test_fast_log_writer_matches_python_can(tmp_path: Path) -> None:
    ref_path, fast_path = tmp_path / "ref.log", tmp_path / "fast.log"
    ref = can.Logger(str(ref_path))
    for m in _frames():
        ref.on_message_received(m)
    ref.stop()
    bus = SmiBus(LocalBus(channel="t_capture_fmt"), "local://t_capture_fmt", capture=str(fast_path))
    assert bus._log_line is not None  # the fast path is the one under test
    for m in _frames():
        bus._capture(m)
    bus.close()
    assert fast_path.read_text() == ref_path.read_text()
    back = list(can.LogReader(str(fast_path)))
    assert [m.arbitration_id for m in back] == [m.arbitration_id for m in _frames()]
    assert bytes(back[0].data) == bytes(range(48)) and back[0].is_fd


def test_local_bus_capture_records_sent_and_received(tmp_path: Path) -> None:
    cap = tmp_path / "smi.log"
    a = SmiBus(LocalBus(channel="t_capture_rx"), "local://t_capture_rx", capture=str(cap))
    b = SmiBus(LocalBus(channel="t_capture_rx"), "local://t_capture_rx")
    assert a.send(0x101, b"\x11" * 24, 1.0)
    assert b.send(0x202, b"\x22" * 24, 1.5) and b.send(0x101, b"\x33" * 24, 1.6)  # 0x101 is a's own id
    got = a.drain()
    assert [m.arbitration_id for m in got] == [0x202]
    assert a.dropped_own == 1 and a.received == 1
    a.close()
    b.close()
    lines = cap.read_text().splitlines()
    assert [ln.split()[2][:3] for ln in lines] == ["101", "202"]
    assert lines[0].endswith(" T") and lines[1].startswith("(1.500000) vcan0 202##0")
