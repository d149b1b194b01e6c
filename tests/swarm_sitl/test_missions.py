"""Scripted missions in lockstep (seeded): the swarm's search with 4 and 8 agents, losses, a lossy mesh, attacks.

Runs (lockstep_flights.FLIGHTS; the ConOps, agent-loss and mesh-attack runs are shared with
test_scenarios.py): nominal search with 4 and 8 agents to 100 % coverage; the paper's ConOps (motor fault
on D: D becomes a relay, the others take its sector); one agent lost; two agents lost at once, flown to the
end of the search; the ConOps under 10 % and 30 % mesh loss; forged bids and replayed frames.
After every run: no orphaned and no duplicated cell, and no two airborne agents closer than
MIN_SEPARATION_M (summary.json safety.min_separation_m, measured by the world on the ground truth).
"""

from __future__ import annotations

import pytest
from lockstep_flights import MIN_SEPARATION_M, Flight, flight_fixture, prefetch_fixture

from companion.mission import RELAY

pytestmark = pytest.mark.slow

MISSION_RUNS = ["nominal4", "nominal8", "conops", "agent_loss", "double_loss", "lossy10", "lossy30", "mesh_attacks"]
REALLOCATE_BUDGET_S = 0.500  # paper §V-D: agreement within 500 ms of the onset

_prefetch = prefetch_fixture()
nominal4 = flight_fixture("nominal4")
nominal8 = flight_fixture("nominal8")
conops = flight_fixture("conops")
agent_loss = flight_fixture("agent_loss")
double_loss = flight_fixture("double_loss")
lossy10 = flight_fixture("lossy10")
lossy30 = flight_fixture("lossy30")
mesh_attacks = flight_fixture("mesh_attacks")


@pytest.mark.parametrize("run", MISSION_RUNS)
def test_after_every_run_no_orphan_no_duplicate_and_separation_kept(run, request):
    f: Flight = request.getfixturevalue(run)
    s = f.summary
    assert s["tasks"]["orphaned"] == 0, s["tasks"]
    assert s["tasks"]["duplicated"] == 0, s["tasks"]
    assert s["safety"]["min_separation_m"] >= MIN_SEPARATION_M, s["safety"]
    assert s["safety"]["crashes"] == 0 and s["safety"]["geofence_breaches"] == 0
    # the events agree with the summary: no cell reported searched by two agents
    cells = [e["cell"] for e in f.select("cell_searched", source="scm")]
    assert len(cells) == len(set(cells)) == s["coverage"]["cells_searched"]


def _sector_of(f: Flight, agent: int) -> list[int]:
    """The search tasks the first clearing gave `agent`."""
    return [t for t in f.bundles(agent)[0] if f.mission.tasks[t].kind != RELAY]


def _owners_after(f: Flight, t0: float, agents: list[int]) -> dict[int, int]:
    """task -> agent in the first award each of `agents` got after t0 (the reallocation itself; later
    clearings drop sectors that are done)."""
    out: dict[int, int] = {}
    for a in agents:
        awards = f.bundles(a, after=t0)
        for t in awards[0] if awards else []:
            out[t] = a
    return out


# ---------------------------------------------------------------------- nominal search
@pytest.mark.parametrize("run,agents", [("nominal4", 4), ("nominal8", 8)])
def test_nominal_search_reaches_full_coverage(run, agents, request):
    f: Flight = request.getfixturevalue(run)
    s = f.summary
    assert s["agents"] == agents and s["faults"] == []
    cov = s["coverage"]
    assert cov["cells_total"] == f.mission.cells_total == 96
    assert cov["fraction"] == 1.0 and cov["cells_searched"] == cov["cells_total"]
    assert cov["complete_s"] is not None and cov["complete_s"] <= f.scenario.duration_s
    assert s["safety"]["spurious_enforcements"] == 0
    # the work was shared: every agent had its own sector and searched in it
    by = f.searched_by()
    assert {by[c] for c in by} == set(range(agents))
    sectors = [tuple(_sector_of(f, a)) for a in range(agents)]
    assert len(set(sectors)) == agents and all(sectors)


@pytest.mark.parametrize("run,agents", [("nominal4", 4), ("nominal8", 8)])
def test_nominal_search_every_agent_returns_when_the_search_is_done(run, agents, request):
    f: Flight = request.getfixturevalue(run)
    done = f.summary["coverage"]["complete_s"]
    assert done is not None
    for a in range(agents):
        ret = [e for e in f.select("fsm", a, "scm") if e["state"] == "RETURN"]
        assert ret and ret[0]["reason"] == "mission complete" and ret[0]["t"] >= done - 0.1, (a, ret)


# ---------------------------------------------------------------------- the paper's ConOps
def test_conops_d_becomes_a_relay_and_the_others_take_its_sector(conops):
    rec = conops.fault("motor_efficiency", agent=3)
    t0 = rec["onset_s"]
    d_sector = _sector_of(conops, 3)
    assert d_sector
    d_after = conops.bundles(3, after=t0)
    assert d_after and all(conops.mission.tasks[t].kind == RELAY for t in d_after[-1]) and d_after[-1]
    relay_award = [e for e in conops.select("fsm", 3, "scm", after=t0) if "relay award" in e["reason"]]
    assert relay_award and relay_award[0]["t"] - t0 <= REALLOCATE_BUDGET_S
    owners = _owners_after(conops, t0, [0, 1, 2])
    assert set(d_sector) <= set(owners), owners  # D's sector now belongs to A, B or C
    assert not conops.select("cell_searched", 3, after=t0 + 0.5)  # D searches no more
    assert rec["reallocated_s"] - t0 <= REALLOCATE_BUDGET_S


# ---------------------------------------------------------------------- agent loss
def test_agent_loss_removes_d_from_the_roster_and_reauctions_its_cells(agent_loss):
    rec = agent_loss.fault("agent_loss", agent=3)
    t0 = rec["onset_s"]
    for a in (0, 1, 2):
        lost = agent_loss.first("agent_lost", a, "scm", after=t0, peer=3)
        assert lost is not None, a
        auctions = agent_loss.select("award", a, "scm", after=lost["t"])
        assert auctions and 3 not in auctions[0]["participants"]
    owners = _owners_after(agent_loss, t0, [0, 1, 2])
    assert set(_sector_of(agent_loss, 3)) <= set(owners)
    assert rec["reallocated_s"] - rec["detected_s"] <= REALLOCATE_BUDGET_S
    # what D searched before it went silent stays searched
    d_cells = {c for c, a in agent_loss.searched_by().items() if a == 3}
    assert d_cells and agent_loss.summary["coverage"]["cells_searched"] >= len(d_cells)


def test_two_simultaneous_losses_the_survivors_take_over_the_lost_sectors(double_loss):
    s = double_loss.summary
    recs = {r["agent"]: r for r in s["faults"]}
    assert sorted(recs) == [1, 3]
    t0 = min(r["onset_s"] for r in recs.values())
    for r in recs.values():
        assert r["detected_s"] is not None and r["reallocated_s"] is not None, r
        assert r["reallocated_s"] - r["detected_s"] <= REALLOCATE_BUDGET_S, r
    lost = {(e["agent"], e["peer"]) for e in double_loss.select("agent_lost", source="scm", after=t0)}
    assert {(0, 1), (0, 3), (2, 1), (2, 3)} <= lost
    lost_sectors = _sector_of(double_loss, 1) + _sector_of(double_loss, 3)
    owners = _owners_after(double_loss, t0, [0, 2])
    assert set(lost_sectors) <= set(owners), owners
    # A and C go on to search inside both lost sectors; what B and D had searched is not searched again
    before = {c for c, a in double_loss.searched_by().items() if a in (1, 3)}
    later = double_loss.searched_by(after=t0 + 2.0)
    assert set(later.values()) <= {0, 2}
    for sector in lost_sectors:
        cells = set(double_loss.mission.tasks[sector].cells)
        assert cells & set(later), f"nobody searched in lost sector {sector}"
    assert before and not before & set(later)
    assert s["coverage"]["cells_searched"] == len(double_loss.searched_by())


# ---------------------------------------------------------------------- lossy mesh
@pytest.mark.parametrize("run,loss", [("lossy10", 0.10), ("lossy30", 0.30)])
def test_lossy_mesh_conops_still_agrees_on_the_reallocation(run, loss, request):
    f: Flight = request.getfixturevalue(run)
    assert f.scenario.mesh.loss == loss
    rec = f.fault("motor_efficiency", agent=3)
    assert rec["health_vector"] == ["NOMINAL", "DEGRADED", "NOMINAL"]
    assert rec["propagated_s"] is not None and rec["reallocated_s"] is not None, rec
    d_after = f.bundles(3, after=rec["onset_s"])
    assert d_after and d_after[-1] and all(f.mission.tasks[t].kind == RELAY for t in d_after[-1])
    assert set(_sector_of(f, 3)) <= set(_owners_after(f, rec["onset_s"], [0, 1, 2]))
    if loss <= 0.10:
        assert rec["reallocated_s"] - rec["onset_s"] <= REALLOCATE_BUDGET_S, rec


# ---------------------------------------------------------------------- forged and replayed bids
def test_forged_and_replayed_bids_are_rejected_and_change_no_award(mesh_attacks):
    sec = mesh_attacks.summary["security"]
    assert sec["rejected_bad_signature"] > 0 and sec["rejected_replay"] > 0
    first = min(f.t_s for f in mesh_attacks.scenario.faults)
    last_before = {}
    for e in mesh_attacks.select("assignment", source="scm"):
        if e["t"] < first:
            last_before[e["agent"]] = (e["epoch"], e["digest"])
    assert len(set(last_before.values())) == 1  # the swarm agreed before the attacks ...
    assert not mesh_attacks.select("assignment", source="scm", after=first)  # ... and nobody's changed since
    assert not mesh_attacks.select("award", after=first)  # B, in whose name bids were forged, kept its sector
