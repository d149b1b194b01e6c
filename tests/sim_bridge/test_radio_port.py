"""The vehicle's radio as the companion's mesh modem in real time (sim_bridge/radio_port.py), on real UDP."""

from __future__ import annotations

import time

from sim_bridge.radio_port import RadioPort
from sitl_core.links import UdpLink


def _pump(radio: RadioPort, now: float, seconds: float = 0.2) -> None:
    end = time.monotonic() + seconds  # bounded
    while time.monotonic() < end:
        radio.poll(now)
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
