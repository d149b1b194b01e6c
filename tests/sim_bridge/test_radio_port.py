"""The vehicle's radio as the companion's mesh modem in real time (sim_bridge/radio_port.py), on real UDP."""

from __future__ import annotations

import time

from sim_bridge.radio_port import RadioPort
from sitl_core.links import UdpLink


def _pump(radio: RadioPort, now: float, seconds: float = 0.2) -> None:
    """Polls the radio for `seconds` of wall time, and at least once: a test preempted past the whole span
    still has the radio read what was sent to it before (loopback UDP is queued by the time sendto returns)."""
    end = time.monotonic() + seconds  # bounded
    while True:
        radio.poll(now)
        if time.monotonic() >= end:
            return
        time.sleep(0.01)


def test_relays_both_ways_and_knows_when_it_last_heard_the_air() -> None:
    hub = UdpLink("udpin://127.0.0.1:0")  # the air: answers whoever wrote
    probe = UdpLink("udpin://127.0.0.1:0")
    listen = f"127.0.0.1:{probe.local_port}"
    probe.close()
    radio = RadioPort(listen, f"127.0.0.1:{hub.local_port}")
    companion = UdpLink(f"udpout://{listen}")
    try:
        assert radio.heartbeat_age(5.0) is None  # never heard anything
        companion.send(b"\xfdup")
        _pump(radio, 1.0)
        assert hub.recv() == [b"\xfdup"] and radio.up == 1
        assert radio.heartbeat_age(1.0) is None  # its own transmissions are not heard from the air
        hub.send(b"\xfddown")
        _pump(radio, 2.0)
        assert companion.recv() == [b"\xfddown"] and radio.down == 1
        assert radio.heartbeat_age(2.0) == 0.0 and radio.heartbeat_age(4.5) == 2.5
    finally:
        for x in (radio, companion, hub):
            x.close()


def test_a_burst_beyond_the_bound_is_dropped_and_counted() -> None:
    hub = UdpLink("udpin://127.0.0.1:0")
    probe = UdpLink("udpin://127.0.0.1:0")
    listen = f"127.0.0.1:{probe.local_port}"
    probe.close()
    radio = RadioPort(listen, f"127.0.0.1:{hub.local_port}", max_frames=5)
    companion = UdpLink(f"udpout://{listen}")
    try:
        for k in range(20):
            companion.send(bytes([0xFD, k]))
        time.sleep(0.05)
        radio.poll(0.0)
        assert radio.up == 5 and radio.dropped == 15
        time.sleep(0.05)
        assert len(hub.recv()) == 5
    finally:
        for x in (radio, companion, hub):
            x.close()


def test_only_its_own_companion_speaks_through_the_radio_or_hears_it() -> None:
    # Another local process (a hostile companion writing to B's radio port) neither gets its frames on
    # the air as B nor takes B's downlink: the first writer is the radio's companion, as on its wire.
    hub = UdpLink("udpin://127.0.0.1:0")
    probe = UdpLink("udpin://127.0.0.1:0")
    listen = f"127.0.0.1:{probe.local_port}"
    probe.close()
    radio = RadioPort(listen, f"127.0.0.1:{hub.local_port}")
    companion, intruder = UdpLink(f"udpout://{listen}"), UdpLink(f"udpout://{listen}")
    try:
        companion.send(b"\xfdmine")
        _pump(radio, 1.0)
        intruder.send(b"\xfdforged")
        _pump(radio, 1.1)
        assert hub.recv() == [b"\xfdmine"] and radio.up == 1 and radio.foreign == 1
        hub.send(b"\xfddown")
        _pump(radio, 1.2)
        assert companion.recv() == [b"\xfddown"] and intruder.recv() == []
    finally:
        for x in (radio, companion, intruder, hub):
            x.close()


def test_a_second_process_cannot_bind_the_radios_port() -> None:
    import pytest

    probe = UdpLink("udpin://127.0.0.1:0")
    listen = f"127.0.0.1:{probe.local_port}"
    probe.close()
    radio = RadioPort(listen, "127.0.0.1:9")
    try:
        with pytest.raises(OSError):
            UdpLink(f"udpin://{listen}")  # with SO_REUSEADDR it bound, and shared the companion's frames
    finally:
        radio.close()
