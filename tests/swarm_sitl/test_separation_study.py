"""The separation study's cost cuts (issue 13), the pure parts: the end condition on the agents' ground-truth
snaps (`EncounterOver`), the resume rule (`done`, `plan`), the CPU kept beside a run (study.json), the
`--seeds-none` bound and the projection. The end condition flown on the real stack, and that it leaves the
measured figures as they were, is in test_odcas_encounters.py."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import pytest

from swarm_sitl.scenario import ScenarioError, load_scenario
from swarm_sitl.separation_study import (
    ARRIVED_M,
    SETTLED_MS,
    EncounterOver,
    done,
    main,
    plan,
    projection,
    read_runs,
    variant,
)
from swarm_sitl.world import Snap


def snap(agent: int, pos: tuple[float, float], vel: tuple[float, float] = (0.0, 0.0), landed: bool = False,
         crashed: bool = False, scm: bool = True) -> Snap:
    return Snap(agent, (pos[0], pos[1], -10.0), 0.0, 0.0, crashed, "", landed, "OFFBOARD", 0.9, [], "SEARCH", scm,
                0, 0, 0, (), (), (vel[0], vel[1], 0.0))  # fmt: skip


def test_a_head_on_is_over_once_both_hover_at_their_last_points_not_before() -> None:
    sc = variant(load_scenario("odcas-head-on"), "both", 1)
    last = {r.agent: r.to for r in sorted(sc.retasks, key=lambda r: r.t_s)}
    a_to, b_to = last[0], last[1]
    t_last = max(r.t_s for r in sc.retasks)
    end = EncounterOver(sc)
    at_points = [snap(0, a_to), snap(1, b_to)]
    assert not end(0.0, [snap(0, (0, -20), landed=True), snap(1, (0, 20), landed=True)])  # not flown yet
    assert not end(t_last - 0.1, at_points)  # the last re-tasking is still ahead
    assert not end(t_last + 5.0, [snap(0, a_to), None])  # an agent not seen yet
    abeam = (b_to[0] + 15.0, b_to[1] + 30.0)
    assert not end(t_last + 5.0, [snap(0, a_to), snap(1, abeam)])  # B waits abeam: not at its point
    assert not end(t_last + 5.0, [snap(0, a_to), snap(1, b_to, vel=(0.0, SETTLED_MS + 0.1))])  # still moving
    near = (b_to[0] + ARRIVED_M - 0.5, b_to[1])
    assert end(t_last + 5.0, [snap(0, a_to), snap(1, near, vel=(0.2, 0.2))])


def test_the_mass_rtb_is_over_once_every_agent_has_landed_after_flying() -> None:
    sc = variant(load_scenario("odcas-mass-rtb"), "both", 1)
    assert not sc.retasks
    end = EncounterOver(sc)
    homes = sc.homes()
    grounded = [snap(i, homes[i], landed=True) for i in range(4)]
    assert not end(1.0, grounded)  # on the ground before take-off: not over
    assert not end(20.0, [snap(i, (40.0, 10.0 * i)) for i in range(4)])  # searching, or hovering mid-search
    assert not end(50.0, [*grounded[:3], snap(3, homes[3], vel=(0.0, 0.1))])  # D still hovers above home
    assert end(55.0, [*grounded[:3], snap(3, (30.0, 0.0), crashed=True)])  # landed after flying, or crashed


def test_a_lost_agent_counts_once_it_hovers_or_has_landed() -> None:
    sc = variant(load_scenario("odcas-mesh-blackout"), "both", 1)
    last = {r.agent: r.to for r in sorted(sc.retasks, key=lambda r: r.t_s)}
    end = EncounterOver(sc)
    pair = [snap(0, last[0]), snap(1, last[1])]
    assert not end(30.0, [*pair, snap(2, (30.0, 0.0), scm=True)])  # C hovering with its companion up: searching
    assert not end(30.0, [*pair, snap(2, (30.0, 0.0), vel=(1.0, 0.0), scm=False)])  # lost, drifting
    assert end(30.0, [*pair, snap(2, (30.0, 0.0), scm=False)])


def _summary(folder: Path, complete: bool) -> None:
    folder.mkdir(parents=True)
    (folder / "summary.json").write_text(json.dumps({
        "complete": complete, "seed": int(folder.name.split("-")[1]), "safety": {"min_separation_m": 7.5},
        "odcas": {}, "sim_time_s": 31.0}))  # fmt: skip


def test_a_resumed_study_flies_only_what_is_not_complete_and_keeps_the_cpu(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    _summary(runs / "odcas-head-on" / "both" / "seed-1", complete=True)
    (runs / "odcas-head-on" / "both" / "seed-1" / "study.json").write_text('{"cpu_s": 6.5}\n')
    _summary(runs / "odcas-head-on" / "both" / "seed-2", complete=False)  # interrupted: flown again
    (runs / "odcas-head-on" / "both" / "seed-3").mkdir(parents=True)  # killed before its summary
    (runs / "odcas-head-on" / "both" / "seed-3" / "summary.json").write_text('{"compl')
    assert done(runs / "odcas-head-on" / "both" / "seed-1")
    assert not any(done(runs / "odcas-head-on" / "both" / f"seed-{k}") for k in (2, 3, 4))
    todo, skipped = plan(["odcas-head-on", "odcas-mass-rtb"], ["none", "both"], [1, 2, 3], tmp_path, seeds_none=[1])
    assert skipped == 1
    assert [(s, m, k) for s, m, k, _ in todo] == [
        ("odcas-mass-rtb", "none", 1), ("odcas-mass-rtb", "both", 1), ("odcas-mass-rtb", "both", 2),
        ("odcas-mass-rtb", "both", 3), ("odcas-head-on", "none", 1), ("odcas-head-on", "both", 2),
        ("odcas-head-on", "both", 3)]  # fmt: skip
    (runs / "odcas-head-on" / "both" / "seed-3" / "summary.json").unlink()  # what flying it again does first
    rec = read_runs(runs)
    assert [(r["seed"], r["cpu_s"], r["sim_s"]) for r in rec] == [(1, 6.5, 31.0), (2, None, 31.0)]


def test_seeds_none_is_bounded_by_seeds_and_the_projection_adds_up(tmp_path: Path) -> None:
    a = argparse.Namespace(seeds=2, seeds_none=3, first_seed=1, modes=["none"], workers=1, out=str(tmp_path),
                           scenario=["odcas-head-on"])  # fmt: skip
    with pytest.raises(ScenarioError, match="seeds_none"):
        main(a)
    rows: list[dict[str, Any]] = [{"scenario": "s", "mode": "none", "cpu_per_run_s": 10.0},
            {"scenario": "s", "mode": "both", "cpu_per_run_s": 7.2},
            {"scenario": "s", "mode": "reactive", "cpu_per_run_s": None}]  # fmt: skip
    (line,) = projection(rows, 2, seeds=100, seeds_none=20)
    assert "120 runs" in line and f"{(200 + 720) / 3600:.2f} CPU h" in line and f"{920 / 7200:.2f} h wall" in line
