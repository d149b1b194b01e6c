"""A hostile companion bids over its FMU-attested charge (FHA F5, trust boundaries): a lockstep run.

The real lockstep world (JSBSim vehicles, FMUs on the SMI, the signed mesh; one process) flies the
battery-sag area with four agents and no fault; agent D's pack is at 30 % when its FMU first hears the
gauge, so its attestation says 30 % and the charge rule (BAT_CRIT_THR 25 % kept) lets it bid on no sector
(each takes 8-11 % of the pack). D's companion is hostile from the start: it bids on every task anyway
(`soc_required` off: its own market skips the rule), with its own swarm and identity keys, naming the
attestation it holds (naming another charge is refused as not attested: tests/companion/test_claims.py).
Its own clearing, which uses its bid, gives it a sector: what every agent would have done before. A, B
and C refuse its bids on the charge alone, put D out of the market and share the sectors among
themselves; counted in summary.json (`rejected_charge`). This is a test's hostile companion, not a
scenario's lie (no fault kind for it yet).
"""

from __future__ import annotations

from dataclasses import replace

import pytest

from swarm_sitl.runfolder import RunFolder, read_events
from swarm_sitl.runner import build_summary, close_world, key_loader
from swarm_sitl.scenario import load_scenario, with_overrides

pytestmark = pytest.mark.slow

D = 3
SOC_D = 0.30


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    from swarm_sitl.world import World

    base = tmp_path_factory.mktemp("charge_lie")
    sc = with_overrides(replace(load_scenario("battery-sag"), name="charge-lie", faults=()), duration_s=10.0)
    world = World(sc, RunFolder.create(base / "run", sc.name), key_loader(base / "keys", 4), capture=False)
    liar = world.agents[D]
    liar.vehicle.battery.soc = SOC_D  # before the first tick: the FMU's estimate starts from this gauge
    liar.vehicle.battery.set_cells_lost(0)  # the pack's voltage at that charge
    liar.vehicle._battery_state = None  # the state World's set-up read (at 100 %) is not what the SMI reports
    liar.scm.soc_required = False  # hostile: bids on every task whatever its charge
    try:
        world.run()
        summary = build_summary(world, 0.0)
        scms = [a.scm for a in world.agents]
        out = {"summary": summary, "scms": scms, "mission": world.mission}
    finally:
        close_world(world)
    out["events"] = read_events(world.folder.events)
    return out


def test_the_liars_bids_are_refused_on_its_attested_charge_and_it_leaves_the_market(run):
    ev, scms = run["events"], run["scms"]
    refused = [e for e in ev if e["event"] == "bid_refused" and e["peer"] == D]
    assert {e["agent"] for e in refused} == {0, 1, 2}  # every honest receiver, the same verdict
    assert all(e["reason"] == "over_charge" and e["out_of_market"] for e in refused)
    assert all(abs(e["soc"] - 100 * SOC_D) <= 1 for e in refused)  # judged on the charge D's FMU attested
    mission = run["mission"]
    search = set(mission.search_task_ids())
    assert all(search <= set(e["tasks"]) for e in refused)  # every sector it bid on, at every receiver alike
    assert len({(e["epoch"], e["chunk"], tuple(e["tasks"])) for e in refused}) == len(refused) // 3
    first = min(e["t"] for e in refused)
    assert first < 0.1  # its first bids, before the first clearing (simulated time)
    for c in scms[:D]:
        assert c.overbid == {D} and c.stats.rejected_charge >= 1 and c.distrusted == set()
        assert D not in c.market.assignment.participants
    assert scms[D].stats.rejected_charge == 0  # nobody else was refused
    assert run["summary"]["security"]["rejected_charge"] == sum(c.stats.rejected_charge for c in scms) >= 3


def test_the_honest_agents_agree_and_hold_every_sector_the_liar_bid_on(run):
    ev, scms, mission = run["events"], run["scms"], run["mission"]
    honest = scms[:D]
    assert len({(c.cleared_epoch, c.digest) for c in honest}) == 1  # one assignment among A, B and C
    winners = honest[0].market.assignment.winners()
    search = set(mission.search_task_ids())
    assert search <= set(winners) and {winners[t] for t in search} <= {0, 1, 2}
    # no award among the honest ever gave D a task: its bids were refused before any clearing used them
    awards = [e for e in ev if e["event"] == "award" and e["agent"] != D]
    assert awards and all(D not in e["participants"] for e in awards)
    caught = min(e["t"] for e in ev if e["event"] == "bid_refused")
    assert all(e["t"] >= caught for e in awards)
    # what the rule took from it: its own clearing, on its own bid, gives it a sector
    own = [e for e in ev if e["event"] == "award" and e["agent"] == D]
    assert own and set(own[0]["bundle"]) & search and D in own[0]["participants"]
