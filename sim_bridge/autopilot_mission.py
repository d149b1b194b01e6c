"""The MAVLink mission protocol of the autopilot shim: upload, download, clear, set current.

Upload: MISSION_COUNT → (MISSION_REQUEST_INT seq → MISSION_ITEM_INT seq)* → MISSION_ACK. The shim is
the side that drives the transfer, so it resends a request when an item does not arrive in time and
gives up after a few tries (mavlink.io mission protocol). Items are kept exactly as received, so a
download returns what was uploaded; the vehicle gets them converted to its local frame
(`api.MissionItem`, same seq; it steps over DO_* items).

Only mission_type MISSION is stored. Fence and rally uploads with items are refused with
MAV_MISSION_UNSUPPORTED (an empty one is accepted, since clients clear all three types).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from sim_bridge.api import GeoPoint, MissionItem
from swarm_proto.errors import SwarmError
from swarm_proto.geo import geo_to_ned

M = mavlink2
MAX_ITEMS = 1000
REQUEST_RETRIES = 5

# NAV commands the vehicle flies; ids >= 80 (DO_*, CONDITION_*) are passed on and stepped over.
NAV_COMMANDS = frozenset(
    {M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_UNLIM, M.MAV_CMD_NAV_LOITER_TIME,
     M.MAV_CMD_NAV_RETURN_TO_LAUNCH, M.MAV_CMD_NAV_LAND, M.MAV_CMD_NAV_TAKEOFF}
)
_GLOBAL_AMSL = frozenset({M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT})
_GLOBAL_REL = frozenset({M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT})
_LOCAL = frozenset({M.MAV_FRAME_LOCAL_NED})


class MissionError(SwarmError, ValueError):
    """An item the vehicle cannot fly; `result` is the MAV_MISSION_RESULT to answer with."""

    def __init__(self, text: str, result: int = M.MAV_MISSION_ERROR) -> None:
        super().__init__(text)
        self.result = result


@dataclass(frozen=True)
class RawItem:
    """A mission item as it travels in MISSION_ITEM_INT (x, y are degE7 for global frames)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    params: tuple[float, float, float, float]
    x: int
    y: int
    z: float

    @classmethod
    def from_msg(cls, msg: Any) -> RawItem:
        """From MISSION_ITEM_INT, or MISSION_ITEM (float degrees, converted to degE7)."""
        x, y = msg.x, msg.y
        if msg.get_type() == "MISSION_ITEM":
            if not (math.isfinite(x) and math.isfinite(y)):
                raise MissionError(f"item {msg.seq}: position is not a number", M.MAV_MISSION_INVALID_PARAM5_X)
            scale = 1e7 if msg.frame not in _LOCAL else 1e4
            x, y = int(round(x * scale)), int(round(y * scale))
        return cls(msg.seq, msg.frame, msg.command, msg.current, msg.autocontinue,
                   (msg.param1, msg.param2, msg.param3, msg.param4), int(x), int(y), float(msg.z))


def to_vehicle_item(raw: RawItem, home: GeoPoint, prev: tuple[float, float]) -> MissionItem:
    """The vehicle's local-frame item for a NAV command. `prev` (n, e) stands in for lat=lon=0."""
    if not math.isfinite(raw.z):
        raise MissionError(f"item {raw.seq}: altitude is not a number", M.MAV_MISSION_INVALID_PARAM7)
    if raw.frame in _LOCAL:
        north, east, alt = raw.x / 1e4, raw.y / 1e4, -raw.z
    elif raw.frame in _GLOBAL_AMSL or raw.frame in _GLOBAL_REL:
        if raw.x == 0 and raw.y == 0:
            north, east = prev  # PX4: takeoff/land/RTL without a position act where the vehicle is
        else:
            lat, lon = raw.x / 1e7, raw.y / 1e7
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
                raise MissionError(f"item {raw.seq}: lat/lon out of range", M.MAV_MISSION_INVALID_PARAM5_X)
            north, east, _ = geo_to_ned(home, GeoPoint(lat, lon, home.alt_amsl_m))
        alt = raw.z - home.alt_amsl_m if raw.frame in _GLOBAL_AMSL else raw.z
    else:
        raise MissionError(f"item {raw.seq}: frame {raw.frame} not supported", M.MAV_MISSION_UNSUPPORTED_FRAME)
    if math.hypot(north, east) > 100_000 or not -1000.0 <= alt <= 10_000.0:
        raise MissionError(f"item {raw.seq}: too far from home", M.MAV_MISSION_INVALID_PARAM5_X)
    p1, p2 = raw.params[0], raw.params[1]
    hold = p1 if raw.command in (M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_TIME) and math.isfinite(p1) else 0.0
    accept = p2 if raw.command == M.MAV_CMD_NAV_WAYPOINT and math.isfinite(p2) and p2 > 0 else 0.0  # 0: NAV_ACC_RAD
    return MissionItem(raw.seq, raw.command, north, east, alt, max(0.0, hold), accept)


def convert_mission(items: list[RawItem], home: GeoPoint) -> list[MissionItem]:
    """Every item, numbered as uploaded; DO_*/CONDITION_* items carry the previous position and are
    stepped over by the vehicle, so `mission_current` stays the client's seq."""
    out: list[MissionItem] = []
    prev = (0.0, 0.0)
    prev_alt = 0.0
    for raw in items:
        if raw.command in NAV_COMMANDS:
            item = to_vehicle_item(raw, home, prev)
            prev, prev_alt = (item.north_m, item.east_m), item.alt_rel_m
        elif raw.command >= 80:
            item = MissionItem(raw.seq, raw.command, prev[0], prev[1], prev_alt)
        else:
            raise MissionError(f"item {raw.seq}: NAV command {raw.command} not supported", M.MAV_MISSION_UNSUPPORTED)
        out.append(item)
    return out


@dataclass
class _Upload:
    peer: tuple[int, int]
    reply: Callable[[Any], None]
    count: int
    items: list[RawItem]
    next_seq: int = 0
    deadline: float = 0.0
    tries: int = 0


class MissionServer:
    """Mission store and transfer state. `apply(items)` hands a converted mission to the vehicle."""

    def __init__(self, apply: Callable[[list[MissionItem]], None], home: Callable[[], GeoPoint],
                 timeout_s: float = 1.0) -> None:
        self.items: list[RawItem] = []
        self._apply = apply
        self._home = home
        self.timeout_s = timeout_s
        self._upload: _Upload | None = None
        self.uploads_done = 0
        self.on_text: Callable[[str], None] = lambda text: None

    @property
    def idle(self) -> bool:
        """No upload in progress (nothing for poll() to time out)."""
        return self._upload is None

    # ------------------------------------------------------------ upload
    def on_count(self, mav: Any, msg: Any, reply: Callable[[Any], None], now: float) -> None:
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        mtype = getattr(msg, "mission_type", 0)
        if mtype != M.MAV_MISSION_TYPE_MISSION:
            result = M.MAV_MISSION_ACCEPTED if msg.count == 0 else M.MAV_MISSION_UNSUPPORTED
            reply(mav.mission_ack_encode(*peer, result, mtype))
            return
        if self._upload is not None and self._upload.peer != peer:
            reply(mav.mission_ack_encode(*peer, M.MAV_MISSION_DENIED, mtype))
            self.on_text("mission upload refused: another transfer is in progress")
            return
        if not 0 <= msg.count <= MAX_ITEMS:
            reply(mav.mission_ack_encode(*peer, M.MAV_MISSION_NO_SPACE, mtype))
            self.on_text(f"mission upload refused: {msg.count} items, at most {MAX_ITEMS}")
            return
        if msg.count == 0:
            self._finish(mav, _Upload(peer, reply, 0, []))
            return
        self._upload = _Upload(peer, reply, msg.count, [])
        self._request(mav, now)

    def on_item(self, mav: Any, msg: Any, now: float) -> None:
        up = self._upload
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        if up is None or peer != up.peer or getattr(msg, "mission_type", 0) != M.MAV_MISSION_TYPE_MISSION:
            return  # a late duplicate or a stray item: PX4 ignores these too
        if msg.seq != up.next_seq:
            if msg.seq < up.next_seq:
                return  # duplicate of one we already have
            self._request(mav, now)  # a gap: ask again for the one we need
            return
        try:
            up.items.append(RawItem.from_msg(msg))
        except MissionError as exc:
            self._abort(mav, exc.result, str(exc))
            return
        up.next_seq += 1
        up.tries = 0
        if up.next_seq == up.count:
            self._finish(mav, up)
        else:
            self._request(mav, now)

    def poll(self, mav: Any, now: float) -> None:
        up = self._upload
        if up is None or now < up.deadline:
            return
        if up.tries >= REQUEST_RETRIES:
            self._abort(mav, M.MAV_MISSION_OPERATION_CANCELLED, "mission upload timed out")
            return
        self._request(mav, now)

    def on_ack(self, msg: Any) -> None:
        """A MISSION_ACK from the client during an upload means it gave up."""
        up = self._upload
        if up is not None and (msg.get_srcSystem(), msg.get_srcComponent()) == up.peer:
            self._upload = None

    def _request(self, mav: Any, now: float) -> None:
        up = self._upload
        assert up is not None
        up.tries += 1
        up.deadline = now + self.timeout_s
        up.reply(mav.mission_request_int_encode(*up.peer, up.next_seq, M.MAV_MISSION_TYPE_MISSION))

    def _abort(self, mav: Any, result: int, text: str) -> None:
        up = self._upload
        self._upload = None
        if up is not None:
            up.reply(mav.mission_ack_encode(*up.peer, result, M.MAV_MISSION_TYPE_MISSION))
        self.on_text(text)

    def _finish(self, mav: Any, up: _Upload) -> None:
        self._upload = None
        try:
            converted = convert_mission(up.items, self._home())
            self._apply(converted)
        except MissionError as exc:
            up.reply(mav.mission_ack_encode(*up.peer, exc.result, M.MAV_MISSION_TYPE_MISSION))
            self.on_text(f"mission rejected: {exc}")
            return
        except ValueError as exc:  # the vehicle refused it (api: ValueError for out-of-range)
            up.reply(mav.mission_ack_encode(*up.peer, M.MAV_MISSION_ERROR, M.MAV_MISSION_TYPE_MISSION))
            self.on_text(f"mission rejected: {exc}")
            return
        self.items = up.items
        self.uploads_done += 1
        up.reply(mav.mission_ack_encode(*up.peer, M.MAV_MISSION_ACCEPTED, M.MAV_MISSION_TYPE_MISSION))

    # ---------------------------------------------------------- download
    def on_request_list(self, mav: Any, msg: Any, reply: Callable[[Any], None]) -> None:
        mtype = getattr(msg, "mission_type", 0)
        count = len(self.items) if mtype == M.MAV_MISSION_TYPE_MISSION else 0
        reply(mav.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), count, mtype))

    def on_request(self, mav: Any, msg: Any, reply: Callable[[Any], None]) -> None:
        """MISSION_REQUEST_INT gets MISSION_ITEM_INT; the legacy MISSION_REQUEST gets MISSION_ITEM."""
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        mtype = getattr(msg, "mission_type", 0)
        if mtype != M.MAV_MISSION_TYPE_MISSION or not 0 <= msg.seq < len(self.items):
            reply(mav.mission_ack_encode(*peer, M.MAV_MISSION_INVALID_SEQUENCE, mtype))
            return
        it = self.items[msg.seq]
        if msg.get_type() == "MISSION_REQUEST":
            scale = 1e4 if it.frame in _LOCAL else 1e7
            reply(mav.mission_item_encode(*peer, it.seq, it.frame, it.command, it.current, it.autocontinue,
                                          *it.params, it.x / scale, it.y / scale, it.z, mtype))
        else:
            reply(mav.mission_item_int_encode(*peer, it.seq, it.frame, it.command, it.current,
                                              it.autocontinue, *it.params, it.x, it.y, it.z, mtype))

    def clear(self) -> None:
        self._apply([])
        self.items = []
