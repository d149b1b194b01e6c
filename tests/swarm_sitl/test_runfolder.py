"""Run folder: names, event log, the summary.json contract of DESIGN.md §5, and the recorder."""

from __future__ import annotations

import copy
import enum
import json
from datetime import UTC, datetime
from pathlib import Path

import pytest

from swarm_sitl.runfolder import (
    EventLog,
    FaultResult,
    Recorder,
    RunFolder,
    Summary,
    SummaryError,
    read_coverage,
    read_events,
    read_summary,
    read_trajectory,
    validate_summary,
    write_summary,
)
from swarm_sitl.scenario import load_scenario

# The contract, written out independently of the code under test: field -> JSON type(s).
CONTRACT_TOP = {"scenario": str, "mode": str, "seed": int, "agents": int, "sim_time_s": float, "wall_time_s": float,
                "real_time_factor": float, "faults": list, "coverage": dict, "tasks": dict, "targets": dict,
                "safety": dict, "security": dict, "complete": bool, "reason": type(None)}  # fmt: skip
CONTRACT_FAULT = {"agent", "kind", "onset_s", "detected_s", "enforced_s", "propagated_s", "reallocated_s",
                  "health_vector", "contained", "max_tilt_deg"}  # fmt: skip
CONTRACT_PARTS = {
    "coverage": {"cells_total", "cells_searched", "fraction", "complete_s"},
    "tasks": {"auctions", "orphaned", "duplicated"},
    "targets": {"total", "found", "first_found_s"},
    "safety": {"crashes", "geofence_breaches", "min_separation_m", "spurious_enforcements"},
    "security": {"rejected_unsigned", "rejected_bad_signature", "rejected_replay", "rejected_smi_auth"},
}


def sample_summary() -> Summary:
    s = Summary(scenario="conops-motor-fault", mode="lockstep", seed=1, agents=4, sim_time_s=180.0,
                wall_time_s=12.5, real_time_factor=14.4)  # fmt: skip
    s.faults.append(FaultResult(agent=3, kind="motor_efficiency", onset_s=60.0, detected_s=60.032, enforced_s=60.06,
                                propagated_s=60.15, reallocated_s=60.41, health_vector=["NOMINAL", "DEGRADED", "NOMINAL"],
                                contained=True, max_tilt_deg=4.2))  # fmt: skip
    s.coverage.cells_total, s.coverage.cells_searched, s.coverage.fraction = 64, 64, 1.0
    s.safety.min_separation_m = 5.7
    return s


def test_default_folder_name_and_paths(tmp_path: Path) -> None:
    now = datetime(2026, 12, 14, 3, 4, 5, tzinfo=UTC)
    a = RunFolder.create(None, "conops-motor-fault", root=tmp_path, now=now)
    b = RunFolder.create(None, "conops-motor-fault", root=tmp_path, now=now)
    assert a.path.name == "conops-motor-fault-20261214T030405Z" and a.path.is_dir()
    assert b.path != a.path and b.path.is_dir()  # same second: still a fresh folder
    assert a.tlog("D").name == "agent_D.tlog" and a.smi_log("D").name == "smi_D.log"
    assert a.smi_log("A", "blf").name == "smi_A.blf" and a.summary.name == "summary.json"
    c = RunFolder.create(tmp_path / "mine" / "deep", "x")
    assert c.path == tmp_path / "mine" / "deep" and c.path.is_dir()


def test_summary_round_trip_matches_the_contract(tmp_path: Path) -> None:
    folder = RunFolder.create(tmp_path / "r", "x")
    write_summary(folder, sample_summary())
    d = json.loads(folder.summary.read_text())
    assert set(d) == set(CONTRACT_TOP)
    for k, t in CONTRACT_TOP.items():
        assert isinstance(d[k], int | float) if t is float else isinstance(d[k], t), k
    assert set(d["faults"][0]) == CONTRACT_FAULT
    for part, keys in CONTRACT_PARTS.items():
        assert set(d[part]) == keys, part
    assert read_summary(folder) == d
    assert Summary.from_dict(d).to_dict() == d


@pytest.mark.parametrize(
    ("mutate", "field"),
    [
        (lambda d: d.pop("seed"), "seed"),
        (lambda d: d.update(extra=1), "extra"),
        (lambda d: d.update(mode="fast"), "mode"),
        (lambda d: d.update(agents=4.0), "agents"),
        (lambda d: d["faults"][0].update(detected_s="soon"), "faults[0].detected_s"),
        (lambda d: d["faults"][0].update(health_vector=["NOMINAL", "BAD", "NOMINAL"]), "faults[0].health_vector"),
        (lambda d: d["faults"][0].update(contained=1), "faults[0].contained"),
        (lambda d: d["faults"][0].pop("max_tilt_deg"), "faults[0].max_tilt_deg"),
        (lambda d: d["coverage"].update(fraction=1.5), "coverage.fraction"),
        (lambda d: d["coverage"].update(complete_s=float("nan")), "coverage.complete_s"),
        (lambda d: d["security"].update(rejected_replay=None), "security.rejected_replay"),
        (lambda d: d["safety"].pop("crashes"), "safety.crashes"),
        (lambda d: d.update(tasks=[]), "tasks"),
        (lambda d: d.pop("complete"), "complete"),
        (lambda d: d.update(complete="yes"), "complete"),
        (lambda d: d.update(reason=3), "reason"),
        (lambda d: d.update(complete=False), "reason"),  # an incomplete run says why
        (lambda d: d.update(reason="SIGINT"), "reason"),  # a complete one has no reason
    ],
)
def test_validate_summary_names_the_offending_field(mutate, field: str) -> None:  # type: ignore[no-untyped-def]
    d = copy.deepcopy(sample_summary().to_dict())
    validate_summary(d)
    mutate(d)
    with pytest.raises(SummaryError) as ei:
        validate_summary(d)
    assert ei.value.field == field
    assert str(ei.value).startswith(f"summary.{field}: ")


def test_write_summary_refuses_a_bad_one_and_leaves_no_file(tmp_path: Path) -> None:
    d = sample_summary().to_dict()
    d["seed"] = "one"
    with pytest.raises(SummaryError):
        write_summary(tmp_path, d)
    assert not (tmp_path / "summary.json").exists()


class Sigma(enum.Enum):
    NOMINAL = 0
    DEGRADED = 1


def test_event_log_lines_are_json_and_flushed(tmp_path: Path) -> None:
    path = tmp_path / "events.jsonl"
    log = EventLog(path)
    log.emit(60.0, "D", "fault_onset", kind="motor_efficiency", instance=5)
    log.emit(60.032, "D", "health_change", health_vector=(Sigma.NOMINAL, Sigma.DEGRADED, Sigma.NOMINAL), x=float("inf"))
    # Flushed: another reader sees both lines before close.
    lines = path.read_text().splitlines()
    assert len(lines) == 2
    assert json.loads(lines[1]) == {"t": 60.032, "agent": "D", "event": "health_change",
                                    "health_vector": ["NOMINAL", "DEGRADED", "NOMINAL"], "x": None}  # fmt: skip
    log.close()
    with path.open("a") as f:
        f.write('{"t": 61, "agent"')  # torn line of a killed run
    ev = read_events(path)
    assert [e["event"] for e in ev] == ["fault_onset", "health_change"]
    with pytest.raises(ValueError, match="closed"):
        log.emit(1.0, None, "late")


def test_recorder_throttles_and_saves_what_the_report_needs(tmp_path: Path) -> None:
    folder = RunFolder.create(tmp_path / "r", "x")
    sc = load_scenario("conops-motor-fault")
    with Recorder(folder, min_interval_s=0.5) as rec:
        rec.geometry_from_scenario(sc, sectors=[[(20, -40), (20, -20), (100, -20), (100, -40)]],
                                   sector_cells=[[(25, -35), (35, -35)], [(25, -25)]])  # fmt: skip
        rec.searched_cells([(25, -35)])
        recorded = 0
        for k in range(101):  # 10 s at 10 Hz for two agents
            t = k * 0.1
            for i in (0, 3):
                recorded += rec.sample(t, i, t, -9.0 + 6 * i, 20.0, "OFFBOARD", (Sigma.NOMINAL, "DEGRADED", "nominal"), "sector 1", 0.9)
            rec.coverage(t, t / 10)
    assert recorded == 2 * 21  # 2 Hz per agent
    traj = read_trajectory(folder.trajectory)
    assert set(traj) == {"A", "D"} and len(traj["D"]) == 21
    row = traj["D"][-1]
    assert (row["t"], row["east"], row["sigma_prop"], row["sigma_comm"], row["task"]) == (10.0, 9.0, "DEGRADED", "NOMINAL", "sector 1")
    cov = read_coverage(folder.coverage)
    assert cov[0] == (0.0, 0.0) and cov[-1] == (10.0, 1.0)
    geo = json.loads(folder.geometry.read_text())
    assert geo["area"][0] == [20.0, -40.0] and len(geo["sectors"]) == 1 and set(geo["homes"]) == {"A", "B", "C", "D"}
    assert geo["sector_cells"] == [[[25, -35], [35, -35]], [[25, -25]]] and geo["searched_cells"] == [[25, -35]]
    assert geo["alt_band"] == [0.0, 60.0] and len(geo["targets"]) == 3 and geo["scenario"] == "conops-motor-fault"


# ----------------------------------------------------------------- fresh folders, incomplete runs (issue 12)
def test_the_same_out_twice_gets_a_fresh_folder_never_the_old_one(tmp_path: Path) -> None:
    first = RunFolder.create(tmp_path / "run", "x")
    first.events.write_text('{"t": 0, "agent": null, "event": "old"}\n')
    second = RunFolder.create(tmp_path / "run", "x")
    third = RunFolder.create(tmp_path / "run", "x")
    assert second.path == tmp_path / "run-2" and third.path == tmp_path / "run-3"
    assert not second.events.exists()  # nothing of the first run is appended to
    empty = tmp_path / "made-for-it"
    empty.mkdir()
    assert RunFolder.create(empty, "x").path == empty  # an empty --out (mktemp -d) is used as it is


@pytest.mark.parametrize("name", ["../../escaped-run", "/etc/abs", "a\nb\x07c", "..", ""])
def test_a_default_folder_is_always_inside_the_root_with_a_safe_name(tmp_path: Path, name: str) -> None:
    root = tmp_path / "runs"
    f = RunFolder.create(None, name, root=root)
    assert f.path.parent == root and f.path.is_dir()
    assert all(c.isalnum() or c in "._-" for c in f.path.name) and not f.path.name.startswith(".")


def test_a_folder_that_cannot_be_made_is_one_line(tmp_path: Path) -> None:
    from swarm_sitl.runfolder import RunFolderError

    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    with pytest.raises(RunFolderError) as ei:
        RunFolder.create(blocker / "run", "x")
    assert "a-file" in str(ei.value) and "\n" not in str(ei.value)


def test_incomplete_summary_is_valid_and_says_why(tmp_path: Path) -> None:
    from swarm_sitl.runfolder import incomplete_summary

    d = incomplete_summary("x", "lockstep", 1, 4, "interrupted by SIGTERM", sim_time_s=3.25)
    validate_summary(d)
    assert d["complete"] is False and d["reason"] == "interrupted by SIGTERM" and d["sim_time_s"] == 3.25
    write_summary(tmp_path, d)
    assert read_summary(tmp_path) == d
    assert Summary.from_dict(d).to_dict() == d


def test_geometry_with_a_non_finite_number_is_refused_not_written(tmp_path: Path) -> None:
    folder = RunFolder.create(tmp_path / "r", "x")
    with Recorder(folder) as rec, pytest.raises(ValueError):
        rec.set_geometry([(0.0, 0.0), (0.0, float("nan")), (1.0, 1.0)])
    assert not folder.geometry.exists() or json.loads(folder.geometry.read_text())
