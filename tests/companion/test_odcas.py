"""Reactive OD&CAS (`companion.odcas`) with the proximity sensor model (`swarm_sitl.proximity`): the rule, then
closed-loop encounters of point-mass agents (velocity loop with a 0.4 s lag and a 4 m/s² limit, the
sensor's noise, dropout and latency) over many seeds. Logic tests: the lockstep world flies the real stack."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pytest

from companion.odcas import (
    R_PROT_M,
    V_CRUISE_MS,
    V_ENC_MS,
    Contact,
    OdcasParams,
    ReactiveLayer,
    avoid,
    time_to_collision,
)
from swarm_sitl.proximity import ProximityParams, ProximitySensor

D_MIN_M = 3.0  # the minimum separation the world's safety watch holds agents to


def test_time_to_collision_geometry() -> None:
    assert time_to_collision((20.0, 0.0), (10.0, 0.0), 5.0) == pytest.approx(1.5)
    assert time_to_collision((20.0, 0.0), (-10.0, 0.0), 5.0) == math.inf  # opening
    assert time_to_collision((20.0, 6.0), (10.0, 0.0), 5.0) == math.inf  # passes 6 m abeam
    assert time_to_collision((3.0, 0.0), (1.0, 0.0), 5.0) == 0.0  # inside and closing
    assert time_to_collision((3.0, 0.0), (-1.0, 0.0), 5.0) == math.inf  # inside, leaving


def test_no_conflict_lets_the_planner_setpoint_pass() -> None:
    far = Contact(1, (0.0, 30.0, 0.0), (0.0, 0.0, 0.0))
    above = Contact(2, (10.0, 0.0, 8.0), (-5.0, 0.0, 0.0))  # head-on but 8 m above: another corridor
    a = avoid((5.0, 0.0, 0.0), (5.0, 0.0), [far, above], 8.0)
    assert a.velocity is None and a.threat is None


def test_head_on_conflict_turns_away_and_names_the_threat() -> None:
    c = Contact(7, (20.0, 0.0, 0.0), (-5.0, 0.0, 0.0))
    a = avoid((5.0, 0.0, 0.0), (5.0, 0.0), [c], 8.0)
    assert a.threat == 7 and a.t_c < 4.0 and a.velocity is not None
    vn, ve = a.velocity
    assert abs(ve) > 1.0  # it sidesteps
    u = (2 * vn - 5.0 + 5.0, 2 * ve)  # RVO relative velocity
    assert time_to_collision((20.0, 0.0), u, R_PROT_M) > a.t_c


def test_deterministic_and_symmetric_agents_pick_opposite_sides() -> None:
    """Two identical agents head-on each see the other at the mirrored position: RVO makes them both turn
    to their own right (or both left), which separates them, instead of mirroring into each other."""
    a = avoid((5.0, 0.0, 0.0), (5.0, 0.0), [Contact(1, (20.0, 0.0, 0.0), (-5.0, 0.0, 0.0))], 8.0)
    b = avoid((-5.0, 0.0, 0.0), (-5.0, 0.0), [Contact(1, (-20.0, 0.0, 0.0), (5.0, 0.0, 0.0))], 8.0)
    assert a.velocity is not None and b.velocity is not None
    assert a == avoid((5.0, 0.0, 0.0), (5.0, 0.0), [Contact(1, (20.0, 0.0, 0.0), (-5.0, 0.0, 0.0))], 8.0)
    assert a.velocity[1] * b.velocity[1] < 0.0  # opposite east components: they pass each other


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_a_contact_that_is_not_finite_is_refused_not_ignored(bad: float) -> None:
    with pytest.raises(ValueError, match="contact 3 is not finite"):
        avoid((0.0, 0.0, 0.0), (5.0, 0.0), [Contact(3, (bad, 0.0, 0.0), (0.0, 0.0, 0.0))], 8.0)
    with pytest.raises(ValueError, match="preferred velocity"):
        avoid((0.0, 0.0, 0.0), (bad, 0.0), [], 8.0)


def test_sensor_params_are_checked_and_named() -> None:
    with pytest.raises(ValueError, match="odcas.dropout"):
        ProximityParams(dropout=1.5)
    with pytest.raises(ValueError, match="odcas.latency_s"):
        ProximityParams(latency_s=math.nan)


def test_sensor_range_fov_latency_and_its_own_track_ids() -> None:
    s = ProximitySensor(ProximityParams(range_m=30.0, fov_deg=90.0, dropout=0.0, latency_s=0.1, sigma_m=0.0,
                                        sigma_v=0.0), np.random.default_rng(1))
    others = [(42, (20.0, 0.0, 0.0), (1.0, 0.0, 0.0)),  # ahead, in range
              (43, (0.0, 20.0, 0.0), (0.0, 0.0, 0.0)),  # abeam: outside a 90° field of view
              (44, (50.0, 0.0, 0.0), (0.0, 0.0, 0.0))]  # ahead, out of range
    s.scan(0.0, (0.0, 0.0, 10.0), 0.0, [(t, (p[0], p[1], p[2] + 10.0), v) for t, p, v in others])
    assert s.contacts(0.05) == []  # still in the pipe
    got = s.contacts(0.1)
    assert got == [Contact(1, (20.0, 0.0, 0.0), (1.0, 0.0, 0.0))]  # track 1, not truth id 42


# ------------------------------------------------------------------------------- closed loop
def _fly(starts: list[tuple[float, float]], goals: list[tuple[float, float]], seed: int, reactive: bool,
         params: ProximityParams | None = None, seconds: float = 20.0, passive: frozenset[int] = frozenset(),
         cruise: Sequence[float] = (), v_max: float = 8.0) -> float:
    """Point-mass agents at 10 m flying straight to their goals at 5 m/s (agent i at `cruise[i]` if given); the
    closest approach of any pair.
    The agents in `passive` never avoid (a lost agent's autopilot flying its own return)."""
    dt, tau_v, a_max = 0.02, 0.4, 4.0
    n = len(starts)
    rng = np.random.default_rng(seed)
    sensors = [ProximitySensor(params or ProximityParams(), np.random.default_rng([seed, i])) for i in range(n)]
    jitter = rng.normal(0.0, 0.5, (n, 2))
    pos = [[s[0] + float(jitter[i][0]), s[1] + float(jitter[i][1])] for i, s in enumerate(starts)]
    vel = [[0.0, 0.0] for _ in range(n)]
    cmd = [[0.0, 0.0] for _ in range(n)]
    d_min = math.inf
    for k in range(int(seconds / dt)):
        now = k * dt
        for i in range(n):
            sensors[i].scan(now, (pos[i][0], pos[i][1], 10.0), math.atan2(vel[i][1], vel[i][0]),
                            [(j, (pos[j][0], pos[j][1], 10.0), (vel[j][0], vel[j][1], 0.0)) for j in range(n) if j != i])
        if k % 5 == 0:  # the companion's 10 Hz setpoint loop
            for i in range(n):
                tn, te = goals[i][0] - pos[i][0], goals[i][1] - pos[i][1]
                dist = math.hypot(tn, te)
                f = min(cruise[i] if cruise else 5.0, dist) / dist if dist > 1e-6 else 0.0
                cmd[i] = [tn * f, te * f]
                if reactive and i not in passive:
                    a = avoid((vel[i][0], vel[i][1], 0.0), (cmd[i][0], cmd[i][1]), sensors[i].contacts(now), v_max)
                    if a.velocity is not None:
                        cmd[i] = list(a.velocity)
        for i in range(n):
            dn, de = (cmd[i][0] - vel[i][0]) / tau_v * dt, (cmd[i][1] - vel[i][1]) / tau_v * dt
            norm, lim = math.hypot(dn, de), a_max * dt
            if norm > lim:
                dn, de = dn / norm * lim, de / norm * lim
            vel[i] = [vel[i][0] + dn, vel[i][1] + de]
            pos[i] = [pos[i][0] + vel[i][0] * dt, pos[i][1] + vel[i][1] * dt]
        for i in range(n):
            for j in range(i + 1, n):
                d_min = min(d_min, math.hypot(pos[i][0] - pos[j][0], pos[i][1] - pos[j][1]))
    return d_min


HEAD_ON = ([(0.0, 0.0), (60.0, 0.0)], [(60.0, 0.0), (0.0, 0.0)])
CROSSING = ([(0.0, -30.0), (-30.0, 0.0)], [(0.0, 30.0), (30.0, 0.0)])
CONVERGING = ([(30.0, 0.0), (0.0, 30.0), (-30.0, 0.0), (0.0, -30.0)],
              [(-30.0, 0.0), (0.0, -30.0), (30.0, 0.0), (0.0, 30.0)])


@pytest.mark.parametrize("case", [HEAD_ON, CROSSING, CONVERGING], ids=["head-on", "crossing", "converging-4"])
def test_without_the_reactive_layer_these_tracks_collide(case: tuple[list, list]) -> None:
    d = _fly(*case, seed=0, reactive=False)
    assert d < 1.5


@pytest.mark.parametrize("case", [HEAD_ON, CROSSING, CONVERGING], ids=["head-on", "crossing", "converging-4"])
def test_with_it_separation_holds_over_seeds_despite_noise_dropout_and_latency(case: tuple[list, list]) -> None:
    worst = min(_fly(*case, seed=s, reactive=True) for s in range(12))
    assert worst >= D_MIN_M


# The mesh-blackout finding (seeds 35, 95 of the separation study): agent C, lost, is flown home by its autopilot
# (AUTO_RTL, 5.1 m/s) from a hover 8-12 m off A's track, straight past A: C does not avoid. The layer used to take
# half of the avoidance (RVO: it counted on C for the other half) and, inside R_PROT, was content to hold the range
# (running ahead of C at its own 5 m/s): A and C held ~2.9 m for a second.
# Point-mass geometries (C's start north of A, its track's offset east) where 12 seeds came below 3 m before the fix.
@pytest.mark.parametrize(("north", "offset"), [(8.0, 0.0), (8.0, 2.0), (10.0, 1.0), (12.0, 2.0)])
def test_a_contact_that_does_not_avoid_is_avoided_alone(north: float, offset: float) -> None:
    starts, goals = [(0.0, -2.0), (north, offset)], [(0.0, 30.0), (-40.0, offset)]
    speeds = (V_ENC_MS, 5.1)  # A slowed for the encounter; C at its autopilot's return speed
    assert _fly(starts, goals, seed=0, reactive=False, seconds=14.0, cruise=speeds) < D_MIN_M
    ds = [_fly(starts, goals, seed=s, reactive=True, seconds=14.0, passive=frozenset({1}), cruise=speeds,
               v_max=V_CRUISE_MS) for s in range(12)]
    assert min(ds) >= D_MIN_M


def test_a_poor_sensor_still_holds_d_min_head_on() -> None:
    poor = ProximityParams(sigma_m=1.0, sigma_v=1.0, dropout=0.3, latency_s=0.3, rate_hz=10.0)
    worst = min(_fly(*HEAD_ON, seed=s, reactive=True, params=poor) for s in range(12))
    assert worst >= D_MIN_M


# ------------------------------------------------------------------------ the layer's state
def test_reactive_layer_activation_tau_od_release_and_a_stale_picture() -> None:
    layer = ReactiveLayer(OdcasParams(reactive=True))
    pos, vel, sp = (0.0, 0.0, 20.0), (5.0, 0.0, 0.0), (100.0, 0.0, 20.0)
    assert layer.step(1.0, pos, vel, sp) == ((V_CRUISE_MS, 0.0, 0.0), [])  # no picture: the setpoint, at cruise
    layer.sense(0.9, [Contact(4, (20.0, 0.0, 0.0), (-5.0, 0.0, 0.0))])  # head-on, scanned at 0.9 s
    v, events = layer.step(1.0, pos, vel, sp)
    u = (2.0 * v[0] - 5.0 + 5.0, 2.0 * v[1])  # RVO's relative velocity: it no longer reaches R_PROT in TAU_H
    assert v[:2] != (V_ENC_MS, 0.0) and time_to_collision((20.0, 0.0), u, R_PROT_M) > 4.0 and v[2] == 0.0
    assert [e for e, _ in events] == ["odcas_slow", "odcas"] and events[1][1]["threat"] == 4
    assert events[1][1]["tau_od_s"] == pytest.approx(0.1)  # from the scan that showed it
    v2, events2 = layer.step(1.05, pos, vel, sp)
    assert events2 == [] and layer.activations == 1 and layer.setpoints == 2
    # The picture is 0.7 s old at 1.6 s: no conflict any more (it lets go), but the encounter speed holds
    # SLOW_HOLD_S after the last encounter; after that, cruise again.
    assert layer.step(1.6, pos, vel, sp) == ((V_ENC_MS, 0.0, 0.0), [("odcas_end", {"threat": 4})])
    assert layer.step(2.1, pos, vel, sp) == ((V_CRUISE_MS, 0.0, 0.0), [])
    assert layer.tau_od_s == [pytest.approx(0.1)] and layer.encounters == 1


def test_speed_envelope_slows_for_a_conflicting_track_beyond_the_horizon_and_rides_out_a_dropout() -> None:
    """A contact 38 m ahead that we close on at cruise: a conflict 6.4 s away, beyond TAU_H (no avoidance
    yet) but within TAU_ENC: the layer closes at V_ENC instead; one scan without it (dropout) does not
    make it speed up again; a contact whose track passes abeam of R_PROT does not slow it."""
    layer = ReactiveLayer(OdcasParams(reactive=True))
    pos, vel, sp = (0.0, 0.0, 10.0), (5.0, 0.0, 0.0), (100.0, 0.0, 10.0)
    layer.sense(0.0, [Contact(1, (38.0, 0.0, 0.0), (0.0, 0.0, 0.0))])
    v, events = layer.step(0.05, pos, vel, sp)
    assert v == (V_ENC_MS, 0.0, 0.0) and [e for e, _ in events] == ["odcas_slow"] and layer.activations == 0
    layer.sense(0.05, [])  # dropout
    assert layer.step(0.1, pos, vel, sp) == ((V_ENC_MS, 0.0, 0.0), [])
    layer = ReactiveLayer(OdcasParams(reactive=True))
    layer.sense(0.0, [Contact(1, (38.0, 10.0, 0.0), (0.0, 0.0, 0.0))])  # 10 m abeam of our track
    assert layer.step(0.05, pos, vel, sp) == ((V_CRUISE_MS, 0.0, 0.0), [])
    near = ReactiveLayer(OdcasParams(reactive=True))  # close to the setpoint it slows down as P control does
    assert near.step(0.0, pos, vel, (2.0, 0.0, 10.0)) == ((2.0 * near.p.k_pos, 0.0, 0.0), [])


def test_reactive_layer_holds_once_on_an_undecidable_picture() -> None:
    layer = ReactiveLayer(OdcasParams(reactive=True))
    layer.sense(0.0, [Contact(1, (math.nan, 0.0, 0.0), (0.0, 0.0, 0.0)), Contact(2, (30.0, 30.0, 0.0), (0.0, 0.0, 0.0))])
    v, events = layer.step(0.05, (0.0, 0.0, 20.0), (5.0, 0.0, 0.0), (100.0, 0.0, 22.0))
    assert v is not None and v[:2] == (0.0, 0.0) and v[2] < 0.0  # holds position, keeps climbing to 22 m
    assert events == [("odcas_bad_contact", {"refused": 1})]
    assert layer.step(0.1, (0.0, 0.0, 20.0), (0.0, 0.0, 0.0), (100.0, 0.0, 22.0))[1] == []  # said once
    assert layer.bad_contacts == 2
