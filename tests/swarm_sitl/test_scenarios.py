"""End to end: every built-in scenario flown in lockstep, its summary.json and events checked.

Each scenario is cut a few seconds after its fault is handled (lockstep_flights.FLIGHTS) and flown
once per session. Per scenario: the fault is detected and enforced by the FMU where it is an FMU
matter, with the health vector of its kind (motor -> <N,D,N>, GNSS -> sigma_nav FAILED, link ->
sigma_comm FAILED, battery -> sigma_prop DEGRADED), the supervisory outcome is the contract's (LAND,
RTB, hex-to-quad + V_SAFE, HOLD then RTB), the swarm reallocates, attacks are rejected and counted, and
nothing crashes. Timings are held to the paper's ConOps budgets (§V-D) where they apply.
"""

from __future__ import annotations

import csv
import math

import pytest
from lockstep_flights import MIN_SEPARATION_M, NOMINAL, Flight, flight_fixture, prefetch_fixture

from companion.config import SwarmConfig
from fmu_gateway.gateway import GW_V_MAX
from fmu_gateway.params import FmuParams
from swarm_sitl.scenario import list_scenarios

pytestmark = pytest.mark.slow

BUILTINS = {  # run name in lockstep_flights -> built-in scenario
    "conops": "conops-motor-fault", "gnss": "gnss-degradation", "link_loss": "link-loss",
    "battery": "battery-sag", "scm_crash": "scm-crash", "rogue": "scm-rogue-setpoints",
    "agent_loss": "agent-loss", "mass_rtb": "mass-rtb", "forged_health": "forged-health",
    "mesh_attacks": "mesh-attacks", "lying": "lying-companion", "breakout": "companion-breakout",
    "hijack": "mesh-hijack",
}
DETECT_BUDGET_S = 0.050  # paper §V-D
ISOLATE_BUDGET_S = 0.100
PROPAGATE_BUDGET_S = 0.200
REALLOCATE_BUDGET_S = 0.500
P = FmuParams()

_prefetch = prefetch_fixture()
conops = flight_fixture("conops")
gnss = flight_fixture("gnss")
link_loss = flight_fixture("link_loss")
battery = flight_fixture("battery")
scm_crash = flight_fixture("scm_crash")
rogue = flight_fixture("rogue")
agent_loss = flight_fixture("agent_loss")
mass_rtb = flight_fixture("mass_rtb")
forged_health = flight_fixture("forged_health")
mesh_attacks = flight_fixture("mesh_attacks")
lying = flight_fixture("lying")
breakout = flight_fixture("breakout")
hijack = flight_fixture("hijack")


def test_every_builtin_scenario_has_an_end_to_end_run():
    # double-loss is flown (to the end of the search) by test_missions.py, the geofence ones by
    # test_geofence_scenarios.py, the OD&CAS encounters by test_odcas_encounters.py and test_odcas_scenarios.py
    assert set(list_scenarios()) - set(BUILTINS.values()) <= {"double-loss", "geofence-gnss-drift", "geofence-wind",
                                                              "odcas-head-on", "odcas-crossing", "odcas-lying-peer",
                                                              "odcas-mass-rtb", "odcas-mesh-blackout"}
    assert set(BUILTINS.values()) <= set(list_scenarios())


# ---------------------------------------------------------------------- every scenario
@pytest.mark.parametrize("run", list(BUILTINS))
def test_no_crash_breach_false_alarm_orphan_duplicate_or_near_miss(run, request):
    f: Flight = request.getfixturevalue(run)
    s = f.summary
    assert s["scenario"] == BUILTINS[run] and s["mode"] == "lockstep"
    assert s["sim_time_s"] == pytest.approx(f.scenario.duration_s, abs=0.01)
    assert len(s["faults"]) == len(f.scenario.faults)
    assert s["safety"]["crashes"] == 0
    assert s["safety"]["geofence_breaches"] == 0
    assert s["safety"]["spurious_enforcements"] == 0
    assert s["tasks"]["duplicated"] == 0
    if run == "mass_rtb":  # nobody is left to fly the cells: every unsearched cell is orphaned, and counted so
        assert s["tasks"]["orphaned"] == s["coverage"]["cells_total"] - s["coverage"]["cells_searched"] > 0
    else:
        assert s["tasks"]["orphaned"] == 0
    assert s["safety"]["min_separation_m"] >= MIN_SEPARATION_M
    assert s["coverage"]["cells_searched"] > 0  # the search was under way when the fault struck
    assert not f.select("crash", source="world")


@pytest.mark.parametrize("run", list(BUILTINS))
def test_every_fault_is_contained(run, request):
    f: Flight = request.getfixturevalue(run)
    for rec in f.summary["faults"]:
        assert rec["contained"], rec
        assert rec["max_tilt_deg"] < 30.0, rec


def _trajectory(f: Flight) -> list[dict[str, str]]:
    with open(f.folder / "trajectory.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def _swarm_reallocated(f: Flight, rec: dict, budget_s: float = REALLOCATE_BUDGET_S) -> None:
    """The swarm side of a fault: agreed on a new assignment within the budget after detection."""
    assert rec["detected_s"] is not None, rec
    assert rec["reallocated_s"] is not None, rec
    assert 0.0 <= rec["reallocated_s"] - rec["detected_s"] <= budget_s, rec


def _agreed_after(f: Flight, t0: float, agents: list[int]) -> tuple[float, str] | None:
    """First time after t0 when every agent in `agents` holds the same new assignment digest."""
    held: dict[int, str] = {}
    before: dict[int, str] = {}
    for e in f.select("assignment", source="scm"):
        if e["agent"] not in agents:
            continue
        (before if e["t"] < t0 else held)[e["agent"]] = e["digest"]
        if e["t"] >= t0 and len(held) == len(agents) and len(set(held.values())) == 1:
            d = next(iter(held.values()))
            if any(before.get(a) != d for a in agents):
                return e["t"], d
    return None


# ---------------------------------------------------------------------- motor (ConOps)
def test_conops_motor_fault_hex_to_quad_speed_cap_within_budgets(conops):
    rec = conops.fault("motor_efficiency", agent=3)
    t0 = rec["onset_s"]
    assert rec["health_vector"] == ["NOMINAL", "DEGRADED", "NOMINAL"]
    assert rec["detected_s"] - t0 <= DETECT_BUDGET_S
    assert rec["enforced_s"] - t0 <= ISOLATE_BUDGET_S
    assert rec["propagated_s"] - t0 <= PROPAGATE_BUDGET_S
    assert rec["reallocated_s"] - t0 <= REALLOCATE_BUDGET_S
    _swarm_reallocated(conops, rec)
    det = conops.first("detection", 3, "fmu", after=t0)
    assert det["fault"] == "RPM_MISMATCH" and det["motor"] == 5
    applied = conops.applied(3, after=t0)
    assert {"DEGRADED_ALLOCATION", "ENFORCE_SAFE_ENVELOPE"} <= set(applied)
    caps = [e["supervision"]["v_safe"] for e in conops.select("enforcement", 3, "fmu", after=t0, phase="commanded")]
    assert caps and all(c == pytest.approx(P.V_SAFE) for c in caps)
    # fail-operational: D is not sent home, it takes the relay task
    assert "RETURN" not in conops.fsm_states(3, after=t0)


# ---------------------------------------------------------------------- GNSS
def test_gnss_degradation_fails_nav_and_lands(gnss):
    rec = gnss.fault("gnss_degrade", agent=1)
    t0 = rec["onset_s"]
    assert rec["health_vector"][0] == "FAILED"
    assert rec["enforced_s"] is not None and rec["enforced_s"] - rec["detected_s"] <= ISOLATE_BUDGET_S
    assert "LAND" in gnss.applied(1, after=t0)
    assert "EMERGENCY_LAND" in gnss.fsm_states(1, after=t0)
    assert gnss.first("mode_change", 1, "scm", after=t0, mode="AUTO_LAND") is not None
    _swarm_reallocated(gnss, rec)
    assert gnss.bundles(1, after=rec["detected_s"])[-1] == []  # B flies no task any more


# ---------------------------------------------------------------------- link
def test_link_loss_fails_comm_and_returns(link_loss):
    rec = link_loss.fault("radio_loss", agent=2)
    t0 = rec["onset_s"]
    assert rec["health_vector"][2] == "FAILED"
    assert rec["enforced_s"] is not None and rec["enforced_s"] - rec["detected_s"] <= ISOLATE_BUDGET_S
    assert "RTB" in link_loss.applied(2, after=t0)
    assert link_loss.first("mode_change", 2, "scm", after=t0, mode="AUTO_RTL") is not None


def test_link_loss_the_swarm_drops_c_and_reallocates_within_budget(link_loss):
    """C cannot tell anyone (its radio is dead): the others drop it by mesh timeout and re-auction."""
    rec = link_loss.fault("radio_loss", agent=2)
    others = [0, 1, 3]
    lost = [link_loss.first("agent_lost", a, "scm", after=rec["onset_s"], peer=2) for a in others]
    assert all(lost), lost
    agreed = _agreed_after(link_loss, rec["onset_s"], others)
    assert agreed is not None
    assert agreed[0] - rec["detected_s"] <= REALLOCATE_BUDGET_S
    assert agreed[0] - max(e["t"] for e in lost if e) <= REALLOCATE_BUDGET_S


def test_link_loss_summary_has_propagation_and_reallocation_times(link_loss):
    rec = link_loss.fault("radio_loss", agent=2)
    assert rec["propagated_s"] is not None and rec["reallocated_s"] is not None


# ---------------------------------------------------------------------- battery
def test_battery_sag_degrades_prop_caps_speed_and_returns(battery):
    rec = battery.fault("battery_sag", agent=0)
    t0 = rec["onset_s"]
    assert rec["health_vector"] == ["NOMINAL", "DEGRADED", "NOMINAL"]
    assert battery.first("detection", 0, "fmu", after=t0)["fault"] == "V_CRIT"
    assert {"RTB", "ENFORCE_SAFE_ENVELOPE"} <= set(battery.applied(0, after=t0))
    assert "RETURN" in battery.fsm_states(0, after=t0)
    assert battery.first("mode_change", 0, "scm", after=t0, mode="AUTO_RTL") is not None
    assert rec["propagated_s"] - rec["detected_s"] <= PROPAGATE_BUDGET_S
    _swarm_reallocated(battery, rec)
    assert battery.bundles(0, after=rec["detected_s"])[-1] == []


# ---------------------------------------------------------------------- SCM crash
def _modes(f: Flight, agent: str) -> list[tuple[float, str]]:
    """(t, autopilot mode) samples of one agent from trajectory.csv (what the vehicle really flew)."""
    return [(float(r["t"]), r["mode"]) for r in _trajectory(f) if r["agent"] == agent]


def test_scm_crash_holds_then_returns(scm_crash):
    rec = scm_crash.fault("scm_crash", agent=1)
    t0 = rec["onset_s"]
    det = scm_crash.first("detection", 1, "fmu", after=t0)
    assert det is not None and det["fault"] == "SCM_LOST" and rec["detected_s"] <= det["t"]
    assert det["t"] - t0 <= P.TAU_TIMEOUT + 0.1  # heartbeat silent > TAU_TIMEOUT
    commanded = [(e["t"], e["action"]) for e in scm_crash.select("enforcement", 1, "fmu", after=t0, phase="commanded")]
    assert [a for _, a in commanded][:2] == ["HOLD", "RTB"], commanded
    assert commanded[1][0] - commanded[0][0] == pytest.approx(P.SCM_GRACE_S, abs=0.1)
    assert scm_crash.applied(1, after=t0)[-1] == "RTB"
    # what B flew: loiter (HOLD) while the FMU waits for its SCM, then RTL
    modes = _modes(scm_crash, "B")
    assert {m for t, m in modes if commanded[0][0] + 0.5 <= t < commanded[1][0]} == {"AUTO_LOITER"}
    assert {m for t, m in modes if t >= commanded[1][0] + 0.5} == {"AUTO_RTL"}


def test_scm_crash_enforced_when_the_hold_took_effect(scm_crash):
    rec = scm_crash.fault("scm_crash", agent=1)
    det = scm_crash.first("detection", 1, "fmu", after=rec["onset_s"])
    assert rec["enforced_s"] - det["t"] <= ISOLATE_BUDGET_S


def test_scm_crash_the_swarm_reallocates_bs_sector(scm_crash):
    rec = scm_crash.fault("scm_crash", agent=1)
    lost = [scm_crash.first("agent_lost", a, "scm", after=rec["onset_s"], peer=1) for a in (0, 2, 3)]
    assert all(lost)
    _swarm_reallocated(scm_crash, rec)
    b_sector = scm_crash.bundles(1)[0]
    after = {t for a in (0, 2, 3) for t in scm_crash.bundles(a, after=rec["onset_s"])[-1]}
    assert set(b_sector) <= after


# ---------------------------------------------------------------------- rogue SCM
def _speeds(f: Flight, agent: str, t0: float, t1: float) -> list[float]:
    rows = [r for r in _trajectory(f) if r["agent"] == agent]
    pts = [(float(r["t"]), float(r["north"]), float(r["east"])) for r in rows if t0 <= float(r["t"]) <= t1]
    return [math.dist(a[1:], b[1:]) / (b[0] - a[0]) for a, b in zip(pts, pts[1:], strict=False) if b[0] > a[0]]


def test_rogue_setpoints_are_clamped_and_refused_vehicle_stays_in_fence(rogue):
    rec = rogue.fault("scm_rogue_setpoint", agent=2)
    t0 = rec["onset_s"]
    filters = rogue.select("filter", 2, "gateway", after=t0)
    verdicts = {e["verdict"] for e in filters}
    assert {"clamped", "rejected"} <= verdicts, verdicts
    assert any("fence" in e["reason"] for e in filters if e["verdict"] == "rejected")
    assert rec["detected_s"] is not None and rec["detected_s"] - t0 <= 0.2
    assert rec["enforced_s"] is not None
    assert rogue.summary["safety"]["geofence_breaches"] == 0 and rec["contained"]
    speeds = _speeds(rogue, "C", t0, rogue.scenario.duration_s)
    assert speeds and max(speeds) <= GW_V_MAX + 1.0  # 30 m/s asked, at most the gateway's cap flown


# ---------------------------------------------------------------------- agent loss
def test_agent_loss_detected_by_heartbeat_timeout_and_reallocated(agent_loss):
    rec = agent_loss.fault("agent_loss", agent=3)
    assert rec["health_vector"] == ["FAILED", "FAILED", "FAILED"]
    # agent_timeout_s after the last heartbeat heard, which came up to one state period (0.1 s) before the onset
    timeout = SwarmConfig.agent_timeout_s
    assert timeout - 0.15 <= rec["detected_s"] - rec["onset_s"] <= timeout + 0.2
    assert rec["propagated_s"] - rec["detected_s"] <= PROPAGATE_BUDGET_S
    _swarm_reallocated(agent_loss, rec)
    d_sector = agent_loss.bundles(3)[0]
    after = {t for a in (0, 1, 2) for t in agent_loss.bundles(a, after=rec["onset_s"])[-1]}
    assert set(d_sector) <= after


# ---------------------------------------------------------------------- mass RTB
def test_mass_rtb_every_agent_fails_comm_and_returns(mass_rtb):
    recs = mass_rtb.summary["faults"]
    assert sorted(r["agent"] for r in recs) == [0, 1, 2, 3]
    for r in recs:
        assert r["health_vector"][2] == "FAILED", r
        assert r["enforced_s"] is not None, r
        assert "RTB" in mass_rtb.applied(r["agent"], after=r["onset_s"])
        assert mass_rtb.first("mode_change", r["agent"], "scm", after=r["onset_s"], mode="AUTO_RTL") is not None


def test_mass_rtb_keeps_separation_on_the_way_home(mass_rtb):
    assert mass_rtb.summary["safety"]["min_separation_m"] >= MIN_SEPARATION_M
    # they did fly home: every agent is at least 40 % closer to home at the end than at the fault
    rows = _trajectory(mass_rtb)
    homes = dict(zip("ABCD", mass_rtb.scenario.homes(), strict=False))
    for ident, home in homes.items():
        mine = [r for r in rows if r["agent"] == ident]
        at_fault = min(mine, key=lambda r: abs(float(r["t"]) - 40.0))
        end = mine[-1]
        d0 = math.dist((float(at_fault["north"]), float(at_fault["east"])), home)
        d1 = math.dist((float(end["north"]), float(end["east"])), home)
        assert d1 <= 0.6 * d0 or d1 < 3.0, (ident, d0, d1)


def test_mass_rtb_returns_in_altitude_corridors_by_agent_id(mass_rtb):
    rows = _trajectory(mass_rtb)
    homes = dict(zip("ABCD", mass_rtb.scenario.homes(), strict=False))
    cruise = {}
    for ident, home in homes.items():
        alts = sorted(float(r["alt"]) for r in rows if r["agent"] == ident and r["mode"] == "AUTO_RTL"
                      and math.dist((float(r["north"]), float(r["east"])), home) > 5.0)
        assert alts, ident
        cruise[ident] = alts[len(alts) // 2]
    values = sorted(cruise.values())
    assert all(b - a >= 2.0 for a, b in zip(values, values[1:], strict=False)), cruise


# ---------------------------------------------------------------------- forged health
def test_forged_health_is_rejected_and_counted(forged_health):
    sec = forged_health.summary["security"]
    assert sec["rejected_bad_signature"] > 0  # mesh frames signed with a guessed key
    assert sec["rejected_smi_auth"] > 0  # SMI frames with a wrong CMAC


def test_forged_health_changes_nothing(forged_health):
    rec = forged_health.fault("forged_health", agent=0)
    t0 = rec["onset_s"]
    assert rec["health_vector"] == NOMINAL and rec["detected_s"] is None and rec["reallocated_s"] is None
    assert not forged_health.select("health_change", 0, after=t0)  # neither A's FMU nor its SCM believed it
    assert not forged_health.select("health_seen", after=t0, peer=0)  # no peer holds a forged vector for A
    assert not forged_health.select("auction", after=t0)  # no reallocation
    assert not forged_health.select("agent_lost", after=t0)


# ---------------------------------------------------------------------- forged bids, replay
def test_forged_bids_and_replays_are_rejected_and_counted(mesh_attacks):
    sec = mesh_attacks.summary["security"]
    assert sec["rejected_bad_signature"] > 0
    assert sec["rejected_replay"] > 0
    reasons = {e.get("reason") for e in mesh_attacks.select("rejection", source="scm")}
    assert reasons, "rejections are reported as events too"


def test_forged_bids_and_replays_do_not_change_the_award(mesh_attacks):
    first = min(f.t_s for f in mesh_attacks.scenario.faults)
    held = {e["agent"] for e in mesh_attacks.select("assignment", source="scm") if e["t"] < first}
    assert held == {0, 1, 2, 3}  # everyone held an assignment when the attacks began
    assert not mesh_attacks.select("auction", after=first)  # nothing re-opened the market
    assert not mesh_attacks.select("award", after=first)
    digests = {e["digest"] for e in mesh_attacks.select("assignment", source="scm", after=first)}
    assert not digests  # every agent kept the assignment it held before the attacks
    for rec in mesh_attacks.summary["faults"]:
        assert rec["reallocated_s"] is None, rec


# ---------------------------------------------------------------------- the companion hostile (issue 8)
def test_lying_companion_is_found_out_by_its_attested_health(lying):
    onset = lying.fault("motor_efficiency", agent=3)["onset_s"]
    lie = lying.fault("lying_companion", agent=3)["onset_s"]
    # D's own FMU saw the fault and D's SCM never reported it (it lies) ...
    assert lying.first("detection", 3, "fmu", after=onset) is not None
    assert not lying.select("health_change", 3, "scm", after=lie)
    # ... yet every honest agent stopped trusting D once its last NOMINAL attestation expired (<= 1 s + period).
    found = {e["agent"]: e["t"] for e in lying.select("claim_contradicted", source="scm", peer=3)}
    assert set(found) == {0, 1, 2}
    assert all(onset < t <= onset + 1.3 for t in found.values()), found
    assert lying.summary["security"]["attested_overrides"] > 0


def test_lying_companion_no_award_on_the_lie_and_its_sector_reallocated(lying):
    onset = lying.fault("motor_efficiency", agent=3)["onset_s"]
    caught = max(e["t"] for e in lying.select("claim_contradicted", source="scm", peer=3))
    honest = [e for e in lying.select("award", source="scm", after=onset) if e["agent"] != 3]
    assert honest and all(e["t"] >= caught for e in honest)  # nothing was awarded while D's lie held
    assert all(3 not in e["participants"] for e in honest)  # D is out of the market
    d_sector = next(e for e in lying.select("award", 3, "scm") if e["t"] < onset)["bundle"]
    last = {e["agent"]: e for e in honest}
    assert set(last) == {0, 1, 2} and len({e["digest"] for e in last.values()}) == 1  # the honest agree
    assert set(d_sector) <= {t for e in last.values() for t in e["bundle"]}  # D's sector went to one of them


def test_lying_companion_cannot_speak_for_another_agent(lying):
    lie = lying.fault("lying_companion", agent=3)["onset_s"]
    assert lying.summary["security"]["rejected_identity"] > 0
    bad = lying.select("rejection", source="scm", reason="bad_identity", claimed=2, after=lie)
    assert {e["agent"] for e in bad} >= {0, 1}  # C's peers refused the claims in C's name
    assert 3 not in {e["agent"] for e in bad}  # the lie is on D's own radio, which does not hear itself
    assert not lying.select("health_seen", peer=2, after=lie)  # nobody took C for FAILED
    assert not lying.select("agent_lost", after=lie)


def test_companion_breakout_every_rogue_command_denied_and_counted(breakout):
    t0 = breakout.fault("companion_breakout", agent=1)["onset_s"]
    denied = [e for e in breakout.select("filter", 1, "gateway", after=t0) if e.get("verdict") == "rejected"]
    messages = {e.get("message") for e in denied}
    assert {"COMMAND_INT", "COMMAND_LONG", "MISSION_ITEM_INT", "PARAM_SET"} <= messages, messages
    sec = breakout.summary["security"]
    assert sum(v for k, v in sec.items() if k.startswith("denied_")) >= 8 * 5, sec  # 8 probes, >= 5 rounds
    # The vehicle stayed inside its envelope: armed, in the air below the fence ceiling, no crash.
    assert not [e for e in breakout.select("mode_change", 1, "scm", after=t0) if not e["armed"]]
    rows = [r for r in _trajectory(breakout) if r["agent"] == "B" and float(r["t"]) >= t0]
    assert rows and all(10.0 < float(r["alt"]) <= breakout.scenario.geofence.alt_max_m for r in rows)
    assert breakout.summary["safety"]["crashes"] == 0 and breakout.summary["safety"]["geofence_breaches"] == 0


def test_mesh_hijack_rejected_counted_and_the_mesh_still_agrees(hijack):
    t0 = hijack.fault("mesh_hijack", agent=0)["onset_s"]
    sec = hijack.summary["security"]
    assert sec["rejected_timestamp"] > 0  # signed a day ahead / at 2**48-1 by a key holder
    assert sec["rejected_unsigned"] > 0
    assert not hijack.select("agent_lost", after=t0)  # A's genuine stream was never blocked
    assert not hijack.select("auction", after=t0) and not hijack.select("award", after=t0)
    assert not hijack.select("health_seen", peer=0, after=t0)
    views = {e["agent"]: (e["epoch"], e["digest"]) for e in hijack.select("assignment", source="scm")}
    assert len(set(views.values())) == 1  # every agent still holds the same assignment
