"""companion.scm_base: the coordinator's state and public view, before and after the swarm has met."""

from __future__ import annotations

import dataclasses

from swarm_rig import Rig

from companion.fsm import Role, State
from swarm_sitl.executor import SECURITY_SCM_COUNTERS


def test_a_fresh_coordinator_knows_only_itself() -> None:
    r = Rig(2, seed=3)
    c = r.coords[0]
    assert c.state == State.IDLE
    assert c.bundle == () and c.role == Role.NONE and c.epoch == 0 and c.cleared_epoch == 0
    assert c.alive() == {0}
    assert c._position() == (*r.config.homes[0], 0.0)  # no telemetry yet: the configured home, on the ground
    assert c._home() == r.config.homes[0]
    assert c._able()


def test_the_public_view_follows_the_cleared_market() -> None:
    r = Rig(2, seed=3)
    r.run(12, until=lambda r: all(c.cleared_epoch > 0 for c in r.coords))
    a, b = r.coords
    assert a.alive() == b.alive() == {0, 1}
    assert a.cleared_epoch == b.cleared_epoch > 0 and a.digest == b.digest != 0
    assert a.bundle and b.bundle and not set(a.bundle) & set(b.bundle)
    s = a.summary()
    assert s["bundle"] == list(a.bundle) and s["epoch"] == a.epoch and s["security"] == a.security()


def test_security_names_the_counters_the_summary_sums() -> None:
    c = Rig(1).coords[0]
    assert set(SECURITY_SCM_COUNTERS) <= set(c.security())
    assert all(v == 0 for v in c.security().values())


def test_an_imposed_rtb_or_a_return_makes_it_unable_to_fly_tasks() -> None:
    c = Rig(1).coords[0]
    c.imposed = "RTB"
    assert not c._able()
    c.imposed = "HOLD"
    assert c._able()
    c.fsm = dataclasses.replace(c.fsm, state=State.RETURN)
    assert not c._able()
