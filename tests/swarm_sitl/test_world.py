"""The paper's ConOps end to end in lockstep: real JSBSim vehicles, SMI with SecOC, FMU, gateway, mesh.

A motor of agent D loses 40 % thrust mid-search; the FMU detects it, commands hex-to-quad and the
speed cap, the swarm learns D's health vector over the mesh, D becomes a relay and the others take
its cells. Timings are compared with the paper's ConOps budgets (§V-D), not with a measured figure.
"""

from __future__ import annotations

import json

import pytest

from swarm_sitl.runner import run_lockstep
from swarm_sitl.scenario import load_scenario, with_overrides

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def conops(tmp_path_factory):
    out = tmp_path_factory.mktemp("conops")
    sc = with_overrides(load_scenario("conops-motor-fault"), duration_s=135.0)  # search ends near 117 s
    return run_lockstep(sc, out=out / "run", keys_dir=out / "keys", report=True)


def test_motor_fault_is_detected_enforced_propagated_and_reallocated_within_budget(conops):
    (f,) = conops["faults"]
    assert f["agent"] == 3 and f["kind"] == "motor_efficiency"
    assert f["health_vector"] == ["NOMINAL", "DEGRADED", "NOMINAL"]
    onset = f["onset_s"]
    assert f["detected_s"] - onset <= 0.050
    assert f["enforced_s"] - onset <= 0.100
    assert f["propagated_s"] - onset <= 0.200
    assert f["reallocated_s"] - onset <= 0.500
    assert f["contained"] and f["max_tilt_deg"] < 30.0


def test_search_completes_without_crash_orphan_or_duplicate(conops):
    assert conops["coverage"]["fraction"] == 1.0
    assert conops["tasks"] == {**conops["tasks"], "orphaned": 0, "duplicated": 0}
    assert conops["safety"]["crashes"] == 0 and conops["safety"]["geofence_breaches"] == 0
    assert conops["safety"]["spurious_enforcements"] == 0


def test_run_folder_has_every_output(conops):
    from pathlib import Path

    folder = Path(conops["_folder"])
    for name in ("summary.json", "events.jsonl", "report.html", "agent_D.tlog", "trajectory.csv"):
        assert (folder / name).stat().st_size > 0, name
    assert json.loads((folder / "summary.json").read_text())["mode"] == "lockstep"
    assert any(folder.glob("smi_D.*"))
