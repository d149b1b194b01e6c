"""The physical vehicle and the state every layer of `sim_bridge.vehicle.Vehicle` shares.

`VehiclePlant` builds and holds the JSBSim body (`fdm`), the motors, the battery, two GNSS receivers, the
inertial reference and the flight core's NAV, the IMU, the ESC telemetry, the radio link and the wind, the
cascaded controller (`ctrl`, its limits folded from the MPC_* parameters), and the state the other layers
read and change: time, armed, landed, crashed, mode, the navigation estimate's error, the message queue.
It updates the sensors (`_update_sensors`, 10 Hz: GNSS epoch and NAV, radio, gusts, battery warnings).

Randomness: one SeedSequence([seed, sysid]) split into independent streams (GNSS, IMU, radio, wind, ESC,
GNSS 2, inertial), so sensor reads that happen only on demand (IMU, ESC telemetry) never change the trajectory.
"""

from __future__ import annotations

import math

import numpy as np

from sim_bridge.api import BatteryState, FlightMode, GeoPoint, GnssState, RadioState, VehicleState
from sim_bridge.control import LIMIT_ACCEL, ControlGains, FlightController, rotor_geometry
from sim_bridge.fdm import ARM_M, IXX, IYY, IZZ, MASS_KG, HexaFdm
from sim_bridge.guidance import Guidance
from sim_bridge.models import (
    Battery,
    BatteryParams,
    EscTelemetry,
    Gnss,
    GnssNav,
    GnssParams,
    Imu,
    ImuParams,
    InertialVelocity,
    MotorBank,
    MotorParams,
    NavParams,
    RadioLink,
)
from sim_bridge.vehicle_params import PARAM_SPECS, check_param, finite
from sitl_core.radio import RadioParams
from swarm_proto import geo
from swarm_proto.faults import FaultKind

K_Q = 0.016  # rotor drag torque per newton of thrust, m (typical for 15-18" props)
GUIDANCE_PERIOD_S = 0.02  # mode logic, land detector, motor currents and battery at 50 Hz
SENSOR_PERIOD_S = 0.1  # GNSS, radio and gusts at 10 Hz
NAV_TAU_S = 1.0  # how quickly the navigation estimate follows the GNSS error
WIND_MAX = 40.0  # m/s, mean wind a scenario may set


class VehiclePlant:
    """The models, the controller and the shared state; the layers above add faults, telemetry and commands."""

    guidance: Guidance  # built by Vehicle on top of this (it drives the controller through the vehicle)

    def __init__(self, sysid: int, home: GeoPoint, seed: int, dt: float, params: dict[str, float] | None) -> None:
        if not 1 <= sysid <= 255:
            raise ValueError(f"sysid must be 1..255, got {sysid}")
        if not 1.0 / 2000.0 <= dt <= 1.0 / 50.0:
            raise ValueError(f"dt must be 0.5..20 ms, got {dt}")
        self.sysid = sysid
        self.dt = dt
        self.guidance_div = max(1, round(GUIDANCE_PERIOD_S / dt))  # in physics steps
        self.sensor_div = max(1, round(SENSOR_PERIOD_S / dt))
        self.home = home
        self.seed = seed
        self._params = {k: s.default for k, s in PARAM_SPECS.items()}
        for k, v in (params or {}).items():
            check_param(k, v)
            self._params[k] = float(v)
        # Independent streams so that reading the IMU (only on demand) never shifts the GNSS noise.
        # spawn(7)'s first five are spawn(5)'s: the second receiver and the inertial reference change no
        # other stream, so a nominal flight is the one it was with a single receiver.
        streams = np.random.SeedSequence([seed, sysid]).spawn(7)
        self._rng_gnss, self._rng_imu, self._rng_radio, self._rng_wind, rng_esc, rng_gnss2, rng_ins = (
            np.random.default_rng(s) for s in streams
        )
        self.fdm = HexaFdm(home, dt)
        self.motors = MotorBank(self._motor_params(), dt)
        self.battery = Battery(BatteryParams(capacity_mah=self._params["SIM_BAT_CAP"]), dt)
        gnss_hz = 1.0 / (self.sensor_div * dt)
        self.gnss = Gnss(GnssParams(rate_hz=gnss_hz, uere_m=self._params["SIM_GPS_UERE"]), self._rng_gnss)  # receiver 1
        self.gnss2 = Gnss(GnssParams(rate_hz=gnss_hz, uere_m=self._params["SIM_GPS_UERE"]), rng_gnss2)  # receiver 2
        self.ins = InertialVelocity(rng_ins, 1.0 / gnss_hz)
        self.nav = GnssNav(NavParams(), 1.0 / gnss_hz)  # the flight core's NAV: which receiver aids the solution
        # (n1, e1, n2, e2, eph1, eph2, fix1, fix2) as measured at the last epoch: the GNSS_CHANNELS frame
        self._gnss_fixes: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, self.gnss.eph_m, self.gnss2.eph_m, 3, 3)
        self.imu = Imu(ImuParams(), self._rng_imu)
        self.esc = EscTelemetry(rng_esc)
        self.radio = RadioLink(RadioParams(), self._rng_radio)
        mp = self.motors.params
        self.ctrl = FlightController(
            dt, MASS_KG, (IXX, IYY, IZZ), ARM_M, K_Q,
            thrust_min_n=self.motors.k_thrust * mp.rpm_idle ** 2, thrust_max_n=mp.thrust_max_n,
            gains=ControlGains(tilt_max_rad=math.radians(self._params["MPC_TILTMAX_AIR"])),
        )  # fmt: skip
        self._spin = [g[2] * K_Q for g in rotor_geometry(ARM_M)]
        self._t = 0.0
        self._steps = 0
        self._armed = False
        self._landed = True
        self._crashed = False
        self._crash_reason = ""
        self._mode = FlightMode.AUTO_LOITER
        self._vlimit: float | None = None
        self._faults: dict[str, str] = {}
        self._fc_fault: tuple[FaultKind, int, float] | None = None  # FC_* faults: the flight computer's outputs
        self._fc_frozen: list[float] = []
        self._messages: list[tuple[int, str]] = []
        # navigation estimate error (metres), follows the GNSS error through a first-order filter
        self._nav_n = self._nav_e = self._nav_d = 0.0
        self._nav_a = 1.0 - math.exp(-self.sensor_div * dt / NAV_TAU_S)
        # wind: mean + first-order gust process
        self._wind_mean = (0.0, 0.0)
        self._gust_sigma = 0.0
        self._gust = [0.0, 0.0, 0.0]
        self._wind = (0.0, 0.0, 0.0)
        self._landed_time = 0.0
        self._bat_level = 0  # 0 ok, 1 low, 2 critical, 3 cut off: for one-time warnings
        self._state: VehicleState | None = None
        self._esc: tuple[list[float], list[float]] | None = None
        self._esc_step = -1
        self._imu: tuple[tuple[float, float, float], tuple[float, float, float]] = ((0.0,) * 3, (0.0,) * 3)
        self._imu_step = -1
        self.fc_channel = 0  # 0 primary, 1 standby flight computer (switch_flight_computer)
        self.esc_cut = 0  # bit i: the FMU cut the supply of ESC i+1 (cut_motor_power)
        self._gnss_state: GnssState | None = None
        self._battery_state: BatteryState | None = None
        self._radio_state: RadioState | None = None
        m_lat, m_lon = geo.metres_per_radian(home.lat_deg)
        self._deg_per_m_lat = math.degrees(1.0 / m_lat)
        self._deg_per_m_lon = math.degrees(1.0 / m_lon)

    # ------------------------------------------------------------------ the shared state (read by Guidance too)
    @property
    def t(self) -> float:
        return self._t

    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def landed(self) -> bool:
        return self._landed

    @property
    def crashed(self) -> bool:
        return self._crashed

    @property
    def mode(self) -> FlightMode:
        return self._mode

    def param(self, name: str) -> float:
        return self._params[name]

    def est_position(self) -> tuple[float, float, float]:
        f = self.fdm
        return (f.n + self._nav_n, f.e + self._nav_e, f.d + self._nav_d)

    def message(self, severity: int, text: str) -> None:
        """Queue a STATUSTEXT-worthy event (MAV_SEVERITY: 2 critical .. 6 info) for the shim."""
        self._messages.append((severity, text))
        del self._messages[:-50]  # bounded: nobody draining must not grow memory

    def drain_messages(self) -> list[tuple[int, str]]:
        """Events since the last call, oldest first: (MAV_SEVERITY, text)."""
        out, self._messages = self._messages, []
        return out

    def _set_mode(self, mode: FlightMode) -> None:
        if mode is not self._mode:
            self._mode = mode
            self._state = None
        self._apply_limits()

    def _apply_limits(self) -> None:
        """Fold MPC_* params, the mode and the supervisory velocity limit into the controller."""
        p = self._params
        c = self.ctrl
        auto = self._mode is not FlightMode.OFFBOARD
        vxy = min(p["MPC_XY_CRUISE"], p["MPC_XY_VEL_MAX"]) if auto else p["MPC_XY_VEL_MAX"]
        vup = p["MPC_TKO_SPEED"] if self._mode is FlightMode.AUTO_TAKEOFF else p["MPC_Z_VEL_MAX_UP"]
        vdn = p["MPC_Z_VEL_MAX_DN"]
        acc = p["MPC_ACC_HOR"]
        if self._vlimit is not None:
            vxy, vup, vdn = min(vxy, self._vlimit), min(vup, self._vlimit), min(vdn, self._vlimit)
            acc = min(acc, LIMIT_ACCEL)  # supervised (degraded): gentle manoeuvres only
        c.vxy_max, c.vz_up, c.vz_dn, c.acc_slew = vxy, vup, vdn, acc

    def _motor_params(self) -> MotorParams:
        return MotorParams(tau_s=self._params["SIM_MOTOR_TAU"], thrust_max_n=self._params["SIM_MOTOR_TMAX"])

    # ------------------------------------------------------------------ sensors, battery, wind
    def _crash(self, reason: str) -> None:
        if not self._crashed:
            self._crashed = True
            self._crash_reason = reason
            self._armed = False
            self.message(2, f"CRASH: {reason}")

    def _update_sensors(self) -> None:
        """GNSS epoch, navigation error, radio link and wind gusts (10 Hz)."""
        m = self.motors
        m.set_supply_voltage(self.battery.voltage)  # top rpm follows the pack (10 Hz is plenty)
        self._battery_warnings()
        self.ctrl.thrust_max = m.max_thrust_now()  # so the mixer desaturates against the real limit
        self._gnss_state = self._radio_state = None
        g1, g2 = self.gnss, self.gnss2
        g1.update()
        g2.update()
        f = self.fdm
        p1, p2 = (f.n + g1.err_n, f.e + g1.err_e), (f.n + g2.err_n, f.e + g2.err_e)
        self._gnss_fixes = (*p1, *p2, g1.eph_m, g2.eph_m, g1.fix_type, g2.fix_type)
        was = self.nav.excluded
        ch = self.nav.update(p1, p2, g1.fix_type >= 3, g2.fix_type >= 3, g1.eph_m, g2.eph_m, self.ins.measure(f.vn, f.ve))
        for i in (1, 2):
            if self.nav.excluded & ~was & (1 << (i - 1)):
                self.message(3, f"GNSS receiver {i} excluded: inconsistent, off the inertial track")
        g = g1 if ch == 1 else g2
        a = self._nav_a
        if ch:
            self._nav_n += a * (g.err_n - self._nav_n)
            self._nav_e += a * (g.err_e - self._nav_e)
            self._nav_d += a * (0.3 * g.err_d - self._nav_d)  # baro carries the altitude
        else:
            # dead reckoning on the IMU: the horizontal estimate random-walks (~0.3 m/s drift)
            z = self._rng_gnss.standard_normal(2)
            k = 0.3 * math.sqrt(self.sensor_div * self.dt)
            self._nav_n += k * float(z[0])
            self._nav_e += k * float(z[1])
        self.radio.update(math.sqrt(f.n * f.n + f.e * f.e + f.d * f.d))
        if self._gust_sigma > 0.0:
            dtw = self.sensor_div * self.dt
            a_g = math.exp(-dtw / 2.0)
            b_g = self._gust_sigma * math.sqrt(1.0 - a_g * a_g)
            z = self._rng_wind.standard_normal(3)
            for i in range(3):
                self._gust[i] = a_g * self._gust[i] + b_g * float(z[i]) * (0.5 if i == 2 else 1.0)
            self._write_wind()

    def _battery_warnings(self) -> None:
        """STATUSTEXT at PX4's BAT_LOW_THR / BAT_CRIT_THR levels and at the BMS cut-off (once each)."""
        b = self.battery
        level = 3 if b.cutoff else (2 if b.soc < 0.07 else (1 if b.soc < 0.15 else 0))
        if level > self._bat_level:
            text = {1: "Low battery", 2: "Critical battery: land now", 3: "Battery empty: BMS cut-off"}[level]
            self.message(4 if level == 1 else 2, f"{text} ({b.soc:.0%}, {b.voltage:.1f} V)")
        self._bat_level = level

    def set_wind(self, north_ms: float, east_ms: float, gust_ms: float = 0.0) -> None:
        n, e, gst = finite("north_ms", north_ms), finite("east_ms", east_ms), finite("gust_ms", gust_ms)
        if math.hypot(n, e) > WIND_MAX or not 0.0 <= gst <= 20.0:
            raise ValueError(f"wind must be <= {WIND_MAX} m/s and gust 0..20 m/s, got ({n}, {e}), {gst}")
        self._wind_mean = (n, e)
        self._gust_sigma = gst
        if gst == 0.0:
            self._gust = [0.0, 0.0, 0.0]
        self._write_wind()

    def _write_wind(self) -> None:
        wn, we = self._wind_mean
        self._wind = (wn + self._gust[0], we + self._gust[1], self._gust[2])
        self.fdm.set_wind_ned(*self._wind)

    def gnss_used(self) -> Gnss:
        """The receiver the NAV flies on (receiver 1 when it cannot use either): what GNSS and GPS_RAW_INT report."""
        return self.gnss2 if self.nav.channel == 2 else self.gnss
