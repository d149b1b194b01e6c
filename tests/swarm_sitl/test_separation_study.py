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
         crashed: bool = False, scm: bool = True, mode: str = "OFFBOARD", alt: float = 10.0) -> Snap:
    return Snap(agent, (pos[0], pos[1], -alt), 0.0, 0.0, crashed, "", landed, mode, 0.9, [], "SEARCH", scm,
                0, 0, 0, (), (), (vel[0], vel[1], 0.0))  # fmt: skip


def test_a_head_on_is_over_once_both_hover_at_their_last_points_not_before() -> None:
    """(The pair never closed here: only the hover rule can end it.)"""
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


def test_a_pair_that_has_met_and_flies_apart_is_done_while_still_flying() -> None:
    sc = variant(load_scenario("odcas-head-on"), "none", 1)
    t = max(r.t_s for r in sc.retasks) + 1.0
    end = EncounterOver(sc)
    v = (0.0, 5.0)
    assert not end(t, [snap(0, (40.0, -30.0), v), snap(1, (40.0, 30.0), (0.0, -5.0))])  # 60 m: armed
    assert not end(t + 1, [snap(0, (40.0, -5.0), v), snap(1, (40.0, 5.0), (0.0, -5.0))])  # closing
    assert not end(t + 2, [snap(0, (40.0, 0.0), v), snap(1, (40.0, 1.0), (0.0, -5.0))])  # met: 1 m
    assert not end(t + 3, [snap(0, (40.0, 9.0), v), snap(1, (40.0, -9.0), (0.0, -5.0))])  # opening, 18 m
    assert end(t + 4, [snap(0, (40.0, 12.0), v), snap(1, (40.0, -12.0), (0.0, -5.0))])  # 24 m and opening
    wait = EncounterOver(sc)  # a pair that has not closed since the re-tasking has not met, however far apart
    assert not wait(t, [snap(0, (40.0, -30.0), v), snap(1, (40.0, 30.0), (0.0, -5.0))])
    assert not wait(t + 1, [snap(0, (40.0, -31.0), v), snap(1, (40.0, 31.0), (0.0, -5.0))])


def test_the_mass_rtb_is_over_once_every_descent_is_down_or_can_come_no_closer() -> None:
    """Its encounter is the return, after the re-taskings: hovering at the last re-tasking point is not the end."""
    sc = variant(load_scenario("odcas-mass-rtb"), "both", 1)
    assert sc.retasks and "BAT_CRIT_THR" in sc.params.planner
    last = {r.agent: r.to for r in sorted(sc.retasks, key=lambda r: r.t_s)}
    end = EncounterOver(sc)
    homes = sc.homes()
    assert not end(1.0, [snap(i, homes[i], landed=True) for i in range(4)])  # on the ground before take-off
    assert not end(20.0, [snap(i, last[i]) for i in range(4)])  # at the diagonal corners: the return is to come
    assert not end(21.0, [snap(i, last[i]) for i in range(4)])
    assert not end(24.0, [snap(i, (10.0 + i, 0.0), (3.0, 0.0)) for i in range(4)])  # across the centre, 1 m apart
    down = [snap(i, homes[i], landed=True) for i in range(2)]
    hover = snap(2, homes[2], mode="OFFBOARD")  # descending above home in offboard, not yet in AUTO_LAND
    assert not end(40.0, [*down, hover, snap(3, homes[3], mode="AUTO_LAND", alt=4.0)])
    c, d = snap(2, homes[2], mode="AUTO_LAND"), snap(3, homes[3], mode="AUTO_LAND", alt=4.0)  # 20 m apart
    assert end(41.0, [*down, c, d])  # the descents stay 20 m apart: no closer than the 1 m seen
    crashed = EncounterOver(sc)
    crashed(24.0, [snap(i, (10.0 + i, 0.0), (3.0, 0.0)) for i in range(4)])
    assert crashed(30.0, [*down, snap(2, (30.0, 0.0), crashed=True), snap(3, homes[3], mode="AUTO_LAND")])


def test_a_lost_agent_keeps_the_run_going_until_it_is_down_or_has_passed() -> None:
    sc = variant(load_scenario("odcas-mesh-blackout"), "both", 1)
    last = {r.agent: r.to for r in sorted(sc.retasks, key=lambda r: r.t_s)}
    end = EncounterOver(sc)
    pair = [snap(0, last[0]), snap(1, last[1])]
    assert not end(30.0, [*pair, snap(2, (60.0, 0.0), scm=False)])  # C lost and hovering: its FMU may move it
    assert not end(31.0, [*pair, snap(2, (60.0, 0.0), scm=False)])
    assert end(40.0, [*pair, snap(2, (0.0, 0.0), scm=False, landed=True)])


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
