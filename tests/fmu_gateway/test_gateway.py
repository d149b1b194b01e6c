"""Lock and Filter gateway between an SCM and an autopilot, over in-memory signed MAVLink links."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as M

from fmu_gateway.gateway import FMU_COMPID, GW_V_MAX, LockFilterGateway
from fmu_gateway.geofence import Geofence
from fmu_gateway.health import Sigma
from fmu_gateway.params import FmuParams
from sitl_core.links import memory_pair
from sitl_core.mav import MavEndpoint
from swarm_proto.health import HealthVector
from swarm_proto.supervision import Action, Supervision

KEY = bytes(range(32))  # SCM <-> gateway
AP_KEY = bytes(range(100, 132))  # gateway <-> autopilot: another trust boundary, another key (DESIGN §2)
SYS, SCM_COMP = 1, 191
HOME = (47.3977419, 8.5455938, 488.0)


@dataclass
class View:
    vector: HealthVector = field(default_factory=HealthVector)
    supervision: Supervision = field(default_factory=Supervision)


class Setup:
    def __init__(self) -> None:
        scm_side, gw_scm = memory_pair()
        gw_ap, ap_side = memory_pair()
        self.clock_t = 1_800_000_000.0
        clock = lambda: self.clock_t  # noqa: E731
        self.view = View()
        self.events: list[dict[str, Any]] = []
        self.gw = LockFilterGateway(0, gw_scm, gw_ap, self.view, key=KEY, ap_key=AP_KEY, clock=clock,
                                    on_event=self.events.append, fence=Geofence.square(500.0, 0.0, 100.0))
        self.scm = MavEndpoint(scm_side, SYS, SCM_COMP, key=KEY, clock=clock)
        self.ap = MavEndpoint(ap_side, SYS, 1, key=AP_KEY, clock=clock)
        self.scm_raw, self.ap_raw = scm_side, ap_side
        # the autopilot tells where home is (the gateway learns it from the telemetry)
        self.ap.send(self.ap.mav.home_position_encode(int(HOME[0] * 1e7), int(HOME[1] * 1e7), int(HOME[2] * 1e3), 0, 0, 0, [1, 0, 0, 0], 0, 0, 0))
        self.ap.send(self.ap.mav.local_position_ned_encode(0, 10.0, 20.0, -15.0, 0, 0, 0))
        self.step()
        self.scm.recv()
        self.ap.recv()  # the gateway's first HEARTBEAT and its MIS_TAKEOFF_ALT request

    def step(self) -> None:
        self.clock_t += 0.01
        self.gw.poll(self.clock_t)

    def to_ap(self, msg: Any) -> list[Any]:
        self.scm.send(msg)
        self.step()
        return [m for m in self.ap.recv() if m.get_srcComponent() != FMU_COMPID]  # not the gateway's own frames

    def scm_inbox(self) -> list[Any]:
        return self.scm.recv()


def _vel_sp(ep: MavEndpoint, vx: float, vy: float = 0.0, vz: float = 0.0) -> Any:
    mask = 0b110111000111  # velocity only
    return ep.mav.set_position_target_local_ned_encode(0, SYS, 1, M.MAV_FRAME_LOCAL_NED, mask, 0, 0, 0, vx, vy, vz, 0, 0, 0, 0, 0)


def _pos_sp(ep: MavEndpoint, n: float, e: float, d: float) -> Any:
    mask = 0b110111111000  # position only
    return ep.mav.set_position_target_local_ned_encode(0, SYS, 1, M.MAV_FRAME_LOCAL_NED, mask, n, e, d, 0, 0, 0, 0, 0, 0, 0, 0)


def test_telemetry_is_forwarded_byte_for_byte_and_re_signed_under_the_scm_key() -> None:
    s = Setup()
    sent = s.ap.send(s.ap.mav.attitude_encode(1000, 0.1, 0.2, 0.3, 0, 0, 0))
    s.step()
    (got,) = s.scm_raw.recv()
    assert got[:-13] == sent[:-13]  # header (autopilot's ids, seq), payload and CRC byte for byte
    assert got[-13] == 7 and got[-6:] != sent[-6:]  # a new signature, on the gateway's link id
    (msg,) = s.scm.parse(got)  # valid under the SCM hop's key...
    assert msg.get_type() == "ATTITUDE" and (msg.get_srcSystem(), msg.get_srcComponent()) == (SYS, 1)
    assert s.scm.parse(sent) == [] and s.scm.counters.rejected_bad_signature == 1  # ...the original is not


def test_a_30ms_setpoint_is_clamped_nominal_and_to_v_safe_when_degraded() -> None:
    s = Setup()
    (fwd,) = s.to_ap(_vel_sp(s.scm, 30.0))
    assert math.hypot(fwd.vx, fwd.vy) == pytest.approx(GW_V_MAX, rel=1e-5)
    assert (fwd.get_srcSystem(), fwd.get_srcComponent()) == (SYS, SCM_COMP)  # replies still go to the SCM
    assert s.ap.counters.accepted_signed >= 1 and s.ap.counters.rejected_bad_signature == 0  # re-signed
    s.view.vector = HealthVector(Sigma.NOMINAL, Sigma.DEGRADED, Sigma.NOMINAL)
    (fwd,) = s.to_ap(_vel_sp(s.scm, 3.0, 4.0))  # 5 m/s
    assert math.sqrt(fwd.vx**2 + fwd.vy**2 + fwd.vz**2) == pytest.approx(FmuParams().V_SAFE, rel=1e-5)
    assert fwd.vx / fwd.vy == pytest.approx(0.75)  # direction kept
    (fwd,) = s.to_ap(_vel_sp(s.scm, 1.0))
    assert fwd.vx == pytest.approx(1.0)  # under the cap: untouched
    assert s.gw.counters["clamped"] == 2


def test_setpoints_outside_the_geofence_are_refused() -> None:
    s = Setup()
    assert s.to_ap(_pos_sp(s.scm, 100.0, 100.0, -30.0))  # inside
    assert s.to_ap(_pos_sp(s.scm, 900.0, 0.0, -30.0)) == []  # beyond the 500 m square
    assert s.to_ap(_pos_sp(s.scm, 0.0, 0.0, -150.0)) == []  # above 100 m
    texts = [m.text for m in s.scm_inbox() if m.get_type() == "STATUSTEXT"]
    assert any("geofence" in t for t in texts)
    assert s.gw.counters["rejected_geofence"] == 2


def test_offset_setpoints_are_fenced_from_the_current_position() -> None:
    s = Setup()  # vehicle at n=10, e=20, 15 m up
    mask = 0b110111111000
    msg = s.scm.mav.set_position_target_local_ned_encode(0, SYS, 1, M.MAV_FRAME_LOCAL_OFFSET_NED, mask, 495.0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    assert s.to_ap(msg) == []  # 10 + 495 m north: outside the 500 m square


def test_reposition_and_mission_items_outside_the_fence_are_denied() -> None:
    s = Setup()
    far_lat = HOME[0] + 0.01  # ~1.1 km north
    cmd = s.scm.mav.command_int_encode(SYS, 1, 0, M.MAV_CMD_DO_REPOSITION, 0, 0, -1, 0, 0, 0, int(far_lat * 1e7), int(HOME[1] * 1e7), HOME[2] + 20)
    assert s.to_ap(cmd) == []
    acks = [m for m in s.scm_inbox() if m.get_type() == "COMMAND_ACK"]
    assert acks and acks[0].result == M.MAV_RESULT_DENIED and acks[0].target_component == SCM_COMP
    near = s.scm.mav.command_int_encode(SYS, 1, 0, M.MAV_CMD_DO_REPOSITION, 0, 0, -1, 0, 0, 0, int((HOME[0] + 0.001) * 1e7), int(HOME[1] * 1e7), HOME[2] + 20)
    assert len(s.to_ap(near)) == 1
    item = s.scm.mav.mission_item_int_encode(SYS, 1, 3, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 16, 0, 1, 0, 0, 0, 0, int(far_lat * 1e7), int(HOME[1] * 1e7), 30, 0)
    assert s.to_ap(item) == []
    macks = [m for m in s.scm_inbox() if m.get_type() == "MISSION_ACK"]
    assert macks and macks[0].type == M.MAV_MISSION_DENIED


def test_mode_changes_are_refused_while_land_is_enforced() -> None:
    s = Setup()
    s.view.supervision = Supervision(mode=Action.LAND)
    cmd = s.scm.mav.command_long_encode(SYS, 1, M.MAV_CMD_DO_SET_MODE, 0, 129, 4, 4, 0, 0, 0, 0)
    assert s.to_ap(cmd) == []
    inbox = s.scm_inbox()
    ack = next(m for m in inbox if m.get_type() == "COMMAND_ACK")
    assert ack.command == M.MAV_CMD_DO_SET_MODE and ack.result == M.MAV_RESULT_DENIED
    assert (ack.target_system, ack.target_component) == (SYS, SCM_COMP)
    assert any("LAND enforced" in m.text for m in inbox if m.get_type() == "STATUSTEXT")
    assert s.to_ap(_vel_sp(s.scm, 1.0)) == []  # no steering during the landing either
    take = s.scm.mav.command_long_encode(SYS, 1, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, math.nan)
    assert s.to_ap(take) == []
    assert s.gw.counters["denied_mode"] == 3


def test_during_rtb_a_landing_is_still_allowed() -> None:
    s = Setup()
    s.view.supervision = Supervision(mode=Action.RTB)
    land = s.scm.mav.command_long_encode(SYS, 1, M.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0)
    assert len(s.to_ap(land)) == 1
    mission = s.scm.mav.command_long_encode(SYS, 1, M.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0)
    assert s.to_ap(mission) == []


def test_unsigned_badly_signed_and_malformed_frames_are_dropped() -> None:
    s = Setup()
    unsigned = MavEndpoint(s.scm_raw, SYS, SCM_COMP)  # same link, no key
    unsigned.send(_vel_sp(unsigned, 1.0))
    wrong = MavEndpoint(s.scm_raw, SYS, SCM_COMP, key=bytes(32), clock=lambda: s.clock_t)
    wrong.send(_vel_sp(wrong, 1.0))
    s.scm_raw.send(b"\xfd\x09garbage-not-mavlink")
    s.step()
    assert [m for m in s.ap.recv() if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"] == []
    sec = s.gw.security()
    assert sec["rejected_unsigned"] == 1 and sec["rejected_bad_signature"] == 1 and sec["rejected_malformed"] >= 1


def test_fmu_parameters_are_served_read_only() -> None:
    s = Setup()
    s.scm.send(s.scm.mav.param_request_list_encode(SYS, FMU_COMPID))
    s.step()
    values = {m.param_id: m.param_value for m in s.scm_inbox() if m.get_type() == "PARAM_VALUE"}
    assert values["EPS_RPM"] == pytest.approx(FmuParams().EPS_RPM)
    assert values["TAU_MAX"] == pytest.approx(0.1) and len(values) == len(FmuParams().as_dict())
    s.scm.send(s.scm.mav.param_set_encode(SYS, FMU_COMPID, b"EPS_RPM", 9999.0, M.MAV_PARAM_TYPE_REAL32))
    s.step()
    inbox = s.scm_inbox()
    echo = next(m for m in inbox if m.get_type() == "PARAM_VALUE")
    assert echo.param_id == "EPS_RPM" and echo.param_value == pytest.approx(FmuParams().EPS_RPM)
    assert s.gw.params.EPS_RPM == FmuParams().EPS_RPM
    assert s.gw.counters["param_set_refused"] == 1
    # parameters of the autopilot itself pass through untouched
    assert len(s.to_ap(s.scm.mav.param_request_read_encode(SYS, 1, b"MPC_XY_VEL_MAX", -1))) == 1


def test_health_changes_are_announced_and_heartbeat_carries_state() -> None:
    s = Setup()
    s.view.vector = HealthVector(Sigma.NOMINAL, Sigma.DEGRADED, Sigma.NOMINAL)
    s.view.supervision = Supervision(envelope=True, v_safe=2.0, allocation=True, motor_mask=16)
    s.step()
    texts = [m.text for m in s.scm_inbox() if m.get_type() == "STATUSTEXT"]
    assert any(t.startswith("FMU H=NDN") and "HEX2QUAD" in t for t in texts)
    ap_texts = [m.text for m in s.ap.recv() if m.get_type() == "STATUSTEXT"]
    assert any("FMU H=NDN" in t for t in ap_texts)
    s.clock_t += 1.0
    s.step()
    hb = [m for m in s.scm_inbox() if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == FMU_COMPID]
    assert hb and hb[-1].system_status == M.MAV_STATE_CRITICAL and (hb[-1].custom_mode >> 4) & 0xF == 1
