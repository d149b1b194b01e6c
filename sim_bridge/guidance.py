"""Flight-mode logic of the PX4-like autopilot: turns modes, missions and offboard setpoints into
position/velocity setpoints for `sim_bridge.control.FlightController`.

Runs at 50 Hz from `Vehicle.step()`. Behaviour follows PX4 where a client can see it: takeoff climbs
at MPC_TKO_SPEED then holds (AUTO_LOITER); RTL climbs to the return altitude, flies home and lands;
land descends at MPC_Z_VEL_MAX_DN then MPC_LAND_SPEED below MPC_LAND_ALT1; the vehicle disarms
COM_DISARM_LAND after touchdown; OFFBOARD needs a live setpoint stream and falls back to hold when it
stops for COM_OF_LOSS_T.
"""

from __future__ import annotations

import math
from typing import Protocol

from sim_bridge.api import CommandRefused, FlightMode, MissionItem, VehicleState
from sim_bridge.control import FlightController
from sim_bridge.fdm import HexaFdm
from sim_bridge.flight_fence import action_of, breach, respond

CMD_WAYPOINT = 16
CMD_LOITER_UNLIM = 17
CMD_LOITER_TIME = 19
CMD_RTL = 20
CMD_LAND = 21
CMD_TAKEOFF = 22
NAV_COMMANDS = frozenset({CMD_WAYPOINT, CMD_LOITER_UNLIM, CMD_LOITER_TIME, CMD_RTL, CMD_LAND, CMD_TAKEOFF})
# MAV_CMD ids from 80 up (CONDITION_*, DO_*) are accepted in a mission and stepped over.
FIRST_NON_NAV_CMD = 80
ALT_ACCEPT_M = 0.8  # vertical acceptance for waypoints and takeoff
BRAKE_TIME_S = 0.6  # hold point = position + velocity * this (PX4 brakes to a stop, not back)


class GuidedVehicle(Protocol):
    """What guidance reads and drives of its vehicle (`sim_bridge.vehicle.Vehicle` is one)."""

    ctrl: FlightController
    fdm: HexaFdm
    dt: float
    guidance_div: int
    _state: VehicleState | None  # cached state, dropped (None) when guidance changes it

    @property
    def t(self) -> float: ...

    @property
    def landed(self) -> bool: ...

    @property
    def armed(self) -> bool: ...

    @property
    def mode(self) -> FlightMode: ...

    def param(self, name: str) -> float: ...

    def est_position(self) -> tuple[float, float, float]: ...

    def message(self, severity: int, text: str) -> None: ...

    def _set_mode(self, mode: FlightMode) -> None: ...

    def takeoff(self, alt_rel_m: float | None = None) -> None: ...

    def land(self) -> None: ...

    def return_to_launch(self, alt_rel_m: float | None = None) -> None: ...

    def disarm(self, force: bool = False) -> None: ...


class Guidance:
    def __init__(self, vehicle: GuidedVehicle) -> None:
        self.v = vehicle
        self.c = vehicle.ctrl
        self.dt = vehicle.dt * vehicle.guidance_div  # called every guidance_div physics steps
        self.mission: list[MissionItem] = []
        self._cur = 0
        self.mission_reached = -1
        self.mission_finished = False
        self._phase = ""  # sub-state of TAKEOFF/MISSION/RTL/LAND
        self._phase_t = 0.0
        self._rtl_alt = 0.0
        self._sp_kind = ""  # offboard: "pos" | "vel"
        self._sp_t = -1e9
        self._sp = (0.0, 0.0, 0.0, None)  # type: tuple[float, float, float, float | None]
        self._idle = True
        self._has_flown = False
        self._idle_time = 0.0
        self._gf_breached = False  # the flight core's geofence verdict at the last step (GF_*)
        self._hold_here(on_ground=True)

    @property
    def mission_current(self) -> int:
        """MissionItem.seq of the item being flown (the shim's seqs may have gaps for DO_* items)."""
        return self.mission[self._cur].seq if self.mission else 0

    # --------------------------------------------------------------- per-step (cheap) queries
    def ground_idle(self) -> bool:
        """True while the motors should just idle on the ground (landed, nothing asks to climb)."""
        return self._idle

    # --------------------------------------------------------------------------- setpoints
    def _pos_target(self, n: float, e: float, d: float, yaw: float | None = None) -> None:
        c = self.c
        c.xy_pos = c.z_pos = True
        c.sp_n, c.sp_e, c.sp_d = n, e, d
        c.sp_vn = c.sp_ve = c.sp_vd = 0.0
        if yaw is not None:
            c.sp_yaw = yaw
        elif c.sp_yaw_rate is not None:
            c.sp_yaw = self.v.fdm.psi  # leaving a yaw-rate setpoint: keep the heading reached
        c.sp_yaw_rate = None

    def _hold_here(self, on_ground: bool = False) -> None:
        f = self.v.fdm
        n, e, d = self.v.est_position()
        if not on_ground:
            n += f.vn * BRAKE_TIME_S
            e += f.ve * BRAKE_TIME_S
        self._pos_target(n, e, d if not on_ground else 0.0, f.psi)

    def _enter(self, mode: FlightMode, phase: str = "") -> None:
        self._phase = phase
        self._phase_t = self.v.t
        self.v._set_mode(mode)

    # ------------------------------------------------------------------------------- commands
    def set_mode(self, mode: FlightMode) -> None:
        v = self.v
        if mode is FlightMode.AUTO_LOITER:
            self._enter(mode)
            self._hold_here(on_ground=v.landed)
        elif mode is FlightMode.AUTO_TAKEOFF:
            v.takeoff(None)
        elif mode is FlightMode.AUTO_LAND:
            v.land()
        elif mode is FlightMode.AUTO_RTL:
            v.return_to_launch(None)
        elif mode is FlightMode.AUTO_MISSION:
            if not self.mission:
                raise CommandRefused("Mission denied: no mission uploaded")
            if self.mission_finished:
                self._cur = 0
                self.mission_reached = -1
                self.mission_finished = False
            self._enter(mode, "start")
        elif mode is FlightMode.OFFBOARD:
            if v.t - self._sp_t > v.param("COM_OF_LOSS_T"):
                raise CommandRefused("Offboard denied: no setpoints received")
            self._enter(mode)
            self._apply_offboard()
        else:
            raise CommandRefused(f"Mode {mode.name} not available (no RC, PX4 offboard/auto only)", temporarily=False)
        self._update_idle()

    def takeoff(self, alt: float) -> None:
        n, e, _ = self.v.est_position()
        self._enter(FlightMode.AUTO_TAKEOFF)
        self._pos_target(n, e, -alt, self.v.fdm.psi)
        self._update_idle()

    def land(self) -> None:
        self._enter(FlightMode.AUTO_LAND, "descend")
        self._hold_here(on_ground=self.v.landed)
        self._land_setpoint()
        self._update_idle()

    def rtl(self, alt: float) -> None:
        _, _, d = self.v.est_position()
        self._rtl_alt = max(alt, -d)
        self._enter(FlightMode.AUTO_RTL, "climb")
        self._hold_here(on_ground=self.v.landed)
        if not self.v.landed:
            self.c.sp_d = -self._rtl_alt
        self._update_idle()

    def reposition(self, n: float, e: float, d: float, yaw: float | None) -> None:
        self._enter(FlightMode.AUTO_LOITER)
        self._pos_target(n, e, d, yaw)

    def offboard_position(self, n: float, e: float, d: float, yaw: float | None) -> None:
        self._sp_kind, self._sp, self._sp_t = "pos", (n, e, d, yaw), self.v.t
        if self.v.mode is FlightMode.OFFBOARD:
            self._apply_offboard()

    def offboard_velocity(self, vn: float, ve: float, vd: float, yaw_rate: float | None) -> None:
        self._sp_kind, self._sp, self._sp_t = "vel", (vn, ve, vd, yaw_rate), self.v.t
        if self.v.mode is FlightMode.OFFBOARD:
            self._apply_offboard()

    def _apply_offboard(self) -> None:
        a, b, cc, y = self._sp
        c = self.c
        if self._sp_kind == "pos":
            self._pos_target(a, b, cc, y)
        else:
            if y is None and c.sp_yaw_rate is not None:
                c.sp_yaw = self.v.fdm.psi  # a yaw-rate stream ended: hold the heading reached
            c.xy_pos = c.z_pos = False
            c.sp_vn, c.sp_ve, c.sp_vd = a, b, cc
            c.sp_yaw_rate = y
        self._update_idle()

    def set_mission(self, items: list[MissionItem]) -> None:
        """Replace the mission (an empty list clears it). Seqs must increase; gaps are allowed."""
        last = -1
        for i, it in enumerate(items):
            if not isinstance(it.seq, int) or it.seq <= last:
                raise ValueError(f"mission item {i} has seq {it.seq!r}: seqs must increase")
            last = it.seq
            if it.command not in NAV_COMMANDS and it.command < FIRST_NON_NAV_CMD:
                raise ValueError(f"mission item {it.seq}: unsupported command {it.command}")
            vals = (it.north_m, it.east_m, it.alt_rel_m, it.hold_s, it.acceptance_m)
            if not all(isinstance(x, int | float) and math.isfinite(x) for x in vals):
                raise ValueError(f"mission item {it.seq}: non-finite field")
            if math.hypot(it.north_m, it.east_m) > 20000.0 or not -10.0 <= it.alt_rel_m <= 500.0:
                raise ValueError(f"mission item {it.seq}: position out of range")
            if it.hold_s < 0.0 or it.hold_s > 3600.0 or it.acceptance_m < 0.0:
                raise ValueError(f"mission item {it.seq}: hold_s or acceptance_m out of range")
        self.mission = list(items)
        self._cur = 0
        self.mission_reached = -1
        self.mission_finished = False
        if self.v.mode is FlightMode.AUTO_MISSION:
            if self.mission:
                self._phase = "start"
            else:  # mission cleared while flying it: hold, as PX4 does
                self._enter(FlightMode.AUTO_LOITER)
                self._hold_here(on_ground=self.v.landed)
        self.v._state = None

    def set_mission_current(self, seq: int) -> None:
        """Continue from the item with MissionItem.seq `seq` (or the first item after it)."""
        if not isinstance(seq, int) or not self.mission or not 0 <= seq <= self.mission[-1].seq:
            top = self.mission[-1].seq if self.mission else -1
            raise ValueError(f"mission item {seq!r} does not exist (seqs 0..{top})")
        self._cur = next(i for i, it in enumerate(self.mission) if it.seq >= seq)
        self.mission_finished = False
        if self.v.mode is FlightMode.AUTO_MISSION:
            self._phase = "start" if self.v.landed else "item"
            if not self.v.landed:
                self._start_item()
        self.v._state = None

    # --------------------------------------------------------------------------- events
    def on_arm(self) -> None:
        self._has_flown = False
        self._idle_time = 0.0
        if self.v.mode is FlightMode.AUTO_MISSION:
            self._phase = "start"
        self._update_idle()

    def on_takeoff(self) -> None:
        self._has_flown = True

    def on_touchdown(self) -> None:
        self._idle_time = 0.0
        if self.v.mode is FlightMode.AUTO_MISSION and self._phase == "land":
            self.mission_reached = self.mission[self._cur].seq
            self.mission_finished = True
        self._hold_here(on_ground=True)
        self._update_idle()

    # ------------------------------------------------------------------------------- update
    def _update_idle(self) -> None:
        c = self.c
        if not self.v.landed:
            self._idle = False
            return
        climb = (c.z_pos and c.sp_d < -0.3) or (not c.z_pos and c.sp_vd < -0.1)
        self._idle = not climb

    def update(self) -> None:
        v = self.v
        mode = v.mode
        if mode is FlightMode.AUTO_TAKEOFF:
            _, _, d = v.est_position()
            if not v.landed and abs(d - self.c.sp_d) < ALT_ACCEPT_M:
                self._enter(FlightMode.AUTO_LOITER)
                v.message(6, "Takeoff complete")
        elif mode is FlightMode.AUTO_MISSION:
            self._mission_update()
        elif mode is FlightMode.AUTO_RTL:
            self._rtl_update()
        elif mode is FlightMode.AUTO_LAND:
            self._land_setpoint()
        elif mode is FlightMode.OFFBOARD and v.t - self._sp_t > v.param("COM_OF_LOSS_T"):
            self._enter(FlightMode.AUTO_LOITER)
            self._hold_here(on_ground=v.landed)
            v.message(4, "Offboard setpoints lost: holding position")
        self._geofence()
        self._update_idle()
        self._auto_disarm()

    def _geofence(self) -> None:
        """PX4's GF_MAX_HOR_DIST / GF_MAX_VER_DIST / GF_ACTION on the own estimate (`sim_bridge.flight_fence`)."""
        v = self.v
        if not v.armed or v.landed:
            self._gf_breached = False
            return
        n, e, d = v.est_position()
        why = breach(n, e, -d, v.param("GF_MAX_HOR_DIST"), v.param("GF_MAX_VER_DIST"))
        r = respond(why, self._gf_breached, action_of(v.param("GF_ACTION")), v.mode, v.param("CBRK_FLIGHTTERM"))
        self._gf_breached = why is not None
        for text in r.texts:
            v.message(2, text)
        if r.terminate:
            v.disarm(force=True)
        elif r.mode is FlightMode.AUTO_LOITER:
            self.set_mode(FlightMode.AUTO_LOITER)
        elif r.mode is FlightMode.AUTO_RTL:
            ver = v.param("GF_MAX_VER_DIST")  # the return never climbs through the vertical fence
            v.return_to_launch(min(v.param("RTL_RETURN_ALT"), ver) if ver > 0.0 else None)
        elif r.mode is FlightMode.AUTO_LAND:
            v.land()

    def _auto_disarm(self) -> None:
        v = self.v
        if not (v.armed and v.landed and self._idle):
            self._idle_time = 0.0
            return
        self._idle_time += self.dt
        limit = v.param("COM_DISARM_LAND") if self._has_flown else v.param("COM_DISARM_PRFLT")
        if (self._has_flown or limit > 0.0) and self._idle_time >= limit:
            v.message(6, "Landed: auto-disarm" if self._has_flown else "No takeoff: auto-disarm")
            v.disarm()

    def _land_setpoint(self) -> None:
        """Hold horizontally, descend fast high up and slowly near the ground."""
        c = self.c
        _, _, d = self.v.est_position()
        c.z_pos = False
        high = -d > self.v.param("MPC_LAND_ALT1")
        c.sp_vd = self.v.param("MPC_Z_VEL_MAX_DN") if high else self.v.param("MPC_LAND_SPEED")

    def _rtl_update(self) -> None:
        v, c = self.v, self.c
        n, e, d = v.est_position()
        if v.landed:
            return
        if self._phase == "climb" and d <= -self._rtl_alt + ALT_ACCEPT_M:
            self._phase = "return"
            self._pos_target(0.0, 0.0, -self._rtl_alt, c.sp_yaw)
            v.message(6, "RTL: returning home")
        elif self._phase == "return" and math.hypot(n, e) < 1.0:
            self._phase = "land"
            self._pos_target(0.0, 0.0, d, c.sp_yaw)
            v.message(6, "RTL: landing")
        if self._phase == "land":
            self._land_setpoint()

    def _mission_update(self) -> None:
        v, c = self.v, self.c
        if not v.armed or self.mission_finished:
            return
        n, e, d = v.est_position()
        if self._phase == "start":
            if v.landed:
                first = self.mission[self._cur]
                alt = first.alt_rel_m if first.command == CMD_TAKEOFF else v.param("MIS_TAKEOFF_ALT")
                self._pos_target(n, e, -max(alt, 1.0), v.fdm.psi)
                self._phase = "takeoff"
            else:
                self._start_item()
            return
        if self._phase == "takeoff":
            if not v.landed and abs(d - c.sp_d) < ALT_ACCEPT_M:
                if self.mission[self._cur].command == CMD_TAKEOFF:
                    self._item_reached()
                else:
                    self._start_item()
            return
        item = self.mission[self._cur]
        if self._phase == "item":
            dist = math.hypot(c.sp_n - n, c.sp_e - e)
            acc = item.acceptance_m if item.acceptance_m > 0.0 else v.param("NAV_ACC_RAD")
            if dist < acc and abs(c.sp_d - d) < ALT_ACCEPT_M:
                if item.command == CMD_LAND:
                    self._phase = "land"
                    self._pos_target(item.north_m, item.east_m, d, c.sp_yaw)
                elif item.command == CMD_LOITER_UNLIM:
                    self._phase = "loiter"
                    self.mission_reached = item.seq
                else:
                    self._phase = "hold"
                    self._phase_t = v.t
        elif self._phase == "hold" and v.t - self._phase_t >= item.hold_s:
            self._item_reached()
        elif self._phase == "land":
            self._land_setpoint()

    def _start_item(self) -> None:
        """Begin flying mission item `mission_current` (skipping non-navigation items)."""
        v = self.v
        while self._cur < len(self.mission):
            item = self.mission[self._cur]
            if item.command < FIRST_NON_NAV_CMD:
                break
            self.mission_reached = item.seq
            self._cur += 1
        if self._cur >= len(self.mission):
            self._finish()
            return
        item = self.mission[self._cur]
        n, e, d = v.est_position()
        if item.command == CMD_RTL:
            self.mission_reached = item.seq
            self.rtl(v.param("RTL_RETURN_ALT"))
            return
        if item.command == CMD_TAKEOFF:
            self._pos_target(n, e, -item.alt_rel_m)
            self._phase = "takeoff"
            return
        alt_d = d if item.command == CMD_LAND else -item.alt_rel_m
        self._pos_target(item.north_m, item.east_m, alt_d)
        self._phase = "item"

    def _item_reached(self) -> None:
        self.mission_reached = self.mission[self._cur].seq
        self.v.message(6, f"Mission item {self.mission_reached} reached")
        if self._cur + 1 >= len(self.mission):
            self._finish()
        else:
            self._cur += 1
            self._start_item()

    def _finish(self) -> None:
        self._cur = len(self.mission) - 1
        self.mission_finished = True
        self._phase = "done"
        self.v.message(6, "Mission finished: holding")
        self._hold_here(on_ground=self.v.landed)
