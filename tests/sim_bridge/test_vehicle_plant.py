"""The physical vehicle and its shared state (sim_bridge.vehicle_plant): construction, the seeded streams,
the physics rate, the message queue, the battery's warnings, the wind."""

from __future__ import annotations

import math

import pytest
from test_vehicle import horiz_err, hovering, run_until

from sim_bridge.vehicle import Vehicle
from sim_bridge.vehicle_plant import WIND_MAX
from swarm_proto.faults import FaultKind


@pytest.mark.parametrize("kwargs", [{"sysid": 0}, {"sysid": 256}, {"dt": 1 / 10}, {"dt": 1 / 5000},
                                    {"params": {"NO_SUCH_PARAM": 1.0}}, {"params": {"MPC_XY_CRUISE": math.nan}}])
def test_a_vehicle_is_not_built_from_bad_arguments(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        Vehicle(**kwargs)


def test_the_message_queue_keeps_the_last_50_oldest_first() -> None:
    v = Vehicle()
    v.drain_messages()
    for i in range(60):
        v.message(6, f"m{i}")
    out = v.drain_messages()
    assert [t for _, t in out] == [f"m{i}" for i in range(10, 60)] and v.drain_messages() == []


def test_wind_is_refused_out_of_range_and_shows_in_state() -> None:
    v = Vehicle(seed=1)
    for args in ((WIND_MAX, 1.0, 0.0), (math.nan, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 0.0, 21.0)):
        with pytest.raises(ValueError):
            v.set_wind(*args)
    v.set_wind(3.0, -4.0)
    v.step()
    assert v.state.wind_ned == (3.0, -4.0, 0.0)
    v.set_wind(3.0, -4.0, gust_ms=2.0)
    v.advance(2.0)
    assert v.state.wind_ned != (3.0, -4.0, 0.0) and math.hypot(*v.state.wind_ned[:2]) < 20.0


def test_the_velocity_limit_and_the_mode_fold_into_the_controller() -> None:
    v = hovering()
    p = v.get_params()
    assert v.ctrl.vxy_max == min(p["MPC_XY_CRUISE"], p["MPC_XY_VEL_MAX"])  # an AUTO mode cruises
    v.set_velocity_limit(2.0)
    assert (v.ctrl.vxy_max, v.ctrl.vz_up, v.ctrl.vz_dn) == (2.0, 2.0, min(2.0, p["MPC_Z_VEL_MAX_DN"]))
    v.set_velocity_limit(None)
    assert v.ctrl.vxy_max == min(p["MPC_XY_CRUISE"], p["MPC_XY_VEL_MAX"]) and v.ctrl.acc_slew == p["MPC_ACC_HOR"]


def test_same_seed_same_commands_same_trajectory_different_seed_differs() -> None:
    def run(seed: int) -> tuple:
        v = Vehicle(seed=seed)
        v.arm()
        v.takeoff(8.0)
        v.advance(9.0)
        v.inject_fault(FaultKind.GNSS_DEGRADE, magnitude=3.0)
        v.set_wind(3.0, -2.0, gust_ms=1.0)
        v.reposition(10.0, 10.0, 8.0)
        v.advance(5.0)
        s = v.state
        return s.pos_ned + s.vel_ned + s.euler + (s.battery.voltage_v, s.gnss.lat_deg)

    a, b, c = run(5), run(5), run(6)
    assert a == b
    assert a != c


def test_empty_battery_warns_then_cuts_off_and_the_vehicle_falls() -> None:
    v = Vehicle(params={"SIM_BAT_CAP": 2000.0})  # ~100 s of hover
    v.arm()
    v.takeoff(10.0)
    run_until(v, lambda s: s.crashed, 200.0)
    texts = [t for _, t in v.drain_messages()]
    assert any(t.startswith("Low battery") for t in texts)
    assert any(t.startswith("Critical battery") for t in texts)
    assert any("cut-off" in t for t in texts)
    st = v.state
    assert st.battery.voltage_v == 0.0 and st.battery.soc == 0.0 and not st.armed


@pytest.mark.parametrize("dt", [1 / 500, 1 / 125])
def test_other_physics_rates_fly_the_same_mission(dt: float) -> None:
    v = Vehicle(dt=dt)
    v.arm()
    v.takeoff(8.0)
    v.advance(10.0)
    v.reposition(15.0, 5.0, 8.0)
    v.advance(12.0)
    st = v.state
    assert horiz_err(st, 15.0, 5.0) < 1.0 and -st.pos_est_ned[2] == pytest.approx(8.0, abs=0.5)
    assert st.t == pytest.approx(22.0)
