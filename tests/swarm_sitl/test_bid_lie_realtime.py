"""The position lie in real time: `swarm-sitl run` of a scenario TOML with lying_bid_position (the lockstep run
of the same lie: tests/swarm_sitl/test_charge_lie.py).

Real processes (a vehicle, an FMU and a companion per agent, the mesh hub), at speed 1: agent D's companion
process, switched by its lie control file at the fault's onset, bids from the entry of the sector farthest
from it; A, B and C judge the bids against the position D's FMU signed into the attestation they name and
refuse them (`position_off`): D out of the market, counted as `rejected_position` in summary.json, and the
three agree on every sector without it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from procs import stop
from rt_ports import claim_port_offset
from test_charge_lie import D, _far_sector_lie

from swarm_sitl.runfolder import read_summary
from swarm_sitl.scenario import scenarios_dir

ROOT = Path(__file__).resolve().parents[2]
RUN_S = 14.0


@pytest.mark.slow
def test_the_position_liar_is_refused_in_real_time_as_in_lockstep(tmp_path: Path) -> None:
    table, far, _entry = _far_sector_lie()
    text = (scenarios_dir() / "battery-sag.toml").read_text(encoding="utf-8").split("[[faults]]")[0]
    text = text.replace('name = "battery-sag"', 'name = "rt-position-lie"').replace("duration_s = 150.0",
                                                                                  f"duration_s = {RUN_S}")
    scenario = tmp_path / "rt-position-lie.toml"
    scenario.write_text(text + table.replace("duration_s = 10.0", "duration_s = 6.0"))
    env = dict(os.environ, SWARM_SITL_PORT_OFFSET=str(claim_port_offset()), PYTHONUNBUFFERED="1")
    with (tmp_path / "launcher.out").open("wb") as out:
        proc = subprocess.Popen([sys.executable, "-m", "swarm_sitl", "run", "--no-dashboard", "--out",
                                 str(tmp_path / "run"), "--keys", str(tmp_path / "keys"), "--scenario", str(scenario),
                                 "--speed", "1"], cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=True)
        try:
            rc = proc.wait(300)
        finally:
            stop(proc, group=True)
    folder = tmp_path / "run"
    assert rc == 0, (tmp_path / "launcher.out").read_text()[-3000:]
    events = [json.loads(line) for line in (folder / "events.jsonl").read_text().splitlines()]
    world = [e for e in events if e.get("kind") == "lying_bid_position"]  # attack_end: from D's companion process
    assert [(e["agent"], e["event"]) for e in world] == [(D, "fault_onset"), (D, "fault_injection"), (D, "attack_end")]
    assert world[1]["via"] == "control file D.companion.lie to D.companion" and world[2]["sent"] == 60
    refused = [e for e in events if e["event"] == "bid_refused" and e["reason"] == "position_off"]
    assert refused and {e["peer"] for e in refused} == {D} and {e["agent"] for e in refused} == {0, 1, 2}
    assert all(e["out_of_market"] and e["off_m"] > 45.0 > e["tol_m"] for e in refused)
    assert all(e["peer"] == D for e in events if e["event"] == "bid_refused" and e["out_of_market"])  # honest: never
    awards = [e for e in events if e["event"] == "award" and e["agent"] != D]
    last = {e["agent"]: e for e in awards}
    assert set(last) == {0, 1, 2} and all(D not in e["participants"] for e in last.values())
    assert len({(e["epoch"], e["digest"]) for e in last.values()}) == 1  # one assignment among A, B and C
    held = {t for e in last.values() for t in e["bundle"]}
    assert far in held and {0, 1, 2, 3} <= held  # every sector, the far one among them, without D
    summary = read_summary(folder / "summary.json")
    assert summary["security"]["rejected_position"] >= 3
