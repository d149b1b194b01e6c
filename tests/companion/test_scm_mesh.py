"""companion.scm_mesh: the roster from the mesh, frames that contradict their sender, and what goes out."""

from __future__ import annotations

from swarm_rig import Rig

from companion import wire
from companion.config import SwarmConfig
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
