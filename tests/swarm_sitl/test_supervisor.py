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
