"""companion.scm_tasking: the auction's first trigger, the role's goal, and cells marked only where searched."""

from __future__ import annotations

import dataclasses

from swarm_rig import Rig

from companion.fsm import Role, State
from companion.scm_tasking import ScmTasking


def test_the_market_waits_for_the_roster_then_every_search_task_is_awarded_once() -> None:
    r = Rig(3, seed=7)
    c = r.coords[0]
    assert isinstance(c, ScmTasking)
    r.run(r.config.start_s + 0.1)
    r.run(15, until=lambda r: all(c.cleared_epoch > 0 for c in r.coords))
    first = next(e for e in r.events if e["event"] == "auction" and e["agent"] == 0)
    assert first["reason"] == "mission start" and first["t"] >= r.config.start_s
    bundles = [set(x.bundle) for x in r.coords]
    assert set().union(*bundles) >= set(c.mission.search_task_ids())
    assert sum(len(b) for b in bundles) == len(set().union(*bundles))  # no task twice


def test_the_goal_of_a_searcher_is_the_first_unsearched_cell_of_its_bundle() -> None:
    r = Rig(2, seed=8)
    r.run(15, until=lambda r: all(x.role == Role.SEARCH for x in r.coords))
    c = r.coords[0]
    cell = c._next_cell()
    assert cell is not None and c._goal(Role.SEARCH) == c.mission.grid.centres[cell]
    assert c._goal(Role.NONE) is None


def test_a_cell_is_marked_at_its_centre_at_search_altitude_and_nowhere_else() -> None:
    r = Rig(2, seed=9)
    r.run(15, until=lambda r: all(x.role == Role.SEARCH for x in r.coords))
    c = r.coords[0]
    cell = c._next_cell()
    assert cell is not None
    n, e = c.mission.grid.centres[cell]
    c.fsm = dataclasses.replace(c.fsm, state=State.SEARCH)
    c.telemetry.pos = (n, e, c.config.fsm.search_alt_m + 10.0)  # too high: the camera footprint is wrong
    c._mark_and_detect(r.clock.now)
    assert cell not in c.searched_by_me
    c.telemetry.pos = (n, e, c.config.fsm.search_alt_m)
    c._mark_and_detect(r.clock.now)
    assert c.searched_by_me.get(cell) == r.clock.now
    assert c.coverage.bits[cell]
    assert [x["cell"] for x in r.events if x["event"] == "cell_searched" and x["agent"] == 0][-1] == cell
