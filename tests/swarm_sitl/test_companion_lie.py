"""swarm_sitl.companion_lie's pure parts: the control file's lie read back exactly, refused (fail closed) for
anything else, one file per lie in the order written; the offset and the victim as lockstep had them. The
lie told by a real companion process: tests/companion/test_main.py; in a real run: test_realtime.py and
test_parity.py (slow)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from companion.auction import Snapshot
from companion.health import Health
from sitl_core.links import memory_pair
from swarm_sitl.companion_lie import (
    LieAir,
    bid_lie,
    lie_offset,
    lie_victim,
    pending_lies,
    read_lie,
    write_lie,
)
from swarm_sitl.scenario import FaultSpec


def test_a_written_lie_reads_back_the_same_and_two_of_one_pass_both_arrive_in_order(tmp_path: Path) -> None:
    path = tmp_path / "control" / "B.companion.lie"
    a, b = FaultSpec(5.0, 1, "lying_position", 9, 20.0, 10.0), FaultSpec(5.0, 1, "lying_companion", 1, 1.0, None)
    c, d = FaultSpec(0.0, 1, "lying_charge", 0, 1.0, 5.0), FaultSpec(0.0, 1, "lying_bid_position", 27, 50.0, 5.0)
    for f in (a, b, c, d):
        write_lie(path, f)
    files = pending_lies(path)
    assert [read_lie(p.read_text(), 1) for p in files] == [a, b, c, d]
    assert not list(path.parent.glob(".*"))  # no temporary file left


@pytest.mark.parametrize("body", [
    "not json", "[1]", {"kind": "motor_off", "agent": 1}, {"kind": "lying_position", "agent": 0},
    {"kind": "lying_position", "agent": 1, "magnitude": math.nan}, {"kind": "lying_position", "agent": 1, "magnitude": -1},
    {"kind": "lying_position", "agent": 1, "instance": 36}, {"kind": "lying_position", "agent": 1, "instance": True},
    {"kind": "lying_companion", "agent": 1, "duration_s": "5"}, {"kind": "lying_companion", "agent": 1, "t_s": 1e400},
    {"kind": "lying_charge", "agent": 1, "magnitude": math.inf}, {"kind": "lying_bid_position", "agent": 1, "instance": 36},
])  # fmt: skip
def test_anything_but_a_lie_for_this_agent_is_refused(body: object) -> None:
    text = body if isinstance(body, str) else json.dumps(body)
    with pytest.raises(ValueError):
        read_lie(text, 1)


def test_offset_and_victim_as_the_scenario_format_says() -> None:
    n, e = lie_offset(FaultSpec(0.0, 0, "lying_position", 9, 20.0))
    assert n == pytest.approx(0.0, abs=1e-9) and e == pytest.approx(20.0)  # 9 x 10 deg: east
    assert lie_offset(FaultSpec(0.0, 0, "lying_position", 0, 20.0)) == (20.0, 0.0)  # north
    assert lie_victim(FaultSpec(0.0, 3, "lying_companion", 3), 4) == 2  # instance: A = 1
    assert lie_victim(FaultSpec(0.0, 3, "lying_companion", 0), 4) == 0  # 0: the next agent, around


def test_the_bid_lies_change_only_the_charge_or_the_position_the_scm_bids_from() -> None:
    """lying_charge raises the Snapshot's charge to magnitude x 100 % (clamped to 0..1; not for a bidder without an
    FMU, which bids on no charge), naming the attestation it had (charge_ref kept); lying_bid_position moves its
    position by lie_offset. Nothing else of what it bids on changes."""
    snap = Snapshot((10.0, -5.0), Health(), 3, soc_pct=30.0, soc_required=True, soc_reserve_pct=25.0, charge_ref=(7, 30))
    full = bid_lie(FaultSpec(0.0, 0, "lying_charge", 0, 1.0))(snap)
    assert full.soc_pct == 100.0 and full.charge_ref == (7, 30) and full.pos == snap.pos
    assert bid_lie(FaultSpec(0.0, 0, "lying_charge", 0, 7.0))(snap).soc_pct == 100.0
    rig = Snapshot((10.0, -5.0), Health(), 3)  # no FMU: no charge to lie about
    assert bid_lie(FaultSpec(0.0, 0, "lying_charge", 0, 1.0))(rig) == rig
    moved = bid_lie(FaultSpec(0.0, 0, "lying_bid_position", 9, 20.0))(snap)
    assert moved.pos == pytest.approx((10.0, 15.0)) and moved.soc_pct == 30.0 and moved.charge_ref == (7, 30)


def test_the_lie_in_anothers_name_goes_out_on_the_liars_own_link_and_its_own_scm_never_hears_it() -> None:
    """LieAir: what the SCM sends and what `speak()` sends both leave on the one link (the liar's radio; no
    hub key, no second socket); a radio does not hear itself, so the liar's own receive gets only what the
    air brings in (as lockstep's lie on the liar's radio, attacks.Attacker._insider)."""
    radio, air_side = memory_pair()
    air = LieAir(radio)
    air.send(b"own")
    speaker = air.speak()
    speaker.send(b"as-Y")
    assert air_side.recv() == [b"own", b"as-Y"] and speaker.recv() == []
    air_side.send(b"from-peer")
    assert air.recv() == [b"from-peer"]
    assert air.recv() == []
    assert air.peer is air_side  # the wrapped link's own attributes
