"""Telemetry the autopilot shim streams: one encoder per message, rate profiles, per-link schedules.

Encoders read the vehicle's `VehicleState` snapshot and return a pymavlink message object; the caller
packs it once per link (each link has its own sequence numbers and signing). Rates are in simulated
time, like PX4's: at a speed factor of 5 a 50 Hz stream arrives at 250 Hz of wall time.

Two profiles:
- `GCS_PROFILE` is PX4-like for a ground station or MAVSDK link (attitude 50 Hz, position 50 Hz,
  SYS_STATUS 2 Hz). Clients change it per link with MAV_CMD_SET_MESSAGE_INTERVAL.
- `FMU_PROFILE` is for the internal FMU link in lockstep, where 4+ agents run at ≥10× real time and
  pymavlink encoding (~9 µs a message) would dominate: only what the gateway needs, at 1-10 Hz.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from sim_bridge.api import FlightMode, VehicleState
from swarm_proto.geo import ned_to_geo

M = mavlink2

# MAV_SYS_STATUS_SENSOR bits the shim reports (PX4 reports these for a multicopter without RC).
SENSOR_GYRO = M.MAV_SYS_STATUS_SENSOR_3D_GYRO
SENSOR_ACCEL = M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
SENSOR_MAG = M.MAV_SYS_STATUS_SENSOR_3D_MAG
SENSOR_BARO = M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
SENSOR_GPS = M.MAV_SYS_STATUS_SENSOR_GPS  # 32
SENSOR_MOTORS = M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
SENSOR_AHRS = M.MAV_SYS_STATUS_AHRS
SENSOR_BATTERY = M.MAV_SYS_STATUS_SENSOR_BATTERY
SENSOR_PREARM = M.MAV_SYS_STATUS_PREARM_CHECK  # 0x10000000
SENSORS_PRESENT = (
    SENSOR_GYRO | SENSOR_ACCEL | SENSOR_MAG | SENSOR_BARO | SENSOR_GPS | SENSOR_MOTORS | SENSOR_AHRS
    | SENSOR_BATTERY | SENSOR_PREARM
)
EPH_MAX_M = 5.0  # PX4's position failsafe threshold (FACTS: EPH 5 m)
BATTERY_LOW_SOC = 0.15

# Message ids by name, so the rest of the code reads like MAVLink.
HEARTBEAT = M.MAVLINK_MSG_ID_HEARTBEAT
SYS_STATUS = M.MAVLINK_MSG_ID_SYS_STATUS
GPS_RAW_INT = M.MAVLINK_MSG_ID_GPS_RAW_INT
GLOBAL_POSITION_INT = M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
LOCAL_POSITION_NED = M.MAVLINK_MSG_ID_LOCAL_POSITION_NED
ATTITUDE = M.MAVLINK_MSG_ID_ATTITUDE
ATTITUDE_QUATERNION = M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
EXTENDED_SYS_STATE = M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
HOME_POSITION = M.MAVLINK_MSG_ID_HOME_POSITION
BATTERY_STATUS = M.MAVLINK_MSG_ID_BATTERY_STATUS
VFR_HUD = M.MAVLINK_MSG_ID_VFR_HUD
MISSION_CURRENT = M.MAVLINK_MSG_ID_MISSION_CURRENT
SYSTEM_TIME = M.MAVLINK_MSG_ID_SYSTEM_TIME

GCS_PROFILE: dict[int, float] = {
    HEARTBEAT: 1.0,
    SYS_STATUS: 2.0,
    GPS_RAW_INT: 5.0,
    GLOBAL_POSITION_INT: 50.0,
    LOCAL_POSITION_NED: 25.0,
    ATTITUDE: 50.0,
    ATTITUDE_QUATERNION: 50.0,
    EXTENDED_SYS_STATE: 5.0,
    HOME_POSITION: 0.5,
    BATTERY_STATUS: 1.0,
    VFR_HUD: 4.0,
    MISSION_CURRENT: 1.0,
    SYSTEM_TIME: 1.0,
}
FMU_PROFILE: dict[int, float] = {
    HEARTBEAT: 2.0,
    SYS_STATUS: 1.0,
    GLOBAL_POSITION_INT: 10.0,
    LOCAL_POSITION_NED: 10.0,
    ATTITUDE: 10.0,
    EXTENDED_SYS_STATE: 2.0,
    BATTERY_STATUS: 1.0,
    GPS_RAW_INT: 2.0,
    HOME_POSITION: 0.2,
    MISSION_CURRENT: 1.0,
}
PROFILES = {"gcs": GCS_PROFILE, "api": GCS_PROFILE, "fmu": FMU_PROFILE}

_AUTO_BASE = M.MAV_MODE_FLAG_AUTO_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
_BASE_FLAGS = {
    FlightMode.MANUAL: M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED,
    FlightMode.POSCTL: M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED,
    FlightMode.OFFBOARD: _AUTO_BASE,
}


def landed_state(st: VehicleState) -> int:
    if st.landed:
        return M.MAV_LANDED_STATE_ON_GROUND
    if st.mode is FlightMode.AUTO_TAKEOFF:
        return M.MAV_LANDED_STATE_TAKEOFF
    if st.mode is FlightMode.AUTO_LAND:
        return M.MAV_LANDED_STATE_LANDING
    return M.MAV_LANDED_STATE_IN_AIR


def sensor_health(st: VehicleState, fmu_health: tuple[int, int, int] | None = None) -> int:
    """SYS_STATUS health bits: what PX4's own estimator and checks would say about this state, and, when
    the Safety Monitor's health vector is known, its verdict: sigma_nav not NOMINAL clears GPS and AHRS,
    sigma_prop not NOMINAL clears MOTOR_OUTPUTS (and BATTERY when FAILED), any non-NOMINAL clears PREARM."""
    gnss = st.gnss
    # GEOFENCE is not present, but its health bit says "no breach": MAVProxy reads the bit regardless.
    bits = SENSOR_GYRO | SENSOR_ACCEL | SENSOR_MAG | SENSOR_BARO | SENSOR_AHRS | M.MAV_SYS_STATUS_GEOFENCE
    gps_ok = gnss.fix_type >= 3 and gnss.eph_m <= EPH_MAX_M
    if gps_ok:
        bits |= SENSOR_GPS
    if not st.crashed and st.fcs_ok:
        bits |= SENSOR_MOTORS
    if st.battery.soc > BATTERY_LOW_SOC:
        bits |= SENSOR_BATTERY
    if gps_ok and st.fcs_ok and not st.crashed and st.battery.soc > BATTERY_LOW_SOC:
        bits |= SENSOR_PREARM
    if fmu_health is not None:
        nav, prop, comm = fmu_health
        if nav:
            bits &= ~(SENSOR_GPS | SENSOR_AHRS)
        if prop:
            bits &= ~SENSOR_MOTORS
        if prop >= 2:
            bits &= ~SENSOR_BATTERY
        if nav or prop or comm:
            bits &= ~SENSOR_PREARM
    return bits


def _cdeg(rad: float) -> int:
    return int(math.degrees(rad) * 100.0) % 36000


def _e7(deg: float) -> int:
    return int(round(deg * 1e7))


def _i16(x: float) -> int:
    return max(-32768, min(32767, int(x)))


class Telemetry:
    """Encoders of the streamed messages. `mission_total` is set by the mission server."""

    def __init__(self, sysid: int) -> None:
        self.sysid = sysid
        self.mission_total = 0
        self.epoch_unix = 0.0  # SYSTEM_TIME's Unix time at now=0; the process sets the real one
        # Where the FMU's health vector comes from (sim_bridge.smi_node.SmiNode), if this vehicle has one.
        self.fmu_health: Callable[[], tuple[int, int, int] | None] = lambda: None
        self.encoders: dict[int, Callable[[Any, VehicleState, float], Any]] = {
            HEARTBEAT: self.heartbeat,
            SYS_STATUS: self.sys_status,
            GPS_RAW_INT: self.gps_raw_int,
            GLOBAL_POSITION_INT: self.global_position_int,
            LOCAL_POSITION_NED: self.local_position_ned,
            ATTITUDE: self.attitude,
            ATTITUDE_QUATERNION: self.attitude_quaternion,
            EXTENDED_SYS_STATE: self.extended_sys_state,
            HOME_POSITION: self.home_position,
            BATTERY_STATUS: self.battery_status,
            VFR_HUD: self.vfr_hud,
            MISSION_CURRENT: self.mission_current,
            SYSTEM_TIME: self.system_time,
        }

    def heartbeat(self, mav: Any, st: VehicleState, now: float) -> Any:
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | _BASE_FLAGS.get(st.mode, _AUTO_BASE)
        if st.armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        if st.crashed or not st.fcs_ok:
            status = M.MAV_STATE_EMERGENCY
        else:
            status = M.MAV_STATE_ACTIVE if st.armed else M.MAV_STATE_STANDBY
        return mav.heartbeat_encode(M.MAV_TYPE_HEXAROTOR, M.MAV_AUTOPILOT_PX4, base, st.mode.custom_mode, status, 3)

    def sys_status(self, mav: Any, st: VehicleState, now: float) -> Any:
        b = st.battery
        return mav.sys_status_encode(
            SENSORS_PRESENT, SENSORS_PRESENT, sensor_health(st, self.fmu_health()), 250,
            int(b.voltage_v * 1000) & 0xFFFF, _i16(b.current_a * 100), int(max(0.0, min(1.0, b.soc)) * 100),
            0, 0, 0, 0, 0, 0,
        )

    def gps_raw_int(self, mav: Any, st: VehicleState, now: float) -> Any:
        g = st.gnss
        vn, ve, _ = st.vel_ned
        cog = _cdeg(math.atan2(ve, vn)) if vn * vn + ve * ve > 0.01 else 65535
        return mav.gps_raw_int_encode(
            int(now * 1e6), g.fix_type, _e7(g.lat_deg), _e7(g.lon_deg), int(g.alt_amsl_m * 1000),
            min(65535, int(g.hdop * 100)), min(65535, int(g.vdop * 100)),
            min(65535, int(math.hypot(vn, ve) * 100)), cog, min(255, g.satellites),
            0, min(2**32 - 1, int(g.eph_m * 1000)), min(2**32 - 1, int(g.eph_m * 1500)), 0, 0, 0,
        )

    # Positions are the autopilot's estimate (`pos_est_ned`), as PX4 reports its EKF, not the truth.
    def global_position_int(self, mav: Any, st: VehicleState, now: float) -> Any:
        vn, ve, vd = st.vel_est_ned
        g = ned_to_geo(st.home, *st.pos_est_ned)
        return mav.global_position_int_encode(
            int(now * 1000) & 0xFFFFFFFF, _e7(g.lat_deg), _e7(g.lon_deg), int(g.alt_amsl_m * 1000),
            int(-st.pos_est_ned[2] * 1000), _i16(vn * 100), _i16(ve * 100), _i16(vd * 100), _cdeg(st.euler[2]),
        )

    def local_position_ned(self, mav: Any, st: VehicleState, now: float) -> Any:
        return mav.local_position_ned_encode(int(now * 1000) & 0xFFFFFFFF, *st.pos_est_ned, *st.vel_est_ned)

    def attitude(self, mav: Any, st: VehicleState, now: float) -> Any:
        return mav.attitude_encode(int(now * 1000) & 0xFFFFFFFF, *st.euler, *st.rates)

    def attitude_quaternion(self, mav: Any, st: VehicleState, now: float) -> Any:
        return mav.attitude_quaternion_encode(int(now * 1000) & 0xFFFFFFFF, *st.quat, *st.rates, [0.0] * 4)

    def extended_sys_state(self, mav: Any, st: VehicleState, now: float) -> Any:
        return mav.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, landed_state(st))

    def home_position(self, mav: Any, st: VehicleState, now: float) -> Any:
        h = st.home
        return mav.home_position_encode(
            _e7(h.lat_deg), _e7(h.lon_deg), int(h.alt_amsl_m * 1000), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
            0.0, 0.0, 0.0, int(now * 1e6),
        )

    def battery_status(self, mav: Any, st: VehicleState, now: float) -> Any:
        b = st.battery
        cells = max(1, min(10, b.cells))
        cell_mv = min(65534, int(b.voltage_v / cells * 1000))
        voltages = [cell_mv] * cells + [65535] * (10 - cells)
        soc = max(0.0, min(1.0, b.soc))
        charge = M.MAV_BATTERY_CHARGE_STATE_OK if soc > BATTERY_LOW_SOC else M.MAV_BATTERY_CHARGE_STATE_LOW
        return mav.battery_status_encode(
            0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, 32767, voltages, _i16(b.current_a * 100),
            int(b.consumed_mah), -1, int(soc * 100), 0, charge, [0, 0, 0, 0], 0, 0,
        )

    def vfr_hud(self, mav: Any, st: VehicleState, now: float) -> Any:
        vn, ve, vd = st.vel_ned
        gs = math.hypot(vn, ve)
        heading = int(math.degrees(st.euler[2])) % 360
        return mav.vfr_hud_encode(gs, gs, heading, 0, st.home.alt_amsl_m - st.pos_est_ned[2], -vd)

    def mission_current(self, mav: Any, st: VehicleState, now: float) -> Any:
        return mav.mission_current_encode(max(0, min(65535, st.mission_current)), self.mission_total, 0, 0)

    def system_time(self, mav: Any, st: VehicleState, now: float) -> Any:
        return mav.system_time_encode(int((self.epoch_unix + now) * 1e6), int(now * 1000) & 0xFFFFFFFF)


class StreamSchedule:
    """Which messages one link gets and when, counted in transmit ticks.

    Every interval is a whole number of ticks and every stream starts at tick 0, so streams of related
    rates (10, 2, 1 Hz on a 50 Hz tick) fall on the same ticks: the vehicle's state snapshot is then
    built once for all of them (floating-point due times drift apart and cost a snapshot each)."""

    def __init__(self, rates_hz: dict[int, float], tick_s: float) -> None:
        self.tick_s = tick_s
        self.default = {mid: self._ticks(1.0 / hz) for mid, hz in rates_hz.items() if hz > 0}
        self.every: dict[int, int] = dict(self.default)

    def _ticks(self, interval_s: float) -> int:
        return max(1, round(interval_s / self.tick_s))

    @property
    def interval(self) -> dict[int, float]:
        """Current interval of each stream, seconds."""
        return {mid: n * self.tick_s for mid, n in self.every.items()}

    def set_interval(self, msgid: int, interval_s: float | None) -> None:
        """None restores the default; 0 or less stops the stream."""
        if interval_s is None:
            if msgid in self.default:
                self.every[msgid] = self.default[msgid]
            else:
                self.every.pop(msgid, None)
        elif interval_s <= 0:
            self.every.pop(msgid, None)
        else:
            self.every[msgid] = self._ticks(interval_s)

    def due(self, tick: int) -> list[int]:
        """Message ids to send on this tick."""
        return [mid for mid, n in self.every.items() if tick % n == 0]
