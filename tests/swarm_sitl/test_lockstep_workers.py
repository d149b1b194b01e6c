"""Lockstep with the agents in worker processes gives the same run as in one process (docs/lockstep.md).

Every built-in scenario is flown with 1 and 2 workers (and one with 3: an uneven split) and the run
folders compared byte for byte: events.jsonl, trajectory.csv, coverage.csv and summary.json without its
wall-clock fields. The scenario's faults are moved to 3 s and the run cut to 6 s, so each fault and
attack path runs while the runs stay short; the built-in durations and fault times are the end-to-end
tests' business (test_scenarios.py).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from swarm_sitl.runner import run_lockstep
from swarm_sitl.scenario import Scenario, list_scenarios, load_scenario, with_overrides

WALL_CLOCK_FIELDS = ("wall_time_s", "real_time_factor")
FAULT_AT_S = 3.0
DURATION_S = 6.0


def early_faults(name: str) -> Scenario:
    sc = with_overrides(load_scenario(name), duration_s=DURATION_S)
    t0 = min((f.t_s for f in sc.faults), default=0.0)
    faults = tuple(dataclasses.replace(f, t_s=round(FAULT_AT_S + (f.t_s - t0), 3)) for f in sc.faults)
    return dataclasses.replace(sc, faults=faults)


def fly(sc: Scenario, workers: int, out: Path, keys: Path) -> Path:
    s = run_lockstep(sc, out=out, keys_dir=keys, report=False, workers=workers)
    assert s["complete"], s["reason"]
    return Path(s["_folder"])


def summary_without_wall_clock(folder: Path) -> dict[str, object]:
    s = json.loads((folder / "summary.json").read_text())
    return {k: v for k, v in s.items() if k not in WALL_CLOCK_FIELDS}


def assert_same_run(a: Path, b: Path) -> None:
    for name in ("events.jsonl", "trajectory.csv", "coverage.csv"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    assert summary_without_wall_clock(a) == summary_without_wall_clock(b)


def _check(name: str, tmp_path: Path, workers: int = 2) -> None:
    sc = early_faults(name)
    one = fly(sc, 1, tmp_path / "one", tmp_path / "keys")
    many = fly(sc, workers, tmp_path / "many", tmp_path / "keys")
    assert_same_run(one, many)
    events = (one / "events.jsonl").read_text().splitlines()
    assert sum('"fault_onset"' in e for e in events) == len(sc.faults)  # every fault fired, in both


BUILT_IN = sorted(list_scenarios())


def test_the_default_scenario_is_the_same_with_one_and_two_workers(tmp_path: Path) -> None:
    _check("conops-motor-fault", tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("name", [n for n in BUILT_IN if n != "conops-motor-fault"])
def test_every_built_in_scenario_is_the_same_with_one_and_two_workers(name: str, tmp_path: Path) -> None:
    _check(name, tmp_path)


@pytest.mark.slow
def test_an_uneven_split_over_three_workers_is_the_same_run(tmp_path: Path) -> None:
    _check("mesh-attacks", tmp_path, workers=3)


def test_more_workers_than_agents_is_one_worker_per_agent(tmp_path: Path) -> None:
    sc = with_overrides(early_faults("scm-crash"), duration_s=2.0)
    from swarm_sitl.runfolder import RunFolder
    from swarm_sitl.runner import key_loader
    from swarm_sitl.world import World

    world = World(sc, RunFolder.create(tmp_path / "run", sc.name), key_loader(tmp_path / "keys", 4), workers=9)
    try:
        assert world.workers == 4
        world.run(duration_s=0.1)
        assert world.ticks == 25 and [s.agent for s in world.snaps if s is not None] == [0, 1, 2, 3]
    finally:
        world.close()
