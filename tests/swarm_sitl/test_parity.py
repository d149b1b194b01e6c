"""Lockstep and real time run one scenario executor and one summary assembly (swarm_sitl/executor.py),
so the same scenario gives summaries that agree field by field: exactly where nothing depends on
timing, within the real-time jitter for the fault latencies, and the security counters within the
loss of the interface-local multicast SMI. `EXEMPT` says which fields are not compared and why.

The real-time run is `swarm-sitl run` at speed 1 in its own session (stopped by its pid whatever
happens), every port shifted by $SWARM_SITL_PORT_OFFSET (a slot of its own: tests/rt_ports.py).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from procs import stop
from rt_ports import claim_port_offset

from swarm_sitl.runfolder import read_summary
from swarm_sitl.runner import run_lockstep
from swarm_sitl.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]
# Two agents, 36 s: an intruder's forged health on A while the agents fly to their sectors, then motor 5
# of B at -40 % (hex-to-quad, V_SAFE, relay role, reallocation); an FMU parameter the SMI node runs on.
SCENARIO = (ROOT / "scenarios" / "conops-motor-fault.toml").read_text().split("[[faults]]")[0] \
    .replace('name = "conops-motor-fault"', 'name = "parity"').replace("duration_s = 180.0", "duration_s = 36.0") \
    .replace("count = 4\n", "count = 2\n", 1) + """
[params.fmu]
FMU_HB_TIMEOUT = 0.8

[[faults]]
t_s = 12.0
agent = "A"
kind = "forged_health"

[[faults]]
t_s = 22.0
agent = "B"
kind = "motor_efficiency"
instance = 5
magnitude = 0.4
"""
# Three agents, 32 s: C's companion turns hostile at 12 s for 14 s (it claims NOMINAL, withholds its FMU's
# attestation and speaks in B's name, the lying-companion scenario's lie), then motor 5 of C at -40 % at 18 s.
LYING = (ROOT / "scenarios" / "conops-motor-fault.toml").read_text().split("[[faults]]")[0] \
    .replace('name = "conops-motor-fault"', 'name = "parity-lying"').replace("duration_s = 180.0", "duration_s = 32.0") \
    .replace("count = 4\n", "count = 3\n", 1) + """
[[faults]]
t_s = 12.0
agent = "C"
kind = "lying_companion"
instance = 2
duration_s = 14.0

[[faults]]
t_s = 18.0
agent = "C"
kind = "motor_efficiency"
instance = 5
magnitude = 0.4
"""
EXACT = ("scenario", "seed", "agents", "complete", "reason")
EXACT_NESTED = {"coverage": ("cells_total",), "targets": ("total",),
                "safety": ("crashes", "geofence_breaches", "spurious_enforcements")}
FAULT_EXACT = ("agent", "kind", "health_vector", "contained")
LATENCY_S = {"detected_s": 0.1, "enforced_s": 0.1, "propagated_s": 0.3, "reallocated_s": 0.4}
ONSET_S = 0.15  # the launcher fires faults from its 10 Hz housekeeping
SECURITY_REL, SECURITY_ABS = 0.2, 5  # the attack's 10 Hz ticks on the wall clock and the SMI multicast's loss
EXEMPT = {
    "mode": "lockstep / realtime by definition",
    "wall_time_s": "wall time", "real_time_factor": "wall time",
    "sim_time_s": "real time ends on the wall clock (compared within 0.5 s)",
    "coverage.cells_searched, fraction, complete_s": "which cells are searched by the end depends on the flight's real timing",
    "tasks.*": "how many auctions clear, and the orphaned/duplicated cells, follow when the bids arrive",
    "targets.found, first_found_s": "camera detections are random draws per frame over a target",
    "safety.min_separation_m": "real time samples it at 10 Hz from the GCS stream, gated by a landed flag the "
                               "telemetry reports late (6.0 m in lockstep, 5.6-7.7 m in real time); only no "
                               "near miss (at least half of lockstep's) is checked",
    "faults[].max_tilt_deg": "the manoeuvres after the fault follow the reallocation's timing",
    "security.attested_overrides": "a claim and the attestation that overrides it are separate frames: their "
                                   "order at a receiver follows real timing",
    "security.denied_commands, denied_unknown": "in real time the companion's first takeoff commands can "
                                                "reach the gateway before the vehicle's first telemetry",
}
SECURITY_EXEMPT = {"attested_overrides", "denied_commands", "denied_unknown"}


def compare(ls: dict[str, Any], rt: dict[str, Any]) -> list[str]:
    """Every disagreement between a lockstep and a real-time summary of one scenario (EXEMPT aside)."""
    bad: list[str] = []
    for k in EXACT:
        if ls[k] != rt[k]:
            bad.append(f"{k}: {ls[k]!r} != {rt[k]!r}")
    for block, keys in EXACT_NESTED.items():
        bad += [f"{block}.{k}: {ls[block][k]!r} != {rt[block][k]!r}" for k in keys if ls[block][k] != rt[block][k]]
    if abs(ls["sim_time_s"] - rt["sim_time_s"]) > 0.5:
        bad.append(f"sim_time_s: {ls['sim_time_s']} vs {rt['sim_time_s']}")
    if rt["safety"]["min_separation_m"] < 0.5 * ls["safety"]["min_separation_m"]:  # exempt, but no near miss
        bad.append(f"min_separation_m: {ls['safety']['min_separation_m']} vs {rt['safety']['min_separation_m']}")
    if len(ls["faults"]) != len(rt["faults"]):
        return [*bad, f"faults: {len(ls['faults'])} != {len(rt['faults'])}"]
    for n, (a, b) in enumerate(zip(ls["faults"], rt["faults"], strict=True)):
        bad += [f"faults[{n}].{k}: {a[k]!r} != {b[k]!r}" for k in FAULT_EXACT if a[k] != b[k]]
        if abs(a["onset_s"] - b["onset_s"]) > ONSET_S:
            bad.append(f"faults[{n}].onset_s: {a['onset_s']} vs {b['onset_s']}")
        for k, tol in LATENCY_S.items():
            if (a[k] is None) != (b[k] is None):
                bad.append(f"faults[{n}].{k}: {a[k]} vs {b[k]}")
            elif a[k] is not None and abs((a[k] - a["onset_s"]) - (b[k] - b["onset_s"])) > tol:
                bad.append(f"faults[{n}].{k} - onset: {a[k] - a['onset_s']:.3f} vs {b[k] - b['onset_s']:.3f} s")
    if list(ls["security"]) != list(rt["security"]):
        bad.append(f"security keys: {sorted(set(ls['security']) ^ set(rt['security']))}")
    for k in set(ls["security"]) & set(rt["security"]) - SECURITY_EXEMPT:
        x, y = ls["security"][k], rt["security"][k]
        if abs(x - y) > max(SECURITY_ABS, SECURITY_REL * max(x, y)):
            bad.append(f"security.{k}: {x} vs {y}")
    return bad


def test_compare_holds_a_summary_to_itself_and_names_each_disagreement() -> None:
    s: dict[str, Any] = {"scenario": "x", "seed": 1, "agents": 2, "complete": True, "reason": None, "sim_time_s": 36.0,
                         "coverage": {"cells_total": 96}, "targets": {"total": 3},
                         "safety": {"crashes": 0, "geofence_breaches": 0, "spurious_enforcements": 0,
                                    "min_separation_m": 6.0},
                         "faults": [{"agent": 1, "kind": "motor_efficiency", "health_vector": ["NOMINAL"] * 3,
                                     "contained": True, "onset_s": 22.0, "detected_s": 22.012, "enforced_s": None,
                                     "propagated_s": None, "reallocated_s": None}],
                         "security": {"rejected_smi_auth": 98, "attested_overrides": 0}}
    assert compare(s, s) == []
    other = {**s, "faults": [{**s["faults"][0], "detected_s": 22.4, "contained": False}],
             "security": {"rejected_smi_auth": 40, "attested_overrides": 10}}
    assert compare(s, other) == ["faults[0].contained: True != False", "faults[0].detected_s - onset: 0.012 vs 0.400 s",
                                 "security.rejected_smi_auth: 98 vs 40"]


def _both(tmp_path: Path, text: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """The lockstep and the real-time (speed 1) summaries of scenario `text`."""
    path = tmp_path / "parity.toml"
    path.write_text(text)
    keys = tmp_path / "keys"
    ls = run_lockstep(load_scenario(path), tmp_path / "lockstep", keys_dir=keys, report=False, capture=False,
                      workers=1)
    env = dict(os.environ, SWARM_SITL_PORT_OFFSET=str(claim_port_offset()), PYTHONUNBUFFERED="1")
    with open(tmp_path / "launcher.out", "wb") as out:
        proc = subprocess.Popen([sys.executable, "-m", "swarm_sitl", "run", "--no-dashboard", "--scenario", str(path),
                                 "--speed", "1", "--out", str(tmp_path / "realtime"), "--keys", str(keys)],
                                cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            rc = proc.wait(180)
        finally:
            stop(proc, 20.0, group=True)  # its children too, if it will not end
    assert rc == 0, (tmp_path / "launcher.out").read_text()[-3000:]
    return ls, read_summary(tmp_path / "realtime")


def _events(folder: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (folder / "events.jsonl").read_text().splitlines()]


@pytest.mark.slow
def test_lockstep_and_real_time_at_speed_1_give_the_same_summary(tmp_path: Path) -> None:
    ls, rt = _both(tmp_path, SCENARIO)
    assert rt["mode"] == "realtime" and ls["mode"] == "lockstep"
    # The attack and the fault really happened in both (not two empty summaries agreeing).
    assert ls["security"]["rejected_smi_auth"] > 50 and ls["faults"][1]["detected_s"] is not None
    # The attack's frame count is the scenario's (5 s at 10 Hz) in both: the real-time attacker sends the ticks a
    # late launcher pass missed, so a loaded machine does not thin the attack (it did: 39 ticks, 78 refusals).
    sent = [[e["sent"] for e in map(json.loads, (d / "events.jsonl").read_text().splitlines())
             if e["event"] == "attack_end"] for d in (tmp_path / "lockstep", tmp_path / "realtime")]
    assert sent[0] == sent[1] == [50], sent
    assert compare(ls, rt) == [], (ls, rt)


@pytest.mark.slow
def test_the_lying_companion_in_lockstep_and_in_real_time(tmp_path: Path) -> None:
    """C's companion process tells the lie itself (swarm_sitl.companion_lie, switched by its control file):
    in both modes the lie goes out on C's own radio (its range and loss; C never hears it), C's peers refuse
    its claims in B's name (bad_identity), take C for what its FMU attests once
    the last NOMINAL attestation expires after the motor fault, C's own SCM never reports the fault, the lie
    sends its 140 ticks, and the summaries agree (security counters included) as the scenario above."""
    ls, rt = _both(tmp_path, LYING)
    for mode, folder in (("lockstep", tmp_path / "lockstep"), ("realtime", tmp_path / "realtime")):
        ev = _events(folder)
        # The world starts the lie; its end is said by who told it: lockstep's world, in real time C's companion
        # process itself (the merge names an event's source by the file it is in: 013eb71)
        told = [(e["agent"], e["source"], e["event"]) for e in ev if e.get("kind") == "lying_companion"
                and e["event"] in ("fault_onset", "attack_end")]  # fmt: skip
        teller = "world" if mode == "lockstep" else "scm"
        assert told == [(2, "world", "fault_onset"), (2, teller, "attack_end")], (mode, told)
        lie = next(e["t"] for e in ev if e["event"] == "fault_onset" and e.get("kind") == "lying_companion")
        motor = next(e["t"] for e in ev if e["event"] == "fault_onset" and e.get("kind") == "motor_efficiency")
        assert [e["sent"] for e in ev if e["event"] == "attack_end"] == [140], mode
        assert any(e["event"] == "detection" and e["agent"] == 2 and e["source"] == "fmu" and e["t"] > motor
                   for e in ev), mode  # fmt: skip
        assert not [e for e in ev if e["event"] == "health_change" and e["agent"] == 2 and e["source"] == "scm"
                    and e["t"] > lie], mode  # fmt: skip
        found = {e["agent"] for e in ev if e["event"] == "claim_contradicted" and e.get("peer") == 2 and e["t"] > motor}
        assert found == {0, 1}, (mode, found)
        bad = {e["agent"] for e in ev if e["event"] == "rejection" and e.get("reason") == "bad_identity"
               and e.get("claimed") == 1 and e["t"] > lie}  # fmt: skip
        assert 0 in bad and 2 not in bad, (mode, bad)  # on C's own radio, which does not hear itself
        assert not [e for e in ev if e["event"] == "agent_lost" and e["t"] > lie], mode
    if mode == "realtime":
        assert any(e["event"] == "fault_injection" and e.get("via") == "control file C.companion.lie to C.companion"
                   for e in ev)  # fmt: skip
    assert ls["security"]["rejected_identity"] > 0 and rt["security"]["rejected_identity"] > 0
    assert compare(ls, rt) == [], (ls, rt)
