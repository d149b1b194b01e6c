"""Health vector H_i = <sigma_nav, sigma_prop, sigma_comm> from atomic signals (paper Table IV). PURE.

No clock, no I/O: every method takes `now` and the latest signals. The monitor feeds it what arrived
on the SMI; tests feed it a story on a stepped clock.

Table IV rows, each behind a persistence filter (N consecutive evaluations) so noise never trips one:

| row                     | condition                                   | sigma          |
|-------------------------|---------------------------------------------|----------------|
| RPM mismatch (motor i)  | abs(rpm_meas_i - rpm_expected_i) > EPS_RPM, | prop DEGRADED  |
|                         | or its signed mean (TAU_RPM_MEAN) > EPS_RPM_MEAN |           |
| battery voltage         | V_batt <= V_CRIT                            | prop DEGRADED  |
| GNSS HDOP               | HDOP > HDOP_MAX                             | nav FAILED     |
| heartbeat timeout       | t - t_last_hb > TAU_TIMEOUT                 | comm FAILED    |
| SNR                     | SNR < SNR_MIN                               | comm FAILED    |
| GNSS channel lost       | one receiver excluded / no fix (nav_consistency) | nav DEGRADED |
| no consistent channel   | both lost, or inconsistent and unresolved   | nav FAILED     |
| SoC mismatch (FHA F5)   | abs(SoC - SoC_count) > SOC_DIFF_MAX (or     | prop DEGRADED  |
|                         | SOC_JUMP), SoC_count = SoC_0 - int I dt / C |                |
|                         | (BAT_CAPACITY_AH); or the open-circuit      |                |
|                         | voltage V_batt + I BAT_R_INT off            |                |
|                         | BAT_CELLS x OCV_CELL_CURVE(any SoC between  |                |
|                         | SoC and SoC_count) by > EPS_OCV +           |                |
|                         | EPS_R_INT abs(I) for TAU_OCV (NaN: off)     |                |

plus: GNSS fix below 3D → nav FAILED; FCS self-check false → prop DEGRADED; and a module whose frames
stop (no authentic frame for max(STALE_MIN_S, STALE_PERIODS × its DBC cycle)) is itself a fault of its
component. A module never heard from at all is reported (`HealthReport.missing`, in the vector) but
neither latched nor handed to the contracts.

`rpm_expected` is the commanded rpm passed through the motor's own first-order lag (MOTOR_TAU) and
voltage limit: the measured rpm legitimately trails the command by up to ~50 ms in every manoeuvre,
so comparing against the raw command would either trip in nominal flight or need an EPS_RPM so large
that a 40 % thrust loss (rpm → 0.775 × command) took hundreds of ms to show.

Faults latch: a motor, a pack or a receiver does not heal in flight, and un-declaring a fault would
let the SCM undo the contract's action. `reset()` is for the ground (after disarm / maintenance).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from fmu_gateway.geofence import Geofence
from fmu_gateway.nav_consistency import (
    ChannelSample,
    NavConsistencyParams,
    NavConsistencyState,
    nav_consistency,
)
from fmu_gateway.params import OCV_CELL_CURVE, FmuParams
from swarm_proto import smi as smi_facts
from swarm_proto.health import Fault, HealthVector
from swarm_proto.smi import FCS_RATES, Sigma  # Sigma: the DBC's SigmaNav/Prop/Comm table (re-exported)

NAV, PROP, COMM = "nav", "prop", "comm"

# The policy: which row degrades which component, and how far.
FAULT_EFFECT: dict[Fault, tuple[str, Sigma]] = {
    Fault.RPM_MISMATCH: (PROP, Sigma.DEGRADED),
    Fault.ROTOR_DIVERGENCE: (PROP, Sigma.DEGRADED),
    Fault.FC_OUTPUT: (PROP, Sigma.DEGRADED),
    Fault.MOTOR_STUCK_ON: (PROP, Sigma.DEGRADED),
    Fault.SOC_MISMATCH: (PROP, Sigma.DEGRADED),
    Fault.GEOFENCE: (NAV, Sigma.DEGRADED),  # where it is, it cannot fly the mission
    Fault.V_CRIT: (PROP, Sigma.DEGRADED),
    Fault.STALE_MOTORS: (PROP, Sigma.DEGRADED),
    Fault.STALE_BATTERY: (PROP, Sigma.DEGRADED),
    Fault.STALE_FCS: (PROP, Sigma.DEGRADED),
    Fault.FCS_FAULT: (PROP, Sigma.DEGRADED),
    Fault.HDOP: (NAV, Sigma.FAILED),
    Fault.GNSS_CHANNEL: (NAV, Sigma.DEGRADED),
    Fault.NAV_INCONSISTENT: (NAV, Sigma.FAILED),
    Fault.GNSS_FIX: (NAV, Sigma.FAILED),
    Fault.STALE_GNSS: (NAV, Sigma.FAILED),
    Fault.HB_TIMEOUT: (COMM, Sigma.FAILED),
    Fault.SNR: (COMM, Sigma.FAILED),
    Fault.STALE_LINK: (COMM, Sigma.FAILED),
}


def health_vector(faults: Fault) -> HealthVector:
    """H_i of a set of fault rows under FAULT_EFFECT: each component at the worst sigma a row gives it."""
    worst = {NAV: Sigma.NOMINAL, PROP: Sigma.NOMINAL, COMM: Sigma.NOMINAL}
    for row, (comp, sigma) in FAULT_EFFECT.items():
        if faults & row and sigma > worst[comp]:
            worst[comp] = sigma
    return HealthVector(worst[NAV], worst[PROP], worst[COMM])


@dataclass
class Signals:
    """Latest authentic atomic signals and when they arrived (None = never). Filled by the monitor."""

    motors_t: float | None = None
    rpm_cmd: list[float] = field(default_factory=lambda: [0.0] * 6)
    rpm_meas: list[float] = field(default_factory=lambda: [0.0] * 6)
    battery_t: float | None = None
    v_batt: float = math.nan
    i_batt: float = 0.0
    soc: float = math.nan
    gnss_t: float | None = None
    hdop: float = math.nan
    satellites: int = 0
    fix_type: int = 0
    link_t: float | None = None
    snr_db: float = math.nan
    link_hb_age: float | None = None  # s at link_t; None = not reported
    fcs_t: float | None = None
    fcs_ok: bool = True
    rates_t: float | None = None  # FCS_RATES
    nav_t: float | None = None  # NAV: north, east (m from home), height above home
    pos_n: float = math.nan
    pos_e: float = math.nan
    alt_rel: float = math.nan
    chan_t: float | None = None  # GNSS_CHANNELS: both receivers and the NAV's exclusion
    chan: ChannelSample | None = None
    scm_t: float | None = None
    mesh_hb_age: float | None = None  # s at scm_t; None = no mesh heartbeat yet


class Debounce:
    """Trips after `n` consecutive true updates; any false update restarts the count."""

    __slots__ = ("n", "count")

    def __init__(self, n: int) -> None:
        self.n = n
        self.count = 0

    def update(self, cond: bool) -> bool:
        self.count = self.count + 1 if cond else 0
        return self.count >= self.n


@dataclass(frozen=True)
class HealthReport:
    vector: HealthVector
    faults: Fault  # every latched fault
    new: Fault  # faults that tripped at this evaluation
    failed_motors: frozenset[int]  # 1-based
    missing: Fault = Fault.NONE  # modules never heard from (past the grace): in the vector, not latched
    unisolated: bool = False  # ROTOR_DIVERGENCE whose direction fits no single rotor
    stuck_motors: frozenset[int] = frozenset()  # MOTOR_STUCK_ON: above its command, or off and turning (1-based)
    fence_outside: bool = False  # GEOFENCE tripped with the vehicle already beyond the edge

    @property
    def failed_motor(self) -> int:
        """The first failed motor (1..6), 0 if none: FMU_HEALTH.FailedMotor."""
        return min(self.failed_motors) if self.failed_motors else 0


def pack_ocv(soc_pct: float, cells: int) -> float:
    """Open-circuit voltage (V) of `cells` in series at `soc_pct` (%) on OCV_CELL_CURVE; NaN stays NaN."""
    if math.isnan(soc_pct):
        return math.nan
    x = soc_pct / 100.0
    s0, v0 = OCV_CELL_CURVE[0]
    if x <= s0:
        return cells * v0
    for s1, v1 in OCV_CELL_CURVE[1:]:
        if x <= s1:
            return cells * (v0 + (v1 - v0) * (x - s0) / (s1 - s0))
        s0, v0 = s1, v1
    return cells * v0


VBUS_WINDOW = 64  # motor samples (256 ms at 250 Hz): covers a flight core refreshing its limit at 10 Hz

# The SMI frame whose cycle time (GenMsgCycleTime in smi.dbc, the only place it is written) sets each
# group's staleness limit.
CYCLE_FRAME = {"motors": "MOTOR_RPM", "battery": "BATTERY", "gnss": "GNSS", "link": "LINK", "fcs": "FCS_STATUS",
               "rates": FCS_RATES, "scm": "SCM_HEARTBEAT"}


def dbc_cycles() -> dict[str, float]:
    """Cycle time (s) of every group, read from the DBC by its one reader (`swarm_proto.smi`)."""
    return {group: smi_facts.cycle_s(frame) for group, frame in CYCLE_FRAME.items()}
STALE_FAULT = {
    "motors": Fault.STALE_MOTORS,
    "battery": Fault.STALE_BATTERY,
    "gnss": Fault.STALE_GNSS,
    "link": Fault.STALE_LINK,
    "fcs": Fault.STALE_FCS,
    "rates": Fault.STALE_FCS,  # the flight core's rate report is part of the FCS
}


class CmdMon:
    """The MON channel of the flight computer's output (paper §V: the FCS in CMD/MON). PURE.

    The CMD channel turns rate setpoints into torques (PI on the rate error) and the mixer turns those
    into motor commands. The MON replica runs the same rate law on the same setpoints and the gyro, and
    compares the angular acceleration it wants (MON_RATE_P e + its own integral, clamped at MON_I_LIM)
    with the one the commanded rotor speeds make (RotorTorque.coeff x rpm_cmd^2): a frozen, saturated,
    inverted or mis-allocated output disagrees, while the ESCs obey it and the RPM check sees nothing.
    Roll and pitch only: yaw authority is the first the mixer gives up, and hex-to-quad has none.

    The flight computer's own integrator is not on the SMI, so the MON's starts elsewhere: the difference
    is a constant offset, which `bias` learns (average of the disagreement over MON_BIAS_TAU). Against it
    two faults that a 3 rad/s^2 disagreement sees only once the vehicle has drifted show at once:
    an inverted torque points against the command (`out . (demand + bias) < 0`: the sign test of the
    hypotheses out = command and out = -command), and a frozen output holds bit-identical while the
    demand it should follow moves on.

    RpmCmd is sent in 1 rpm, so a live loop's output holds bit-identical while its own command moves
    inside the rounding: `quant_bound` is how far (per axis) that command can be from the torque the
    held rpm make. Against it the frozen test compares the disagreement's mean over the hold's last
    `window` samples (gyro noise, ~0.04 rad/s^2 a sample, averages down by sqrt(window)).
    """

    def __init__(self, p: FmuParams, rotors: RotorTorque) -> None:
        self.p = p
        self.rotors = rotors
        self.window = p.N_PERSIST_FROZEN
        self._abs_coeff = tuple((abs(c[0]), abs(c[1])) for c in rotors.coeff)
        self.reset()

    def reset(self) -> None:
        self.i_p = self.i_q = 0.0
        self.disagreement = (0.0, 0.0)
        self.bias: tuple[float, float] | None = None  # learned FC-integrator offset of the disagreement
        self.bias_n = 0  # samples it has learnt from: a plain mean until MON_BIAS_TAU's worth
        self.inner = 0.0  # out . (demand + bias) at the last sample: the output against the FC's own command
        self._win_p = [0.0] * self.window  # the last `window` disagreements (a ring), for the frozen test,
        self._win_q = [0.0] * self.window
        self._win_b: list[tuple[float, float]] = [(0.0, 0.0)] * self.window  # and the offset each came with
        self._win_i = 0

    def update(self, gyro: tuple[float, float, float], rate_sp: tuple[float, float, float], rpm_cmd: list[float],
               dt: float) -> tuple[float, float]:
        p = self.p
        lim = p.MON_I_LIM
        ep, eq = rate_sp[0] - gyro[0], rate_sp[1] - gyro[1]
        ki = p.MON_RATE_I * dt
        i_p = self.i_p + ki * ep
        i_q = self.i_q + ki * eq
        self.i_p = i_p = lim if i_p > lim else (-lim if i_p < -lim else i_p)
        self.i_q = i_q = lim if i_q > lim else (-lim if i_q < -lim else i_q)
        out_p, out_q, _ = self.rotors.alpha_of(rpm_cmd)
        dem_p, dem_q = p.MON_RATE_P * ep + i_p, p.MON_RATE_P * eq + i_q
        dp, dq = out_p - dem_p, out_q - dem_q
        self.disagreement = (dp, dq)
        b = self.bias
        if b is None:
            b = self.bias = (dp, dq) if math.isfinite(dp) and math.isfinite(dq) else (0.0, 0.0)
            self.bias_n = 1
        self.inner = out_p * (dem_p + b[0]) + out_q * (dem_q + b[1])  # output . the FC's command (demand + offset)
        i = self._win_i
        self._win_p[i], self._win_q[i], self._win_b[i] = dp, dq, b
        self._win_i = (i + 1) % self.window
        return dp, dq

    def window_mean(self) -> tuple[float, float]:
        """Mean disagreement (roll, pitch) over the last `window` samples (NaN if any was NaN)."""
        n = self.window
        return sum(self._win_p) / n, sum(self._win_q) / n

    @property
    def window_bias(self) -> tuple[float, float]:
        """The offset as it was when the oldest sample of the window came: one the window has not moved."""
        return self._win_b[self._win_i]

    def quant_bound(self, rpm_cmd: list[float]) -> tuple[float, float]:
        """How far (rad/s^2, roll and pitch) the torque of commands that round to `rpm_cmd` can be from
        the torque `rpm_cmd` makes: each within 0.5 rpm, so each rpm^2 within |rpm| + 0.25."""
        qp = qq = 0.0
        for (cp, cq), r in zip(self._abs_coeff, rpm_cmd, strict=True):
            w = abs(r) + 0.25
            qp += cp * w
            qq += cq * w
        return qp, qq

    def learn_bias(self, dt: float, held: bool = False) -> None:
        """Move the offset toward the last disagreement (only while no fault is being confirmed). During a
        held output only at 1/MON_BIAS_TAU: never while it is still the first samples' plain mean."""
        b, (dp, dq) = self.bias, self.disagreement
        a = dt / self.p.MON_BIAS_TAU
        if b is None or not (math.isfinite(dp) and math.isfinite(dq)) or (held and a * (self.bias_n + 1) <= 1.0):
            return
        self.bias_n += 1
        a = a if a * self.bias_n > 1.0 else 1.0 / self.bias_n  # the first samples' mean: one is gyro noise
        self.bias = (b[0] + a * (dp - b[0]), b[1] + a * (dq - b[1]))


class RotorTorque:
    """Analytical redundancy between two sensors the FCS reports: the ESCs' rotor speeds and the gyro. PURE.

    The thrust of rotor i is k rpm_i^2 (k = MOTOR_THRUST_MAX / MOTOR_RPM_MAX^2); with the rotor geometry
    and the inertia this gives the angular acceleration the rotors cause. Over ALPHA_WINDOW samples the
    gyro's change is compared with the integral of that prediction (thrust acts one sample after the
    speed is measured). The residual, in rad/s^2, is what rotates the body that the reported speeds do not
    explain: a rotor that lost lift while its ESC reports the commanded rpm (a damaged propeller; an ESC
    whose telemetry lies or froze while its motor fails). It is meaningless with the skids loaded (contact
    torques), so a ground contact restarts the window. Its direction names the rotor: losing lift on
    rotor i leaves exactly -(its contribution), a direction 60 degrees from its neighbours'.
    """

    def __init__(self, p: FmuParams) -> None:
        k = p.MOTOR_THRUST_MAX / (p.MOTOR_RPM_MAX * p.MOTOR_RPM_MAX)
        self.coeff: list[tuple[float, float, float]] = []  # angular acceleration per rpm^2, per rotor
        for i in range(6):
            a = math.radians(30.0 + 60.0 * i)
            x, y, spin = p.ROTOR_ARM_M * math.cos(a), p.ROTOR_ARM_M * math.sin(a), 1.0 if i % 2 == 0 else -1.0
            self.coeff.append((-y * k / p.VEH_IXX, x * k / p.VEH_IYY, spin * p.ROTOR_K_Q * k / p.VEH_IZZ))
        self._flat = tuple(x for c in self.coeff for x in c)
        self.w = p.ALPHA_WINDOW
        # Euler's equations: the body's own gyroscopic coupling (I_yy - I_zz) q r / I_xx etc.
        self._gyro_k = ((p.VEH_IYY - p.VEH_IZZ) / p.VEH_IXX, (p.VEH_IZZ - p.VEH_IXX) / p.VEH_IYY,
                        (p.VEH_IXX - p.VEH_IYY) / p.VEH_IZZ)
        self.reset()

    def reset(self) -> None:
        self._om: list[tuple[float, float, float]] = []
        self._al: list[tuple[float, float, float]] = []
        self._dt = 0.0
        self.residual = (0.0, 0.0, 0.0)

    def update(self, gyro: tuple[float, float, float], rpm: list[float], dt: float | None) -> tuple[float, float, float] | None:
        """One paired sample; returns the residual (rad/s^2 per axis) once the window is full, else None."""
        if dt is None or dt <= 0.0 or abs(dt - self._dt) > 1e-6:  # a lost or odd sample: restart the window
            self.reset()
            self._dt = dt if dt is not None and dt > 0.0 else 0.0
        lp, lq, lr = self.alpha_of(rpm)
        gp, gq, gr = gyro
        kp, kq, kr = self._gyro_k
        om, al, n = self._om, self._al, self.w
        om.append(gyro)
        al.append((lp + kp * gq * gr, lq + kq * gp * gr, lr + kr * gp * gq))
        if len(om) > n + 1:
            del om[0]
        if len(al) > n + 2:
            del al[0]
        if len(al) < n + 2 or self._dt == 0.0:
            return None
        sp = sq = sr = 0.0
        for j in range(n):  # alpha of samples k-W-1 .. k-2 moved the body from sample k-W to k
            a = al[j]
            sp += a[0]
            sq += a[1]
            sr += a[2]
        t = n * self._dt
        o0, o1 = om[0], om[-1]
        self.residual = ((o1[0] - o0[0]) / t - sp / n, (o1[1] - o0[1]) / t - sq / n, (o1[2] - o0[2]) / t - sr / n)
        return self.residual

    def alpha_of(self, rpm: list[float]) -> tuple[float, float, float]:
        """Angular acceleration (rad/s^2 per axis) six rotors at `rpm` make: unrolled, it runs at 250 Hz."""
        c = self._flat
        w0, w1, w2, w3, w4, w5 = rpm
        s0, s1, s2, s3, s4, s5 = w0 * w0, w1 * w1, w2 * w2, w3 * w3, w4 * w4, w5 * w5
        return (c[0] * s0 + c[3] * s1 + c[6] * s2 + c[9] * s3 + c[12] * s4 + c[15] * s5,
                c[1] * s0 + c[4] * s1 + c[7] * s2 + c[10] * s3 + c[13] * s4 + c[16] * s5,
                c[2] * s0 + c[5] * s1 + c[8] * s2 + c[11] * s3 + c[14] * s4 + c[17] * s5)

    def isolate(self, r: tuple[float, float, float], min_cos: float = 0.9) -> int:
        """The rotor (1..6) whose lost lift best explains residual `r` (roll/pitch direction), 0 if none fits."""
        norm = math.hypot(r[0], r[1])
        if not norm > 0.0:
            return 0
        best, best_cos = 0, min_cos
        for i, (cp, cq, _) in enumerate(self.coeff):
            c = -(r[0] * cp + r[1] * cq) / (norm * math.hypot(cp, cq))
            if c > best_cos:
                best, best_cos = i + 1, c
        return best


class HealthDeriver:
    """Derives H_i from signals. Call `on_motor_sample` for every motor frame, `evaluate` every tick."""

    def __init__(
        self, params: FmuParams, start_t: float, cycles: dict[str, float] | None = None, fence: Geofence | None = None
    ) -> None:
        self.p = params
        self.fence = fence  # None: no run-time containment (no fence configured)
        self.start_t = start_t
        self.cycles = dbc_cycles() if cycles is None else dict(cycles)
        self.nav_params = NavConsistencyParams()
        self.reset(start_t)

    def reset(self, now: float) -> None:
        p = self.p
        self.start_t = now
        self.latched = Fault.NONE
        self._latched_i = 0  # int(self.latched): IntFlag arithmetic costs ~1 us an operation on the 250 Hz path
        self.nav_consistency = NavConsistencyState()
        self.failed_motors: set[int] = set()
        self._expected: list[float] | None = None
        self._expected_lo: list[float] = [0.0] * 6
        self._v_window = [p.MOTOR_V_NOM] * VBUS_WINDOW  # until measured: no limit below rpm_max
        self._v_idx = 0
        self._v_hi = self._v_lo = p.MOTOR_V_NOM  # max/min of _v_window, kept as samples come in
        self._v_last = (p.MOTOR_V_NOM, p.MOTOR_V_NOM)  # the two VBus samples before this one (median of 3)
        self._alpha_dt, self._alpha = -1.0, 0.0
        # Staleness timeouts per group, fixed for the parameters (evaluated every tick).
        self._stale_rows = tuple(
            (attr, max(p.STALE_MIN_S, p.STALE_PERIODS * self.cycles[group]), bit) for attr, group, bit in _STALE_ROWS
        )
        self._scm_fresh = max(p.STALE_MIN_S, p.STALE_PERIODS * self.cycles["scm"])
        self._residual = [0.0] * 6
        self._rpm_counts = [0] * 6  # consecutive samples over EPS_RPM, per motor
        self._rpm_mean = [0.0] * 6  # the signed residual's mean (TAU_RPM_MEAN), per motor
        self._mean_dt, self._beta = -1.0, 0.0
        self.max_mean_rpm = 0.0  # largest abs(mean residual) seen while no motor is declared failed
        self._stuck_counts = [0] * 6  # consecutive samples commanded 0 and above STUCK_RPM, per motor
        self.stuck_motors: set[int] = set()
        self._batt_db = Debounce(p.N_PERSIST_BATT)
        self._batt_hard_db = Debounce(p.N_PERSIST_BATT_HARD)
        self._hdop_db = Debounce(p.N_PERSIST_GNSS)
        self._fix_db = Debounce(p.N_PERSIST_GNSS)
        self._snr_db = Debounce(p.N_PERSIST_SNR)
        self._fcs_db = Debounce(3)
        # correlated detection: rotor-torque residual (per FCS_RATES sample) and BMS current steps
        self._rotor = RotorTorque(p)
        self._mon = CmdMon(p, self._rotor)
        self._mon_count = 0
        self._inv_cusum = 0.0  # CUSUM of -(out . command) - EPS_INV
        self._held = 0  # consecutive samples of a bit-identical output
        self._mon_prev_cmd: list[float] | None = None
        self.max_cmdmon = 0.0  # largest airborne CMD/MON disagreement seen while it had not tripped
        self.max_inv_cusum = 0.0  # largest airborne inverted-torque CUSUM that did not trip
        self.max_held = 0  # longest airborne run of a bit-identical output that did not trip
        self._alpha_count = 0
        self._alpha_sum = [0.0, 0.0, 0.0]
        self._alpha_start = 0.0
        self._div_t: float | None = None  # onset of a confirmed (N_PERSIST_ALPHA) divergence
        self._rotor_quiet_until = -math.inf
        self._unisolated = False
        self._i_t: float | None = None  # last BMS sample seen
        self._i_ref = math.nan
        self._i_steps: list[float] = []  # times of current steps in the last 0.2 s
        self._soc0 = math.nan  # the gauge's first report (%), and the charge drawn since (Ah)
        self._ah = 0.0
        self._i_prev = math.nan
        self._soc_db = Debounce(p.N_PERSIST_SOC)
        self._soc_jump_db = Debounce(p.N_PERSIST_SOC_JUMP)
        self._ocv_t: float | None = None  # the BATTERY sample the open-circuit check last saw
        self._ocv_since: float | None = None  # when its disagreement began (sample time)
        self.ocv_residual = 0.0  # V: the open-circuit estimate's distance from the curve at the last sample ...
        self.ocv_tolerance = 0.0  # V: ... and what it was allowed there (EPS_OCV + EPS_R_INT |I|)
        self.max_ocv_residual = 0.0  # largest residual while the check had not tripped (inf: a non-finite input)
        self.max_ocv_ratio = 0.0  # largest residual / tolerance while it had not tripped: 1 / the margin
        self.ocv_tripped = False  # SOC_MISMATCH came from the open-circuit check (not the charge count)
        self._gf_db = Debounce(p.N_PERSIST_GF)
        self._fence_outside = False
        self.fence_margin = math.inf  # m, at the last NAV sample
        self.soc_estimate = math.nan  # %: soc0 - drawn / capacity
        self.max_residual_alpha = 0.0  # largest airborne rotor-torque residual seen while nothing tripped
        self._pending = 0
        self._report = HealthReport(HealthVector(), Fault.NONE, Fault.NONE, frozenset())
        self.max_residual_rpm = 0.0  # largest residual seen while no motor is declared failed

    @property
    def residual_rpm(self) -> tuple[float, ...]:
        """abs(rpm_meas - rpm_expected) per motor at the last sample."""
        return tuple(self._residual)

    # ------------------------------------------------------------------ motors (per sample)
    def on_motor_sample(
        self, rpm_cmd: list[float], rpm_meas: list[float], sample_dt: float | None, v_bus: float = math.nan
    ) -> None:
        """One MOTOR_RPM sample; `sample_dt` = time since the previous sample (None for the first),
        `v_bus` = the ESC supply voltage carried in the same frame."""
        p = self.p
        if v_bus == v_bus and v_bus > 0.0:  # not NaN
            # Median of the last three samples: one sample far off (a near-0 V reading, a one-step sag) must
            # not set the interval's lower edge for the whole window and blind the check (campaign finding 4).
            a, b = self._v_last
            self._v_last = (b, v_bus)
            v_bus = max(min(a, b), min(max(a, b), v_bus))
            vb = self._v_window
            i = self._v_idx
            old, vb[i] = vb[i], v_bus
            self._v_idx = (i + 1) % len(vb)
            if v_bus != old:  # the window's max/min are rescanned only when the value leaving was one
                if v_bus >= self._v_hi:
                    self._v_hi = v_bus
                elif old == self._v_hi:
                    self._v_hi = max(vb)
                if v_bus <= self._v_lo:
                    self._v_lo = v_bus
                elif old == self._v_lo:
                    self._v_lo = min(vb)
        if self._expected is None or sample_dt is None:
            self._expected = list(rpm_meas)  # start the model where the motors are
            self._expected_lo = list(rpm_meas)
            return
        if sample_dt <= 0.0:
            return
        if sample_dt != self._alpha_dt:  # samples are evenly spaced: exp() once, not per sample
            self._alpha_dt, self._alpha = sample_dt, 1.0 - math.exp(-sample_dt / p.MOTOR_TAU)
            self._beta = 1.0 - math.exp(-sample_dt / p.TAU_RPM_MEAN)
        alpha, beta = self._alpha, self._beta
        # The ESCs cannot exceed an rpm set by the supply voltage, but when the flight core refreshes
        # that limit is its own business (every step, or 10 Hz): so the expected rpm is an interval,
        # from the limit at the highest to the one at the lowest voltage of the last VBUS_WINDOW samples.
        # Below both limits (all normal flight) the interval is one value.
        k = p.MOTOR_RPM_MAX / p.MOTOR_V_NOM
        top_hi = min(p.MOTOR_RPM_MAX, k * self._v_hi)
        top_lo = min(p.MOTOR_RPM_MAX, k * self._v_lo)
        exp_, exp_lo, res, counts, mean = self._expected, self._expected_lo, self._residual, self._rpm_counts, self._rpm_mean
        eps, n_trip, eps_mean = p.EPS_RPM, p.N_PERSIST_RPM, p.EPS_RPM_MEAN
        for i in range(6):  # the 250 Hz inner loop: plain floats, debounce counters inlined
            c = rpm_cmd[i]
            e = exp_[i] + alpha * ((c if c < top_hi else top_hi) - exp_[i])
            exp_[i] = e
            lo = exp_lo[i] + alpha * ((c if c < top_lo else top_lo) - exp_lo[i])
            exp_lo[i] = lo
            m = rpm_meas[i]
            if m < lo:  # the signed residual: below (< 0) or above the expected interval
                d = m - lo
            elif m > e:
                d = m - e
            elif m == m and lo == lo:
                d = 0.0
            else:  # a NaN rpm (or model) fails closed: no evidence the motor turns as told
                d = -math.inf
            r = -d if d < 0.0 else d
            res[i] = r
            # The mean (TAU_RPM_MEAN) of the signed residual: the jitter averages out, a bias does not.
            mu = mean[i] + beta * (d - mean[i])
            mean[i] = mu
            if r > eps:
                counts[i] += 1
                tripped = counts[i] >= n_trip
            else:
                counts[i] = 0
                tripped = False
            if (tripped or not -eps_mean <= mu <= eps_mean) and (i + 1) not in self.failed_motors:
                self.failed_motors.add(i + 1)
                self._pending |= _RPM
                # Faster than the fastest its command allows: a runaway or stuck-high motor. Masking it
                # leaves it turning (hex-to-quad cannot balance it): it is MOTOR_STUCK_ON at once.
                if (d > 0.0 if tripped else mu > 0.0) and (i + 1) not in self.stuck_motors:
                    self.stuck_motors.add(i + 1)
                    self._pending |= _STUCK
        stuck_rpm, sc = p.STUCK_RPM, self._stuck_counts
        for i in range(6):
            if rpm_cmd[i] <= 0.0 and rpm_meas[i] > stuck_rpm:
                sc[i] += 1
                if sc[i] >= p.N_PERSIST_STUCK and (i + 1) not in self.stuck_motors:
                    self.stuck_motors.add(i + 1)
                    self._pending |= _STUCK
            else:
                sc[i] = 0
        if not self.failed_motors:
            m = max(res)
            if m > self.max_residual_rpm:
                self.max_residual_rpm = m
            m = max(max(mean), -min(mean))
            if m > self.max_mean_rpm:
                self.max_mean_rpm = m

    # ------------------------------------------------------------------ body rates (per sample)
    def on_rate_sample(
        self, now: float, gyro: tuple[float, float, float], rpm_meas: list[float], sample_dt: float | None,
        contact: bool, rate_sp: tuple[float, float, float] | None = None, rpm_cmd: list[float] | None = None,
    ) -> None:
        """One FCS_RATES sample paired with the MOTOR_RPM of the same step (`sample_dt` = spacing since the
        previous pair; None if this one is not paired: the window restarts). With `rate_sp` and `rpm_cmd`
        the CMD/MON check of the flight computer's output runs too."""
        if contact:
            self._rotor.reset()
            self._mon.reset()
            self._alpha_count = 0
            self._mon_count = self._held = 0
            self._inv_cusum = 0.0
            self._mon_prev_cmd = None
            self._div_t = None
            return
        # CMD/MON compares the output with the rate law, which a saturated mixer cannot follow: once a
        # propulsion fault is latched that saturation is explained, and the vehicle is degraded already.
        if rate_sp is not None and rpm_cmd is not None and sample_dt is not None and sample_dt > 0.0 \
                and not (self._latched_i | self._pending) & _PROP_PHYSICAL:
            self._cmd_mon(gyro, rate_sp, rpm_cmd, sample_dt)
        r = self._rotor.update(gyro, rpm_meas, sample_dt)
        if r is None:
            self._alpha_count = 0
            return
        eps = self.p.EPS_ALPHA
        a0, a1, a2 = abs(r[0]), abs(r[1]), abs(r[2])
        if a0 > eps or a1 > eps or a2 > eps:
            if self._alpha_count == 0:
                self._alpha_sum = [0.0, 0.0, 0.0]
                self._alpha_start = now
            self._alpha_count += 1
            acc = self._alpha_sum
            acc[0] += r[0]
            acc[1] += r[1]
            acc[2] += r[2]
            if self._alpha_count >= self.p.N_PERSIST_ALPHA and self._div_t is None:
                self._div_t = self._alpha_start
        else:
            self._alpha_count = 0
            self._div_t = None
            if not self._latched_i & _ROTOR:
                m = a0 if a0 > a1 else a1
                m = m if m > a2 else a2
                if m > self.max_residual_alpha:
                    self.max_residual_alpha = m

    def _cmd_mon(self, gyro: tuple[float, float, float], rate_sp: tuple[float, float, float], rpm_cmd: list[float],
                 dt: float) -> None:
        p, mon = self.p, self._mon
        same = rpm_cmd == self._mon_prev_cmd
        dp, dq = mon.update(gyro, rate_sp, rpm_cmd, dt)
        d = abs(dp) if abs(dp) > abs(dq) else abs(dq)
        tripped = self._latched_i & _FC_OUTPUT
        if not d <= p.EPS_CMDMON:  # NaN setpoints disagree too
            self._mon_count += 1
            if self._mon_count >= p.N_PERSIST_CMDMON and not tripped:
                self._pending |= _FC_OUTPUT
        else:
            self._mon_count = 0
            if d > self.max_cmdmon and not tripped:
                self.max_cmdmon = d
        # Inverted torque: the output points against the command; a CUSUM of the sign test's evidence.
        g = self._inv_cusum - mon.inner - p.EPS_INV
        g = g if g > 0.0 else 0.0
        if not g < p.H_INV:  # NaN: fail closed
            if not tripped:
                self._pending |= _FC_OUTPUT
        elif g > self.max_inv_cusum and not tripped:
            self.max_inv_cusum = g
        self._inv_cusum = g
        # Frozen output: bit-identical commands (1 rpm on the SMI) while the demand moves on: for
        # N_PERSIST_CMDMON samples with the demand EPS_FROZEN from what the held output makes, or for
        # N_PERSIST_FROZEN with the demand's mean over those samples EPS_FROZEN_DRIFT beyond what the
        # rounding of the held output can hide (a live loop in a calm hover holds its output 100 samples
        # and more while its own command wanders inside the rounding: odcas-mass-rtb's yields, issue 13).
        if same:
            self._held += 1
            b = mon.bias or (0.0, 0.0)
            moved = max(abs(dp - b[0]), abs(dq - b[1]))
            if not tripped and self._held >= p.N_PERSIST_CMDMON and not moved <= p.EPS_FROZEN:
                self._pending |= _FC_OUTPUT
            elif not tripped and self._held >= p.N_PERSIST_HOLD and self._inside_limits(rpm_cmd):
                # Frozen value: a live rate loop flies a noisy gyro, so its output moves every sample or
                # two in flight (the longest airborne hold over 24 nominal flights: 1 sample). A hold of
                # N_PERSIST_HOLD with no rotor at its idle floor or its maximum (where a live command holds
                # too) is an output that stopped, whether or not the demand has moved from it yet.
                self._pending |= _FC_OUTPUT
            elif not tripped and self._held >= p.N_PERSIST_FROZEN:
                mp, mq = mon.window_mean()
                qp, qq = mon.quant_bound(rpm_cmd)
                b0 = mon.window_bias
                drift = max(abs(mp - b0[0]) - qp, abs(mq - b0[1]) - qq)
                if not drift <= p.EPS_FROZEN_DRIFT:  # NaN: fail closed
                    self._pending |= _FC_OUTPUT
        else:
            if self._held > self.max_held and not tripped:
                self.max_held = self._held
            self._held = 0
            self._mon_prev_cmd = list(rpm_cmd)  # a copy: a caller may refill its list in place
        # The offset is learnt during a hold too (the MON's integrator takes in its gyro's bias, ~1 mrad/s,
        # at MON_RATE_I: 0.07 rad/s^2 over a 5 s hold in a calm hover, odcas-mass-rtb seed 2); the frozen
        # test compares with the offset from before its window, so the window's own drift is not learnt.
        if self._mon_count == 0 and self._inv_cusum == 0.0:
            mon.learn_bias(dt, self._held > 0)

    def _inside_limits(self, rpm_cmd: list[float]) -> bool:
        """Every rotor commanded on (> 0) is strictly between MOTOR_RPM_IDLE and MOTOR_RPM_MAX; NaN is not."""
        lo, hi = self.p.MOTOR_RPM_IDLE, self.p.MOTOR_RPM_MAX
        return all(c == 0.0 or lo < c < hi for c in rpm_cmd)

    def _current_steps(self, s: Signals) -> None:
        """Track BMS current steps: |I - I_ref| > I_STEP, I_ref the current's 0.2 s average."""
        t = s.battery_t
        if t is None or t == self._i_t:
            return
        i = s.i_batt
        if not math.isfinite(i):  # a NaN current is no evidence either way
            return
        if math.isfinite(s.soc) and not math.isfinite(self._soc0):
            self._soc0 = s.soc
        elif self._i_t is not None and math.isfinite(self._i_prev):
            self._ah += 0.5 * (i + self._i_prev) * (t - self._i_t) / 3600.0  # trapezoid
        self._i_prev = i
        if math.isfinite(self._soc0):
            self.soc_estimate = self._soc0 - 100.0 * self._ah / self.p.BAT_CAPACITY_AH
        if self._i_t is None or not math.isfinite(self._i_ref):
            self._i_ref = i
        else:
            if abs(i - self._i_ref) > self.p.I_STEP:
                self._i_steps.append(t)
            self._i_ref += (1.0 - math.exp(-(t - self._i_t) / I_REF_TAU_S)) * (i - self._i_ref)
        self._i_t = t
        while self._i_steps and self._i_steps[0] < t - I_STEP_MEMORY_S:
            del self._i_steps[0]

    def _rotor_check(self, now: float) -> None:
        """ConOps step 2: the divergence and a current step within T_CORR of each other; or the divergence
        alone once it has lasted N_ALPHA_ALONE samples (fail closed: a rotor with no current signature)."""
        t_div = self._div_t
        if t_div is None or now < self._rotor_quiet_until:
            return
        tc = self.p.T_CORR
        correlated = any(abs(t - t_div) <= tc for t in self._i_steps)
        if not correlated and self._alpha_count < self.p.N_ALPHA_ALONE:
            return
        motor = self._rotor.isolate((self._alpha_sum[0], self._alpha_sum[1], self._alpha_sum[2]))
        if motor:
            self.failed_motors.add(motor)
        else:
            self._unisolated = True
        self._pending |= _ROTOR
        self._rotor_quiet_until = now + ROTOR_SETTLE_S
        self._div_t = None
        self._alpha_count = 0

    # ------------------------------------------------------------------ every FMU tick
    def evaluate(self, now: float, s: Signals) -> HealthReport:
        # Plain ints inside: IntFlag arithmetic costs ~1 µs per operation, and this runs every tick.
        p = self.p
        self._current_steps(s)
        self._rotor_check(now)
        active = self._pending
        self._pending = 0
        low = s.v_batt <= p.V_CRIT
        if s.battery_t is not None and (self._batt_db.update(low)
                                        | self._batt_hard_db.update(s.v_batt <= p.V_CRIT - p.V_CRIT_HARD)):
            active |= _V_CRIT
        if self.fence is not None and s.nav_t is not None:
            m = self.fence.margin(s.pos_n, s.pos_e, s.alt_rel)
            self.fence_margin = m
            if self._gf_db.update(not m >= p.FMU_GF_MARGIN) and not self._latched_i & _GEOFENCE:
                active |= _GEOFENCE
                self._fence_outside = not m >= 0.0
        if s.chan_t is not None:  # C_nav: the dual GNSS channel, checked by the FMU itself
            nc = self.nav_consistency = nav_consistency(now, s.chan_t, s.chan, None if s.nav_t is None else (
                s.pos_n, s.pos_e), self.nav_consistency, self.nav_params)
            if nc.sigma:
                active |= _NAV_INCONSISTENT if nc.sigma == Sigma.FAILED else _GNSS_CHANNEL
        if s.battery_t is not None and math.isfinite(self.soc_estimate):
            # A NaN report disagrees. While the pack is below V_CRIT the V_CRIT row speaks for it (a sag
            # drops charge and voltage together: one battery event, RTB, not an SoC-return that V_CRIT
            # then turns into a landing); it trips within its own 0.5 s.
            diff = abs(s.soc - self.soc_estimate) if not low else 0.0
            if self._soc_db.update(not diff <= p.SOC_DIFF_MAX) | self._soc_jump_db.update(not diff <= p.SOC_JUMP):
                active |= _SOC
            if s.battery_t != self._ocv_t:  # the open-circuit check: once per BATTERY sample
                self._ocv_t = s.battery_t
                if self._ocv_disagrees(s.battery_t, s, low) and not self._latched_i & _SOC:
                    self.ocv_tripped = True
                    active |= _SOC
        if s.gnss_t is not None:
            if self._hdop_db.update(not s.hdop <= p.HDOP_MAX):  # NaN HDOP counts as bad
                active |= _HDOP
            if self._fix_db.update(s.fix_type < p.GNSS_MIN_FIX):
                active |= _GNSS_FIX
        if s.link_t is not None and self._snr_db.update(not s.snr_db >= p.SNR_MIN):
            active |= _SNR
        if s.fcs_t is not None and self._fcs_db.update(not s.fcs_ok):
            active |= _FCS_FAULT
        if self._heartbeat_timed_out(now, s):
            active |= _HB_TIMEOUT
        stale, missing = self._stale(now, s)
        active |= stale
        latched = self._latched_i
        new = active & ~latched
        prev = self._report
        if new == 0 and missing == int(prev.missing) and len(self.failed_motors) == len(prev.failed_motors) \
                and self._unisolated == prev.unisolated and len(self.stuck_motors) == len(prev.stuck_motors) \
                and self._fence_outside == prev.fence_outside:
            if prev.new:  # the previous report announced new faults; this one does not
                self._report = HealthReport(prev.vector, self.latched, Fault.NONE, prev.failed_motors, prev.missing,
                                            prev.unisolated, prev.stuck_motors, prev.fence_outside)
            return self._report
        self._latched_i = latched | active
        self.latched = Fault(self._latched_i)
        self._report = HealthReport(
            health_vector(self.latched | missing), self.latched, Fault(new), frozenset(self.failed_motors),
            Fault(missing), self._unisolated, frozenset(self.stuck_motors), self._fence_outside,
        )
        return self._report

    def _ocv_disagrees(self, t: float, s: Signals, low: bool) -> bool:
        """The pack's voltage against the charge the gauge and the FMU's own count report (a BMS's check).

        The open-circuit voltage the FMU measures, V_batt + I BAT_R_INT, must lie on BAT_CELLS x OCV_CELL_CURVE
        at some charge between the gauge's and the count's (their disagreement is the SoC row's business): a
        shorted cell, a pack whose resistance rose (a sag) or a gauge and count both wrong (a gauge already wrong
        at the first sample) leave it off. Off by more than EPS_OCV + EPS_R_INT |I| (the ohmic model's error
        grows with the current) in every sample for TAU_OCV is a disagreement; a non-finite voltage, current or
        charge is off (fail closed). While the pack is below V_CRIT the V_CRIT row speaks for it: such a sample
        neither counts nor restarts the persistence. True when the disagreement has lasted TAU_OCV."""
        if low:
            return False
        p, i = self.p, s.i_batt
        ocv = s.v_batt + i * p.BAT_R_INT
        a, b = s.soc, self.soc_estimate  # the gauge's charge (%) and the count's
        lo, hi = (a, b) if a <= b else (b, a)  # NaN: hi is NaN
        e_lo, e_hi = pack_ocv(lo, p.BAT_CELLS), pack_ocv(hi, p.BAT_CELLS)
        tol = p.EPS_OCV + p.EPS_R_INT * abs(i)
        if math.isfinite(ocv) and math.isfinite(e_lo) and math.isfinite(e_hi) and math.isfinite(tol):
            r = e_lo - ocv if ocv < e_lo else (ocv - e_hi if ocv > e_hi else 0.0)
            on_curve = r <= tol
        else:  # an infinite current would widen the tolerance to infinity too: no evidence, off
            r, on_curve = math.inf, False
        self.ocv_residual, self.ocv_tolerance = r, tol
        if on_curve:
            self._ocv_since = None
            if not self._latched_i & _SOC:
                self.max_ocv_residual = max(self.max_ocv_residual, r)
                self.max_ocv_ratio = max(self.max_ocv_ratio, r / tol)
            return False
        if self._ocv_since is None:
            self._ocv_since = t
        return t - self._ocv_since >= p.TAU_OCV - 0.5 * p.dt  # half a tick: the sample clock's rounding

    def _heartbeat_timed_out(self, now: float, s: Signals) -> bool:
        tau = self.p.TAU_TIMEOUT
        if s.link_t is not None and s.link_hb_age is not None and s.link_hb_age + (now - s.link_t) > tau:
            return True
        # The mesh age is only extrapolated while the SCM reporting it is fresh; a silent SCM is the
        # watchdog's case (HOLD, then RTB), which must not be pre-empted by a guessed mesh age.
        if s.scm_t is None or now - s.scm_t > self._scm_fresh or s.mesh_hb_age is None:
            return False
        return s.mesh_hb_age + (now - s.scm_t) > tau

    def _stale(self, now: float, s: Signals) -> tuple[int, int]:
        """(stale, missing): modules that stopped reporting, and modules never heard from.

        A module that went silent is an in-flight fault and latches. One that has never reported is a
        boot-order or pre-flight problem (it shows in H_i so nobody launches on it) but must not latch:
        in real time the FMU often starts seconds before the vehicle process."""
        grace = self.p.STARTUP_GRACE_S
        stale = missing = 0
        for attr, timeout, bit in self._stale_rows:
            t_last = getattr(s, attr)
            if t_last is None:
                if now - self.start_t > grace + timeout:
                    missing |= bit
            elif now - t_last > timeout:
                stale |= bit
        return stale, missing


_RPM, _V_CRIT, _HDOP, _GNSS_FIX = int(Fault.RPM_MISMATCH), int(Fault.V_CRIT), int(Fault.HDOP), int(Fault.GNSS_FIX)
_ROTOR, _FC_OUTPUT, _STUCK = int(Fault.ROTOR_DIVERGENCE), int(Fault.FC_OUTPUT), int(Fault.MOTOR_STUCK_ON)
_SOC, _GEOFENCE = int(Fault.SOC_MISMATCH), int(Fault.GEOFENCE)
_GNSS_CHANNEL, _NAV_INCONSISTENT = int(Fault.GNSS_CHANNEL), int(Fault.NAV_INCONSISTENT)
_PROP_PHYSICAL = _RPM | _ROTOR | _STUCK  # rotor faults: the control saturation they cause is no FC fault
I_REF_TAU_S = 0.2  # s, the current average a step is measured against
I_STEP_MEMORY_S = 0.2  # s of current steps kept for the correlation (> 2 T_CORR)
ROTOR_SETTLE_S = 0.25  # s after a rotor is named before another can be: the new allocation takes effect
_SNR, _FCS_FAULT, _HB_TIMEOUT = int(Fault.SNR), int(Fault.FCS_FAULT), int(Fault.HB_TIMEOUT)
_STALE_ROWS = tuple((f"{g}_t", g, int(f)) for g, f in STALE_FAULT.items())
