"""Physics of the hexa10 airframe and its controller: hover balance, motor faults, wind, crash."""

from __future__ import annotations

import math

import pytest

from sim_bridge.api import Allocation, FlightMode, GeoPoint
from sim_bridge.control import G
from sim_bridge.fdm import MASS_KG, HexaFdm
from sim_bridge.vehicle import Vehicle
from swarm_proto.faults import FaultKind

HOME = GeoPoint(47.397742, 8.545594, 488.0)


def tilt_deg(v: Vehicle) -> float:
    f = v.fdm
    return math.degrees(math.acos(max(-1.0, min(1.0, math.cos(f.phi) * math.cos(f.theta)))))


def hovering(seed: int = 0) -> Vehicle:
    v = Vehicle(seed=seed)
    v.arm()
    v.takeoff(10.0)
    v.advance(12.0)
    assert v.state.mode is FlightMode.AUTO_LOITER
    return v


def fly_and_measure(v: Vehicle, seconds: float, alt_ref: float) -> tuple[float, float]:
    """(max tilt deg, max |altitude - alt_ref| m) over `seconds`."""
    max_tilt = 0.0
    max_alt = 0.0
    for _ in range(int(seconds / v.dt)):
        v.step()
        max_tilt = max(max_tilt, tilt_deg(v))
        max_alt = max(max_alt, abs(-v.fdm.d - alt_ref))
    return max_tilt, max_alt


def test_raw_fdm_equal_rotor_forces_equal_to_weight_hold_vertical_speed() -> None:
    f = HexaFdm(HOME)
    t_climb = MASS_KG * G / 6 * 1.05
    for _ in range(500):  # climb off the skids
        f.step(t_climb, t_climb, t_climb, t_climb, t_climb, t_climb, 0.0)
    assert f.d < -0.5
    t = MASS_KG * G / 6
    vd0 = f.vd
    for _ in range(250):
        f.step(t, t, t, t, t, t, 0.0)
    # 1 s at exactly m*g: vertical speed changes by (drag only) < 0.05 m/s, attitude stays level
    assert abs(f.vd - vd0) < 0.05
    assert abs(f.phi) < 1e-4 and abs(f.theta) < 1e-4


def test_raw_fdm_rests_on_skids_at_d_zero() -> None:
    f = HexaFdm(HOME)
    for _ in range(500):
        f.step(0, 0, 0, 0, 0, 0, 0)
    assert abs(f.d) < 0.01 and f.weight_on_wheels()


def test_hover_thrust_balances_weight() -> None:
    v = hovering()
    thrust = []
    vd = []
    for _ in range(500):
        v.step()
        thrust.append(sum(v.motors.thrust))
        vd.append(v.fdm.vd)
    mean = sum(thrust) / len(thrust)
    assert mean == pytest.approx(MASS_KG * G, rel=0.01)
    assert max(abs(x) for x in vd) < 0.2
    assert abs(-v.fdm.d - 10.0) < 0.5


def test_motor_thrust_loss_40pct_hex_to_quad_keeps_tilt_and_altitude(record_property) -> None:
    v = hovering()
    alt_ref = -v.ctrl.sp_d
    v.inject_fault(FaultKind.MOTOR_EFFICIENCY, instance=5, magnitude=0.4)
    t1, a1 = fly_and_measure(v, 0.05, alt_ref)  # 50 ms detection budget (paper §V-D) before isolation
    v.set_allocation(Allocation.HEX_TO_QUAD, failed_motor=5)
    t2, a2 = fly_and_measure(v, 8.0, alt_ref)
    max_tilt, max_alt = max(t1, t2), max(a1, a2)
    record_property("hex_to_quad_max_tilt_deg", round(max_tilt, 2))
    record_property("hex_to_quad_max_alt_err_m", round(max_alt, 3))
    print(f"\n40% loss motor 5, hex-to-quad after 50 ms: max tilt {max_tilt:.2f} deg, max alt err {max_alt:.3f} m")
    assert max_tilt < 30.0
    assert max_alt < 1.0
    st = v.state
    assert not st.crashed and st.allocation is Allocation.HEX_TO_QUAD and st.failed_motor == 5
    assert st.motors.rpm_meas[4] < 1.0 and st.motors.rpm_meas[1] < 1.0  # failed and opposite off
    assert math.hypot(st.pos_est_ned[0], st.pos_est_ned[1]) < 1.5  # still holds position


def test_motor_thrust_loss_40pct_normal_allocation_measured(record_property) -> None:
    """Normal hexa allocation: the integrators trim the weak rotor; the transient is what we measure.

    Physically a 40 % loss leaves the rotor 24 N of its 40 N, above the 16.3 N hover share, so the
    hexa can recover without reallocation; the tilt transient is several times the hex-to-quad one.
    """
    v = hovering()
    alt_ref = -v.ctrl.sp_d
    v.inject_fault(FaultKind.MOTOR_EFFICIENCY, instance=5, magnitude=0.4)
    max_tilt, max_alt = fly_and_measure(v, 8.0, alt_ref)
    record_property("hexa_max_tilt_deg", round(max_tilt, 2))
    record_property("hexa_max_alt_err_m", round(max_alt, 3))
    print(f"\n40% loss motor 5, normal allocation: max tilt {max_tilt:.2f} deg, max alt err {max_alt:.3f} m")
    st = v.state
    assert not st.crashed
    assert max_tilt > 3.0  # a real transient, not a fault that did nothing
    assert max_tilt < 30.0 and max_alt < 1.0  # measured ~12 deg, ~0.1 m
    # the weak motor cannot follow its command: rpm ~ sqrt(0.6) * rpm_cmd, and draws more current
    assert st.motors.rpm_meas[4] == pytest.approx(math.sqrt(0.6) * st.motors.rpm_cmd[4], rel=0.02)
    assert st.motors.current_a[4] > 1.25 * st.motors.current_a[0]


def test_hex_to_quad_tilt_is_smaller_than_normal_allocation() -> None:
    tilts = {}
    for alloc in (Allocation.HEXA, Allocation.HEX_TO_QUAD):
        v = hovering()
        v.inject_fault(FaultKind.MOTOR_EFFICIENCY, instance=5, magnitude=0.4)
        if alloc is Allocation.HEX_TO_QUAD:
            v.set_allocation(alloc, failed_motor=5)
        tilts[alloc], _ = fly_and_measure(v, 3.0, 10.0)
    assert tilts[Allocation.HEX_TO_QUAD] < 0.5 * tilts[Allocation.HEXA]


def test_total_motor_loss_without_reallocation_is_measured(record_property) -> None:
    """A dead rotor with the normal allocation: report what happens (tilt, crash or not)."""
    v = hovering()
    v.inject_fault(FaultKind.MOTOR_OFF, instance=5)
    max_tilt, max_alt = fly_and_measure(v, 3.0, 10.0)
    record_property("motor_off_hexa_max_tilt_deg", round(max_tilt, 1))
    print(f"\nmotor 5 off, normal allocation: max tilt {max_tilt:.1f} deg, max alt err {max_alt:.2f} m, "
          f"crashed={v.state.crashed}")
    assert v.state.motors.thrust_n[4] == 0.0
    assert max_tilt > 5.0  # losing a whole rotor is never benign for the hexa allocation


def test_wind_is_held_against_by_leaning_into_it() -> None:
    v = hovering()
    v.set_wind(6.0, 0.0)  # air moving north at 6 m/s
    v.advance(10.0)
    st = v.state
    n, e, _ = st.pos_est_ned
    assert math.hypot(n, e) < 1.0
    assert math.degrees(st.euler[1]) > 1.0  # nose up = tilt towards the south, into the wind
    assert st.wind_ned[0] == pytest.approx(6.0)


def test_forced_disarm_in_air_falls_and_crashes() -> None:
    v = hovering()
    v.disarm(force=True)
    v.advance(4.0)
    st = v.state
    assert st.crashed and "impact" in st.crash_reason
    assert not st.armed and not st.fcs_ok


@pytest.mark.parametrize("delay_s, tilt_limit", [(0.05, 12.0), (0.10, 25.0)])
def test_dead_rotor_is_survived_when_hex_to_quad_comes_within_tau_max(delay_s: float, tilt_limit: float) -> None:
    """The paper's τ_max ≈ 100 ms: isolating a dead rotor within it keeps the vehicle (measured 7° / 16°)."""
    v = hovering()
    v.inject_fault(FaultKind.MOTOR_OFF, instance=5)
    t1, a1 = fly_and_measure(v, delay_s, 10.0)
    v.set_allocation(Allocation.HEX_TO_QUAD, failed_motor=5)
    t2, a2 = fly_and_measure(v, 6.0, 10.0)
    print(f"\nmotor 5 off, hex-to-quad after {delay_s * 1000:.0f} ms: max tilt {max(t1, t2):.1f} deg")
    assert not v.state.crashed
    assert max(t1, t2) < tilt_limit and max(a1, a2) < 1.0
    v.reposition(20.0, 0.0, 10.0)  # and it still flies: position control without yaw authority
    v.advance(12.0)
    assert math.hypot(v.state.pos_est_ned[0] - 20.0, v.state.pos_est_ned[1]) < 1.0
