"""One simulated hexacopter: JSBSim body + motor/battery/GNSS/IMU/radio models + PX4-like autopilot.

`Vehicle` implements `sim_bridge.api.VehicleAPI`. Time advances only in `step()` (one physics dt);
nothing here reads the wall clock, so the same seed and the same command sequence give the same
trajectory whether the caller paces it in real time or in lockstep.

Rates: physics, rotor dynamics and the cascaded controller run every step (250 Hz at the default
dt); mode logic (guidance), the land detector, motor currents and the battery at 50 Hz; GNSS, radio
and gusts at 10 Hz. The autopilot flies on its navigation estimate (true state + a GNSS-driven
error), so GNSS faults move the vehicle the way they would on a real one. Randomness: one
SeedSequence([seed, sysid]) split into independent streams (GNSS, IMU, radio, wind, ESC), so sensor
reads that happen only on demand (IMU, ESC telemetry) never change the trajectory.

Beyond VehicleAPI: `advance(seconds)`, `drain_messages()` (STATUSTEXT-worthy events),
`motor_telemetry()` (cheap 250 Hz motor sample) and PARAM_SPECS (names, defaults, ranges).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim_bridge.api import (
    Allocation,
    BatteryState,
    CommandRefused,
    FlightMode,
    GeoPoint,
    GnssState,
    MissionItem,
    MotorState,
    RadioState,
    VehicleState,
)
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
    RadioParams,
)
from swarm_proto import geo
from swarm_proto.faults import FaultKind

DEFAULT_HOME = GeoPoint(47.397742, 8.545594, 488.0)  # PX4 SITL's default home (Zurich)
K_Q = 0.016  # rotor drag torque per newton of thrust, m (typical for 15-18" props)
GUIDANCE_PERIOD_S = 0.02  # mode logic, land detector, motor currents and battery at 50 Hz
SENSOR_PERIOD_S = 0.1  # GNSS, radio and gusts at 10 Hz
NAV_TAU_S = 1.0  # how quickly the navigation estimate follows the GNSS error
ZERO6 = (0.0,) * 6
PI = math.pi
TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class ParamSpec:
    default: float
    lo: float
    hi: float
    doc: str
    integer: bool = False  # an INT32 parameter in PX4: only whole values


# PX4 names where PX4 has the parameter; SIM_* for the simulated airframe itself.
PARAM_SPECS: dict[str, ParamSpec] = {
    "MIS_TAKEOFF_ALT": ParamSpec(10.0, 0.5, 500.0, "takeoff altitude above home, m"),
    "RTL_RETURN_ALT": ParamSpec(30.0, 0.0, 500.0, "RTL cruise altitude above home, m"),
    "MPC_XY_CRUISE": ParamSpec(5.0, 0.5, 20.0, "horizontal speed in AUTO modes, m/s"),
    "MPC_XY_VEL_MAX": ParamSpec(12.0, 0.5, 20.0, "horizontal speed limit, m/s"),
    "MPC_Z_VEL_MAX_UP": ParamSpec(3.0, 0.5, 8.0, "climb rate limit, m/s"),
    "MPC_Z_VEL_MAX_DN": ParamSpec(1.5, 0.5, 4.0, "descent rate limit, m/s"),
    "MPC_TKO_SPEED": ParamSpec(1.5, 0.5, 5.0, "takeoff climb rate, m/s"),
    "MPC_LAND_SPEED": ParamSpec(0.7, 0.2, 2.0, "final landing descent rate, m/s"),
    "MPC_LAND_ALT1": ParamSpec(5.0, 0.5, 50.0, "below this height the descent slows to MPC_LAND_SPEED, m"),
    "MPC_ACC_HOR": ParamSpec(10.0, 0.5, 15.0, "velocity-setpoint slew, m/s^2 (10: setpoints pass as in PX4 offboard)"),
    # 28 deg (PX4: 45) keeps manoeuvre peaks under the paper's 30 deg containment line.
    "MPC_TILTMAX_AIR": ParamSpec(28.0, 10.0, 60.0, "tilt limit, deg"),
    "NAV_ACC_RAD": ParamSpec(1.0, 0.2, 50.0, "default waypoint acceptance radius, m"),
    "COM_DISARM_LAND": ParamSpec(2.0, 0.0, 20.0, "auto-disarm this long after touchdown, s (0: at once)"),
    "COM_DISARM_PRFLT": ParamSpec(10.0, 0.0, 60.0, "auto-disarm if armed but not taken off, s (0: never)"),
    "COM_OF_LOSS_T": ParamSpec(0.5, 0.1, 10.0, "offboard setpoint timeout before hold, s"),
    "SYS_FAILURE_EN": ParamSpec(0.0, 0.0, 1.0, "allow MAV_CMD_INJECT_FAILURE (checked by the shim)"),
    # The flight core's own geofence (sim_bridge.flight_fence), PX4 names, ranges and defaults.
    "GF_ACTION": ParamSpec(1.0, 0.0, 5.0, "geofence breach: 0 none, 1 warn, 2 hold, 3 return, 4 terminate, 5 land",
                           integer=True),
    "GF_MAX_HOR_DIST": ParamSpec(0.0, 0.0, 10000.0, "geofence: max horizontal distance from home, m (0: off)"),
    "GF_MAX_VER_DIST": ParamSpec(0.0, 0.0, 10000.0, "geofence: max height above home, m (0: off)"),
    "CBRK_FLIGHTTERM": ParamSpec(121212.0, 0.0, 121212.0, "121212: flight termination disabled (PX4 breaker)",
                                 integer=True),
    "SIM_MOTOR_TAU": ParamSpec(0.05, 0.005, 0.5, "motor rpm time constant, s"),
    "SIM_MOTOR_TMAX": ParamSpec(40.0, 20.0, 80.0, "thrust of one motor at full rpm, N"),
    "SIM_BAT_CAP": ParamSpec(16000.0, 1000.0, 50000.0, "battery capacity, mAh"),
    "SIM_GPS_UERE": ParamSpec(0.6, 0.05, 5.0, "GNSS horizontal error per unit HDOP, m"),
}

_WIND_MAX = 40.0


class Vehicle:
    """A hexacopter with a PX4-like autopilot. See `sim_bridge.api.VehicleAPI` for the contract."""

    def __init__(
        self,
        sysid: int = 1,
        home: GeoPoint = DEFAULT_HOME,
        seed: int = 0,
        dt: float = 1.0 / 250.0,
        params: dict[str, float] | None = None,
    ) -> None:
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
            self._check_param(k, v)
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
        self.guidance = Guidance(self)
        self._apply_limits()

    # ------------------------------------------------------------------ helpers used by Guidance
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

    # ---------------------------------------------------------------------------------- physics
    def step(self) -> None:
        """Advance physics, sensors, guidance and controller by one dt."""
        self._steps += 1
        self._t = self._steps * self.dt  # no accumulated float drift over long runs
        self._state = None
        if self._steps % self.sensor_div == 0:
            self._update_sensors()
        if self._crashed:
            return  # the wreck stays where it hit (an inverted body has no skids to stop on)
        if self._steps % self.guidance_div == 0:
            self.battery.update(self.motors.update_currents(self.guidance_div * self.dt), self.guidance_div)
            self._battery_state = None
            self.guidance.update()
            self._check_landed()
        f = self.fdm
        m = self.motors
        if not self._armed:
            m.update(ZERO6)
        elif self.guidance._idle:
            self.ctrl.reset(f.vn, f.ve)
            m.drive(ZERO6, self.ctrl._active)  # zero thrust demand = idle rpm on the active rotors
        else:
            c = self.ctrl
            thrust = c.update(
                f.n + self._nav_n, f.e + self._nav_e, f.d + self._nav_d,
                f.vn, f.ve, f.vd, f.phi, f.theta, f.psi, f.p, f.q, f.r,
            )  # fmt: skip
            if self._fc_fault is not None:
                thrust = self._fc_output(thrust)
            if c._n_active == 6:
                m.drive6(thrust)
            else:
                m.drive(thrust, c._active)
        t = m.thrust
        s = self._spin
        yaw = s[0] * t[0] + s[1] * t[1] + s[2] * t[2] + s[3] * t[3] + s[4] * t[4] + s[5] * t[5]
        if not f.step(t[0], t[1], t[2], t[3], t[4], t[5], yaw):
            self._crash("physics diverged (vehicle tumbled)")

    def _fc_output(self, thrust: list[float]) -> list[float]:
        """What a faulty flight computer sends the ESCs instead of its controller's demand (FC_* faults).
        The ESCs do as told, so the rpm they report matches the (wrong) command."""
        kind, inst, mag = self._fc_fault  # type: ignore[misc]
        if kind is FaultKind.FC_OUTPUT_FROZEN:
            if not self._fc_frozen:
                self._fc_frozen = list(thrust)
            return self._fc_frozen
        out = list(thrust)
        if kind is FaultKind.FC_ALLOC_WRONG:
            out[inst - 1] *= mag
        elif kind is FaultKind.FC_OUTPUT_SATURATED:
            out[inst - 1] = mag * self.ctrl.thrust_max
        elif kind is FaultKind.FC_OUTPUT_INVERTED:
            act = self.ctrl._active
            live = [i for i in range(6) if act[i]]
            mean = sum(out[i] for i in live) / len(live)
            for i in live:
                out[i] = 2.0 * mean - out[i]
        return out

    def advance(self, seconds: float) -> None:
        """Step for `seconds` of simulated time (lockstep callers and tests)."""
        for _ in range(int(round(seconds / self.dt))):
            self.step()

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

    def _write_wind(self) -> None:
        wn, we = self._wind_mean
        self._wind = (wn + self._gust[0], we + self._gust[1], self._gust[2])
        self.fdm.set_wind_ned(*self._wind)

    def _check_landed(self) -> None:
        """Land detector (50 Hz): skids loaded and no vertical motion means landed."""
        f = self.fdm
        wow = f.weight_on_wheels()
        tilt = math.acos(max(-1.0, min(1.0, math.cos(f.phi) * math.cos(f.theta))))
        if wow and tilt > math.radians(70.0):
            self._crash("flipped over on the ground")
            return
        if f.d > 0.25:  # CG below skid height: the frame itself hit the ground
            self._crash(f"struck the ground at {f.vd:.1f} m/s, tilt {math.degrees(tilt):.0f} deg")
            return
        if self._landed:
            if not wow and f.d < -0.1:
                self._landed = False
                self.guidance.on_takeoff()
        elif wow and abs(f.vd) < 0.5 and f.vn * f.vn + f.ve * f.ve < 1.0:
            self._landed_time += self.guidance_div * self.dt
            if self._landed_time >= 0.3:
                self._landed = True
                self._landed_time = 0.0
                self.guidance.on_touchdown()
        else:
            self._landed_time = 0.0
            if wow and f.vd > 4.0:
                self._crash(f"hard impact at {f.vd:.1f} m/s")

    # ---------------------------------------------------------------------------------- state
    @property
    def state(self) -> VehicleState:
        """Snapshot after the last step (built on first read after a step; do not mutate)."""
        if self._state is None:
            self._state = self._build_state()
        return self._state

    def _build_state(self) -> VehicleState:
        # Readers (the SMI node) may take a snapshot every step, so this is kept lean: slow-changing
        # parts (GNSS, radio: 10 Hz; battery: 50 Hz) are cached and rebuilt only after they change.
        f = self.fdm
        m = self.motors
        psi = (f.psi + PI) % TWO_PI - PI
        accel = f.specific_force_body() if f.ok else (0.0, 0.0, 0.0)
        rates = (f.p, f.q, f.r)
        vel = (f.vn, f.ve, f.vd)
        gyro, acc_meas = self._imu_sample()
        gd = self.guidance
        home = self.home
        if self._gnss_state is None:
            self._gnss_state = self._build_gnss_state()
        if self._battery_state is None:
            b = self.battery
            self._battery_state = BatteryState(b.voltage, b.current, b.soc_reported, b.consumed_mah, b.params.cells)
        if self._radio_state is None:
            r = self.radio
            self._radio_state = RadioState(r.snr_db, r.rssi_dbm, r.loss)
        return VehicleState(
            self._t,
            (f.n, f.e, f.d),
            vel,
            (f.phi, f.theta, psi),
            _euler_to_quat(f.phi, f.theta, psi),
            rates,
            accel,
            GeoPoint(
                home.lat_deg + f.n * self._deg_per_m_lat, home.lon_deg + f.e * self._deg_per_m_lon,
                home.alt_amsl_m - f.d,
            ),
            home,
            self._armed,
            self._landed,
            self._mode,
            self.ctrl.allocation,
            self._vlimit,
            self._crashed,
            self._crash_reason,
            gd.mission_current,
            gd.mission_reached,
            MotorState(list(m.rpm_cmd), *self._esc_sample(), list(m.thrust)),
            self._battery_state,
            self._gnss_state,
            self._radio_state,
            f.ok and not self._crashed,
            (f.n + self._nav_n, f.e + self._nav_e, f.d + self._nav_d),
            vel,
            gyro,
            acc_meas,
            self.ctrl.failed_motor,
            len(gd.mission),
            gd.mission_finished,
            tuple(self._faults.values()),
            self._wind,
        )  # fmt: skip  (positional: VehicleState's field order, about 2x faster than keywords)

    def _esc_sample(self) -> tuple[list[float], list[float]]:
        """ESC telemetry (rpm, current) of this step: drawn once, shared by state and motor_telemetry."""
        if self._esc is None or self._esc_step != self._steps:
            self._esc = self.esc.measure(self.motors.rpm, self.motors.current)
            self._esc_step = self._steps
        return self._esc

    def _imu_sample(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """IMU (gyro, specific force) of this step: drawn once, shared by state and rate_telemetry."""
        if self._imu_step != self._steps:
            f = self.fdm
            self._imu = self.imu.measure((f.p, f.q, f.r), f.specific_force_body() if f.ok else (0.0, 0.0, 0.0))
            self._imu_step = self._steps
        return self._imu

    def switch_flight_computer(self) -> None:
        """Hand the motors to the standby computer of the dual-redundant flight core (paper Fig. 3): it
        runs its own controller, so an output fault of the active one (FC_*) stays behind. One way only."""
        self.fc_channel = 1
        self._fc_fault = None
        self._faults.pop("fc", None)
        self.message(2, "Flight computer: standby channel active")

    def cut_motor_power(self, motor: int) -> None:
        """The FMU cuts the supply of motor `motor`'s (1..6) ESC: it stops, whatever it was stuck at."""
        if not 1 <= motor <= 6:
            raise ValueError(f"motor must be 1..6, got {motor}")
        self.motors.cut_power(motor - 1)
        self.esc_cut |= 1 << (motor - 1)
        self.message(2, f"ESC {motor} supply cut")

    def rate_telemetry(self) -> tuple[tuple[float, float, float], tuple[float, float, float], bool]:
        """(gyro p, q, r; the rate loop's setpoints p, q, r; skids loaded) for the 250 Hz FCS_RATES frame."""
        return self._imu_sample()[0], self.ctrl.rate_sp, self.fdm.weight_on_wheels()

    def motor_telemetry(self) -> tuple[list[float], list[float], list[float], float]:
        """(rpm_cmd, rpm_meas, current_a, battery voltage) exactly as `state` reports them, without
        building the whole snapshot (~1 us instead of ~6): for a 250 Hz MOTOR_RPM publisher."""
        rpm, cur = self._esc_sample()
        return list(self.motors.rpm_cmd), list(rpm), list(cur), self.battery.voltage

    def fcs_report(self) -> tuple[bool, FlightMode, Allocation, bool, bool, float | None]:
        """(fcs_ok, mode, allocation, armed, landed, velocity_limit) exactly as `state` reports them
        (fcs_ok is already false once crashed), without the snapshot: the SMI node checks it every step
        to send FCS_STATUS on change, and a snapshot per step was its largest cost."""
        return (self.fdm.ok and not self._crashed, self._mode, self.ctrl.allocation, self._armed, self._landed,
                self._vlimit)

    def gnss_used(self) -> Gnss:
        """The receiver the NAV flies on (receiver 1 when it cannot use either): what GNSS and GPS_RAW_INT report."""
        return self.gnss2 if self.nav.channel == 2 else self.gnss

    def gnss_channels(self) -> tuple[float, ...]:
        """Both receivers and the NAV's verdict for the GNSS_CHANNELS frame: (north1, east1, north2, east2 m,
        eph1, eph2 m, fix1, fix2, excluded bits, channel flown 0/1/2, inconsistent 0/1, inertial north, east m)."""
        n = self.nav
        return (*self._gnss_fixes, n.excluded, n.channel, int(n.inconsistent), *n.inertial_ne)

    def _build_gnss_state(self) -> GnssState:
        f = self.fdm
        g = self.gnss_used()
        if not g.fix_type:
            return GnssState(0, g.satellites, g.hdop, g.vdop, 0.0, 0.0, 0.0, 99.0)
        gn = geo.ned_to_geo(self.home, f.n + g.err_n, f.e + g.err_e, f.d + g.err_d)
        return GnssState(g.fix_type, g.satellites, g.hdop, g.vdop, gn.lat_deg, gn.lon_deg, gn.alt_amsl_m, g.eph_m)

    # ---------------------------------------------------------------------------------- commands
    def arm(self) -> None:
        if self._crashed:
            raise CommandRefused(f"Arming denied: vehicle crashed ({self._crash_reason})", temporarily=False)
        if self._armed:
            return
        if not self._landed:
            raise CommandRefused("Arming denied: not landed")
        if self.gnss_used().fix_type < 3:
            raise CommandRefused("Arming denied: no 3D GNSS fix")
        if self.battery.soc < 0.1:
            raise CommandRefused(f"Arming denied: battery low ({self.battery.soc:.0%})")
        self._armed = True
        self._state = None
        self.guidance.on_arm()
        self.message(6, "Armed")

    def disarm(self, force: bool = False) -> None:
        if not self._armed:
            return
        if not self._landed and not force:
            raise CommandRefused("Disarming denied: not landed (use force)")
        self._armed = False
        self._state = None
        self.message(6, "Disarmed" + (" (forced)" if force and not self._landed else ""))

    def set_mode(self, mode: FlightMode) -> None:
        if not isinstance(mode, FlightMode):
            raise ValueError(f"unknown flight mode {mode!r}")
        self._require_alive()
        self.guidance.set_mode(mode)

    def takeoff(self, alt_rel_m: float | None = None) -> None:
        self._require_alive()
        alt = self._params["MIS_TAKEOFF_ALT"] if alt_rel_m is None else _finite("alt_rel_m", alt_rel_m)
        if not 0.5 <= alt <= 500.0:
            raise ValueError(f"takeoff altitude must be 0.5..500 m, got {alt}")
        if not self._armed:
            raise CommandRefused("Takeoff denied: not armed")
        self.guidance.takeoff(alt)

    def start_airborne(self, alt_rel_m: float) -> None:
        """Warm start for fault-injection campaigns: put the vehicle where a take-off to `alt_rel_m` ends
        (hovering over home, heading north, armed, airborne, OFFBOARD holding that point) without flying
        the take-off. Only before the first step. The caller keeps the offboard stream alive (as the
        companion does) and lets the rotors spin up and the controller settle before relying on it."""
        if self._steps != 0:
            raise RuntimeError("start_airborne() only before the first step")
        alt = _finite("alt_rel_m", alt_rel_m)
        self.fdm.reset_airborne(alt, 0.0)
        self._landed = False
        self._armed = True
        self._state = None
        self.guidance.on_arm()
        self.guidance.on_takeoff()
        self.set_position_setpoint(0.0, 0.0, -alt)
        self.set_mode(FlightMode.OFFBOARD)

    def land(self) -> None:
        self._require_alive()
        if not self._armed:
            raise CommandRefused("Land denied: not armed")
        self.guidance.land()

    def return_to_launch(self, alt_rel_m: float | None = None) -> None:
        self._require_alive()
        alt = self._params["RTL_RETURN_ALT"] if alt_rel_m is None else _finite("alt_rel_m", alt_rel_m)
        if not 0.0 <= alt <= 500.0:
            raise ValueError(f"RTL altitude must be 0..500 m, got {alt}")
        if not self._armed:
            raise CommandRefused("RTL denied: not armed")
        self.guidance.rtl(alt)

    def reposition(self, north_m: float, east_m: float, alt_rel_m: float, yaw: float | None = None) -> None:
        self._require_alive()
        n, e, a = _finite("north_m", north_m), _finite("east_m", east_m), _finite("alt_rel_m", alt_rel_m)
        _check_range(n, e)
        if not 0.5 <= a <= 500.0:
            raise ValueError(f"reposition altitude must be 0.5..500 m above home, got {a}")
        if yaw is not None and not math.isfinite(yaw):
            yaw = None  # MAVLink sends NaN for "keep the current heading"
        if not self._armed or self._landed:
            raise CommandRefused("Reposition denied: not flying")
        self.guidance.reposition(n, e, -a, yaw)

    def set_position_setpoint(self, north_m: float, east_m: float, down_m: float, yaw: float | None = None) -> None:
        n, e, d = _finite("north_m", north_m), _finite("east_m", east_m), _finite("down_m", down_m)
        _check_range(n, e)
        if not -500.0 <= d <= 5.0:
            raise ValueError(f"down_m must be -500..5 m, got {d}")
        if yaw is not None and not math.isfinite(yaw):
            yaw = None
        self.guidance.offboard_position(n, e, d, yaw)

    def set_velocity_setpoint(self, vn: float, ve: float, vd: float, yaw_rate: float | None = None) -> None:
        for name, v in (("vn", vn), ("ve", ve), ("vd", vd)):
            if not -30.0 <= _finite(name, v) <= 30.0:
                raise ValueError(f"{name} must be -30..30 m/s, got {v}")
        if yaw_rate is not None and not math.isfinite(yaw_rate):
            yaw_rate = None
        if yaw_rate is not None and abs(yaw_rate) > 6.3:
            raise ValueError(f"yaw_rate must be within +-6.3 rad/s, got {yaw_rate}")
        self.guidance.offboard_velocity(vn, ve, vd, yaw_rate)

    def set_mission(self, items: list[MissionItem]) -> None:
        self.guidance.set_mission(items)

    def set_mission_current(self, seq: int) -> None:
        self.guidance.set_mission_current(seq)

    def set_velocity_limit(self, v_max: float | None) -> None:
        if v_max is not None and not 0.1 <= _finite("v_max", v_max) <= 50.0:
            raise ValueError(f"velocity limit must be 0.1..50 m/s or None, got {v_max}")
        self._vlimit = None if v_max is None else float(v_max)
        self._state = None
        self._apply_limits()

    def set_allocation(self, allocation: Allocation, failed_motor: int | None = None) -> None:
        if not isinstance(allocation, Allocation):
            raise ValueError(f"unknown allocation {allocation!r}")
        if allocation is Allocation.HEX_TO_QUAD and (failed_motor is None or not 1 <= failed_motor <= 6):
            raise ValueError(f"hex-to-quad needs failed_motor 1..6, got {failed_motor!r}")
        was_quad = self.ctrl.allocation is Allocation.HEX_TO_QUAD
        self.ctrl.set_allocation(allocation, failed_motor)
        if was_quad and allocation is Allocation.HEXA and self.ctrl.sp_yaw_rate is None:
            self.ctrl.sp_yaw = self.fdm.psi  # keep the heading the quad drifted to; no snap back
        self._state = None
        if allocation is Allocation.HEX_TO_QUAD:
            self.message(4, f"Allocation hex-to-quad: motors {failed_motor} and {(failed_motor - 1 + 3) % 6 + 1} off")  # type: ignore[operator]
        else:
            self.message(5, "Allocation hexa")

    def inject_fault(self, kind: FaultKind, instance: int = 0, magnitude: float = 1.0) -> None:
        """Make a model suffer `kind`. CLEAR's instance: 0 all, 1..6 that motor, 7 battery, 8 GNSS, 9 radio."""
        mag = _finite("magnitude", magnitude)
        if kind in (FaultKind.MOTOR_EFFICIENCY, FaultKind.MOTOR_OFF):
            if not 1 <= instance <= 6:
                raise ValueError(f"motor instance must be 1..6, got {instance}")
            loss = 1.0 if kind is FaultKind.MOTOR_OFF else mag
            if not 0.0 <= loss <= 1.0:
                raise ValueError(f"thrust loss must be 0..1, got {mag}")
            self.motors.set_efficiency(instance - 1, 1.0 - loss)
            self._faults[f"motor{instance}"] = f"{kind.value}:{instance}:{loss:.2f}"
        elif kind is FaultKind.BATTERY_SAG:
            if not 0.0 <= mag <= 1.0:
                raise ValueError(f"battery sag must be 0..1, got {mag}")
            self.battery.set_sag(mag)
            self._faults["battery"] = f"{kind.value}:{mag:.2f}"
        elif kind is FaultKind.GNSS_DEGRADE:  # instance 0: both receivers (the sky's geometry), 1 or 2: that one
            if not self.gnss.params.hdop_nominal <= mag <= 50.0:
                raise ValueError(f"GNSS_DEGRADE target HDOP must be {self.gnss.params.hdop_nominal}..50, got {mag}")
            for g in self._receivers(instance, kind):
                g.degrade(mag)
            self._faults[_gnss_key(instance)] = f"{kind.value}:{mag:.1f}" if instance == 0 else f"{kind.value}:{instance}:{mag:.1f}"
        elif kind is FaultKind.GNSS_OFF:  # instance 0: both (jamming), 1 or 2: that receiver
            for g in self._receivers(instance, kind):
                g.enabled = False
            self._faults[_gnss_key(instance)] = kind.value if instance == 0 else f"{kind.value}:{instance}"
        elif kind is FaultKind.RADIO_LOSS:
            if not 0.0 <= mag <= 1.0:
                raise ValueError(f"radio loss must be 0..1, got {mag}")
            self.radio.fault_loss = mag
            self._faults["radio"] = f"{kind.value}:{mag:.2f}"
        elif kind is FaultKind.PROP_DAMAGE:
            if not 1 <= instance <= 6 or not 0.0 <= mag <= 1.0:
                raise ValueError(f"prop damage needs motor 1..6 and lift loss 0..1, got {instance}, {mag}")
            self.motors.set_lift(instance - 1, 1.0 - mag)
            self._faults[f"motor{instance}"] = f"{kind.value}:{instance}:{mag:.2f}"
        elif kind in (FaultKind.MOTOR_STUCK, FaultKind.ESC_STALE):
            if not 1 <= instance <= 6:
                raise ValueError(f"motor instance must be 1..6, got {instance}")
            if kind is FaultKind.MOTOR_STUCK:
                if not 0.0 <= mag <= 1.0:
                    raise ValueError(f"stuck rpm must be 0..1 of rpm_max, got {mag}")
                self.motors.set_stuck(instance - 1, mag * self.motors.params.rpm_max)
            else:
                self.esc.frozen[instance - 1] = None  # frozen at its next report
            self._faults[f"motor{instance}"] = f"{kind.value}:{instance}:{mag:.2f}"
        elif kind is FaultKind.BATTERY_CELL_LOSS:
            if not 1 <= instance <= 2:
                raise ValueError(f"cells lost must be 1..2, got {instance}")
            self.battery.set_cells_lost(instance)
            self._faults["battery"] = f"{kind.value}:{instance}"
        elif kind is FaultKind.SOC_WRONG:
            if not 0.0 <= mag <= 1.0:
                raise ValueError(f"reported state of charge must be 0..1, got {mag}")
            self.battery.soc_report = mag
            self._faults["soc"] = f"{kind.value}:{mag:.2f}"
        elif kind is FaultKind.GNSS_BIAS:  # instance = direction (0..35 x 10 deg) + 36 x (0 receiver 1, 1 receiver 2, 2 both)
            if not 0 <= instance <= 107 or not 0.0 <= mag <= 20.0:
                raise ValueError(f"GNSS drift needs instance 0..107 (direction 0..35 x 10 deg + 36 x receiver 0..2) "
                                 f"and 0..20 m/s, got {instance}, {mag}")
            a = math.radians(10.0 * (instance % 36))
            which = (1, 2, 0)[instance // 36]
            for g in self._receivers(which, kind):
                g.drift_ne = (mag * math.cos(a), mag * math.sin(a))
            self._faults[_gnss_key(which)] = f"{kind.value}:{instance}:{mag:.2f}"
        elif kind in (FaultKind.FC_OUTPUT_FROZEN, FaultKind.FC_ALLOC_WRONG, FaultKind.FC_OUTPUT_SATURATED,
                      FaultKind.FC_OUTPUT_INVERTED):
            if kind in (FaultKind.FC_ALLOC_WRONG, FaultKind.FC_OUTPUT_SATURATED) and not 1 <= instance <= 6:
                raise ValueError(f"motor instance must be 1..6, got {instance}")
            if not 0.0 <= mag <= (3.0 if kind is FaultKind.FC_ALLOC_WRONG else 1.0):
                raise ValueError(f"{kind.value} magnitude out of range, got {mag}")
            self._fc_fault = (kind, instance, mag)
            self._fc_frozen = []
            self._faults["fc"] = f"{kind.value}:{instance}:{mag:.2f}"
        elif kind is FaultKind.CLEAR:
            self._clear_fault(instance)
        else:
            raise ValueError(f"unknown fault kind {kind!r}")
        self._state = self._gnss_state = self._battery_state = self._radio_state = None
        self.message(4, f"Fault {kind.value} instance {instance} magnitude {mag:g}")

    def _receivers(self, which: int, kind: FaultKind) -> list[Gnss]:
        """The receivers a GNSS fault's `which` names: 0 both, 1 or 2 that one."""
        if not 0 <= which <= 2:
            raise ValueError(f"{kind.value} instance must be 0 (both receivers), 1 or 2, got {which}")
        return [g for i, g in ((1, self.gnss), (2, self.gnss2)) if which in (0, i)]

    def _clear_fault(self, instance: int) -> None:
        if not 0 <= instance <= 10:
            raise ValueError(f"CLEAR instance must be 0 (all), 1..6 motor, 7 battery, 8 GNSS, 9 radio, 10 flight computer; got {instance}")
        motors = range(1, 7) if instance == 0 else ([instance] if instance <= 6 else [])
        for i in motors:
            self.motors.set_efficiency(i - 1, 1.0)
            self.motors.set_stuck(i - 1, None)
            self.motors.set_lift(i - 1, 1.0)
            self.esc.frozen.pop(i - 1, None)
            self._faults.pop(f"motor{i}", None)
        if instance in (0, 7):
            self.battery.set_sag(0.0)
            self.battery.set_cells_lost(0)
            self.battery.soc_report = None
            self._faults.pop("battery", None)
            self._faults.pop("soc", None)
        if instance in (0, 10):
            self._fc_fault = None
            self._faults.pop("fc", None)
        if instance in (0, 8):
            self.gnss.clear()
            self.gnss2.clear()
            self.nav.reset()
            for which in (0, 1, 2):
                self._faults.pop(_gnss_key(which), None)
        if instance in (0, 9):
            self.radio.fault_loss = 0.0
            self._faults.pop("radio", None)

    def set_wind(self, north_ms: float, east_ms: float, gust_ms: float = 0.0) -> None:
        n, e, gst = _finite("north_ms", north_ms), _finite("east_ms", east_ms), _finite("gust_ms", gust_ms)
        if math.hypot(n, e) > _WIND_MAX or not 0.0 <= gst <= 20.0:
            raise ValueError(f"wind must be <= {_WIND_MAX} m/s and gust 0..20 m/s, got ({n}, {e}), {gst}")
        self._wind_mean = (n, e)
        self._gust_sigma = gst
        if gst == 0.0:
            self._gust = [0.0, 0.0, 0.0]
        self._write_wind()

    def set_param(self, name: str, value: float) -> None:
        self._check_param(name, value)
        self._params[name] = float(value)
        if name in ("SIM_MOTOR_TAU", "SIM_MOTOR_TMAX"):
            self.motors.set_params(self._motor_params())
            self.ctrl.thrust_max = self.motors.params.thrust_max_n
        elif name == "MPC_TILTMAX_AIR":
            self.ctrl.gains.tilt_max_rad = math.radians(value)
            self.ctrl.set_gains(self.ctrl.gains)
        elif name == "SIM_BAT_CAP":
            self.battery.params.capacity_mah = float(value)
        elif name == "SIM_GPS_UERE":
            self.gnss.params.uere_m = self.gnss2.params.uere_m = float(value)
        self._apply_limits()

    def get_params(self) -> dict[str, float]:
        return dict(self._params)

    @staticmethod
    def _check_param(name: str, value: float) -> None:
        spec = PARAM_SPECS.get(name)
        if spec is None:
            raise ValueError(f"unknown parameter {name!r}")
        if not isinstance(value, int | float) or not math.isfinite(value) or not spec.lo <= value <= spec.hi:
            raise ValueError(f"{name} must be {spec.lo:g}..{spec.hi:g} ({spec.doc}), got {value!r}")
        if spec.integer and value != int(value):
            raise ValueError(f"{name} must be a whole number ({spec.doc}), got {value!r}")

    def _require_alive(self) -> None:
        if self._crashed:
            raise CommandRefused(f"vehicle crashed ({self._crash_reason})", temporarily=False)


def _finite(name: str, v: float) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {v!r}") from None
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {v!r}")
    return x


def _check_range(n: float, e: float) -> None:
    if math.hypot(n, e) > 20000.0:
        raise ValueError(f"setpoint {n:.0f} N {e:.0f} E is more than 20 km from home")


def _euler_to_quat(phi: float, theta: float, psi: float) -> tuple[float, float, float, float]:
    cr, sr = math.cos(phi / 2), math.sin(phi / 2)
    cp, sp = math.cos(theta / 2), math.sin(theta / 2)
    cy, sy = math.cos(psi / 2), math.sin(psi / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def _gnss_key(which: int) -> str:
    """The state.faults slot of a GNSS fault on `which` (0 both receivers, 1 or 2)."""
    return "gnss" if which == 0 else f"gnss{which}"
