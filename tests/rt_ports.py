"""A port offset for one real-time run of a test ($SWARM_SITL_PORT_OFFSET, swarm_sitl.realtime.Ports).

`claim_port_offset()` gives a slot no other test process on this host holds and this process has not used:
- below the kernel's ephemeral range (swarm_sitl.realtime.max_port_offset), so the OS never hands one of
  the run's fixed ports (the API link's 14540+N+i, which the vehicle streams to whether or not anyone
  listens) to some socket as its source port;
- claimed with a lock file (flock) until this process ends, so a concurrent test process (another suite on
  the same machine) cannot start a run on the same ports, and a straggler of an earlier test of this
  process cannot send into a later test's ports;
- every port of the run free right now (nobody bound, e.g. a live swarm at another offset).
Slots are 100 apart: the ports of two runs of at most MAX_AGENTS agents 100·k apart never coincide.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import socket
import tempfile
from pathlib import Path
from typing import IO

from swarm_sitl.realtime import Ports, max_port_offset

STEP, FIRST = 100, 1100  # the first slot clears the default run (offset 0: 14540..15599) by 40 ports
MAX_AGENTS = 4  # 5 agents: agent 4's relay (15540+N) would be the API port of the slot 1000 above
LOCK_DIR = Path(tempfile.gettempdir()) / "swarm-sitl-test-ports"
_held: dict[int, IO[bytes]] = {}  # offset -> its open lock file (the claim lasts as long as the process)


def run_ports(off: int, agents: int = MAX_AGENTS) -> list[int]:
    """Every UDP port a run of `agents` agents at offset `off` binds or sends to."""
    p = Ports(off)
    per_agent = (p.api, p.relay, p.fmu_ap, p.gw_scm, p.radio, p.smi, p.sensor)
    return [p.gcs, p.hub, p.feed, *(f(i) for i in range(agents) for f in per_agent)]


def _free(port: int) -> bool:
    for family, host in ((socket.AF_INET, "127.0.0.1"), (socket.AF_INET6, "::")):  # the SMI is UDP6
        with socket.socket(family, socket.SOCK_DGRAM) as s:
            try:
                s.bind((host, port))
            except OSError:
                return False
    return True


def claim_port_offset(agents: int = MAX_AGENTS) -> int:
    """A fresh offset for a run of at most MAX_AGENTS agents, held until this process ends."""
    assert agents <= MAX_AGENTS, f"{agents} agents: slots {STEP} apart hold at most {MAX_AGENTS}"
    slots = list(range(FIRST, max_port_offset() + 1, STEP))
    start = os.getpid() % len(slots)  # concurrent processes start their search apart
    LOCK_DIR.mkdir(mode=0o1777, exist_ok=True)
    for off in slots[start:] + slots[:start]:
        if off in _held:
            continue
        f = open(LOCK_DIR / f"{off}.lock", "ab")  # noqa: SIM115 - held open: the lock is the claim
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.close()
            continue
        if not all(_free(port) for port in run_ports(off, agents)):
            with contextlib.suppress(OSError):
                fcntl.flock(f, fcntl.LOCK_UN)
            f.close()
            continue
        _held[off] = f
        return off
    raise RuntimeError(f"no free real-time port slot among {len(slots)} (offsets {slots[0]}..{slots[-1]}): "
                       f"other test processes hold them ({LOCK_DIR})")
