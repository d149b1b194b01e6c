"""A real-time run's ports stay out of the kernel's ephemeral range, and each test run gets its own.

Why (tests/swarm_sitl/test_parity.py's lying-companion run once counted rejected_unsigned 6277 where lockstep
counts 0, ≈ 195.5 frames/s, one vehicle's GCS-profile stream, × 32 s, the run): its offset 33000+100·(pid % 40)
put every port inside the ephemeral range (32768..60999 here). The vehicle streams its API link to 14540+N+i
whether or not a client is bound there, and the OS hands ports of that range to any socket as its source port,
a run's own udpout links too (the companion's FMU link, the gateway's autopilot link): the one given 14540+N+i
took the vehicle's whole unsigned stream on a signed link. The first test shows, with the real parts, that
a udpout link now drops such a stream as foreign.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import VehicleProcess, free_udp_port, wait_until
from rt_ports import STEP, claim_port_offset, run_ports

from sitl_core.links import UdpLink
from sitl_core.mav import MavEndpoint
from swarm_sitl.realtime import PORT_OFFSET_ENV, ephemeral_ports, max_port_offset, ports_from_env

ROOT = Path(__file__).resolve().parents[2]


def test_a_signed_link_given_the_api_port_by_the_os_drops_the_vehicles_stream_as_foreign() -> None:
    """A signed udpout link (as the companion's FMU link is) on the source port the OS chose; a real vehicle
    whose API port happens to be that number streams into it. Its unsigned stream used to land on the signed
    link (counted rejected_unsigned: the parity run's 6277); a udpout link now hears only the peer it sends
    to (sitl_core.links), so the stream is dropped before any parsing, counted as foreign."""
    link = MavEndpoint(UdpLink(f"udpout://127.0.0.1:{free_udp_port()}"), 1, 191, key=os.urandom(32))
    given = link.link._sock.getsockname()[1]  # type: ignore[attr-defined]
    try:
        with VehicleProcess(["--id", "0", "--gcs", f"udpout://127.0.0.1:{free_udp_port()}",
                             "--api", f"udpout://127.0.0.1:{given}", "--speed", "1"]):
            assert wait_until(lambda: (link.recv(), link.link.foreign)[1] > 50, 20.0, 0.05)  # type: ignore[attr-defined]
    finally:
        link.link.close()
    assert link.counters.received == link.counters.rejected_unsigned == link.counters.accepted_signed == 0


def test_an_offset_that_reaches_the_ephemeral_range_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    lo, hi = ephemeral_ports()
    top = max_port_offset()
    monkeypatch.setenv(PORT_OFFSET_ENV, str(top))
    assert max(run_ports(top)) < lo and ports_from_env().offset == top
    for bad in (top + 1, 33000, -1):
        monkeypatch.setenv(PORT_OFFSET_ENV, str(bad))
        with pytest.raises(ValueError, match=f"0..{top} .*ephemeral range"):
            ports_from_env()


def test_the_launcher_says_so_in_one_line(tmp_path: Path) -> None:
    p = subprocess.run([sys.executable, "-m", "swarm_sitl", "run", "--no-dashboard", "--agents", "1", "--out",
                        str(tmp_path / "run"), "--keys", str(tmp_path / "keys")], cwd=ROOT, capture_output=True,
                       text=True, timeout=120, env={**os.environ, PORT_OFFSET_ENV: "33000"})  # fmt: skip
    assert p.returncode != 0 and "ephemeral range" in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert not (tmp_path / "run").exists()


def test_each_claim_is_a_fresh_slot_below_the_ephemeral_range_that_no_other_process_gets() -> None:
    mine = [claim_port_offset(3) for _ in range(3)]
    assert len(set(mine)) == 3 and all(off % STEP == 0 for off in mine)
    assert all(max(run_ports(off)) < ephemeral_ports()[0] for off in mine)
    # Another test process claims at the same time: never one of this process's slots.
    code = ("import sys; sys.path.insert(0, 'tests'); from rt_ports import claim_port_offset; "
            "print(*[claim_port_offset() for _ in range(5)])")
    theirs = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60,
                            check=True).stdout.split()
    assert len(theirs) == 5 and not set(map(int, theirs)) & set(mine)

