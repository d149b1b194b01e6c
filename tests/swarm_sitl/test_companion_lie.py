"""swarm_sitl.companion_lie's pure parts: the control file's lie read back exactly, refused (fail closed) for
anything else, one file per lie in the order written; the offset and the victim as lockstep had them. The
lie told by a real companion process: tests/companion/test_main.py; in a real run: test_realtime.py and
test_parity.py (slow)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from sitl_core.links import memory_pair
from swarm_sitl.companion_lie import LieAir, lie_offset, lie_victim, pending_lies, read_lie, write_lie
from swarm_sitl.scenario import FaultSpec


def test_a_written_lie_reads_back_the_same_and_two_of_one_pass_both_arrive_in_order(tmp_path: Path) -> None:
    path = tmp_path / "control" / "B.companion.lie"
    a, b = FaultSpec(5.0, 1, "lying_position", 9, 20.0, 10.0), FaultSpec(5.0, 1, "lying_companion", 1, 1.0, None)
    write_lie(path, a)
    write_lie(path, b)
    files = pending_lies(path)
    assert [read_lie(p.read_text(), 1) for p in files] == [a, b]
    assert not list(path.parent.glob(".*"))  # no temporary file left


@pytest.mark.parametrize("body", [
    "not json", "[1]", {"kind": "motor_off", "agent": 1}, {"kind": "lying_position", "agent": 0},
    {"kind": "lying_position", "agent": 1, "magnitude": math.nan}, {"kind": "lying_position", "agent": 1, "magnitude": -1},
    {"kind": "lying_position", "agent": 1, "instance": 36}, {"kind": "lying_position", "agent": 1, "instance": True},
    {"kind": "lying_companion", "agent": 1, "duration_s": "5"}, {"kind": "lying_companion", "agent": 1, "t_s": 1e400},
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
