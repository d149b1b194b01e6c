"""Starts and watches the real-time swarm's OS processes, and stops them by their own pids.

A crashed process is reported (event + message), not restarted, unless its spec says `restart=True`:
a safety engineer wants to see a crash, not have it hidden. A spec may name a cwd and a uid/gid to run
under (key custody, sitl_core.custody); no child inherits the launcher's $SWARM_SITL_KEY_* overrides. Shutdown sends SIGTERM to each child,
waits, then SIGKILLs what is left: every process started here is stopped here, by pid.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from sitl_core.custody import KEY_ENV_PREFIX  # key overrides (sitl_core.keys): a child gets only its spec's


@dataclass
class ProcSpec:
    name: str  # e.g. "agent0.sim_bridge"
    argv: list[str]
    log: Path
    restart: bool = False
    env: dict[str, str] = field(default_factory=dict)
    cwd: Path | None = None  # None: the launcher's
    user: int | None = None  # run as this uid/gid with no supplementary groups (the launcher is root)
    group: int | None = None


@dataclass
class Proc:
    spec: ProcSpec
    popen: subprocess.Popen[bytes]
    started: float
    restarts: int = 0
    exit_code: int | None = None


class Supervisor:
    def __init__(self, on_event: Callable[[dict], None] | None = None) -> None:
        self.procs: dict[str, Proc] = {}
        self.on_event = on_event or (lambda e: None)

    def start(self, spec: ProcSpec) -> Proc:
        spec.log.parent.mkdir(parents=True, exist_ok=True)
        logf = open(spec.log, "ab")  # noqa: SIM115 - the child owns it for its lifetime
        env = {k: v for k, v in os.environ.items() if not k.startswith(KEY_ENV_PREFIX)}
        env.update(PYTHONUNBUFFERED="1", **spec.env)
        # user/group: set after the chdir to cwd (CPython's child does chdir, setgroups, setregid, setreuid in
        # that order), so a cwd only the launcher can reach is still the child's; extra_groups=[] drops root's.
        try:
            popen = subprocess.Popen(spec.argv, stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     env=env, start_new_session=True, cwd=spec.cwd, user=spec.user,
                                     group=spec.group, extra_groups=[] if spec.user is not None else None)
        finally:
            logf.close()
        proc = Proc(spec, popen, time.monotonic())
        self.procs[spec.name] = proc
        return proc

    def poll(self) -> list[Proc]:
        """Check children; report the ones that ended since the last call (and restart if asked)."""
        ended = []
        for name, p in list(self.procs.items()):
            if p.exit_code is not None:
                continue
            code = p.popen.poll()
            if code is None:
                continue
            p.exit_code = code
            ended.append(p)
            self.on_event({"event": "process_exit", "process": name, "code": code, "log": str(p.spec.log)})
            if p.spec.restart and code != 0:
                newp = self.start(p.spec)
                newp.restarts = p.restarts + 1
                self.on_event({"event": "process_restart", "process": name, "restarts": newp.restarts})
        return ended

    def signal(self, name: str, sig: int) -> None:
        """Deliver a signal to one child (fault injection: SIGKILL, SIGSTOP, SIGCONT)."""
        p = self.procs[name]
        if p.exit_code is None:
            os.kill(p.popen.pid, sig)

    def stop_all(self, timeout_s: float = 5.0) -> None:
        live = [p for p in self.procs.values() if p.popen.poll() is None]
        for p in live:
            try:
                os.kill(p.popen.pid, signal.SIGCONT)  # a stopped child cannot handle SIGTERM
                os.kill(p.popen.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + timeout_s
        for p in live:
            try:
                p.popen.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(p.popen.pid, signal.SIGKILL)
                p.popen.wait()
            p.exit_code = p.popen.returncode


def python_module(module: str, *args: str) -> list[str]:
    """argv running `python -m module args` with this interpreter (the same venv)."""
    return [sys.executable, "-m", module, *args]
