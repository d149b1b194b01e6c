"""Lock and Filter: the FMU as the only MAVLink path from the SCM (companion) to the autopilot.

    SCM --(MAVLink signed, key)--> LockFilterGateway --(MAVLink signed, ap_key)--> autopilot
        <------------------ telemetry, ACKs: re-signed under key --------------------

The SCM is DAL D and untrusted: it is treated as an attacker that holds its own link key. The gateway
FAILS CLOSED (paper §IV-A, Fig. 2 "Lock and Filter"):

- an explicit allow-list (`MESSAGE_CHECKS`, `COMMAND_RULES`, `ALLOWED_MODES`, `MISSION_NAV_CMDS`) of what
  the SCM may send for its role; everything else is DENIED, counted by rule and never forwarded:
  COMMAND_ACK MAV_RESULT_DENIED for commands, MISSION_ACK DENIED for mission items, and for every
  refusal a STATUSTEXT "FMU denied: <reason>";
- never from the SCM: flight termination, failure injection, reboot, parameter writes to any
  component (the FMU's own are served read-only), forced arm/disarm, disarm unless the autopilot
  reports the vehicle on the ground, and mode changes while the FMU imposes HOLD/RTB/LAND (only an
  escalation - LAND during RTB or HOLD, RTL during HOLD - gets through);
- every field of what is forwarded is validated: finite (NaN only where MAVLink defines it as
  "default / keep current", and then the *effective* value is what is checked), in range, in a
  supported frame, inside the polygon fence and the altitude band (the straight path from the current
  position too), speed capped (V_SAFE while sigma_prop is DEGRADED or the envelope is enforced,
  GW_V_MAX always), acceleration and yaw rate bounded; velocity setpoints must keep the vehicle inside
  the fence for GW_T_LOOKAHEAD;
- unsigned, badly signed, replayed, malformed and undecodable (not common dialect) frames are dropped
  and counted by the endpoints (sitl_core.mav);
- the FMU's parameters are served on its own component (FMU_COMPID = 25, MAV_COMP_ID_USER1) and are
  READ-ONLY from this link; PARAM_SET gets the unchanged value back plus a STATUSTEXT.

Keys (DESIGN §2: a key per trust boundary). The SCM <-> gateway hop is signed with `key`, the gateway
<-> autopilot hop with `ap_key`, and they must differ: the companion never holds a key the autopilot
accepts. Every frame is therefore re-signed on its way through: `resign_frame` keeps the header,
payload and CRC byte for byte (the SCM's or autopilot's ids and sequence number stay, so the replies
still find the SCM) and replaces only the 13-byte signature, on the gateway's signing link id
(GATEWAY_LINK_ID). A clamped setpoint is re-packed with only its velocity changed, then signed the same
way. `key=None, ap_key=None` (both) means unsigned links, for tests only.

The checks are pure functions of a `Context` (supervision, health vector, fence, what the telemetry says
of the vehicle) that return a `Verdict`; `LockFilterGateway` is the I/O around them.
"""

from __future__ import annotations

import hashlib
import math
import struct
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

from pymavlink.dialects.v20 import common as mavlink2

from fmu_gateway.geofence import Geofence
from fmu_gateway.health import Sigma
from fmu_gateway.params import FmuParams
from sitl_core.links import Link
from sitl_core.mav import MavEndpoint, Rejection, SendClock
from swarm_proto.geo import latlon_to_ne
from swarm_proto.health import HealthVector
from swarm_proto.supervision import MODE_ACTIONS, Action, Supervision

M = mavlink2
FMU_COMPID = M.MAV_COMP_ID_USER1
AUTOPILOT_COMPID = M.MAV_COMP_ID_AUTOPILOT1
GATEWAY_LINK_ID = 7
GW_V_MAX = 12.0  # m/s, PX4 MPC_XY_VEL_MAX default
GW_A_MAX = 5.0  # m/s², PX4 MPC_ACC_HOR_MAX default
GW_YAW_RATE_MAX = math.radians(200.0)  # rad/s, PX4 MC_YAWRATE_MAX default
GW_T_LOOKAHEAD = 2.0  # s a velocity setpoint must keep the vehicle inside the fence
POSE_MAX_AGE_S = 2.0  # telemetry older than this is "unknown" (TAU_TIMEOUT's scale; FMU link streams 2-10 Hz)
FORCE_DISARM_MAGIC = 21196
INT32_UNSET = 2**31 - 1  # COMMAND_INT x/y "not set" (the autopilot reads it as NaN)
MISSION_MAX_ITEMS = 1000
HOLD_MAX_S = 3600.0

_GLOBAL_AMSL = frozenset({M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT})
_GLOBAL_REL = frozenset({M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT})
_GLOBAL = _GLOBAL_AMSL | _GLOBAL_REL
_BODY = frozenset({M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_OFFSET_NED, M.MAV_FRAME_BODY_FRD})
LOCAL_POSITION_FRAMES = frozenset({M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_OFFSET_NED, M.MAV_FRAME_BODY_NED,
                                   M.MAV_FRAME_BODY_OFFSET_NED})
LOCAL_VELOCITY_FRAMES = LOCAL_POSITION_FRAMES | {M.MAV_FRAME_BODY_FRD}
_POS_BITS, _VEL_BITS, _ACC_BITS = 0b111, 0b111000, 0b111000000
_FORCE_BIT, _YAW_IGNORE, _YAW_RATE_IGNORE = 512, 1024, 2048


class SupervisionView(Protocol):
    """What the gateway needs from the monitor (SafetyMonitor satisfies it)."""

    @property
    def vector(self) -> HealthVector: ...

    @property
    def supervision(self) -> Supervision: ...


@dataclass(frozen=True)
class Verdict:
    action: str  # "forward" | "modify" | "reject"
    reason: str = ""
    rule: str = ""  # counter name of a refusal: denied_<rule>
    scale: float = 1.0  # "modify": multiply the setpoint's velocity by this (the clamp)


FORWARD = Verdict("forward")


# Why the gateway refuses an SCM frame: each is a counter denied_<rule> (security(), summary.json).
DENY_RULES = (
    "not_allowed",  # message type, command id or mode not on the allow-list
    "forbidden",  # never from the SCM: termination, failure injection, reboot, parameter/home changes...
    "source", "target",  # speaks for another component or system, or addresses one
    "mode",  # the FMU imposes HOLD/RTB/LAND and this is no escalation
    "geofence", "speed",  # outside the polygon / altitude band / path, or faster than allowed
    "nonfinite", "range", "frame",  # a field NaN/inf where a number is needed, out of range, unsupported frame
    "disarm", "force",  # disarm while (possibly) airborne; forced arm/disarm
    "param_set",  # any parameter write (FMU's: echoed unchanged)
    "mission",  # mission protocol: not the normal mission, an item outside an upload
    "unknown",  # the check needs what the telemetry has not told (home, position, default altitude)
    "undecodable",  # a well-formed, genuinely signed frame whose id is not in the common dialect
    "malformed",  # cannot be re-signed (not MAVLink 2, unknown flags)
)


def deny(rule: str, reason: str) -> Verdict:
    return Verdict("reject", reason, rule)


@dataclass
class Pose:
    """What the gateway knows of the vehicle from its telemetry (NaN / None: unknown or stale)."""

    north: float = math.nan
    east: float = math.nan
    down: float = math.nan
    yaw: float = math.nan
    home: tuple[float, float, float] | None = None  # lat, lon (deg), alt AMSL (m)
    landed: bool | None = None  # EXTENDED_SYS_STATE: on the ground
    armed: bool | None = None  # the autopilot's HEARTBEAT
    takeoff_alt: float = math.nan  # the autopilot's MIS_TAKEOFF_ALT: what a NaN takeoff altitude means

    @property
    def known(self) -> bool:
        return math.isfinite(self.north) and math.isfinite(self.east) and math.isfinite(self.down)


@dataclass(frozen=True)
class Context:
    """Everything a check may depend on; the checks are pure functions of it and the message."""

    sup: Supervision = field(default_factory=Supervision)
    vector: HealthVector = field(default_factory=HealthVector)
    fence: Geofence = field(default_factory=Geofence.square)
    pose: Pose = field(default_factory=Pose)
    v_safe: float = FmuParams().V_SAFE

    @property
    def v_max(self) -> float:
        return speed_limit(self.vector, self.sup, self.v_safe)


# ------------------------------------------------------------------------------ pure checks
def speed_limit(vector: HealthVector, sup: Supervision, v_safe: float) -> float:
    """V_SAFE while sigma_prop is DEGRADED or the FMU enforces the safe envelope, GW_V_MAX always."""
    if vector.prop >= Sigma.DEGRADED or sup.envelope:
        cap = min(v_safe, sup.v_safe) if sup.envelope and sup.v_safe > 0 else v_safe
        return min(GW_V_MAX, cap)
    return GW_V_MAX


def mode_locked(sup: Supervision) -> bool:
    """LAND or RTB imposed: what the HEARTBEAT and STATUSTEXT severity report as an emergency."""
    return sup.mode in (Action.LAND, Action.RTB)


def scm_locked(sup: Supervision) -> bool:
    """HOLD, RTB or LAND imposed: the SCM may not change what the vehicle does (only escalate)."""
    return sup.mode in MODE_ACTIONS


def lock_verdict(sup: Supervision, implies: Action = Action.NONE) -> Verdict | None:
    """A refusal while the FMU imposes a mode, unless what is asked is at least as severe (an escalation)."""
    if scm_locked(sup) and implies < sup.mode:
        return deny("mode", f"{sup.mode.name} enforced by FMU")
    return None


def check_source(src: tuple[int, int], sysid: int) -> Verdict | None:
    """The SCM speaks for itself only: not for another vehicle, the autopilot or the FMU."""
    if src[0] != sysid:
        return deny("source", f"source system {src[0]} is not {sysid}")
    if src[1] in (0, AUTOPILOT_COMPID, FMU_COMPID):
        return deny("source", f"source component {src[1]} is not the SCM")
    return None


def check_target(msg: Any, sysid: int) -> Verdict | None:
    tsys = getattr(msg, "target_system", None)
    if tsys is not None and tsys not in (0, sysid):
        return deny("target", f"target system {tsys}")
    tcomp = getattr(msg, "target_component", None)
    if tcomp is not None and tcomp not in (0, AUTOPILOT_COMPID):
        return deny("target", f"target component {tcomp}")
    return None


def _finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


def _is_int(x: float, lo: float, hi: float) -> bool:
    return math.isfinite(x) and x == int(x) and lo <= x <= hi


def _in_fence(ctx: Context, n: float, e: float, alt: float, what: str) -> Verdict | None:
    """The point inside the fence, and the straight path to it from where the vehicle is."""
    fence, pose = ctx.fence, ctx.pose
    if not fence.contains(n, e, alt):
        return deny("geofence", f"{what} outside geofence")
    if not fence.contains_segment_ne(pose.north, pose.east, n, e):
        return deny("geofence", f"{what}: path leaves geofence")
    return None


def _rel_alt(alt: float, frame: int | None, home: tuple[float, float, float]) -> float:
    """Altitude above home of a global altitude: relative frames as is, AMSL (and no frame) minus home."""
    return alt if frame in _GLOBAL_REL else alt - home[2]


def _latlon_ne(lat: float, lon: float, home: tuple[float, float, float]) -> tuple[float, float] | None:
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        return None
    return latlon_to_ne(home[0], home[1], lat, lon)


# ---------------------------------------------------------------- commands (COMMAND_LONG/_INT)
@dataclass(frozen=True)
class Command:
    """COMMAND_LONG / COMMAND_INT normalised as the autopilot reads them (sim_bridge Cmd.from_msg):
    COMMAND_INT x/y are degrees (x/1e7), INT32_MAX meaning "not set" (NaN); `frame` only for _INT."""

    command: int
    p: tuple[float, ...]  # param1..param7
    frame: int | None = None

    @classmethod
    def from_msg(cls, msg: Any) -> Command:
        if msg.get_type() == "COMMAND_INT":
            x = math.nan if msg.x == INT32_UNSET else msg.x / 1e7
            y = math.nan if msg.y == INT32_UNSET else msg.y / 1e7
            return cls(msg.command, (msg.param1, msg.param2, msg.param3, msg.param4, x, y, msg.z), msg.frame)
        return cls(msg.command, (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7))


def _arm(c: Command, ctx: Context) -> Verdict:
    p1, p2 = c.p[0], c.p[1]
    if p1 not in (0.0, 1.0):
        return deny("range", f"arm: param1 {p1:g} is not 0 or 1")
    if not (p2 == 0.0 or math.isnan(p2)):
        return deny("force", "forced arm/disarm")
    if p1 == 1.0:
        return lock_verdict(ctx.sup) or FORWARD
    if ctx.pose.landed is not True:  # unknown counts as airborne
        return deny("disarm", "disarm while airborne")
    return FORWARD


def _takeoff_alt_verdict(alt: float, ctx: Context, what: str) -> Verdict | None:
    if not math.isfinite(alt):
        return deny("unknown", f"{what}: default altitude unknown")
    if not ctx.fence.alt_min <= alt <= ctx.fence.alt_max:
        return deny("geofence", f"{what} alt {alt:.0f} m outside fence")
    return None


def _takeoff(c: Command, ctx: Context) -> Verdict:
    if v := lock_verdict(ctx.sup):
        return v
    if c.frame is not None and c.frame not in _GLOBAL_AMSL:  # the autopilot reads param7 as AMSL
        return deny("frame", f"takeoff: frame {c.frame} not supported")
    home = ctx.pose.home
    lat, lon, alt = c.p[4], c.p[5], c.p[6]
    if math.isnan(lat) != math.isnan(lon):
        return deny("nonfinite", "takeoff: lat/lon half set")
    if not math.isnan(lat):
        if home is None:
            return deny("unknown", "takeoff: home unknown")
        ne = _latlon_ne(lat, lon, home)
        if ne is None or not ctx.fence.contains_ne(*ne):
            return deny("geofence", "takeoff position outside geofence")
    if math.isnan(alt):  # MAVLink: the autopilot's default (MIS_TAKEOFF_ALT)
        rel = ctx.pose.takeoff_alt
    elif home is None:
        return deny("unknown", "takeoff: home unknown")
    else:
        rel = alt - home[2]  # param 7 is AMSL (MAVLink/PX4); the fence band is above home
    return _takeoff_alt_verdict(rel, ctx, "takeoff") or FORWARD


def _land(c: Command, ctx: Context) -> Verdict:
    lat, lon = c.p[4], c.p[5]
    if math.isnan(lat) != math.isnan(lon):
        return deny("nonfinite", "land: lat/lon half set")
    if math.isnan(lat) or (lat == 0.0 and lon == 0.0):
        return FORWARD  # land here (NaN, or 0/0 as MAVLink's "not set"): the most severe action, always allowed
    if c.frame is not None and c.frame not in _GLOBAL:
        return deny("frame", f"land: frame {c.frame} not supported")
    if ctx.pose.home is None:
        return deny("unknown", "land: home unknown")
    ne = _latlon_ne(lat, lon, ctx.pose.home)
    if ne is None or not ctx.fence.contains_ne(*ne) or not ctx.fence.contains_segment_ne(
            ctx.pose.north, ctx.pose.east, *ne):
        return deny("geofence", "landing point outside geofence")
    return FORWARD


def _rtl(c: Command, ctx: Context) -> Verdict:
    return lock_verdict(ctx.sup, Action.RTB) or FORWARD


# PX4 (main, sub) modes the SCM may select, and the supervisory action each one amounts to.
ALLOWED_MODES: dict[tuple[int, int], str] = {
    (6, 0): "OFFBOARD", (4, 2): "TAKEOFF", (4, 3): "LOITER", (4, 4): "MISSION", (4, 5): "RTL", (4, 6): "LAND",
}
MODE_IMPLIES = {"LOITER": Action.HOLD, "RTL": Action.RTB, "LAND": Action.LAND}


def check_mode(base: float, main: float, sub: float, ctx: Context) -> Verdict:
    """DO_SET_MODE / SET_MODE: a PX4 custom mode from ALLOWED_MODES (the autopilot ignores sub unless main is 4)."""
    if not (_is_int(base, 0, 255) and _is_int(main, 0, 255) and _is_int(sub, 0, 255)):
        return deny("range", "set mode: bad base/main/sub")
    if not int(base) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return deny("range", "set mode: custom flag missing")
    key = (int(main), int(sub) if int(main) == 4 else 0)
    name = ALLOWED_MODES.get(key)
    if name is None:
        return deny("not_allowed", f"mode {key[0]}/{key[1]} not allowed")
    if v := lock_verdict(ctx.sup, MODE_IMPLIES.get(name, Action.NONE)):
        return v
    if name == "TAKEOFF":
        return _takeoff_alt_verdict(ctx.pose.takeoff_alt, ctx, "takeoff") or FORWARD
    return FORWARD


def _set_mode(c: Command, ctx: Context) -> Verdict:
    return check_mode(c.p[0], c.p[1], c.p[2], ctx)


def _reposition(c: Command, ctx: Context) -> Verdict:
    """DO_REPOSITION. NaN lat/lon = stay where it is, NaN altitude = keep the current one (MAVLink): the
    effective point (current position, current altitude) is what is checked against the fence."""
    if v := lock_verdict(ctx.sup):
        return v
    if c.frame is not None and c.frame not in _GLOBAL:
        return deny("frame", f"reposition: frame {c.frame} not supported")
    speed, flags = c.p[0], c.p[1]
    if math.isfinite(speed) and speed > ctx.v_max + 1e-6:
        return deny("speed", f"reposition speed {speed:.1f} > {ctx.v_max:.1f} m/s")
    if not (math.isnan(flags) or _is_int(flags, 0, M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE)):
        return deny("range", f"reposition: flags {flags:g}")
    pose, home = ctx.pose, ctx.pose.home
    if not pose.known or home is None:
        return deny("unknown", "reposition: position unknown")
    lat, lon, alt = c.p[4], c.p[5], c.p[6]
    if math.isnan(lat) != math.isnan(lon):
        return deny("nonfinite", "reposition: lat/lon half set")
    if math.isnan(lat):
        n, e = pose.north, pose.east
    else:
        ne = _latlon_ne(lat, lon, home)
        if ne is None:
            return deny("range", "reposition: lat/lon out of range")
        n, e = ne
    rel = -pose.down if math.isnan(alt) else _rel_alt(alt, c.frame, home)
    return _in_fence(ctx, n, e, rel, "reposition") or FORWARD


def _mission_start(c: Command, ctx: Context) -> Verdict:
    if v := lock_verdict(ctx.sup):
        return v
    if not all(math.isnan(x) or _is_int(x, 0, 65535) for x in c.p[:2]):
        return deny("range", "mission start: bad item range")
    return FORWARD


def _set_mission_current(c: Command, ctx: Context) -> Verdict:
    if v := lock_verdict(ctx.sup):
        return v
    return FORWARD if _is_int(c.p[0], 0, 65535) else deny("range", "mission current: bad seq")


# Streams the gateway itself needs from the autopilot, and the longest interval (µs) the SCM may set.
GATEWAY_STREAMS = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1_000_000, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 500_000,
    M.MAVLINK_MSG_ID_ATTITUDE: 500_000, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1_000_000,
    M.MAVLINK_MSG_ID_HOME_POSITION: 10_000_000,
}


def _set_message_interval(c: Command, ctx: Context) -> Verdict:
    msgid, us = c.p[0], c.p[1]
    if not _is_int(msgid, 0, 2**24) or not (us == -1.0 or 0.0 <= us <= 1e9):
        return deny("range", "message interval: bad id/interval")
    limit = GATEWAY_STREAMS.get(int(msgid))
    if limit is not None and not (us == 0.0 or 0.0 < us <= limit):
        return deny("range", f"message {int(msgid)}: the FMU needs it")
    return FORWARD


def _message_id(c: Command, ctx: Context) -> Verdict:
    return FORWARD if _is_int(c.p[0], 0, 2**24) else deny("range", "bad message id")


def _read_only(c: Command, ctx: Context) -> Verdict:
    return FORWARD


@dataclass(frozen=True)
class CommandRule:
    name: str
    finite: tuple[int, ...]  # params (1-based) that must be finite; the others may also be NaN (default/reserved)
    check: Callable[[Command, Context], Verdict]


C = M
COMMAND_RULES: dict[int, CommandRule] = {
    C.MAV_CMD_COMPONENT_ARM_DISARM: CommandRule("arm/disarm", (1,), _arm),
    C.MAV_CMD_NAV_TAKEOFF: CommandRule("takeoff", (), _takeoff),
    C.MAV_CMD_NAV_LAND: CommandRule("land", (), _land),
    C.MAV_CMD_NAV_RETURN_TO_LAUNCH: CommandRule("RTL", (), _rtl),
    C.MAV_CMD_DO_SET_MODE: CommandRule("set mode", (1, 2, 3), _set_mode),
    C.MAV_CMD_DO_REPOSITION: CommandRule("reposition", (), _reposition),
    C.MAV_CMD_MISSION_START: CommandRule("mission start", (), _mission_start),
    C.MAV_CMD_DO_SET_MISSION_CURRENT: CommandRule("mission current", (1,), _set_mission_current),
    C.MAV_CMD_SET_MESSAGE_INTERVAL: CommandRule("message interval", (1, 2), _set_message_interval),
    C.MAV_CMD_GET_MESSAGE_INTERVAL: CommandRule("get message interval", (1,), _message_id),
    C.MAV_CMD_REQUEST_MESSAGE: CommandRule("request message", (1,), _message_id),
    C.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: CommandRule("capabilities", (), _read_only),
    C.MAV_CMD_GET_HOME_POSITION: CommandRule("home position", (), _read_only),
}
# Named refusals (the rest of MAV_CMD is refused as "not allowed" all the same).
FORBIDDEN_COMMANDS: dict[int, str] = {
    C.MAV_CMD_DO_FLIGHTTERMINATION: "flight termination", C.MAV_CMD_INJECT_FAILURE: "failure injection",
    C.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: "reboot", C.MAV_CMD_DO_SET_PARAMETER: "parameter write",
    C.MAV_CMD_PREFLIGHT_STORAGE: "parameter storage", C.MAV_CMD_DO_CHANGE_SPEED: "speed change (a parameter)",
    C.MAV_CMD_DO_SET_HOME: "home change", C.MAV_CMD_DO_MOTOR_TEST: "motor test",
    C.MAV_CMD_PREFLIGHT_CALIBRATION: "calibration", C.MAV_CMD_DO_FENCE_ENABLE: "fence change",
    C.MAV_CMD_DO_PARACHUTE: "parachute", C.MAV_CMD_DO_SET_ACTUATOR: "actuator", C.MAV_CMD_DO_SET_SERVO: "servo",
}


def check_command(c: Command, ctx: Context) -> Verdict:
    """COMMAND_LONG / COMMAND_INT: allow-listed ids only, no infinity anywhere, NaN only where the
    command defines a default, then the command's own rule."""
    rule = COMMAND_RULES.get(c.command)
    if rule is None:
        name = FORBIDDEN_COMMANDS.get(c.command)
        if name is not None:
            return deny("forbidden", f"{name} not allowed")
        return deny("not_allowed", f"command {c.command} not allowed")
    if any(math.isinf(x) for x in c.p):
        return deny("nonfinite", f"{rule.name}: infinite param")
    for i in rule.finite:
        if not math.isfinite(c.p[i - 1]):
            return deny("nonfinite", f"{rule.name}: param{i} not a number")
    return rule.check(c, ctx)


# -------------------------------------------------------------------------------- setpoints
def _mask_use(mask: int, bits: int) -> bool | None:
    """True if the field group is used (no ignore bit), False if ignored, None if partly (refused)."""
    part = mask & bits
    return True if part == 0 else False if part == bits else None


def _setpoint_common(msg: Any, ctx: Context) -> tuple[bool, bool] | Verdict:
    """Lock, type_mask and the yaw/acceleration fields shared by both setpoint messages."""
    if v := lock_verdict(ctx.sup):
        return v
    mask = msg.type_mask
    pos, vel, acc = _mask_use(mask, _POS_BITS), _mask_use(mask, _VEL_BITS), _mask_use(mask, _ACC_BITS)
    if pos is None or vel is None or acc is None:
        return deny("range", f"partial type_mask {mask:#x}")
    if mask & _FORCE_BIT:
        return deny("not_allowed", "force setpoints")
    if not (pos or vel):
        return deny("not_allowed", "setpoint without position or velocity")
    if acc and not (_finite(msg.afx, msg.afy, msg.afz) and math.hypot(msg.afx, msg.afy, msg.afz) <= GW_A_MAX):
        return deny("range", f"acceleration beyond {GW_A_MAX:g} m/s2")
    if not mask & _YAW_IGNORE and not (math.isfinite(msg.yaw) and abs(msg.yaw) <= 2 * math.pi):
        return deny("range", "yaw not a finite angle")
    if not mask & _YAW_RATE_IGNORE and not (math.isfinite(msg.yaw_rate) and abs(msg.yaw_rate) <= GW_YAW_RATE_MAX):
        return deny("range", "yaw rate out of range")
    if not ctx.pose.known:
        return deny("unknown", "setpoint: position unknown")
    return pos, vel


def _velocity(vn: float, ve: float, vd: float, yaws: Sequence[float], ctx: Context) -> Verdict:
    """Clamp to the speed limit (direction kept); refuse if the clamped velocity, held GW_T_LOOKAHEAD,
    leaves the polygon or climbs through the ceiling / sinks through the floor. `yaws`: the rotations
    the autopilot might apply (body frames are checked both ways)."""
    if not _finite(vn, ve, vd):
        return deny("nonfinite", "non-finite velocity")
    limit = ctx.v_max
    speed = math.sqrt(vn * vn + ve * ve + vd * vd)
    k = limit / speed if speed > limit + 1e-6 else 1.0
    pose, fence, t = ctx.pose, ctx.fence, GW_T_LOOKAHEAD
    alt = -(pose.down + vd * k * t)
    if (vd < 0 and alt > fence.alt_max) or (vd > 0 and alt < fence.alt_min):
        return deny("geofence", "velocity leaves the altitude band")
    for yaw in yaws:
        c, s = math.cos(yaw), math.sin(yaw)
        n = pose.north + (c * vn - s * ve) * k * t
        e = pose.east + (s * vn + c * ve) * k * t
        if not fence.contains_segment_ne(pose.north, pose.east, n, e):
            return deny("geofence", "velocity leaves geofence")
    if k < 1.0:
        return Verdict("modify", f"speed {speed:.1f} clamped to {limit:.1f} m/s", "clamp", k)
    return FORWARD


def check_local_setpoint(msg: Any, ctx: Context) -> Verdict:
    """SET_POSITION_TARGET_LOCAL_NED: fence on the position (offset and body frames from the current
    position), speed limit and look-ahead on the velocity. A clamp comes back as Verdict("modify", scale)."""
    use = _setpoint_common(msg, ctx)
    if isinstance(use, Verdict):
        return use
    pos, vel = use
    frame, pose = msg.coordinate_frame, ctx.pose
    if frame not in (LOCAL_POSITION_FRAMES if pos else LOCAL_VELOCITY_FRAMES):
        return deny("frame", f"setpoint frame {frame} not supported")
    yaws: tuple[float, ...] = (0.0,)
    if frame in _BODY:
        if not math.isfinite(pose.yaw):
            return deny("unknown", "body setpoint: heading unknown")
        yaws = (0.0, pose.yaw)  # rotated by the heading or not: both must be safe
    if pos:
        if not _finite(msg.x, msg.y, msg.z):
            return deny("nonfinite", "non-finite position")
        for yaw in yaws:
            n, e, d = msg.x, msg.y, msg.z
            if frame != M.MAV_FRAME_LOCAL_NED:
                c, s = math.cos(yaw), math.sin(yaw)
                n, e, d = pose.north + c * n - s * e, pose.east + s * n + c * e, pose.down + d
            if v := _in_fence(ctx, n, e, -d, "setpoint"):
                return v
    if vel:
        return _velocity(msg.vx, msg.vy, msg.vz, yaws, ctx)
    return FORWARD


def check_global_setpoint(msg: Any, ctx: Context) -> Verdict:
    """SET_POSITION_TARGET_GLOBAL_INT: the same checks after projecting into the local frame."""
    use = _setpoint_common(msg, ctx)
    if isinstance(use, Verdict):
        return use
    pos, vel = use
    frame, home = msg.coordinate_frame, ctx.pose.home
    if frame not in _GLOBAL:
        return deny("frame", f"setpoint frame {frame} not supported")
    if pos:
        if home is None:
            return deny("unknown", "global setpoint: home unknown")
        if not math.isfinite(msg.alt):
            return deny("nonfinite", "non-finite altitude")
        ne = _latlon_ne(msg.lat_int / 1e7, msg.lon_int / 1e7, home)
        if ne is None:
            return deny("range", "lat/lon out of range")
        if v := _in_fence(ctx, ne[0], ne[1], _rel_alt(msg.alt, frame, home), "setpoint"):
            return v
    if vel:
        return _velocity(msg.vx, msg.vy, msg.vz, (0.0,), ctx)
    return FORWARD


# ---------------------------------------------------------------------------------- mission
MISSION_NAV_CMDS = frozenset({M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_UNLIM, M.MAV_CMD_NAV_LOITER_TIME,
                              M.MAV_CMD_NAV_RETURN_TO_LAUNCH, M.MAV_CMD_NAV_LAND, M.MAV_CMD_NAV_TAKEOFF})
Point3 = tuple[float, float, float]


def check_mission_item(msg: Any, ctx: Context, prev: tuple[float, float] | None) -> tuple[Verdict, Point3 | None]:
    """MISSION_ITEM_INT of the normal mission: a NAV command the vehicle flies, every field checked.

    x = y = 0 in a global frame is "no position": the item acts where the vehicle is, which the
    autopilot takes as the previous item's position (home for item 0) - `prev`, already checked - and
    its altitude z is checked like any other. Returns the effective (north, east, alt) for the next item.
    """
    seq = msg.seq
    if msg.mission_type != M.MAV_MISSION_TYPE_MISSION:
        return deny("mission", f"mission type {msg.mission_type} not allowed"), None
    cmd = msg.command
    if cmd not in MISSION_NAV_CMDS:
        return deny("not_allowed", f"item {seq}: command {cmd} not allowed"), None
    p1, p2, p3, p4, z = msg.param1, msg.param2, msg.param3, msg.param4, msg.z
    if any(math.isinf(x) for x in (p1, p2, p3, p4)) or not math.isfinite(z):
        return deny("nonfinite", f"item {seq}: non-finite field"), None
    if cmd in (M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_TIME) and not (math.isnan(p1) or 0 <= p1 <= HOLD_MAX_S):
        return deny("range", f"item {seq}: hold time {p1:g}"), None
    if cmd == M.MAV_CMD_NAV_WAYPOINT and not (math.isnan(p2) or p2 >= 0):
        return deny("range", f"item {seq}: acceptance radius {p2:g}"), None
    home = ctx.pose.home
    frame = msg.frame
    if frame == M.MAV_FRAME_LOCAL_NED:
        n, e, alt = msg.x / 1e4, msg.y / 1e4, -z
    elif frame in _GLOBAL:
        if home is None:
            return deny("unknown", "item: home unknown"), None
        if msg.x == 0 and msg.y == 0:
            if prev is None:
                return deny("unknown", f"item {seq}: previous item unknown"), None
            n, e = prev
        else:
            ne = _latlon_ne(msg.x / 1e7, msg.y / 1e7, home)
            if ne is None:
                return deny("range", f"item {seq}: lat/lon out of range"), None
            n, e = ne
        alt = _rel_alt(z, frame, home)
    else:
        return deny("frame", f"item {seq}: frame {frame} not supported"), None
    point = (n, e, alt)
    fence = ctx.fence
    start = prev if prev is not None else (0.0, 0.0)
    if cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
        ok = fence.contains_segment_ne(start[0], start[1], 0.0, 0.0)  # it flies home, whatever x/y/z say
    elif cmd == M.MAV_CMD_NAV_LAND:  # flies to (n, e) at its altitude, then descends
        ok = fence.contains_ne(n, e) and alt <= fence.alt_max and fence.contains_segment_ne(*start, n, e)
    elif cmd == M.MAV_CMD_NAV_TAKEOFF:  # climbs where it is
        ok = fence.contains_ne(n, e) and fence.alt_min <= alt <= fence.alt_max
    else:
        ok = fence.contains(n, e, alt) and fence.contains_segment_ne(*start, n, e)
    if not ok:
        return deny("geofence", f"item {seq} outside geofence"), None
    return FORWARD, point


def check_mission_count(msg: Any, ctx: Context) -> Verdict:
    if msg.mission_type != M.MAV_MISSION_TYPE_MISSION:
        return deny("mission", f"mission type {msg.mission_type} not allowed")
    if not 0 <= msg.count <= MISSION_MAX_ITEMS:
        return deny("range", f"mission of {msg.count} items")
    return FORWARD


def _normal_mission(msg: Any, ctx: Context) -> Verdict:
    """Mission download, acknowledgement, clear: of the normal mission only (not fence, rally, ALL)."""
    mtype = getattr(msg, "mission_type", M.MAV_MISSION_TYPE_MISSION)
    return FORWARD if mtype == M.MAV_MISSION_TYPE_MISSION else deny("mission", f"mission type {mtype} not allowed")


def _mission_set_current(msg: Any, ctx: Context) -> Verdict:
    return lock_verdict(ctx.sup) or FORWARD


def _set_mode_msg(msg: Any, ctx: Context) -> Verdict:
    return check_mode(msg.base_mode, (msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF, ctx)


def _always(msg: Any, ctx: Context) -> Verdict:
    return FORWARD


def _param_set(msg: Any, ctx: Context) -> Verdict:
    return deny("param_set", "parameters are read-only for the SCM")


# The allow-list of message types (COMMAND_* by id, above). MISSION_ITEM_INT and MISSION_COUNT are
# checked by the gateway around check_mission_item / check_mission_count (it tracks the upload).
MESSAGE_CHECKS: dict[str, Callable[[Any, Context], Verdict]] = {
    "HEARTBEAT": _always,
    "TIMESYNC": _always,
    "COMMAND_LONG": lambda msg, ctx: check_command(Command.from_msg(msg), ctx),
    "COMMAND_INT": lambda msg, ctx: check_command(Command.from_msg(msg), ctx),
    "SET_MODE": _set_mode_msg,
    "SET_POSITION_TARGET_LOCAL_NED": check_local_setpoint,
    "SET_POSITION_TARGET_GLOBAL_INT": check_global_setpoint,
    "MISSION_COUNT": check_mission_count,
    "MISSION_ITEM_INT": lambda msg, ctx: check_mission_item(msg, ctx, (0.0, 0.0))[0],  # as item 0; see the gateway
    "MISSION_REQUEST_LIST": _normal_mission,
    "MISSION_REQUEST_INT": _normal_mission,
    "MISSION_REQUEST": _normal_mission,
    "MISSION_ACK": _normal_mission,
    "MISSION_CLEAR_ALL": _normal_mission,
    "MISSION_SET_CURRENT": _mission_set_current,
    "PARAM_REQUEST_READ": _always,
    "PARAM_REQUEST_LIST": _always,
    "PARAM_SET": _param_set,
}


def check_message(msg: Any, ctx: Context, sysid: int) -> Verdict:
    """Source, target and the allow-list for one SCM message (mission upload state aside)."""
    if isinstance(msg, M.MAVLink_unknown):  # pymavlink's stand-in for an id it has no definition of
        return deny("undecodable", f"message {msg.get_type()[8:]} not in common dialect")  # "UNKNOWN_<id>"
    v = check_source((msg.get_srcSystem(), msg.get_srcComponent()), sysid) or check_target(msg, sysid)
    if v is not None:
        return v
    handler = MESSAGE_CHECKS.get(msg.get_type())
    if handler is None:
        return deny("not_allowed", f"{msg.get_type()} not allowed")
    return handler(msg, ctx)


# ------------------------------------------------------------------------------ re-signing
_SIGNATURE_HEAD = struct.Struct("<BQ")  # link id, 48-bit timestamp (+2 bytes cut off)


def resign_frame(frame: bytes, key: bytes, link_id: int, timestamp: int) -> bytes:
    """`frame` (MAVLink 2) signed under `key`: header, payload and CRC stay byte for byte (an unsigned
    frame gets the signed flag, hence a new CRC); only the 13-byte signature is new. PURE."""
    if len(frame) < M.HEADER_LEN_V2 + 2 or frame[0] != M.PROTOCOL_MARKER_V2:
        raise ValueError("not a MAVLink 2 frame")
    end = M.HEADER_LEN_V2 + frame[1] + 2
    flags = frame[2]
    if len(frame) < end or flags & ~M.MAVLINK_IFLAG_SIGNED:
        raise ValueError("truncated frame or unknown incompat flags")
    core = frame[:end]
    if not flags & M.MAVLINK_IFLAG_SIGNED:
        buf = bytearray(core)
        buf[2] |= M.MAVLINK_IFLAG_SIGNED
        cls = M.mavlink_map.get(buf[7] | buf[8] << 8 | buf[9] << 16)
        if cls is None:
            raise ValueError("message id not in the common dialect")
        crc = M.x25crc(buf[1:end - 2])
        crc.accumulate(struct.pack("B", cls.crc_extra))
        buf[end - 2:end] = struct.pack("<H", crc.crc)
        core = bytes(buf)
    trailer = _SIGNATURE_HEAD.pack(link_id, timestamp)[:7]
    tag = hashlib.sha256(key)
    tag.update(core)
    tag.update(trailer)
    return core + trailer + tag.digest()[:6]


class _Signer:
    """Re-signs forwarded frames for one hop: one rising timestamp (own clock, +1 per frame) shared by
    every stream the gateway forwards on that hop, so each stream's timestamps rise."""

    def __init__(self, key: bytes, clock: Callable[[], float]) -> None:
        if len(key) != 32:
            raise ValueError("MAVLink signing key must be 32 bytes")
        self.key, self.stamps = key, SendClock(clock)  # the one send-clock rule (sitl_core.mav)

    def __call__(self, frame: bytes) -> bytes:
        return resign_frame(frame, self.key, GATEWAY_LINK_ID, self.stamps.next())


@dataclass
class _Upload:
    """The mission upload in progress (from a forwarded MISSION_COUNT): checked items' effective points."""

    count: int
    points: dict[int, Point3] = field(default_factory=dict)


# ------------------------------------------------------------------------------ the component
class LockFilterGateway:
    """MAVLink proxy between `scm_link` (companion) and `ap_link` (autopilot) for agent `agent_id`.

    `key` signs the SCM hop, `ap_key` the autopilot hop; both, and different, or neither (tests).
    Call `poll(now)` often (every FMU tick is fine): it moves every waiting datagram both ways and
    sends the FMU component's HEARTBEAT at 1 Hz and a STATUSTEXT on each health/enforcement change.
    """

    def __init__(
        self,
        agent_id: int,
        scm_link: Link,
        ap_link: Link,
        view: SupervisionView,
        *,
        params: FmuParams | None = None,
        fence: Geofence | None = None,
        key: bytes | None = None,
        ap_key: bytes | None = None,
        clock: Callable[[], float] | None = None,
        on_event: Callable[[dict[str, Any]], None] | None = None,
        sysid: int | None = None,
    ) -> None:
        if (key is None) != (ap_key is None):
            raise ValueError("LockFilterGateway: give both key= (SCM hop) and ap_key= (autopilot hop), or neither")
        if key is not None and key == ap_key:
            raise ValueError("LockFilterGateway: key and ap_key must differ (the SCM must not hold the autopilot's key)")
        self.agent_id = agent_id
        self.sysid = sysid if sysid is not None else agent_id + 1
        self.view = view
        self.params = params or FmuParams()
        self.fence = fence or Geofence.square()
        self.on_event = on_event
        self.pose = Pose()
        self.counters: Counter[str] = Counter()
        self.scm = MavEndpoint(scm_link, self.sysid, FMU_COMPID, key=key, clock=clock, link_id=GATEWAY_LINK_ID,
                               on_reject=self._rejected("scm"))
        self.ap = MavEndpoint(ap_link, self.sysid, FMU_COMPID, key=ap_key, clock=clock, link_id=GATEWAY_LINK_ID,
                              on_reject=self._rejected("autopilot"))
        sign_clock = clock or time.time
        self._sign_scm = _Signer(key, sign_clock) if key is not None else None
        self._sign_ap = _Signer(ap_key, sign_clock) if ap_key is not None else None
        self._scratch: Any = M.MAVLink(None)  # re-packs a clamped setpoint under its sender's ids
        self._now = 0.0
        self._seen: dict[str, float] = {}
        self._reported: dict[str, float] = {}
        self._next_hb = -math.inf
        self._told: tuple[Any, ...] | None = None
        self._param_names = list(self.params.as_dict())
        self._upload: _Upload | None = None

    # ----------------------------------------------------------------------------- loop
    def poll(self, now: float) -> None:
        self._now = now
        for msg in self.ap.recv():
            self._observe(msg)
            try:
                self._to_scm(bytes(msg.get_msgbuf()))
            except ValueError:
                self.counters["dropped_from_ap"] += 1
                continue
            self.counters["forwarded_to_scm"] += 1
        for msg in self.scm.recv():
            self._from_scm(msg)
        self._announce()
        if now >= self._next_hb:
            self._next_hb = now + 1.0
            self._heartbeat()

    def security(self) -> dict[str, int]:
        """summary.json `security` contributions: both endpoints' refusals (rejected_*), and what the
        filter refused (denied_commands in all, denied_<rule> per rule) or clamped."""
        out: Counter[str] = Counter()
        for ep in (self.scm, self.ap):
            for name, n in ep.counters.as_dict().items():
                if name.startswith("rejected_"):
                    out[name] += n
        for name, n in self.counters.items():
            if name.startswith("denied_") or name == "clamped":
                out[name] += n
        return {"denied_commands": 0, **{f"denied_{r}": 0 for r in DENY_RULES}, "clamped": 0, **out}

    def close(self) -> None:
        self.scm.close()
        self.ap.close()

    def context(self) -> Context:
        """What the checks see now: telemetry older than POSE_MAX_AGE_S is unknown."""
        p, now = self.pose, self._now

        def fresh(k: str) -> bool:
            return now - self._seen.get(k, -math.inf) <= POSE_MAX_AGE_S

        local = fresh("local")
        pose = replace(p, north=p.north if local else math.nan, east=p.east if local else math.nan,
                       down=p.down if local else math.nan, yaw=p.yaw if fresh("attitude") else math.nan,
                       landed=p.landed if fresh("landed") else None, armed=p.armed if fresh("armed") else None)
        return Context(self.view.supervision, self.view.vector, self.fence, pose, self.params.V_SAFE)

    # ------------------------------------------------------------------------- from SCM
    def _from_scm(self, msg: Any) -> None:
        kind = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if (kind.startswith("PARAM_") and getattr(msg, "target_component", None) == FMU_COMPID
                and check_source(src, self.sysid) is None and getattr(msg, "target_system", 0) in (0, self.sysid)):
            return self._param(msg)
        ctx = self.context()
        if kind == "MISSION_ITEM_INT":
            verdict = self._mission_item(msg, ctx)
        else:
            verdict = check_message(msg, ctx, self.sysid)
            if kind == "MISSION_COUNT" and verdict.action == "forward":
                self._upload = _Upload(msg.count)
            elif kind in ("MISSION_ACK", "MISSION_CLEAR_ALL") and verdict.action == "forward":
                self._upload = None
        self._act(msg, kind, verdict)

    def _mission_item(self, msg: Any, ctx: Context) -> Verdict:
        """The item in its upload: x = y = 0 means the previous item's position, which must have been checked."""
        v = check_source((msg.get_srcSystem(), msg.get_srcComponent()), self.sysid) or check_target(msg, self.sysid)
        if v is not None:
            return v
        up = self._upload
        if up is None or not 0 <= msg.seq < up.count:
            return deny("mission", f"item {msg.seq} outside an upload")
        prev: tuple[float, float] | None = (0.0, 0.0)
        if msg.seq > 0:
            last = up.points.get(msg.seq - 1)
            prev = None if last is None else (last[0], last[1])
        verdict, point = check_mission_item(msg, ctx, prev)
        if point is not None:
            up.points[msg.seq] = point
        else:
            self._upload = None
            self._cancel_upload((msg.get_srcSystem(), msg.get_srcComponent()))
        return verdict

    def _act(self, msg: Any, kind: str, verdict: Verdict) -> None:
        if verdict.action == "forward":
            try:
                self._to_ap(bytes(msg.get_msgbuf()))
            except ValueError as exc:
                return self._deny(msg, kind, deny("malformed", str(exc)))
            self.counters["forwarded_to_ap"] += 1
            return
        if verdict.action == "modify":
            msg.vx, msg.vy, msg.vz = msg.vx * verdict.scale, msg.vy * verdict.scale, msg.vz * verdict.scale
            self._send_as(msg, (msg.get_srcSystem(), msg.get_srcComponent()), msg.get_seq())
            self.counters["clamped"] += 1
            self._event("filter", message=kind, verdict="clamped", reason=verdict.reason)
            return
        self._deny(msg, kind, verdict)

    def _deny(self, msg: Any, kind: str, verdict: Verdict) -> None:
        rule = verdict.rule or "not_allowed"
        self.counters["denied_commands"] += 1
        self.counters[f"denied_{rule}"] += 1
        if rule == "geofence":
            self.counters["rejected_geofence"] += 1  # the name summaries used before the per-rule counters
        self._event("filter", message=kind, verdict="rejected", reason=verdict.reason, rule=rule)
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind in ("COMMAND_LONG", "COMMAND_INT", "SET_MODE"):
            cmd = M.MAV_CMD_DO_SET_MODE if kind == "SET_MODE" else msg.command
            self.scm.send(self.scm.mav.command_ack_encode(cmd, M.MAV_RESULT_DENIED, 0, 0, src[0], src[1]))
        elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_COUNT"):
            self.scm.send(self.scm.mav.mission_ack_encode(src[0], src[1], M.MAV_MISSION_DENIED, msg.mission_type))
        elif kind == "PARAM_SET":
            self.counters["param_set_refused"] += 1
            # PX4 answers every PARAM_SET with the value in force: ask the autopilot, which tells the link.
            self.ap.send(self.ap.mav.param_request_read_encode(self.sysid, AUTOPILOT_COMPID, _param_id(msg)[:16].encode(), -1))
        self.scm.statustext(M.MAV_SEVERITY_WARNING, f"FMU denied: {verdict.reason}")

    def _cancel_upload(self, src: tuple[int, int]) -> None:
        """End the autopilot's side of a refused upload at once (a MISSION_ACK from its client cancels it)."""
        ack = self._scratch.mission_ack_encode(self.sysid, AUTOPILOT_COMPID, M.MAV_MISSION_DENIED,
                                               M.MAV_MISSION_TYPE_MISSION)
        self._send_as(ack, src, 0)

    def _send_as(self, msg: Any, src: tuple[int, int], seq: int) -> None:
        """Re-pack `msg` under the SCM's ids (replies still go to the SCM) and sign it for the autopilot."""
        mav = self._scratch
        mav.srcSystem, mav.srcComponent, mav.seq = src[0], src[1], seq
        self._to_ap(msg.pack(mav))

    def _to_ap(self, buf: bytes) -> None:
        self.ap.send_raw(self._sign_ap(buf) if self._sign_ap is not None else buf)

    def _to_scm(self, buf: bytes) -> None:
        self.scm.send_raw(self._sign_scm(buf) if self._sign_scm is not None else buf)

    # --------------------------------------------------------------------- parameters
    def _param(self, msg: Any) -> None:
        kind = msg.get_type()
        values = self.params.as_dict()
        if kind == "PARAM_REQUEST_LIST":
            for i, name in enumerate(self._param_names):
                self._param_value(name, values[name], i)
        elif kind == "PARAM_REQUEST_READ":
            name = _param_id(msg)
            idx = self._param_names.index(name) if name in values else msg.param_index
            if 0 <= idx < len(self._param_names):
                n = self._param_names[idx]
                self._param_value(n, values[n], idx)
        elif kind == "PARAM_SET":
            name = _param_id(msg)
            self.counters["param_set_refused"] += 1
            self.counters["denied_commands"] += 1
            self.counters["denied_param_set"] += 1
            if name in values:
                self._param_value(name, values[name], self._param_names.index(name))
            self.scm.statustext(M.MAV_SEVERITY_WARNING, f"FMU: {name} is read-only on this link")
            self._event("filter", message=kind, verdict="rejected", reason=f"{name} read-only", rule="param_set")
        self.counters["param_requests"] += 1

    def _param_value(self, name: str, value: float, index: int) -> None:
        self.scm.send(self.scm.mav.param_value_encode(
            name.encode(), float(value), M.MAV_PARAM_TYPE_REAL32, len(self._param_names), index))

    # ---------------------------------------------------------------- telemetry & status
    def _observe(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "LOCAL_POSITION_NED":
            self.pose.north, self.pose.east, self.pose.down = msg.x, msg.y, msg.z
            self._seen["local"] = self._now
        elif kind == "ATTITUDE":
            self.pose.yaw = msg.yaw
            self._seen["attitude"] = self._now
        elif kind == "HOME_POSITION":
            self.pose.home = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
        elif kind == "EXTENDED_SYS_STATE":
            ls = msg.landed_state
            self.pose.landed = None if ls == M.MAV_LANDED_STATE_UNDEFINED else ls == M.MAV_LANDED_STATE_ON_GROUND
            self._seen["landed"] = self._now
        elif kind == "HEARTBEAT" and msg.get_srcComponent() == AUTOPILOT_COMPID:
            self.pose.armed = bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            self._seen["armed"] = self._now
        elif kind == "PARAM_VALUE" and _param_id(msg) == "MIS_TAKEOFF_ALT" and msg.param_type == M.MAV_PARAM_TYPE_REAL32:
            self.pose.takeoff_alt = float(msg.param_value)

    def _announce(self) -> None:
        vec, sup = self.view.vector, self.view.supervision
        key = (vec, sup.mode, sup.envelope, sup.allocation)
        if key == self._told:
            return
        first = self._told is None
        self._told = key
        if first and vec.nominal and not sup.actions():
            return
        h = "".join(s.name[0] for s in (vec.nav, vec.prop, vec.comm))
        acts = ",".join(a.name.replace("ENFORCE_SAFE_ENVELOPE", "VSAFE").replace("DEGRADED_ALLOCATION", "HEX2QUAD")
                        for a in sup.actions()) or "none"
        text = f"FMU H={h} {acts}"
        sev = M.MAV_SEVERITY_CRITICAL if mode_locked(sup) else M.MAV_SEVERITY_WARNING
        for ep in (self.scm, self.ap):
            ep.statustext(sev, text)

    def _heartbeat(self) -> None:
        vec, sup = self.view.vector, self.view.supervision
        state = M.MAV_STATE_EMERGENCY if mode_locked(sup) else (
            M.MAV_STATE_CRITICAL if not vec.nominal else M.MAV_STATE_ACTIVE)
        custom = int(vec.nav) | int(vec.prop) << 4 | int(vec.comm) << 8 | int(sup.mode) << 12
        for ep in (self.scm, self.ap):
            ep.send(ep.mav.heartbeat_encode(M.MAV_TYPE_GENERIC, M.MAV_AUTOPILOT_INVALID, 0, custom, state))
        if not math.isfinite(self.pose.takeoff_alt):  # what a takeoff with NaN altitude would climb to
            self.ap.send(self.ap.mav.param_request_read_encode(self.sysid, AUTOPILOT_COMPID, b"MIS_TAKEOFF_ALT", -1))

    def _rejected(self, side: str) -> Callable[[Rejection], None]:
        def cb(r: Rejection) -> None:
            # Counted exactly by the endpoint; reported at most once a second per link and reason.
            key = f"{side}:{r.reason}"
            if self._now - self._reported.get(key, -math.inf) >= 1.0:
                self._reported[key] = self._now
                self._event("rejection", link=side, reason=r.reason, msgid=r.msgid)
        return cb

    def _event(self, event: str, **fields: Any) -> None:
        if self.on_event is not None:
            self.on_event({"t": round(self._now, 6), "agent": self.agent_id, "event": event, **fields})


def _param_id(msg: Any) -> str:
    raw = msg.param_id
    text = raw.decode("ascii", "replace") if isinstance(raw, bytes) else str(raw)
    return text.split("\x00", 1)[0]
