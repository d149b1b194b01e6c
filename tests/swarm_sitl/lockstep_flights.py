"""Lockstep runs shared by the end-to-end tests (test_scenarios.py and test_missions.py).

A lockstep run costs tens of seconds, so every run is flown once per pytest session however many
tests read it, and the runs a session needs are flown side by side in worker processes:

    FLIGHTS = {"conops": lambda: shortened("conops-motor-fault", 60.0), ...}   # name -> Scenario
    conops = flight_fixture("conops")       # a module fixture named like the run, in the test module
    _prefetch = prefetch_fixture()           # autouse: start every run the selected tests will read

`prefetch` looks at the tests pytest selected (after -k/-m) and submits only the runs they ask for,
so `pytest -k gnss` flies one run. Workers: $SWARM_E2E_WORKERS, default min(2, cpu count); each
worker is a fresh (spawned) interpreter that calls `swarm_sitl.runner.run_lockstep` and returns the
summary; the events are read back from the run folder. Every run is seeded, so a failure repeats.

For work on the assertions only: $SWARM_E2E_REUSE=DIR keeps the run folders in DIR/<run>/run and reuses
one whose scenario.toml is exactly what would be flown (never set it to check changed code).
"""

from __future__ import annotations

import atexit
import concurrent.futures as cf
import json
import multiprocessing
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import pytest

from companion.config import SwarmConfig
from companion.mission import Mission, build_mission
from swarm_sitl.runfolder import read_events
from swarm_sitl.runner import run_lockstep
from swarm_sitl.scenario import (
    FaultSpec,
    Scenario,
    load_scenario,
    scenario_to_toml,
    with_agents,
    with_overrides,
)

RUN_TIMEOUT_S = 1800.0  # one run on a heavily loaded 2-core box; a hang fails the test instead of the session
MIN_SEPARATION_M = 3.0  # closest two airborne agents may come (homes are 6 m apart; a 10 kg hexa spans ~1.2 m)
NOMINAL = ["NOMINAL", "NOMINAL", "NOMINAL"]

Event = dict[str, Any]


@dataclass
class Flight:
    """One finished run: summary.json's content, its events and what was flown."""

    name: str
    scenario: Scenario
    summary: dict[str, Any]
    events: list[Event]
    folder: Path
    _mission: Mission | None = field(default=None, repr=False)

    @property
    def mission(self) -> Mission:
        """The planner's mission for this scenario (same grid and sectors the companions built)."""
        if self._mission is None:
            self._mission = build_mission(SwarmConfig.from_scenario(self.scenario).mission)
        return self._mission

    def select(self, event: str, agent: int | None = None, source: str | None = None, after: float = -1.0,
               **fields: Any) -> list[Event]:
        return [e for e in self.events
                if e["event"] == event and e["t"] >= after and (agent is None or e.get("agent") == agent)
                and (source is None or e.get("source") == source)
                and all(e.get(k) == v for k, v in fields.items())]

    def first(self, event: str, agent: int | None = None, source: str | None = None, after: float = -1.0,
              **fields: Any) -> Event | None:
        hits = self.select(event, agent, source, after, **fields)
        return hits[0] if hits else None

    def fsm_states(self, agent: int, after: float = -1.0) -> list[str]:
        return [e["state"] for e in self.select("fsm", agent, "scm", after)]

    def applied(self, agent: int, after: float = -1.0) -> list[str]:
        """Supervisory actions the flight core carried out for the FMU."""
        return [e["action"] for e in self.select("supervisory_applied", agent, "vehicle", after)]

    def bundles(self, agent: int, after: float = -1.0) -> list[list[int]]:
        return [e["bundle"] for e in self.select("award", agent, "scm", after)]

    def searched_by(self, after: float = -1.0) -> dict[int, int]:
        """cell -> agent that searched it (first), from cell_searched events."""
        out: dict[int, int] = {}
        for e in self.select("cell_searched", source="scm", after=after):
            out.setdefault(int(e["cell"]), int(e["agent"]))
        return out

    def fault(self, kind: str, agent: int | None = None) -> dict[str, Any]:
        hits = [f for f in self.summary["faults"] if f["kind"] == kind and (agent is None or f["agent"] == agent)]
        assert hits, f"{self.name}: no {kind} fault in summary.json faults[] {self.summary['faults']}"
        return hits[0]


# ---------------------------------------------------------------------- scenario builders
def shortened(name: str, duration_s: float) -> Scenario:
    """A built-in scenario cut to `duration_s` (enough to see its fault handled)."""
    return with_overrides(load_scenario(name), duration_s=duration_s)


def variant(base: str, duration_s: float, *, name: str, agents: int | None = None, faults: tuple[FaultSpec, ...] = (),
            mesh_loss: float | None = None, description: str = "") -> Scenario:
    """A variant of a built-in for the mission tests: other agent count, faults, mesh loss."""
    sc = load_scenario(base)
    if agents is not None:
        sc = with_agents(sc, agents)
    sc = replace(sc, name=name, faults=tuple(sorted(faults, key=lambda f: f.t_s)),
                 description=description or sc.description)
    if mesh_loss is not None:
        sc = replace(sc, mesh=replace(sc.mesh, loss=mesh_loss))
    return with_overrides(sc, duration_s=duration_s)


# ---------------------------------------------------------------------- the shared pool
def _workers() -> int:
    env = os.environ.get("SWARM_E2E_WORKERS")
    if env:
        return max(1, int(env))
    return max(1, min(2, os.cpu_count() or 1))


def _reusable(folder: Path, sc: Scenario) -> dict[str, Any] | None:
    """A finished run in `folder` of exactly `sc` ($SWARM_E2E_REUSE only)."""
    if not os.environ.get("SWARM_E2E_REUSE"):
        return None
    try:
        flown = (folder / "scenario.toml").read_text(encoding="utf-8")
        summary = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    body = "\n".join(line for line in flown.splitlines() if not line.startswith("#"))
    if body.strip() != scenario_to_toml(sc).strip():
        return None
    return {**summary, "_folder": str(folder)}


class _Hangar:
    """Session-wide: the worker pool, the runs submitted so far and the runs flown."""

    def __init__(self) -> None:
        self.pool: cf.ProcessPoolExecutor | None = None
        self.base: Path | None = None
        self.futures: dict[str, cf.Future[dict[str, Any]]] = {}
        self.scenarios: dict[str, Scenario] = {}
        self.flights: dict[str, Flight] = {}
        self.registry: dict[str, Callable[[], Scenario]] = {}

    def _pool(self) -> cf.ProcessPoolExecutor:
        if self.pool is None:
            # spawn: a fresh interpreter per worker, nothing inherited from pytest's threads or sockets
            self.pool = cf.ProcessPoolExecutor(_workers(), mp_context=multiprocessing.get_context("spawn"))
            atexit.register(self.pool.shutdown, wait=True, cancel_futures=True)
        return self.pool

    def submit(self, name: str, sc: Scenario | None = None) -> None:
        if name in self.futures:
            return
        assert self.base is not None, "prefetch fixture not set up"
        sc = sc if sc is not None else self.registry[name]()
        self.scenarios[name] = sc
        out = self.base / name
        kept = _reusable(out / "run", sc)
        if kept is not None:
            done: cf.Future[dict[str, Any]] = cf.Future()
            done.set_result(kept)
            self.futures[name] = done
            return
        self.futures[name] = self._pool().submit(run_lockstep, sc, out / "run", out / "keys", None, False)

    def get(self, name: str) -> Flight:
        if name not in self.flights:
            self.submit(name)
            summary = self.futures[name].result(timeout=RUN_TIMEOUT_S)
            folder = Path(summary["_folder"])
            self.flights[name] = Flight(name, self.scenarios[name], summary, read_events(folder / "events.jsonl"),
                                        folder)
        return self.flights[name]


# ---------------------------------------------------------------------- the runs
# Durations: each built-in is cut a few seconds after its fault is handled (detection, enforcement,
# reallocation and the supervisory mode all happen within ~4 s of the onset; see docs/scenarios.md).
NOMINAL_TEXT = "No fault: the agents search the whole area and return."
FLIGHTS: dict[str, Callable[[], Scenario]] = {
    # test_scenarios.py: every built-in
    "conops": lambda: shortened("conops-motor-fault", 56.0),  # motor fault at 50 s
    "gnss": lambda: shortened("gnss-degradation", 47.0),  # at 40 s, HDOP ramps: detected ~3.5 s later
    "link_loss": lambda: shortened("link-loss", 45.0),  # at 40 s
    "battery": lambda: shortened("battery-sag", 45.0),  # at 40 s
    "scm_crash": lambda: shortened("scm-crash", 50.0),  # at 40 s; HOLD after TAU_TIMEOUT, RTB SCM_GRACE_S later
    "rogue": lambda: shortened("scm-rogue-setpoints", 48.0),  # from 40 s for 20 s
    "agent_loss": lambda: shortened("agent-loss", 55.0),  # at 50 s
    "mass_rtb": lambda: shortened("mass-rtb", 65.0),  # at 40 s; 25 s of the return flight for separation
    "forged_health": lambda: shortened("forged-health", 43.0),  # 35-40 s
    "mesh_attacks": lambda: shortened("mesh-attacks", 57.0),  # forged bids 35-40 s, replay 50-55 s
    "lying": lambda: shortened("lying-companion", 56.0),  # D lies from 45 s, its motor fails at 50 s
    "breakout": lambda: shortened("companion-breakout", 46.0),  # B's companion from 40 s
    "hijack": lambda: shortened("mesh-hijack", 46.0),  # in A's name from 40 s
    # test_missions.py: runs to the end of the search and variants
    # nominal: the agent-loss built-in (calm, loss-free mesh) without its fault; every built-in file
    # injects something (tests/swarm_sitl/test_scenario.py), so the nominal runs are variants, not files
    "nominal8": lambda: variant("agent-loss", 115.0, name="nominal-8", agents=8, description=NOMINAL_TEXT),
    # nominal4's search completes at 100.9 s (93.4 s before 6e5e82e..62f3f25: the strategic layer predicts a
    # moving peer at no less than cruise speed and yields earlier, 12 yields in the search instead of 6)
    "nominal4": lambda: variant("agent-loss", 110.0, name="nominal-4", description=NOMINAL_TEXT),
    # B and D silent at 50 s; by 110 s A and C have been searching in both lost sectors for a while
    "double_loss": lambda: shortened("double-loss", 110.0),
    "lossy10": lambda: variant("conops-motor-fault", 56.0, name="conops-lossy-10", mesh_loss=0.10,
                               faults=load_scenario("conops-motor-fault").faults),
    "lossy30": lambda: variant("conops-motor-fault", 56.0, name="conops-lossy-30", mesh_loss=0.30,
                               faults=load_scenario("conops-motor-fault").faults),
}


def _cost(sc: Scenario) -> float:
    return sc.duration_s * sc.agents.count  # agent-seconds: what a lockstep run costs, roughly


HANGAR = _Hangar()
HANGAR.registry = FLIGHTS


def flight_fixture(name: str) -> Any:
    """A module-scoped fixture `name` returning that run's Flight."""

    @pytest.fixture(scope="module", name=name)
    def _fixture() -> Flight:
        return HANGAR.get(name)

    return _fixture


def prefetch_fixture() -> Any:
    """Autouse, once per module: submit every registered run that a selected test asks for by name."""

    @pytest.fixture(scope="module", autouse=True)
    def _prefetch(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
        if HANGAR.base is None:
            reuse = os.environ.get("SWARM_E2E_REUSE")
            HANGAR.base = Path(reuse) if reuse else tmp_path_factory.mktemp("lockstep_flights")
        wanted: list[str] = []
        for item in request.session.items:
            names = list(getattr(item, "fixturenames", ()))
            callspec = getattr(item, "callspec", None)
            if callspec is not None:  # parametrized over run names, read with request.getfixturevalue
                names += [v for v in callspec.params.values() if isinstance(v, str)]
            for fx in names:
                if fx in HANGAR.registry and fx not in wanted:
                    wanted.append(fx)
        # Longest first, so the pool does not end on one long run alone.
        todo = {n: FLIGHTS[n]() for n in wanted if n not in HANGAR.futures}
        for name in sorted(todo, key=lambda n: -_cost(todo[n])):
            HANGAR.submit(name, todo[name])
        yield

    return _prefetch
