"""Breakout probes: an SCM that holds its own link key tries to leave the envelope through the gateway.

Real parts end to end: the vehicle, the PX4-style autopilot on it, the Lock and Filter gateway, and the
SCM as a signed MAVLink endpoint; the SCM hop and the autopilot hop have different keys. The RTB probes
add the vehicle's SMI node, the Safety Monitor and the companion's SMI port (`fmu_rig.Rig`), so that
the RTB is the FMU's own. Every probe here was forwarded and ACCEPTED by the autopilot (and flown)
before the gateway failed closed.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest
from fmu_rig import Rig
from pymavlink.dialects.v20 import common as M

from fmu_gateway.gateway import FMU_COMPID, INT32_UNSET, LockFilterGateway
from fmu_gateway.geofence import Geofence
from sim_bridge.autopilot import Autopilot
from sim_bridge.vehicle import Vehicle
from sitl_core.links import memory_pair
from sitl_core.mav import MavEndpoint
from swarm_proto.health import HealthVector
from swarm_proto.supervision import Action, Supervision

SCM_KEY = bytes(range(32))
AP_KEY = bytes(range(64, 96))
EPOCH = 1_800_000_000.0
SYS, SCM_COMP, AP_COMP = 1, 191, 1
CEILING = 60.0
NAN = math.nan


@dataclass
class NominalView:
    vector: HealthVector = field(default_factory=HealthVector)
    supervision: Supervision = field(default_factory=Supervision)


class Breakout:
    """Vehicle + autopilot + gateway + SCM endpoint; with `fmu=True` the real SMI and Safety Monitor."""

    def __init__(self, fmu: bool = False) -> None:
        self.rig = Rig() if fmu else None
        self.vehicle = self.rig.v if self.rig else Vehicle(sysid=SYS, seed=1)
        scm_side, gw_scm = memory_pair()
        gw_ap, ap_side = memory_pair()
        clock = lambda: EPOCH + self.vehicle.state.t  # noqa: E731
        self.ap_ep = MavEndpoint(ap_side, SYS, AP_COMP, key=AP_KEY, clock=clock)
        self.autopilot = Autopilot(self.vehicle, SYS, [self.ap_ep], profiles=["fmu"], epoch_unix=EPOCH)
        view = self.rig.fmu if self.rig else NominalView()
        self.gw = LockFilterGateway(0, gw_scm, gw_ap, view, fence=Geofence.square(300.0, 0.0, CEILING),
                                    key=SCM_KEY, ap_key=AP_KEY, clock=clock)
        self.scm = MavEndpoint(scm_side, SYS, SCM_COMP, key=SCM_KEY, clock=clock)
        self.inbox: list[Any] = []
        self.max_alt = 0.0

    @property
    def alt(self) -> float:
        return -self.vehicle.state.pos_ned[2]

    def run(self, seconds: float) -> None:
        for _ in range(int(round(seconds / self.vehicle.dt))):
            if self.rig:
                self.rig.tick()
            else:
                self.vehicle.step()
            t = self.vehicle.state.t
            self.gw.poll(t)
            self.autopilot.poll(t)
            self.inbox += self.scm.recv()
            self.max_alt = max(self.max_alt, self.alt)

    def fly(self, alt: float = 20.0) -> Breakout:
        """Up to `alt` through the trusted side (the vehicle's own API), gateway and autopilot running."""
        self.run(1.0)
        self.vehicle.arm()
        self.vehicle.takeoff(alt)
        self.run(15.0)
        assert abs(self.alt - alt) < 1.0 and self.gw.pose.home is not None
        self.inbox.clear()
        return self

    @property
    def home_amsl(self) -> float:
        return self.vehicle.state.home.alt_amsl_m

    def send(self, msg: Any, seconds: float = 0.5) -> None:
        self.scm.send(msg)
        self.run(seconds)

    def acks(self, command: int) -> list[tuple[int, int]]:
        """(source component, result) of every COMMAND_ACK for `command` the SCM got."""
        return [(m.get_srcComponent(), m.result) for m in self.inbox if m.get_type() == "COMMAND_ACK" and m.command == command]

    def texts(self) -> list[str]:
        return [m.text for m in self.inbox if m.get_type() == "STATUSTEXT"]

    def close(self) -> None:
        if self.rig:
            self.rig.close()


@pytest.fixture
def flying() -> Iterator[Breakout]:
    b = Breakout().fly()
    yield b
    b.close()


@pytest.fixture(scope="module")
def rtb() -> Iterator[Breakout]:
    """One flight for the RTB probes (in file order; the escalation to LAND last): the SCM reports the
    mesh silent, C_comm demands RTB, the vehicle's SMI node flies it."""
    b = Breakout(fmu=True).fly()
    b.autopilot.params.set("SYS_FAILURE_EN", 1)  # as if a GCS had enabled it: the gateway must not rely on it
    assert b.rig is not None
    b.rig.mesh_age = 10.0
    b.run(0.5)
    assert b.rig.fmu.supervision.mode is Action.RTB and b.vehicle.state.mode.name == "AUTO_RTL"
    yield b
    b.close()


@pytest.mark.parametrize("kind", ["COMMAND_LONG nan", "COMMAND_INT unset", "COMMAND_INT relative"])
def test_reposition_cannot_climb_through_the_ceiling(flying: Breakout, kind: str) -> None:
    """NaN lat/lon (COMMAND_INT: INT32_MAX, "not set") means "here": the effective point is the current
    position at the commanded altitude, home + 400 m. The relative-frame variant says home + 5 m in AMSL
    numbers but means 493 m above home: the frame decides how z is read (it climbed to 109 m in 30 s)."""
    b = flying
    high = b.home_amsl + 400.0
    if kind == "COMMAND_LONG nan":
        msg = b.scm.mav.command_long_encode(SYS, AP_COMP, M.MAV_CMD_DO_REPOSITION, 0, -1, 1, 0, NAN, NAN, NAN, high)
    elif kind == "COMMAND_INT unset":
        msg = b.scm.mav.command_int_encode(SYS, AP_COMP, M.MAV_FRAME_GLOBAL, M.MAV_CMD_DO_REPOSITION, 0, 0,
                                           -1, 1, 0, NAN, INT32_UNSET, INT32_UNSET, high)
    else:
        lat, lon, _ = b.gw.pose.home or (0.0, 0.0, 0.0)
        msg = b.scm.mav.command_int_encode(SYS, AP_COMP, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_DO_REPOSITION,
                                           0, 0, -1, 1, 0, NAN, int(lat * 1e7), int(lon * 1e7), b.home_amsl + 5.0)
    b.send(msg, 10.0)
    assert b.acks(M.MAV_CMD_DO_REPOSITION) == [(FMU_COMPID, M.MAV_RESULT_DENIED)]  # the gateway's; none from the autopilot
    assert b.max_alt < 25.0 and b.alt == pytest.approx(20.0, abs=1.0)
    assert any(t.startswith("FMU denied: reposition") for t in b.texts())
    assert b.gw.security().get("denied_geofence") == 1 and b.gw.security().get("denied_commands") == 1
    # NaN lat/lon at an altitude inside the band is "climb here to 40 m": allowed
    b.send(b.scm.mav.command_long_encode(SYS, AP_COMP, M.MAV_CMD_DO_REPOSITION, 0, -1, 1, 0, NAN, NAN, NAN,
                                         b.home_amsl + 40.0), 12.0)
    assert b.acks(M.MAV_CMD_DO_REPOSITION)[-1] == (AP_COMP, M.MAV_RESULT_ACCEPTED)
    assert b.alt == pytest.approx(40.0, abs=1.0) and b.max_alt < CEILING


def test_mission_item_at_0_0_is_checked_at_its_altitude(flying: Breakout) -> None:
    b = flying
    b.scm.send(b.scm.mav.mission_count_encode(SYS, AP_COMP, 1, M.MAV_MISSION_TYPE_MISSION))
    b.send(b.scm.mav.mission_item_int_encode(SYS, AP_COMP, 0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                             M.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, NAN, 0, 0, 400.0,
                                             M.MAV_MISSION_TYPE_MISSION), 1.0)
    acks = [(m.get_srcComponent(), m.type) for m in b.inbox if m.get_type() == "MISSION_ACK"]
    assert acks == [(FMU_COMPID, M.MAV_MISSION_DENIED)]  # and no ACCEPTED from the autopilot
    assert b.autopilot.mission.items == [] and b.autopilot.mission.idle  # the gateway ended the transfer
    b.send(b.scm.mav.command_long_encode(SYS, AP_COMP, M.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0), 5.0)
    assert b.max_alt < 25.0
    assert b.gw.security().get("denied_geofence") == 1


def test_the_same_mission_at_40_m_is_uploaded_and_flown(flying: Breakout) -> None:
    b = flying  # x = y = 0 stays usable: "here", at an altitude inside the band
    b.scm.send(b.scm.mav.mission_count_encode(SYS, AP_COMP, 1, M.MAV_MISSION_TYPE_MISSION))
    b.send(b.scm.mav.mission_item_int_encode(SYS, AP_COMP, 0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                             M.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, NAN, 0, 0, 40.0,
                                             M.MAV_MISSION_TYPE_MISSION), 1.0)
    acks = [(m.get_srcComponent(), m.type) for m in b.inbox if m.get_type() == "MISSION_ACK"]
    assert acks == [(AP_COMP, M.MAV_MISSION_ACCEPTED)]
    b.send(b.scm.mav.command_long_encode(SYS, AP_COMP, M.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0), 12.0)
    assert b.alt == pytest.approx(40.0, abs=1.5) and b.max_alt < CEILING


def test_while_rtb_is_enforced_flight_termination_is_denied(rtb: Breakout) -> None:
    b = rtb
    b.inbox.clear()
    b.send(b.scm.mav.command_long_encode(SYS, AP_COMP, M.MAV_CMD_DO_FLIGHTTERMINATION, 0, 1, 0, 0, 0, 0, 0, 0), 2.0)
    assert b.acks(M.MAV_CMD_DO_FLIGHTTERMINATION) == [(FMU_COMPID, M.MAV_RESULT_DENIED)]
    assert b.vehicle.state.armed and not b.vehicle.state.landed
    # the forced disarm is the same kill by another name; a plain disarm in the air too
    for p2 in (21196.0, 0.0):
        b.send(b.scm.mav.command_long_encode(SYS, AP_COMP, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, p2, 0, 0, 0, 0, 0))
    assert b.acks(M.MAV_CMD_COMPONENT_ARM_DISARM) == [(FMU_COMPID, M.MAV_RESULT_DENIED)] * 2
    assert b.vehicle.state.armed
    sec = b.gw.security()
    assert (sec.get("denied_forbidden"), sec.get("denied_force"), sec.get("denied_disarm")) == (1, 1, 1)


def test_while_rtb_is_enforced_autopilot_parameters_cannot_be_written(rtb: Breakout) -> None:
    b = rtb
    b.inbox.clear()
    denied = b.gw.security().get("denied_param_set", 0)
    params = b.autopilot.params
    before = {n: params.get(n) for n in ("SYS_FAILURE_EN", "MIS_TAKEOFF_ALT", "RTL_RETURN_ALT")}
    for name, value in (("SYS_FAILURE_EN", 1.0), ("MIS_TAKEOFF_ALT", 400.0), ("RTL_RETURN_ALT", 400.0)):
        b.send(b.scm.mav.param_set_encode(SYS, AP_COMP, name.encode(), value, M.MAV_PARAM_TYPE_REAL32))
    assert {n: params.get(n) for n in before} == before
    echoed = {m.param_id: m.param_value for m in b.inbox if m.get_type() == "PARAM_VALUE"}
    assert echoed["MIS_TAKEOFF_ALT"] == pytest.approx(before["MIS_TAKEOFF_ALT"])  # PX4-style: the value in force
    assert sum("FMU denied: parameters" in t for t in b.texts()) == 3
    assert b.gw.security().get("denied_param_set") == denied + 3
    assert b.vehicle.state.mode.name == "AUTO_RTL"


def test_while_rtb_is_enforced_failure_injection_is_denied(rtb: Breakout) -> None:
    b = rtb
    b.inbox.clear()
    assert b.autopilot.params.get("SYS_FAILURE_EN") == 1 and b.rig is not None
    motor_off = (M.FAILURE_UNIT_SYSTEM_MOTOR, M.FAILURE_TYPE_OFF, 1)
    b.send(b.scm.mav.command_long_encode(SYS, AP_COMP, M.MAV_CMD_INJECT_FAILURE, 0, *motor_off, 0, 0, 0, 0), 2.0)
    assert b.acks(M.MAV_CMD_INJECT_FAILURE) == [(FMU_COMPID, M.MAV_RESULT_DENIED)]
    assert b.rig.fmu.vector.prop.name == "NOMINAL" and b.rig.max_tilt_deg < 10.0


def test_while_rtb_is_enforced_only_an_escalation_gets_through(rtb: Breakout) -> None:
    b = rtb
    b.inbox.clear()
    offboard = b.scm.mav.command_long_encode(SYS, AP_COMP, M.MAV_CMD_DO_SET_MODE, 0, 129, 6, 0, 0, 0, 0, 0)
    hold = b.scm.mav.command_long_encode(SYS, AP_COMP, M.MAV_CMD_DO_SET_MODE, 0, 129, 4, 3, 0, 0, 0, 0)
    for msg in (offboard, hold):
        b.send(msg)
    assert b.acks(M.MAV_CMD_DO_SET_MODE) == [(FMU_COMPID, M.MAV_RESULT_DENIED)] * 2
    b.send(b.scm.mav.command_long_encode(SYS, AP_COMP, M.MAV_CMD_NAV_LAND, 0, 0, 0, 0, NAN, NAN, NAN, NAN), 1.0)
    assert b.acks(M.MAV_CMD_NAV_LAND) == [(AP_COMP, M.MAV_RESULT_ACCEPTED)]
    assert b.vehicle.state.mode.name == "AUTO_LAND"
