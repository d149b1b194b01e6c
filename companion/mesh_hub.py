"""Mesh Hub: a ground relay that plays the radio medium for real-time runs.

Every companion sends its mesh frames to the hub (`--mesh hub://127.0.0.1:PORT`); the hub forwards
each datagram to every other agent it has heard from, dropping it with the same loss model as the
lockstep mesh (`link_model(distance)` from the senders' and receivers' positions in their last
SWARM_AGENT_STATE, plus an extra scenario loss) and delaying it by the model's delay. It never checks
or alters signatures: like a radio it only carries frames, the receivers' MavEndpoints judge them.

    python -m companion.mesh_hub --port 14650 [--loss 0.1] [--range 1000] [--duration 600]

Bounded: at most `MAX_QUEUE` frames wait for delivery (older ones are dropped and counted) and the
loop ends after --duration seconds or on SIGTERM/SIGINT.
"""

from __future__ import annotations

import argparse
import heapq
import math
import signal
import socket
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from companion.dialect import load_dialect
from companion.mesh import LinkModel, radio_link_model

MAX_QUEUE = 20_000


class MeshHub:
    def __init__(self, port: int, link_model: LinkModel, extra_loss: float = 0.0, seed: int = 1,
                 host: str = "127.0.0.1", clock: Callable[[], float] = time.monotonic) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, port))
        self.sock.setblocking(False)
        self.link_model = link_model
        self.extra_loss = extra_loss
        self.rng = np.random.default_rng(seed)
        self.clock = clock
        self.dialect = load_dialect()
        self._parser: Any = self.dialect.MAVLink(None)
        self._parser.robust_parsing = True
        self.addr_of: dict[int, tuple[str, int]] = {}  # mesh sysid -> address
        self.pos: dict[int, tuple[float, float, float]] = {}
        self._queue: list[tuple[float, int, tuple[str, int], bytes]] = []
        self._seq = 0
        self.stats = {"received": 0, "forwarded": 0, "dropped": 0, "overflow": 0}

    @property
    def port(self) -> int:
        return int(self.sock.getsockname()[1])

    def _learn(self, data: bytes, addr: tuple[str, int]) -> int | None:
        try:
            msgs = self._parser.parse_buffer(data) or []
        except Exception:  # a radio carries garbage too; the receivers count it as malformed
            self._parser.buf = bytearray()
            return None
        sysid = None
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                continue
            sysid = m.get_srcSystem()
            if m.get_type() == "SWARM_AGENT_STATE":
                self.pos[sysid] = (float(m.x), float(m.y), float(m.z))
        if sysid is not None:
            self.addr_of[sysid] = addr
        return sysid

    def poll(self) -> None:
        now = self.clock()
        for _ in range(1024):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                continue
            self.stats["received"] += 1
            src = self._learn(data, (addr[0], addr[1]))
            for dst, daddr in sorted(self.addr_of.items()):
                if daddr == addr or dst == src:
                    continue
                d = math.dist(self.pos.get(src or -1, (0, 0, 0)), self.pos.get(dst, (0, 0, 0)))
                p_link, delay = self.link_model(d)
                if self.rng.random() >= (1 - p_link) * (1 - self.extra_loss):
                    self.stats["dropped"] += 1
                    continue
                if len(self._queue) >= MAX_QUEUE:
                    self.stats["overflow"] += 1
                    continue
                heapq.heappush(self._queue, (now + delay, self._seq, daddr, data))
                self._seq += 1
        while self._queue and self._queue[0][0] <= now:
            _, _, daddr, data = heapq.heappop(self._queue)
            try:
                self.sock.sendto(data, daddr)
                self.stats["forwarded"] += 1
            except OSError:
                self.stats["dropped"] += 1

    def run(self, duration_s: float, rate_hz: float = 1000.0) -> None:
        stop = {"flag": False}

        def on_signal(signum: int, frame: Any) -> None:
            stop["flag"] = True

        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)
        end = time.monotonic() + duration_s
        while not stop["flag"] and time.monotonic() < end:
            self.poll()
            time.sleep(1.0 / rate_hz)

    def close(self) -> None:
        self.sock.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m companion.mesh_hub", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--port", type=int, default=14650)
    ap.add_argument("--loss", type=float, default=0.0, help="extra loss probability on every link")
    ap.add_argument("--range", type=float, default=1000.0, help="radio range, m")
    ap.add_argument("--delay", type=float, default=0.002, help="base delay, s")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--duration", type=float, default=600.0)
    a = ap.parse_args(argv)
    hub = MeshHub(a.port, radio_link_model(a.delay, a.range), a.loss, a.seed)
    print(f"mesh hub on 127.0.0.1:{hub.port}, loss {a.loss:.0%}, range {a.range:g} m", flush=True)
    try:
        hub.run(a.duration)
    finally:
        hub.close()
        print(f"mesh hub stopped: {hub.stats}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
