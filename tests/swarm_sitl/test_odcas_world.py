"""The reactive OD&CAS layer in the lockstep world: each agent's proximity sensor is fed the others'
ground truth (never the mesh), its companion's reactive layer gets the picture, and the run stays
bit-identical with one and two workers. The encounter geometry itself is tested in tests/companion/test_odcas.py."""

from __future__ import annotations

import dataclasses
import itertools
import json
from pathlib import Path

import pytest
from test_lockstep_workers import assert_same_run, fly

from swarm_sitl.runfolder import RunFolder, SummaryError, validate_summary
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


def test_the_summary_holds_the_odcas_requirement_and_every_pairs_closest_approach(tmp_path: Path) -> None:
    sc = reactive_conops(14.0)
    s = json.loads((fly(sc, 1, tmp_path / "run", tmp_path / "keys") / "summary.json").read_text())
    od = s["odcas"]
    validate_summary(s)  # the block is in the contract's checks
    assert od["reactive"] and od["strategic"] and od["reported"] == 4
    # Every pair of the four once airborne, named; the overall closest approach is the closest pair's.
    assert [(p["a"], p["b"]) for p in od["pairs"]] == [(a, b) for a, b in itertools.combinations("ABCD", 2)]
    assert min(p["min_separation_m"] for p in od["pairs"]) == s["safety"]["min_separation_m"]
    assert all(p["min_separation_m"] >= 3.0 and 0.0 < p["at_s"] <= 14.0 for p in od["pairs"])
    # Both sides of τ_OD ≪ d_min / v_rel_max are measured: the agents close on each other while they spread out
    # to their sectors, and the reactive layer's activations carry their τ_OD.
    assert od["v_rel_max_mps"] == max(p["closing_max_mps"] for p in od["pairs"]) > 0.0
    assert od["d_min_over_v_rel_s"] == pytest.approx(od["d_min_m"] / od["v_rel_max_mps"], rel=1e-2)
    assert (od["tau_od_max_s"] is None) == (od["activations"] == 0)


def test_a_broken_odcas_block_is_refused_by_name() -> None:
    s = json.loads(json.dumps(GOOD_SUMMARY))
    s["odcas"]["pairs"][0]["min_separation_m"] = float("nan")
    with pytest.raises(SummaryError, match=r"odcas\.pairs\[0\]\.min_separation_m"):
        validate_summary(s)
    del s["odcas"]["v_rel_max_mps"]
    with pytest.raises(SummaryError, match=r"odcas\.v_rel_max_mps"):
        validate_summary(s)
    s = json.loads(json.dumps(GOOD_SUMMARY))
    del s["odcas"]
    validate_summary(s)  # a run folder from before the block: still a summary


GOOD_SUMMARY = {
    "scenario": "x", "mode": "lockstep", "seed": 1, "agents": 2, "sim_time_s": 10.0, "wall_time_s": 2.0,
    "real_time_factor": 5.0, "faults": [],
    "coverage": {"cells_total": 4, "cells_searched": 1, "fraction": 0.25, "complete_s": None},
    "tasks": {"auctions": 1, "orphaned": 0, "duplicated": 0}, "targets": {"total": 0, "found": 0, "first_found_s": None},
    "safety": {"crashes": 0, "geofence_breaches": 0, "min_separation_m": 6.0, "spurious_enforcements": 0},
    "security": {"rejected_unsigned": 0, "rejected_bad_signature": 0, "rejected_replay": 0, "rejected_smi_auth": 0},
    "odcas": {"reactive": True, "strategic": True, "reported": 2, "activations": 0, "setpoints": 0, "tau_od_p50_s": None,
              "tau_od_max_s": None, "d_min_m": 3.0, "v_rel_max_mps": 1.5, "d_min_over_v_rel_s": 2.0,
              "pairs": [{"a": "A", "b": "B", "min_separation_m": 6.0, "at_s": 3.0, "closing_max_mps": 1.5}]},
    "complete": True, "reason": None,
}  # fmt: skip
