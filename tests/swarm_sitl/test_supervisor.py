"""The supervisor reports a crashed child and stops every child it started, by pid."""

from __future__ import annotations

import signal
import sys

from swarm_sitl.supervisor import ProcSpec, Supervisor


def test_crash_is_reported_and_stop_all_ends_the_rest(tmp_path):
    events: list[dict] = []
    sup = Supervisor(on_event=events.append)
    sleeper = sup.start(ProcSpec("sleeper", [sys.executable, "-c", "import time; time.sleep(30)"], tmp_path / "s.log"))
    crasher = sup.start(ProcSpec("crasher", [sys.executable, "-c", "raise SystemExit(3)"], tmp_path / "c.log"))
    crasher.popen.wait(10)
    ended = sup.poll()
    assert [p.spec.name for p in ended] == ["crasher"]
    assert events == [{"event": "process_exit", "process": "crasher", "code": 3, "log": str(tmp_path / "c.log")}]
    sup.signal("sleeper", signal.SIGSTOP)  # a frozen child must still be stoppable
    sup.stop_all(timeout_s=5)
    assert sleeper.popen.poll() is not None
    assert sup.poll() == []  # nothing reported twice


def test_a_restarted_child_is_reported_as_exit_then_restart(tmp_path):
    events: list[dict] = []
    sup = Supervisor(on_event=events.append)
    p = sup.start(ProcSpec("crasher", [sys.executable, "-c", "raise SystemExit(2)"], tmp_path / "c.log", restart=True))
    p.popen.wait(10)
    sup.poll()
    sup.stop_all(timeout_s=5)
    assert [e["event"] for e in events] == ["process_exit", "process_restart"]
    assert events[1] == {"event": "process_restart", "process": "crasher", "restarts": 1}


def test_a_child_gets_no_key_override_of_the_launcher(tmp_path, monkeypatch):
    monkeypatch.setenv("SWARM_SITL_KEY_AGENT0_FMU_SIGN_KEY", "00" * 32)
    sup = Supervisor()
    code = "import os; print(sorted(k for k in os.environ if k.startswith('SWARM_SITL_KEY_')))"
    p = sup.start(ProcSpec("env", [sys.executable, "-c", code], tmp_path / "e.log", cwd=tmp_path))
    assert p.popen.wait(10) == 0
    assert (tmp_path / "e.log").read_text().strip() == "[]"
