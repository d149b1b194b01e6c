"""Component models: motors, battery, GNSS, IMU, radio, allocation matrices and geodesy."""

from __future__ import annotations

import math
import statistics

import numpy as np
import pytest

from sim_bridge.api import Allocation, GeoPoint
from sim_bridge.control import FlightController, allocation_matrix, opposite_motor, rotor_geometry
from sim_bridge.models import (
    Battery,
    BatteryParams,
    EscTelemetry,
    Gnss,
    GnssParams,
    Imu,
    ImuParams,
    MotorBank,
    MotorParams,
    RadioLink,
    cell_ocv,
)
from sitl_core.radio import RadioParams, radio_link
from swarm_proto import geo

DT = 1.0 / 250.0


def spin(m: MotorBank, cmd: list[float], steps: int) -> None:
    for _ in range(steps):
        m.update(cmd)
        m.update_currents(DT)


def test_motor_first_order_lag_reaches_63pct_after_tau() -> None:
    m = MotorBank(MotorParams(tau_s=0.048), DT)
    cmd = [4000.0] * 6
    for _ in range(12):  # 12 steps = 48 ms = tau
        m.update(cmd)
    assert m.rpm[0] == pytest.approx(4000.0 * (1 - math.exp(-1)), rel=0.01)
    for _ in range(250):
        m.update(cmd)
    assert m.rpm[0] == pytest.approx(4000.0, rel=1e-4)
    assert m.thrust[0] == pytest.approx(m.k_thrust * 4000.0**2, rel=1e-4)


def test_motor_thrust_limit_at_rpm_max() -> None:
    m = MotorBank(MotorParams(thrust_max_n=40.0), DT)
    for _ in range(500):
        m.update([1e5] * 6)  # commands above rpm_max are clipped by the ESC
    assert m.thrust[0] == pytest.approx(40.0, rel=1e-3)


def test_motor_efficiency_fault_rpm_falls_short_and_current_rises() -> None:
    m = MotorBank(MotorParams(), DT)
    m.set_efficiency(4, 0.6)
    cmd = [4000.0] * 6
    spin(m, cmd, 500)
    assert m.rpm[4] == pytest.approx(math.sqrt(0.6) * 4000.0, rel=1e-3)
    assert m.thrust[4] == pytest.approx(0.6 * m.thrust[0], rel=1e-3)
    # same command: the ESC's effort (and so its current) is that of the healthy motor ...
    assert m.current[4] == pytest.approx(m.current[0], rel=1e-3)
    # ... and to make the healthy thrust it must be driven harder: current x (1/0.6)^1.5
    spin(m, [4000.0] * 4 + [4000.0 / math.sqrt(0.6)] + [4000.0], 500)
    assert m.thrust[4] == pytest.approx(m.thrust[0], rel=1e-3)
    assert m.current[4] > 1.9 * m.current[0]


def test_motor_off_stops() -> None:
    m = MotorBank(MotorParams(), DT)
    spin(m, [4000.0] * 6, 250)
    m.set_efficiency(0, 0.0)
    spin(m, [4000.0] * 6, 250)
    assert m.rpm[0] == 0.0 and m.thrust[0] == 0.0 and m.current[0] == 0.0


def test_prop_damage_keeps_the_rpm_and_loses_lift_and_load() -> None:
    m = MotorBank(MotorParams(), DT)
    spin(m, [4000.0] * 6, 250)
    healthy_current = m.current[2]
    m.set_lift(2, 0.6)
    spin(m, [4000.0] * 6, 250)
    assert m.rpm[2] == pytest.approx(m.rpm[0], rel=1e-6)  # the ESC reports a healthy rotor
    assert m.thrust[2] == pytest.approx(0.6 * m.thrust[0], rel=1e-3)
    assert m.current[2] < 0.7 * healthy_current  # less aerodynamic load
    m.set_lift(2, 1.0)
    spin(m, [4000.0] * 6, 10)
    assert m.thrust[2] == pytest.approx(m.thrust[0], rel=1e-3)


def test_cut_power_stops_a_stuck_motor() -> None:
    m = MotorBank(MotorParams(), DT)
    m.set_stuck(1, 4500.0)
    spin(m, [0.0] * 6, 250)
    assert m.rpm[1] == pytest.approx(4500.0, rel=1e-3)  # commanded off, still turning
    m.cut_power(1)
    spin(m, [0.0] * 6, 250)
    assert m.rpm[1] == 0.0 and m.thrust[1] == 0.0 and m.current[1] == 0.0


def test_esc_current_limit_bounds_a_nearly_dead_motor_at_full_thrust() -> None:
    # campaign run 90: a 96 % efficiency loss at full command drew ~1.3 kA and the pack fell to ~0 V
    p = MotorParams()
    m = MotorBank(p, DT)
    spin(m, [p.rpm_max] * 6, 250)
    m.set_efficiency(0, 0.04)  # the rotor still turns at full speed: the model's effort T / e is 25 x
    spin(m, [p.rpm_max] * 6, 1)
    assert m.current[0] == pytest.approx(p.current_max_a)
    assert m.current[1] < p.current_max_a  # a healthy motor at full thrust is below the limit
    b = Battery(BatteryParams(), DT)
    assert b.update(m.total_current) > 3.0 * b.params.cells  # the pack stays above 3 V per cell


def test_cell_ocv_monotonic_full_and_empty() -> None:
    socs = [i / 100 for i in range(101)]
    v = [cell_ocv(s) for s in socs]
    assert all(b >= a for a, b in zip(v, v[1:], strict=False))
    assert v[-1] == pytest.approx(4.2) and v[0] < 3.4


def test_motor_current_spikes_while_spinning_up() -> None:
    m = MotorBank(MotorParams(), DT)
    spin(m, [3000.0] * 6, 500)
    steady = m.current[0]
    spin(m, [5000.0] * 6, 2)
    assert m.current[0] > 2.0 * steady


def test_battery_sags_under_load_and_counts_charge() -> None:
    b = Battery(BatteryParams(capacity_mah=16000.0), DT)
    v_idle = b.update(0.0)
    v_load = b.update(70.0)
    assert v_idle - v_load == pytest.approx(70.0 * b.params.r_internal_ohm, rel=1e-6)
    soc0 = b.soc
    for _ in range(250 * 60):  # one minute at 70 A (+ avionics)
        b.update(70.0)
    i_load = 70.0 + b.params.avionics_current_a
    minute_mah = i_load * 250 * 60 * DT / 3.6  # A*s -> mAh
    first_two_mah = (b.params.avionics_current_a + i_load) * DT / 3.6
    assert b.consumed_mah == pytest.approx(minute_mah + first_two_mah, rel=1e-9)
    assert soc0 - b.soc == pytest.approx(minute_mah / 16000.0, rel=1e-9)


def test_battery_empty_cuts_off() -> None:
    b = Battery(BatteryParams(capacity_mah=100.0), DT)
    while b.soc > 0.0:
        v = b.update(50.0, steps=25)
        assert v > 0.0 or b.cutoff
    assert b.cutoff and b.update(0.0) == 0.0


def test_battery_sag_fault_deepens_the_drop_and_takes_charge() -> None:
    b = Battery(BatteryParams(), DT)
    drop_ok = b.update(0.0) - b.update(60.0)
    soc = b.soc
    b.set_sag(0.5)
    drop_bad = b.update(0.0) - b.update(60.0)
    assert drop_bad == pytest.approx(drop_ok * (1 + b.params.sag_r_factor * 0.5), rel=1e-6)
    assert b.soc == pytest.approx(soc * 0.75, rel=1e-3)


def _gnss_scatter(hdop: float, epochs: int = 3000) -> float:
    g = Gnss(GnssParams(hdop_nominal=hdop), np.random.default_rng(1))
    xs = []
    for _ in range(epochs):
        g.update()
        xs.append(g.err_n)
    return statistics.pstdev(xs)


def test_gnss_error_grows_with_hdop() -> None:
    s1 = _gnss_scatter(0.8)
    s5 = _gnss_scatter(4.0)
    assert s5 / s1 == pytest.approx(5.0, rel=0.05)  # same seed: the ratio is exactly the HDOP ratio
    assert 0.1 < s1 < 0.6


def test_gnss_degrade_ramps_hdop_and_drops_satellites_then_off_loses_fix() -> None:
    g = Gnss(GnssParams(), np.random.default_rng(0))
    g.update()
    sats0 = g.satellites
    g.degrade(8.0)
    for _ in range(50):  # 5 s: halfway through the 10 s ramp
        g.update()
    assert 3.0 < g.hdop < 6.0
    for _ in range(100):
        g.update()
    assert g.hdop == pytest.approx(8.0) and g.satellites < sats0 and g.eph_m > 4.0
    g.enabled = False
    g.update()
    assert g.fix_type == 0 and g.satellites == 0
    g.clear()
    for _ in range(200):
        g.update()
    assert g.fix_type == 3 and g.hdop == pytest.approx(0.8)


def test_gnss_is_deterministic_for_a_seed() -> None:
    a = Gnss(GnssParams(), np.random.default_rng(42))
    b = Gnss(GnssParams(), np.random.default_rng(42))
    for _ in range(20):
        a.update()
        b.update()
    assert (a.err_n, a.err_e, a.err_d) == (b.err_n, b.err_e, b.err_d)


def test_imu_noise_has_the_configured_size() -> None:
    imu = Imu(ImuParams(gyro_noise_rad_s=0.01, gyro_bias_rad_s=0.0), np.random.default_rng(3))
    xs = [imu.measure((0.0, 0.0, 0.0), (0.0, 0.0, -9.8))[0][0] for _ in range(4000)]
    assert statistics.pstdev(xs) == pytest.approx(0.01, rel=0.05)


def test_esc_telemetry_jitter_and_stopped_motor_reads_zero() -> None:
    esc = EscTelemetry(np.random.default_rng(4))
    rpm_reads = []
    for _ in range(3000):
        rpm, cur = esc.measure([4000.0, 0.0], [11.0, 0.0])
        rpm_reads.append(rpm[0])
        assert rpm[1] == 0.0 and cur[1] == 0.0
    assert statistics.pstdev(rpm_reads) == pytest.approx(16.0, rel=0.1)  # 0.4 % of 4000 rpm
    assert statistics.fmean(rpm_reads) == pytest.approx(4000.0, abs=1.0)


def test_radio_link_snr_falls_with_distance_and_loss_rises() -> None:
    p = RadioParams(path_loss_exponent=2.0)
    s100, l100 = radio_link(100.0, p)
    s200, l200 = radio_link(200.0, p)
    assert s100 - s200 == pytest.approx(20 * math.log10(2), rel=1e-9)  # free space: 6 dB per doubling
    d = [10.0, 100.0, 500.0, 1000.0, 2000.0, 5000.0]
    links = [radio_link(x) for x in d]
    assert all(a[0] > b[0] for a, b in zip(links, links[1:], strict=False))
    assert all(a[1] <= b[1] for a, b in zip(links, links[1:], strict=False))
    assert links[1][1] < 1e-6 and links[-1][1] > 0.99
    assert 0.0 <= l100 <= l200 <= 1.0


def test_radio_loss_fault_overrides_link() -> None:
    r = RadioLink(RadioParams(), np.random.default_rng(0))
    r.update(50.0)
    assert r.loss < 0.01
    r.fault_loss = 1.0
    r.update(50.0)
    assert r.loss == 1.0 and r.snr_db < 0.0


def _effectiveness(alloc: Allocation, failed: int | None, k_q: float = 0.016) -> tuple[np.ndarray, np.ndarray]:
    coeffs, active = allocation_matrix(alloc, failed, 0.5, k_q)
    geo_ = rotor_geometry(0.5)
    b = np.array([[1.0] * 6, [-g[1] for g in geo_], [g[0] for g in geo_], [g[2] * k_q for g in geo_]])
    a = np.array(coeffs)  # 6 x 4
    return b @ a, np.array(active)


def test_hexa_allocation_is_exact_inverse() -> None:
    m, active = _effectiveness(Allocation.HEXA, None)
    assert np.allclose(m, np.eye(4)) and active.all()


@pytest.mark.parametrize("failed", [1, 2, 3, 4, 5, 6])
def test_hex_to_quad_turns_off_failed_and_opposite_and_keeps_thrust_roll_pitch(failed: int) -> None:
    m, active = _effectiveness(Allocation.HEX_TO_QUAD, failed)
    assert not active[failed - 1] and not active[opposite_motor(failed) - 1] and active.sum() == 4
    assert np.allclose(m[:3, :3], np.eye(3))  # thrust, roll, pitch reproduced exactly


def test_geo_round_trip_and_scale() -> None:
    home = GeoPoint(47.397742, 8.545594, 488.0)
    p = geo.ned_to_geo(home, 1000.0, -500.0, -30.0)
    n, e, d = geo.geo_to_ned(home, p)
    assert (n, e, d) == pytest.approx((1000.0, -500.0, -30.0), abs=1e-6)
    assert p.alt_amsl_m == pytest.approx(518.0)
    assert (p.lat_deg - home.lat_deg) * 111_200 == pytest.approx(1000.0, rel=0.01)


def _controller() -> FlightController:
    return FlightController(DT, 10.0, (0.25, 0.25, 0.45), 0.5, 0.016, thrust_min_n=1.1, thrust_max_n=40.0)


def _moments(thrust: list[float], k_q: float = 0.016) -> tuple[float, float, float, float]:
    g = rotor_geometry(0.5)
    return (
        sum(thrust),
        sum(-gi[1] * t for gi, t in zip(g, thrust, strict=True)),
        sum(gi[0] * t for gi, t in zip(g, thrust, strict=True)),
        sum(gi[2] * k_q * t for gi, t in zip(g, thrust, strict=True)),
    )


def test_mixer_unsaturated_reproduces_demand() -> None:
    c = _controller()
    out = c._mix(98.0, 0.5, -0.3, 0.2)
    assert _moments(out) == pytest.approx((98.0, 0.5, -0.3, 0.2), abs=1e-9)


def test_mixer_gives_up_yaw_first_and_keeps_roll_pitch() -> None:
    c = _controller()
    out = c._mix(98.0, 2.0, 1.0, 50.0)  # yaw far beyond rotor drag authority
    f, roll, pitch, yaw = _moments(out)
    assert all(1.1 - 1e-9 <= t <= 40.0 + 1e-9 for t in out)
    assert (f, roll, pitch) == pytest.approx((98.0, 2.0, 1.0), abs=1e-9)
    assert 0.0 < yaw < 50.0  # as much yaw as fits, same sign


def test_mixer_scales_attitude_when_it_alone_saturates() -> None:
    c = _controller()
    out = c._mix(98.0, 100.0, 0.0, 0.0)
    _, roll, pitch, _ = _moments(out)
    assert all(1.1 - 1e-9 <= t <= 40.0 + 1e-9 for t in out)
    assert roll > 10.0 and abs(pitch) < 1e-9


def test_quad_mixer_leaves_failed_pair_off() -> None:
    c = _controller()
    c.set_allocation(Allocation.HEX_TO_QUAD, 5)
    out = c._mix(98.0, 0.5, 0.5, 0.0)
    assert out[4] == 0.0 and out[1] == 0.0
    assert _moments(out)[:3] == pytest.approx((98.0, 0.5, 0.5), abs=1e-9)
