"""Vehicle component models: motors, battery/BMS, two GNSS receivers and the NAV that excludes one, IMU and radio.

The rotor dynamics run every physics step, so they use plain floats and lists (per-step numpy on a
handful of numbers costs more than the arithmetic; FACTS.md); motor currents and the battery update
at the guidance rate, GNSS and radio at their own slower rates. Randomness comes from numpy
Generators the vehicle seeds, so a seed fixes every noise sequence; on-demand sensors (IMU, ESC
telemetry) draw their noise in blocks.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sitl_core.radio import RadioParams, radio_link, radio_rssi_dbm

sqrt = math.sqrt  # module-level: the per-step loops look it up faster than math.sqrt
_ALL_ACTIVE = (True,) * 6

# ----------------------------------------------------------------------------------------- motors


@dataclass
class MotorParams:
    tau_s: float = 0.05  # first-order rpm lag (SIM_MOTOR_TAU)
    rpm_max: float = 6000.0  # at full pack voltage
    rpm_idle: float = 1000.0  # armed, spinning, negligible lift
    thrust_max_n: float = 40.0  # per motor at rpm_max: hover uses ~41 %
    current_idle_a: float = 0.4
    # Electrical current per motor ~ K * T^1.5 (ideal rotor power ~ T^1.5): 11 A at 16.3 N hover.
    current_k: float = 0.167
    # Extra current while accelerating the rotor: A per (rpm/s).
    current_accel_k: float = 2.0e-4
    v_nominal: float = 25.2  # pack voltage at which rpm_max holds
    # ESC current limit per motor: full thrust draws ~43 A, a healthy spin-up ~20 A more. Without it a 96 %
    # efficiency loss at full thrust drew ~1.3 kA for a step and pulled the pack to ~0 V (campaign run 90).
    current_max_a: float = 70.0


class MotorBank:
    """Six motors with first-order rpm lag, thrust = k * rpm^2 and per-motor efficiency faults.

    A thrust loss L (efficiency e = 1 - L) models a damaged motor/ESC that cannot reach its commanded
    rpm: its rpm settles at sqrt(e) * rpm_cmd (thrust at e of the command). Its current follows the
    effort the ESC puts in, i.e. the thrust a healthy motor would make at that rpm (T / e): once the
    controller raises the command to get the thrust back, the current is (1/e)^1.5 of the healthy
    value (x 2.15 at 40 % loss). That is the ESC-current signature PX4's motor-failure check uses.
    """

    def __init__(self, params: MotorParams, dt: float, n: int = 6) -> None:
        self.n = n
        self.dt = dt
        self.params = params
        self.rpm_cmd = [0.0] * n
        self.rpm = [0.0] * n
        self.thrust = [0.0] * n
        self.current = [0.0] * n
        self.efficiency = [1.0] * n
        self._sqrt_eff = [1.0] * n
        self._rpm_prev = [0.0] * n
        self.stuck: list[float | None] = [None] * n  # MOTOR_STUCK: the rpm a motor turns at whatever it is told
        self.lift = [1.0] * n  # PROP_DAMAGE: thrust (and drag torque) per rpm^2 left of the rotor, 0..1
        self._override = False  # any motor stuck or damaged: drive6's fast path is skipped
        self.total_current = 0.0
        self.total_thrust = 0.0
        self.set_params(params)

    def set_params(self, params: MotorParams) -> None:
        self.params = params
        self.k_thrust = params.thrust_max_n / (params.rpm_max * params.rpm_max)
        self._alpha = 1.0 - math.exp(-self.dt / params.tau_s)
        self._rpm_max_now = params.rpm_max

    def set_efficiency(self, motor: int, efficiency: float) -> None:
        """`motor` is 0-based; `efficiency` 0 (off) .. 1 (healthy)."""
        eff = min(1.0, max(0.0, efficiency))
        self.efficiency[motor] = eff
        self._sqrt_eff[motor] = math.sqrt(eff)

    def set_stuck(self, motor: int, rpm: float | None) -> None:
        """`motor` (0-based) turns at `rpm` from now on, whatever it is commanded (None: free again)."""
        self.stuck[motor] = None if rpm is None else max(0.0, float(rpm))
        self._override = any(x is not None for x in self.stuck) or min(self.lift) < 1.0

    def cut_power(self, motor: int) -> None:
        """The supply of `motor`'s ESC (0-based) is cut: whatever it was told or stuck at, it stops."""
        self.stuck[motor] = None
        self.set_efficiency(motor, 0.0)
        self._override = any(x is not None for x in self.stuck) or min(self.lift) < 1.0

    def set_lift(self, motor: int, lift: float) -> None:
        """PROP_DAMAGE: `motor` (0-based) keeps turning at its commanded rpm but its rotor makes only
        `lift` (0..1) of the thrust and drag torque: the ESC's rpm telemetry stays truthful and healthy
        looking, its current falls with the aerodynamic load."""
        self.lift[motor] = min(1.0, max(0.0, float(lift)))
        self._override = any(x is not None for x in self.stuck) or min(self.lift) < 1.0

    def set_supply_voltage(self, volts: float) -> None:
        # A sagging pack lowers the top speed the ESCs can reach.
        p = self.params
        self._rpm_max_now = p.rpm_max * max(0.0, min(1.0, volts / p.v_nominal))

    def max_thrust_now(self) -> float:
        """Thrust of a healthy motor at the top rpm the present pack voltage allows."""
        return self.k_thrust * self._rpm_max_now * self._rpm_max_now

    def rpm_for_thrust(self, thrust_n: float) -> float:
        return math.sqrt(thrust_n / self.k_thrust) if thrust_n > 0.0 else 0.0

    def drive(self, thrust_sp: Sequence[float], active: Sequence[bool]) -> None:
        """Advance one dt with the ESCs commanded to the rpm that makes `thrust_sp` (N) on a healthy
        motor; inactive motors are commanded off, active ones never below idle."""
        k = self.k_thrust
        lo = self.params.rpm_idle
        hi = self.params.rpm_max
        cmd = self.rpm_cmd
        for i in range(self.n):
            if active[i]:
                t = thrust_sp[i]
                w = sqrt(t / k) if t > 0.0 else 0.0
                cmd[i] = lo if w < lo else (hi if w > hi else w)
            else:
                cmd[i] = 0.0
        self._advance()

    def drive6(self, thrust_sp: Sequence[float]) -> None:
        """drive() for six active motors, unrolled: this runs every physics step in normal flight and
        costs a third of the looped version."""
        if self._override:
            self.drive(thrust_sp, _ALL_ACTIVE)
            return
        ik = 1.0 / self.k_thrust
        lo = self.params.rpm_idle
        hi = self.params.rpm_max
        t0, t1, t2, t3, t4, t5 = thrust_sp
        c0 = sqrt(t0 * ik) if t0 > 0.0 else 0.0
        c1 = sqrt(t1 * ik) if t1 > 0.0 else 0.0
        c2 = sqrt(t2 * ik) if t2 > 0.0 else 0.0
        c3 = sqrt(t3 * ik) if t3 > 0.0 else 0.0
        c4 = sqrt(t4 * ik) if t4 > 0.0 else 0.0
        c5 = sqrt(t5 * ik) if t5 > 0.0 else 0.0
        c0 = lo if c0 < lo else (hi if c0 > hi else c0)
        c1 = lo if c1 < lo else (hi if c1 > hi else c1)
        c2 = lo if c2 < lo else (hi if c2 > hi else c2)
        c3 = lo if c3 < lo else (hi if c3 > hi else c3)
        c4 = lo if c4 < lo else (hi if c4 > hi else c4)
        c5 = lo if c5 < lo else (hi if c5 > hi else c5)
        self.rpm_cmd = [c0, c1, c2, c3, c4, c5]
        top = self._rpm_max_now
        a = self._alpha
        s0, s1, s2, s3, s4, s5 = self._sqrt_eff
        r0, r1, r2, r3, r4, r5 = self.rpm
        # commanded rpm is never 0 here (idle floor), so only a dead motor (s = 0) has target 0
        r0 += a * ((c0 if c0 < top else top) * s0 - r0)
        r1 += a * ((c1 if c1 < top else top) * s1 - r1)
        r2 += a * ((c2 if c2 < top else top) * s2 - r2)
        r3 += a * ((c3 if c3 < top else top) * s3 - r3)
        r4 += a * ((c4 if c4 < top else top) * s4 - r4)
        r5 += a * ((c5 if c5 < top else top) * s5 - r5)
        if min(r0, r1, r2, r3, r4, r5) < 1.0:
            self.rpm = [r0, r1, r2, r3, r4, r5]
            for i in range(6):
                if self._sqrt_eff[i] == 0.0 and self.rpm[i] < 1.0:
                    self.rpm[i] = 0.0
            r0, r1, r2, r3, r4, r5 = self.rpm
        else:
            self.rpm = [r0, r1, r2, r3, r4, r5]
        k = self.k_thrust
        self.thrust = [k * r0 * r0, k * r1 * r1, k * r2 * r2, k * r3 * r3, k * r4 * r4, k * r5 * r5]

    def update(self, cmd: Sequence[float]) -> None:
        """Advance one dt towards the commanded rpm `cmd`."""
        self.rpm_cmd[:] = cmd
        self._advance()

    def _advance(self) -> None:
        cmd = self.rpm_cmd
        rpm = self.rpm
        thrust = self.thrust
        sq = self._sqrt_eff
        a = self._alpha
        k = self.k_thrust
        top = self._rpm_max_now
        stuck = self.stuck if self._override else None
        lift = self.lift
        for i in range(self.n):
            c = cmd[i]
            target = (c if c < top else top) * sq[i]
            if stuck is not None:
                held = stuck[i]
                if held is not None:
                    target = held if held < top else top
            w = rpm[i]
            w += a * (target - w)
            if target == 0.0 and w < 1.0:
                w = 0.0  # a stopped rotor stops (no endless exponential tail)
            rpm[i] = w
            thrust[i] = k * w * w * lift[i]

    def update_currents(self, elapsed_s: float) -> float:
        """Refresh per-motor currents (A) from the rpm change over the last `elapsed_s`; returns the total.

        Called at the guidance rate (50 Hz), not every step: the battery integrates charge over that
        interval and the ESC current is a telemetry signal, so 20 ms resolution is enough.
        """
        p = self.params
        i0 = p.current_idle_a
        ki = p.current_k
        i_max = p.current_max_a
        kacc = p.current_accel_k / elapsed_s
        prev = self._rpm_prev
        tot = 0.0
        for i in range(self.n):
            e = self.efficiency[i]
            w = self.rpm[i]
            if e <= 0.0 or (self.rpm_cmd[i] <= 0.0 and self.stuck[i] is None):
                amps = 0.0
            else:
                dw = w - prev[i]
                effort = self.thrust[i] / e
                amps = i0 + ki * effort * sqrt(effort) + (kacc * dw if dw > 0.0 else 0.0)
                if amps > i_max:
                    amps = i_max
            prev[i] = w
            self.current[i] = amps
            tot += amps
        self.total_current = tot
        self.total_thrust = sum(self.thrust)
        return tot


# ---------------------------------------------------------------------------------------- battery

# 6S LiPo open-circuit voltage per cell against state of charge (typical discharge curve).
_OCV_SOC = (0.0, 0.05, 0.10, 0.20, 0.30, 0.40, 0.50, 0.60, 0.70, 0.80, 0.90, 1.00)
_OCV_V = (3.00, 3.45, 3.61, 3.69, 3.74, 3.78, 3.82, 3.87, 3.93, 4.00, 4.08, 4.20)


def cell_ocv(soc: float) -> float:
    """Open-circuit cell voltage at state of charge `soc` (0..1), piecewise linear."""
    if soc <= 0.0:
        return _OCV_V[0]
    if soc >= 1.0:
        return _OCV_V[-1]
    for i in range(1, len(_OCV_SOC)):
        if soc <= _OCV_SOC[i]:
            s0, s1 = _OCV_SOC[i - 1], _OCV_SOC[i]
            v0, v1 = _OCV_V[i - 1], _OCV_V[i]
            return v0 + (v1 - v0) * (soc - s0) / (s1 - s0)
    return _OCV_V[-1]


@dataclass
class BatteryParams:
    cells: int = 6
    capacity_mah: float = 16000.0
    r_internal_ohm: float = 0.018  # whole pack (3 mOhm per cell)
    avionics_current_a: float = 1.5  # FMU, companion, radio
    sag_r_factor: float = 4.0  # BATTERY_SAG magnitude 1 -> internal resistance x 5 (still flies, sags hard)


class Battery:
    """6S pack: OCV(SoC) minus I*R sag, coulomb counting, a BMS cut-off at empty, and BATTERY_SAG.

    BATTERY_SAG with magnitude m (0..1) multiplies the internal resistance by (1 + sag_r_factor*m) and
    removes a fraction m/2 of the remaining charge at once, like a cell going bad.
    """

    def __init__(self, params: BatteryParams, dt: float, soc: float = 1.0) -> None:
        self.params = params
        self.dt = dt
        self.soc = soc
        self.consumed_mah = 0.0
        self.current = 0.0
        self.sag = 0.0
        self.cutoff = False
        self.cells_lost = 0  # BATTERY_CELL_LOSS: shorted cells add nothing to the pack voltage
        self.soc_report: float | None = None  # SOC_WRONG: what the gauge says instead of the truth
        self._r = params.r_internal_ohm
        self._ocv = cell_ocv(soc) * params.cells
        self.voltage = self._ocv
        self._mah_per_amp_step = dt / 3.6  # A * dt[s] -> mAh
        self._steps_to_ocv = 0

    def set_sag(self, magnitude: float) -> None:
        m = min(1.0, max(0.0, magnitude))
        p = self.params
        self.soc = max(0.0, self.soc * (1.0 - 0.5 * (m - self.sag))) if m > self.sag else self.soc
        self.sag = m
        self._r = p.r_internal_ohm * (1.0 + p.sag_r_factor * m)
        self._ocv = cell_ocv(self.soc) * (p.cells - self.cells_lost)

    def set_cells_lost(self, cells: int) -> None:
        self.cells_lost = max(0, min(self.params.cells - 1, int(cells)))
        self._ocv = cell_ocv(self.soc) * (self.params.cells - self.cells_lost)

    def terminal_voltage(self, current_a: float) -> float:
        """The pack's terminal voltage (V) at `current_a` now: its open-circuit voltage (cells lost count
        nothing) less the drop across its present resistance (a sag raises it); 0 once the BMS cut it off.
        The ground truth a monitor's battery checks are judged against."""
        return 0.0 if self.cutoff else self._ocv - current_a * self._r

    @property
    def soc_reported(self) -> float:
        """The gauge's state of charge (the truth unless SOC_WRONG)."""
        return self.soc if self.soc_report is None else self.soc_report

    def update(self, motor_current_a: float, steps: int = 1) -> float:
        """Draw `motor_current_a` plus avionics for `steps` dt; returns the terminal voltage."""
        if self.cutoff:
            self.current = self.voltage = 0.0
            return 0.0
        i = motor_current_a + self.params.avionics_current_a
        self.current = i
        dmah = i * self._mah_per_amp_step * steps
        self.consumed_mah += dmah
        self.soc -= dmah / self.params.capacity_mah
        if self.soc <= 0.0:
            self.soc = 0.0
            self.cutoff = True  # the BMS disconnects an empty pack: no more power, ever
        self._steps_to_ocv -= steps
        if self._steps_to_ocv <= 0:  # the OCV moves slowly: refresh it at ~10 Hz
            self._steps_to_ocv = max(1, round(0.1 / self.dt))
            self._ocv = cell_ocv(self.soc) * (self.params.cells - self.cells_lost)
        v = self._ocv - i * self._r
        self.voltage = v if v > 0.0 and not self.cutoff else 0.0
        return self.voltage


# ------------------------------------------------------------------------------------------- GNSS


@dataclass
class GnssParams:
    rate_hz: float = 10.0
    uere_m: float = 0.6  # 1-sigma horizontal error per unit HDOP (per axis: / sqrt 2)
    vdop_ratio: float = 1.4
    bias_tau_s: float = 30.0  # slowly wandering part of the error (multipath, atmosphere)
    hdop_nominal: float = 0.8
    satellites_nominal: int = 14
    degrade_ramp_s: float = 10.0  # GNSS_DEGRADE: HDOP ramps to the target over this time


class Gnss:
    """GNSS receiver: fix, satellites, HDOP/VDOP and a position error whose size follows HDOP.

    The error is a first-order Gauss-Markov bias (tau bias_tau_s) plus white noise, both scaled by
    the current HDOP, so a degraded constellation both widens the scatter and drags the fix away.
    """

    def __init__(self, params: GnssParams, rng: np.random.Generator) -> None:
        self.params = params
        self.rng = rng
        self.hdop = params.hdop_nominal
        self.hdop_target = params.hdop_nominal
        self.enabled = True
        self.fix_type = 3
        self.satellites = params.satellites_nominal
        self.err_n = self.err_e = self.err_d = 0.0
        self._bn = self._be = self._bd = 0.0
        self.drift_ne = (0.0, 0.0)  # GNSS_BIAS: m/s the fix walks away, invisible in HDOP
        self._off_n = self._off_e = 0.0
        self.dt = 1.0 / params.rate_hz
        self._a = math.exp(-self.dt / params.bias_tau_s)
        self._b = math.sqrt(1.0 - self._a * self._a)

    @property
    def vdop(self) -> float:
        return self.hdop * self.params.vdop_ratio

    @property
    def eph_m(self) -> float:
        return self.hdop * self.params.uere_m

    @property
    def epv_m(self) -> float:
        return self.vdop * self.params.uere_m

    def degrade(self, hdop_target: float) -> None:
        self.hdop_target = hdop_target

    def clear(self) -> None:
        self.enabled = True
        self.hdop_target = self.params.hdop_nominal
        self.drift_ne = (0.0, 0.0)
        self._off_n = self._off_e = 0.0

    def update(self) -> None:
        """Advance one GNSS epoch (1 / rate_hz)."""
        p = self.params
        if not self.enabled:
            self.fix_type = 0
            self.satellites = 0
            return
        rate = (max(self.hdop_target, p.hdop_nominal) - p.hdop_nominal) / p.degrade_ramp_s * self.dt
        rate = max(rate, 0.5 * self.dt)  # recover at >= 0.5 HDOP/s after CLEAR
        if self.hdop < self.hdop_target:
            self.hdop = min(self.hdop_target, self.hdop + rate)
        elif self.hdop > self.hdop_target:
            self.hdop = max(self.hdop_target, self.hdop - rate)
        # Fewer satellites as HDOP grows (roughly HDOP ~ 1/sqrt(sats) geometry), and fix lost at large HDOP.
        self.satellites = max(0, min(p.satellites_nominal, int(round(11.0 / max(self.hdop, 0.1) ** 0.8))))
        self.fix_type = 3 if self.hdop < 10.0 and self.satellites >= 5 else (2 if self.hdop < 20.0 else 0)
        z = self.rng.standard_normal(6)
        sigma_h = self.hdop * p.uere_m / math.sqrt(2.0)
        sigma_v = self.vdop * p.uere_m
        a, b = self._a, self._b
        self._bn = a * self._bn + b * float(z[0])
        self._be = a * self._be + b * float(z[1])
        self._bd = a * self._bd + b * float(z[2])
        # 80 % of the variance in the slow bias, 20 % white.
        self.err_n = sigma_h * (0.894 * self._bn + 0.447 * float(z[3]))
        self.err_e = sigma_h * (0.894 * self._be + 0.447 * float(z[4]))
        self.err_d = sigma_v * (0.894 * self._bd + 0.447 * float(z[5]))
        if self.drift_ne != (0.0, 0.0):
            self._off_n += self.drift_ne[0] * self.dt
            self._off_e += self.drift_ne[1] * self.dt
            self.err_n += self._off_n
            self.err_e += self._off_e


class InertialVelocity:
    """The flight core's inertial velocity (IMU strapdown, short-term): the true velocity plus a first-order
    Gauss-Markov error (sigma sigma_ms per axis, tau tau_s) - about 1 mg of accelerometer bias over the
    NAV's reference window. It never sees a GNSS fault: it is the third reference that tells which of two
    disagreeing receivers is the one that moved, and (integrated, on the SMI) the FMU's own reference.

    What the numbers mean: integrated over a window W the error's displacement has, per axis, the variance
    2 sigma^2 tau^2 (W/tau - 1 + exp(-W/tau)): 0.19 m at 10 s, 0.48 m at 30 s, 0.81 m at 60 s (1-sigma).
    The velocity error is bounded (0.02 m/s rms), i.e. a velocity reference that is held, not a free MEMS
    strapdown (whose velocity error grows as bias x t without an aid): read it as an inertial velocity
    aided by something other than GNSS (air data, flow), the optimistic end of what a flight core has.
    """

    def __init__(self, rng: np.random.Generator, dt: float, sigma_ms: float = 0.02, tau_s: float = 20.0) -> None:
        self.rng = rng
        self._a = math.exp(-dt / tau_s)
        self._b = sigma_ms * math.sqrt(1.0 - self._a * self._a)
        self.err_n = self.err_e = 0.0

    def measure(self, vn: float, ve: float) -> tuple[float, float]:
        z = self.rng.standard_normal(2)
        self.err_n = self._a * self.err_n + self._b * float(z[0])
        self.err_e = self._a * self.err_e + self._b * float(z[1])
        return vn + self.err_n, ve + self.err_e


@dataclass
class NavParams:
    """The flight core's NAV (paper F2, footnote a: DAL C, fuses the redundant GNSS, excludes a faulty one)."""

    k_consistency: float = 4.0  # pair inconsistent: |p1 - p2| > k * sqrt(eph1^2 + eph2^2) (nominal: 2.7 m)
    n_persist: int = 3  # consecutive epochs over it (0.3 s at 10 Hz)
    window_s: float = 10.0  # inertial reference: each receiver's displacement over this window ...
    attribution_margin_m: float = 1.0  # ... minus the inertial one; the wrong receiver's exceeds the other's by this


MIN_WINDOW_S = 1.0  # the attribution needs at least this much history


class GnssNav:
    """The NAV of the flight core: which receiver the navigation solution is aided by. PURE (no clock, no I/O).

    Every GNSS epoch: a receiver without a 3D fix is not used; two usable receivers are compared (the
    consistency check, scaled by their own EPH); an inconsistency that persists n_persist epochs is
    attributed with the third reference - each receiver's displacement over window_s against the inertial
    displacement - and the receiver that moved away from the inertial track by attribution_margin_m more than
    the other is excluded (latched: a receiver found wrong is not readmitted in flight). Undecided (both, or
    neither, moved away), the solution stays on the channel it was on and `inconsistent` says so: the FMU
    lands on it. The channel flown is receiver 1 while it is usable and not excluded, else receiver 2, else
    none (dead reckoning): selection, not blending, so a nominal flight is the single-receiver one.
    """

    def __init__(self, params: NavParams, dt: float) -> None:
        self.p = params
        self.dt = dt
        self.excluded = 0  # bit 0: receiver 1, bit 1: receiver 2
        self.inconsistent = False  # the pair disagrees and the NAV could not tell which is wrong
        self.channel = 1  # 1, 2, or 0 = none usable
        self.ratio = 0.0  # |p1 - p2| / (k * sqrt(eph1^2 + eph2^2)) at the last epoch: > 1 is inconsistent
        self.residual = (0.0, 0.0)  # m, each receiver's displacement minus the inertial one over window_s
        self._count = 0
        self._x = (0.0, 0.0)  # integrated inertial displacement (trapezoid)
        self._v: tuple[float, float] | None = None
        self._hist: list[tuple[float, float, float, float, float, float]] = []
        self._n = max(1, round(params.window_s / dt))
        self._n_min = max(1, round(MIN_WINDOW_S / dt))

    def update(self, p1: tuple[float, float], p2: tuple[float, float], ok1: bool, ok2: bool, eph1: float,
               eph2: float, v_ins: tuple[float, float]) -> int:
        """One epoch: receiver fixes (north, east m), whether each has a 3D fix, their EPH, the inertial
        velocity. Returns the channel the solution is aided by (1, 2, 0 = none)."""
        p = self.p
        v0 = self._v if self._v is not None else v_ins
        x = (self._x[0] + 0.5 * (v0[0] + v_ins[0]) * self.dt, self._x[1] + 0.5 * (v0[1] + v_ins[1]) * self.dt)
        self._x, self._v = x, v_ins
        h = self._hist
        h.append((p1[0], p1[1], p2[0], p2[1], x[0], x[1]))
        if len(h) > self._n + 1:
            del h[0]
        if len(h) > self._n_min:  # the window, or what has been flown of it (MIN_WINDOW_S at least)
            a, b = h[0], h[-1]
            dx, dy = b[4] - a[4], b[5] - a[5]
            self.residual = (math.hypot(b[0] - a[0] - dx, b[1] - a[1] - dy),
                             math.hypot(b[2] - a[2] - dx, b[3] - a[3] - dy))  # NaN if a receiver had no fix
        use1, use2 = ok1 and not self.excluded & 1, ok2 and not self.excluded & 2
        if use1 and use2:
            tol = p.k_consistency * math.hypot(eph1, eph2)
            d = math.hypot(p1[0] - p2[0], p1[1] - p2[1])
            self.ratio = d / tol if tol > 0.0 else math.inf
            self._count = self._count + 1 if not self.ratio <= 1.0 else 0  # NaN counts as inconsistent
            if self._count >= p.n_persist:
                r1, r2 = self.residual
                if r1 - r2 > p.attribution_margin_m:
                    self.excluded |= 1
                elif r2 - r1 > p.attribution_margin_m:
                    self.excluded |= 2
            self.inconsistent = self._count >= p.n_persist and not self.excluded
        else:
            self._count = 0
            self.inconsistent = False
        use1, use2 = ok1 and not self.excluded & 1, ok2 and not self.excluded & 2
        if self.inconsistent:  # undecided: stay where the solution was
            self.channel = self.channel if self.channel in (1, 2) else 1
        else:
            self.channel = 1 if use1 else (2 if use2 else 0)
        return self.channel

    @property
    def inertial_ne(self) -> tuple[float, float]:
        """The inertial displacement integrated since power-on (north, east m): the GNSS_CHANNELS frame's
        InsN/InsE, the FMU's inertial reference (`fmu_gateway.nav_consistency`)."""
        return self._x

    def reset(self) -> None:
        """On the ground (a receiver repaired): readmit both."""
        self.excluded = 0
        self.inconsistent = False
        self._count = 0


# -------------------------------------------------------------------------------------------- IMU


@dataclass
class ImuParams:
    gyro_noise_rad_s: float = 0.003
    accel_noise_ms2: float = 0.05
    gyro_bias_rad_s: float = 0.001


class Imu:
    """Gyro and accelerometer with white noise and a constant per-vehicle gyro bias.

    Noise is drawn from the generator in blocks (one numpy call per 256 samples): a reading may be
    taken every physics step, and one small numpy call per reading would cost more than the rest.
    """

    BLOCK = 256

    def __init__(self, params: ImuParams, rng: np.random.Generator) -> None:
        self.params = params
        self.rng = rng
        self.gyro_bias = tuple(float(x) * params.gyro_bias_rad_s for x in rng.standard_normal(3))
        self._noise: list[float] = []
        self._k = 0

    def measure(
        self, rates: tuple[float, float, float], accel: tuple[float, float, float]
    ) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        k = self._k
        if k + 6 > len(self._noise):
            self._noise = self.rng.standard_normal(6 * self.BLOCK).tolist()
            k = 0
        self._k = k + 6
        z0, z1, z2, z3, z4, z5 = self._noise[k : k + 6]
        g, a, b = self.params.gyro_noise_rad_s, self.params.accel_noise_ms2, self.gyro_bias
        gyro = (rates[0] + b[0] + g * z0, rates[1] + b[1] + g * z1, rates[2] + b[2] + g * z2)
        acc = (accel[0] + a * z3, accel[1] + a * z4, accel[2] + a * z5)
        return gyro, acc


class EscTelemetry:
    """What the ESCs report: rpm with ~0.4 % jitter (eRPM sampling) and current with ~2 % noise.

    This is the noise the monitor's EPS_RPM threshold has to sit above. A stopped motor reads 0.
    Block-drawn like the IMU, from its own generator, so reading it never changes the flight.
    """

    BLOCK = 128

    def __init__(self, rng: np.random.Generator, rpm_rel: float = 0.004, current_rel: float = 0.02) -> None:
        self.rng = rng
        self.rpm_rel = rpm_rel
        self.current_rel = current_rel
        self._noise: list[float] = []
        self._k = 0
        self.frozen: dict[int, tuple[float, float] | None] = {}  # ESC_STALE: motor -> its last report

    def measure(self, rpm: Sequence[float], current: Sequence[float]) -> tuple[list[float], list[float]]:
        n = len(rpm)
        k = self._k
        if k + 2 * n > len(self._noise):
            self._noise = self.rng.standard_normal(2 * n * self.BLOCK).tolist()
            k = 0
        self._k = k + 2 * n
        z = self._noise
        sr, sc = self.rpm_rel, self.current_rel
        if n == 6 and len(current) == 6:  # the hexa, every physics step: the same products, unrolled
            z0, z1, z2, z3, z4, z5, y0, y1, y2, y3, y4, y5 = z[k:k + 12]
            w0, w1, w2, w3, w4, w5 = rpm
            c0, c1, c2, c3, c4, c5 = current
            rpm_m = [w0 * (1.0 + sr * z0), w1 * (1.0 + sr * z1), w2 * (1.0 + sr * z2), w3 * (1.0 + sr * z3),
                     w4 * (1.0 + sr * z4), w5 * (1.0 + sr * z5)]
            cur_m = [c0 * (1.0 + sc * y0), c1 * (1.0 + sc * y1), c2 * (1.0 + sc * y2), c3 * (1.0 + sc * y3),
                     c4 * (1.0 + sc * y4), c5 * (1.0 + sc * y5)]
        else:
            rpm_m = [w * (1.0 + sr * z[k + i]) for i, w in enumerate(rpm)]
            cur_m = [c * (1.0 + sc * z[k + n + i]) for i, c in enumerate(current)]
        if self.frozen:
            for i, held in self.frozen.items():
                if held is None:
                    self.frozen[i] = held = (rpm_m[i], cur_m[i])
                rpm_m[i], cur_m[i] = held
        return rpm_m, cur_m


# ------------------------------------------------------------------------------------------ radio


class RadioLink:
    """The vehicle's link to its ground station at home: SNR with slow fading, loss, RADIO_LOSS fault."""

    def __init__(self, params: RadioParams, rng: np.random.Generator) -> None:
        self.params = params
        self.rng = rng
        self.fault_loss = 0.0
        self.snr_db = 30.0
        self.loss = 0.0
        self._fade = 0.0

    def update(self, distance_m: float) -> None:
        self._fade = 0.9 * self._fade + 0.436 * self.params.shadowing_db * float(self.rng.standard_normal())
        snr, loss = radio_link(distance_m, self.params, extra_loss_db=-self._fade)
        if self.fault_loss >= 1.0:
            snr = -20.0  # jammed / radio dead: no usable signal
        self.snr_db = snr
        self.loss = max(loss, self.fault_loss)

    @property
    def rssi_dbm(self) -> float:
        return radio_rssi_dbm(self.snr_db, self.params)
