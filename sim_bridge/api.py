"""The vehicle's surface: what the autopilot shim, the SMI node and the lockstep world may use.

`sim_bridge.vehicle.Vehicle` implements this. Everything outside the flight model (MAVLink shim, SMI
publisher, world, tests) talks to a vehicle only through these names, so the flight model can change
inside without breaking its users.

Frames: positions are local NED metres relative to the vehicle's home (x north, y east, z down);
`home` is the geodetic origin of that frame. Angles in radians, rates in rad/s, speeds in m/s.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

from swarm_proto.errors import SwarmError
from swarm_proto.geo import GeoPoint
from swarm_proto.vehicle import FlightMode

if TYPE_CHECKING:  # the vocabulary lives in swarm_proto.faults; import it from there, not from here
    from swarm_proto.faults import FaultKind


class Allocation(enum.Enum):
    """Control allocation matrix in use (paper §V-D: 'Hex-to-Quad')."""

    HEXA = "hexa"
    HEX_TO_QUAD = "hex_to_quad"


@dataclass
class MissionItem:
    """A waypoint of an uploaded mission, already in the vehicle's local frame."""

    seq: int
    command: int  # MAV_CMD (16 NAV_WAYPOINT, 22 TAKEOFF, 21 LAND, 20 RTL, ...)
    north_m: float
    east_m: float
    alt_rel_m: float  # above home, positive up
    hold_s: float = 0.0
    acceptance_m: float = 1.0


@dataclass
class MotorState:
    rpm_cmd: list[float] = field(default_factory=lambda: [0.0] * 6)
    rpm_meas: list[float] = field(default_factory=lambda: [0.0] * 6)
    current_a: list[float] = field(default_factory=lambda: [0.0] * 6)
    thrust_n: list[float] = field(default_factory=lambda: [0.0] * 6)


@dataclass
class BatteryState:
    voltage_v: float = 0.0
    current_a: float = 0.0
    soc: float = 1.0  # 0..1
    consumed_mah: float = 0.0
    cells: int = 6


@dataclass
class GnssState:
    fix_type: int = 3  # GPS_FIX_TYPE: 0 none .. 3 3D
    satellites: int = 14
    hdop: float = 0.8
    vdop: float = 1.1
    lat_deg: float = 0.0  # measured (noisy) position
    lon_deg: float = 0.0
    alt_amsl_m: float = 0.0
    eph_m: float = 0.5


@dataclass
class RadioState:
    snr_db: float = 30.0
    rssi_dbm: float = -60.0
    loss: float = 0.0  # current packet loss probability 0..1


@dataclass
class VehicleState:
    """Snapshot after the last physics step. The vehicle owns it; readers must not mutate it."""

    t: float = 0.0  # simulated seconds since the vehicle started
    pos_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)  # true position
    vel_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    euler: tuple[float, float, float] = (0.0, 0.0, 0.0)  # roll, pitch, yaw
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)  # w, x, y, z body->NED
    rates: tuple[float, float, float] = (0.0, 0.0, 0.0)  # p, q, r body
    accel_body: tuple[float, float, float] = (0.0, 0.0, -9.81)
    geo: GeoPoint = GeoPoint(0.0, 0.0, 0.0)  # true geodetic position
    home: GeoPoint = GeoPoint(0.0, 0.0, 0.0)
    armed: bool = False
    landed: bool = True
    mode: FlightMode = FlightMode.AUTO_LOITER
    allocation: Allocation = Allocation.HEXA
    velocity_limit: float | None = None  # m/s cap currently applied by the controller
    crashed: bool = False
    crash_reason: str = ""
    mission_current: int = 0
    mission_reached: int = -1
    motors: MotorState = field(default_factory=MotorState)
    battery: BatteryState = field(default_factory=BatteryState)
    gnss: GnssState = field(default_factory=GnssState)
    radio: RadioState = field(default_factory=RadioState)
    fcs_ok: bool = True  # flight control system self-check (rate loop alive, no NaN)
    # --- added by sim_bridge.vehicle (append-only; defaults keep older constructors working) ---
    pos_est_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)  # the autopilot's estimate (GNSS-aided)
    vel_est_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gyro_meas: tuple[float, float, float] = (0.0, 0.0, 0.0)  # IMU with noise and bias, rad/s
    accel_meas: tuple[float, float, float] = (0.0, 0.0, -9.81)  # IMU specific force with noise, m/s^2
    failed_motor: int | None = None  # the rotor hex-to-quad switched off (its opposite is off too)
    mission_count: int = 0
    mission_finished: bool = False  # last item reached (PX4 then loiters in AUTO_MISSION)
    faults: tuple[str, ...] = ()  # active injected faults, e.g. ("motor_efficiency:5:0.40",)
    wind_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)  # current wind incl. gust, m/s


class CommandRefused(SwarmError):
    """A vehicle command that cannot be carried out now. `reason` is shown to the user (STATUSTEXT)."""

    def __init__(self, reason: str, temporarily: bool = True) -> None:
        super().__init__(reason)
        self.reason = reason
        self.temporarily = temporarily  # maps to MAV_RESULT_TEMPORARILY_REJECTED vs DENIED


class VehicleAPI(Protocol):
    """What a vehicle offers. Commands raise CommandRefused (with a reason) or ValueError (out of range)."""

    dt: float  # physics step, s

    @property
    def state(self) -> VehicleState: ...

    def step(self) -> None:
        """Advance physics, sensors and controller by one `dt`."""

    # --- commands from the autopilot shim (GCS/MAVSDK) or the FMU (supervisory) ---
    def arm(self) -> None: ...
    def disarm(self, force: bool = False) -> None: ...
    def set_mode(self, mode: FlightMode) -> None: ...
    def takeoff(self, alt_rel_m: float | None = None) -> None: ...
    def land(self) -> None: ...
    def return_to_launch(self, alt_rel_m: float | None = None) -> None: ...
    def reposition(self, north_m: float, east_m: float, alt_rel_m: float, yaw: float | None = None) -> None: ...
    def set_position_setpoint(self, north_m: float, east_m: float, down_m: float, yaw: float | None = None) -> None: ...
    def set_velocity_setpoint(self, vn: float, ve: float, vd: float, yaw_rate: float | None = None) -> None: ...
    def set_mission(self, items: list[MissionItem]) -> None: ...
    def set_mission_current(self, seq: int) -> None: ...
    def set_velocity_limit(self, v_max: float | None) -> None: ...
    def set_allocation(self, allocation: Allocation, failed_motor: int | None = None) -> None: ...
    def inject_fault(self, kind: FaultKind, instance: int = 0, magnitude: float = 1.0) -> None: ...
    def set_wind(self, north_ms: float, east_ms: float, gust_ms: float = 0.0) -> None: ...
    def set_param(self, name: str, value: float) -> None: ...
    def get_params(self) -> dict[str, float]: ...
