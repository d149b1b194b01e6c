"""companion.scm_health: the health vector and FMU supervision in, the mission FSM stepped."""

from __future__ import annotations

from typing import Any

from swarm_rig import Rig

from companion.fsm import State
from companion.health import Health, Sigma

DEG_NAV = Health(Sigma.DEGRADED, Sigma.NOMINAL, Sigma.NOMINAL)


class Sup:
    """What ScmPort.supervision carries: `mode.name` (swarm_proto.supervision.Supervision)."""

    def __init__(self, name: str) -> None:
        self.mode = type("Mode", (), {"name": name})()


def _auctions(r: Rig, agent: int) -> list[dict[str, Any]]:
    return [e for e in r.events if e["event"] == "auction" and e["agent"] == agent]


def test_a_health_change_is_said_once_reauctioned_and_sent_at_once() -> None:
    r = Rig(2, seed=11)
    r.run(15, until=lambda r: all(c.state == State.SEARCH for c in r.coords))
    c = r.coords[1]
    seq, sent, n_auctions = c.health_seq, c.mesh.counters.sent, len(_auctions(r, 1))
    r.health[1] = DEG_NAV
    c._read_health(r.clock.now)
    c._read_health(r.clock.now)  # the same vector again: nothing new
    assert c.health == DEG_NAV and c.health_seq == seq + 1
    assert [e["health"] for e in r.events if e["event"] == "health_change" and e["agent"] == 1] == [DEG_NAV.names()]
    assert c.mesh.counters.sent == sent + 1  # its state went out with the new vector, not at the next period
    r.run(0.5)
    assert len(_auctions(r, 1)) > n_auctions
    assert r.coords[0].peers[1].health == DEG_NAV  # the peer sees it


def test_fmu_supervision_is_followed_rtb_reauctions_hold_does_not() -> None:
    r = Rig(2, seed=12)
    r.run(15, until=lambda r: all(c.cleared_epoch > 0 for c in r.coords))
    c = r.coords[0]
    trig = c.market.epoch
    c._read_supervision(r.clock.now, Sup("HOLD"))
    assert c.imposed == "HOLD" and c._able()
    c._read_supervision(r.clock.now, Sup("RTB"))
    assert c.imposed == "RTB" and not c._able()
    c._read_supervision(r.clock.now, Sup("NONE"))
    assert c.imposed is None
    said = [(e["imposed"], e["previous"]) for e in r.events if e["event"] == "fmu_supervision"]
    assert said == [("HOLD", None), ("RTB", "HOLD"), (None, "RTB")]
    r.run(0.5)
    assert c.market.epoch > trig


def test_the_fsm_runs_from_idle_through_preflight_and_its_state_goes_out_on_change() -> None:
    r = Rig(1, seed=13)
    r.run(r.config.start_s + 5.0)
    fsm = [(e["previous"], e["state"]) for e in r.events if e["event"] == "fsm"]
    assert fsm and fsm[0][0] == "IDLE"
    assert all(b == c for (_, b), (c, _) in zip(fsm, fsm[1:], strict=False))  # one chain of transitions
    assert r.coords[0].state.name == fsm[-1][1]
