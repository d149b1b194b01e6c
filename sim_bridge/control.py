"""Cascaded multicopter controller (position -> velocity -> attitude -> rate) and control allocation.

Runs once per physics step (250 Hz) on plain floats: this loop is the most expensive Python in the
vehicle (FACTS.md), so it avoids numpy, per-step allocations and small helper calls.

Allocation. Rotor i (0..5) sits at angle 30 + 60*i deg, spin alternating (PNPNPN), rotor drag torque
k_q * T_i * s_i about body z. The normal hexa allocation is the pseudo-inverse of the 4x6 effectiveness
matrix [1; -y; x; s*k_q]. The degraded "hex-to-quad" allocation (paper §V-D) switches the failed rotor
and its opposite off and flies the remaining four. With PNPNPN spins those four have the roll row
parallel to the yaw row, so yaw is not independently controllable: the quad allocation controls
thrust, roll and pitch only, and yaw is left to the rotor/frame damping (it drifts slowly; in steady
hover the roll moment and hence the yaw torque are ~0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim_bridge.api import Allocation

G = 9.80665
N_ROTORS = 6
TWO_PI = 2.0 * math.pi


def rotor_geometry(arm_m: float = 0.5) -> list[tuple[float, float, float]]:
    """(x forward, y right, spin sign) of rotors 1..6."""
    out = []
    for i in range(N_ROTORS):
        a = math.radians(30.0 + 60.0 * i)
        out.append((arm_m * math.cos(a), arm_m * math.sin(a), 1.0 if i % 2 == 0 else -1.0))
    return out


def opposite_motor(motor: int) -> int:
    """1-based number of the rotor opposite `motor` (1..6)."""
    return (motor - 1 + 3) % N_ROTORS + 1


def allocation_matrix(
    allocation: Allocation, failed_motor: int | None, arm_m: float, k_q: float
) -> tuple[list[tuple[float, float, float, float]], list[bool]]:
    """Per-rotor coefficients (collective, roll, pitch, yaw) -> thrust, and which rotors are active."""
    geo = rotor_geometry(arm_m)
    active = [True] * N_ROTORS
    if allocation is Allocation.HEX_TO_QUAD:
        if failed_motor is None or not 1 <= failed_motor <= N_ROTORS:
            raise ValueError(f"hex-to-quad needs the failed motor 1..6, got {failed_motor!r}")
        active[failed_motor - 1] = False
        active[opposite_motor(failed_motor) - 1] = False
    idx = [i for i in range(N_ROTORS) if active[i]]
    rows = [[1.0] * len(idx), [-geo[i][1] for i in idx], [geo[i][0] for i in idx]]
    if allocation is Allocation.HEXA:
        rows.append([geo[i][2] * k_q for i in idx])
    pinv = np.linalg.pinv(np.array(rows))  # shape (n_active, n_axes)
    coeffs: list[tuple[float, float, float, float]] = [(0.0, 0.0, 0.0, 0.0)] * N_ROTORS
    for row, i in enumerate(idx):
        c = [float(x) for x in pinv[row]]
        coeffs[i] = (c[0], c[1], c[2], c[3] if len(c) > 3 else 0.0)
    return coeffs, active


@dataclass
class ControlGains:
    pos_p: float = 0.95  # 1/s
    pos_p_z: float = 1.0
    vel_p: float = 1.8  # 1/s
    vel_i: float = 0.4  # 1/s^2
    vel_p_z: float = 3.0
    vel_i_z: float = 1.0
    att_p: float = 5.0  # 1/s
    yaw_p: float = 2.0
    rate_p: float = 14.0  # angular accel per rad/s of error
    rate_i: float = 6.0
    rate_p_yaw: float = 2.0
    rate_i_yaw: float = 0.5
    acc_xy_max: float = 3.0  # deceleration budget of the approach profile, m/s^2
    tilt_max_rad: float = math.radians(35.0)
    rate_max: float = 3.0  # roll/pitch rate limit, rad/s
    yaw_rate_max: float = math.radians(45.0)


class FlightController:
    """Setpoints in, per-rotor thrust demands (N) out.

    Horizontal and vertical channels each follow a position or a velocity setpoint (`xy_pos`,
    `z_pos`); velocity setpoints act as feed-forward when the channel holds a position.
    """

    def __init__(
        self,
        dt: float,
        mass_kg: float,
        inertia: tuple[float, float, float],
        arm_m: float,
        k_q: float,
        thrust_min_n: float,
        thrust_max_n: float,
        gains: ControlGains | None = None,
    ) -> None:
        self.dt = dt
        self.mass = mass_kg
        self.ixx, self.iyy, self.izz = inertia
        self.arm_m = arm_m
        self.k_q = k_q
        self.thrust_min = thrust_min_n
        self.thrust_max = thrust_max_n
        self.gains = gains or ControlGains()
        # setpoints
        self.xy_pos = True
        self.z_pos = True
        self.sp_n = self.sp_e = self.sp_d = 0.0
        self.sp_vn = self.sp_ve = self.sp_vd = 0.0
        self.sp_yaw = 0.0
        self.sp_yaw_rate: float | None = None  # None: hold sp_yaw
        # limits (the vehicle folds in MPC_* params and the supervisory velocity limit)
        self.vxy_max = 10.0
        self.vz_up = 3.0
        self.vz_dn = 1.5
        # integrators
        self.reset()
        self.allocation = Allocation.HEXA
        self.failed_motor: int | None = None
        self.set_allocation(Allocation.HEXA, None)
        self.out = [0.0] * N_ROTORS
        self._yaw_part = [0.0] * N_ROTORS
        # last inner-loop values, for telemetry and tests
        self.roll_sp = self.pitch_sp = 0.0
        self.collective_n = 0.0

    def reset(self) -> None:
        self.i_vn = self.i_ve = self.i_vd = 0.0
        self.i_p = self.i_q = self.i_r = 0.0

    def set_allocation(self, allocation: Allocation, failed_motor: int | None) -> None:
        coeffs, active = allocation_matrix(allocation, failed_motor, self.arm_m, self.k_q)
        self._coeffs = coeffs
        self._active = active
        self._n_active = sum(active)
        self.allocation = allocation
        self.failed_motor = failed_motor if allocation is Allocation.HEX_TO_QUAD else None

    @property
    def active(self) -> list[bool]:
        return list(self._active)

    def update(
        self,
        n: float, e: float, d: float,
        vn: float, ve: float, vd: float,
        phi: float, theta: float, psi: float,
        p: float, q: float, r: float,
    ) -> list[float]:  # fmt: skip
        g = self.gains
        dt = self.dt
        # --- position -> velocity (horizontal): P with an approach profile that respects a_max
        if self.xy_pos:
            en = self.sp_n - n
            ee = self.sp_e - e
            vn_sp = g.pos_p * en + self.sp_vn
            ve_sp = g.pos_p * ee + self.sp_ve
            dist = math.sqrt(en * en + ee * ee)
            vcap = math.sqrt(2.0 * g.acc_xy_max * 0.5 * dist)  # half the budget: margin for lag
            vcap = vcap if vcap < self.vxy_max else self.vxy_max
        else:
            vn_sp = self.sp_vn
            ve_sp = self.sp_ve
            vcap = self.vxy_max
        vh = math.sqrt(vn_sp * vn_sp + ve_sp * ve_sp)
        if vh > vcap and vh > 1e-9:
            k = vcap / vh
            vn_sp *= k
            ve_sp *= k
        # vertical
        vd_sp = g.pos_p_z * (self.sp_d - d) + self.sp_vd if self.z_pos else self.sp_vd
        if vd_sp < -self.vz_up:
            vd_sp = -self.vz_up
        elif vd_sp > self.vz_dn:
            vd_sp = self.vz_dn
        # --- velocity -> acceleration (PI), tilt-limited
        evn = vn_sp - vn
        eve = ve_sp - ve
        evd = vd_sp - vd
        an = g.vel_p * evn + self.i_vn
        ae = g.vel_p * eve + self.i_ve
        ad = g.vel_p_z * evd + self.i_vd
        amax = G * math.tan(g.tilt_max_rad)
        ah = math.sqrt(an * an + ae * ae)
        sat_xy = ah > amax
        if sat_xy:
            k = amax / ah
            an *= k
            ae *= k
        else:  # conditional integration: no wind-up while the tilt limit is active
            self.i_vn += g.vel_i * evn * dt
            self.i_ve += g.vel_i * eve * dt
        if ad > 0.7 * G:
            ad = 0.7 * G  # never command a dive faster than 0.3 g of lift
        elif ad < -0.8 * G:
            ad = -0.8 * G
        else:
            self.i_vd += g.vel_i_z * evd * dt
        # --- acceleration -> attitude and collective thrust
        cy = math.cos(psi)
        sy = math.sin(psi)
        a_fwd = cy * an + sy * ae
        a_right = -sy * an + cy * ae
        lift = G - ad
        pitch_sp = -math.atan2(a_fwd, lift)
        roll_sp = math.atan2(a_right * math.cos(pitch_sp), lift)
        tmax = g.tilt_max_rad
        pitch_sp = tmax if pitch_sp > tmax else (-tmax if pitch_sp < -tmax else pitch_sp)
        roll_sp = tmax if roll_sp > tmax else (-tmax if roll_sp < -tmax else roll_sp)
        self.roll_sp = roll_sp
        self.pitch_sp = pitch_sp
        tilt_cos = math.cos(phi) * math.cos(theta)
        if tilt_cos < 0.5:
            tilt_cos = 0.5
        collective = self.mass * lift / tilt_cos
        self.collective_n = collective
        # --- attitude -> body rates
        p_sp = g.att_p * (roll_sp - phi)
        q_sp = g.att_p * (pitch_sp - theta)
        rm = g.rate_max
        p_sp = rm if p_sp > rm else (-rm if p_sp < -rm else p_sp)
        q_sp = rm if q_sp > rm else (-rm if q_sp < -rm else q_sp)
        if self.sp_yaw_rate is None:
            ey = (self.sp_yaw - psi + math.pi) % TWO_PI - math.pi
            r_sp = g.yaw_p * ey
        else:
            r_sp = self.sp_yaw_rate
        yrm = g.yaw_rate_max
        r_sp = yrm if r_sp > yrm else (-yrm if r_sp < -yrm else r_sp)
        # --- rates -> torques (PI)
        ep = p_sp - p
        eq = q_sp - q
        er = r_sp - r
        self.i_p += g.rate_i * ep * dt
        self.i_q += g.rate_i * eq * dt
        self.i_r += g.rate_i_yaw * er * dt
        # integrator clamps: enough to trim a lost 40 % rotor, not enough to wind up a flip
        ilim = 3.0
        self.i_p = ilim if self.i_p > ilim else (-ilim if self.i_p < -ilim else self.i_p)
        self.i_q = ilim if self.i_q > ilim else (-ilim if self.i_q < -ilim else self.i_q)
        self.i_r = ilim if self.i_r > ilim else (-ilim if self.i_r < -ilim else self.i_r)
        roll_t = self.ixx * (g.rate_p * ep + self.i_p)
        pitch_t = self.iyy * (g.rate_p * eq + self.i_q)
        yaw_t = self.izz * (g.rate_p_yaw * er + self.i_r)
        return self._mix(collective, roll_t, pitch_t, yaw_t)

    def _mix(self, collective: float, roll_t: float, pitch_t: float, yaw_t: float) -> list[float]:
        """Thrust per rotor; on saturation give up yaw first (scaled down), then collective, then attitude."""
        lo = self.thrust_min
        hi = self.thrust_max
        out = self.out
        yaw_part = self._yaw_part
        c = self._coeffs
        act = self._active
        umin = 1e9
        umax = -1e9
        for i in range(N_ROTORS):
            if act[i]:
                ci = c[i]
                u = ci[1] * roll_t + ci[2] * pitch_t
                out[i] = u
                yaw_part[i] = ci[3] * yaw_t
                if u < umin:
                    umin = u
                if u > umax:
                    umax = u
        base = collective / self._n_active
        span = umax - umin
        room = hi - lo
        if span > room:  # roll/pitch alone saturate: scale them, centre the collective, no yaw
            k = room / span
            for i in range(N_ROTORS):
                out[i] *= k
            base = lo - umin * k
            k_yaw = 0.0
        else:
            if base + umin < lo:
                base = lo - umin
            elif base + umax > hi:
                base = hi - umax
            # largest share of the yaw demand that keeps every rotor inside [lo, hi]
            k_yaw = 1.0
            for i in range(N_ROTORS):
                w = yaw_part[i]
                if w > 0.0:
                    lim = (hi - base - out[i]) / w
                elif w < 0.0:
                    lim = (lo - base - out[i]) / w
                else:
                    continue
                if lim < k_yaw:
                    k_yaw = lim if lim > 0.0 else 0.0
        for i in range(N_ROTORS):
            out[i] = out[i] + base + k_yaw * yaw_part[i] if act[i] else 0.0
        return out
