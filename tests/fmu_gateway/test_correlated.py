"""Correlated detection (ConOps step 2, issue 13): rotation the rotor speeds do not explain + a BMS current step.

The pure part on a stepped clock (a synthetic rigid body whose gyro follows the rotor torques exactly); the
whole chain with a real JSBSim vehicle, its SmiNode and the FMU on a real python-can bus (fmu_rig): a rotor
whose ESC reports the commanded rpm while the rotor fails (PROP_DAMAGE), and one whose ESC telemetry froze
before its motor failed. On main neither is detected: the RPM check compares the ESC's own report with the
command, and that report looks healthy.
"""

from __future__ import annotations

import math

import pytest
from fmu_rig import Rig

from fmu_gateway.contracts import ContractState, evaluate_contracts
from fmu_gateway.health import HealthDeriver, RotorTorque, Signals
from fmu_gateway.params import FmuParams
from sim_bridge.api import Allocation
from swarm_proto.faults import FaultKind
from swarm_proto.health import Fault
from swarm_proto.supervision import Action

P = FmuParams()
DT = 1.0 / 250.0
HOVER = 3840.0


class Body:
    """Six rotors and a rigid body integrated exactly as RotorTorque models them (thrust acts one sample late)."""

    def __init__(self, p: FmuParams = P) -> None:
        self.rt = RotorTorque(p)
        self.h = HealthDeriver(p, 0.0, {g: 0.1 for g in ("motors", "battery", "gnss", "link", "fcs", "rates", "scm")})
        self.s = Signals()
        self.t = 0.0
        self.omega = [0.0, 0.0, 0.0]
        self.cmd = [HOVER] * 6
        self.rpm = [HOVER] * 6  # follows cmd through the motor lag, as the ESCs report it
        self.lift = [1.0] * 6  # what the rotors really make; the ESCs report self.rpm regardless
        self.current = 60.0
        self.contact = False
        self._alpha = (0.0, 0.0, 0.0)
        self.k = 0

    def step(self) -> None:
        self.t += DT
        self.k += 1
        lag = 1.0 - math.exp(-DT / P.MOTOR_TAU)
        self.rpm = [w + lag * (c - w) for w, c in zip(self.rpm, self.cmd, strict=True)]
        for ax in range(3):
            self.omega[ax] += self._alpha[ax] * DT
        a = [0.0, 0.0, 0.0]
        for c, w, lift in zip(self.rt.coeff, self.rpm, self.lift, strict=True):
            for ax in range(3):
                a[ax] += c[ax] * w * w * lift
        gyro = (self.omega[0], self.omega[1], self.omega[2])
        kp, kq, kr = self.rt._gyro_k  # Euler's equations: the body's own gyroscopic coupling
        self._alpha = (a[0] + kp * gyro[1] * gyro[2], a[1] + kq * gyro[0] * gyro[2], a[2] + kr * gyro[0] * gyro[1])
        self.h.on_motor_sample(self.cmd, self.rpm, DT if self.k > 1 else None, 25.0)
        self.h.on_rate_sample(self.t, gyro, self.rpm, DT if self.k > 1 else None, self.contact)
        if self.k % 5 == 0:  # BATTERY every 20 ms
            self.s.battery_t, self.s.v_batt, self.s.i_batt = self.t, 24.0, self.current
        self.s.motors_t = self.s.fcs_t = self.s.rates_t = self.t
        self.report = self.h.evaluate(self.t, self.s)

    def run(self, seconds: float) -> Body:
        for _ in range(int(round(seconds / DT))):
            self.step()
        return self

    def first(self, fault: Fault) -> float | None:
        t0 = self.t
        for _ in range(200):
            self.step()
            if self.report.faults & fault:
                return self.t - t0
        return None


def test_consistent_rotation_never_trips_and_the_residual_is_zero() -> None:
    b = Body().run(1.0)
    b.cmd = [HOVER * 1.1, HOVER, HOVER * 0.9, HOVER, HOVER * 1.05, HOVER]  # a manoeuvre the rotors explain
    b.run(1.0)
    assert b.report.faults == Fault.NONE
    assert max(abs(x) for x in b.h._rotor.residual) < 0.01 * P.EPS_ALPHA


@pytest.mark.parametrize("motor", [1, 2, 3, 4, 5, 6])
def test_lift_loss_with_a_current_step_is_named_within_50ms(motor: int) -> None:
    b = Body().run(1.0)
    b.lift[motor - 1] = 0.6  # the ESC still reports HOVER
    b.current = 54.0  # the pack current steps 6 A (the damaged rotor unloads)
    latency = b.first(Fault.ROTOR_DIVERGENCE)
    assert latency is not None and latency <= P.T_CORR
    assert b.report.failed_motors == {motor} and not b.report.unisolated
    assert not b.report.faults & Fault.RPM_MISMATCH  # the ESC check is blind to it


def test_divergence_without_a_current_step_waits_for_n_alpha_alone() -> None:
    b = Body().run(1.0)
    b.lift[4] = 0.6
    latency = b.first(Fault.ROTOR_DIVERGENCE)
    assert latency is not None
    assert P.N_ALPHA_ALONE * DT <= latency <= (P.N_ALPHA_ALONE + P.ALPHA_WINDOW + 1) * DT
    assert b.report.failed_motors == {5}


def test_a_current_step_long_before_the_divergence_does_not_correlate() -> None:
    b = Body().run(1.0)
    b.current = 70.0
    b.run(0.6)  # the 0.2 s average has caught up: the last step is > T_CORR before the divergence
    b.lift[1] = 0.6
    latency = b.first(Fault.ROTOR_DIVERGENCE)
    assert latency is not None and latency > 0.05  # only the N_ALPHA_ALONE path


def test_ground_contact_is_no_rotor_fault() -> None:
    b = Body().run(1.0)
    b.contact = True
    b.lift[0] = 0.3  # stands for the skids' contact torque
    b.current = 40.0
    b.run(1.0)
    assert b.report.faults == Fault.NONE


def test_a_nan_current_and_a_lost_sample_are_no_evidence() -> None:
    b = Body().run(1.0)
    b.current = math.nan
    b.run(0.2)
    assert b.report.faults == Fault.NONE
    b.h.on_rate_sample(b.t, (5.0, 5.0, 5.0), b.rpm, None, False)  # unpaired: restarts the window
    assert b.h._rotor.residual == (0.0, 0.0, 0.0)


def test_a_direction_no_single_rotor_explains_lands() -> None:
    b = Body().run(1.0)
    b.lift[0] = b.lift[1] = 0.5  # two neighbours: the residual points between them
    b.current = 50.0
    assert b.first(Fault.ROTOR_DIVERGENCE) is not None
    assert b.report.unisolated
    state, _ = evaluate_contracts(b.t, b.report, None, ContractState(), P)
    assert state.supervision.mode is Action.LAND and state.supervision.envelope


def test_isolation_names_each_rotor_from_its_own_direction() -> None:
    rt = RotorTorque(P)
    for i, (cp, cq, cr) in enumerate(rt.coeff):
        assert rt.isolate((-cp, -cq, -cr)) == i + 1
    assert rt.isolate((0.0, 0.0, 0.0)) == 0
    assert rt.isolate((math.nan, 0.0, 0.0)) == 0


# ------------------------------------------------------------------------ real vehicle, real SMI bus


def _det(rig: Rig, fault: str) -> tuple[float, float | None, int | None]:
    d = next(d for d in rig.fmu.detections if d.fault == fault)
    return d.detected_s, d.enforced_s, d.motor


def test_prop_damage_the_esc_does_not_see_is_caught_and_contained() -> None:
    rig = Rig().fly()
    onset = rig.t
    rig.v.inject_fault(FaultKind.PROP_DAMAGE, 5, 0.4)
    rig.run(2.0)
    detected, enforced, motor = _det(rig, "ROTOR_DIVERGENCE")
    assert detected - onset <= 0.050 and motor == 5  # paper §V-D: detection ≤ 50 ms
    assert enforced is not None and enforced - onset <= P.TAU_MAX
    st = rig.v.state
    assert st.allocation is Allocation.HEX_TO_QUAD and st.failed_motor == 5
    assert st.velocity_limit == pytest.approx(P.V_SAFE)
    assert [d.fault for d in rig.fmu.detections] == ["ROTOR_DIVERGENCE"]  # the RPM check stayed blind
    assert rig.max_tilt_deg < 10.0 and not st.crashed
    rig.close()


def test_frozen_esc_telemetry_then_motor_failure_is_caught() -> None:
    rig = Rig().fly()
    rig.v.inject_fault(FaultKind.ESC_STALE, 3, 0.0)
    rig.run(0.02)
    onset = rig.t
    rig.v.inject_fault(FaultKind.MOTOR_EFFICIENCY, 3, 1.0)  # the ESC keeps reporting hover rpm
    rig.run(2.0)
    detected, enforced, motor = _det(rig, "ROTOR_DIVERGENCE")
    assert detected - onset <= 0.060 and motor == 3
    assert enforced is not None and enforced - onset <= P.TAU_MAX
    assert rig.v.state.failed_motor == 3 and not rig.v.state.crashed
    rig.close()


def test_manoeuvres_in_gusty_wind_and_the_landing_raise_nothing() -> None:
    rig = Rig(seed=2)
    rig.v.set_wind(6.0, 3.0, 3.0)
    rig.fly()
    rig.v.reposition(30.0, 0.0, 10.0, yaw=math.pi / 2)
    rig.run(10.0)
    rig.v.reposition(0.0, -20.0, 20.0, yaw=-math.pi / 2)
    rig.run(10.0)
    rig.v.land()
    rig.run(25.0)
    assert rig.v.state.landed and rig.fmu.detections == []
    assert rig.fmu.health.max_residual_alpha < P.EPS_ALPHA / 2  # the margin the threshold keeps
    assert rig.fmu.health.max_inv_cusum < P.H_INV / 10  # CMD/MON's sign test: a live output follows its command
    rig.close()


def test_a_calm_hover_raises_nothing_and_a_loop_on_its_gyro_holds_no_output() -> None:
    rig = Rig(seed=3)  # no wind: the calmest hover there is
    rig.fly()
    rig.run(20.0)
    assert rig.fmu.detections == []
    # The rate loop flies the noisy gyro, so a live output moves every sample or two: a hold as long as
    # the frozen test's persistence is a frozen loop, not a calm one. (Long nominal holds, as a loop on
    # noise-free rates gave, are kept as recorded inputs in test_cmdmon_recorded.py.)
    assert rig.fmu.health.max_held < P.N_PERSIST_CMDMON
    rig.close()
