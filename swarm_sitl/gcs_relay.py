"""GCS relay of the real-time launcher: every vehicle's GCS link passes through here on its way to 14550.

    vehicle i  --udpout-->  127.0.0.1:<relay port i>  [relay]  --from one upstream port-->  127.0.0.1:14550 (QGC)
    every vehicle <-- each GCS datagram, to all vehicles --    <-- replies to that port --

Why a relay and not the vehicles sending to 14550 directly: the launcher needs ground truth from every
vehicle (position for trajectory/separation/geofence, attitude for `max_tilt_deg`, crash, mode,
battery) without a second telemetry stream per vehicle, and it needs a MAVLink path to each vehicle to
inject faults (MAV_CMD_INJECT_FAILURE) that stays free for MAVSDK (which owns the API port 14540+i).
The relay forwards raw datagrams both ways without touching them (a GCS sees exactly what PX4 SITL
would send) and parses a copy of the vehicle-to-GCS traffic for the launcher. Upstream it uses one
socket for all vehicles, like mavlink-router: a GCS sees one peer carrying sysids 1..N, and whatever it
sends is passed to every vehicle, which filters on target_system. So a GCS that answers only the last
address it heard from (pymavlink, MAVProxy) still reaches every vehicle.

Containers and network namespaces (swarm_sitl.compose_world): `bind_host` is where the vehicle-side
sockets bind (0.0.0.0 when the vehicles are in other namespaces), and with `listen` the GCS side binds
that address and learns its ground stations from what they send (a published container port: the GCS
sends first), at most `MAX_GCS_PEERS`, the oldest forgotten first.

Bounded: each `poll()` drains at most `MAX_DRAIN` datagrams per socket.
"""

from __future__ import annotations

import math
import select
import socket
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from sim_bridge.api import FlightMode

MAX_DRAIN = 256
MAX_GCS_PEERS = 64  # listening GCS side: a flood of spoofed sources cannot grow memory
LAUNCHER_SYSID = 250  # not 255 (QGC/MAVProxy) nor 245 (MAVSDK): replies to the launcher are told apart
LAUNCHER_COMPID = mavlink2.MAV_COMP_ID_MISSIONPLANNER
MODE_NAMES = {m.custom_mode: m.name for m in FlightMode}


@dataclass
class Telemetry:
    """The launcher's view of one vehicle, from its GCS stream."""

    heard_wall: float | None = None  # monotonic time of the last datagram
    mode: str = "—"
    armed: bool = False
    emergency: bool = False  # HEARTBEAT system_status EMERGENCY: crashed or flight control failed
    roll: float = 0.0
    pitch: float = 0.0
    ned: tuple[float, float, float] | None = None  # local frame of the vehicle (from its home)
    vel_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m/s, with `ned` (LOCAL_POSITION_NED)
    ned_t: float | None = None  # the vehicle's time of `ned` (time_boot_ms, simulated s): its age
    yaw: float = 0.0
    landed: bool = True
    battery_soc: float = 1.0
    texts: list[str] = field(default_factory=list)  # last STATUSTEXTs
    failure_injection_enabled: bool = False
    acks: dict[int, int] = field(default_factory=dict)  # command -> last result addressed to the launcher
    datagrams: int = 0


def _int32_as_float(v: int) -> float:
    """PX4 carries INT32 parameters bytewise in PARAM_SET's float."""
    return float(struct.unpack("<f", struct.pack("<i", v))[0])


def failure_enable_msg(mav: Any, sysid: int) -> Any:
    """PARAM_SET SYS_FAILURE_EN = 1 (INT32), which gates MAV_CMD_INJECT_FAILURE as in PX4."""
    return mav.param_set_encode(sysid, 1, b"SYS_FAILURE_EN", _int32_as_float(1), mavlink2.MAV_PARAM_TYPE_INT32)


def inject_failure_msg(mav: Any, sysid: int, unit: int, ftype: int, instance: int, extra: float) -> Any:
    """MAV_CMD_INJECT_FAILURE (420): unit, type, instance; param4 the magnitude (the shim's extension)."""
    return mav.command_long_encode(sysid, 1, mavlink2.MAV_CMD_INJECT_FAILURE, 0, unit, ftype, instance, extra, 0, 0, 0)


def note_reply(tm: Telemetry, m: Any) -> None:
    """What a vehicle answers the launcher's commands: SYS_FAILURE_EN's value and COMMAND_ACKs to sysid 250."""
    t = m.get_type()
    if t == "PARAM_VALUE" and str(m.param_id).rstrip("\x00") == "SYS_FAILURE_EN":
        tm.failure_injection_enabled = math.isclose(float(m.param_value), _int32_as_float(1)) or \
            float(m.param_value) == 1.0
    elif t == "COMMAND_ACK" and getattr(m, "target_system", LAUNCHER_SYSID) == LAUNCHER_SYSID:
        tm.acks[int(m.command)] = int(m.result)


class GcsRelay:
    def __init__(self, vehicle_ports: list[int], gcs_addr: tuple[str, int] | None,
                 on_attitude: Callable[[int, Telemetry], None] | None = None,
                 clock: Callable[[], float] | None = None, bind_host: str = "127.0.0.1",
                 listen: tuple[str, int] | None = None) -> None:
        import time

        self.clock = clock or time.monotonic
        self.gcs_addr = gcs_addr
        self.gcs_peers: dict[tuple[str, int], float] = {}  # learnt on a listening GCS side
        self._listening = listen is not None
        self.down: list[socket.socket] = []  # vehicle side, bound where vehicle i sends its GCS link
        self.up = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # GCS side, one port for all
        self.up.bind(listen or ("127.0.0.1", 0))  # default: an ephemeral port that sends to gcs_addr
        self.up.setblocking(False)
        self.vehicle_addr: list[tuple[str, int] | None] = [None] * len(vehicle_ports)
        self.telemetry = [Telemetry() for _ in vehicle_ports]
        self.on_attitude = on_attitude
        self._parsers: list[Any] = []
        for port in vehicle_ports:
            d = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            d.bind((bind_host, port))
            d.setblocking(False)
            self.down.append(d)
            p = mavlink2.MAVLink(None)
            p.robust_parsing = True
            self._parsers.append(p)
        self._owner = {d.fileno(): i for i, d in enumerate(self.down)}
        self._mav = mavlink2.MAVLink(None, srcSystem=LAUNCHER_SYSID, srcComponent=LAUNCHER_COMPID)
        self._mav.robust_parsing = True
        self.forwarded = {"to_gcs": 0, "to_vehicle": 0}

    # ------------------------------------------------------------------ forwarding
    def poll(self, timeout_s: float) -> None:
        ready, _, _ = select.select([*self.down, self.up], [], [], max(0.0, timeout_s))
        for s in ready:
            i = self._owner.get(s.fileno())
            for _ in range(MAX_DRAIN):
                try:
                    data, addr = s.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    continue  # ICMP port unreachable from an earlier send: nobody on 14550 yet
                if i is not None:
                    self.vehicle_addr[i] = (addr[0], addr[1])
                    for g in self._gcs_targets():
                        self._sendto(self.up, data, g, "to_gcs")
                    self._observe(i, data)
                else:  # from the GCS: to every vehicle heard so far (they filter on target_system)
                    if self._listening:
                        self._learn_gcs((addr[0], addr[1]))
                    for k, va in enumerate(self.vehicle_addr):
                        self._sendto(self.down[k], data, va, "to_vehicle")

    def _gcs_targets(self) -> list[tuple[str, int]]:
        return [*([self.gcs_addr] if self.gcs_addr is not None else []), *self.gcs_peers]

    def _learn_gcs(self, addr: tuple[str, int]) -> None:
        self.gcs_peers.pop(addr, None)
        self.gcs_peers[addr] = self.clock()
        while len(self.gcs_peers) > MAX_GCS_PEERS:
            self.gcs_peers.pop(next(iter(self.gcs_peers)))

    def _sendto(self, s: socket.socket, data: bytes, addr: tuple[str, int] | None, counter: str) -> None:
        if addr is None:
            return
        try:
            s.sendto(data, addr)
            self.forwarded[counter] += 1
        except OSError:
            pass  # no GCS listening: datagrams are dropped, as PX4's would be

    # ------------------------------------------------------------------ telemetry
    def _observe(self, i: int, data: bytes) -> None:
        tm = self.telemetry[i]
        tm.heard_wall = self.clock()
        tm.datagrams += 1
        try:
            msgs = self._parsers[i].parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - a bad frame is the GCS's problem, never the launcher's
            return
        for m in msgs:
            self._apply(i, tm, m)

    def _apply(self, i: int, tm: Telemetry, m: Any) -> None:
        t = m.get_type()
        if t == "ATTITUDE":
            tm.roll, tm.pitch, tm.yaw = float(m.roll), float(m.pitch), float(m.yaw)
            if self.on_attitude is not None:
                self.on_attitude(i, tm)
        elif t == "LOCAL_POSITION_NED":
            tm.ned = (float(m.x), float(m.y), float(m.z))
            tm.vel_ned, tm.ned_t = (float(m.vx), float(m.vy), float(m.vz)), m.time_boot_ms / 1000.0
        elif t == "HEARTBEAT" and m.get_srcComponent() == 1:
            tm.mode = MODE_NAMES.get(int(m.custom_mode), f"0x{int(m.custom_mode):x}")
            tm.armed = bool(m.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
            tm.emergency = int(m.system_status) == mavlink2.MAV_STATE_EMERGENCY
        elif t == "EXTENDED_SYS_STATE":
            tm.landed = int(m.landed_state) == mavlink2.MAV_LANDED_STATE_ON_GROUND
        elif t == "BATTERY_STATUS" and int(m.battery_remaining) >= 0:
            tm.battery_soc = int(m.battery_remaining) / 100.0
        elif t == "STATUSTEXT":
            tm.texts = (tm.texts + [str(m.text).rstrip("\x00")])[-5:]
        else:
            note_reply(tm, m)

    # ------------------------------------------------------------------ the launcher's own commands
    def send(self, i: int, msg: Any) -> bool:
        """Send a message to vehicle i from the launcher (sysid 250); False until the vehicle was heard."""
        addr = self.vehicle_addr[i]
        if addr is None:
            return False
        self._sendto(self.down[i], msg.pack(self._mav), addr, "to_vehicle")
        return True

    def enable_failure_injection(self, i: int, sysid: int) -> bool:
        return self.send(i, failure_enable_msg(self._mav, sysid))

    def inject_failure(self, i: int, sysid: int, unit: int, ftype: int, instance: int, extra: float) -> bool:
        self.telemetry[i].acks.pop(mavlink2.MAV_CMD_INJECT_FAILURE, None)
        return self.send(i, inject_failure_msg(self._mav, sysid, unit, ftype, instance, extra))

    def close(self) -> None:
        for s in [*self.down, self.up]:
            s.close()
