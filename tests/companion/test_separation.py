"""Separation rule: the higher id yields when a lower id sits in the altitude band it is about to sweep."""

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from companion.separation import H_SEP_M, LEVEL_OFFSET_M, deconflict, stopping_distance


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


# odcas-mass-rtb seed 2, strategic only (tree fa5760a, 0.20 m): the return at one altitude, as the
# autopilots' tlogs have it at 21.26 s. B (agent 1) left its hover for home (0, 10) 0.5 s before A (agent 0)
# left its own for (0, -10); their tracks cross at ~(10.4, -1.8), B 10 m off A's track line.
MASS_RTB_B, MASS_RTB_B_VEL, MASS_RTB_HOME_B = (17.2, -9.2, 10.0), (-2.0, 2.3), (0.0, 10.0, 10.0)
MASS_RTB_A = (0, (21.1, 6.6, 10.0), (-1.2, -0.9))  # 1.5 m/s, still accelerating towards its cruise speed


def _off_track(x: tuple[float, float], p: tuple[float, float, float], v: tuple[float, float]) -> float:
    """Distance from x to the line through p along v."""
    s = math.hypot(*v)
    return abs((x[0] - p[0]) * v[1] / s - (x[1] - p[1]) * v[0] / s)


def test_mass_rtb_the_yield_is_decided_while_it_can_still_complete_short_of_the_track() -> None:
    # the fa5760a layer took A at its 1.5 m/s and saw no conflict until 21.62 s, B then at 4.7 m/s:
    # braking carried B 7.6 m on, onto A's track. A peer just off a hover flies at the autopilot's cruise
    # speed in the prediction, so B yields now, at 3 m/s, and its stop is short of A's track.
    sp, who = deconflict(1, MASS_RTB_B, MASS_RTB_HOME_B, [MASS_RTB_A], vel=MASS_RTB_B_VEL)
    assert who == 0 and sp[2] == MASS_RTB_B[2]
    speed = math.hypot(*MASS_RTB_B_VEL)
    stop = (MASS_RTB_B[0] + MASS_RTB_B_VEL[0] / speed * stopping_distance(speed),
            MASS_RTB_B[1] + MASS_RTB_B_VEL[1] / speed * stopping_distance(speed))
    assert _off_track(stop, MASS_RTB_A[1], MASS_RTB_A[2]) >= 5.0  # half H_SEP short of it
    assert _off_track((sp[0], sp[1]), MASS_RTB_A[1], MASS_RTB_A[2]) >= LEVEL_OFFSET_M - 1e-9  # it waits abeam


def test_stopping_distance_covers_the_measured_stop() -> None:
    # seed 2: B's yield went out at 5.8 m/s and it stopped 7.6 m on (0.4 s more thrust, then ~4.7 m/s^2)
    assert stopping_distance(5.8) >= 7.6
    assert stopping_distance(0.0) == 0.0


def test_a_yield_whose_braking_ends_across_the_track_waits_beyond_it() -> None:
    # B 3 m short of A's track (eastbound along north 0) at 6 m/s north: its braking ends 5.7 m across it.
    # Waiting on the near side would stop it there and bring it back across, in front of A; it waits
    # LEVEL_OFFSET_M beyond the track instead. Not moving (or no velocity), it waits on its own side.
    me, sp = (-3.0, 0.0, 10.0), (40.0, 0.0, 10.0)
    peer = (0, (0.0, -15.0, 10.0), (0.0, 12.0))
    assert stopping_distance(6.0) > 3.0
    assert deconflict(1, me, sp, [peer], vel=(6.0, 0.0)) == ((LEVEL_OFFSET_M, 0.0, 10.0), 0)
    assert deconflict(1, me, sp, [peer]) == ((-LEVEL_OFFSET_M, 0.0, 10.0), 0)
    assert deconflict(1, me, sp, [peer], vel=(math.nan, 0.0)) == ((-LEVEL_OFFSET_M, 0.0, 10.0), 0)  # fails closed


def test_a_yield_to_two_lower_ids_waits_clear_of_both_tracks() -> None:
    # holding where it is would be 15 m off agent 0's track but 3.6 m off agent 1's: one wait point for both
    peers = [(0, (15.0, 38.0, 10.0), (8.5, -8.5)), (1, (42.0, 13.0, 10.0), (-11.7, -2.6))]
    sp, who = deconflict(2, (0.0, 0.0, 10.0), (60.0, 0.0, 10.0), peers)
    assert who == 0
    for _, p, v in peers:
        assert _off_track((sp[0], sp[1]), p, v) >= H_SEP_M


def test_a_level_yield_does_not_wait_where_a_third_agent_hovers() -> None:
    # mass RTB seed 1 (07745ec): C's wait point abeam of A's track was where B hovered (3.5 m). Agent 0
    # flies east along north 10; agent 2, 10 m south of that line, would wait 5 m further south, where
    # agent 3 hovers: it holds where it is instead (10 m off agent 0's track, 5 m from agent 3)
    peers = [(0, (10.0, -15.0, 10.0), (0.0, 12.0)), (3, (-5.0, 0.5, 10.0), (0.0, 0.0))]
    assert deconflict(2, (0.0, 0.0, 10.0), (60.0, 0.0, 10.0), peers) == ((0.0, 0.0, 10.0), 0)
    assert deconflict(2, (0.0, 0.0, 10.0), (60.0, 0.0, 10.0), peers[:1]) == ((-5.0, 0.0, 10.0), 0)


def test_the_wait_point_does_not_run_ahead_of_a_yielder_flying_along_the_track() -> None:
    # mass RTB seed 21, both layers (07745ec..8697dbe placed it from where the braking ends): C, flying
    # along a track, had its wait point a stopping distance ahead of it, flew after it 27 m south to the
    # geofence and the FMU imposed RTB. B flies east beside agent 0's track: it waits abeam, level with
    # where it is, not 8 m further east
    sp, who = deconflict(1, (-5.0, 0.0, 10.0), (20.0, 10.0, 10.0), [(0, (0.0, -20.0, 10.0), (0.0, 12.0))], vel=(0.0, 6.0))
    assert who == 0 and sp[0] == -LEVEL_OFFSET_M and abs(sp[1]) < 1e-9 and sp[2] == 10.0

coord = st.floats(-50, 50)
alt = st.floats(0, 60)
vel = st.tuples(st.floats(-8, 8), st.floats(-8, 8))


@settings(max_examples=300, deadline=None)
@given(me=st.integers(0, 7), pos=st.tuples(coord, coord, alt), sp=st.tuples(coord, coord, alt),
       peers=st.lists(st.tuples(st.integers(0, 7), st.tuples(coord, coord, alt), vel), max_size=7),
       v=st.none() | vel)
def test_deconflict_always_returns_a_finite_setpoint(me, pos, sp, peers, v) -> None:  # type: ignore[no-untyped-def]
    out, who = deconflict(me, pos, sp, peers, vel=v)
    assert all(math.isfinite(x) for x in out)
    assert who is None or who < me  # only lower ids are yielded to
    if who is not None:
        assert out[2] == pos[2]  # a yielding agent never changes altitude
