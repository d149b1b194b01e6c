"""MAV_CMD handling of the autopilot shim: what each command does to the vehicle and which result it earns.

Every handler returns `(MAV_RESULT, text)`; a non-empty text goes out as STATUSTEXT so that a person
sees why a command was refused. COMMAND_LONG and COMMAND_INT are normalised into one `Cmd` first
(COMMAND_INT carries lat/lon as degE7 integers in x/y and a frame).

Vehicle exceptions map as the api says: CommandRefused → TEMPORARILY_REJECTED (or DENIED when it will
not get better), ValueError → DENIED. Anything else a handler raises becomes FAILED, and the shim keeps
running.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from pymavlink.dialects.v20 import common as mavlink2

from sim_bridge.api import CommandRefused, FlightMode, GeoPoint, VehicleAPI
from sim_bridge.autopilot_mission import MissionServer
from sim_bridge.autopilot_params import ParamTable
from sim_bridge.autopilot_streams import Telemetry
from swarm_proto.faults import CLEAR_BATTERY, CLEAR_GNSS, CLEAR_RADIO, FaultKind
from swarm_proto.geo import geo_to_ned

M = mavlink2
ACCEPTED = M.MAV_RESULT_ACCEPTED
DENIED = M.MAV_RESULT_DENIED
TEMP_REJECTED = M.MAV_RESULT_TEMPORARILY_REJECTED
UNSUPPORTED = M.MAV_RESULT_UNSUPPORTED
FAILED = M.MAV_RESULT_FAILED
Result = tuple[int, str]

FORCE_MAGIC = 21196  # PX4/ArduPilot: param2 of COMPONENT_ARM_DISARM forcing a disarm in the air
INT32_UNSET = 2**31 - 1  # COMMAND_INT x/y "not set"
DEFAULT_MOTOR_LOSS = 0.4  # thrust loss of an injected WRONG/SLOW motor failure (paper §V-D: 40 %)
DEGRADED_HDOP = 8.0  # HDOP of an injected WRONG GPS failure: above any sane HDOP_MAX


@dataclass
class Cmd:
    command: int
    params: tuple[float, float, float, float, float, float, float]
    src: tuple[int, int]
    frame: int | None = None  # COMMAND_INT only
    is_int: bool = False

    @classmethod
    def from_msg(cls, msg: Any) -> Cmd:
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.get_type() == "COMMAND_INT":
            x = math.nan if msg.x == INT32_UNSET else msg.x / 1e7
            y = math.nan if msg.y == INT32_UNSET else msg.y / 1e7
            ps = (msg.param1, msg.param2, msg.param3, msg.param4, x, y, msg.z)
            return cls(msg.command, ps, src, msg.frame, True)
        ps = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        return cls(msg.command, ps, src)

    def p(self, i: int) -> float:
        return float(self.params[i - 1])


def _finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


class CommandHost(Protocol):
    """What a command handler may touch of its owner (`sim_bridge.autopilot.Autopilot` is one): the
    vehicle, the parameters, the mission and telemetry tables, and the link's send queue."""

    vehicle: VehicleAPI
    params: ParamTable
    mission: MissionServer
    telemetry: Telemetry
    min_interval_s: float

    def enter_mode(self, mode: FlightMode) -> Result: ...

    def send(self, link: Any, msg: Any) -> None: ...

    def defer(self, link: Any, msgid: int) -> None: ...


class Commands:
    """Dispatch table from MAV_CMD to handler; `ap` is the owning autopilot (vehicle, params, links)."""

    def __init__(self, ap: CommandHost) -> None:
        self.ap = ap
        C = M  # noqa: N806 - reads like the MAVLink names
        self.table: dict[int, Callable[[Cmd, Any], Result]] = {
            C.MAV_CMD_COMPONENT_ARM_DISARM: self.arm_disarm,
            C.MAV_CMD_NAV_TAKEOFF: self.takeoff,
            C.MAV_CMD_NAV_LAND: self.land,
            C.MAV_CMD_NAV_RETURN_TO_LAUNCH: self.rtl,
            C.MAV_CMD_DO_SET_MODE: self.set_mode,
            C.MAV_CMD_DO_REPOSITION: self.reposition,
            C.MAV_CMD_INJECT_FAILURE: self.inject_failure,
            C.MAV_CMD_SET_MESSAGE_INTERVAL: self.set_message_interval,
            C.MAV_CMD_GET_MESSAGE_INTERVAL: self.get_message_interval,
            C.MAV_CMD_REQUEST_MESSAGE: self.request_message,
            C.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self.request_capabilities,
            C.MAV_CMD_GET_HOME_POSITION: self.get_home,
            C.MAV_CMD_MISSION_START: self.mission_start,
            C.MAV_CMD_DO_SET_MISSION_CURRENT: self.set_mission_current,
            C.MAV_CMD_DO_PAUSE_CONTINUE: self.pause_continue,
            C.MAV_CMD_DO_FLIGHTTERMINATION: self.terminate,
            C.MAV_CMD_DO_CHANGE_SPEED: self.change_speed,
        }

    def handle(self, cmd: Cmd, link: Any) -> Result:
        handler = self.table.get(cmd.command)
        if handler is None:
            return UNSUPPORTED, ""
        try:
            return handler(cmd, link)
        except CommandRefused as exc:
            return (TEMP_REJECTED if exc.temporarily else DENIED), exc.reason
        except ValueError as exc:
            return DENIED, str(exc)

    # ------------------------------------------------------------- flight
    def arm_disarm(self, cmd: Cmd, link: Any) -> Result:
        p1 = cmd.p(1)
        v = self.ap.vehicle
        if p1 == 1.0:
            v.arm()
        elif p1 == 0.0:
            v.disarm(force=cmd.p(2) == FORCE_MAGIC)
        else:
            return DENIED, f"arm: param1 must be 0 or 1, got {p1:g}"
        return ACCEPTED, ""

    def takeoff(self, cmd: Cmd, link: Any) -> Result:
        amsl = cmd.p(7)
        if math.isnan(amsl):
            alt = self.ap.params.get("MIS_TAKEOFF_ALT")
        elif math.isfinite(amsl):
            alt = amsl - self.ap.vehicle.state.home.alt_amsl_m
        else:
            return DENIED, "takeoff: altitude is not a number"
        if not 0.5 <= alt <= 500.0:
            return DENIED, f"takeoff: {alt:.1f} m above home is out of range 0.5..500"
        self.ap.vehicle.takeoff(alt)
        return ACCEPTED, ""

    def land(self, cmd: Cmd, link: Any) -> Result:
        self.ap.vehicle.land()
        return ACCEPTED, ""

    def rtl(self, cmd: Cmd, link: Any) -> Result:
        self.ap.vehicle.return_to_launch(self.ap.params.get("RTL_RETURN_ALT"))
        return ACCEPTED, ""

    def set_mode(self, cmd: Cmd, link: Any) -> Result:
        base, main, sub = cmd.p(1), cmd.p(2), cmd.p(3)
        if not _finite(base, main, sub) or not int(base) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return DENIED, "set mode: base mode needs the custom flag (1)"
        mode = FlightMode.from_main_sub(int(main), int(sub))
        if mode is None:
            return DENIED, f"set mode: unknown PX4 mode {int(main)}/{int(sub)}"
        return self.ap.enter_mode(mode)

    def reposition(self, cmd: Cmd, link: Any) -> Result:
        st = self.ap.vehicle.state
        lat, lon, alt = cmd.p(5), cmd.p(6), cmd.p(7)
        if math.isinf(lat) or math.isinf(lon) or math.isinf(alt):
            return DENIED, "reposition: position is not a number"
        if not math.isnan(lat) and not (-90 <= lat <= 90 and -180 <= lon <= 180):
            return DENIED, "reposition: lat/lon out of range"
        rel_frames = (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
        if cmd.frame is not None and cmd.frame not in rel_frames + (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT):
            return DENIED, f"reposition: frame {cmd.frame} not supported (use 0, 3, 5 or 6)"
        if math.isnan(lat) or math.isnan(lon):
            north, east = st.pos_ned[0], st.pos_ned[1]
        else:
            north, east, _ = geo_to_ned(st.home, GeoPoint(lat, lon, st.home.alt_amsl_m))
        if math.isnan(alt):
            alt_rel = -st.pos_ned[2]
        else:
            alt_rel = alt if cmd.frame in rel_frames else alt - st.home.alt_amsl_m
        if math.hypot(north, east) > 100_000:
            return DENIED, "reposition: more than 100 km from home"
        yaw = cmd.p(4)
        self.ap.vehicle.reposition(north, east, alt_rel, math.radians(yaw) if math.isfinite(yaw) else None)
        return ACCEPTED, ""

    def mission_start(self, cmd: Cmd, link: Any) -> Result:
        first = cmd.p(1)
        if math.isfinite(first) and first > 0:
            self.ap.vehicle.set_mission_current(int(first))
        return self.ap.enter_mode(FlightMode.AUTO_MISSION)

    def set_mission_current(self, cmd: Cmd, link: Any) -> Result:
        seq = cmd.p(1)
        if not math.isfinite(seq) or not 0 <= seq < max(1, len(self.ap.mission.items)):
            return DENIED, f"mission current: no item {seq:g}"
        self.ap.vehicle.set_mission_current(int(seq))
        return ACCEPTED, ""

    def pause_continue(self, cmd: Cmd, link: Any) -> Result:
        mode = FlightMode.AUTO_MISSION if cmd.p(1) == 1.0 else FlightMode.AUTO_LOITER
        return self.ap.enter_mode(mode)

    def terminate(self, cmd: Cmd, link: Any) -> Result:
        if cmd.p(1) > 0.5:
            self.ap.vehicle.disarm(force=True)
        return ACCEPTED, ""

    def change_speed(self, cmd: Cmd, link: Any) -> Result:
        """MAVSDK set_current_speed: p2 = horizontal speed (m/s) in AUTO modes; -1/-2 mean no change."""
        speed = cmd.p(2)
        if speed in (-1.0, -2.0):
            return ACCEPTED, ""
        if not math.isfinite(speed) or speed <= 0:
            return DENIED, "change speed: speed must be > 0 m/s"
        self.ap.params.set("MPC_XY_CRUISE", speed)  # ValueError (out of range) -> DENIED with its reason
        return ACCEPTED, ""

    # ------------------------------------------------------------ faults
    def inject_failure(self, cmd: Cmd, link: Any) -> Result:
        if self.ap.params.get("SYS_FAILURE_EN") != 1:
            return DENIED, "failure injection disabled: set SYS_FAILURE_EN to 1"
        unit, ftype, inst = cmd.p(1), cmd.p(2), cmd.p(3)
        if not _finite(unit, ftype, inst) or not 0 <= ftype <= M.FAILURE_TYPE_INTERMITTENT or inst < 0:
            return DENIED, "failure: bad unit/type/instance"
        spec = self._fault_for(int(unit), int(ftype), int(inst), cmd.p(4))
        if not isinstance(spec[0], FaultKind):
            return int(spec[0]), str(spec[1])
        kind, instance, magnitude = spec
        self.ap.vehicle.inject_fault(kind, instance, magnitude)
        return ACCEPTED, f"failure injected: {kind.value} {instance} {magnitude:g}"

    def _fault_for(self, unit: int, ftype: int, inst: int, extra: float) -> tuple[Any, ...]:
        """(FaultKind, instance, magnitude) for a FAILURE_UNIT/TYPE, or a (result, text) refusal."""
        ok = ftype == M.FAILURE_TYPE_OK
        if unit == M.FAILURE_UNIT_SYSTEM_MOTOR:
            if not 1 <= inst <= 6:
                return DENIED, "motor failure: instance must be 1..6"
            if ok:
                return FaultKind.CLEAR, inst, 0.0
            if ftype == M.FAILURE_TYPE_OFF:
                return FaultKind.MOTOR_OFF, inst, 1.0
            # Extension: param4 in (0, 1] gives the thrust loss of a degraded motor.
            loss = extra if math.isfinite(extra) and 0 < extra <= 1 else DEFAULT_MOTOR_LOSS
            return FaultKind.MOTOR_EFFICIENCY, inst, loss
        if unit == M.FAILURE_UNIT_SYSTEM_BATTERY:
            if ok:
                return FaultKind.CLEAR, CLEAR_BATTERY, 0.0
            sag = extra if math.isfinite(extra) and 0 < extra <= 1 else 0.5
            return FaultKind.BATTERY_SAG, 0, sag
        if unit == M.FAILURE_UNIT_SENSOR_GPS:
            if ok:
                return FaultKind.CLEAR, CLEAR_GNSS, 0.0
            if ftype == M.FAILURE_TYPE_OFF:
                return FaultKind.GNSS_OFF, 0, 1.0
            hdop = extra if math.isfinite(extra) and extra > 0 else DEGRADED_HDOP
            return FaultKind.GNSS_DEGRADE, 0, hdop
        if unit in (M.FAILURE_UNIT_SYSTEM_MAVLINK_SIGNAL, M.FAILURE_UNIT_SYSTEM_RC_SIGNAL):
            if ok:
                return FaultKind.CLEAR, CLEAR_RADIO, 0.0
            loss = 1.0 if ftype == M.FAILURE_TYPE_OFF else 0.5
            return FaultKind.RADIO_LOSS, 0, loss
        return UNSUPPORTED, f"failure unit {unit} not simulated (motor 101, battery 100, gps 4, comm 105)"

    # --------------------------------------------------------- messages
    def set_message_interval(self, cmd: Cmd, link: Any) -> Result:
        msgid, interval_us = cmd.p(1), cmd.p(2)
        if not _finite(msgid, interval_us) or int(msgid) not in self.ap.telemetry.encoders:
            return DENIED, f"message interval: message {msgid:g} not streamed"
        if interval_us == 0:
            link.schedule.set_interval(int(msgid), None)
        elif interval_us < 0:
            link.schedule.set_interval(int(msgid), 0.0)
        else:
            link.schedule.set_interval(int(msgid), max(interval_us * 1e-6, self.ap.min_interval_s))
        return ACCEPTED, ""

    def get_message_interval(self, cmd: Cmd, link: Any) -> Result:
        msgid = cmd.p(1)
        if not math.isfinite(msgid) or not 0 <= msgid <= 2**24:
            return DENIED, "message interval: bad message id"
        interval = link.schedule.interval.get(int(msgid))
        us = -1 if interval is None else int(interval * 1e6)
        if int(msgid) not in self.ap.telemetry.encoders:
            us = 0  # MAVLink: 0 = not available
        self.ap.send(link, link.ep.mav.message_interval_encode(int(msgid), us))
        return ACCEPTED, ""

    def request_message(self, cmd: Cmd, link: Any) -> Result:
        msgid = cmd.p(1)
        if not math.isfinite(msgid):
            return DENIED, "request message: bad message id"
        if int(msgid) == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self.request_capabilities(cmd, link)
        if int(msgid) not in self.ap.telemetry.encoders:
            return UNSUPPORTED, ""
        self.ap.defer(link, int(msgid))
        return ACCEPTED, ""

    def request_capabilities(self, cmd: Cmd, link: Any) -> Result:
        self.ap.defer(link, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        return ACCEPTED, ""

    def get_home(self, cmd: Cmd, link: Any) -> Result:
        self.ap.defer(link, M.MAVLINK_MSG_ID_HOME_POSITION)
        return ACCEPTED, ""
