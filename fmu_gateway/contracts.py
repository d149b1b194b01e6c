"""Safety contracts C_prop, C_nav, C_comm and the SCM watchdog (paper §III-C, §IV-A). PURE.

Mechanism and policy apart (PX4 commander failsafe style): each contract is a function
``(now, report, state, params) -> (state, actions)`` stating which actions its guarantee G demands;
`_impose` is the one place that decides how actions combine and latch:

- `Action` is ordered; among the flight-mode actions (HOLD < RTB < LAND) the most severe wins.
- The constraint actions (ENFORCE_SAFE_ENVELOPE, DEGRADED_ALLOCATION) add up: an RTB with a failed
  motor keeps the hex-to-quad allocation and the speed cap.
- Everything latches: RTB and LAND are never withdrawn by the FMU and nothing the SCM sends can undo
  them (the gateway refuses SCM mode changes meanwhile). The only exception is the SCM watchdog's
  HOLD, which is released if the SCM comes back within SCM_GRACE_S (a restarted companion); after
  the grace the HOLD becomes a latched RTB.

Policy table (which row demands what):

| health fault                               | actions                                   |
|--------------------------------------------|-------------------------------------------|
| RPM_MISMATCH (one motor, or an opposite pair)| ENFORCE_SAFE_ENVELOPE + DEGRADED_ALLOCATION |
| RPM_MISMATCH (two motors not opposite)     | ENFORCE_SAFE_ENVELOPE + LAND              |
| ROTOR_DIVERGENCE (as RPM_MISMATCH, with the rotor its direction names; none named) | ... + LAND |
| FC_OUTPUT (CMD/MON)                        | ENFORCE_SAFE_ENVELOPE + SWITCH_FC + LAND  |
| MOTOR_STUCK_ON (above its command, or masked and still turning) | ENFORCE_SAFE_ENVELOPE + CUT_ESC + LAND |
| V_CRIT, STALE_BATTERY                      | ENFORCE_SAFE_ENVELOPE + RTB               |
| V_CRIT tripping during an RTB (§IV-C)      | ENFORCE_SAFE_ENVELOPE + LAND              |
| SOC_MISMATCH (FHA F5)                      | ENFORCE_SAFE_ENVELOPE + RTB (V_CRIT later: LAND) |
| STALE_MOTORS, STALE_FCS, FCS_FAULT         | ENFORCE_SAFE_ENVELOPE + LAND              |
| HDOP, GNSS_FIX, STALE_GNSS  (C_nav)        | LAND                                      |
| NAV_INCONSISTENT: no consistent GNSS channel (C_nav) | LAND                            |
| GNSS_CHANNEL: one channel lost (sigma_nav DEGRADED) | none: flies on the other receiver  |
| HB_TIMEOUT, SNR, STALE_LINK (C_comm)       | RTB                                       |
| GEOFENCE within FMU_GF_MARGIN / outside (C_fence) | RTB / LAND                         |
| SCM heartbeat > TAU_TIMEOUT (watchdog)     | HOLD, then RTB after SCM_GRACE_S          |
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from fmu_gateway.health import HealthReport
from fmu_gateway.params import FmuParams
from swarm_proto.faults import Cause, motor_cause, motor_of, motors_beyond_quad_cause
from swarm_proto.health import Fault
from swarm_proto.supervision import Action, Supervision


def opposite_motor(motor: int) -> int:
    """Rotor i sits at 30° + 60°·(i-1) (sim_bridge.control): the opposite one is 3 positions on."""
    return (motor - 1 + 3) % 6 + 1


def motor_mask(motors: frozenset[int] | set[int]) -> int:
    return sum(1 << (m - 1) for m in motors)


@dataclass(frozen=True)
class ContractState:
    supervision: Supervision = Supervision()
    latched_mode: Action = Action.NONE  # RTB/LAND once demanded
    hold: bool = False  # the SCM watchdog's (releasable) HOLD
    scm_seen: bool = False
    scm_lost_at: float | None = None
    causes: dict[str, str] = field(default_factory=dict)  # action name -> why (first cause)


@dataclass(frozen=True)
class Demand:
    action: Action
    cause: str


def _satisfied(sup: Supervision, latched: Action, d: Demand, params: FmuParams) -> bool:
    if d.action is Action.ENFORCE_SAFE_ENVELOPE:
        return sup.envelope and sup.v_safe <= params.V_SAFE
    if d.action is Action.DEGRADED_ALLOCATION:
        m = _mask_from_cause(d.cause)
        return sup.allocation and sup.motor_mask & m == m
    if d.action in (Action.RTB, Action.LAND):
        return latched >= d.action
    if d.action is Action.SWITCH_FC:
        return sup.fc_backup
    if d.action is Action.CUT_ESC:
        m = _mask_from_cause(d.cause)
        return sup.esc_cut & m == m
    return True


def _impose(state: ContractState, demands: list[Demand], params: FmuParams) -> tuple[ContractState, list[Demand]]:
    """Merge demands into the latched supervision; return the demands that changed something."""
    sup, latched, hold = state.supervision, state.latched_mode, state.hold
    todo = [d for d in demands if not _satisfied(sup, latched, d, params)]
    mode = max(latched, Action.HOLD if hold else Action.NONE)
    if not todo and sup.mode == mode and sup.rtb_alt == params.RTB_ALT:
        return state, []  # the every-tick case: nothing new, no allocation
    causes = dict(state.causes)
    for d in todo:
        if d.action is Action.ENFORCE_SAFE_ENVELOPE:
            v = params.V_SAFE if not sup.envelope else min(sup.v_safe, params.V_SAFE)
            sup = replace(sup, envelope=True, v_safe=v)
        elif d.action is Action.DEGRADED_ALLOCATION:
            sup = replace(sup, allocation=True, motor_mask=sup.motor_mask | _mask_from_cause(d.cause))
        elif d.action in (Action.RTB, Action.LAND):
            latched = max(latched, d.action)
        elif d.action is Action.SWITCH_FC:
            sup = replace(sup, fc_backup=True)
        elif d.action is Action.CUT_ESC:
            sup = replace(sup, esc_cut=sup.esc_cut | _mask_from_cause(d.cause))
        causes.setdefault(d.action.name, d.cause)
    mode = max(latched, Action.HOLD if hold else Action.NONE)
    sup = replace(sup, mode=mode, rtb_alt=params.RTB_ALT)
    return replace(state, supervision=sup, latched_mode=latched, causes=causes), todo


def _mask_from_cause(cause: str) -> int:
    # DEGRADED_ALLOCATION causes are "motor:<n>" so the mask travels with the demand.
    motor = motor_of(cause)
    return 0 if motor is None else 1 << (motor - 1)


def C_prop(  # noqa: N802
    now: float, report: HealthReport, state: ContractState, params: FmuParams, returning: bool = False
) -> tuple[ContractState, list[Demand]]:
    """Propulsion: sigma_prop DEGRADED ⇒ ||v_cmd|| ≤ v_safe (+ allocation / RTB / LAND by cause).

    `returning`: the flight core reports AUTO_RTL (an RTB of the swarm or the SCM, or one this FMU latched).
    A low battery found during an RTB ends it in a landing (paper §IV-C): V_CRIT demands LAND instead of
    RTB when it trips while the agent is already returning for another reason."""
    f = int(report.faults)  # plain ints: IntFlag arithmetic costs ~1 us an operation, every tick after a fault
    if not f:
        return _impose(state, [], params)
    demands: list[Demand] = []
    if f & _PROP_ROWS:  # sigma_prop DEGRADED from a latched fault (not from a module still booting)
        demands.append(Demand(Action.ENFORCE_SAFE_ENVELOPE, _first(f, _PROP_ROWS)))
    if f & _ROTOR_ROWS:
        failed = sorted(report.failed_motors)
        if report.unisolated:
            demands.append(Demand(Action.LAND, Cause.ROTOR_UNISOLATED))
        elif len(failed) == 1 or (len(failed) == 2 and opposite_motor(failed[0]) == failed[1]):
            demands.append(Demand(Action.DEGRADED_ALLOCATION, motor_cause(failed[0])))
        else:
            demands.append(Demand(Action.LAND, motors_beyond_quad_cause(failed)))
    if f & _SOC and not f & _BATTERY_ROWS:
        demands.append(Demand(Action.RTB, "SOC_MISMATCH"))  # the endurance the mission was planned on is unknown
    if f & _BATTERY_ROWS:
        cause = _first(f, _BATTERY_ROWS)
        rtb_before = (returning or state.latched_mode is Action.RTB) and state.causes.get("RTB") not in BATTERY_CAUSES
        if int(report.new) & _V_CRIT and rtb_before:
            demands.append(Demand(Action.LAND, "V_CRIT during RTB"))
        else:
            demands.append(Demand(Action.RTB, cause))
    if f & _FC_OUTPUT:  # RTB or LAND through the failed computer would be flown by its failed output
        demands.append(Demand(Action.SWITCH_FC, "FC_OUTPUT"))
        demands.append(Demand(Action.LAND, "FC_OUTPUT: flight core down to one computer"))
    if f & _STUCK:  # the rotor keeps turning: without its supply it is a motor-off
        for m in sorted(report.stuck_motors):
            demands.append(Demand(Action.CUT_ESC, motor_cause(m)))
        demands.append(Demand(Action.LAND, "MOTOR_STUCK_ON: second fault on the propulsion"))
    if f & _LAND_ROWS:
        demands.append(Demand(Action.LAND, _first(f, _LAND_ROWS)))
    return _impose(state, demands, params)


def C_nav(now: float, report: HealthReport, state: ContractState, params: FmuParams) -> tuple[ContractState, list[Demand]]:  # noqa: N802
    """Navigation: HDOP > HDOP_MAX (or no 3D fix, or GNSS silent), or no consistent GNSS channel left
    (NAV_INCONSISTENT) ⇒ sigma_nav FAILED ∧ Mode ← LAND. One channel lost (GNSS_CHANNEL) degrades sigma_nav
    and demands nothing: the vehicle keeps flying on the other receiver."""
    f = int(report.faults)
    if not f:
        return _impose(state, [], params)
    demands = [Demand(Action.LAND, _first(f, _NAV_ROWS))] if f & _NAV_ROWS else []
    return _impose(state, demands, params)


def C_comm(now: float, report: HealthReport, state: ContractState, params: FmuParams) -> tuple[ContractState, list[Demand]]:  # noqa: N802
    """Communication: heartbeat timeout ∨ SNR < SNR_MIN ⇒ sigma_comm FAILED ∧ Mode ← RTB."""
    f = int(report.faults)
    if not f:
        return _impose(state, [], params)
    demands = [Demand(Action.RTB, _first(f, _COMM_ROWS))] if f & _COMM_ROWS else []
    return _impose(state, demands, params)


def C_fence(now: float, report: HealthReport, state: ContractState, params: FmuParams) -> tuple[ContractState, list[Demand]]:  # noqa: N802
    """Geofence containment (H-01, Table VII "Flight Core enforces geofencing limits"): the NAV solution
    within FMU_GF_MARGIN of the edge ⇒ Mode ← RTB; already beyond the edge ⇒ Mode ← LAND (the way home
    from outside is not known to be clear)."""
    if not int(report.faults) & _GEOFENCE:
        return _impose(state, [], params)
    if report.fence_outside:
        return _impose(state, [Demand(Action.LAND, "GEOFENCE: outside the fence")], params)
    return _impose(state, [Demand(Action.RTB, "GEOFENCE: within the margin of the edge")], params)


def scm_watchdog(
    now: float, t_last_scm_hb: float | None, state: ContractState, params: FmuParams
) -> tuple[ContractState, list[Demand]]:
    """SCM crash or freeze: heartbeat silent > TAU_TIMEOUT ⇒ HOLD; still silent SCM_GRACE_S later ⇒ RTB.

    Armed by the first heartbeat (an SCM that has not booted yet is not a lost one)."""
    if t_last_scm_hb is None:
        return state, []
    if not state.scm_seen:
        state = replace(state, scm_seen=True)
    silent = now - t_last_scm_hb > params.TAU_TIMEOUT
    demands: list[Demand] = []
    if not silent:
        if state.hold:  # came back within the grace: release the HOLD, keep anything latched
            state = replace(state, hold=False, scm_lost_at=None)
            demands.append(Demand(Action.NONE, Cause.SCM_HEARTBEAT_RESUMED))
            state, _ = _impose(state, [], params)
        return state, demands
    lost_at = state.scm_lost_at if state.scm_lost_at is not None else t_last_scm_hb + params.TAU_TIMEOUT
    state = replace(state, scm_lost_at=lost_at)
    if now - lost_at >= params.SCM_GRACE_S:
        state = replace(state, hold=False)
        return _impose(state, [Demand(Action.RTB, Cause.SCM_LOST)], params)
    if not state.hold and state.latched_mode is Action.NONE:
        state = replace(state, hold=True)
        demands.append(Demand(Action.HOLD, Cause.SCM_HEARTBEAT_TIMEOUT))
        state, _ = _impose(state, [], params)
        state = replace(state, causes={**state.causes, "HOLD": Cause.SCM_HEARTBEAT_TIMEOUT})
    return state, demands


def evaluate_contracts(
    now: float, report: HealthReport, t_last_scm_hb: float | None, state: ContractState, params: FmuParams,
    returning: bool = False,
) -> tuple[ContractState, list[Demand]]:
    """All contracts in a fixed order; returns the new state and every demand that changed it.
    `returning`: the flight core reports AUTO_RTL (see C_prop)."""
    changed: list[Demand] = []
    if report.faults:  # with no fault the three contracts demand nothing (their own first line)
        state, c = C_prop(now, report, state, params, returning)
        changed += c
        for contract in (C_nav, C_comm, C_fence):
            state, c = contract(now, report, state, params)
            changed += c
    state, c = scm_watchdog(now, t_last_scm_hb, state, params)
    return state, changed + c


BATTERY_CAUSES = ("V_CRIT", "STALE_BATTERY")  # an RTB the low pack itself demanded
PROP_ROWS = (
    Fault.RPM_MISMATCH | Fault.ROTOR_DIVERGENCE | Fault.FC_OUTPUT | Fault.MOTOR_STUCK_ON | Fault.SOC_MISMATCH | Fault.V_CRIT | Fault.STALE_MOTORS | Fault.STALE_BATTERY | Fault.STALE_FCS | Fault.FCS_FAULT
)


# The rows as plain ints for the every-tick path; the Fault names stay at the API edge (`_first`).
_PROP_ROWS = int(PROP_ROWS)
_ROTOR_ROWS = int(Fault.RPM_MISMATCH | Fault.ROTOR_DIVERGENCE)
_BATTERY_ROWS = int(Fault.V_CRIT | Fault.STALE_BATTERY)
_LAND_ROWS = int(Fault.STALE_MOTORS | Fault.STALE_FCS | Fault.FCS_FAULT)
_NAV_ROWS = int(Fault.HDOP | Fault.GNSS_FIX | Fault.STALE_GNSS | Fault.NAV_INCONSISTENT)
_COMM_ROWS = int(Fault.HB_TIMEOUT | Fault.SNR | Fault.STALE_LINK)
_SOC, _V_CRIT, _FC_OUTPUT = int(Fault.SOC_MISMATCH), int(Fault.V_CRIT), int(Fault.FC_OUTPUT)
_STUCK, _GEOFENCE = int(Fault.MOTOR_STUCK_ON), int(Fault.GEOFENCE)
_ROW_NAMES = tuple((int(row), str(row.name)) for row in Fault if row)  # in bit order


def _first(faults: Fault | int, rows: Fault | int) -> str:
    """Name of the lowest set bit of faults ∩ rows (a stable cause label)."""
    hit = int(faults) & int(rows)
    if hit:
        for bit, name in _ROW_NAMES:
            if hit & bit:
                return name
    return ""
