"""The reactive OD&CAS layer in the lockstep world: each agent's proximity sensor is fed the others'
ground truth (never the mesh), its companion's reactive layer gets the picture, and the run stays
bit-identical with one and two workers. The encounter geometry itself is tested in tests/companion/test_odcas.py."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
from test_lockstep_workers import assert_same_run, fly

from swarm_sitl.runfolder import RunFolder
from swarm_sitl.runner import key_loader
from swarm_sitl.scenario import (
    Odcas,
    Scenario,
    ScenarioError,
    load_scenario,
    parse_scenario,
    scenario_to_toml,
    with_overrides,
)
from swarm_sitl.world import World


def reactive_conops(seconds: float) -> Scenario:
    sc = with_overrides(load_scenario("conops-motor-fault"), duration_s=seconds)
    return dataclasses.replace(sc, odcas=Odcas(reactive=True), faults=())


def test_sensors_see_the_neighbours_and_the_companions_get_the_picture(tmp_path: Path) -> None:
    sc = reactive_conops(12.0)
    world = World(sc, RunFolder.create(tmp_path / "run", sc.name), key_loader(tmp_path / "keys", 4))
    try:
        world.run()
        reports = world.reports()
        group = world._groups[0].group
        for r in reports:
            od = r["odcas"]
            assert od["scans"] >= 12 * 20 - 1  # 20 Hz for the whole run
            assert od["detections"] > 0  # neighbours 6 m apart are well within 40 m once airborne
            assert od["bad_contacts"] == 0
        a = group.agent(0)
        assert a.scm.odcas.scan_t > 11.0 and a.scm.odcas.contacts  # the newest picture reached the companion
        assert {c.track for c in a.scm.odcas.contacts} <= {1, 2, 3}  # the sensor's own track ids
    finally:
        world.close()


def test_reactive_runs_are_the_same_with_one_and_two_workers(tmp_path: Path) -> None:
    sc = reactive_conops(8.0)
    one = fly(sc, 1, tmp_path / "one", tmp_path / "keys")
    many = fly(sc, 2, tmp_path / "many", tmp_path / "keys")
    assert_same_run(one, many)


def test_the_odcas_table_is_checked_field_by_field_and_round_trips() -> None:
    with pytest.raises(ScenarioError, match=r"odcas\.dropout"):
        parse_scenario("[odcas]\ndropout = 2.0\n", "bad.toml")
    with pytest.raises(ScenarioError, match=r"odcas\.rnage_m"):
        parse_scenario("[odcas]\nrnage_m = 30.0\n", "typo.toml")
    sc = parse_scenario("[odcas]\nreactive = true\nstrategic = false\nrange_m = 25.0\nlatency_s = 0.2\n", "ok.toml")
    assert sc.odcas.reactive and not sc.odcas.strategic and sc.odcas.sensor.range_m == 25.0
    again = parse_scenario(scenario_to_toml(sc), "again.toml")
    assert again.odcas == sc.odcas
