"""Shared test fixtures: free loopback ports and a vehicle running as its own OS process.

- `free_udp_port()`: a UDP port on 127.0.0.1 nobody is bound to right now; `free_udp6_port()` the same for
  UDP6 (an interface-local multicast SMI's port): both handed out by the OS, so two test processes at
  once do not pick the same one as a formula of their pids can.
- `python_for_parts`: an interpreter other uids can run (custody_python), or the test is skipped.
- `VehicleProcess` / `start_vehicle(...)`: starts `python -m sim_bridge` with the given options, waits
  for its "ready" line, and stops it by its pid (SIGTERM, then SIGKILL after 5 s). Use it in a `with`
  block or through the `vehicle_process` fixture factory, so the process dies even when a test fails.
"""

from __future__ import annotations

import os
import select
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from custody_python import other_user_python

ROOT = Path(__file__).resolve().parents[1]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def free_udp6_port() -> int:
    with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as s:
        s.bind(("::", 0))
        return int(s.getsockname()[1])


class VehicleProcess:
    """`python -m sim_bridge ARGS...` as a child process, stopped by pid on exit."""

    def __init__(self, args: list[str], ready_timeout_s: float = 20.0) -> None:
        self.args = args
        self.stdout = ""
        self.stderr = ""
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sim_bridge", *args], cwd=ROOT, stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        assert self.proc.stdout is not None
        self.ready_line = ""
        # Wait for the ready line, but not forever: a process that hangs in setup fails the test.
        if select.select([self.proc.stdout], [], [], ready_timeout_s)[0]:
            self.ready_line = self.proc.stdout.readline()
        if "ready" not in self.ready_line:
            self.stop()
            raise RuntimeError(f"vehicle did not start: {self.ready_line!r} {self.stderr[-2000:]}")

    @property
    def pid(self) -> int:
        return self.proc.pid

    def stop(self, timeout_s: float = 5.0) -> int:
        """SIGTERM the process by pid, wait, SIGKILL if it hangs; returns its exit code."""
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                os.kill(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        out, err = self.proc.communicate()
        self.stdout, self.stderr = out or "", err or ""
        return int(self.proc.returncode)

    def __enter__(self) -> VehicleProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


@pytest.fixture
def vehicle_process() -> Iterator[type[VehicleProcess]]:
    """Factory: `vp = vehicle_process(["--id", "0", ...])`; every process started is stopped at teardown."""
    started: list[VehicleProcess] = []

    def start(args: list[str]) -> VehicleProcess:
        vp = VehicleProcess(args)
        started.append(vp)
        return vp

    yield start  # type: ignore[misc]
    for vp in started:
        vp.stop()


def wait_until(pred: Callable[[], object], timeout_s: float, period_s: float = 0.05) -> bool:
    """Poll `pred()` until true or the wall-clock timeout passes."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(period_s)
    return bool(pred())


@pytest.fixture(scope="module")
def python_for_parts() -> Iterator[str]:
    """The key-custody tests' interpreter for parts under their own uids (needs root)."""
    with other_user_python() as py:
        if py is None:
            pytest.skip("uid custody needs root and an interpreter other uids can run")
        yield py
