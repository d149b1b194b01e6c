"""The agent's mission FSM (paper Fig. 5): nominal flow and fault handling, as a pure step function.

`step(state, inp, params) -> FsmOutput` takes `now` and everything else as inputs and returns the new
state, the commands to send to the autopilot (through the FMU gateway) and the position setpoint to
stream this step. Nothing here touches a clock, a socket or a random generator.

Nominal flow: IDLE -> PREFLIGHT (arm) -> TAKEOFF (to the agent's corridor altitude) -> TRANSIT (offboard,
at the corridor altitude) -> SEARCH (sector sweep at the search altitude) or RELAY (hold the relay point at
the corridor altitude) -> RETURN (corridor altitude to above home) -> LAND -> LANDED.

Fault handling (driven by the health vector the FMU publishes, paper §IV-B): any change that matters in
a flying state goes through EXECUTE_CONTINGENCY, which picks the path:
- sigma_nav FAILED or sigma_prop FAILED: RTB impossible -> EMERGENCY_LAND where it is;
- sigma_comm FAILED, sigma_nav DEGRADED, the charge at BAT_CRIT_THR: RTB possible -> RETURN;
- the FMU imposes LAND (its C_prop/C_nav) -> EMERGENCY_LAND; it imposes RTB (C_comm, V_crit) -> RETURN,
  where the companion stops streaming setpoints while the autopilot is in AUTO_RTL/AUTO_LAND;
- sigma_prop DEGRADED: fail-operational -> hold, wait for the re-auction; a relay award -> TRANSIT to
  the relay point, anything else (or no award within `contingency_wait_s`) -> RETURN.
The charge at BAT_EMERGEN_THR during RETURN ends the mission with a controlled LAND where the agent is.

The charge these decisions take (FHA F5) is the state of charge the agent's FMU attests, never the vehicle's
gauge alone: `decision_charge` picks it from what the SCM knows (the attested SoC while current, then, past
SOC_GRACE_S, the lower of the last attested and the gauge; nothing known past it: return).

RTB deconfliction: every agent flies transit and return in its own altitude corridor
`rtb_base_alt_m + rtb_step_m * agent_id`, so two returning agents never share an altitude.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, replace

from companion.health import Health, Sigma

Point = tuple[float, float]


class State(enum.IntEnum):
    IDLE = 0
    PREFLIGHT = 1
    TAKEOFF = 2
    TRANSIT = 3
    SEARCH = 4
    RELAY = 5
    RETURN = 6
    LAND = 7
    LANDED = 8
    EXECUTE_CONTINGENCY = 9
    EMERGENCY_LAND = 10


class Role(enum.IntEnum):
    NONE = 0
    SEARCH = 1
    RELAY = 2


FLYING = {State.TAKEOFF, State.TRANSIT, State.SEARCH, State.RELAY, State.EXECUTE_CONTINGENCY}
MISSION = {State.TAKEOFF, State.TRANSIT, State.SEARCH, State.RELAY}

# Autopilot modes as the FSM sees them (names of sim_bridge.api.FlightMode).
MODE_OFFBOARD = "OFFBOARD"
MODES_HANDLED_ELSEWHERE = {"AUTO_RTL", "AUTO_LAND"}  # the FMU or a GCS is already bringing it down
# How long past its last current attestation (or, before a first one, past the SCM's start) the charge
# decisions keep the last attested charge before they fall back on the lower of it and the gauge.
SOC_GRACE_S = 2.0


@dataclass(frozen=True)
class FsmParams:
    search_alt_m: float = 20.0
    rtb_base_alt_m: float = 20.0
    rtb_step_m: float = 5.0
    arrive_m: float = 2.0  # horizontal distance that counts as "there"
    alt_tol_m: float = 1.5
    transit_m: float = 25.0  # a search goal farther than this is reached at corridor altitude
    cmd_retry_s: float = 1.0
    offboard_stream_s: float = 0.5  # setpoints streamed before OFFBOARD is requested
    # PX4's names (COM_LOW_BAT_ACT "return at critical level, land at emergency level"), fractions of the pack.
    # BAT_CRIT_THR is also the bid reserve (companion.auction.charge_allows): no task is taken that would
    # bring the charge under the level at which the agent turns home.
    bat_crit_thr: float = 0.25  # the charge left at which the agent returns
    bat_emergen_thr: float = 0.10  # the charge left during RETURN at which it lands where it is
    contingency_wait_s: float = 3.0  # how long a degraded agent waits for a relay award
    land_handover_alt_m: float = 4.0  # RETURN descends in offboard to here, then commands LAND

    def corridor_alt(self, agent_id: int) -> float:
        return self.rtb_base_alt_m + self.rtb_step_m * agent_id


@dataclass(frozen=True)
class FsmInput:
    now: float
    health: Health
    pos: tuple[float, float, float]  # swarm frame: north, east, altitude above origin (up)
    home: Point
    armed: bool = False
    landed: bool = True
    mode: str | None = None  # FlightMode name
    battery: float | None = None  # the charge decided on (0..1, `decision_charge`); None: none known yet
    battery_unknown: bool = False  # no charge known past SOC_GRACE_S: return (fail closed), never land on it
    start: bool = False
    role: Role = Role.NONE
    goal: Point | None = None  # next cell centre (SEARCH) or relay point (RELAY)
    mission_complete: bool = False
    cleared_epoch: int = 0  # epoch of the assignment `role` comes from
    streaming_since: float | None = None  # when the setpoint stream started (None = not streaming)
    imposed: str | None = None  # what the FMU imposes on the flight core: None, "HOLD", "RTB" or "LAND"


@dataclass(frozen=True)
class FsmState:
    agent_id: int
    state: State = State.IDLE
    since: float = 0.0
    reason: str = ""
    last_cmd: float = -math.inf
    fault_epoch: int = -1  # epoch current when a degradation was handled
    hold: tuple[float, float, float] | None = None  # latched hold/return-start point
    health: Health = Health()


@dataclass
class FsmOutput:
    state: FsmState
    commands: list[str] = field(default_factory=list)  # "arm", "takeoff", "offboard", "land"
    setpoint: tuple[float, float, float] | None = None  # swarm frame north, east, altitude up
    transitions: list[tuple[State, State, str]] = field(default_factory=list)
    takeoff_alt: float | None = None


def _go(out: FsmOutput, new: State, now: float, reason: str, **kw: object) -> None:
    old = out.state.state
    out.state = replace(out.state, state=new, since=now, reason=reason, last_cmd=-math.inf, **kw)  # type: ignore[arg-type]
    out.transitions.append((old, new, reason))


def _retry(out: FsmOutput, now: float, p: FsmParams, command: str) -> None:
    if now - out.state.last_cmd >= p.cmd_retry_s:
        out.commands.append(command)
        out.state = replace(out.state, last_cmd=now)


def _contingency(out: FsmOutput, inp: FsmInput, p: FsmParams) -> None:
    """Fault handling on a health change or low battery, from any flying state."""
    s, h, now = out.state, inp.health, inp.now
    if s.state not in FLYING and s.state not in (State.RETURN, State.LAND):
        return
    here = (inp.pos[0], inp.pos[1], inp.pos[2])
    if inp.imposed == "LAND" and s.state not in (State.EMERGENCY_LAND, State.LAND):
        _go(out, State.EXECUTE_CONTINGENCY, now, "FMU imposes LAND")
        _go(out, State.EMERGENCY_LAND, now, "FMU imposes LAND: RTB impossible")
        return
    if h.nav == Sigma.FAILED or h.prop == Sigma.FAILED:
        if s.state not in (State.EMERGENCY_LAND,):
            why = "nav FAILED" if h.nav == Sigma.FAILED else "prop FAILED"
            _go(out, State.EXECUTE_CONTINGENCY, now, why)
            _go(out, State.EMERGENCY_LAND, now, f"{why}: RTB impossible")
        return
    if s.state in (State.RETURN, State.LAND):
        return
    rtb_reason = ""
    if inp.imposed == "RTB":
        rtb_reason = "FMU imposes RTB"
    elif h.comm == Sigma.FAILED:
        rtb_reason = "comm FAILED"
    elif h.nav == Sigma.DEGRADED:
        rtb_reason = "nav DEGRADED"
    elif s.state in FLYING and (low := _low_charge(inp, p.bat_crit_thr)):
        rtb_reason = low
    if rtb_reason:
        _go(out, State.EXECUTE_CONTINGENCY, now, rtb_reason)
        _go(out, State.RETURN, now, f"{rtb_reason}: RTB possible", hold=here)
        return
    if h.prop == Sigma.DEGRADED and s.fault_epoch < 0 and s.state != State.EXECUTE_CONTINGENCY:
        _go(out, State.EXECUTE_CONTINGENCY, now, "prop DEGRADED", fault_epoch=inp.cleared_epoch, hold=here)


def _low_charge(inp: FsmInput, threshold: float) -> str:
    """Why the charge is at or under `threshold` ("" when it is not): a charge known to be there, one that
    cannot be a charge (non-finite, outside 0..1: fail closed), or none known past the grace."""
    b = inp.battery
    if b is None:
        return "charge unknown" if inp.battery_unknown else ""
    if not 0.0 <= b <= 1.0:  # NaN fails too
        return "charge unusable"
    return f"battery {b:.0%}" if b <= threshold else ""


def decision_charge(now: float, attested: float | None, last: tuple[float, float] | None, gauge: float | None,
                    since: float, grace_s: float = SOC_GRACE_S) -> tuple[float | None, bool]:
    """The charge (0..1) the FSM's battery decisions and the agent's reported battery take, and whether
    none is known past the grace: `(charge, unknown)`.

    `attested`: the FMU's attested state of charge, current (verified, within its max age) or None;
    `last`: (when, charge) of the last current one, None if there never was one; `gauge`: the vehicle's own
    gauge (SYS_STATUS), None if not heard; `since`: when the SCM started (the grace runs from it until a
    first attestation). Fail closed: the attested charge while current; within `grace_s` of the last
    current one, that one (a charge falls ~0.1 %/s in hover); past it, the lower of the last attested and
    the gauge (a stuck gauge then cannot raise it); nothing usable past it: unknown. A value outside 0..1
    (or NaN) is not a charge."""
    def ok(x: float | None) -> bool:
        return x is not None and 0.0 <= x <= 1.0

    if ok(attested):
        return attested, False
    last_soc = last[1] if last is not None and ok(last[1]) else None
    if now - (last[0] if last is not None else since) <= grace_s:
        return last_soc, False
    known = [x for x in (last_soc, gauge) if x is not None and ok(x)]
    return (min(known), False) if known else (None, True)


def _nominal(out: FsmOutput, inp: FsmInput, p: FsmParams) -> None:
    s, now = out.state, inp.now
    corridor = p.corridor_alt(s.agent_id)
    n, e, alt = inp.pos
    if s.state == State.IDLE:
        if inp.start:
            _go(out, State.PREFLIGHT, now, "mission start")
    elif s.state == State.PREFLIGHT:
        if inp.armed:
            _go(out, State.TAKEOFF, now, "armed")
        elif inp.health.worst != Sigma.FAILED:
            _retry(out, now, p, "arm")
    elif s.state == State.TAKEOFF:
        done = inp.mode == "AUTO_LOITER" and inp.armed and alt >= 1.5 and now - s.since > p.cmd_retry_s
        if alt >= corridor - p.alt_tol_m or done:
            # The autopilot may stop lower (takeoff altitude unknown to us): TRANSIT climbs the rest.
            _go(out, State.TRANSIT, now, "airborne")
        elif inp.mode != "AUTO_TAKEOFF" or now - s.last_cmd > 10 * p.cmd_retry_s:
            out.takeoff_alt = corridor
            _retry(out, now, p, "takeoff")
    elif s.state in (State.TRANSIT, State.SEARCH, State.RELAY):
        _mission_flow(out, inp, p, corridor)
    elif s.state == State.EXECUTE_CONTINGENCY:
        _degraded_flow(out, inp, p)
    elif s.state == State.RETURN:
        _return_flow(out, inp, p, corridor)
    elif s.state in (State.LAND, State.EMERGENCY_LAND):
        if inp.landed and not inp.armed:
            _go(out, State.LANDED, now, "on the ground, disarmed")
        elif inp.mode != "AUTO_LAND" and inp.imposed != "LAND":  # the FMU's own LAND needs no help
            _retry(out, now, p, "land")


def _mission_flow(out: FsmOutput, inp: FsmInput, p: FsmParams, corridor: float) -> None:
    s, now = out.state, inp.now
    n, e, alt = inp.pos
    if inp.goal is None or inp.role == Role.NONE:
        if inp.mission_complete:
            _go(out, State.RETURN, now, "mission complete", hold=(n, e, alt))
            return
        if s.hold is None:
            out.state = replace(s, hold=(n, e, corridor))
        hold = out.state.hold or (n, e, corridor)
        out.setpoint = (hold[0], hold[1], corridor)  # reserve: wait at the corridor altitude
        if s.state != State.TRANSIT:
            _go(out, State.TRANSIT, now, "no task: holding", hold=hold)
        return
    if s.hold is not None:
        out.state = replace(out.state, hold=None)
    dist = math.dist((n, e), inp.goal)
    if inp.role == Role.RELAY:
        if alt < corridor - p.alt_tol_m and dist > p.arrive_m:
            out.setpoint = (n, e, corridor)  # climb into the corridor first, then cross to the relay point
        else:
            out.setpoint = (inp.goal[0], inp.goal[1], corridor)
        if s.state != State.RELAY and dist <= p.arrive_m:
            _go(out, State.RELAY, now, "at relay point")
        elif s.state == State.SEARCH:
            _go(out, State.TRANSIT, now, "relay award")
        if inp.mission_complete:
            _go(out, State.RETURN, now, "mission complete", hold=(n, e, alt))
        return
    if s.state == State.SEARCH and dist <= p.transit_m:
        out.setpoint = (inp.goal[0], inp.goal[1], p.search_alt_m)
    elif s.state == State.SEARCH:
        _go(out, State.TRANSIT, now, "next sector far")
        out.setpoint = (n, e, corridor)
    elif abs(alt - corridor) > p.alt_tol_m and dist > p.arrive_m and s.state == State.TRANSIT and alt < corridor:
        out.setpoint = (n, e, corridor)  # climb back to the corridor before crossing others' sectors
    elif dist <= p.arrive_m or (s.state == State.TRANSIT and dist <= p.transit_m and alt <= p.search_alt_m + p.alt_tol_m):
        _go(out, State.SEARCH, now, "at sector")
        out.setpoint = (inp.goal[0], inp.goal[1], p.search_alt_m)
    else:
        out.setpoint = (inp.goal[0], inp.goal[1], corridor)


def _degraded_flow(out: FsmOutput, inp: FsmInput, p: FsmParams) -> None:
    s, now = out.state, inp.now
    hold = s.hold or inp.pos
    out.setpoint = hold
    if inp.mode in MODES_HANDLED_ELSEWHERE:
        _go(out, State.RETURN, now, f"degraded and {inp.mode}: the FMU brings it home", hold=hold)
    elif inp.cleared_epoch > s.fault_epoch and inp.role == Role.RELAY:
        _go(out, State.TRANSIT, now, "degraded: relay award (fail-operational)", hold=None)
    elif inp.cleared_epoch > s.fault_epoch or now - s.since >= p.contingency_wait_s:
        _go(out, State.RETURN, now, "degraded: no relay task, RTB", hold=hold)


def _return_flow(out: FsmOutput, inp: FsmInput, p: FsmParams, corridor: float) -> None:
    s, now = out.state, inp.now
    n, e, alt = inp.pos
    b = inp.battery
    if b is not None and 0.0 <= b <= p.bat_emergen_thr:  # only a charge known to be that low lands it here
        _go(out, State.LAND, now, f"battery {b:.0%} during RTB: land")
        return
    if inp.mode in MODES_HANDLED_ELSEWHERE:
        if inp.landed and not inp.armed:
            _go(out, State.LANDED, now, f"landed by {inp.mode}")
        return  # the FMU (mode lock) or a GCS is bringing it home: do not fight it
    start = s.hold or (n, e, alt)
    if abs(alt - corridor) > p.alt_tol_m and math.dist((n, e), inp.home) > p.arrive_m:
        out.setpoint = (start[0], start[1], corridor)  # first into the corridor, where we are
    elif math.dist((n, e), inp.home) > p.arrive_m:
        out.setpoint = (inp.home[0], inp.home[1], corridor)
    elif alt > p.land_handover_alt_m + p.alt_tol_m:
        # Descend under offboard control (where the swarm's separation rule still applies) and hand
        # over to the autopilot's LAND only near the ground.
        out.setpoint = (inp.home[0], inp.home[1], p.land_handover_alt_m)
    else:
        _go(out, State.LAND, now, "above home, low")


def step(state: FsmState, inp: FsmInput, params: FsmParams) -> FsmOutput:
    """One FSM step. Fault handling first (it pre-empts the nominal flow), then the nominal flow."""
    out = FsmOutput(state=state)
    if inp.health != state.health:
        out.state = replace(out.state, health=inp.health)
    _contingency(out, inp, params)
    _nominal(out, inp, params)
    s = out.state
    streaming = out.setpoint is not None
    if streaming and inp.mode != MODE_OFFBOARD and inp.mode not in MODES_HANDLED_ELSEWHERE:
        since = inp.streaming_since
        if since is not None and inp.now - since >= params.offboard_stream_s:
            _retry(out, inp.now, params, "offboard")
    if s.state in (State.LANDED, State.IDLE, State.PREFLIGHT):
        out.setpoint = None
    return out
