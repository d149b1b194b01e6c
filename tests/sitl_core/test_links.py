"""sitl_core.links.UdpLink: where a udpout socket binds, and that a link whose sends fail says so.

A udpout socket bound to 127.0.0.1 cannot send to another host or container (EINVAL), which silenced
the compose GCS link (issue #11). Nothing here sends off the host: non-loopback destinations are only
bound to, or live inside a network namespace this test creates (root only) on a veth pair whose both
ends stay inside that namespace.
"""

from __future__ import annotations

import logging
import os
import shutil
import socket
import subprocess
import sys
import textwrap
import time
import uuid
from pathlib import Path

import pytest

from sitl_core.links import LinkError, UdpLink, udpout_bind_host

TEST_NET = "192.0.2.1"  # RFC 5737 documentation address: bound to, never sent to


def test_udpout_to_loopback_binds_loopback() -> None:
    link = UdpLink("udpout://127.0.0.1:14999")
    try:
        assert link.local_address[0] == "127.0.0.1" and link.local_port > 0
    finally:
        link.close()


def test_udpout_to_a_non_loopback_destination_binds_the_wildcard() -> None:
    link = UdpLink(f"udpout://{TEST_NET}:14560", allow_remote=True)
    try:
        assert link.local_address[0] == "0.0.0.0"
        assert link.peers == [(TEST_NET, 14560)]  # and still only sends where the URL says
        assert link.sent == 0  # nothing was sent by opening it
    finally:
        link.close()


def test_bind_host_rule() -> None:
    assert udpout_bind_host("127.0.0.1") == "127.0.0.1" and udpout_bind_host("127.3.4.5") == "127.0.0.1"
    assert udpout_bind_host("172.18.0.2") == "0.0.0.0"
    assert udpout_bind_host("::1", socket.AF_INET6) == "::1"
    assert udpout_bind_host("2001:db8::1", socket.AF_INET6) == "::"


def test_non_loopback_destination_still_needs_the_opt_in(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("SWARM_SITL_ALLOW_REMOTE", raising=False)
    with pytest.raises(LinkError, match="not loopback"):
        UdpLink(f"udpout://{TEST_NET}:14560")


def test_a_link_whose_sends_fail_logs_once_and_counts(caplog: pytest.LogCaptureFixture) -> None:
    link = UdpLink("udpout://127.0.0.1:0")  # port 0: every sendto fails with EINVAL, locally
    try:
        with caplog.at_level(logging.WARNING, logger="sitl_core.links"):
            for _ in range(5):
                link.send(b"heartbeat")
        assert link.send_errors == 5 and link.sent == 0
        records = [r for r in caplog.records if r.name == "sitl_core.links"]
        assert len(records) == 1, [r.getMessage() for r in records]
        msg = records[0].getMessage()
        assert "udpout://127.0.0.1:0" in msg and "127.0.0.1:0" in msg and "EINVAL" in msg
        assert link.last_send_error is not None and "EINVAL" in link.last_send_error
        assert link.stats == {"sent": 0, "send_errors": 5, "last_send_error": link.last_send_error}
    finally:
        link.close()


def test_a_healthy_link_logs_nothing(caplog: pytest.LogCaptureFixture) -> None:
    rx = UdpLink("udpin://127.0.0.1:0")
    tx = UdpLink(f"udpout://127.0.0.1:{rx.local_port}")
    try:
        with caplog.at_level(logging.WARNING, logger="sitl_core.links"):
            tx.send(b"x")
        assert tx.sent == 1 and tx.send_errors == 0 and tx.last_send_error is None
        assert not [r for r in caplog.records if r.name == "sitl_core.links"]
    finally:
        rx.close()
        tx.close()


# In a namespace of its own (lo + a veth pair whose both ends stay inside it): the bug and the fix.
_NETNS_SCRIPT = textwrap.dedent(
    """
    import socket, sys, time
    sys.path.insert(0, sys.argv[1])
    from sitl_core.links import UdpLink

    # What compose did: bound to 127.0.0.1, sending to an address on another interface -> EINVAL.
    old = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    old.bind(("127.0.0.1", 0))
    try:
        old.sendto(b"x", ("10.254.0.2", 14560))
        print("old: sent")
    except OSError as e:
        print("old:", e.errno)

    # The fix: the wildcard; the datagram reaches a receiver on v0's own address.
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("10.254.0.1", 0))
    rx.settimeout(2.0)
    link = UdpLink(f"udpout://10.254.0.1:{rx.getsockname()[1]}", allow_remote=True)
    link.send(b"hello")
    data, src = rx.recvfrom(100)
    print("new:", link.local_address[0], data.decode(), link.send_errors)
    # A wildcard-bound udpout listens only to its destination: a stranger on loopback is ignored.
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stranger.sendto(b"stranger", ("127.0.0.1", link.local_port))
    rx.sendto(b"reply", src)
    got = []
    for _ in range(100):
        got += link.recv()
        if got:
            break
        time.sleep(0.01)
    time.sleep(0.05)
    got += link.recv()
    print("recv:", ",".join(g.decode() for g in got))
    """
)


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None, reason="needs root and iproute2 for a netns")
def test_in_a_namespace_loopback_bound_sends_fail_and_wildcard_bound_ones_arrive(tmp_path: Path) -> None:
    ns = f"links-{uuid.uuid4().hex[:8]}"
    if subprocess.run(["ip", "netns", "add", ns], capture_output=True).returncode != 0:
        pytest.skip("ip netns add failed (no network namespaces here)")
    try:
        for cmd in (["link", "set", "lo", "up"], ["link", "add", "v0", "type", "veth", "peer", "name", "v1"],
                    ["addr", "add", "10.254.0.1/24", "dev", "v0"], ["link", "set", "v0", "up"],
                    ["link", "set", "v1", "up"]):  # fmt: skip
            subprocess.run(["ip", "-n", ns, *cmd], check=True, capture_output=True)
        script = tmp_path / "probe.py"
        script.write_text(_NETNS_SCRIPT)
        repo = str(Path(__file__).resolve().parents[2])
        r = subprocess.run(["ip", "netns", "exec", ns, sys.executable, str(script), repo], capture_output=True,
                           text=True, timeout=30)  # fmt: skip
        assert r.returncode == 0, r.stderr
        lines = dict(line.split(": ", 1) for line in r.stdout.strip().splitlines())
        assert lines["old"] == "22"  # EINVAL: the silent failure of issue #11
        assert lines["new"] == "0.0.0.0 hello 0"
        assert lines["recv"] == "reply"
    finally:
        subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def test_a_loopback_udpout_link_hears_only_the_peer_it_sends_to() -> None:
    """Any local process can write to a udpout socket's port (one the OS picked): only the peer's datagrams
    are taken, the rest dropped and counted (`foreign`)."""
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    link = UdpLink(f"udpout://127.0.0.1:{peer.getsockname()[1]}")
    try:
        link.send(b"hello")
        peer.settimeout(5.0)
        _, where = peer.recvfrom(64)
        other.sendto(b"forged", where)
        peer.sendto(b"answer", where)
        got: list[bytes] = []
        end = time.monotonic() + 5.0
        while len(got) < 1 and time.monotonic() < end:
            got += link.recv()
            time.sleep(0.01)
        assert got == [b"answer"] and link.foreign == 1  # the forged datagram came first: already counted
    finally:
        link.close()
        peer.close()
        other.close()
