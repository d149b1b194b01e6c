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
PI = math.pi
TWO_PI = 2.0 * math.pi
LIMIT_ACCEL = 1.0  # m/s^2 (about 6 deg of tilt): acc_slew while a supervisory speed limit is in force
I_LIM = 3.0  # rate-integrator clamp, rad/s^2 of angular acceleration
# module-level names: the 250 Hz loop looks these up faster than math.<name>
sqrt, sin, cos, atan2 = math.sqrt, math.sin, math.cos, math.atan2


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
    tilt_max_rad: float = math.radians(28.0)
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
        self.set_gains(gains or ControlGains())
        # setpoints
        self.xy_pos = True
        self.z_pos = True
        self.sp_n = self.sp_e = self.sp_d = 0.0
        self.sp_vn = self.sp_ve = self.sp_vd = 0.0
        self.sp_yaw = 0.0
        self.sp_yaw_rate: float | None = None  # None: hold sp_yaw
        # limits (the vehicle folds in MPC_* params and the supervisory velocity limit)
        self.vxy_max = 10.0
        self.acc_slew = 10.0  # m/s^2: rate limit of the horizontal velocity setpoint
        self._vsp_n = self._vsp_e = 0.0
        self.vz_up = 3.0
        self.vz_dn = 1.5
        # integrators
        self.reset()
        self.allocation = Allocation.HEXA
        self.failed_motor: int | None = None
        self.set_allocation(Allocation.HEXA, None)
        # last inner-loop values, for telemetry and tests
        self.roll_sp = self.pitch_sp = 0.0
        self.rate_sp = (0.0, 0.0, 0.0)  # body-rate setpoints p, q, r of the last update (the SMI's FCS_RATES)
        self.collective_n = 0.0

    def reset(self, vn: float = 0.0, ve: float = 0.0) -> None:
        """Clear the integrators; the setpoint slew restarts from the present velocity."""
        self.i_vn = self.i_ve = self.i_vd = 0.0
        self.i_p = self.i_q = self.i_r = 0.0
        self._vsp_n = vn
        self._vsp_e = ve

    def set_allocation(self, allocation: Allocation, failed_motor: int | None) -> None:
        coeffs, active = allocation_matrix(allocation, failed_motor, self.arm_m, self.k_q)
        self._coeffs = coeffs
        self._active = active
        self._n_active = sum(active)
        self._idx = [i for i in range(N_ROTORS) if active[i]]
        self._rp_coeffs = [(coeffs[i][1], coeffs[i][2]) for i in self._idx]
        self._yaw_coeffs = [coeffs[i][3] for i in self._idx]
        self._hexa_coeffs = tuple((c[1], c[2], c[3]) for c in coeffs)
        self.out = [0.0] * N_ROTORS
        self.allocation = allocation
        self.failed_motor = failed_motor if allocation is Allocation.HEX_TO_QUAD else None
        self.i_r = 0.0  # the quad cannot yaw: whatever the yaw integrator held is stale either way

    @property
    def active(self) -> list[bool]:
        return list(self._active)

    def set_gains(self, gains: ControlGains) -> None:
        """Use `gains` (the hot loop reads a flattened copy, so change gains only through here)."""
        self.gains = gains
        g = gains
        self._g = (
            g.pos_p, g.pos_p_z, g.vel_p, g.vel_i * self.dt, g.vel_p_z, g.vel_i_z * self.dt,
            g.att_p, g.yaw_p, g.rate_p, g.rate_i * self.dt, g.rate_p_yaw, g.rate_i_yaw * self.dt,
            g.acc_xy_max, math.tan(g.tilt_max_rad), g.tilt_max_rad, g.rate_max, g.yaw_rate_max,
        )  # fmt: skip

    def update(
        self,
        n: float, e: float, d: float,
        vn: float, ve: float, vd: float,
        phi: float, theta: float, psi: float,
        p: float, q: float, r: float,
    ) -> list[float]:  # fmt: skip
        (kp, kp_z, kv, kvi, kv_z, kvi_z, katt, kyaw, krate, krate_i, krate_y, krate_yi,
         acc_max, tan_tmax, tmax, rm, yrm) = self._g  # fmt: skip
        slew = self.acc_slew
        # --- position -> velocity (horizontal): P with an approach profile that respects acc_max
        if self.xy_pos:
            en = self.sp_n - n
            ee = self.sp_e - e
            vn_sp = kp * en + self.sp_vn
            ve_sp = kp * ee + self.sp_ve
            # v = sqrt(2 a dist) with a = acc_max / 2 (margin for lag), and below the slew rate
            acc_prof = acc_max if acc_max < 1.6 * slew else 1.6 * slew
            vcap = sqrt(acc_prof * sqrt(en * en + ee * ee))
            if vcap > self.vxy_max:
                vcap = self.vxy_max
        else:
            vn_sp = self.sp_vn
            ve_sp = self.sp_ve
            vcap = self.vxy_max
        vh2 = vn_sp * vn_sp + ve_sp * ve_sp
        if vh2 > vcap * vcap and vh2 > 1e-18:
            k = vcap / sqrt(vh2)
            vn_sp *= k
            ve_sp *= k
        # The horizontal velocity setpoint moves at most acc_slew per second. Healthy: 10 m/s^2, i.e.
        # setpoints pass (the tilt limit binds first), as PX4 offboard does and as the search pattern
        # needs. Supervised (velocity limit set, degraded airframe): LIMIT_ACCEL, so a setpoint step
        # (V_SAFE clamped upstream) becomes a gentle deceleration, not a stop at the tilt limit.
        dvn = vn_sp - self._vsp_n
        dve = ve_sp - self._vsp_e
        dv2 = dvn * dvn + dve * dve
        step = slew * self.dt
        if dv2 > step * step:
            k = step / sqrt(dv2)
            vn_sp = self._vsp_n + dvn * k
            ve_sp = self._vsp_e + dve * k
        self._vsp_n = vn_sp
        self._vsp_e = ve_sp
        vd_sp = kp_z * (self.sp_d - d) + self.sp_vd if self.z_pos else self.sp_vd
        if vd_sp < -self.vz_up:
            vd_sp = -self.vz_up
        elif vd_sp > self.vz_dn:
            vd_sp = self.vz_dn
        # --- velocity -> acceleration (PI), tilt-limited, conditional integration (no wind-up)
        evn = vn_sp - vn
        eve = ve_sp - ve
        evd = vd_sp - vd
        an = kv * evn + self.i_vn
        ae = kv * eve + self.i_ve
        ad = kv_z * evd + self.i_vd
        if ad > 0.7 * G:
            ad = 0.7 * G  # never command less than 0.3 g of lift
        elif ad < -0.8 * G:
            ad = -0.8 * G
        else:
            self.i_vd += kvi_z * evd
        lift = G - ad
        # The tilt is atan(a_h / lift): limit a_h against the lift actually commanded, so a
        # descending turn cannot tilt past the limit (a fixed g*tan(max) would allow ~60 deg).
        amax = lift * tan_tmax
        ah2 = an * an + ae * ae
        if ah2 > amax * amax:
            k = amax / sqrt(ah2)
            an *= k
            ae *= k
        else:
            self.i_vn += kvi * evn
            self.i_ve += kvi * eve
        # --- acceleration -> attitude and collective thrust
        cy = cos(psi)
        sy = sin(psi)
        pitch_sp = -atan2(cy * an + sy * ae, lift)
        roll_sp = atan2((cy * ae - sy * an) * cos(pitch_sp), lift)
        if pitch_sp > tmax:
            pitch_sp = tmax
        elif pitch_sp < -tmax:
            pitch_sp = -tmax
        if roll_sp > tmax:
            roll_sp = tmax
        elif roll_sp < -tmax:
            roll_sp = -tmax
        self.roll_sp = roll_sp
        self.pitch_sp = pitch_sp
        tilt_cos = cos(phi) * cos(theta)
        collective = self.mass * lift / (tilt_cos if tilt_cos > 0.5 else 0.5)
        self.collective_n = collective
        # --- attitude -> body rates (P), rates -> torques (PI)
        p_sp = katt * (roll_sp - phi)
        q_sp = katt * (pitch_sp - theta)
        if p_sp > rm:
            p_sp = rm
        elif p_sp < -rm:
            p_sp = -rm
        if q_sp > rm:
            q_sp = rm
        elif q_sp < -rm:
            q_sp = -rm
        if self.sp_yaw_rate is None:
            r_sp = kyaw * ((self.sp_yaw - psi + PI) % TWO_PI - PI)
        else:
            r_sp = self.sp_yaw_rate
        if r_sp > yrm:
            r_sp = yrm
        elif r_sp < -yrm:
            r_sp = -yrm
        self.rate_sp = (p_sp, q_sp, r_sp)
        ep = p_sp - p
        eq = q_sp - q
        er = r_sp - r
        # integrator clamps: enough to trim a weak rotor, not enough to wind up a flip
        i_p = self.i_p + krate_i * ep
        i_q = self.i_q + krate_i * eq
        i_r = self.i_r + krate_yi * er
        self.i_p = i_p = I_LIM if i_p > I_LIM else (-I_LIM if i_p < -I_LIM else i_p)
        self.i_q = i_q = I_LIM if i_q > I_LIM else (-I_LIM if i_q < -I_LIM else i_q)
        self.i_r = i_r = I_LIM if i_r > I_LIM else (-I_LIM if i_r < -I_LIM else i_r)
        return self._mix(
            collective, self.ixx * (krate * ep + i_p), self.iyy * (krate * eq + i_q), self.izz * (krate_y * er + i_r)
        )

    def _mix(self, collective: float, roll_t: float, pitch_t: float, yaw_t: float) -> list[float]:
        """Thrust per rotor (N). Fast path for the unsaturated hexa; everything else in _mix_general."""
        if self._n_active != N_ROTORS:
            return self._mix_general(collective, roll_t, pitch_t, yaw_t)
        (a0, b0, c0), (a1, b1, c1), (a2, b2, c2), (a3, b3, c3), (a4, b4, c4), (a5, b5, c5) = self._hexa_coeffs
        base = collective * (1.0 / N_ROTORS)
        t0 = base + a0 * roll_t + b0 * pitch_t + c0 * yaw_t
        t1 = base + a1 * roll_t + b1 * pitch_t + c1 * yaw_t
        t2 = base + a2 * roll_t + b2 * pitch_t + c2 * yaw_t
        t3 = base + a3 * roll_t + b3 * pitch_t + c3 * yaw_t
        t4 = base + a4 * roll_t + b4 * pitch_t + c4 * yaw_t
        t5 = base + a5 * roll_t + b5 * pitch_t + c5 * yaw_t
        if min(t0, t1, t2, t3, t4, t5) < self.thrust_min or max(t0, t1, t2, t3, t4, t5) > self.thrust_max:
            return self._mix_general(collective, roll_t, pitch_t, yaw_t)
        self.out = out = [t0, t1, t2, t3, t4, t5]
        return out

    def _mix_general(self, collective: float, roll_t: float, pitch_t: float, yaw_t: float) -> list[float]:
        """Any allocation, with saturation: give up yaw first (scaled down), then collective, then attitude."""
        lo = self.thrust_min
        hi = self.thrust_max
        u = [0.0] * self._n_active
        w = [0.0] * self._n_active
        for j, (a, b) in enumerate(self._rp_coeffs):
            u[j] = a * roll_t + b * pitch_t
            w[j] = self._yaw_coeffs[j] * yaw_t
        umin = min(u)
        umax = max(u)
        base = collective / self._n_active
        span = umax - umin
        room = hi - lo
        k_yaw = 1.0
        if span > room:  # roll/pitch alone saturate: scale them, centre the collective, no yaw
            k = room / span
            u = [x * k for x in u]
            base = lo - umin * k
            k_yaw = 0.0
        else:
            if base + umin < lo:
                base = lo - umin
            elif base + umax > hi:
                base = hi - umax
            # largest share of the yaw demand that keeps every rotor inside [lo, hi]
            for j in range(self._n_active):
                wj = w[j]
                if wj > 0.0:
                    lim = (hi - base - u[j]) / wj
                elif wj < 0.0:
                    lim = (lo - base - u[j]) / wj
                else:
                    continue
                if lim < k_yaw:
                    k_yaw = lim if lim > 0.0 else 0.0
        out = [0.0] * N_ROTORS
        for j, i in enumerate(self._idx):
            out[i] = u[j] + base + k_yaw * w[j]
        self.out = out
        return out
