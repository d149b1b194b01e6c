"""SmiNode: the vehicle's SMI side, against a real Vehicle and an authenticated peer on the bus."""

from __future__ import annotations

import itertools
from collections import Counter

import pytest

from fmu_gateway.params import FmuParams
from sim_bridge.api import Allocation, FlightMode
from sim_bridge.smi_node import FMU_HB_TIMEOUT, SmiNode
from sim_bridge.vehicle import Vehicle
from sitl_core.secoc import SmiAuth
from sitl_core.smi_bus import open_smi_bus
from sitl_core.smi_endpoint import SmiEndpoint
from swarm_proto import smi
from swarm_proto.errors import SmiConfigError
from swarm_proto.supervision import Action

KEY = bytes(range(16))
_ids = itertools.count()


class Bench:
    """A vehicle with its SmiNode, and a test FMU endpoint on the same bus (local://)."""

    def __init__(self, fmu_hb_timeout: float = FMU_HB_TIMEOUT) -> None:
        url = f"local://node{next(_ids)}"
        self.v = Vehicle(sysid=1, seed=3)
        self.node = SmiNode(self.v, open_smi_bus(url), SmiAuth(KEY, 0), 0, fmu_hb_timeout)
        self.fmu = SmiEndpoint(open_smi_bus(url), SmiAuth(KEY, 0))
        self.seen: Counter[str] = Counter()
        self.last: dict[str, dict[str, float]] = {}
        self.heartbeat = True

    def run(self, seconds: float, sup: dict[str, float] | None = None) -> None:
        for i in range(int(round(seconds / self.v.dt))):
            self.v.step()
            t = self.v.state.t
            if self.heartbeat and i % 25 == 0:
                self.fmu.send(smi.FMU_HEARTBEAT, {"Counter": i % 256, "State": 1}, t)
            if sup is not None and i % 25 == 0:
                self.fmu.send(smi.FMU_SUPERVISORY, sup, t)
            self.node.step(t)
            for name, values in self.fmu.poll(t):
                self.seen[name] += 1
                self.last[name] = values

    def fly(self) -> Bench:
        self.run(0.5)
        self.v.arm()
        self.v.takeoff(8.0)
        self.run(9.0)
        assert self.v.state.mode is FlightMode.AUTO_LOITER and not self.v.state.landed
        self.seen.clear()
        return self

    def close(self) -> None:
        self.node.close()
        self.fmu.close()


def test_signals_are_published_at_their_rates_and_match_the_state() -> None:
    b = Bench()
    b.run(0.1)
    b.seen.clear()
    b.run(2.0)
    assert b.seen[smi.MOTOR_RPM] == pytest.approx(500, abs=1)
    assert b.seen[smi.BATTERY] == pytest.approx(100, abs=1)
    assert b.seen[smi.GNSS] == pytest.approx(20, abs=1)
    assert b.seen[smi.LINK] == pytest.approx(20, abs=1)
    assert b.seen[smi.FCS_STATUS] >= 20
    st = b.v.state
    assert b.last[smi.BATTERY]["Voltage"] == pytest.approx(st.battery.voltage_v, abs=0.01)
    assert b.last[smi.GNSS]["Hdop"] == pytest.approx(st.gnss.hdop, abs=0.01)
    assert b.last[smi.LINK]["HbAgeMs"] == smi.NOT_AVAILABLE_U16
    b.close()


def test_supervisory_envelope_and_allocation_are_obeyed() -> None:
    b = Bench().fly()
    b.run(0.2, {"EnvelopeActive": 1, "VSafe": 2.0, "AllocActive": 1, "MotorMask": 1 << 4, "Revision": 1})
    st = b.v.state
    assert st.velocity_limit == pytest.approx(2.0)
    assert st.allocation is Allocation.HEX_TO_QUAD and st.failed_motor == 5
    assert b.last[smi.FCS_STATUS]["Allocation"] == 1  # reported back: the FMU sees it in effect
    assert b.last[smi.FCS_STATUS]["VelLimit"] == pytest.approx(2.0)
    b.close()


@pytest.mark.parametrize(("action", "mode"), [(Action.LAND, FlightMode.AUTO_LAND), (Action.RTB, FlightMode.AUTO_RTL)])
def test_supervisory_mode_commands_are_obeyed_and_reasserted(action: Action, mode: FlightMode) -> None:
    b = Bench().fly()
    sup = {"ModeCmd": int(action), "Revision": 2}
    b.run(0.1, sup)
    assert b.v.state.mode is mode
    b.v.set_mode(FlightMode.AUTO_LOITER)  # someone (a GCS) tries to take it back
    b.run(0.4, sup)
    assert b.v.state.mode is mode
    b.close()


def test_forged_supervisory_frames_are_ignored() -> None:
    b = Bench().fly()
    forger = SmiEndpoint(open_smi_bus(b.node.ep.bus.url), SmiAuth(bytes(16), 0, freshness_start=10**9))
    for k in range(20):
        forger.send(smi.FMU_SUPERVISORY, {"ModeCmd": int(Action.LAND), "Revision": k}, b.v.state.t)
        b.run(0.02)
    assert b.v.state.mode is FlightMode.AUTO_LOITER
    assert b.node.ep.rejected["bad_mac"] == 20
    forger.close()
    b.close()


def test_silent_fmu_makes_the_autopilot_land_by_itself() -> None:
    b = Bench().fly()
    b.heartbeat = False
    b.run(FMU_HB_TIMEOUT - 0.15)
    assert b.v.state.mode is FlightMode.AUTO_LOITER
    b.run(0.3)
    assert b.node.fmu_lost and b.v.state.mode is FlightMode.AUTO_LAND
    b.close()


def test_the_fmu_silence_limit_is_the_one_handed_in() -> None:
    """FMU_HB_TIMEOUT is the scenario's FMU parameter: the node runs on the value it is given, by default
    the FMU's own default."""
    assert FMU_HB_TIMEOUT == FmuParams().FMU_HB_TIMEOUT
    b = Bench(fmu_hb_timeout=1.0).fly()
    b.heartbeat = False
    b.run(0.85)
    assert not b.node.fmu_lost and b.v.state.mode is FlightMode.AUTO_LOITER
    b.run(0.3)
    assert b.node.fmu_lost and b.v.state.mode is FlightMode.AUTO_LAND
    b.close()


@pytest.mark.parametrize("bad", [0.0, -0.5, float("nan"), float("inf")])
def test_an_unusable_fmu_silence_limit_is_refused(bad: float) -> None:
    bus = open_smi_bus(f"local://node{next(_ids)}")
    with pytest.raises(SmiConfigError, match="FMU_HB_TIMEOUT"):
        SmiNode(Vehicle(sysid=1, seed=3), bus, SmiAuth(KEY, 0), 0, bad)
    bus.close()


def test_no_fmu_ever_seen_is_not_an_fmu_loss() -> None:
    b = Bench()
    b.heartbeat = False
    b.run(0.5)
    b.v.arm()
    b.v.takeoff(5.0)
    b.run(6.0)
    assert not b.node.fmu_lost and b.v.state.mode is FlightMode.AUTO_LOITER
    b.close()


def test_link_heartbeat_age_is_reported() -> None:
    b = Bench()
    b.node.set_link_heartbeat_age(1.234)
    b.run(0.3)
    assert b.last[smi.LINK]["HbAgeMs"] == pytest.approx(1234, abs=1)
    b.close()


def test_fmu_health_vector_reaches_the_gcs_as_sys_status_bits():
    """The monitor's verdict is visible to a GCS: SYS_STATUS health bits follow the FMU's health vector."""
    from sim_bridge.autopilot_streams import SENSOR_GPS, SENSOR_MOTORS, SENSOR_PREARM, sensor_health
    from sim_bridge.vehicle import Vehicle

    b = Bench()
    b.fmu.send(smi.FMU_HEALTH, {"SigmaNav": 0, "SigmaProp": 1, "SigmaComm": 0, "FailedMotor": 5, "FaultFlags": 0}, 0.0)
    b.run(0.02)
    assert b.node.fmu_health == (0, 1, 0)  # an authentic FMU_HEALTH frame is kept for the autopilot
    b.close()
    st = Vehicle(seed=1).state
    nominal = sensor_health(st, (0, 0, 0))
    assert nominal & SENSOR_GPS and nominal & SENSOR_MOTORS and nominal & SENSOR_PREARM
    prop = sensor_health(st, (0, 1, 0))
    assert prop & SENSOR_GPS and not prop & SENSOR_MOTORS and not prop & SENSOR_PREARM
    nav = sensor_health(st, (2, 0, 0))
    assert not nav & SENSOR_GPS and nav & SENSOR_MOTORS
    assert sensor_health(st, None) == sensor_health(st)  # no FMU: the vehicle's own checks only
