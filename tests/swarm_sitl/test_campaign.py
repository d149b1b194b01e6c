"""The fault model and its sampler, and the campaign: bit-identical from its seed on the process pool and
on Dask's LocalCluster, resumable after an interrupt, every missed case replayable; the swarm world's
planning as before."""

from __future__ import annotations

import argparse
import collections
import json
import math
from pathlib import Path

import pytest

from swarm_sitl.campaign import (
    FAULT_DRAWS,
    CampaignError,
    campaign_main,
    harness_campaign,
    plan_runs,
    read_results,
)
from swarm_sitl.faultmodel import (
    FaultModelError,
    load_fault_model,
    parse_fault_model,
    plan,
    run_seed,
    sample,
    tau_max_s,
)
from swarm_sitl.harness import HARNESS_KINDS, VEHICLE_KINDS, result_digest
from swarm_sitl.scenario import load_scenario

ISSUE_CLASSES = {  # issue 10's list, by the default model's class names
    "motor_loss", "motor_stuck", "esc_stale", "battery_sag", "battery_cell_loss", "soc_wrong", "gnss_hdop",
    "gnss_drift", "gnss_fix_loss", "radio_loss", "scm_crash", "scm_freeze", "scm_rogue", "fc_output_frozen",
    "fc_alloc_wrong", "fc_output_saturated", "fc_output_inverted", "fcs_heartbeat_stop",
}

# A small model whose runs end quickly (low leg, early onset, faults that resolve within a second or two).
FAST_MODEL = """
[state]
onset_s = { dist = "uniform", lo = 1.5, hi = 2.5 }
phase = { dist = "choice", values = ["cruise", "turn", "hover"] }
speed_ms = { dist = "uniform", lo = 3.0, hi = 6.0 }
heading_deg = { dist = "uniform", lo = 0.0, hi = 360.0 }
altitude_m = 12.0
wind_ms = { dist = "uniform", lo = 0.0, hi = 3.0 }
wind_dir_deg = { dist = "uniform", lo = 0.0, hi = 360.0 }
gust_ms = 0.5
soc0 = { dist = "uniform", lo = 0.5, hi = 1.0 }
lane_side = { dist = "choice", values = [1, -1] }

[[class]]
name = "motor_loss"
kind = "motor_efficiency"
rate = 3.0
instance = { dist = "int", lo = 1, hi = 6 }
magnitude = { dist = "uniform", lo = 0.3, hi = 1.0 }
bound_s = "tau_max"

[[class]]
name = "scm_rogue"
kind = "scm_rogue_setpoint"
rate = 1.0
magnitude = { dist = "uniform", lo = 5.0, hi = 30.0 }
bound_s = 0.25

[[class]]
name = "fcs_silent_tight"  # FCS_STATUS stops: its staleness timer (~1 s) cannot meet 0.1 s, missed either way
kind = "fcs_silent"
rate = 1.0
bound_s = 0.1
lambda_fc = true
"""


def test_default_model_covers_the_issue_and_every_kind_is_known() -> None:
    m = load_fault_model()
    names = {c.name for c in m.classes}
    assert names >= ISSUE_CLASSES
    assert all(c.kind in VEHICLE_KINDS or c.kind in HARNESS_KINDS for c in m.classes)
    assert {c.name for c in m.classes if c.lambda_fc} >= {"fc_output_frozen", "fc_alloc_wrong", "fcs_heartbeat_stop"}
    assert len(m.digest) == 64


def test_sampler_is_seeded_and_draws_by_rate() -> None:
    m = load_fault_model()
    assert sample(m, 42) == sample(m, 42) and sample(m, 42) != sample(m, 43)
    assert plan(m, 7, 5) == plan(m, 7, 50)[:5]  # a run's draw does not depend on how many runs there are
    assert run_seed(7, 3) == run_seed(7, 3) != run_seed(8, 3)
    specs = plan(m, 1, 4000)
    counts = collections.Counter(s.fault_class for s in specs)
    total = sum(c.rate for c in m.classes)
    for c in m.classes:  # within 5 standard deviations of the expected count
        p = c.rate / total
        assert abs(counts[c.name] - 4000 * p) < 5 * math.sqrt(4000 * p * (1 - p)) + 1, c.name
    motor = [s for s in specs if s.fault_class == "motor_loss"]
    assert all(1 <= s.instance <= 6 and 0.0 <= s.magnitude <= 1.0 for s in motor)
    assert {s.instance for s in motor} == set(range(1, 7))
    assert sum(s.magnitude < 0.05 for s in motor) > 30  # below the RPM check's threshold, on purpose
    assert {s.phase for s in specs} == {"cruise", "turn", "hover"}
    assert all(2.0 <= s.onset_s <= 5.0 and 15.0 <= s.altitude_m <= 30.0 for s in specs)
    assert sample(m, 5, classes=["scm_crash"]).fault_class == "scm_crash"


def test_motor_bound_is_tau_max_of_the_lost_thrust() -> None:
    assert tau_max_s(1.0) == pytest.approx(0.179, abs=0.002)  # the README's 0.18 s for a whole motor at hover
    assert tau_max_s(0.4) == pytest.approx(0.283, abs=0.002)  # and 283 ms for 40 %
    assert tau_max_s(1e-6) == 60.0 and tau_max_s(0.0) == 60.0 and tau_max_s(100.0) == 0.1  # never below TAU_MAX


def test_a_broken_model_names_file_and_field() -> None:
    with pytest.raises(FaultModelError, match=r"m.toml: class\[0\] \(x\): kind: unknown 'motr'"):
        parse_fault_model(FAST_MODEL.replace('kind = "motor_efficiency"', 'kind = "motr"').replace(
            'name = "motor_loss"', 'name = "x"'), "m.toml")
    with pytest.raises(FaultModelError, match="dist must be one of"):
        parse_fault_model(FAST_MODEL.replace('dist = "int"', 'dist = "normal"'), "m.toml")
    with pytest.raises(FaultModelError, match="state: missing"):
        parse_fault_model(FAST_MODEL.replace("altitude_m = 12.0", ""), "m.toml")


@pytest.fixture(scope="module")
def fast_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("model") / "fast.toml"
    p.write_text(FAST_MODEL)
    return p


@pytest.fixture(scope="module")
def pool_campaign(tmp_path_factory: pytest.TempPathFactory, fast_model: Path) -> dict:  # type: ignore[type-arg]
    root = tmp_path_factory.mktemp("pool")
    return harness_campaign(root, 2026, 20, faults=str(fast_model), workers=2, progress=False, quiet=True)


@pytest.mark.slow
def test_twenty_runs_bit_identical_on_the_pool_and_a_dask_local_cluster(pool_campaign: dict, fast_model: Path,  # type: ignore[type-arg]
                                                                       tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed", reason="Dask's distributed is not installed")
    assert pool_campaign["complete"] and pool_campaign["timing"]["engine"].startswith("process pool")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as lc, \
            distributed.Client(lc) as client:
        doc = harness_campaign(tmp_path / "dask", 2026, 20, faults=str(fast_model), client=client, progress=False,
                               quiet=True)
    assert doc["timing"]["engine"].startswith("dask")
    a = [r["digest"] for r in pool_campaign["results"]]
    b = [r["digest"] for r in doc["results"]]
    assert len(a) == 20 and a == b
    assert all(result_digest(r) == r["digest"] for r in doc["results"])
    assert pool_campaign["coverage"] == doc["coverage"]
    # Every class of the small model was drawn, and the silent flight core (held to a bound shorter than its
    # staleness timer) was missed. (The inverted outputs were that class once; CMD/MON now sees them at the onset.)
    assert {r["spec"]["fault_class"] for r in doc["results"]} == {"motor_loss", "scm_rogue", "fcs_silent_tight"}
    fc = doc["coverage"]["classes"]["fcs_silent_tight"]
    assert fc["covered"] == 0 and fc["late"] + fc["hazardous"] >= 1


@pytest.mark.slow
def test_resume_after_an_interrupt(pool_campaign: dict, fast_model: Path, tmp_path: Path) -> None:  # type: ignore[type-arg]
    root = tmp_path / "resume"

    def interrupt_after_three(i: int, r: dict) -> None:  # type: ignore[type-arg]
        if len(read_results(root)) == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        harness_campaign(root, 2026, 8, faults=str(fast_model), workers=1, progress=False, quiet=True,
                         on_result=interrupt_after_three)
    assert len(read_results(root)) == 3
    part = json.loads((root / "campaign.json").read_text())
    assert not part["complete"] and part["runs_done"] == 3 and part["timing"]["interrupted"]
    with (root / "results.jsonl").open("a") as f:
        f.write('{"index": 7, "se')  # a kill in the middle of a line
    doc = harness_campaign(root, 2026, 8, faults=str(fast_model), workers=1, progress=False, quiet=True)
    assert doc["complete"] and doc["timing"]["reused"] == 3 and doc["timing"]["ran"] == 5
    assert [r["digest"] for r in doc["results"]] == [r["digest"] for r in pool_campaign["results"][:8]]
    with pytest.raises(CampaignError, match="holds another campaign"):
        harness_campaign(root, 2027, 8, faults=str(fast_model), workers=1, progress=False, quiet=True)


@pytest.mark.slow
def test_missed_cases_print_a_replay_that_reproduces_them(pool_campaign: dict, fast_model: Path,  # type: ignore[type-arg]
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    missed = pool_campaign["missed"]
    assert missed and all(m["replay"].startswith("swarm-sitl campaign --replay ") for m in missed)
    m = missed[0]
    args = argparse.Namespace(replay=m["seed"], faults=str(fast_model), out=None, world="harness")
    assert campaign_main(args) == 0
    out = capsys.readouterr().out
    assert f"digest {m['digest']}" in out and m["outcome"] in out


def test_swarm_world_plans_are_repeatable_and_inside_the_mission() -> None:
    base = load_scenario("conops-motor-fault")
    a = plan_runs(base, 20, list(FAULT_DRAWS))
    b = plan_runs(base, 20, list(FAULT_DRAWS))
    assert [p.faults for p in a] == [p.faults for p in b]
    assert len({p.seed for p in a}) == 20
    for p in a:
        (f,) = p.faults
        assert 0 <= f.agent < base.agents.count
        assert f.t_s >= 30.0 and p.duration_s <= f.t_s + 20.0 + 1e-9
        (i0, i1), (m0, m1) = FAULT_DRAWS[f.kind]
        assert i0 <= f.instance <= i1 and m0 <= f.magnitude <= m1


def test_unknown_kind_is_refused_with_the_field_named() -> None:
    with pytest.raises(CampaignError, match="--kinds: unknown motr"):
        plan_runs(load_scenario("conops-motor-fault"), 3, ["motr"])


@pytest.mark.slow
def test_one_run_swarm_campaign_writes_campaign_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = argparse.Namespace(scenario="conops-motor-fault", agents=2, seed=3, duration=55.0, out=str(tmp_path / "c"),
                              keys=str(tmp_path / "keys"), runs=1, kinds="motor_efficiency", world="swarm", workers=1,
                              no_progress=True)
    assert campaign_main(args) == 0
    data = json.loads((tmp_path / "c" / "campaign.json").read_text())
    (summary,) = data["runs"]
    (fault,) = summary["faults"]
    assert fault["kind"] == "motor_efficiency" and fault["detected_s"] is not None
    assert data["coverage"]["classes"]["motor_efficiency"]["injected"] == 1
    assert "CP lower" in capsys.readouterr().out


def test_a_drift_is_held_to_the_time_its_error_needs_to_be_seen_plus_the_detection() -> None:
    drift = FAST_MODEL.replace('name = "motor_loss"', 'name = "drift"').replace(
        'bound_s = "tau_max"', 'bound_s = { crossing_m = 2.7, then_s = 0.6 }', 1)
    fc = parse_fault_model(drift, "m.toml").by_name()["drift"]
    assert fc.bound_for(2.0) == pytest.approx(2.7 / 2.0 + 0.6) and fc.bound_for(0.05) == pytest.approx(54.6)
    assert fc.bound_for(0.0) == 60.0 and fc.bound_for(1e-9) == 60.0  # no error, no detection due
    for bad in ("{ crossing_m = 2.7 }", "{ crossing_m = -1.0, then_s = 0.6 }", "{ crossing_m = nan, then_s = 0.6 }",
                "{ crossing_m = 2.7, then_s = 0.6, slack = 1.0 }", '"soon"', "0"):
        with pytest.raises(FaultModelError, match=r"m.toml: class\[0\] \(drift\): bound_s must be"):
            parse_fault_model(drift.replace("{ crossing_m = 2.7, then_s = 0.6 }", bad, 1), "m.toml")


@pytest.mark.slow
def test_a_class_subset_campaign_replays_its_own_runs(fast_model: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    """A campaign over some classes draws each run from those: its printed replay carries --classes, and that
    command (through the CLI) flies the same run bit for bit, not the run the whole model draws from the seed."""
    import shlex

    from swarm_sitl.cli import main as cli_main

    doc = harness_campaign(tmp_path / "sub", 7, 2, faults=str(fast_model), classes=["fcs_silent_tight"],
                           workers=1, progress=False, quiet=True)
    m = doc["missed"][0]  # the tight bound is missed whenever it is drawn, and it is all that is drawn
    assert m["class"] == "fcs_silent_tight" and m["replay"].endswith(" --classes fcs_silent_tight")
    capsys.readouterr()
    assert cli_main(shlex.split(m["replay"])[1:]) == 0
    out = capsys.readouterr().out
    assert f"digest {m['digest']}" in out and out.splitlines()[1].startswith("fcs_silent_tight ")
