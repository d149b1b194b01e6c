"""The SwarmCoordinator's vehicle link: own telemetry in, commands and setpoints out, through the FMU.

The companion knows the vehicle only through MAVLink on its FMU link (HEARTBEAT, GLOBAL_POSITION_INT,
HOME_POSITION, SYS_STATUS, EXTENDED_SYS_STATE, COMMAND_ACK, STATUSTEXT in; COMMAND_LONG and
SET_POSITION_TARGET_LOCAL_NED out, to the autopilot's sysid). Planned setpoints pass the strategic
separation (companion.separation) and, when enabled, the reactive OD&CAS layer (companion.odcas).
"""

from __future__ import annotations

import math

from companion.odcas import Contact
from companion.scm_base import ScmBase
from companion.separation import deconflict
from swarm_proto.geo import GeoPoint, geo_to_ned
from swarm_proto.vehicle import FlightMode

MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_NAV_LAND = 21
MAV_CMD_DO_SET_MODE = 176
MAV_MODE_BASE = 129  # custom mode enabled | safety armed, as MAVSDK sends it
POSITION_ONLY = 0x0DF8  # SET_POSITION_TARGET type_mask: ignore velocity, acceleration, yaw, yaw rate
VELOCITY_ONLY = 0x0DC7  # ignore position, acceleration, yaw, yaw rate (the reactive layer's setpoints)
MAV_FRAME_LOCAL_NED = 1
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8


class ScmVehicle(ScmBase):
    """Own telemetry from the FMU link; arm/takeoff/offboard/land commands and the setpoint stream."""

    # ------------------------------------------------------------------ input
    def _read_fmu(self, now: float) -> None:
        if self.fmu is None:
            return
        tm = self.telemetry
        for m in self.fmu.recv():
            kind = m.get_type()
            if m.get_srcSystem() != self._ap:
                continue
            if kind == "HEARTBEAT" and m.get_srcComponent() == self.config.autopilot_compid:
                tm.heartbeat_t = now
                armed = bool(m.base_mode & 128)
                cm = int(m.custom_mode)
                fm = FlightMode.from_custom_mode(cm)
                mode = fm.name if fm else f"custom_{cm:#x}"
                if mode != tm.mode or armed != tm.armed:
                    self._emit("mode_change", mode=mode, armed=armed, previous=tm.mode)
                tm.mode, tm.armed = mode, armed
            elif kind == "GLOBAL_POSITION_INT":
                tm.geo = (m.lat / 1e7, m.lon / 1e7)
                n, e, _ = geo_to_ned(self._origin, GeoPoint(m.lat / 1e7, m.lon / 1e7, self._origin.alt_amsl_m))
                tm.pos = (n, e, m.relative_alt / 1000.0)
                tm.vel = (m.vx / 100.0, m.vy / 100.0, m.vz / 100.0)
                if tm.home_amsl is None:
                    tm.home_amsl = m.alt / 1000.0 - m.relative_alt / 1000.0
            elif kind == "HOME_POSITION":
                n, e, _ = geo_to_ned(self._origin, GeoPoint(m.latitude / 1e7, m.longitude / 1e7, self._origin.alt_amsl_m))
                tm.home = (n, e)
                tm.home_amsl = m.altitude / 1000.0
            elif kind == "SYS_STATUS" and m.battery_remaining >= 0:
                tm.battery = m.battery_remaining / 100.0
            elif kind == "EXTENDED_SYS_STATE":
                tm.landed_state = int(m.landed_state)
            elif kind == "COMMAND_ACK":
                tm.acks.append((int(m.command), int(m.result)))
                del tm.acks[:-16]
                if m.result not in (0, 5):  # ACCEPTED, IN_PROGRESS
                    self.stats.commands_refused += 1
                    self._emit("rejection", link="fmu", command=int(m.command), result=int(m.result))
            elif kind == "STATUSTEXT":
                self._emit("statustext", severity=int(m.severity), text=str(m.text).rstrip("\x00"))

    # ------------------------------------------------------------------ setpoints
    def sense(self, scan_t: float, contacts: list[Contact]) -> None:
        """The proximity sensor's newest picture (taken at `scan_t`): the reactive layer's only input."""
        self.odcas.sense(scan_t, contacts)

    def _setpoint_with_odcas(self, now: float, planned: tuple[float, float, float]) -> None:
        """Every step: the reactive layer looks at the picture and turns the (strategically separated)
        setpoint into a velocity within its speed envelope; a slow-down or an avoiding velocity goes out at
        once when it starts (τ_OD), then at the setpoint rate like the planner's setpoints."""
        sp = self._strategic(now, planned)
        pos = self.telemetry.pos
        assert pos is not None
        was = self.odcas.threat, self.odcas.slowed
        vel, events = self.odcas.step(now, pos, self.telemetry.vel, sp)
        for name, fields in events:
            self._emit(name, **fields)
        onset = (self.odcas.threat is not None and was[0] is None) or (self.odcas.slowed is not None and was[1] is None)
        if now >= self._next["setpoint"] or onset:
            self._next["setpoint"] = now + 1.0 / self.config.setpoint_rate_hz
            self._send_velocity(now, vel)

    def _strategic(self, now: float, sp: tuple[float, float, float]) -> tuple[float, float, float]:
        return self._separated(now, sp) if self.config.odcas.strategic else sp

    def _separated(self, now: float, sp: tuple[float, float, float]) -> tuple[float, float, float]:
        if self.telemetry.pos is None:
            return sp
        peers = [(p.agent, (p.pos[0], p.pos[1], -p.pos[2]), (p.vel[0], p.vel[1]))
                 for p in self.peers.values() if not p.lost and now - p.last_heard < 1.0 and -p.pos[2] > 1.0]
        vel = self.telemetry.vel
        out, yielded = deconflict(self.agent_id, self.telemetry.pos, sp, peers, vel=(vel[0], vel[1]))
        if yielded != self._yielding:
            if yielded is not None:
                self._emit("yield", peer=yielded)
            else:
                self._emit("yield_end", peer=self._yielding)
            self._yielding = yielded
        return out

    # ------------------------------------------------------------------ output
    def _command(self, cmd: str, takeoff_alt: float | None) -> None:
        if self.fmu is None:
            return
        nan = math.nan
        if cmd == "arm":
            args = (MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        elif cmd == "takeoff":
            amsl = nan
            if takeoff_alt is not None and self.telemetry.home_amsl is not None:
                amsl = self.telemetry.home_amsl + takeoff_alt
            args = (MAV_CMD_NAV_TAKEOFF, nan, 0.0, 0.0, nan, nan, nan, amsl)
        elif cmd == "offboard":
            args = (MAV_CMD_DO_SET_MODE, float(MAV_MODE_BASE), 6.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        elif cmd == "land":
            args = (MAV_CMD_NAV_LAND, 0.0, 0.0, 0.0, nan, nan, nan, nan)
        else:
            raise ValueError(f"unknown FSM command {cmd!r}")
        self.fmu.send(self.fmu.mav.command_long_encode(self._ap, self.config.autopilot_compid, args[0], 0, *args[1:]))
        self.stats.commands_sent += 1
        self._emit("command", command=cmd)

    def _send_setpoint(self, now: float, sp: tuple[float, float, float]) -> None:
        if self.fmu is None:
            return
        hn, he = self._home()
        self.fmu.send(self.fmu.mav.set_position_target_local_ned_encode(
            int(now * 1000) & 0xFFFFFFFF, self._ap, self.config.autopilot_compid, MAV_FRAME_LOCAL_NED, POSITION_ONLY,
            sp[0] - hn, sp[1] - he, -sp[2], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
        ))
        self.stats.setpoints_sent += 1

    def _send_velocity(self, now: float, v: tuple[float, float, float]) -> None:
        if self.fmu is None:
            return
        self.fmu.send(self.fmu.mav.set_position_target_local_ned_encode(
            int(now * 1000) & 0xFFFFFFFF, self._ap, self.config.autopilot_compid, MAV_FRAME_LOCAL_NED, VELOCITY_ONLY,
            0.0, 0.0, 0.0, v[0], v[1], v[2], 0.0, 0.0, 0.0, 0.0, 0.0,
        ))
        self.stats.setpoints_sent += 1
