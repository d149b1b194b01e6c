"""TEST-ONLY kinematic stand-in for autopilot + FMU gateway, for logic tests of the coordination layer.

It speaks real MAVLink 2 (signed, over a sitl_core MemoryLink) like the FMU gateway's companion-side
port would: HEARTBEAT with PX4 custom modes, GLOBAL_POSITION_INT, HOME_POSITION, EXTENDED_SYS_STATE,
SYS_STATUS, COMMAND_ACK; it obeys arm/takeoff/DO_SET_MODE/land and position setpoints by moving a point
at a fixed speed. No physics: the lead's world tests fly real JSBSim vehicles through the real FMU.
"""

from __future__ import annotations

import math
from typing import Any

from sim_bridge.api import FlightMode, GeoPoint
from sitl_core.links import Link
from sitl_core.mav import MavEndpoint
from swarm_proto.geo import ned_to_geo


class KinematicAutopilot:
    def __init__(self, sysid: int, home: tuple[float, float], origin: GeoPoint, link: Link, key: bytes,
                 clock: Any, speed: float = 8.0, climb: float = 4.0) -> None:
        self.ep = MavEndpoint(link, sysid, 1, key=key, clock=clock)
        self.sysid = sysid
        self.home = home
        self.origin = origin
        self.n, self.e, self.alt = home[0], home[1], 0.0
        self.target: tuple[float, float, float] | None = None
        self.armed = False
        self.mode = FlightMode.AUTO_LOITER
        self.speed, self.climb = speed, climb
        self.setpoint_seen = False
        self.next_pub = 0.0
        self.battery = 1.0
        self.vel = (0.0, 0.0)
        self.offboard_refused = 0

    def _ack(self, cmd: int, result: int, sys: int, comp: int) -> None:
        self.ep.send(self.ep.mav.command_ack_encode(cmd, result, 0, 0, sys, comp))

    def _command(self, m: Any) -> None:
        c = m.command
        if c == 400:
            self.armed = m.param1 == 1.0
            res = 0
        elif c == 22 and self.armed:
            alt = 5.0 if math.isnan(m.param7) else m.param7 - self.origin.alt_amsl_m
            self.mode, self.target, res = FlightMode.AUTO_TAKEOFF, (self.n, self.e, alt), 0
        elif c == 176:
            want = FlightMode.from_main_sub(int(m.param2), int(m.param3))
            if want == FlightMode.OFFBOARD and not self.setpoint_seen:
                res = 1
                self.offboard_refused += 1
            else:
                self.mode, res = want or self.mode, 0
        elif c == 21:
            self.mode, res = FlightMode.AUTO_LAND, 0
        else:
            res = 3
        self._ack(c, res, m.get_srcSystem(), m.get_srcComponent())

    def step(self, now: float, dt: float) -> None:
        for m in self.ep.recv():
            t = m.get_type()
            if t == "COMMAND_LONG" and m.target_system == self.sysid:
                self._command(m)
            elif t == "SET_POSITION_TARGET_LOCAL_NED" and m.target_system == self.sysid:
                self.setpoint_seen = True
                if self.mode == FlightMode.OFFBOARD:
                    self.target = (m.x + self.home[0], m.y + self.home[1], -m.z)
        self._move(dt)
        if now >= self.next_pub:
            self.next_pub = now + 0.1
            self._publish(now)

    def _move(self, dt: float) -> None:
        if self.mode == FlightMode.AUTO_LAND:
            self.target = (self.n, self.e, 0.0)
        if self.target is None or not self.armed:
            return
        tn, te, ta = self.target
        d = math.dist((self.n, self.e), (tn, te))
        step = min(d, self.speed * dt)
        self.vel = (0.0, 0.0)
        if d > 1e-9:
            self.vel = ((tn - self.n) / d * step / dt, (te - self.e) / d * step / dt)
            self.n += (tn - self.n) / d * step
            self.e += (te - self.e) / d * step
        self.alt += max(-self.climb * dt, min(self.climb * dt, ta - self.alt))
        if self.mode == FlightMode.AUTO_TAKEOFF and abs(self.alt - ta) < 0.3:
            self.mode = FlightMode.AUTO_LOITER
        if self.mode == FlightMode.AUTO_LAND and self.alt <= 0.05:
            self.alt, self.armed = 0.0, False

    def _publish(self, now: float) -> None:
        mav = self.ep.mav
        main, sub = self.mode.value
        base = 1 | (128 if self.armed else 0)
        self.ep.send(mav.heartbeat_encode(13, 12, base, (main << 16) | (sub << 24), 4))
        g = ned_to_geo(self.origin, self.n, self.e, -self.alt)
        self.ep.send(mav.global_position_int_encode(int(now * 1000), int(g.lat_deg * 1e7), int(g.lon_deg * 1e7),
                                                    int(g.alt_amsl_m * 1000), int(self.alt * 1000),
                                                    int(self.vel[0] * 100), int(self.vel[1] * 100), 0, 0))
        h = ned_to_geo(self.origin, self.home[0], self.home[1], 0.0)
        self.ep.send(mav.home_position_encode(int(h.lat_deg * 1e7), int(h.lon_deg * 1e7), int(h.alt_amsl_m * 1000),
                                              0, 0, 0, [1, 0, 0, 0], 0, 0, 0))
        self.ep.send(mav.extended_sys_state_encode(0, 1 if self.alt < 0.1 and not self.armed else 2))
        self.ep.send(mav.sys_status_encode(0, 0, 0, 0, 0, 0, int(self.battery * 100), 0, 0, 0, 0, 0, 0))
