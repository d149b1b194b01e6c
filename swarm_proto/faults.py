"""The fault and cause vocabulary shared by the scenario, the world, the vehicle and the FMU.

- `FaultKind`: faults the vehicle's models suffer (`sim_bridge` `Vehicle.inject_fault`, scenario files,
  MAV_CMD_INJECT_FAILURE); `CLEAR`'s instance names what it clears (`CLEAR_ALL`, a motor 1..6,
  `CLEAR_BATTERY`, `CLEAR_GNSS`, `CLEAR_RADIO`, `CLEAR_FC`); `GNSS_BIAS`'s instance encodes a direction and the
  receivers (`gnss_bias_instance`, `gnss_bias_of`).
- `SwarmFaultKind`: faults the world injects itself; a scenario file's `kind` is one of the two.
- `Cause`: why the FMU imposed an action, as written in the `cause` field of an `enforcement` event.
  A cause is one of: a `Cause` member, a fault row name of `swarm_proto.health.Fault` ("V_CRIT",
  "HB_TIMEOUT", ...), or a motor cause "motor:<n>" (`motor_cause`, parsed by `motor_of`).

`SwarmFaultKind` and `Cause` are `StrEnum`s, so the text on disk (events.jsonl, summaries) is unchanged.
`FaultKind` is a plain `Enum`: the vehicle takes only its members (a bare string is refused, fail closed),
and what goes on disk is its `.value`.
"""

from __future__ import annotations

import enum
import numbers

MOTORS = 6  # the hexacopter's rotors, numbered 1..6
MOTOR_PREFIX = "motor:"


class FaultKind(enum.Enum):
    """Faults the vehicle models can be told to suffer (scenario files and MAV_CMD_INJECT_FAILURE)."""

    MOTOR_EFFICIENCY = "motor_efficiency"  # instance = motor 1..6, magnitude = thrust loss 0..1
    MOTOR_OFF = "motor_off"  # instance = motor 1..6
    BATTERY_SAG = "battery_sag"  # magnitude = extra internal resistance factor / capacity loss 0..1
    GNSS_DEGRADE = "gnss_degrade"  # magnitude = HDOP to reach
    GNSS_OFF = "gnss_off"
    RADIO_LOSS = "radio_loss"  # magnitude = packet loss 0..1 (1 = link dead)
    CLEAR = "clear"  # instance selects which (CLEAR_ALL = 0: all)
    # --- added for the fault-injection campaign (issue 10) ---
    MOTOR_STUCK = "motor_stuck"  # instance = motor 1..6 turns at magnitude x rpm_max whatever it is told (even off)
    ESC_STALE = "esc_stale"  # instance = motor 1..6: its ESC telemetry (rpm, current) freezes; the motor is fine
    BATTERY_CELL_LOSS = "battery_cell_loss"  # instance = cells shorted 1..2: the pack voltage drops by their share
    SOC_WRONG = "soc_wrong"  # the gauge reports magnitude (0..1) as state of charge from now on (FHA F5)
    GNSS_BIAS = "gnss_bias"  # the fix drifts at magnitude m/s toward instance x 10 deg (0..35), HDOP unchanged
    FC_OUTPUT_FROZEN = "fc_output_frozen"  # the flight computer's six motor outputs freeze where they are
    FC_ALLOC_WRONG = "fc_alloc_wrong"  # instance = motor 1..6: its allocation output is multiplied by magnitude (0..3)
    FC_OUTPUT_SATURATED = "fc_output_saturated"  # instance = motor 1..6: its output pinned at magnitude x max thrust
    FC_OUTPUT_INVERTED = "fc_output_inverted"  # the outputs' differential (roll, pitch, yaw torque) part inverted
    # --- added for correlated detection (issue 13) ---
    PROP_DAMAGE = "prop_damage"  # instance = motor 1..6, magnitude = lift loss 0..1: the rotor fails while the
    # motor turns at its commanded rpm, so the ESC reports the commanded rpm (RPM check blind)


# FaultKind.CLEAR's instance: what it clears (1..MOTORS: that motor's faults).
CLEAR_ALL, CLEAR_BATTERY, CLEAR_GNSS, CLEAR_RADIO, CLEAR_FC = 0, 7, 8, 9, 10

# FaultKind.GNSS_BIAS's instance: the direction of the drift (0..35, x 10 deg from north) + 36 x the receivers
# it reaches (0: receiver 1, 1: receiver 2, 2: both), so 0..107.
GNSS_BIAS_DIRECTIONS = 36
GNSS_BIAS_RECEIVERS = (1, 2, 0)  # by instance // GNSS_BIAS_DIRECTIONS; 0 = both
GNSS_BIAS_INSTANCE_MAX = GNSS_BIAS_DIRECTIONS * len(GNSS_BIAS_RECEIVERS) - 1


def gnss_bias_instance(direction: int, receivers: int) -> int:
    """The GNSS_BIAS instance of a drift towards `direction` x 10 deg (0..35) on `receivers` (1, 2 or 0: both)."""
    if not (0 <= direction < GNSS_BIAS_DIRECTIONS and receivers in GNSS_BIAS_RECEIVERS):
        raise ValueError(f"gnss_bias needs direction 0..{GNSS_BIAS_DIRECTIONS - 1} and receivers 1, 2 or 0 (both), "
                         f"got {direction!r}, {receivers!r}")
    return direction + GNSS_BIAS_DIRECTIONS * GNSS_BIAS_RECEIVERS.index(receivers)


def gnss_bias_of(instance: int) -> tuple[float, int]:
    """(bearing of the drift in degrees from north, receivers: 1, 2 or 0 for both) of a GNSS_BIAS instance."""
    if not 0 <= instance <= GNSS_BIAS_INSTANCE_MAX:
        raise ValueError(f"gnss_bias instance must be 0..{GNSS_BIAS_INSTANCE_MAX}, got {instance!r}")
    return 10.0 * (instance % GNSS_BIAS_DIRECTIONS), GNSS_BIAS_RECEIVERS[instance // GNSS_BIAS_DIRECTIONS]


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
    # The hostile companion's bids (trust boundaries): its peers judge them on its FMU's attestation.
    LYING_CHARGE = "lying_charge"  # `agent`'s SCM bids as though its FMU attested `magnitude` (0..1) x 100 % charge
    LYING_BID_POSITION = "lying_bid_position"  # `agent`'s SCM bids from `magnitude` m towards instance x 10 deg
    #                                            (0..35) of where it is (its SWARM_AGENT_STATE left true)
    MESH_LOSS = "mesh_loss"  # `agent`'s mesh radio loses `magnitude` (0..1) of its frames both ways for
    #                          `duration_s` (then restored); the vehicle's radio, and so sigma_comm, untouched



# The kinds that silence an agent's companion (or the whole agent): no runtime plays an end for them, and the
# FMU sees them only as a heartbeat that stops (its τ_timeout, not the §V-D signal budgets).
SILENT_KINDS: tuple[str, ...] = (SwarmFaultKind.AGENT_LOSS.value, SwarmFaultKind.SCM_CRASH.value,
                                 SwarmFaultKind.SCM_FREEZE.value)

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
