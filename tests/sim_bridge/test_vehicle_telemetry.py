"""What the vehicle reports (sim_bridge.vehicle_telemetry): the state snapshot, cached per step, and the
per-step readers for the SMI frames, which must give the snapshot's numbers without building it."""

from __future__ import annotations

import math

import pytest
from test_vehicle import hovering

from sim_bridge.api import GeoPoint
from sim_bridge.vehicle import DEFAULT_HOME, Vehicle
from sim_bridge.vehicle_telemetry import euler_to_quat
from swarm_proto.faults import FaultKind


def test_initial_state_on_ground_fills_every_field() -> None:
    v = Vehicle(sysid=3, seed=7)
    v.advance(0.5)
    st = v.state
    assert st.landed and not st.armed and not st.crashed and st.fcs_ok
    assert st.t == pytest.approx(0.5)
    assert abs(st.pos_ned[2]) < 0.02
    assert st.geo.lat_deg == pytest.approx(DEFAULT_HOME.lat_deg, abs=1e-6)
    assert st.home == DEFAULT_HOME
    assert st.gnss.fix_type == 3 and st.gnss.satellites >= 10
    assert st.gnss.lat_deg == pytest.approx(DEFAULT_HOME.lat_deg, abs=2e-5)
    assert 24.0 < st.battery.voltage_v <= 25.2 and st.battery.soc > 0.99 and st.battery.cells == 6
    assert st.accel_body[2] == pytest.approx(-9.8, abs=0.1)
    assert st.accel_meas[2] == pytest.approx(-9.8, abs=0.3)
    assert st.quat[0] == pytest.approx(1.0, abs=1e-4)
    assert st.radio.loss < 0.01 and st.radio.snr_db > 20.0
    assert st.motors.rpm_meas == [0.0] * 6
    assert v.state is st  # cached until the next step


def test_motor_telemetry_matches_state() -> None:
    v = hovering()
    cmd, rpm, cur, volts = v.motor_telemetry()
    st = v.state
    assert (cmd, rpm, cur, volts) == (st.motors.rpm_cmd, st.motors.rpm_meas, st.motors.current_a,
                                      st.battery.voltage_v)  # fmt: skip
    v.step()
    assert v.motor_telemetry()[1] != rpm  # a new sample each step


def test_the_readers_give_the_snapshots_numbers_of_the_same_step() -> None:
    v = hovering(seed=4)
    v.inject_fault(FaultKind.GNSS_BIAS, 9, 1.0)  # receiver 1 walks east: the channels differ
    for _ in range(30):
        v.step()
        gyro, rate_sp, wow = v.rate_telemetry()
        ok, mode, alloc, armed, landed, vlim = v.fcs_report()
        st = v.state
        assert gyro == st.gyro_meas and len(rate_sp) == 3 and not wow
        assert (ok, mode, alloc, armed, landed, vlim) == (st.fcs_ok, st.mode, st.allocation, st.armed, st.landed,
                                                          st.velocity_limit)  # fmt: skip
    ch = v.gnss_channels()
    assert len(ch) == 13 and ch[9] in (1, 2)  # (n1, e1, n2, e2, eph1, eph2, fix1, fix2, excluded, channel, ...)
    assert ch[6] == ch[7] == 3


def test_a_crashed_vehicle_reports_its_flight_control_system_down() -> None:
    v = hovering(seed=4)
    v.disarm(force=True)
    v.advance(5.0)
    assert v.state.crashed and not v.state.fcs_ok and v.fcs_report()[0] is False


def test_euler_to_quat() -> None:
    assert euler_to_quat(0.0, 0.0, 0.0) == pytest.approx((1.0, 0.0, 0.0, 0.0))
    c = math.cos(math.pi / 4)
    assert euler_to_quat(0.0, 0.0, math.pi / 2) == pytest.approx((c, 0.0, 0.0, c))  # yaw east
    assert euler_to_quat(math.pi / 2, 0.0, 0.0) == pytest.approx((c, c, 0.0, 0.0))  # roll right
    q = euler_to_quat(0.3, -0.2, 2.0)
    assert math.fsum(x * x for x in q) == pytest.approx(1.0)


def test_reading_state_does_not_change_the_trajectory() -> None:
    """IMU noise is drawn only when a snapshot is built, from its own stream: readers cannot perturb."""

    def run(read_every_step: bool) -> tuple:
        v = Vehicle(seed=2)
        v.arm()
        v.takeoff(5.0)
        for _ in range(1500):
            v.step()
            if read_every_step:
                _ = v.state.gyro_meas
        return v.state.pos_ned + v.state.euler

    assert run(True) == run(False)


def test_home_elsewhere_reports_geodetic_position() -> None:
    home = GeoPoint(-33.8688, 151.2093, 20.0)
    v = Vehicle(home=home)
    v.arm()
    v.takeoff(5.0)
    v.advance(8.0)
    st = v.state
    assert st.geo.alt_amsl_m == pytest.approx(25.0, abs=0.5)
    assert st.geo.lat_deg == pytest.approx(home.lat_deg, abs=1e-5)
