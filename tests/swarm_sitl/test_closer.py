"""swarm_sitl.world.Closer: the one "close every part, go on past a failure" helper of the lockstep world
(AgentGroup.close, World.close, runner.close_world)."""

from __future__ import annotations

import errno

from swarm_sitl.runner import close_world
from swarm_sitl.world import Closer


def test_it_goes_on_past_failures_and_keeps_the_first_oserror() -> None:
    calls: list[str] = []
    full = OSError(errno.ENOSPC, "No space left on device")

    def raising(name: str, exc: BaseException) -> None:
        calls.append(name)
        raise exc

    attempt = Closer()
    attempt(lambda: raising("a", full))
    attempt(lambda: raising("b", RuntimeError("broken worker")))  # not an OSError: passed over
    attempt(lambda: calls.append("c"))
    attempt(lambda: OSError(errno.EIO, "returned, not raised"))  # a group's close returns its error
    attempt(lambda: raising("d", OSError(errno.EBADF, "later")))
    assert calls == ["a", "b", "c", "d"]
    assert attempt.first is full


def test_a_returned_oserror_counts_when_it_is_the_first() -> None:
    attempt = Closer()
    returned = OSError(errno.EIO, "from a worker")
    attempt(lambda: None)
    attempt(lambda: returned)
    assert attempt.first is returned


def test_close_world_returns_the_error_and_never_raises() -> None:
    class Broken:
        def close(self) -> None:
            raise OSError(errno.ENOSPC, "No space left on device")

    class Fine:
        def close(self) -> None:
            pass

    err = close_world(Broken())
    assert isinstance(err, OSError) and err.errno == errno.ENOSPC
    assert close_world(Fine()) is None
