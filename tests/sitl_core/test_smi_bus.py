"""SMI bus factory and authenticated endpoints over real python-can buses."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import can
import cantools
import pytest
from conftest import free_udp6_port, wait_until

from sitl_core.secoc import SmiAuth
from sitl_core.smi_bus import DEFAULT_GROUP, check_multicast_group, open_smi_bus
from sitl_core.smi_endpoint import SmiEndpoint
from swarm_proto import smi
from swarm_proto.errors import SmiBackendUnavailable, SmiConfigError

KEY = bytes(range(16))


@pytest.mark.parametrize(
    "group",
    ["ff15:7079:7468:6f6e:6465:6d6f:6d63:6173", "ff02::1", "ff05::1234", "239.74.163.2", "fe80::1", "::1", "nonsense"],
)
def test_groups_that_could_leave_the_host_are_refused(group: str) -> None:
    with pytest.raises(SmiConfigError):
        check_multicast_group(group)


def test_interface_local_group_is_accepted_and_wider_only_on_request() -> None:
    assert check_multicast_group(DEFAULT_GROUP) == DEFAULT_GROUP
    assert check_multicast_group("ff15::1", allow_wider_scope=True) == "ff15::1"
    with pytest.raises(SmiConfigError, match="interface-local"):
        open_smi_bus("udpmc://[ff15::1]:43999")


def test_socketcan_unavailable_is_a_typed_error() -> None:
    with pytest.raises(SmiBackendUnavailable):
        bus = open_smi_bus("socketcan://vcan0")
        bus.close()  # only reached on a host with vcan0


def test_unknown_scheme_is_refused() -> None:
    with pytest.raises(SmiConfigError, match="expected"):
        open_smi_bus("tcp://127.0.0.1:1")


def _pair(url_a: str, url_b: str, capture: str | None = None) -> tuple[SmiEndpoint, SmiEndpoint]:
    a = SmiEndpoint(open_smi_bus(url_a, capture=capture), SmiAuth(KEY, 0))
    b = SmiEndpoint(open_smi_bus(url_b), SmiAuth(KEY, 0))
    return a, b


def test_virtual_bus_carries_authenticated_frames_and_capture_decodes(tmp_path: Path) -> None:
    cap = tmp_path / "smi.asc"
    fmu, fcs = _pair("virtual://t_virtual", "virtual://t_virtual", capture=str(cap))
    fcs.send(smi.BATTERY, {"Voltage": 22.5, "Current": 14.2, "Soc": 80.0}, now=1.0)
    got = fmu.poll(now=1.0)
    assert len(got) == 1 and got[0][0] == smi.BATTERY
    assert got[0][1] == pytest.approx({"Voltage": 22.5, "Current": 14.2, "Soc": 80.0})
    fmu.send(smi.FMU_HEALTH, {"SigmaProp": 1}, now=1.004)
    assert fcs.poll(now=1.004)[0][1]["SigmaProp"] == 1
    fmu.close()
    fcs.close()
    db = cantools.database.load_file(str(smi.DBC_PATH))
    frames = list(can.LogReader(str(cap)))
    assert [f.arbitration_id for f in frames] == [0x110, 0x018]
    assert all(f.is_fd for f in frames)
    decoded = db.decode_message(frames[0].arbitration_id, frames[0].data)
    assert decoded["Voltage"] == pytest.approx(22.5)


def test_virtual_bus_rejects_unknown_ids_and_forgeries() -> None:
    fmu, fcs = _pair("virtual://t_reject", "virtual://t_reject")
    fcs.bus.send(0x7FF, bytes(24))
    fcs.bus.send(0x110, bytes(24))
    assert fmu.poll(0.0) == []
    assert fmu.rejected == {"unknown_id": 1, "bad_mac": 1}
    fmu.close()
    fcs.close()


def test_udp_multicast_drops_own_frames_in_process() -> None:
    url = f"udpmc://[{DEFAULT_GROUP}]:{free_udp6_port()}"
    a, b = _pair(url, url)
    try:
        a.send(smi.GNSS, {"Hdop": 0.9, "Satellites": 12, "FixType": 3}, 0.0)
        got: list[tuple[str, dict[str, float]]] = []
        assert wait_until(lambda: got.extend(b.poll(0.0)) or got, 20.0, 0.005)
        assert got and got[0][0] == smi.GNSS
        assert a.poll(0.0) == [] and a.bus.dropped_own == 1
    finally:
        a.close()
        b.close()


SENDER = r"""
import sys, time
from swarm_proto import smi
from sitl_core.smi_bus import open_smi_bus
from sitl_core.smi_endpoint import SmiEndpoint
from sitl_core.secoc import SmiAuth
url, n = sys.argv[1], int(sys.argv[2])
ep = SmiEndpoint(open_smi_bus(url), SmiAuth(bytes(range(16)), 0))
sys.stdin.readline()  # the receiver is listening
for i in range(n):
    ep.send(smi.BATTERY, {"Voltage": 20.0 + i * 0.01, "Current": 1.0, "Soc": 50.0}, time.time())
    time.sleep(0.002)  # 500 frames/s: the SMI's real load per agent
ep.bus.bus.send(__import__("can").Message(arbitration_id=0x110, data=bytes(24), is_fd=True, is_extended_id=False))
ep.close()
"""


def test_udp_multicast_between_two_processes_is_authenticated_end_to_end() -> None:
    url = f"udpmc://[{DEFAULT_GROUP}]:{free_udp6_port()}"
    rx = SmiEndpoint(open_smi_bus(url), SmiAuth(KEY, 0))
    proc = subprocess.Popen([sys.executable, "-c", SENDER, url, "300"], stdin=subprocess.PIPE, text=True)
    try:
        assert proc.stdin is not None
        proc.stdin.write("go\n")  # read once the sender has imported: it sends only after
        proc.stdin.flush()
        volts: list[float] = []
        deadline = time.monotonic() + 60.0  # ends when the sender has ended and its last frame is in
        while time.monotonic() < deadline:
            volts += [v["Voltage"] for _, v in rx.poll(0.0)]
            if proc.poll() is not None and rx.rejected["bad_mac"]:
                break
            time.sleep(0.002)
        assert len(volts) >= 200  # loss is allowed, desynchronisation is not
        assert volts == sorted(volts) and volts[0] >= 20.0
        assert rx.rejected["bad_mac"] == 1  # the unauthenticated frame at the end
        assert rx.rejected["replay"] == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(5)
        rx.close()


def test_local_bus_delivers_to_peers_only_and_cleans_up() -> None:
    a, b, c = (open_smi_bus("local://t_local") for _ in range(3))
    a.send(0x110, bytes(24), 1.0)
    assert a.drain() == []  # never its own frame
    got_b, got_c = b.drain(), c.drain()
    assert len(got_b) == len(got_c) == 1 and got_b[0].arbitration_id == 0x110 and got_b[0].is_fd
    for _ in range(5):
        b.send(0x120, bytes(24), 2.0)
    assert len(c.drain(max_frames=3)) == 3 and len(c.drain()) == 2  # bounded drain keeps the rest
    from sitl_core.localbus import _CHANNELS

    for bus in (a, b, c):
        bus.close()
    assert "t_local" not in _CHANNELS


def test_local_acceptance_filter_keeps_other_nodes_frames_out_of_the_queue(tmp_path: Path) -> None:
    """An endpoint with `accept` on local:// sets the bus's acceptance filter: DBC frames meant for
    other nodes are never queued for it (counted in `ignored` as before), its own frames and ids outside
    the DBC still arrive (the latter refused and counted); a capturing node keeps receiving everything."""
    tx = SmiEndpoint(open_smi_bus("local://t_accept"), SmiAuth(KEY, 0))
    rx = SmiEndpoint(open_smi_bus("local://t_accept"), SmiAuth(KEY, 0), accept={smi.BATTERY})
    cap = SmiEndpoint(open_smi_bus("local://t_accept", capture=str(tmp_path / "c.log")), SmiAuth(KEY, 0),
                      accept={smi.BATTERY})
    tx.send(smi.GNSS, {"Hdop": 1.0, "Satellites": 9, "FixType": 3, "Eph": 1.0}, 1.0)
    tx.send(smi.BATTERY, {"Voltage": 22.5, "Current": 14.2, "Soc": 80.0}, 1.0)
    tx.bus.send(0x7FF, bytes(24), 1.0)  # not in the DBC
    assert len(rx.bus.bus._queue) == 2  # type: ignore[attr-defined]  # BATTERY and the unknown id
    assert [name for name, _ in rx.poll(1.0)] == [smi.BATTERY]
    assert rx.ignored == 1 and rx.rejected["unknown_id"] == 1
    assert [name for name, _ in cap.poll(1.0)] == [smi.BATTERY] and cap.ignored == 1 and cap.bus.received == 3
    for ep in (tx, rx, cap):
        ep.close()
