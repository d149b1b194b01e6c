"""FMU parameters: the paper's thresholds plus the persistence filters, visible as MAVLink parameters.

Defaults are argued in docs/safety_monitor.md against the modelled vehicle (sim_bridge.models:
6000 rpm motors with a 50 ms lag, 6S 16 Ah pack, GNSS with uere 0.6 m/HDOP, 2.4 GHz radio) and PX4
practice. Names are the MAVLink parameter ids (≤ 16 characters), so a GCS shows the same names.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields

from swarm_proto.errors import SmiConfigError

# The pack's open-circuit voltage of one cell (V) against its state of charge (fraction 0..1), piecewise
# linear: the FMU's own configuration, as a BMS is configured with its cells' datasheet curve (a monitor
# shares no code with what it polices; the numbers are the modelled pack's, sim_bridge.models).
OCV_CELL_CURVE: tuple[tuple[float, float], ...] = (
    (0.0, 3.00), (0.05, 3.45), (0.10, 3.61), (0.20, 3.69), (0.30, 3.74), (0.40, 3.78),
    (0.50, 3.82), (0.60, 3.87), (0.70, 3.93), (0.80, 4.00), (0.90, 4.08), (1.00, 4.20),
)


@dataclass(frozen=True)
class FmuParams:
    FMU_RATE_HZ: float = 250.0  # f_update
    TAU_MAX: float = 0.1  # detect + enforce bound, s (paper §III-C)
    # C_prop: RPM mismatch against the lag-model expected rpm
    EPS_RPM: float = 100.0  # rpm; 2.6 % of hover rpm (3840), > 4 sigma of the ESC rpm jitter at full rpm
    N_PERSIST_RPM: int = 3  # consecutive motor samples over EPS_RPM (12 ms at 250 Hz)
    # ... and its mean: a sustained deviation below EPS_RPM (a 4 % thrust loss: 2 % rpm, 77 rpm at hover)
    EPS_RPM_MEAN: float = 40.0  # rpm; the signed residual's mean (TAU_RPM_MEAN) beyond it is RPM_MISMATCH too
    TAU_RPM_MEAN: float = 0.1  # s, time constant of that mean (the jitter's 15 rpm sigma averages to ~1.5)
    MOTOR_TAU: float = 0.05  # s, first-order rpm lag of the ESC/motor (vehicle's SIM_MOTOR_TAU)
    MOTOR_RPM_MAX: float = 6000.0  # rpm at MOTOR_V_NOM: commands above the voltage limit saturate
    MOTOR_V_NOM: float = 25.2  # V
    # C_prop: correlated detection (ConOps step 2): the body's angular acceleration against the torque
    # the reported rotor speeds make (FCS_RATES gyro vs MOTOR_RPM), and a BMS current step within T_CORR
    MOTOR_THRUST_MAX: float = 40.0  # N per rotor at MOTOR_RPM_MAX (thrust = k rpm^2)
    ROTOR_ARM_M: float = 0.5  # m, rotor i at 30 + 60 (i-1) deg from the nose
    ROTOR_K_Q: float = 0.016  # m, drag torque per newton of thrust
    VEH_IXX: float = 0.25  # kg m^2
    VEH_IYY: float = 0.25
    VEH_IZZ: float = 0.45
    ALPHA_WINDOW: int = 5  # samples (20 ms) the residual is integrated over
    EPS_ALPHA: float = 4.0  # rad/s^2; nominal airborne residual <= 1.4 (wind 6 m/s, gusts 3, manoeuvres)
    N_PERSIST_ALPHA: int = 3  # consecutive samples over EPS_ALPHA: rotation the rotors do not explain
    I_STEP: float = 2.0  # A: BMS current step against its 0.2 s average
    T_CORR: float = 0.05  # s: divergence and current step within this of each other (ConOps: 50 ms)
    N_ALPHA_ALONE: int = 25  # samples (100 ms): a divergence with no current step is declared anyway
    # C_prop: the flight computer's output against an independent MON replica of its rate law (CMD/MON)
    MON_RATE_P: float = 14.0  # 1/s, the FCS rate loop's P gain (angular acceleration per rad/s of error)
    MON_RATE_I: float = 6.0  # 1/s^2, its I gain
    MON_I_LIM: float = 3.0  # rad/s^2, its integrator clamp
    EPS_CMDMON: float = 3.0  # rad/s^2 roll/pitch; nominal disagreement <= 0.94 (wind, gusts, manoeuvres, landing)
    N_PERSIST_CMDMON: int = 3  # consecutive samples over EPS_CMDMON
    MON_BIAS_TAU: float = 1.0  # s: the MON learns the FC's integrator offset it cannot see (slow average of the disagreement)
    EPS_FROZEN: float = 0.5  # rad/s^2: the demand moved this far from an output held bit-identical (N_PERSIST_CMDMON samples)
    N_PERSIST_FROZEN: int = 13  # samples (52 ms) of a bit-identical output while the demand drifted EPS_FROZEN_DRIFT
    EPS_FROZEN_DRIFT: float = 0.08  # rad/s^2: the demand's mean over the hold's last N_PERSIST_FROZEN samples this far beyond the rounding (CmdMon.quant_bound)
    N_PERSIST_HOLD: int = 8  # samples (32 ms) of a bit-identical airborne output, no rotor at a limit: frozen (a live loop on its gyro holds <= 1)
    MOTOR_RPM_IDLE: float = 1000.0  # rpm: the ESC's armed floor (sim_bridge.models MotorParams.rpm_idle); a command there is at a limit
    EPS_INV: float = 0.005  # (rad/s^2)^2: per-sample slack of the sign test (noise: out . command >= -0.006)
    H_INV: float = 0.1  # (rad/s^2)^2: CUSUM of -(out . command) - EPS_INV that declares an inverted torque
    # C_prop: a motor commanded off (masked by hex-to-quad) that keeps turning
    STUCK_RPM: float = 500.0  # rpm; a released rotor is below it ~100 ms after its command went to 0
    N_PERSIST_STUCK: int = 50  # motor samples (200 ms) commanded 0 and still above STUCK_RPM
    # C_prop: battery
    V_CRIT: float = 19.2  # V, 3.2 V/cell under load (6S)
    N_PERSIST_BATT: int = 125  # ticks (0.5 s): a thrust transient may dip below briefly
    V_CRIT_HARD: float = 1.0  # V below V_CRIT (3.03 V/cell): no transient of a healthy pack reaches it ...
    N_PERSIST_BATT_HARD: int = 50  # ticks (0.2 s): ... so ten 50 Hz BATTERY samples there confirm the sag
    # FHA F5: the gauge's state of charge against the charge the FMU integrates from BATTERY.Current
    BAT_CAPACITY_AH: float = 16.0  # the pack (sim_bridge.models.BatteryParams)
    SOC_DIFF_MAX: float = 10.0  # % of capacity; the integration drifts by the current's error only
    N_PERSIST_SOC: int = 100  # ticks (0.4 s, 20 BATTERY samples at 50 Hz): the difference is integrated, not noisy
    SOC_JUMP: float = 25.0  # % of capacity: a gauge this far from the integrated charge jumped (no drift does) ...
    N_PERSIST_SOC_JUMP: int = 50  # ticks (0.2 s): ... ten 50 Hz BATTERY samples confirm it
    # ... and the pack's voltage against the open-circuit curve (OCV_CELL_CURVE) at the charge both report
    BAT_CELLS: int = 6  # cells in series
    BAT_R_INT: float = 0.018  # ohm, the pack's internal resistance: OCV = V_batt + I * BAT_R_INT
    EPS_OCV: float = 0.6  # V (0.1 V/cell): curve, gauge rounding and sensors, at zero current ...
    EPS_R_INT: float = 0.009  # ohm: ... plus |I| x this (BAT_R_INT known within 50 %: age, temperature)
    TAU_OCV: float = 0.3  # s the disagreement lasts (15 BATTERY samples at 50 Hz) before it is SOC_MISMATCH
    # C_nav
    HDOP_MAX: float = 5.0  # EPH = 3 m with the receiver's 0.6 m/HDOP (PX4 fails position at 5 m)
    GNSS_MIN_FIX: int = 3  # 3D fix required
    N_PERSIST_GNSS: int = 75  # ticks (0.3 s): at least 3 consecutive 10 Hz samples
    # geofence containment at run time (H-01): the NAV solution against the fence
    FMU_GF_MARGIN: float = 5.0  # m inside the edge (or below the ceiling) that counts as a breach: RTB
    N_PERSIST_GF: int = 75  # ticks (0.3 s): three 10 Hz NAV samples
    # C_comm
    TAU_TIMEOUT: float = 2.0  # s, mesh heartbeat and SCM heartbeat timeout
    SNR_MIN: float = 6.0  # dB; the radio loses ~20 % of packets there, 50 % at 4 dB
    N_PERSIST_SNR: int = 250  # ticks (1 s): fading (2 dB shadowing) must not trip it
    # stale signals (a module that stops reporting is itself a fault)
    STALE_PERIODS: float = 10.0  # cycle times without a valid frame
    STALE_MIN_S: float = 0.25  # but never less than this (udp_multicast drops bursts)
    STARTUP_GRACE_S: float = 2.0  # modules may be silent this long after the FMU starts
    # contracts
    V_SAFE: float = 2.0  # m/s velocity cap when sigma_prop is DEGRADED
    RTB_ALT: float = 0.0  # m above home for RTB; 0 = the autopilot's own (per-agent corridor)
    SCM_GRACE_S: float = 5.0  # HOLD this long after the SCM goes silent, then RTB
    FMU_HB_TIMEOUT: float = 0.5  # s; the autopilot lands on its own when the FMU is silent this long

    def with_updates(self, **values: float) -> FmuParams:
        """A copy with some values changed (names as above); unknown names raise SmiConfigError."""
        known = {f.name: f.type for f in fields(self)}
        out: dict[str, float | int] = {}
        for name, value in values.items():
            if name not in known:
                raise SmiConfigError(f"unknown FMU parameter {name!r}; known: {', '.join(sorted(known))}")
            out[name] = int(value) if known[name] in (int, "int") else float(value)
        new = dataclasses.replace(self, **out)  # type: ignore[arg-type]
        new.validate()
        return new

    def validate(self) -> None:
        if self.FMU_RATE_HZ <= 0 or self.MOTOR_TAU <= 0 or self.TAU_TIMEOUT <= 0:
            raise SmiConfigError("FMU_RATE_HZ, MOTOR_TAU and TAU_TIMEOUT must be positive")
        if min(self.N_PERSIST_RPM, self.N_PERSIST_BATT, self.N_PERSIST_GNSS, self.N_PERSIST_SNR,
               self.N_PERSIST_ALPHA, self.N_ALPHA_ALONE, self.ALPHA_WINDOW, self.N_PERSIST_CMDMON,
               self.N_PERSIST_FROZEN, self.N_PERSIST_STUCK, self.N_PERSIST_SOC, self.N_PERSIST_GF,
               self.N_PERSIST_BATT_HARD, self.N_PERSIST_SOC_JUMP, self.N_PERSIST_HOLD, self.BAT_CELLS) < 1:
            raise SmiConfigError("persistence counts and BAT_CELLS must be at least 1")
        if not all(x > 0 for x in (self.VEH_IXX, self.VEH_IYY, self.VEH_IZZ, self.MOTOR_THRUST_MAX, self.EPS_ALPHA,
                                   self.I_STEP, self.T_CORR, self.EPS_CMDMON, self.BAT_CAPACITY_AH,
                                   self.SOC_DIFF_MAX, self.MON_BIAS_TAU, self.EPS_RPM_MEAN, self.TAU_RPM_MEAN, self.EPS_FROZEN, self.EPS_FROZEN_DRIFT,
                                   self.EPS_INV, self.H_INV, self.SOC_JUMP, self.V_CRIT_HARD, self.EPS_OCV, self.TAU_OCV)) \
                or not all(x >= 0.0 for x in (self.FMU_GF_MARGIN, self.BAT_R_INT, self.EPS_R_INT)):  # NaN fails too
            raise SmiConfigError("VEH_I*, MOTOR_THRUST_MAX, EPS_ALPHA, EPS_RPM_MEAN, TAU_RPM_MEAN, I_STEP, T_CORR, EPS_CMDMON, BAT_CAPACITY_AH and "
                                 "SOC_DIFF_MAX, MON_BIAS_TAU, EPS_FROZEN*, EPS_INV, H_INV, SOC_JUMP, V_CRIT_HARD, EPS_OCV and TAU_OCV must be "
                                 "positive, FMU_GF_MARGIN, BAT_R_INT and EPS_R_INT not negative")
        if self.V_SAFE <= 0:
            raise SmiConfigError("V_SAFE must be positive")
        if not 0.0 <= self.MOTOR_RPM_IDLE < self.MOTOR_RPM_MAX:  # NaN fails too
            raise SmiConfigError("MOTOR_RPM_IDLE must be at least 0 and below MOTOR_RPM_MAX")

    def as_dict(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}

    @property
    def dt(self) -> float:
        return 1.0 / self.FMU_RATE_HZ
