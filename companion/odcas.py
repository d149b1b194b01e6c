"""Reactive OD&CAS: the low-level avoidance layer of H-01 (paper Table VII, FTA Fig. 5, ConOps step 5). PURE.

The paper's mid-air collision needs BOTH the cooperative planner (`companion.separation`, fed by the
peers' own mesh reports) AND this reactive layer to fail. So this layer uses nothing the planner uses:
its only inputs are the agent's own state (its own autopilot's telemetry) and the contacts its own
proximity sensor reports; it never reads the mesh. It runs on the mission side (DAL D, untrusted), so
what it commands is a setpoint like any other and passes the FMU's Lock and Filter.

Law: velocity obstacles (VO, Fiorini & Shiller 1998), sampled. Each candidate horizontal velocity v costs
its deviation |v − v_pref| from the planner's velocity, plus, for every contact j in the agent's vertical band:
- outside the protected disc (radius R_PROT around j): W_TIME / t_c when v against j's own velocity,
  v − v_j, reaches the disc within TAU_H: the layer takes the whole avoidance on itself, since its sensor
  cannot tell whether j avoids at all (a lost agent flown home by its autopilot does not);
- inside it: W_IN per m/s by which the range rate of v against v_j falls short of opening at V_EXIT_MS
  (get out, whatever the other does: holding the range inside the disc is no way out);
plus W_RIGHT per m/s of turning left of v_pref: the rules of the air (SERA.3210: aircraft approaching
head-on each alter heading to the right), so two agents pick complementary sides and keep them from one
setpoint to the next instead of flipping on sensor noise; this, not reciprocity, keeps two agents that
both avoid from mirroring each other into oscillation.
It was reciprocal (RVO, van den Berg, Lin & Manocha 2008: the relative velocity 2v − v_i − v_j, each of
two agents taking half) until the separation study's odcas-mesh-blackout seeds 35 and 95 (reactive only):
A took half of the avoidance of a lost agent C that its autopilot flew home at 5.1 m/s straight past A, and
then, inside R_PROT, ran ahead of C at its own 5 m/s (no closing: no cost) at 2.85-2.95 m (docs/swarm.md). The cheapest candidate wins (ties to the
first, in a fixed order: deterministic). The layer is ACTIVE only while v_pref itself would bring a
contact inside R_PROT within TAU_H (or closes on one already inside); otherwise v_pref itself is flown.

Speed envelope: with the layer on, the planner's position setpoint is flown as the velocity v_pref, at
most V_CRUISE_MS, and at most V_ENC_MS while some contact's straight-line track comes within R_PROT in
TAU_ENC_S (a speed change on the layer's own sensor, before any conflict is within TAU_H): the layer keeps
the closing speed, v_rel_max, within what its reaction time τ_OD allows (τ_OD ≪ d_min / v_rel_max).

Why sampled RVO and not ORCA's linear program (RVO2 / `pyrvo`): with one to three contacts in range
and 73 candidates, the sampled form costs tens of µs at the 10 Hz setpoint rate, is a dozen lines a
safety engineer can read against the paper, and has no native dependency. ORCA's optimality is not
needed: the requirement (§V-D) is τ_OD ≪ d_min / v_rel_max, i.e. reacting in time, which the summary
measures (τ_OD from a contact's first detection to the first avoiding setpoint).

Every input must be finite; a contact that is not is refused (`ValueError` names the field) and the
caller counts it: a NaN must not make a conflict undecidable and so switch the layer off.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]

R_PROT_M = 6.0  # protected radius around a contact: d_min (3 m) + position/velocity uncertainty + margin
TAU_H_S = 4.0  # look-ahead horizon: beyond it a predicted conflict is the planner's business
V_BAND_M = 4.0  # contacts further apart vertically than this are not in conflict (the corridors' V_SEP)
W_TIME = 30.0  # m/s·s: a conflict at the horizon costs as much as a 7.5 m/s deviation
W_IN = 10.0  # per m/s of range rate short of V_EXIT_MS on a contact already inside R_PROT
W_RIGHT = 1.0  # per m/s of turning left of v_pref (rules of the air: alter to the right)
V_EXIT_MS = 2.0  # inside R_PROT, the range must open at least this fast: holding it is no way out
CLOSING_MIN_MS = 0.5  # inside R_PROT, closing slower than this is sensor noise (agents hovering side by side)
# The speed envelope (docs/swarm.md, "Reactive OD&CAS: the speed envelope"). With the layer on, the companion
# flies every planner setpoint as a velocity of at most V_CRUISE_MS (PX4's MPC_XY_CRUISE, the search speed):
# two agents then close at <= 10 m/s, so the 40 m sensor range shows every conflict >= TAU_H_S ahead. While
# a contact's straight-line track comes within R_PROT_M in TAU_ENC_S, the layer slows to V_ENC_MS: closing
# at <= 4 m/s, d_min / v_rel_max = 3 / 4 = 0.75 s against tau_OD <= 0.27 s (sensor latency <= 0.2 s + one
# 20 Hz scan + one 50 Hz SCM step), ~3x at the worst sensor and ~4x at the median.
V_CRUISE_MS = 5.0
V_ENC_MS = 2.0
TAU_ENC_S = 10.0
# A contact missing from one scan (dropout) or a conflict flickering at the horizon must not make the layer
# let go and take it again every other setpoint: it keeps its last avoiding velocity HOLD_S after the last
# conflicting picture, and its encounter speed SLOW_HOLD_S after the last encounter.
HOLD_S = 0.3
SLOW_HOLD_S = 1.0
SPEEDS = (1.0 / 3.0, 2.0 / 3.0, 1.0)  # fractions of v_max in the candidate rings
HEADINGS = 24  # candidate directions per ring (15°)


@dataclass(frozen=True)
class Contact:
    """One track of the proximity sensor: relative position (n, e, up) and the contact's velocity (n, e, up)."""

    track: int
    rel_pos: Vec3
    vel: Vec3


@dataclass(frozen=True)
class Avoidance:
    """The layer's output for one setpoint: `velocity` (n, e) to fly, or None to let the planner's pass."""

    velocity: Vec2 | None
    threat: int | None  # track id of the contact that made it act (the nearest conflict)
    t_c: float  # time to collision of v_pref with that contact (inf when none)


def _finite(name: str, *xs: float) -> None:
    if not all(isinstance(x, int | float) and math.isfinite(x) for x in xs):
        raise ValueError(f"odcas: {name} is not finite")


def time_to_collision(p: Vec2, u: Vec2, r: float) -> float:
    """When a point at relative position `p` seen from us, closing at relative velocity `u` (our velocity
    relative to it), first comes within `r` of us; inf if never; 0 if it is already within `r` and closing."""
    pp = p[0] * p[0] + p[1] * p[1]
    pu = p[0] * u[0] + p[1] * u[1]
    if pp <= r * r:
        return 0.0 if pu > 0.0 else math.inf  # inside: only closing counts as a collision
    uu = u[0] * u[0] + u[1] * u[1]
    if uu < 1e-12 or pu <= 0.0:
        return math.inf
    disc = pu * pu - uu * (pp - r * r)
    if disc < 0.0:
        return math.inf
    return (pu - math.sqrt(disc)) / uu


def candidates(v_pref: Vec2, v_max: float) -> list[Vec2]:
    out = [v_pref, (0.0, 0.0)]
    for s in SPEEDS:
        for k in range(HEADINGS):
            a = 2.0 * math.pi * k / HEADINGS
            out.append((s * v_max * math.cos(a), s * v_max * math.sin(a)))
    return out


def avoid(own_vel: Vec3, v_pref: Vec2, contacts: Sequence[Contact], v_max: float,
          r_prot: float = R_PROT_M, tau_h: float = TAU_H_S, v_band: float = V_BAND_M) -> Avoidance:
    """The reactive layer's decision for this setpoint (see the module docstring)."""
    _finite("own velocity", *own_vel)
    _finite("preferred velocity", *v_pref)
    _finite("v_max", v_max)
    near: list[tuple[Vec2, Vec2, int]] = []
    for c in contacts:
        _finite(f"contact {c.track}", *c.rel_pos, *c.vel)
        if abs(c.rel_pos[2]) <= v_band:
            near.append(((c.rel_pos[0], c.rel_pos[1]), (c.vel[0], c.vel[1]), c.track))
    if not near:
        return Avoidance(None, None, math.inf)
    threat, t_pref = None, math.inf
    for p, vj, track in near:  # does the planner's velocity conflict? (plain VO: the contact keeps its course)
        u = (v_pref[0] - vj[0], v_pref[1] - vj[1])
        d = math.hypot(*p)
        if d <= r_prot:  # already inside: a conflict only if closing faster than the velocity noise
            t = 0.0 if (p[0] * u[0] + p[1] * u[1]) / max(d, 1e-6) > CLOSING_MIN_MS else math.inf
        else:
            t = time_to_collision(p, u, r_prot)
        if t < t_pref:
            threat, t_pref = track, t
    if t_pref > tau_h:
        return Avoidance(None, None, math.inf)
    sp = math.hypot(*v_pref)
    best, best_cost = v_pref, math.inf
    for v in candidates(v_pref, v_max):
        cost = math.hypot(v[0] - v_pref[0], v[1] - v_pref[1])
        if sp > 1e-6:
            left = (v[0] * v_pref[1] - v[1] * v_pref[0]) / sp  # > 0: v points left of v_pref (NED: east is right)
            cost += W_RIGHT * max(0.0, left)
        for p, vj, _ in near:
            d = math.hypot(*p)
            if d <= r_prot:
                closing = (p[0] * (v[0] - vj[0]) + p[1] * (v[1] - vj[1])) / max(d, 1e-6)
                cost += W_IN * max(0.0, closing + V_EXIT_MS)
            else:
                t_c = time_to_collision(p, (v[0] - vj[0], v[1] - vj[1]), r_prot)
                if t_c <= tau_h:
                    cost += W_TIME / max(t_c, 1e-3)
        if cost < best_cost:
            best, best_cost = v, cost
    return Avoidance(best, threat, t_pref)


@dataclass(frozen=True)
class OdcasParams:
    """`[odcas]` of a scenario (docs/operations.md). `reactive` switches this layer on, `strategic` the
    planner's deconfliction (`companion.separation`): both on is the paper's design; each alone is there
    to show the FTA's AND gate (docs/scenarios.md)."""

    reactive: bool = False
    strategic: bool = True
    r_prot_m: float = R_PROT_M
    tau_h_s: float = TAU_H_S
    v_max: float = V_CRUISE_MS  # m/s, the fastest avoiding velocity the layer commands (its candidates' outer ring)
    k_pos: float = 1.0  # 1/s: the planner's position setpoint read as a velocity, k_pos per metre off
    v_pref_max: float = V_CRUISE_MS  # m/s, the speed envelope: the layer flies the planner's setpoints at most this fast
    v_enc: float = V_ENC_MS  # m/s, the speed while a contact's track is predicted to come within r_prot
    tau_enc_s: float = TAU_ENC_S  # that prediction's horizon
    max_scan_age_s: float = 0.5  # a picture older than this is no picture (the sensor stopped)


class ReactiveLayer:
    """The layer's state between setpoints: the last picture, whether it is acting, on what. Pure: the
    caller passes `now` and the inputs, and gets the velocity setpoint and events back."""

    FIGURES = ("activations", "setpoints", "bad_contacts", "tau_od_s")  # what figures() reports

    def __init__(self, params: OdcasParams) -> None:
        self.p = params
        self.contacts: list[Contact] = []
        self.scan_t = -math.inf
        self.threat: int | None = None
        self.activations = 0
        self.setpoints = 0  # avoiding setpoints sent
        self.bad_contacts = 0  # non-finite contacts refused
        self.tau_od_s: list[float] = []  # per activation: first conflicting scan -> first avoiding setpoint
        self._holding = False  # holding on an undecidable picture (said once, not every step)
        self.slowed: int | None = None  # the contact the layer is slowed for (V_ENC_MS), if any
        self.encounters = 0  # slow-downs to V_ENC_MS
        self._slow_t = -math.inf  # when the last picture showed an encounter
        self._act_t = -math.inf  # when the last picture showed a conflict
        self._act_v: Vec2 = (0.0, 0.0)  # the avoiding velocity then


    def figures(self) -> dict[str, Any]:
        """The layer's end figures (summary.json `odcas` per agent, with the sensor's scans and detections):
        activations, avoiding setpoints, refused contacts, τ_OD per activation."""
        return {"activations": self.activations, "setpoints": self.setpoints, "bad_contacts": self.bad_contacts,
                "tau_od_s": list(self.tau_od_s)}
    def _encounter(self, v_pref: Vec2, contacts: Sequence[Contact]) -> int | None:
        """The nearest contact in the vertical band whose straight-line track (against v_pref at the full
        envelope speed, so slowing down does not switch the test off) comes within r_prot in tau_enc_s."""
        best, best_d = None, math.inf
        for c in contacts:
            if abs(c.rel_pos[2]) > V_BAND_M:
                continue
            p, u = (c.rel_pos[0], c.rel_pos[1]), (v_pref[0] - c.vel[0], v_pref[1] - c.vel[1])
            d = math.hypot(*p)
            inside = d <= self.p.r_prot_m and (p[0] * u[0] + p[1] * u[1]) / max(d, 1e-6) > CLOSING_MIN_MS
            if (inside or time_to_collision(p, u, self.p.r_prot_m) <= self.p.tau_enc_s) and d < best_d:
                best, best_d = c.track, d
        return best

    def sense(self, scan_t: float, contacts: Sequence[Contact]) -> None:
        self.scan_t, self.contacts = scan_t, list(contacts)

    def step(self, now: float, pos: Vec3, vel: Vec3, sp: Vec3) -> tuple[Vec3, list[tuple[str, dict]]]:
        """`pos`, `sp`: own position and the planner's setpoint (n, e, altitude up); `vel` own velocity
        (n, e, down). Returns (velocity setpoint n, e, down, events): the planner's setpoint flown within the
        speed envelope, slowed in an encounter, or the avoiding velocity while the layer acts."""
        events: list[tuple[str, dict]] = []
        picture = self.contacts if now - self.scan_t <= self.p.max_scan_age_s else []
        good = []
        for c in picture:
            try:
                _finite("contact", *c.rel_pos, *c.vel)
                good.append(c)
            except ValueError:
                self.bad_contacts += 1
        dn, de = sp[0] - pos[0], sp[1] - pos[1]
        dist = math.hypot(dn, de)
        speed = min(self.p.v_pref_max, self.p.k_pos * dist)  # the speed envelope (V_CRUISE_MS)
        f = speed / dist if dist > 1e-6 else 0.0
        slow = self._encounter((dn * f, de * f), good) if len(good) == len(picture) else None
        if slow is not None:
            self._slow_t = now
        elif now - self._slow_t < SLOW_HOLD_S:
            slow = self.slowed
        if slow is not None and speed > self.p.v_enc:
            f = self.p.v_enc / dist  # a contact's track comes within r_prot: close at encounter speed
        if slow != self.slowed:
            if slow is not None and self.slowed is None:
                self.encounters += 1
                events.append(("odcas_slow", {"track": slow, "v_mps": self.p.v_enc}))
            self.slowed = slow
        v_pref = (dn * f, de * f)
        vd = max(-2.0, min(2.0, -(sp[2] - pos[2]) * self.p.k_pos))
        if len(good) < len(picture):  # an undecidable picture: stop and hold, do not guess
            if not self._holding:
                events.append(("odcas_bad_contact", {"refused": len(picture) - len(good)}))
            self._holding = True
            return (0.0, 0.0, vd), events
        self._holding = False
        a = avoid(vel, v_pref, good, self.p.v_max, self.p.r_prot_m, self.p.tau_h_s)
        if a.velocity is None and self.threat is not None and now - self._act_t < HOLD_S:
            self.setpoints += 1
            return (self._act_v[0], self._act_v[1], vd), events
        if a.velocity is None:
            if self.threat is not None:
                events.append(("odcas_end", {"threat": self.threat}))
                self.threat = None
            return (v_pref[0], v_pref[1], vd), events
        if self.threat is None:
            self.activations += 1
            tau = now - self.scan_t
            self.tau_od_s.append(tau)
            events.append(("odcas", {"threat": a.threat, "t_c_s": round(a.t_c, 3), "tau_od_s": round(tau, 3)}))
        self.threat, self._act_t, self._act_v = a.threat, now, a.velocity
        self.setpoints += 1
        return (a.velocity[0], a.velocity[1], vd), events
