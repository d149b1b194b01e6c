"""`local://<channel>`: an in-process python-can bus for lockstep, without python-can virtual's copies.

python-can's `virtual` bus deep-copies every frame for every receiver and goes through a locked
queue: ~20 µs per frame and receiver here, which alone would cost a 4-agent lockstep world most of
its ≥10× real-time budget (bench/bench_fmu_latency.py prints both). This bus is a `can.BusABC` like
any other (filters, context manager, shutdown), single-threaded by design (lockstep steps every node
from one thread), and hands the *same* `can.Message` object to every receiver: SMI nodes never
mutate a received frame (they copy `msg.data` into bytes before verifying it).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from typing import Any

import can
from can import CanProtocol

_CHANNELS: dict[str, list[LocalBus]] = {}


class LocalBus(can.BusABC):
    def __init__(self, channel: str = "local-0", rx_queue_size: int = 100_000, **kwargs: Any) -> None:
        super().__init__(channel=channel, **kwargs)
        self.channel_id = channel
        self.channel_info = f"local in-process bus {channel}"
        self._can_protocol = CanProtocol.CAN_FD
        self._queue: deque[can.Message] = deque(maxlen=rx_queue_size)  # a full queue drops the oldest
        # Per other peer: (its queue's append, the ids its acceptance filter drops, the peer).
        self._sinks: tuple[tuple[Callable[[can.Message], None], frozenset[int], LocalBus], ...] = ()
        self._drop: frozenset[int] = frozenset()
        self.filtered = 0  # frames not queued here because of the acceptance filter
        self._peers = _CHANNELS.setdefault(channel, [])
        self._peers.append(self)
        self._rewire()
        self._open = True

    def _rewire(self) -> None:
        """Recompute every peer's sinks after one joined or left (sending is then one loop of appends)."""
        for bus in self._peers:
            bus._sinks = tuple((p._queue.append, p._drop, p) for p in self._peers if p is not bus)

    def set_acceptance(self, drop: frozenset[int]) -> None:
        """A CAN controller's acceptance filter: frames with these ids are not queued for this bus (only
        counted in `filtered`), so its node never spends a drain on them."""
        self._drop = frozenset(drop)
        self._rewire()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self._open:
            raise can.CanOperationError("local bus is shut down")
        frame_id = msg.arbitration_id
        for append, drop, peer in self._sinks:
            if frame_id in drop:
                peer.filtered += 1
            else:
                append(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._queue:
            return self._queue.popleft(), False
        return None, False

    def drain_nowait(self, max_frames: int) -> list[can.Message]:
        """Up to `max_frames` queued frames at once (the SMI drain's fast path; no filters set)."""
        q = self._queue
        if not q:
            return []
        n = len(q)
        if n <= max_frames:
            out = list(q)
            q.clear()
            return out
        return [q.popleft() for _ in range(max_frames)]

    def shutdown(self) -> None:
        if self._open:
            self._open = False
            self._peers.remove(self)
            self._sinks = ()
            self._rewire()
            if not self._peers:
                _CHANNELS.pop(self.channel_id, None)
        super().shutdown()
