"""One simulated hexacopter: JSBSim body + motor/battery/GNSS/IMU/radio models + PX4-like autopilot.

`Vehicle` implements `sim_bridge.api.VehicleAPI`. Time advances only in `step()` (one physics dt);
nothing here reads the wall clock, so the same seed and the same command sequence give the same
trajectory whether the caller paces it in real time or in lockstep.

Rates: physics, rotor dynamics and the cascaded controller run every step (250 Hz at the default
dt); mode logic (guidance), the land detector, motor currents and the battery at 50 Hz; GNSS, radio
and gusts at 10 Hz. The autopilot flies on its navigation estimate (true state + a GNSS-driven
error), so GNSS faults move the vehicle the way they would on a real one.

One class per responsibility, each on the ones it needs:
  `vehicle_params`     PARAM_SPECS and the argument checks (pure)
  `vehicle_plant`      VehiclePlant: the models, the controller, the shared state, the sensor updates
  `vehicle_faults`     VehicleFaults(VehiclePlant): inject_fault / CLEAR, the FC output faults, the FMU's remedies
  `vehicle_telemetry`  VehicleTelemetry(VehiclePlant): the state snapshot and the 250 Hz telemetry readers
  `vehicle` (here)     Vehicle(VehicleFaults, VehicleTelemetry): the step, the land detector, the commands

Beyond VehicleAPI: `advance(seconds)`, `drain_messages()` (STATUSTEXT-worthy events), `start_airborne`,
`motor_telemetry()` / `rate_telemetry()` / `fcs_report()` / `gnss_channels()` (cheap per-step samples),
`switch_flight_computer()`, `cut_motor_power(motor)`.
"""

from __future__ import annotations

import math

from sim_bridge.api import Allocation, CommandRefused, FlightMode, GeoPoint, MissionItem
from sim_bridge.guidance import Guidance
from sim_bridge.vehicle_faults import VehicleFaults
from sim_bridge.vehicle_params import check_param, finite
from sim_bridge.vehicle_telemetry import VehicleTelemetry

DEFAULT_HOME = GeoPoint(47.397742, 8.545594, 488.0)  # PX4 SITL's default home (Zurich)
ZERO6 = (0.0,) * 6


class Vehicle(VehicleFaults, VehicleTelemetry):
    """A hexacopter with a PX4-like autopilot. See `sim_bridge.api.VehicleAPI` for the contract."""

    def __init__(
        self,
        sysid: int = 1,
        home: GeoPoint = DEFAULT_HOME,
        seed: int = 0,
        dt: float = 1.0 / 250.0,
        params: dict[str, float] | None = None,
    ) -> None:
        super().__init__(sysid, home, seed, dt, params)
        self.guidance = Guidance(self)
        self._apply_limits()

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
            # The rate loop flies the gyro it reports on FCS_RATES (noise and bias included), as a real
            # flight core does: with JSBSim's true rates its output held bit-identical through calm
            # hovers, and CMD/MON's frozen-output test could not tell a healthy hold from a frozen loop.
            gp, gq, gr = self._imu_sample()[0]
            thrust = c.update(
                f.n + self._nav_n, f.e + self._nav_e, f.d + self._nav_d,
                f.vn, f.ve, f.vd, f.phi, f.theta, f.psi, gp, gq, gr,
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

    def advance(self, seconds: float) -> None:
        """Step for `seconds` of simulated time (lockstep callers and tests)."""
        for _ in range(int(round(seconds / self.dt))):
            self.step()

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
        alt = self._params["MIS_TAKEOFF_ALT"] if alt_rel_m is None else finite("alt_rel_m", alt_rel_m)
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
        alt = finite("alt_rel_m", alt_rel_m)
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
        alt = self._params["RTL_RETURN_ALT"] if alt_rel_m is None else finite("alt_rel_m", alt_rel_m)
        if not 0.0 <= alt <= 500.0:
            raise ValueError(f"RTL altitude must be 0..500 m, got {alt}")
        if not self._armed:
            raise CommandRefused("RTL denied: not armed")
        self.guidance.rtl(alt)

    def reposition(self, north_m: float, east_m: float, alt_rel_m: float, yaw: float | None = None) -> None:
        self._require_alive()
        n, e, a = finite("north_m", north_m), finite("east_m", east_m), finite("alt_rel_m", alt_rel_m)
        _check_range(n, e)
        if not 0.5 <= a <= 500.0:
            raise ValueError(f"reposition altitude must be 0.5..500 m above home, got {a}")
        if yaw is not None and not math.isfinite(yaw):
            yaw = None  # MAVLink sends NaN for "keep the current heading"
        if not self._armed or self._landed:
            raise CommandRefused("Reposition denied: not flying")
        self.guidance.reposition(n, e, -a, yaw)

    def set_position_setpoint(self, north_m: float, east_m: float, down_m: float, yaw: float | None = None) -> None:
        n, e, d = finite("north_m", north_m), finite("east_m", east_m), finite("down_m", down_m)
        _check_range(n, e)
        if not -500.0 <= d <= 5.0:
            raise ValueError(f"down_m must be -500..5 m, got {d}")
        if yaw is not None and not math.isfinite(yaw):
            yaw = None
        self.guidance.offboard_position(n, e, d, yaw)

    def set_velocity_setpoint(self, vn: float, ve: float, vd: float, yaw_rate: float | None = None) -> None:
        for name, v in (("vn", vn), ("ve", ve), ("vd", vd)):
            if not -30.0 <= finite(name, v) <= 30.0:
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
        if v_max is not None and not 0.1 <= finite("v_max", v_max) <= 50.0:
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

    def set_param(self, name: str, value: float) -> None:
        check_param(name, value)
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

    def _require_alive(self) -> None:
        if self._crashed:
            raise CommandRefused(f"vehicle crashed ({self._crash_reason})", temporarily=False)


def _check_range(n: float, e: float) -> None:
    if math.hypot(n, e) > 20000.0:
        raise ValueError(f"setpoint {n:.0f} N {e:.0f} E is more than 20 km from home")
