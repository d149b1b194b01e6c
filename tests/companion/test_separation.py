"""Separation rule: the higher id yields when a lower id sits in the altitude band it is about to sweep."""

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from companion.separation import H_SEP_M, LEVEL_OFFSET_M, deconflict


def test_higher_id_holds_altitude_and_backs_away() -> None:
    sp, who = deconflict(2, (0.0, 0.0, 20.0), (0.0, 0.0, 30.0), [(0, (3.0, 0.0, 25.0))])
    assert who == 0 and sp == (0.0, 0.0, 20.0)  # 5 m below a moving agent 0: stop climbing, stay here
    sp, who = deconflict(2, (0.0, 0.0, 20.0), (0.0, 0.0, 30.0), [(0, (3.0, 0.0, 25.0), (0.0, 0.0))])
    assert who == 0 and sp[2] == 20.0 and sp[0] < 0.0  # agent 0 hovers there (a relay): step aside
    sp, who = deconflict(2, (0.0, 0.0, 23.0), (0.0, 0.0, 30.0), [(0, (3.0, 0.0, 25.0))])
    assert who == 0 and sp[2] == 23.0  # too close in altitude: hold it and back away
    assert sp[0] < 0.0 and abs(sp[0]) == H_SEP_M


def test_parallel_vertical_descents_6_m_apart_do_not_block() -> None:
    # both straight down above homes 6 m apart, the lower id hovering: no yield
    assert deconflict(1, (0.0, 6.0, 30.0), (0.0, 6.0, 4.0), [(0, (0.0, 0.0, 25.0), (0.0, 0.0))])[1] is None
    # the same peer moving horizontally at 5 m/s blocks
    assert deconflict(1, (0.0, 6.0, 30.0), (0.0, 6.0, 4.0), [(0, (0.0, 0.0, 25.0), (0.0, 5.0))])[1] == 0


def test_lower_id_carries_on_and_no_conflict_outside_band_or_range() -> None:
    assert deconflict(0, (0.0, 0.0, 20.0), (0.0, 0.0, 30.0), [(2, (3.0, 0.0, 25.0))]) == ((0.0, 0.0, 30.0), None)
    assert deconflict(2, (0.0, 0.0, 20.0), (0.0, 0.0, 30.0), [(0, (30.0, 0.0, 25.0))])[1] is None  # far
    assert deconflict(2, (0.0, 0.0, 20.0), (50.0, 0.0, 20.0), [(0, (3.0, 0.0, 25.0))])[1] is None  # 5 m above
    assert deconflict(2, (0.0, 0.0, 20.0), (0.0, 0.0, 30.0), [(0, (3.0, 0.0, 40.0))])[1] is None  # above band


def test_back_away_does_not_push_into_a_third_agent() -> None:
    # agent 2 is too close to agent 1 (west of it); agent 3 hovers to the east: the escape is not east
    peers = [(1, (0.0, -2.0, 30.0), (0.0, 3.0)), (3, (0.0, 3.0, 30.0), (0.0, 0.0))]
    sp, who = deconflict(2, (0.0, 0.0, 29.0), (0.0, 0.0, 4.0), peers)
    assert who == 1 and sp[2] == 29.0
    assert abs(sp[1]) < 0.5 * 10.0  # mostly north/south, not straight east into agent 3


def test_predicted_track_counts_not_only_the_present_position() -> None:
    # agent 0 is 15 m west now but flies east at 5 m/s: within 2 s it passes right by agent 1's descent
    me, sp = (0.0, 0.0, 30.0), (0.0, 0.0, 4.0)
    assert deconflict(1, me, sp, [(0, (0.0, -15.0, 25.0), (0.0, 5.0))])[1] == 0
    assert deconflict(1, me, sp, [(0, (0.0, -15.0, 25.0), (0.0, -5.0))])[1] is None  # flying away


def test_step_aside_from_a_relay_far_above_in_the_band() -> None:
    # climbing from 20 to 40 under a relay hovering at 30, 3 m away (10 m above: not "near" in altitude)
    sp, who = deconflict(3, (0.0, 0.0, 20.0), (0.0, 0.0, 40.0), [(1, (3.0, 0.0, 30.0), (0.0, 0.0))])
    assert who == 1 and sp[2] == 20.0 and sp[0] < 0.0


def test_level_head_on_the_higher_id_waits_abeam_of_the_lower_ids_track() -> None:
    # one altitude, reciprocal tracks 60 m apart, agent 0 flying east at 10 m/s: agent 1 leaves the line
    # (to agent 0's right: south) and waits LEVEL_OFFSET_M abeam of it; agent 0 carries on
    peer = (0, (0.0, -30.0, 10.0), (0.0, 10.0))
    sp, who = deconflict(1, (0.0, 30.0, 10.0), (0.0, -30.0, 10.0), [peer])
    assert who == 0 and sp == (-LEVEL_OFFSET_M, 30.0, 10.0)
    sp, who = deconflict(1, (3.0, 30.0, 10.0), (0.0, -30.0, 10.0), [peer])  # already 3 m north: stays north
    assert who == 0 and sp == (LEVEL_OFFSET_M, 30.0, 10.0)
    assert deconflict(0, (0.0, -30.0, 10.0), (0.0, 30.0, 10.0), [(1, (0.0, 30.0, 10.0), (0.0, -10.0))])[1] is None


def test_level_crossing_the_higher_id_holds_until_the_lower_id_has_passed() -> None:
    me, sp = (10.0, 0.0, 10.0), (70.0, 0.0, 10.0)  # flying north through (40, 0)
    out, who = deconflict(1, me, sp, [(0, (40.0, -30.0, 10.0), (0.0, 10.0))])  # agent 0 flying east through it
    assert who == 0 and out == me  # 30 m south of agent 0's line: wait here
    assert deconflict(1, me, sp, [(0, (40.0, 20.0, 10.0), (0.0, 10.0))]) == (sp, None)  # it has passed
    assert deconflict(1, me, sp, [(0, (40.0, -30.0, 16.0), (0.0, 10.0))])[1] is None  # 6 m above: not level


coord = st.floats(-50, 50)
alt = st.floats(0, 60)
vel = st.tuples(st.floats(-8, 8), st.floats(-8, 8))


@settings(max_examples=300, deadline=None)
@given(me=st.integers(0, 7), pos=st.tuples(coord, coord, alt), sp=st.tuples(coord, coord, alt),
       peers=st.lists(st.tuples(st.integers(0, 7), st.tuples(coord, coord, alt), vel), max_size=7))
def test_deconflict_always_returns_a_finite_setpoint(me, pos, sp, peers) -> None:  # type: ignore[no-untyped-def]
    out, who = deconflict(me, pos, sp, peers)
    assert all(math.isfinite(x) for x in out)
    assert who is None or who < me  # only lower ids are yielded to
    if who is not None:
        assert out[2] == pos[2]  # a yielding agent never changes altitude
