"""What the vehicle reports: the `state` snapshot and the cheap per-step telemetry readers.

`VehicleTelemetry.state` is the `sim_bridge.api.VehicleState` after the last step, built on first read and
cached until the next one (GNSS, battery and radio parts cached until they change). The readers for the
250 Hz SMI frames give the same numbers without building a snapshot: `motor_telemetry` (MOTOR_RPM),
`rate_telemetry` (FCS_RATES), `fcs_report` (FCS_STATUS), `gnss_channels` (GNSS_CHANNELS). IMU and ESC
samples are drawn once per step from their own streams, shared by the snapshot and the readers.
"""

from __future__ import annotations

import math

from sim_bridge.api import (
    Allocation,
    BatteryState,
    FlightMode,
    GeoPoint,
    GnssState,
    MotorState,
    RadioState,
    VehicleState,
)
from sim_bridge.vehicle_plant import VehiclePlant
from swarm_proto import geo

PI = math.pi
TWO_PI = 2.0 * math.pi


class VehicleTelemetry(VehiclePlant):
    """The snapshot and the per-step readers, built from the plant's models and state; they change nothing."""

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
            euler_to_quat(f.phi, f.theta, psi),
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


def euler_to_quat(phi: float, theta: float, psi: float) -> tuple[float, float, float, float]:
    cr, sr = math.cos(phi / 2), math.sin(phi / 2)
    cp, sp = math.cos(theta / 2), math.sin(theta / 2)
    cy, sy = math.cos(psi / 2), math.sin(psi / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )
