"""A stepped-clock fault story for the pure health + contract logic (PX4 commander test style).

`Story` plays a vehicle's atomic signals at their SMI rates into HealthDeriver and the contracts.
The motor stand-in replicates sim_bridge's first-order lag and sqrt(efficiency) rpm loss; it is a
test double for pure logic only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from fmu_gateway.contracts import ContractState, Demand, evaluate_contracts
from fmu_gateway.health import HealthDeriver, HealthReport, Signals
from fmu_gateway.params import FmuParams

HOVER_RPM = 3840.0


@dataclass
class Story:
    p: FmuParams = field(default_factory=FmuParams)
    seed: int = 1
    rpm_noise: float = 0.0
    t: float = 0.0
    eff: list[float] = field(default_factory=lambda: [1.0] * 6)
    cmd: list[float] = field(default_factory=lambda: [HOVER_RPM] * 6)
    v_batt: float = 22.8
    hdop: float = 0.8
    fix: int = 3
    snr: float = 30.0
    mesh_age: float | None = 0.2
    link_hb_age: float | None = None
    fcs_ok: bool = True
    silent: set[str] = field(default_factory=set)  # modules that stopped sending
    manoeuvre: bool = False

    def __post_init__(self) -> None:
        self.h = HealthDeriver(self.p, self.t)
        self.s = Signals()
        self.state = ContractState()
        self.rpm = list(self.cmd)
        self.tick = 0
        self.rng = np.random.default_rng(self.seed)
        self.log: list[tuple[float, HealthReport, list[Demand]]] = []
        self.scm_last: float | None = None

    @property
    def report(self) -> HealthReport:
        return self.log[-1][1]

    def _motors(self, dt: float) -> None:
        a = 1.0 - math.exp(-dt / self.p.MOTOR_TAU)
        if self.manoeuvre:  # ±25 % steps on alternating motors every 0.3 s, like attitude changes
            phase = 1.0 if int(self.t / 0.3) % 2 else -1.0
            self.cmd = [HOVER_RPM * (1.0 + 0.25 * phase * (1 if i % 2 else -1)) for i in range(6)]
        top = self.p.MOTOR_RPM_MAX * min(1.0, self.v_batt / self.p.MOTOR_V_NOM)
        for i in range(6):
            self.rpm[i] += a * (min(self.cmd[i], top) * math.sqrt(self.eff[i]) - self.rpm[i])
        meas = [round(r + (self.rng.normal(0.0, self.rpm_noise) if self.rpm_noise else 0.0)) for r in self.rpm]
        cmd = [round(c) for c in self.cmd]
        first = self.s.motors_t is None
        self.s.motors_t, self.s.rpm_cmd, self.s.rpm_meas = self.t, cmd, meas
        self.h.on_motor_sample(cmd, meas, None if first else dt, self.v_batt)

    def step(self) -> None:
        dt = self.p.dt
        self.t = round(self.t + dt, 9)
        self.tick += 1
        s = self.s
        if "motors" not in self.silent:
            self._motors(dt)
        if self.tick % 5 == 0 and "battery" not in self.silent:
            s.battery_t, s.v_batt = self.t, self.v_batt
        if self.tick % 5 == 0 and "fcs" not in self.silent:
            s.fcs_t, s.fcs_ok = self.t, self.fcs_ok
        if "fcs" not in self.silent:
            s.rates_t = self.t  # FCS_RATES (no rotor-torque story here: tests/fmu_gateway/test_correlated.py)
        if self.tick % 25 == 0 and "gnss" not in self.silent:
            s.gnss_t, s.hdop, s.fix_type, s.satellites = self.t, self.hdop, self.fix, 14
        if self.tick % 25 == 0 and "link" not in self.silent:
            s.link_t, s.snr_db, s.link_hb_age = self.t, self.snr, self.link_hb_age
        if self.tick % 12 == 0 and "scm" not in self.silent:
            s.scm_t, s.mesh_hb_age = self.t, self.mesh_age
            self.scm_last = self.t
            if self.mesh_age is not None:
                self.mesh_age = self.mesh_age if self.mesh_age < 0.5 else self.mesh_age + 12 * dt
        rep = self.h.evaluate(self.t, s)
        self.state, changed = evaluate_contracts(self.t, rep, self.scm_last, self.state, self.p)
        self.log.append((self.t, rep, changed))

    def run(self, seconds: float) -> Story:
        for _ in range(round(seconds * self.p.FMU_RATE_HZ)):
            self.step()
        return self

    def first_time(self, pred: object) -> float | None:
        """Time of the first logged tick where pred(report, state_changes) holds."""
        for t, rep, changed in self.log:
            if pred(rep, changed):  # type: ignore[operator]
                return t
        return None
