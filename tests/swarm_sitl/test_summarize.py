"""summary.json's fault timings derived from events, told as small stories."""

from __future__ import annotations

from swarm_sitl.summarize import agreement_time, fault_records, propagation_time, spurious_enforcements

H = ["NOMINAL", "DEGRADED", "NOMINAL"]


def ev(t, agent, source, event, **kw):
    return {"t": t, "agent": agent, "source": source, "event": event, **kw}


def conops_events():
    return [
        *[ev(0.0, a, "scm", "assignment", epoch=1, digest="aa") for a in range(4)],
        ev(40.0, 3, "world", "fault_onset", kind="motor_efficiency", instance=5, magnitude=0.4),
        ev(40.016, 3, "fmu", "detection", fault="RPM_MISMATCH", health_vector=H),
        ev(40.016, 3, "fmu", "enforcement", phase="commanded", action="DEGRADED_ALLOCATION"),
        ev(40.020, 3, "vehicle", "supervisory_applied", action="DEGRADED_ALLOCATION"),
        ev(40.040, 0, "scm", "health_seen", peer=3, health=H),
        ev(40.040, 1, "scm", "health_seen", peer=3, health=H),
        ev(40.060, 2, "scm", "health_seen", peer=3, health=H),
        *[ev(40.080 + 0.01 * a, a, "scm", "assignment", epoch=2, digest="bb") for a in range(4)],
    ]


def test_conops_timings_come_from_the_right_events():
    tilt = {3: [(40.0, 2.0), (40.5, 12.0), (60.0, 3.0)]}
    (rec,) = fault_records(conops_events(), [0, 1, 2, 3], tilt, end_s=100.0)
    assert rec["detected_s"] == 40.016
    assert rec["enforced_s"] == 40.020
    assert rec["propagated_s"] == 40.060  # the last neighbour, not the first
    assert rec["reallocated_s"] == 40.110  # when the fourth agent took the new digest
    assert rec["health_vector"] == H
    assert rec["max_tilt_deg"] == 12.0 and rec["contained"] is True


def test_no_agreement_while_one_agent_still_holds_the_old_assignment():
    evs = [e for e in conops_events() if not (e["event"] == "assignment" and e["agent"] == 2 and e["t"] > 1)]
    assert agreement_time(evs, 40.0, [0, 1, 2, 3]) is None
    assert propagation_time(evs, 3, H, 40.0, [0, 1, 2, 3]) == 40.060


def test_silent_agent_is_detected_by_the_swarm_and_excluded_from_agreement():
    evs = [
        *[ev(0.0, a, "scm", "assignment", epoch=1, digest="aa") for a in range(4)],
        ev(50.0, 1, "world", "fault_onset", kind="agent_loss", instance=0, magnitude=1.0),
        ev(51.5, 0, "scm", "agent_lost", peer=1),
        ev(51.6, 2, "scm", "agent_lost", peer=1),
        ev(51.7, 3, "scm", "agent_lost", peer=1),
        *[ev(52.0, a, "scm", "assignment", epoch=2, digest="cc") for a in (0, 2, 3)],
    ]
    (rec,) = fault_records(evs, [0, 1, 2, 3], {}, end_s=100.0)
    assert (rec["detected_s"], rec["propagated_s"], rec["reallocated_s"]) == (51.5, 51.7, 52.0)
    assert rec["health_vector"] == ["FAILED", "FAILED", "FAILED"]


def test_crash_or_excess_tilt_is_not_contained():
    tilt = {3: [(40.2, 35.0)]}
    (rec,) = fault_records(conops_events(), [0, 1, 2, 3], tilt, end_s=100.0)
    assert rec["contained"] is False


def test_enforcement_before_any_fault_is_spurious():
    evs = [ev(10.0, 0, "fmu", "enforcement", phase="commanded", action="RTB")] + conops_events()
    assert spurious_enforcements(evs) == 1
    assert spurious_enforcements(conops_events()) == 0


def test_an_agent_whose_radio_died_is_known_by_being_dropped():
    """Radio loss: D's σ_comm FAILED cannot reach anyone; neighbours learn by dropping D, and the
    remaining three agree without it."""
    hf = ["NOMINAL", "NOMINAL", "FAILED"]
    evs = [
        *[ev(0.0, a, "scm", "assignment", epoch=1, digest="aa") for a in range(4)],
        ev(40.0, 3, "world", "fault_onset", kind="radio_loss", instance=0, magnitude=1.0),
        ev(41.1, 3, "fmu", "detection", fault="SNR_LOW", health_vector=hf),
        ev(41.5, 0, "scm", "agent_lost", peer=3),
        ev(41.6, 1, "scm", "agent_lost", peer=3),
        ev(41.7, 2, "scm", "agent_lost", peer=3),
        *[ev(41.6, 3, "scm", "agent_lost", peer=p) for p in (0, 1, 2)],  # cut off, D drops everyone
        *[ev(41.8, a, "scm", "assignment", epoch=2, digest="dd") for a in (0, 1, 2)],
    ]
    (rec,) = fault_records(evs, [0, 1, 2, 3], {}, end_s=100.0)
    assert rec["health_vector"] == hf
    assert (rec["detected_s"], rec["propagated_s"], rec["reallocated_s"]) == (41.1, 41.7, 41.8)


def test_a_hold_already_in_effect_is_enforced_when_the_fmu_sees_it():
    """SCM crash: the autopilot was already loitering (offboard loss), so the FMU's HOLD needs no vehicle
    action; it is enforced when the FMU sees it in effect, not 5 s later at the RTB."""
    evs = [
        ev(40.0, 1, "world", "fault_onset", kind="scm_crash", instance=0, magnitude=1.0),
        ev(42.0, 1, "fmu", "detection", fault="SCM_LOST", health_vector=["NOMINAL"] * 3),
        ev(42.0, 1, "fmu", "enforcement", phase="commanded", action="HOLD"),
        ev(42.004, 1, "fmu", "enforcement", phase="in_effect", fault="SCM_LOST"),
        ev(47.0, 1, "vehicle", "supervisory_applied", action="RTB"),
    ]
    (rec,) = fault_records(evs, [0, 1, 2, 3], {}, end_s=100.0)
    assert rec["enforced_s"] == 42.004
