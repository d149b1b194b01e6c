"""The OD&CAS encounter scenarios on the real stack (lockstep world: JSBSim vehicles, FMU, gateway, companions,
mesh) and the separation study (issue 13): the encounter really happens without the avoidance layers, both
layers keep the pair >= 3 m for a fixed seed, and the study's table is computed from the runs' summary.json."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from swarm_sitl.classify import MIN_SEPARATION_M
from swarm_sitl.runner import run_lockstep
from swarm_sitl.scenario import ScenarioError, load_scenario, parse_scenario, scenario_to_toml
from swarm_sitl.separation_study import (
    STUDY_DURATION_S,
    EncounterOver,
    format_table,
    read_runs,
    run_study,
    table_from_runs,
    variant,
)

RETASK = '[agents]\ncount = 2\n[[retasks]]\nt_s = 3.0\nagent = "B"\nto = [40.0, -30.0]\nalt_m = 10.0\n'


def _acted(root: Path) -> bool:
    """Whether a layer acted in the run(s) under root: a strategic yield, a reactive slow-down or activation."""
    return any(json.loads(line)["event"] in ("yield", "odcas_slow", "odcas")
               for f in root.rglob("events.jsonl") for line in f.read_text().splitlines())


def test_retasks_and_one_corridor_are_checked_by_name_and_round_trip() -> None:
    sc = parse_scenario(RETASK + "[odcas]\none_corridor = true\n", "ok.toml")
    assert [(r.t_s, r.agent, r.to, r.alt_m) for r in sc.retasks] == [(3.0, 1, (40.0, -30.0), 10.0)]
    assert sc.odcas.one_corridor
    again = parse_scenario(scenario_to_toml(sc), "again.toml")
    assert again.retasks == sc.retasks and again.odcas == sc.odcas
    bad = {
        r"retasks\[0\]\.agent": RETASK.replace('"B"', '"C"'),
        r"retasks\[0\]\.to": RETASK.replace("[40.0, -30.0]", "[40.0]"),
        r"retasks\[0\]\.t_s": RETASK.replace("t_s = 3.0", "t_s = 1e6"),
        r"retasks\[0\]\.alt_m": RETASK.replace("alt_m = 10.0", "alt_m = nan"),
        r"retasks\[0\]\.tto": RETASK + "tto = 1\n",
        r"odcas\.one_corridor": RETASK + "[odcas]\none_corridor = 1\n",
    }
    for field, text in bad.items():
        with pytest.raises(ScenarioError, match=field):
            parse_scenario(text, "bad.toml")


def test_one_corridor_puts_every_agent_at_one_altitude() -> None:
    from companion.config import SwarmConfig

    sc = load_scenario("odcas-head-on")
    cfg = SwarmConfig.from_scenario(sc)
    assert cfg.fsm.corridor_alt(0) == cfg.fsm.corridor_alt(1)
    assert cfg.retasks[-1] == (1, 16.0, 40.0, -30.0, 10.0)  # B's second leg: to A's start of track


def test_head_on_collides_without_the_layers_and_not_with_both_and_the_table_is_the_summaries(tmp_path: Path) -> None:
    rows = run_study(["odcas-head-on"], ["none", "both"], [1], tmp_path / "sep", workers=2)
    summaries = {p.parents[1].name: json.loads(p.read_text()) for p in (tmp_path / "sep" / "runs").glob("*/*/*/summary.json")}
    assert set(summaries) == {"none", "both"} and all(s["complete"] for s in summaries.values())
    none, both = summaries["none"], summaries["both"]
    # The encounter is real: with neither layer the pair flies into each other; with both it stays apart,
    # and a layer is what acted (the strategic one first: B waits abeam of A's track, `yield`).
    assert none["safety"]["min_separation_m"] < MIN_SEPARATION_M
    assert both["safety"]["min_separation_m"] >= MIN_SEPARATION_M
    assert none["odcas"]["activations"] == 0 and _acted(tmp_path / "sep" / "runs" / "odcas-head-on" / "both")
    # The table is computed from those files.
    by_mode = {r["mode"]: r for r in rows}
    for mode, s in summaries.items():
        r = by_mode[mode]
        assert r["n"] == 1 and r["sep_min_m"] == s["safety"]["min_separation_m"]
        assert r["collisions"] == (s["safety"]["min_separation_m"] < MIN_SEPARATION_M)
        assert r["tau_od_max_s"] == s["odcas"]["tau_od_max_s"]
        assert r["d_min_over_v_rel_min_s"] == s["odcas"]["d_min_over_v_rel_s"]
    assert table_from_runs(read_runs(tmp_path / "sep" / "runs")) == rows  # the CPU too: each run's study.json
    assert "odcas-head-on" in format_table(rows, markdown=True)
    for name in ("separation.png", "separation.csv", "report.html", "table.json"):
        assert (tmp_path / "sep" / name).stat().st_size > 0
    assert "separation.png" in (tmp_path / "sep" / "report.html").read_text()


def test_a_run_ends_once_its_encounter_is_over_and_measures_what_the_whole_run_does(tmp_path: Path) -> None:
    """The study's end condition (EncounterOver, on simulated state): the head-on with both layers ends once
    both agents hover at their far ends, seconds before STUDY_DURATION_S, with the closest approach and every
    OD&CAS figure of the run flown to the end (the same seed: the same run up to there)."""
    sc = variant(load_scenario("odcas-head-on"), "both", 1)
    kw: dict[str, Any] = {"keys_dir": tmp_path / "keys", "report": False, "capture": False}
    whole = run_lockstep(sc, out=tmp_path / "whole", **kw)
    short = run_lockstep(sc, out=tmp_path / "short", until=EncounterOver(sc), **kw)
    assert whole["complete"] and short["complete"]
    assert max(r.t_s for r in sc.retasks) < short["sim_time_s"] < whole["sim_time_s"] == STUDY_DURATION_S
    assert short["safety"]["min_separation_m"] == whole["safety"]["min_separation_m"]
    measured = ("activations", "tau_od_p50_s", "tau_od_max_s", "v_rel_max_mps", "d_min_over_v_rel_s")
    assert {k: short["odcas"].get(k) for k in measured} == {k: whole["odcas"].get(k) for k in measured}


def test_crossing_tracks_meet_without_the_layers_and_keep_3m_with_both(tmp_path: Path) -> None:
    base = load_scenario("odcas-crossing")
    seps = {}
    for mode in ("none", "both"):
        s = run_lockstep(variant(base, mode, 1), out=tmp_path / mode, keys_dir=tmp_path / "keys", report=False,
                         capture=False)  # fmt: skip
        assert s["complete"], s["reason"]
        seps[mode] = s["safety"]["min_separation_m"]
    assert seps["none"] < 6.0  # the tracks cross within a few metres (inside the reactive layer's R_PROT)
    assert seps["both"] >= MIN_SEPARATION_M and seps["both"] > seps["none"]


def test_a_seed_varies_the_geometry_the_same_way_for_every_mode() -> None:
    base = load_scenario("odcas-head-on")
    a, b = variant(base, "none", 3), variant(base, "both", 3)
    assert a.retasks == b.retasks and a.wind == b.wind and a.odcas.sensor == b.odcas.sensor
    assert (a.odcas.strategic, a.odcas.reactive, b.odcas.strategic, b.odcas.reactive) == (False, False, True, True)
    assert variant(base, "none", 4).retasks != a.retasks
    assert all(abs(r.to[0] - q.to[0]) <= 5.0 for r, q in zip(a.retasks, base.retasks, strict=True))


def test_an_encounter_is_the_same_run_with_one_and_two_workers(tmp_path: Path) -> None:
    from test_lockstep_workers import assert_same_run, fly

    sc = variant(load_scenario("odcas-head-on"), "both", 1)
    one = fly(sc, 1, tmp_path / "one", tmp_path / "keys")
    assert _acted(one)  # the layers acted in it
    assert_same_run(one, fly(sc, 2, tmp_path / "many", tmp_path / "keys"))
