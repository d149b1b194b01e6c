"""Lock and Filter: the FMU as the only MAVLink path from the SCM (companion) to the autopilot.

    SCM --(signed MAVLink)--> LockFilterGateway --(signed MAVLink)--> autopilot (sim_bridge shim)
        <--------------------- telemetry, ACKs forwarded unchanged ------------

Every frame from the SCM is checked (paper §IV-A, Fig. 2 "Lock and Filter"):

- unsigned, badly signed, replayed or malformed frames are dropped and counted (sitl_core.mav);
- velocity setpoints are clamped to V_SAFE while sigma_prop is DEGRADED, and to GW_V_MAX always
  (a 30 m/s setpoint from a confused SCM becomes 12 m/s);
- position setpoints, repositions, takeoff altitudes and mission items outside the geofence
  (polygon + altitude band) are refused: COMMAND_ACK/MISSION_ACK DENIED + STATUSTEXT;
- while the FMU enforces LAND or RTB the SCM cannot change the mode, take off, start a mission,
  reposition or steer (COMMAND_ACK MAV_RESULT_DENIED + STATUSTEXT); NAV_LAND stays allowed during
  an RTB, since it only escalates;
- the FMU's parameters are served on its own component (FMU_COMPID = 25, MAV_COMP_ID_USER1:
  the companion is 191, the autopilot 1) and are READ-ONLY from this link: a DAL D SCM must not be able
  to relax the DAL B monitor's thresholds. PARAM_SET gets the unchanged value back plus a STATUSTEXT.

Unmodified frames are forwarded byte for byte (their signature stays valid: both hops share the agent
link key); a clamped setpoint is re-signed by the gateway under the SCM's system/component ids on its
own signing link id (GATEWAY_LINK_ID), so the autopilot still answers the SCM.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from pymavlink.dialects.v20 import common as mavlink2

from fmu_gateway.contracts import Action, Supervision
from fmu_gateway.geofence import Geofence, geo_to_ne
from fmu_gateway.health import HealthVector, Sigma
from fmu_gateway.params import FmuParams
from sitl_core.links import Link
from sitl_core.mav import MavEndpoint, Rejection

FMU_COMPID = mavlink2.MAV_COMP_ID_USER1
GATEWAY_LINK_ID = 7
GW_V_MAX = 12.0  # m/s, PX4 MPC_XY_VEL_MAX default
FORCE_DISARM_MAGIC = 21196
M = mavlink2
# Commands that change what the vehicle does (locked while LAND/RTB is enforced).
MODE_COMMANDS = {
    M.MAV_CMD_DO_SET_MODE, M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_MISSION_START, M.MAV_CMD_DO_REPOSITION,
    M.MAV_CMD_NAV_LOITER_UNLIM, M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_RETURN_TO_LAUNCH, M.MAV_CMD_NAV_LAND,
    M.MAV_CMD_DO_PAUSE_CONTINUE, M.MAV_CMD_DO_SET_MISSION_CURRENT, M.MAV_CMD_DO_CHANGE_SPEED,
}
SETPOINT_MSGS = {"SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT", "SET_ATTITUDE_TARGET", "MANUAL_CONTROL"}
NAV_MISSION_CMDS = {16, 17, 18, 19, 21, 22, 31, 82}  # items whose x/y/z are a position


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


FORWARD = Verdict("forward")


@dataclass
class Pose:
    """What the gateway knows of the vehicle from its telemetry."""

    north: float = math.nan
    east: float = math.nan
    down: float = math.nan
    yaw: float = 0.0
    home: tuple[float, float, float] | None = None  # lat, lon (deg), alt AMSL (m)


# ------------------------------------------------------------------------------ pure checks
def mode_locked(sup: Supervision) -> bool:
    return sup.mode in (Action.LAND, Action.RTB)


def check_command(cmd: int, p: list[float], sup: Supervision, fence: Geofence, pose: Pose) -> Verdict:
    """COMMAND_LONG / COMMAND_INT (params as floats; x/y of COMMAND_INT already in degrees)."""
    if mode_locked(sup):
        if cmd == M.MAV_CMD_NAV_LAND and sup.mode is Action.RTB:
            return FORWARD
        if cmd in MODE_COMMANDS:
            return Verdict("reject", f"{sup.mode.name} enforced by FMU")
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM and round(p[1]) == FORCE_DISARM_MAGIC:
            return Verdict("reject", f"{sup.mode.name} enforced by FMU")
    if cmd == M.MAV_CMD_NAV_TAKEOFF and math.isfinite(p[6]):
        # param 7 is AMSL (MAVLink/PX4), the fence band is above home.
        if pose.home is None:
            return Verdict("reject", "takeoff: home unknown")
        alt = p[6] - pose.home[2]
        if not fence.alt_min <= alt <= fence.alt_max:
            return Verdict("reject", f"takeoff alt {alt:.0f} m above home outside fence")
    if cmd == M.MAV_CMD_DO_REPOSITION and math.isfinite(p[4]) and math.isfinite(p[5]):
        if pose.home is None:
            return Verdict("reject", "reposition: home unknown")
        n, e = geo_to_ne(pose.home[0], pose.home[1], p[4], p[5])
        alt = p[6] - pose.home[2] if math.isfinite(p[6]) else -pose.down
        if not fence.contains(n, e, alt):
            return Verdict("reject", "reposition outside geofence")
    return FORWARD


def check_local_setpoint(msg: Any, vector: HealthVector, sup: Supervision, fence: Geofence, pose: Pose, v_safe: float) -> Verdict:
    """SET_POSITION_TARGET_LOCAL_NED: fence on the position, clamp on the velocity (may modify msg)."""
    if mode_locked(sup):
        return Verdict("reject", f"{sup.mode.name} enforced by FMU")
    mask = msg.type_mask
    if not mask & 0b111:  # position used
        n, e, d = msg.x, msg.y, msg.z
        frame = msg.coordinate_frame
        if frame in (M.MAV_FRAME_LOCAL_OFFSET_NED, M.MAV_FRAME_BODY_OFFSET_NED, M.MAV_FRAME_BODY_NED):
            if frame != M.MAV_FRAME_LOCAL_OFFSET_NED:  # body frames: rotate by yaw
                c, s = math.cos(pose.yaw), math.sin(pose.yaw)
                n, e = c * n - s * e, s * n + c * e
            n, e, d = n + pose.north, e + pose.east, d + pose.down
        elif frame != M.MAV_FRAME_LOCAL_NED:
            return Verdict("reject", f"setpoint frame {frame} not supported")
        if not fence.contains(n, e, -d):
            return Verdict("reject", "setpoint outside geofence")
    if not mask & 0b111000:  # velocity used
        limit = min(GW_V_MAX, v_safe) if vector.prop >= Sigma.DEGRADED else GW_V_MAX
        v = math.sqrt(msg.vx * msg.vx + msg.vy * msg.vy + msg.vz * msg.vz)
        if not math.isfinite(v):
            return Verdict("reject", "non-finite velocity")
        if v > limit + 1e-6:
            k = limit / v
            msg.vx, msg.vy, msg.vz = msg.vx * k, msg.vy * k, msg.vz * k
            return Verdict("modify", f"speed {v:.1f} clamped to {limit:.1f} m/s")
    return FORWARD


def check_global_setpoint(msg: Any, vector: HealthVector, sup: Supervision, fence: Geofence, pose: Pose, v_safe: float) -> Verdict:
    """SET_POSITION_TARGET_GLOBAL_INT: the same checks after projecting into the local frame."""
    if mode_locked(sup):
        return Verdict("reject", f"{sup.mode.name} enforced by FMU")
    if not msg.type_mask & 0b111:
        if pose.home is None:
            return Verdict("reject", "global setpoint: home unknown")
        n, e = geo_to_ne(pose.home[0], pose.home[1], msg.lat_int * 1e-7, msg.lon_int * 1e-7)
        alt = msg.alt - pose.home[2] if msg.coordinate_frame == M.MAV_FRAME_GLOBAL_INT else msg.alt
        if not fence.contains(n, e, alt):
            return Verdict("reject", "setpoint outside geofence")
    return check_local_setpoint(_VelocityOnly(msg), vector, sup, fence, pose, v_safe)


class _VelocityOnly:
    """Adapter so the velocity clamp of local setpoints applies to global ones (writes through)."""

    def __init__(self, msg: Any) -> None:
        object.__setattr__(self, "_m", msg)
        object.__setattr__(self, "type_mask", msg.type_mask | 0b111)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._m, name)

    def __setattr__(self, name: str, value: Any) -> None:
        setattr(self._m, name, value)


def check_mission_item(msg: Any, fence: Geofence, pose: Pose) -> Verdict:
    if msg.command not in NAV_MISSION_CMDS or (msg.x == 0 and msg.y == 0):
        return FORWARD
    if pose.home is None:
        return Verdict("reject", "mission item: home unknown")
    n, e = geo_to_ne(pose.home[0], pose.home[1], msg.x * 1e-7, msg.y * 1e-7)
    alt = msg.z - pose.home[2] if msg.frame in (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT) else msg.z
    if msg.command == M.MAV_CMD_NAV_LAND:
        alt = max(alt, fence.alt_min)  # a landing point is on the ground by definition
    return FORWARD if fence.contains(n, e, alt) else Verdict("reject", f"mission item {msg.seq} outside geofence")


# ------------------------------------------------------------------------------ the component
class LockFilterGateway:
    """MAVLink proxy between `scm_link` (companion) and `ap_link` (autopilot) for agent `agent_id`.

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
        self.agent_id = agent_id
        self.sysid = sysid if sysid is not None else agent_id + 1
        self.view = view
        self.params = params or FmuParams()
        self.fence = fence or Geofence.square()
        self.on_event = on_event
        self.pose = Pose()
        self.counters: Counter[str] = Counter()
        self.scm = MavEndpoint(scm_link, self.sysid, FMU_COMPID, key=key, clock=clock, on_reject=self._rejected("scm"))
        self.ap = MavEndpoint(
            ap_link, self.sysid, FMU_COMPID, key=ap_key if ap_key is not None else key, clock=clock,
            link_id=GATEWAY_LINK_ID, on_reject=self._rejected("autopilot"),
        )  # fmt: skip
        self._now = 0.0
        self._reported: dict[str, float] = {}
        self._next_hb = -math.inf
        self._told: tuple[Any, ...] | None = None
        self._param_names = list(self.params.as_dict())

    # ----------------------------------------------------------------------------- loop
    def poll(self, now: float) -> None:
        self._now = now
        for msg in self.ap.recv():
            self._observe(msg)
            self.scm.send_raw(bytes(msg.get_msgbuf()))
            self.counters["forwarded_to_scm"] += 1
        for msg in self.scm.recv():
            self._from_scm(msg)
        self._announce()
        if now >= self._next_hb:
            self._next_hb = now + 1.0
            self._heartbeat()

    def security(self) -> dict[str, int]:
        """summary.json `security` contributions of both endpoints."""
        out: Counter[str] = Counter()
        for ep in (self.scm, self.ap):
            c = ep.counters
            out["rejected_unsigned"] += c.rejected_unsigned
            out["rejected_bad_signature"] += c.rejected_bad_signature
            out["rejected_replay"] += c.rejected_replay
            out["rejected_malformed"] += c.rejected_malformed
        return dict(out)

    def close(self) -> None:
        self.scm.close()
        self.ap.close()

    # ------------------------------------------------------------------------- from SCM
    def _from_scm(self, msg: Any) -> None:
        kind = msg.get_type()
        target_comp = getattr(msg, "target_component", None)
        if kind.startswith("PARAM_") and target_comp == FMU_COMPID:
            return self._param(msg)
        sup, vec = self.view.supervision, self.view.vector
        v_safe = self.params.V_SAFE
        if kind == "COMMAND_LONG":
            p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
            verdict = check_command(msg.command, p, sup, self.fence, self.pose)
        elif kind == "COMMAND_INT":
            p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x * 1e-7, msg.y * 1e-7, msg.z]
            verdict = check_command(msg.command, p, sup, self.fence, self.pose)
        elif kind == "SET_MODE":
            verdict = Verdict("reject", f"{sup.mode.name} enforced by FMU") if mode_locked(sup) else FORWARD
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            verdict = check_local_setpoint(msg, vec, sup, self.fence, self.pose, v_safe)
        elif kind == "SET_POSITION_TARGET_GLOBAL_INT":
            verdict = check_global_setpoint(msg, vec, sup, self.fence, self.pose, v_safe)
        elif kind in SETPOINT_MSGS:
            verdict = Verdict("reject", f"{sup.mode.name} enforced by FMU") if mode_locked(sup) else FORWARD
        elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            verdict = check_mission_item(msg, self.fence, self.pose) if kind == "MISSION_ITEM_INT" else Verdict(
                "reject", "MISSION_ITEM (float) not accepted; use MISSION_ITEM_INT")
        else:
            verdict = FORWARD
        self._act(msg, kind, verdict)

    def _act(self, msg: Any, kind: str, verdict: Verdict) -> None:
        if verdict.action == "forward":
            self.ap.send_raw(bytes(msg.get_msgbuf()))
            self.counters["forwarded_to_ap"] += 1
            return
        if verdict.action == "modify":
            self._send_as(msg)
            self.counters["clamped"] += 1
            self._event("filter", message=kind, verdict="clamped", reason=verdict.reason)
            return
        bucket = "denied_mode" if "enforced" in verdict.reason else (
            "rejected_geofence" if "geofence" in verdict.reason or "fence" in verdict.reason else "rejected_other")
        self.counters[bucket] += 1
        self._event("filter", message=kind, verdict="rejected", reason=verdict.reason)
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind in ("COMMAND_LONG", "COMMAND_INT", "SET_MODE"):
            cmd = M.MAV_CMD_DO_SET_MODE if kind == "SET_MODE" else msg.command
            self.scm.send(self.scm.mav.command_ack_encode(cmd, M.MAV_RESULT_DENIED, 0, 0, src[0], src[1]))
        elif kind == "MISSION_ITEM_INT" or kind == "MISSION_ITEM":
            self.scm.send(self.scm.mav.mission_ack_encode(src[0], src[1], M.MAV_MISSION_DENIED, msg.mission_type))
        self.scm.statustext(M.MAV_SEVERITY_WARNING, f"FMU denied: {verdict.reason}")

    def _send_as(self, msg: Any) -> None:
        """Re-sign a modified SCM message under the SCM's ids (so replies still go to the SCM)."""
        mav = self.ap.mav
        own = (mav.srcSystem, mav.srcComponent)
        mav.srcSystem, mav.srcComponent = msg.get_srcSystem(), msg.get_srcComponent()
        try:
            self.ap.send(msg)
        finally:
            mav.srcSystem, mav.srcComponent = own

    # --------------------------------------------------------------------- parameters
    def _param(self, msg: Any) -> None:
        kind = msg.get_type()
        values = self.params.as_dict()
        if kind == "PARAM_REQUEST_LIST":
            for i, name in enumerate(self._param_names):
                self._param_value(name, values[name], i)
        elif kind == "PARAM_REQUEST_READ":
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
            name = name.rstrip("\x00")
            idx = self._param_names.index(name) if name in values else msg.param_index
            if 0 <= idx < len(self._param_names):
                n = self._param_names[idx]
                self._param_value(n, values[n], idx)
        elif kind == "PARAM_SET":
            name = (msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()).rstrip("\x00")
            self.counters["param_set_refused"] += 1
            if name in values:
                self._param_value(name, values[name], self._param_names.index(name))
            self.scm.statustext(M.MAV_SEVERITY_WARNING, f"FMU: {name} is read-only on this link")
            self._event("filter", message=kind, verdict="rejected", reason=f"{name} read-only")
        self.counters["param_requests"] += 1

    def _param_value(self, name: str, value: float, index: int) -> None:
        self.scm.send(self.scm.mav.param_value_encode(
            name.encode(), float(value), M.MAV_PARAM_TYPE_REAL32, len(self._param_names), index))

    # ---------------------------------------------------------------- telemetry & status
    def _observe(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "LOCAL_POSITION_NED":
            self.pose.north, self.pose.east, self.pose.down = msg.x, msg.y, msg.z
        elif kind == "ATTITUDE":
            self.pose.yaw = msg.yaw
        elif kind == "HOME_POSITION":
            self.pose.home = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)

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
