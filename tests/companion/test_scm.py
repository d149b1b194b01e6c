"""Coordination layer, LOGIC TESTS: SwarmCoordinators over a LockstepMesh with real signed MAVLink on
every link; each flies a test-only kinematic point (swarm_kinematic.py), not a vehicle model. The lead's
world tests fly the same coordinators on JSBSim vehicles through the real FMU gateway."""

import os
from collections import Counter

import pytest
from swarm_rig import Rig

from companion.fsm import Role, State
from companion.health import Health, Sigma
from companion.scm import swarm_agreed

DEG_PROP = Health(Sigma.NOMINAL, Sigma.DEGRADED, Sigma.NOMINAL)
MIN_SEP_M = 5.0


def all_landed(r: Rig) -> bool:
    return all(c.state == State.LANDED for c in r.live())


def check_mission_done(r: Rig) -> None:
    audit = r.audit()
    assert audit["cells_searched"] == audit["cells_total"], audit
    assert audit["duplicated"] == 0 and audit["orphaned"] == 0, audit
    assert r.min_sep >= MIN_SEP_M
    assert all(c.coverage.complete() for c in r.live())


def test_nominal_search_reaches_full_coverage_and_lands() -> None:
    r = Rig(4, seed=1)
    end = r.run(150, until=all_landed)
    assert end < 150, Counter(c.state.name for c in r.coords)
    check_mission_done(r)
    assert swarm_agreed(r.coords)
    assert all(c.security()["rejected_bad_signature"] == 0 for c in r.coords)
    # setpoints went to the autopilot through the FMU link, offboard after streaming (never refused)
    assert all(c.stats.setpoints_sent > 100 for c in r.coords)
    assert sum(ap.offboard_refused for ap in r.aps) == 0


def test_conops_degraded_agent_becomes_relay_others_take_its_sector() -> None:
    r = Rig(4, seed=2)
    r.run(15)
    assert all(c.state == State.SEARCH for c in r.coords)
    d_sector = r.coords[3].bundle
    r.health[3] = DEG_PROP
    onset = r.clock.now
    t_agree = r.run(5, until=lambda r: swarm_agreed(r.coords) and r.coords[0].epoch > 1 and
                    r.coords[3].role == Role.RELAY)
    assert t_agree - onset < 0.5  # ConOps reallocation budget, at 20 Hz steps and no loss
    d = r.coords[3]
    assert d.role == Role.RELAY and d.bundle == (1000,)
    healthy = [t for c in r.coords[:3] for t in c.bundle]
    assert set(d_sector) <= set(healthy)  # D's sector went to healthy neighbours
    r.run(8)
    assert d.state in (State.TRANSIT, State.RELAY)
    r.run(120, until=lambda r: all(c.coverage.complete() for c in r.coords))
    assert max((t for t in d.searched_by_me.values()), default=0) <= onset + 0.1  # D searched nothing after
    check_mission_done(r)


def test_agent_loss_reauctions_its_cells_nothing_lost_or_twice() -> None:
    r = Rig(4, seed=3)
    r.run(20)
    lost = 1
    before = set(r.coords[lost].searched_by_me)
    assert before  # it had searched part of its sector
    r.silence(lost)
    onset = r.clock.now
    r.run(3)
    lost_events = [e for e in r.events if e["event"] == "agent_lost" and e["peer"] == lost]
    assert {e["agent"] for e in lost_events} == {0, 2, 3}
    assert all(e["t"] - onset <= r.config.agent_timeout_s + 0.2 for e in lost_events)
    assert swarm_agreed(r.live()) and all(lost not in c.market.assignment.participants for c in r.live())
    r.run(150, until=lambda r: all(c.coverage.complete() for c in r.live()))
    check_mission_done(r)
    for c in r.live():
        assert not (set(c.searched_by_me) & before)  # its searched cells stayed searched


def test_two_simultaneous_losses_eight_agents() -> None:
    r = Rig(8, seed=4, polygon=((20.0, -60.0), (20.0, 60.0), (100.0, 60.0), (100.0, -60.0)))
    r.run(18)
    r.silence(2)
    r.silence(5)
    r.run(200, until=lambda r: all(c.coverage.complete() for c in r.live()))
    check_mission_done(r)
    assert swarm_agreed(r.live())


@pytest.mark.parametrize("loss", [0.1, 0.3])
def test_lossy_mesh_still_completes_without_duplicates(loss: float) -> None:
    r = Rig(4, seed=5, loss=loss)
    r.run(150, until=lambda r: all(c.coverage.complete() for c in r.coords))
    check_mission_done(r)
    assert r.mesh.stats.dropped > 0


def _attack_run(attack: bool) -> tuple[list, Rig]:
    key = bytes(range(32))
    r = Rig(4, seed=6, swarm_key=key)
    captured: list[bytes] = []
    r.mesh.tap(lambda src, data: captured.append(data) if src == 0 and len(captured) < 400 else None)
    r.run(12)
    if attack:
        from companion.dialect import load_dialect
        from sitl_core.links import memory_pair
        from sitl_core.mav import MavEndpoint

        d = load_dialect()
        a, _ = memory_pair()
        forger = MavEndpoint(a, 2, 191, dialect=d, key=os.urandom(32), clock=r.clock.unix)  # wrong key, agent 1's id
        unsigned = MavEndpoint(a, 2, 191, dialect=d)
        # A bid for a far-future epoch claiming every task at cost 0: would hijack the market if accepted.
        bid = d.MAVLink_swarm_bid_message(0, 999, 0.0, 0.0, [0.0] * 16, list(range(16)), 1, 0, 0, 0, 0, 1, 4)
        for ep in (forger, unsigned):
            r.mesh.inject(bid.pack(ep.mav, force_mavlink1=False))
            ep.mav.seq += 1
        for frame in captured[:50]:  # replays of agent 0's genuine, older frames
            r.mesh.inject(frame)
    r.run(40)
    awards = [(e["t"], e["agent"], e["epoch"], e["digest"]) for e in r.events if e["event"] == "award"]
    return awards, r


def test_forged_and_replayed_bids_rejected_and_change_no_award() -> None:
    clean, _ = _attack_run(False)
    attacked, r = _attack_run(True)
    assert attacked == clean  # bit-for-bit the same market history
    sec = Counter()
    for c in r.coords:
        sec.update(c.security())
    assert sec["rejected_bad_signature"] == 4  # the forged bid, at each of the 4 agents
    assert sec["rejected_unsigned"] == 4
    assert sec["rejected_replay"] >= 3 * 50  # agent 0 has no stream of its own to compare
    assert all(c.epoch < 999 for c in r.coords)
    rejections = [e for e in r.events if e["event"] == "rejection"]
    assert {e["reason"] for e in rejections} >= {"bad_signature", "unsigned", "replay"}


def test_comm_failed_agent_returns_and_its_sector_is_reassigned() -> None:
    r = Rig(4, seed=7)
    r.run(15)
    sector = r.coords[2].bundle
    r.health[2] = Health(Sigma.NOMINAL, Sigma.NOMINAL, Sigma.FAILED)
    r.run(3)
    c = r.coords[2]
    assert c.state == State.RETURN and c.bundle == ()  # abstained in the re-auction
    others = {t for o in r.coords if o.agent_id != 2 for t in o.bundle}
    assert set(sector) <= others
    r.run(150, until=lambda r: all(x.coverage.complete() for x in r.coords) and c.state == State.LANDED)
    assert c.state == State.LANDED
    check_mission_done(r)


def test_fmu_imposed_rtb_is_followed_and_not_fought() -> None:
    r = Rig(4, seed=8)
    r.run(15)
    c = r.coords[1]
    ap = r.aps[1]

    class Sup:  # what ScmPort.supervision carries (swarm_proto.supervision.Supervision has mode.name)
        class mode:  # noqa: N801
            name = "RTB"

    c._read_supervision(r.clock.now, Sup())
    ap.mode = ap.mode.AUTO_RTL  # the FMU switched the autopilot to RTL
    ap.target = (ap.home[0], ap.home[1], ap.alt)
    sent = c.stats.setpoints_sent
    r.run(2)
    assert c.state == State.RETURN and c.bundle == ()
    assert c.stats.setpoints_sent == sent  # no setpoint stream against the FMU's mode lock
