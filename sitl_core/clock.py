"""Clocks: where a component's `now` comes from.

Components never read the wall clock themselves; a driver hands them `now`. In lockstep the driver
owns a `SimClock` and advances it; in real time a `Pacer` turns the wall clock into simulated time
(with a speed factor) and sleeps so that a loop runs at its rate.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

# Simulated time 0 corresponds to this Unix time unless a run sets its own epoch; it is what MAVLink
# signing timestamps and tlog times are computed from, so lockstep runs stay bit-for-bit repeatable.
DEFAULT_EPOCH_UNIX = 1_800_000_000.0
# A real-time launcher sets this (Unix seconds) in its children's environment so that every process's
# simulated time 0 is the same instant and their event times line up (swarm_sitl.realtime).
START_ENV = "SWARM_SITL_START_UNIX"
# Or a start barrier: each Pacer, at its first wait(), touches "<file>.ready.<pid>" and waits (at most
# BARRIER_TIMEOUT_S) until the launcher, having seen every process ready, writes the epoch into <file>.
START_FILE_ENV = "SWARM_SITL_START_FILE"
BARRIER_TIMEOUT_S = 120.0


@dataclass
class SimClock:
    """Simulated seconds since the run started, advanced only by the lockstep driver."""

    now: float = 0.0
    epoch_unix: float = DEFAULT_EPOCH_UNIX

    def advance(self, dt: float) -> float:
        self.now += dt
        return self.now

    def unix(self) -> float:
        return self.epoch_unix + self.now


class Pacer:
    """Paces a fixed-rate loop against the wall clock; `now` is simulated seconds (speed × wall)."""

    def __init__(self, rate_hz: float, speed: float = 1.0, epoch_unix: float | None = None) -> None:
        if rate_hz <= 0 or speed <= 0:
            raise ValueError("rate_hz and speed must be positive")
        self.period = 1.0 / rate_hz
        self.speed = speed
        self._t0 = time.monotonic()
        self.epoch_unix = time.time() if epoch_unix is None else epoch_unix
        shared = os.environ.get(START_ENV) if epoch_unix is None else None
        self._barrier = os.environ.get(START_FILE_ENV) if epoch_unix is None and not shared else None
        if shared:
            self._start_at_shared_epoch(float(shared))
        elif self._barrier:
            self._t0 = math.inf  # `now` is 0 until the barrier is passed
        self._next = self._t0
        self.overruns = 0

    def _start_at_shared_epoch(self, start_unix: float) -> None:
        """Simulated 0 = `start_unix`. Until then `now` stays 0 and the first `wait()` sleeps up to it: a
        start barrier placed where the loop begins, so a process finishes setting up before time runs."""
        self._t0 = time.monotonic() + (start_unix - time.time())
        self.epoch_unix = start_unix

    def _join_barrier(self, start_file: str) -> None:
        Path(f"{start_file}.ready.{os.getpid()}").touch()
        deadline = time.monotonic() + BARRIER_TIMEOUT_S
        start = time.time()  # if the launcher never answers: start now rather than hang
        while time.monotonic() < deadline:
            try:
                start = float(Path(start_file).read_text())
                break
            except (OSError, ValueError):
                time.sleep(0.01)
        self._start_at_shared_epoch(start)
        self._next = self._t0

    @property
    def now(self) -> float:
        return max(0.0, (time.monotonic() - self._t0) * self.speed)

    def unix(self) -> float:
        return self.epoch_unix + self.now

    def start(self) -> float:
        """Pass the start barrier now (what the first `wait()` would do) and return `epoch_unix`. For a
        component that hands the epoch to its parts: read before the barrier it is this process's own
        start, which differs between processes by how long each waited there."""
        if self._barrier:
            barrier, self._barrier = self._barrier, None
            self._join_barrier(barrier)
        return self.epoch_unix

    def wait(self) -> float:
        """Sleep until the next tick; return simulated `now`. A late tick is counted, not made up."""
        self.start()
        self._next += self.period / self.speed
        delay = self._next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        else:
            self.overruns += 1
            if delay < -0.5:
                self._next = time.monotonic()  # far behind: resynchronise instead of bursting
        return self.now
