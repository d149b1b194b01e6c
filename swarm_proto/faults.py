"""The fault and cause vocabulary shared by the scenario, the world and the FMU.

- `SwarmFaultKind`: faults the world injects itself (the vehicle's own are `sim_bridge.api.FaultKind`);
  a scenario file's `kind` is one of the two.
- `Cause`: why the FMU imposed an action, as written in the `cause` field of an `enforcement` event.
  A cause is one of: a `Cause` member, a fault row name of `fmu_gateway.health.Fault` ("V_CRIT",
  "HB_TIMEOUT", ...), or a motor cause "motor:<n>" (`motor_cause`, parsed by `motor_of`).

Members are `StrEnum`s, so the text on disk (events.jsonl, summaries) is unchanged.
"""

from __future__ import annotations

import enum
import numbers

MOTORS = 6  # the hexacopter's rotors, numbered 1..6
MOTOR_PREFIX = "motor:"


class SwarmFaultKind(enum.StrEnum):
    AGENT_LOSS = "agent_loss"  # the whole agent goes silent (power loss): no mesh, no telemetry
    SCM_CRASH = "scm_crash"  # companion process killed (SIGKILL-like): its heartbeat stops
    SCM_FREEZE = "scm_freeze"  # companion deadlocks: alive but sends nothing new
    SCM_ROGUE_SETPOINT = "scm_rogue_setpoint"  # companion sends setpoints at `magnitude` m/s toward outside the geofence
    FORGED_HEALTH = "forged_health"  # an attacker broadcasts a health vector for `agent` without the swarm key
    FORGED_BID = "forged_bid"  # an attacker injects auction bids without the swarm key
    REPLAY = "replay"  # an attacker replays captured signed mesh frames
    # The companion itself hostile, holding its own keys (issue 8): it must not get past the FMU or the mesh.
    LYING_COMPANION = "lying_companion"  # `agent`'s SCM claims NOMINAL and withholds its FMU's attestation; it
    #                                      also speaks in agent `instance`'s name (A = 1; 0: the next agent)
    COMPANION_BREAKOUT = "companion_breakout"  # `agent`'s SCM sends the commands Lock and Filter must deny (NaN
    #                    reposition, 400 m mission item, flight termination, parameter writes, failure injection)
    MESH_HIJACK = "mesh_hijack"  # an insider with the swarm key: frames signed a day ahead and at the largest
    #                              timestamp, and unsigned frames claiming `agent`'s sysid
    # OD&CAS encounters (issue 13): what the strategic layer (mesh-fed) cannot see through, the reactive must.
    LYING_POSITION = "lying_position"  # `agent`'s SCM reports its position `magnitude` m off towards instance x
    #                                    10 deg (0..35) in its SWARM_AGENT_STATE; it flies where it really is
    MESH_LOSS = "mesh_loss"  # `agent`'s mesh radio loses `magnitude` (0..1) of its frames both ways for
    #                          `duration_s` (then restored); the vehicle's radio, and so sigma_comm, untouched


class Cause(enum.StrEnum):
    """The fixed causes of the FMU's contracts (fmu_gateway.contracts)."""

    SCM_HEARTBEAT_TIMEOUT = "scm heartbeat timeout"  # HOLD: the companion's heartbeat silent > τ_timeout
    SCM_HEARTBEAT_RESUMED = "scm heartbeat resumed"  # the HOLD released within the grace
    SCM_LOST = "scm lost"  # RTB: still silent SCM_GRACE_S later
    ROTOR_UNISOLATED = "rotor divergence fits no single rotor"  # LAND: no single rotor explains it


def motor_cause(motor: int) -> str:
    """The cause of a DEGRADED_ALLOCATION for rotor `motor` (1..6): "motor:<n>"."""
    if isinstance(motor, bool) or not (isinstance(motor, numbers.Integral) and 1 <= motor <= MOTORS):
        raise ValueError(f"motor must be 1..{MOTORS}, got {motor!r}")
    return f"{MOTOR_PREFIX}{int(motor)}"


def motor_of(cause: str) -> int | None:
    """The rotor a motor cause names, None for any other text (fail closed: "motor:x", "motor:0", "motor:7"
    name no rotor)."""
    if not cause.startswith(MOTOR_PREFIX):
        return None
    digits = cause[len(MOTOR_PREFIX):]
    if not (digits.isascii() and digits.isdigit()):
        return None
    n = int(digits)
    return n if 1 <= n <= MOTORS else None


def motors_beyond_quad_cause(motors: list[int]) -> str:
    """The cause of a LAND because the failed rotors are more than hex-to-quad can absorb."""
    return f"motors {sorted(motors)}: beyond hex-to-quad"
