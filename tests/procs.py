"""Stopping a process a test started, by its id: SIGTERM, a grace to end on its own, then SIGKILL
(of its process group too when `group`: a launcher started with start_new_session=True leads one)."""

from __future__ import annotations

import os
import signal
import subprocess


def stop(p: subprocess.Popen[bytes], grace_s: float = 20.0, group: bool = False) -> None:
    if p.poll() is not None:
        return
    os.kill(p.pid, signal.SIGTERM)
    try:
        p.wait(grace_s)
    except subprocess.TimeoutExpired:
        if group:
            os.killpg(p.pid, signal.SIGKILL)
        else:
            os.kill(p.pid, signal.SIGKILL)
        p.wait()
