"""In-process harness for the autopilot shim: a real Vehicle, the Autopilot, and a pymavlink client
endpoint on the other end of a MemoryLink, all on one simulated clock (no sockets, deterministic)."""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from sim_bridge.autopilot import Autopilot
from sim_bridge.vehicle import Vehicle
from sitl_core.links import memory_pair
from sitl_core.mav import MavEndpoint

M = mavlink2
GCS_SYS, GCS_COMP = 255, 190
NAN = math.nan


class Harness:
    def __init__(self, sysid: int = 1, params: dict[str, float] | None = None, key: bytes | None = None) -> None:
        self.sysid = sysid
        self.now = 0.0
        self.vehicle = Vehicle(sysid=sysid, params=params)
        a, b = memory_pair()
        clock = (lambda: 1_800_000_000.0 + self.now) if key else None
        self.ep = MavEndpoint(a, sysid, 1, key=key, clock=clock)
        self.client = MavEndpoint(b, GCS_SYS, GCS_COMP, key=key, clock=clock)
        self.wire = b  # the client's raw link end, for hand-made frames
        self.ap = Autopilot(self.vehicle, sysid, [self.ep])
        self.inbox: list[Any] = []

    @property
    def mav(self) -> Any:
        return self.client.mav

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.vehicle.step()
            self.now += self.vehicle.dt
            self.ap.poll(self.now)
            self.inbox.extend(self.client.recv())

    def run(self, seconds: float, until: Callable[[], bool] | None = None) -> bool:
        """Step for up to `seconds` of simulated time; True as soon as `until()` holds."""
        for _ in range(int(round(seconds / self.vehicle.dt))):
            self.step()
            if until is not None and until():
                return True
        return until is None

    def send(self, msg: Any) -> None:
        self.client.send(msg)

    def take(self, mtype: str) -> list[Any]:
        """Remove and return received messages of one type."""
        hit = [m for m in self.inbox if m.get_type() == mtype]
        self.inbox = [m for m in self.inbox if m.get_type() != mtype]
        return hit

    def wait(self, mtype: str, pred: Callable[[Any], bool] = lambda m: True, seconds: float = 2.0) -> Any:
        found: list[Any] = []

        def hit() -> bool:
            for m in self.take(mtype):
                if pred(m):
                    found.append(m)
            return bool(found)

        if not hit():
            self.run(seconds, hit)
        return found[0] if found else None

    def command(self, command: int, *params: float, target: int | None = None, seconds: float = 1.0) -> Any:
        """COMMAND_LONG; returns its COMMAND_ACK (or None)."""
        ps = list(params) + [0.0] * (7 - len(params))
        self.send(self.mav.command_long_encode(self.sysid if target is None else target, 1, command, 0, *ps))
        return self.wait("COMMAND_ACK", lambda m: m.command == command, seconds)

    def command_int(self, command: int, frame: int, params: tuple[float, float, float, float], x: int, y: int,
                    z: float) -> Any:
        self.send(self.mav.command_int_encode(self.sysid, 1, frame, command, 0, 0, *params, x, y, z))
        return self.wait("COMMAND_ACK", lambda m: m.command == command)

    def set_param(self, name: str, value: float, int32: bool = False) -> Any:
        raw = struct.unpack("<f", struct.pack("<i", int(value)))[0] if int32 else value
        ptype = M.MAV_PARAM_TYPE_INT32 if int32 else M.MAV_PARAM_TYPE_REAL32
        self.send(self.mav.param_set_encode(self.sysid, 1, name.encode(), raw, ptype))
        return self.wait("PARAM_VALUE", lambda m: m.param_id == name)

    def texts(self) -> list[str]:
        return [m.text for m in self.take("STATUSTEXT")]

    def alt(self) -> float:
        return -self.vehicle.state.pos_ned[2]

    def fly_to(self, alt: float = 10.0) -> None:
        """Arm and take off to `alt`, then settle; asserts it got there."""
        assert self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
        ack = self.command(M.MAV_CMD_NAV_TAKEOFF, NAN, NAN, NAN, NAN, NAN, NAN,
                           self.vehicle.home.alt_amsl_m + alt)
        assert ack.result == M.MAV_RESULT_ACCEPTED
        assert self.run(30.0, lambda: self.vehicle.state.mode.name == "AUTO_LOITER" and abs(self.alt() - alt) < 0.5)
        self.run(2.0)
        self.inbox.clear()
