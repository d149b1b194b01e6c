"""A PX4-personality MAVLink autopilot in front of a simulated vehicle.

`Autopilot(vehicle, sysid, endpoints)` speaks MAVLink 2 on any number of `MavEndpoint`s (GCS, MAVSDK
API link, the FMU gateway's internal link) and turns what it hears into `VehicleAPI` calls. The driver
calls `poll(now)` every physics step (or at a lower rate: see `rate_hz`); `now` is simulated seconds.
poll() receives and handles what is waiting, watches the vehicle (mission progress, crash, the
vehicle's own events as STATUSTEXT) and sends the streams due on each link. It never raises: a bad frame or field is
answered (COMMAND_ACK result, MISSION_ACK, STATUSTEXT) or counted, and the vehicle keeps flying.

Receiving is bounded per poll by frames, not datagrams: at most `rx_frames_per_poll` frames per link
(one 64 KB datagram holds ~1,500 COMMAND_LONGs), and, when `rx_budget_s` is set (the real-time
process sets it), by wall time too, checked every RX_CHUNK_FRAMES frames (the first chunk is always
taken). A datagram is cut at frame boundaries before it is parsed; what is
left over is dropped and counted: `stats["rx_dropped_frames"]` (exact without a time budget; with one,
the rest of a cut datagram is estimated rather than walked), `stats["rx_dropped_datagrams"]` (whole
datagrams left unread), per link `rejections["over_budget"]` (in the "dropped frames" STATUSTEXT).
So a flood costs a poll a bounded time and the vehicle keeps real time.

What is served, and how clients connect: docs/autopilot.md. Parameters: autopilot_params.py; missions:
autopilot_mission.py; commands: autopilot_commands.py; telemetry: autopilot_streams.py.
"""

from __future__ import annotations

import math
import struct
import time
from collections import Counter, deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from sim_bridge.api import FlightMode, GeoPoint, VehicleAPI
from sim_bridge.autopilot_commands import ACCEPTED, Cmd, Commands, Result
from sim_bridge.autopilot_mission import MissionServer
from sim_bridge.autopilot_params import ParamTable, decode_value
from sim_bridge.autopilot_streams import PROFILES, StreamSchedule, Telemetry
from sitl_core.mav import MavEndpoint, Rejection
from swarm_proto.geo import geo_to_ned

M = mavlink2
AUTOPILOT_VERSION = M.MAVLINK_MSG_ID_AUTOPILOT_VERSION
CAPABILITIES = (
    M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT | M.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
    | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)
PX4_VERSION = (1 << 24) | (14 << 16) | (0 << 8) | M.FIRMWARE_VERSION_TYPE_OFFICIAL  # reads as PX4 v1.14.0
PARAMS_PER_TICK = 20  # a full list is spread over tx ticks instead of one burst of datagrams
RX_FRAMES_PER_POLL = 32  # per link: well above a GCS's or the gateway's traffic, a bound on a flood's
RX_CHUNK_FRAMES = 8  # frames parsed at a time, so that a time budget is checked within a big datagram
TEXT_BURST, TEXT_PER_S = 10.0, 5.0  # STATUSTEXT budget per link, so a flood of bad input cannot flood back
WATCH_EVERY_TICKS = 5  # mission progress and vehicle events every 5th tx tick (10 Hz at 50 Hz)
FTP_HEADER = struct.Struct("<HBBBBBBI")  # seq, session, opcode, size, req_opcode, burst_complete, pad, offset
FTP_OP_OPEN_FILE_RO, FTP_OP_NAK = 4, 129
FTP_ERR_UNKNOWN_COMMAND, FTP_ERR_FILE_NOT_FOUND = 7, 10
_POS_IGNORE = 0b111
_VEL_IGNORE = 0b111000
_YAW_IGNORE, _YAW_RATE_IGNORE = 1024, 2048
INFO, WARNING, CRITICAL = M.MAV_SEVERITY_INFO, M.MAV_SEVERITY_WARNING, M.MAV_SEVERITY_CRITICAL


@dataclass
class AutopilotLink:
    """One endpoint with its stream schedule and pending replies."""

    ep: MavEndpoint
    name: str
    schedule: StreamSchedule
    profile: str = "gcs"
    param_queue: deque[str] = field(default_factory=deque)
    deferred: list[int] = field(default_factory=list)  # one-shot messages (REQUEST_MESSAGE) for the next tx
    text_tokens: float = TEXT_BURST
    rejections: Counter[str] = field(default_factory=Counter)
    rejections_reported: int = 0
    rx_last_poll: int = 0  # frames parsed from this link in the last poll (at most rx_frames_per_poll)


class Autopilot:
    """PX4-style MAVLink autopilot shim (see the module docstring).

    `profiles` parallels `endpoints`: "gcs" or "api" (PX4-like rates) or "fmu" (low rate, lockstep).
    `rate_hz` (None = every call) lets poll() skip calls, for a driver that calls it every physics step
    but wants the receive side slower; `tx_rate_hz` is the tick streams are sent on (the fastest a
    stream can be). `wall_speed` is simulated seconds per wall second (the process's --speed):
    timeouts that wait for a real client (mission item requests) are meant in wall time and scale
    with it. `epoch_unix` is the Unix time of now=0 (SYSTEM_TIME). `rx_frames_per_poll` and `rx_budget_s`
    (wall seconds per poll for all links, None = no time bound: lockstep stays deterministic) bound receiving.
    """

    def __init__(
        self,
        vehicle: VehicleAPI,
        sysid: int,
        endpoints: Sequence[MavEndpoint],
        *,
        profiles: Sequence[str] | None = None,
        compid: int = M.MAV_COMP_ID_AUTOPILOT1,
        rate_hz: float | None = None,
        tx_rate_hz: float = 50.0,
        wall_speed: float = 1.0,
        epoch_unix: float = 0.0,
        rx_frames_per_poll: int = RX_FRAMES_PER_POLL,
        rx_budget_s: float | None = None,
    ) -> None:
        if not 1 <= sysid <= 255:
            raise ValueError(f"sysid {sysid} out of range 1..255")
        if profiles is not None and len(profiles) != len(endpoints):
            raise ValueError(f"{len(profiles)} profiles for {len(endpoints)} endpoints")
        if rx_frames_per_poll < 1:
            raise ValueError(f"rx_frames_per_poll must be >= 1, got {rx_frames_per_poll}")
        self.vehicle = vehicle
        self.sysid, self.compid = sysid, compid
        self.rx_frames_per_poll = rx_frames_per_poll
        self.rx_budget_s = rx_budget_s
        self.params = ParamTable(vehicle, sysid)
        self.telemetry = Telemetry(sysid)
        self.telemetry.epoch_unix = epoch_unix
        self.commands = Commands(self)
        self.mission = MissionServer(vehicle.set_mission, lambda: self.vehicle.state.home, timeout_s=wall_speed)
        self.mission.on_text = lambda text: self.broadcast_text(WARNING, text)
        self.min_interval_s = 1.0 / tx_rate_hz
        self.links: list[AutopilotLink] = []
        self.stats: Counter[str] = Counter()
        self._period = 1.0 / rate_hz if rate_hz else 0.0
        self._next_poll = -math.inf
        self._tick = 0
        self._next_tx = -math.inf
        self.tx_period_s = 1.0 / tx_rate_hz
        self._last_t = 0.0
        st = vehicle.state
        self._seen = (st.mission_current, st.mission_reached, st.crashed)
        for i, ep in enumerate(endpoints):
            self.add_endpoint(ep, profiles[i] if profiles else "gcs")

    def add_endpoint(self, ep: MavEndpoint, profile: str = "gcs", name: str | None = None) -> AutopilotLink:
        if profile not in PROFILES:
            raise ValueError(f"stream profile {profile!r}: expected one of {sorted(PROFILES)}")
        schedule = StreamSchedule(PROFILES[profile], self.tx_period_s)
        link = AutopilotLink(ep, name or f"{profile}{len(self.links)}", schedule, profile)
        previous = ep.on_reject

        def on_reject(r: Rejection) -> None:
            link.rejections[r.reason] += 1
            if previous is not None:
                previous(r)

        ep.on_reject = on_reject
        self.links.append(link)
        return link

    # -------------------------------------------------------------- the loop
    def poll(self, now: float) -> None:
        """Receive, handle, watch and transmit. Never raises. Cheap (~1 µs) when nothing is waiting."""
        if now < self._next_poll:
            return
        self._next_poll = now + self._period if self._period else now
        deadline = time.perf_counter() + self.rx_budget_s if self.rx_budget_s is not None else None
        for link in self.links:
            self._receive(link, now, deadline)
        if now < self._next_tx and self.mission.idle:
            return
        try:
            self.mission.poll(self.links[0].ep.mav if self.links else None, now)
            if now >= self._next_tx:
                # Streams and the watch go out on a common tick, so that the vehicle builds its state
                # snapshot (the costly part) at most once per tick.
                self._next_tx = max(self._next_tx + self.tx_period_s, now)
                for link in self.links:
                    link.text_tokens = min(TEXT_BURST, link.text_tokens + (now - self._last_t) * TEXT_PER_S)
                self._last_t = now
                if self._tick % WATCH_EVERY_TICKS == 0:
                    self._watch(now)
                self._transmit(now, self._tick)
                self._tick += 1
        except Exception as exc:  # noqa: BLE001
            self.stats["internal_errors"] += 1
            self.broadcast_text(CRITICAL, f"shim error: {type(exc).__name__}")

    def _receive(self, link: AutopilotLink, now: float, deadline: float | None) -> None:
        """At most `rx_frames_per_poll` frames of this link, parsed and handled RX_CHUNK_FRAMES at a time;
        after `deadline` no further chunk (the first is always taken). The rest is dropped and counted."""
        try:
            datagrams = link.ep.link.recv()
        except Exception:  # noqa: BLE001 - a link must not take the vehicle down
            self.stats["rx_errors"] += 1
            return
        budget = self.rx_frames_per_poll
        dropped = unread = uncounted = 0
        for datagram in datagrams:
            pos, size = 0, len(datagram)
            while pos < size and budget > 0:
                if deadline is not None and budget < self.rx_frames_per_poll and time.perf_counter() > deadline:
                    break
                end, n = frame_prefix(datagram, min(RX_CHUNK_FRAMES, budget), pos)
                budget -= n
                chunk = datagram if pos == 0 and end == size else datagram[pos:end]
                pos = end
                try:
                    msgs = link.ep.parse(chunk)
                except Exception:  # noqa: BLE001
                    self.stats["rx_errors"] += 1
                    continue
                for msg in msgs:
                    self._handle_safely(link, msg, now)
            if pos >= size:
                continue
            if pos == 0:
                unread += 1
            if deadline is None:
                dropped += count_frames(datagram, pos)
            elif pos == 0:
                uncounted += 1  # real time: a whole datagram left unread is not walked (up to 64 KB)
            else:  # ... and the rest of a cut one is estimated from the frames taken
                taken = self.rx_frames_per_poll - budget
                dropped += max(1, round((size - pos) * taken / pos))
        link.rx_last_poll = self.rx_frames_per_poll - budget
        if dropped or unread:
            self.stats["rx_dropped_frames"] += dropped
            self.stats["rx_dropped_datagrams"] += unread
            link.rejections["over_budget"] += dropped + uncounted

    def _handle_safely(self, link: AutopilotLink, msg: Any, now: float) -> None:
        try:
            self._handle(link, msg, now)
        except Exception as exc:  # noqa: BLE001 - one bad message must not stop the others
            self.stats["handler_errors"] += 1
            self.text(link, WARNING, f"{msg.get_type()} refused: {type(exc).__name__}")

    def _handle(self, link: AutopilotLink, msg: Any, now: float) -> None:
        tsys = getattr(msg, "target_system", 0)
        tcomp = getattr(msg, "target_component", 0)
        if tsys not in (0, self.sysid) or tcomp not in (0, self.compid):
            self.stats["ignored_other_target"] += 1  # for another vehicle: silence (FACTS: MAVSDK fans out)
            return
        handler = self._handlers.get(msg.get_type())
        if handler is not None:
            self.stats["handled"] += 1
            handler(self, link, msg, now)

    # ------------------------------------------------------------ commands
    def _on_command(self, link: AutopilotLink, msg: Any, now: float) -> None:
        cmd = Cmd.from_msg(msg)
        result, text = self.commands.handle(cmd, link)
        self.stats[f"cmd_result_{result}"] += 1
        self.send(link, link.ep.mav.command_ack_encode(cmd.command, result, 0, 0, *cmd.src))
        if text:
            self.text(link, INFO if result == ACCEPTED else WARNING, text)

    def enter_mode(self, mode: FlightMode) -> Result:
        """DO_SET_MODE and friends. The vehicle owns the mode rules (offboard needs a live setpoint
        stream, mission needs a mission); its refusals come back as CommandRefused."""
        if mode is FlightMode.AUTO_TAKEOFF:
            self.vehicle.takeoff(self.params.get("MIS_TAKEOFF_ALT"))
        elif mode is FlightMode.AUTO_RTL:
            self.vehicle.return_to_launch(self.params.get("RTL_RETURN_ALT"))
        else:
            self.vehicle.set_mode(mode)
        return ACCEPTED, ""

    # ---------------------------------------------------------- parameters
    def _on_param_list(self, link: AutopilotLink, msg: Any, now: float) -> None:
        link.param_queue.clear()
        link.param_queue.extend(self.params.names)

    def _on_param_read(self, link: AutopilotLink, msg: Any, now: float) -> None:
        name = _param_name(msg.param_id)
        if 0 <= msg.param_index < len(self.params):
            name = self.params.names[msg.param_index]
        if name not in self.params.index:
            self.text(link, WARNING, f"param {name[:20]!r} unknown")
            return
        self.send(link, self.params.encode(link.ep.mav, name))

    def _on_param_set(self, link: AutopilotLink, msg: Any, now: float) -> None:
        name = _param_name(msg.param_id)
        if name not in self.params.index:
            self.text(link, WARNING, f"param {name[:20]!r} unknown")
            return
        value = decode_value(msg.param_value, msg.param_type, self.params.types[name])
        try:
            if value is None:
                raise ValueError(f"{name}: value is not a valid number for its type")
            self.params.set(name, value)
        except ValueError as exc:
            self.stats["param_rejected"] += 1
            self.text(link, WARNING, f"param rejected: {exc}")
        # PX4 answers every PARAM_SET with the value now in force (unchanged when refused), on all links.
        for other in self.links:
            self.send(other, self.params.encode(other.ep.mav, name))

    # ------------------------------------------------------------- mission
    def _reply(self, link: AutopilotLink) -> Any:
        return lambda m: self.send(link, m)

    def _on_mission_count(self, link: AutopilotLink, msg: Any, now: float) -> None:
        self.mission.on_count(link.ep.mav, msg, self._reply(link), now)

    def _on_mission_item(self, link: AutopilotLink, msg: Any, now: float) -> None:
        self.mission.on_item(link.ep.mav, msg, now)
        self.telemetry.mission_total = len(self.mission.items)

    def _on_mission_request_list(self, link: AutopilotLink, msg: Any, now: float) -> None:
        self.mission.on_request_list(link.ep.mav, msg, self._reply(link))

    def _on_mission_request(self, link: AutopilotLink, msg: Any, now: float) -> None:
        self.mission.on_request(link.ep.mav, msg, self._reply(link))

    def _on_mission_ack(self, link: AutopilotLink, msg: Any, now: float) -> None:
        self.mission.on_ack(msg)

    def _on_mission_clear(self, link: AutopilotLink, msg: Any, now: float) -> None:
        mtype = getattr(msg, "mission_type", 0)
        if mtype in (M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_ALL):
            self.mission.clear()
            self.telemetry.mission_total = 0
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        self.send(link, link.ep.mav.mission_ack_encode(*peer, M.MAV_MISSION_ACCEPTED, mtype))

    def _on_mission_set_current(self, link: AutopilotLink, msg: Any, now: float) -> None:
        if not 0 <= msg.seq < len(self.mission.items):
            self.text(link, WARNING, f"mission set current: no item {msg.seq}")
            return
        self.vehicle.set_mission_current(msg.seq)
        self.send(link, self.telemetry.mission_current(link.ep.mav, self.vehicle.state, now))

    # ------------------------------------------------------------ offboard
    def _on_target_local(self, link: AutopilotLink, msg: Any, now: float) -> None:
        mask, frame = msg.type_mask, msg.coordinate_frame
        if not mask & _POS_IGNORE and frame == M.MAV_FRAME_LOCAL_NED:
            if not _finite(msg.x, msg.y, msg.z):
                return self._bad_setpoint(link, "position is not a number")
            yaw = None if mask & _YAW_IGNORE or not math.isfinite(msg.yaw) else msg.yaw
            self._store_setpoint(link, "pos", (msg.x, msg.y, msg.z, yaw))
        elif not mask & _VEL_IGNORE and frame in (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_FRD):
            if not _finite(msg.vx, msg.vy, msg.vz):
                return self._bad_setpoint(link, "velocity is not a number")
            vn, ve = msg.vx, msg.vy
            if frame != M.MAV_FRAME_LOCAL_NED:  # body-yaw-aligned velocity: rotate by heading
                yaw = self.vehicle.state.euler[2]
                vn, ve = vn * math.cos(yaw) - ve * math.sin(yaw), vn * math.sin(yaw) + ve * math.cos(yaw)
            rate = None if mask & _YAW_RATE_IGNORE or not math.isfinite(msg.yaw_rate) else msg.yaw_rate
            self._store_setpoint(link, "vel", (vn, ve, msg.vz, rate))
        else:
            self._bad_setpoint(link, f"frame {frame} / type_mask {mask:#x} not supported")

    def _on_target_global(self, link: AutopilotLink, msg: Any, now: float) -> None:
        mask, frame = msg.type_mask, msg.coordinate_frame
        amsl = frame in (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT)
        rel = frame in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
        if not mask & _POS_IGNORE and (amsl or rel):
            lat, lon = msg.lat_int / 1e7, msg.lon_int / 1e7
            if not (-90 <= lat <= 90 and -180 <= lon <= 180 and math.isfinite(msg.alt)):
                return self._bad_setpoint(link, "position out of range")
            home: GeoPoint = self.vehicle.state.home
            n, e, _ = geo_to_ned(home, GeoPoint(lat, lon, home.alt_amsl_m))
            down = -(msg.alt - home.alt_amsl_m) if amsl else -msg.alt
            yaw = None if mask & _YAW_IGNORE or not math.isfinite(msg.yaw) else msg.yaw
            self._store_setpoint(link, "pos", (n, e, down, yaw))
        elif not mask & _VEL_IGNORE and (amsl or rel):
            if not _finite(msg.vx, msg.vy, msg.vz):
                return self._bad_setpoint(link, "velocity is not a number")
            rate = None if mask & _YAW_RATE_IGNORE or not math.isfinite(msg.yaw_rate) else msg.yaw_rate
            self._store_setpoint(link, "vel", (msg.vx, msg.vy, msg.vz, rate))
        else:
            self._bad_setpoint(link, f"frame {frame} / type_mask {mask:#x} not supported")

    def _bad_setpoint(self, link: AutopilotLink, why: str) -> None:
        self.stats["setpoint_rejected"] += 1
        self.text(link, WARNING, f"setpoint refused: {why}")

    def _store_setpoint(self, link: AutopilotLink, kind: str, v: tuple[Any, ...]) -> None:
        """Hand the setpoint on; the vehicle keeps the stream's age and follows it only in OFFBOARD
        (PX4 semantics), falling back to hold when it stops for COM_OF_LOSS_T."""
        try:
            if kind == "pos":
                self.vehicle.set_position_setpoint(v[0], v[1], v[2], v[3])
            else:
                self.vehicle.set_velocity_setpoint(v[0], v[1], v[2], v[3])
        except ValueError as exc:
            self._bad_setpoint(link, str(exc))
            return
        self.stats["setpoints"] += 1

    # ------------------------------------------------------------ the rest
    def _on_timesync(self, link: AutopilotLink, msg: Any, now: float) -> None:
        if msg.tc1 == 0:  # a request: answer with our time (ns) and echo theirs
            self.send(link, link.ep.mav.timesync_encode(int(now * 1e9), msg.ts1))

    def _on_ftp(self, link: AutopilotLink, msg: Any, now: float) -> None:
        """No MAVLink FTP here: NAK every request at once, so that clients that try FTP first
        (MAVProxy fetches parameters over FTP) fall back to the parameter protocol without waiting."""
        payload = bytes(msg.payload)
        if len(payload) < FTP_HEADER.size:
            return
        seq, session, opcode = FTP_HEADER.unpack_from(payload)[:3]
        error = FTP_ERR_FILE_NOT_FOUND if opcode == FTP_OP_OPEN_FILE_RO else FTP_ERR_UNKNOWN_COMMAND
        reply = FTP_HEADER.pack((seq + 1) & 0xFFFF, session, FTP_OP_NAK, 1, opcode, 0, 0, 0) + bytes([error])
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        self.send(link, link.ep.mav.file_transfer_protocol_encode(0, *peer, list(reply.ljust(251, b"\0"))))

    def _on_statustext(self, link: AutopilotLink, msg: Any, now: float) -> None:
        """The FMU gateway's messages ("FMU H=NDN HEX2QUAD,VSAFE") reach the GCS and API links, sent
        under the FMU's own component id so a GCS shows who said it. Texts from elsewhere stay put."""
        if link.profile != "fmu":
            return
        for other in self.links:
            if other is link or other.text_tokens < 1.0:
                continue
            other.text_tokens -= 1.0
            mav = other.ep.mav
            own = mav.srcComponent
            mav.srcComponent = msg.get_srcComponent()
            try:
                self.send(other, mav.statustext_encode(msg.severity, _text_bytes(msg.text)))
            finally:
                mav.srcComponent = own
        self.stats["texts_relayed"] += 1

    _handlers: dict[str, Any] = {
        "COMMAND_LONG": _on_command,
        "COMMAND_INT": _on_command,
        "PARAM_REQUEST_LIST": _on_param_list,
        "PARAM_REQUEST_READ": _on_param_read,
        "PARAM_SET": _on_param_set,
        "MISSION_COUNT": _on_mission_count,
        "MISSION_ITEM_INT": _on_mission_item,
        "MISSION_ITEM": _on_mission_item,
        "MISSION_REQUEST_LIST": _on_mission_request_list,
        "MISSION_REQUEST_INT": _on_mission_request,
        "MISSION_REQUEST": _on_mission_request,
        "MISSION_ACK": _on_mission_ack,
        "MISSION_CLEAR_ALL": _on_mission_clear,
        "MISSION_SET_CURRENT": _on_mission_set_current,
        "SET_POSITION_TARGET_LOCAL_NED": _on_target_local,
        "SET_POSITION_TARGET_GLOBAL_INT": _on_target_global,
        "TIMESYNC": _on_timesync,
        "FILE_TRANSFER_PROTOCOL": _on_ftp,
        "STATUSTEXT": _on_statustext,
    }

    # ------------------------------------------------------- watch and send
    def _watch(self, now: float) -> None:
        st = self.vehicle.state
        drain = getattr(self.vehicle, "drain_messages", None)  # optional: not every VehicleAPI has events
        if drain is not None:
            for severity, text in drain():
                self.broadcast_text(severity, text)
        current, reached, crashed = st.mission_current, st.mission_reached, st.crashed
        if current != self._seen[0]:
            for link in self.links:
                self.send(link, self.telemetry.mission_current(link.ep.mav, st, now))
        if reached != self._seen[1] and reached >= 0:
            for link in self.links:
                self.send(link, link.ep.mav.mission_item_reached_encode(reached & 0xFFFF))
        if crashed and not self._seen[2] and drain is None:  # a vehicle with events says so itself
            self.broadcast_text(CRITICAL, f"vehicle crashed: {st.crash_reason}")
        self._seen = (current, reached, crashed)
        for link in self.links:
            self._report_rejections(link)

    def _report_rejections(self, link: AutopilotLink) -> None:
        total = sum(link.rejections.values())
        if total > link.rejections_reported and link.text_tokens >= TEXT_BURST / 2:
            parts = ", ".join(f"{n} {r}" for r, n in sorted(link.rejections.items()))
            self.text(link, WARNING, f"dropped frames: {parts}")
            link.rejections_reported = total

    def _transmit(self, now: float, tick: int) -> None:
        st: Any = None  # the vehicle builds its snapshot on first read after a step: only when needed
        cache: dict[int, Any] = {}  # one message object per poll, packed once per link
        for link in self.links:
            mav = link.ep.mav
            due = link.schedule.due(tick)
            if link.deferred:
                due = due + link.deferred
                link.deferred = []
            if due and st is None:
                st = self.vehicle.state
            for mid in due:
                msg = cache.get(mid)
                if msg is None:
                    msg = self._encode(mav, mid, st, now)
                    cache[mid] = msg
                self.send(link, msg)
            for _ in range(min(PARAMS_PER_TICK, len(link.param_queue))):
                self.send(link, self.params.encode(mav, link.param_queue.popleft()))

    def _encode(self, mav: Any, mid: int, st: Any, now: float) -> Any:
        if mid == AUTOPILOT_VERSION:
            uid = 0x5357_4152_4D00_0000 | self.sysid  # "SWARM" + sysid: unique per vehicle
            return mav.autopilot_version_encode(
                CAPABILITIES, PX4_VERSION, PX4_VERSION, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, uid, [0] * 18
            )
        return self.telemetry.encoders[mid](mav, st, now)

    def defer(self, link: AutopilotLink, msgid: int) -> None:
        """Send a message once at the next transmit (after the COMMAND_ACK, as PX4 orders them)."""
        link.deferred.append(msgid)

    def send(self, link: AutopilotLink, msg: Any) -> None:
        try:
            link.ep.send(msg)
        except Exception:  # noqa: BLE001 - a full socket buffer or an encoding slip must not stop the loop
            self.stats["tx_errors"] += 1

    def text(self, link: AutopilotLink, severity: int, text: str) -> None:
        """STATUSTEXT on one link, within its budget (bad input must not make us flood the link)."""
        if link.text_tokens < 1.0:
            self.stats["texts_suppressed"] += 1
            return
        link.text_tokens -= 1.0
        self.stats["texts"] += 1
        try:
            link.ep.statustext(severity, text)
        except Exception:  # noqa: BLE001
            self.stats["tx_errors"] += 1

    def broadcast_text(self, severity: int, text: str) -> None:
        for link in self.links:
            self.text(link, severity, text)


def frame_prefix(buf: bytes, max_frames: int, start: int = 0) -> tuple[int, int]:
    """(offset, frames): where buf[start:] ends after at most `max_frames` MAVLink frames, and how many
    frames lie before it, from the frame headers alone (v2: 0xFD, v1: 0xFE; cheap next to parsing and
    checking signatures). Bytes that start no frame are skipped as the parser skips them."""
    i, n, size = start, 0, len(buf)
    while i < size and n < max_frames:
        b = buf[i]
        if b == 0xFD and i + 2 < size:
            i += 12 + buf[i + 1] + (13 if buf[i + 2] & 0x01 else 0)  # header 10, payload, crc 2, signature 13
        elif b == 0xFE and i + 1 < size:
            i += 8 + buf[i + 1]  # header 6, payload, crc 2
        else:
            hits = [j for j in (buf.find(b"\xfd", i + 1), buf.find(b"\xfe", i + 1)) if j >= 0]
            i = min(hits) if hits else size
            continue
        n += 1
    return min(i, size), n


def count_frames(buf: bytes, start: int = 0) -> int:
    """Frames in buf[start:] by their headers (what a cut datagram drops)."""
    return frame_prefix(buf, len(buf), start)[1]


def _param_name(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0]


def _text_bytes(raw: Any) -> bytes:
    text = raw.decode("ascii", "replace") if isinstance(raw, bytes) else str(raw)
    return text.split("\x00", 1)[0][:50].encode("ascii", "replace")


def _finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)
