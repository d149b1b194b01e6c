"""companion.scm_vehicle: the FMU link as the companion sees it, over real signed MAVLink (memory links)."""

from __future__ import annotations

import math
import os
from typing import Any

import pytest
from swarm_rig import Rig

from companion.dialect import load_dialect
from companion.scm import SwarmCoordinator
from companion.scm_vehicle import MAV_CMD_NAV_TAKEOFF, POSITION_ONLY, VELOCITY_ONLY
from sitl_core.clock import SimClock
from sitl_core.links import memory_pair
from sitl_core.mav import MavEndpoint

LINK_KEY = os.urandom(32)  # the agent's link key (companion <-> FMU gateway)


def _coordinator() -> tuple[SwarmCoordinator, MavEndpoint, list[dict[str, Any]], SimClock]:
    cfg = Rig(1).config
    clock = SimClock()
    a, b = memory_pair()
    fmu = MavEndpoint(a, 1, 191, key=LINK_KEY, clock=clock.unix)
    ap = MavEndpoint(b, cfg.ap_sysid(0), cfg.autopilot_compid, key=LINK_KEY, clock=clock.unix)  # the autopilot's end
    m, _ = memory_pair()
    mesh = MavEndpoint(m, 1, 191, dialect=load_dialect(), key=os.urandom(32), clock=clock.unix)
    events: list[dict[str, Any]] = []
    return SwarmCoordinator(0, cfg, mesh, fmu, health_fn=lambda now: None, on_event=events.append), ap, events, clock


def test_own_heartbeat_and_position_become_telemetry_in_the_swarm_frame() -> None:
    c, ap, events, clock = _coordinator()
    home = c._origin
    ap.send(ap.mav.heartbeat_encode(2, 12, 128 | 1, 6 << 16, 4))  # armed, PX4 OFFBOARD
    ap.send(ap.mav.global_position_int_encode(0, int(home.lat_deg * 1e7), int(home.lon_deg * 1e7),
                                              int((home.alt_amsl_m + 20.0) * 1000), 20_000, 150, -50, 0, 0))
    c._read_fmu(clock.advance(0.05))
    tm = c.telemetry
    assert tm.armed and tm.mode == "OFFBOARD" and tm.heartbeat_t == clock.now
    assert tm.pos is not None and math.hypot(tm.pos[0], tm.pos[1]) < 0.05 and tm.pos[2] == 20.0
    assert tm.vel == (1.5, -0.5, 0.0) and tm.home_amsl == home.alt_amsl_m
    assert [e["mode"] for e in events if e["event"] == "mode_change"] == ["OFFBOARD"]


def test_frames_from_another_system_are_not_own_telemetry() -> None:
    c, ap, events, clock = _coordinator()
    other = MavEndpoint(ap.link, 77, 1, key=LINK_KEY, clock=clock.unix)
    other.send(other.mav.heartbeat_encode(2, 12, 128, 0, 4))
    c._read_fmu(clock.advance(0.05))
    assert c.telemetry.heartbeat_t is None and not c.telemetry.armed and events == []


def test_commands_and_setpoints_go_to_the_autopilot_relative_to_home() -> None:
    c, ap, events, clock = _coordinator()
    c.telemetry.home, c.telemetry.home_amsl = (10.0, -5.0), 500.0
    c._command("takeoff", 20.0)
    c._send_setpoint(1.0, (30.0, 5.0, 20.0))
    c._send_velocity(1.1, (1.0, 0.0, -0.5))
    got = ap.recv()
    assert [m.get_type() for m in got] == ["COMMAND_LONG", "SET_POSITION_TARGET_LOCAL_NED",
                                            "SET_POSITION_TARGET_LOCAL_NED"]
    cmd, pos, vel = got
    assert cmd.command == MAV_CMD_NAV_TAKEOFF and cmd.param7 == 520.0 and cmd.target_system == c.config.ap_sysid(0)
    assert pos.type_mask == POSITION_ONLY and (pos.x, pos.y, pos.z) == (20.0, 10.0, -20.0)
    assert vel.type_mask == VELOCITY_ONLY and (vel.vx, vel.vy, vel.vz) == (1.0, 0.0, -0.5)
    assert c.stats.commands_sent == 1 and c.stats.setpoints_sent == 2
    assert [e["command"] for e in events if e["event"] == "command"] == ["takeoff"]


def test_a_refused_command_is_counted_and_said() -> None:
    c, ap, events, clock = _coordinator()
    ap.send(ap.mav.command_ack_encode(MAV_CMD_NAV_TAKEOFF, 1))  # TEMPORARILY_REJECTED
    c._read_fmu(clock.advance(0.05))
    assert c.stats.commands_refused == 1
    assert any(e["event"] == "rejection" and e["link"] == "fmu" for e in events)


def test_an_unknown_fsm_command_is_refused() -> None:
    c, _, _, _ = _coordinator()
    with pytest.raises(ValueError, match="loop"):
        c._command("loop", None)
    assert c.stats.commands_sent == 0
