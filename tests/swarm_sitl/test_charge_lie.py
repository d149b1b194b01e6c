"""A hostile companion bids over its FMU-attested charge, or from where it is not (FHA F5, trust boundaries):
lockstep runs, the lies told by the scenario (fault kinds lying_charge, lying_bid_position).

The real lockstep world (JSBSim vehicles, FMUs on the SMI, the signed mesh; one process) flies the
battery-sag area with four agents and no vehicle fault; agent D's companion lies from the start, with its own
swarm and identity keys, naming the attestation its FMU signed (naming another charge is refused as not
attested: tests/companion/test_claims.py):

- lying_charge: D's pack is at 30 % when its FMU first hears the gauge, so its attestation says 30 % and the
  charge rule (BAT_CRIT_THR 25 % kept) lets it bid on no sector (each takes 8-11 % of the pack); it bids as
  though its FMU attested 100 %. (The pack's charge is the world's state, set on the vehicle before the first
  tick: no scenario fault makes a pack low without the FMU flagging it.)
- lying_bid_position: D (home 9 m east of the line's centre, nearest sector 3) bids from the entry of sector
  0, about 50 m west of where it is, where it would be the cheapest bidder by far.

In both its own clearing, which uses its bid, gives it a sector it may not have (the far one): what every
agent did before the receivers judged bids on the attestation. A, B and C refuse its bids on the charge
(`rejected_charge`) or on the position its FMU attested (`rejected_position`), put D out of the market and
share the sectors among themselves; counted in summary.json.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from companion.auction import POS_TOL_MAX_M
from companion.config import SwarmConfig
from companion.mission import build_mission
from swarm_sitl.runfolder import RunFolder, read_events
from swarm_sitl.runner import build_summary, close_world, key_loader
from swarm_sitl.scenario import Scenario, load_scenario, parse_scenario, scenarios_dir, with_overrides

pytestmark = pytest.mark.slow

D = 3
SOC_D = 0.30


def _scenario(name: str, fault: str) -> Scenario:
    """battery-sag's area and swarm, its vehicle fault replaced by `fault` (a [[faults]] table), from TOML."""
    text = (scenarios_dir() / "battery-sag.toml").read_text(encoding="utf-8").split("[[faults]]")[0]
    text = text.replace('name = "battery-sag"', f'name = "{name}"')
    return with_overrides(parse_scenario(text + fault, f"{name}.toml"), duration_s=10.0)


def _far_sector_lie() -> tuple[str, int, tuple[float, float]]:
    """The lying_bid_position table that puts D's bids at the entry of the sector farthest from its home."""
    cfg = SwarmConfig.from_scenario(load_scenario("battery-sag"))
    mission = build_mission(cfg.mission)
    home = cfg.homes[D]
    far = max(mission.search_task_ids(), key=lambda t: math.dist(home, mission.tasks[t].entry))
    dn, de = (mission.tasks[far].entry[0] - home[0], mission.tasks[far].entry[1] - home[1])
    inst = round(math.degrees(math.atan2(de, dn)) / 10.0) % 36
    table = (f'[[faults]]\nt_s = 0.0\nagent = "D"\nkind = "lying_bid_position"\ninstance = {inst}\n'
             f'magnitude = {math.hypot(dn, de):.1f}\nduration_s = 10.0\n')
    return table, far, mission.tasks[far].entry


def _fly(base: Path, sc: Scenario, low_pack: bool) -> dict:
    from swarm_sitl.world import World

    world = World(sc, RunFolder.create(base / "run", sc.name), key_loader(base / "keys", 4), capture=False)
    if low_pack:
        liar = world.agents[D]
        liar.vehicle.battery.soc = SOC_D  # before the first tick: the FMU's estimate starts from this gauge
        liar.vehicle.battery.set_cells_lost(0)  # the pack's voltage at that charge
        liar.vehicle._battery_state = None  # the state World's set-up read (at 100 %) is not what the SMI reports
    try:
        world.run()
        out = {"summary": build_summary(world, 0.0), "scms": [a.scm for a in world.agents], "mission": world.mission}
    finally:
        close_world(world)
    out["events"] = read_events(world.folder.events)
    return out


@pytest.fixture(scope="module")
def charge_run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    fault = '[[faults]]\nt_s = 0.0\nagent = "D"\nkind = "lying_charge"\nmagnitude = 1.0\nduration_s = 10.0\n'
    return _fly(tmp_path_factory.mktemp("charge_lie"), _scenario("charge-lie", fault), low_pack=True)


@pytest.fixture(scope="module")
def position_run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    table, far, entry = _far_sector_lie()
    out = _fly(tmp_path_factory.mktemp("position_lie"), _scenario("position-lie", table), low_pack=False)
    out["far"], out["entry"] = far, entry
    return out


def _honest_agree_without_the_liar(run: dict) -> None:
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


def test_the_charge_liars_bids_are_refused_on_its_attested_charge_and_it_leaves_the_market(charge_run):
    ev, scms = charge_run["events"], charge_run["scms"]
    assert [(e["kind"], e["agent"]) for e in ev if e["event"] == "fault_onset"] == [("lying_charge", D)]
    refused = [e for e in ev if e["event"] == "bid_refused" and e["peer"] == D]
    assert {e["agent"] for e in refused} == {0, 1, 2}  # every honest receiver, the same verdict
    assert all(e["reason"] == "over_charge" and e["out_of_market"] for e in refused)
    assert all(abs(e["soc"] - 100 * SOC_D) <= 1 for e in refused)  # judged on the charge D's FMU attested
    search = set(charge_run["mission"].search_task_ids())
    assert all(search <= set(e["tasks"]) for e in refused)  # every sector it bid on, at every receiver alike
    assert len({(e["epoch"], e["chunk"], tuple(e["tasks"])) for e in refused}) == len(refused) // 3
    assert min(e["t"] for e in refused) < 0.1  # its first bids, before the first clearing (simulated time)
    for c in scms[:D]:
        assert c.overbid == {D} and c.stats.rejected_charge >= 1 and c.distrusted == set()
        assert c.stats.rejected_position == 0  # its position was where its FMU said
        assert D not in c.market.assignment.participants
    assert scms[D].stats.rejected_charge == 0  # nobody else was refused
    sec = charge_run["summary"]["security"]
    assert sec["rejected_charge"] == sum(c.stats.rejected_charge for c in scms) >= 3 and sec["rejected_position"] == 0


def test_the_honest_agents_agree_and_hold_every_sector_the_charge_liar_bid_on(charge_run):
    _honest_agree_without_the_liar(charge_run)
    ev, search = charge_run["events"], set(charge_run["mission"].search_task_ids())
    # what the rule took from it: its own clearing, on its own bid, gives it a sector
    own = [e for e in ev if e["event"] == "award" and e["agent"] == D]
    assert own and set(own[0]["bundle"]) & search and D in own[0]["participants"]


def test_the_position_liars_bids_are_refused_on_its_attested_position_and_it_leaves_the_market(position_run):
    ev, scms, entry = position_run["events"], position_run["scms"], position_run["entry"]
    assert [(e["kind"], e["agent"]) for e in ev if e["event"] == "fault_onset"] == [("lying_bid_position", D)]
    refused = [e for e in ev if e["event"] == "bid_refused" and e["peer"] == D]
    assert {e["agent"] for e in refused} == {0, 1, 2}  # every honest receiver, the same verdict
    assert all(e["reason"] == "position_off" and e["out_of_market"] for e in refused)
    # it bid from the far sector's entry; its FMU put it ~50 m away, far past any tolerance
    assert all(math.dist(e["pos"], entry) < 2.0 and e["off_m"] > 45.0 > POS_TOL_MAX_M >= e["tol_m"] for e in refused)
    assert min(e["t"] for e in refused) < 0.1  # its first bids, before the first clearing (simulated time)
    for c in scms[:D]:
        assert c.overbid == {D} and c.stats.rejected_position >= 1 and c.stats.rejected_charge == 0
        assert D not in c.market.assignment.participants
    assert scms[D].stats.rejected_position == 0  # the honest bids were where their FMUs said
    sec = position_run["summary"]["security"]
    assert sec["rejected_position"] == sum(c.stats.rejected_position for c in scms) >= 3 and sec["rejected_charge"] == 0


def test_the_honest_agents_agree_on_every_sector_and_the_liar_wins_none_of_them(position_run):
    _honest_agree_without_the_liar(position_run)
    ev, far = position_run["events"], position_run["far"]
    # what the check took from it: its own clearing, on its own lying bid, gives it the far sector
    own = [e for e in ev if e["event"] == "award" and e["agent"] == D]
    assert own and far in own[0]["bundle"] and D in own[0]["participants"]
    winners = position_run["scms"][0].market.assignment.winners()
    assert winners[far] != D
