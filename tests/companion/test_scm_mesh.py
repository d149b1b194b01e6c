"""companion.scm_mesh: the roster from the mesh, frames that contradict their sender, and what goes out."""

from __future__ import annotations

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from swarm_rig import Rig

from companion import wire
from companion.config import SwarmConfig
from companion.scm import SwarmCoordinator
from sitl_core.mav import MavEndpoint


def _names(r: Rig, agent: int) -> list[str]:
    return [e["event"] for e in r.events if e["agent"] == agent]


def test_peers_are_heard_then_lost_after_the_timeout() -> None:
    r = Rig(3, seed=4)
    r.run(3)
    c = r.coords[0]
    assert c.alive() == {0, 1, 2}
    assert _names(r, 0).count("agent_heard") == 2
    r.silence(2)
    r.run(r.config.agent_timeout_s + 0.5)
    assert c.alive() == {0, 1} and c.peers[2].lost
    lost = [e for e in r.events if e["event"] == "agent_lost" and e["agent"] == 0]
    assert [e["peer"] for e in lost] == [2]
    age = c._mesh_hb_age(r.clock.now)
    assert age is not None and age < r.config.agent_timeout_s


def test_a_state_in_another_agents_name_is_refused_as_inconsistent() -> None:
    r = Rig(2, seed=5)
    r.run(1)
    c = r.coords[0]
    # A member of the swarm (it has the swarm key) on agent 1's sysid claims to be agent 0's peer 7.
    rogue = MavEndpoint(r.mesh.attach(9), SwarmConfig.mesh_sysid(1), 191, dialect=r.dialect, key=r.key,
                        clock=r.clock.unix)
    before = c.stats.inconsistent
    rogue.send(rogue.mav.swarm_agent_state_encode(0, 0, 0, 0, 0, 0, 0.0, 0.0, -20.0, 0.0, 0.0, 0.0, wire.NO_TASK,
                                                  0, 0, 7, 0, 0, 0, 0, 0, -1))
    r.run(0.2)
    assert c.stats.inconsistent == before + 1
    assert 7 not in c.peers
    assert any(e["event"] == "rejection" and e.get("reason") == "inconsistent" for e in r.events if e["agent"] == 0)
    assert c.security()["rejected_inconsistent"] == c.stats.inconsistent


def test_state_and_coverage_go_out_on_the_mesh() -> None:
    r = Rig(2, seed=6)
    r.run(2)
    a, b = r.coords
    sent = a.mesh.counters.sent
    a._send_state(r.clock.now)
    a.coverage.mark(0)
    a._send_coverage_chunk(0)
    assert a.mesh.counters.sent == sent + 2 and a.stats.coverage_frames >= 1
    r.run(0.2)
    assert b.coverage.bits[0]  # the peer merged the chunk
    assert b.peers[0].last_heard >= r.clock.now - 0.3


def _judge(seed: int) -> tuple[Rig, Ed25519PrivateKey, float, SwarmCoordinator]:
    """A two-agent rig, agent 1's FMU key, the epoch and agent 0's coordinator, which judges agent 1's bids
    on attestations signed with that key."""
    r = Rig(2, seed=seed)
    fmu = Ed25519PrivateKey.from_private_bytes(bytes([9]) * 32)
    t0 = 1.8e9
    c = SwarmCoordinator(0, r.config, r.coords[0].mesh, fmu_keys={1: fmu.public_key()}, epoch_unix=t0,
                         on_event=r.events.append)
    return r, fmu, t0, c


def test_a_peers_bid_is_used_only_as_far_as_its_fmu_attested_charge() -> None:
    """ScmMesh._charge_checked on chunks as decoded: refused over an attested charge (out for good), only held
    tasks without one, a charge not heard yet waited for at most the book's max age; each chunk judged once."""
    import math

    from companion.auction import SOC_NONE, Assignment, BidChunk
    from companion.health import Health
    from swarm_proto import attestation

    r, fmu, t0, c = _judge(7)
    tasks = sorted(c.mission.tasks)
    far = max(tasks, key=lambda t: math.dist((0.0, 0.0), c.mission.tasks[t].entry))

    def chunk(epoch: int, seq: int, soc: int, ids: list[int]) -> BidChunk:
        return BidChunk(epoch, 1, 0, 1, tuple((t, 10.0) for t in ids), (0.0, 0.0), Health(), 0, seq, soc)

    home = r.config.homes[1]
    at = (-home[0], -home[1])  # the FMU's NAV (m of its home) where the chunks say it is: the mission's (0, 0)
    c.charges.offer(attestation.make(fmu, 1, (0, 0, 0), 0, 0, 90.0, 3, t0, at))  # type: ignore[union-attr]
    ok = chunk(1, 3, 90, tasks)
    assert c._charge_checked(0.1, ok) is ok and c.stats.rejected_charge == 0
    # a charge not heard yet: waited for (None), then without it only what the bidder held is used
    c.market.assignment = Assignment(1, {1: (tasks[0],)}, frozenset({0, 1}), 1)
    early = chunk(2, 4, 90, tasks)
    assert c._charge_checked(0.2, early) is None and c._charge_checked(1.1, early) is None
    used = c._charge_checked(1.3, early)
    assert used is not None and [t for t, _ in used.costs] == [tasks[0]] and c.stats.rejected_charge == 1
    assert c._charge_checked(1.4, early) is used and c.stats.rejected_charge == 1  # judged once
    none = chunk(3, 0, SOC_NONE, tasks)
    assert [t for t, _ in c._charge_checked(1.5, none).costs] == [tasks[0]]  # type: ignore[union-attr]
    assert c.overbid == set()
    # over its attested charge: out of the market for good
    c.charges.offer(attestation.make(fmu, 1, (0, 0, 0), 0, 0, 27.0, 5, t0 + 1.5, at))  # type: ignore[union-attr]
    assert c._charge_checked(1.6, chunk(4, 5, 27, [far])) is None
    assert c.overbid == {1} and c.out_of_market(1) and c.stats.rejected_charge == 3
    refused = [e for e in r.events if e["event"] == "bid_refused" and e["agent"] == 0]
    assert [e["reason"] for e in refused] == ["unattested", "none", "over_charge"]
    assert refused[-1]["out_of_market"] and refused[-1]["tasks"] == [far] and refused[-1]["soc"] == 27
    assert c.security()["rejected_charge"] == 3


def test_a_peers_bid_is_used_only_from_where_its_fmu_attested_it_was() -> None:
    """ScmMesh._charge_checked on the position: an attestation without one counts as no attested charge (only
    the held tasks, not out of the market); a bid within position_tolerance_m of the attested position (the
    FMU's NAV from the agent's home) is used; one farther is refused and puts the bidder out for good
    (`rejected_position`, not `rejected_charge`), and the event says how far off it was."""
    from companion.auction import POS_NAV_ERR_M, POS_SPEED_MS, Assignment, BidChunk
    from companion.health import Health
    from swarm_proto import attestation

    r, fmu, t0, c = _judge(8)
    tasks = sorted(c.mission.tasks)
    home = r.config.homes[1]
    c.market.assignment = Assignment(1, {1: (tasks[0],)}, frozenset({0, 1}), 1)

    def chunk(epoch: int, seq: int, pos: tuple[float, float]) -> BidChunk:
        return BidChunk(epoch, 1, 0, 1, tuple((t, 10.0) for t in tasks), pos, Health(), 0, seq, 90)

    c.charges.offer(attestation.make(fmu, 1, (0, 0, 0), 0, 0, 90.0, 3, t0))  # type: ignore[union-attr]
    used = c._charge_checked(0.1, chunk(2, 3, home))  # no position attested: only what it held
    assert used is not None and [t for t, _ in used.costs] == [tasks[0]] and c.overbid == set()
    c.charges.offer(attestation.make(fmu, 1, (0, 0, 0), 0, 0, 90.0, 4, t0 + 0.5, (2.0, 0.0)))  # type: ignore[union-attr]
    # 0.5 s after the attestation: within 15 m/s x 0.5 s + 3 m of it
    near = chunk(3, 4, (home[0] + 2.0 + 0.9 * (POS_SPEED_MS * 0.5 + POS_NAV_ERR_M), home[1]))
    assert c._charge_checked(1.0, near) is near and c.stats.rejected_position == 0
    off = chunk(4, 4, (home[0] + 2.0 + 1.1 * (POS_SPEED_MS * 0.5 + POS_NAV_ERR_M), home[1]))
    assert c._charge_checked(1.0, off) is None
    assert c.overbid == {1} and c.out_of_market(1) and c.stats.rejected_position == 1
    assert c.stats.rejected_charge == 1 and c.security()["rejected_position"] == 1  # the first, held-only one
    refused = [e for e in r.events if e["event"] == "bid_refused" and e["agent"] == 0]
    assert [e["reason"] for e in refused] == ["no_position", "position_off"]
    assert refused[-1]["out_of_market"] and refused[-1]["tol_m"] == POS_SPEED_MS * 0.5 + POS_NAV_ERR_M
    assert refused[-1]["off_m"] > refused[-1]["tol_m"] and refused[-1]["tasks"] == tasks
