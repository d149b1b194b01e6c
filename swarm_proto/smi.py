"""The SMI as `swarm_proto/smi.dbc` defines it: the one reader of that file, its facts and its frame codec.

The DBC is the only place the SMI frames are written down. This module loads it once and hands out
what the code needs of it: cycle times (GenMsgCycleTime → staleness limits and send periods), the
value tables (VAL_) as enums, and the frames compiled to `struct` layouts (`SmiCodec`). The enums below
are spelled out so that type checkers see the members; `tests/swarm_proto/test_smi_facts.py` proves each
equals its VAL_ table and that every table has one.

Every SMI frame is CAN FD with a standard 11-bit id. Its payload is
``authentic signals ‖ freshness (6 B) ‖ MAC (8 B)``; the last 14 bytes are the SecOC trailer
(`sitl_core.secoc`), described in the DBC as `SecFreshness`/`SecMac` so any CAN tool decodes a capture.

cantools encodes one 48-byte frame in ~30 µs (strict mode) and decodes in ~7 µs. The FMU hot path
(4 agents × ~450 frames per simulated second, each encoded once and decoded twice) cannot afford that
at ≥10× real time, so `SmiCodec` derives a `struct` layout from the DBC once at load and checks that
the DBC fits one (byte-aligned little-endian 8/16/32-bit signals). `CantoolsCodec` is the reference
implementation; tests prove both give identical bytes and values.
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import cantools
from cantools.database.can import Database, Message

from swarm_proto.errors import SmiCodecError

DBC_PATH = Path(__file__).resolve().parent / "smi.dbc"  # shipped as package data (pyproject)


def database(path: Path | None = None) -> Database:
    """The parsed DBC, loaded once per path (a cantools Database: treat it as read-only)."""
    return _load(Path(path or DBC_PATH).resolve())


@cache
def _load(path: Path) -> Database:
    db = cantools.database.load_file(str(path))
    if not isinstance(db, Database):
        raise TypeError(f"{path} is not a CAN database")
    return db


def cycle_s(frame: str) -> float:
    """GenMsgCycleTime of `frame` in seconds (0.0 = sent on event only)."""
    return (database().get_message_by_name(frame).cycle_time or 0) / 1000.0


def cycle_times() -> dict[str, float]:
    """Every frame's cycle time in seconds, by frame name."""
    return {m.name: (m.cycle_time or 0) / 1000.0 for m in database().messages}


def value_table(frame: str, signal: str) -> dict[str, int]:
    """The VAL_ table of `frame`.`signal`: name -> raw value ({} if the signal has none)."""
    sig = database().get_message_by_name(frame).get_signal_by_name(signal)
    return {str(v): int(k) for k, v in (sig.choices or {}).items()}


class Sigma(enum.IntEnum):
    """σ of the health vector H_i (paper Eq. 1): SigmaNav / SigmaProp / SigmaComm; max() is the more severe."""

    NOMINAL = 0
    DEGRADED = 1
    FAILED = 2


class ModeCmd(enum.IntEnum):
    """The flight-mode action the FMU imposes (FMU_SUPERVISORY, FMU_SCM_STATUS)."""

    NONE = 0
    HOLD = 3
    RTB = 4
    LAND = 5


class FmuState(enum.IntEnum):
    """FMU_HEARTBEAT.State."""

    BOOT = 0
    MONITORING = 1
    ENFORCING = 2


class FcsMode(enum.IntEnum):
    """FCS_STATUS.Mode: the flight core's mode (names as `swarm_proto.vehicle.FlightMode`)."""

    MANUAL = 0
    POSCTL = 1
    AUTO_READY = 2
    AUTO_TAKEOFF = 3
    AUTO_LOITER = 4
    AUTO_MISSION = 5
    AUTO_RTL = 6
    AUTO_LAND = 7
    OFFBOARD = 8


class AllocationCode(enum.IntEnum):
    """FCS_STATUS.Allocation: the control allocation in use (paper §V-D: hex-to-quad)."""

    HEXA = 0
    HEX_TO_QUAD = 1


class FixType(enum.IntEnum):
    """GNSS.FixType (MAVLink GPS_FIX_TYPE numbering)."""

    NO_GPS = 0
    NO_FIX = 1
    FIX_2D = 2
    FIX_3D = 3
    DGPS = 4
    RTK_FLOAT = 5
    RTK_FIXED = 6


# The enum of every signal that has a VAL_ table, by (frame, signal).
VALUE_ENUMS: dict[tuple[str, str], type[enum.IntEnum]] = {
    ("FMU_SUPERVISORY", "ModeCmd"): ModeCmd,
    **{(frame, sig): Sigma for frame in ("FMU_HEALTH", "FMU_SCM_STATUS") for sig in ("SigmaNav", "SigmaProp", "SigmaComm")},
    ("FMU_SCM_STATUS", "ModeCmd"): ModeCmd,
    ("FMU_HEARTBEAT", "State"): FmuState,
    ("FCS_STATUS", "Mode"): FcsMode,
    ("FCS_STATUS", "Allocation"): AllocationCode,
    ("GNSS", "FixType"): FixType,
    ("GNSS_CHANNELS", "Fix1"): FixType,
    ("GNSS_CHANNELS", "Fix2"): FixType,
}


# The frame codec, compiled from the DBC.

SEC_SIGNALS = ("SecFreshness", "SecMac")
# The SecOC trailer of every frame (sitl_core.secoc): the DBC's SecFreshness (48 bit) and SecMac (64 bit).
FV_LEN = 6
MAC_LEN = 8
TRAILER_LEN = FV_LEN + MAC_LEN

# Frame names (DBC message names) used across the package; ids come from the DBC.
FMU_SUPERVISORY = "FMU_SUPERVISORY"
FMU_HEALTH = "FMU_HEALTH"
FMU_HEARTBEAT = "FMU_HEARTBEAT"
FMU_SCM_STATUS = "FMU_SCM_STATUS"
FMU_ATTEST_A = "FMU_ATTEST_A"
FMU_ATTEST_B = "FMU_ATTEST_B"
SCM_HEARTBEAT = "SCM_HEARTBEAT"
FCS_STATUS = "FCS_STATUS"
MOTOR_RPM = "MOTOR_RPM"
BATTERY = "BATTERY"
GNSS = "GNSS"
GNSS_CHANNELS = "GNSS_CHANNELS"  # both receivers and the NAV's exclusion (dual-channel navigation)
FCS_RATES = "FCS_RATES"  # gyro, rate setpoints, ground contact
NAV = "NAV"  # the navigation solution (geofence containment)
LINK = "LINK"

NOT_AVAILABLE_U16 = 65535  # raw value meaning "no data" for ages and the velocity limit


_STRUCT_CHAR = {(8, False): "B", (16, False): "H", (32, False): "I", (8, True): "b", (16, True): "h", (32, True): "i"}


@dataclass(frozen=True)
class _Field:
    name: str
    scale: float
    offset: float
    raw_min: int
    raw_max: int
    integral: bool  # scale 1, offset 0: no float conversion on decode


@dataclass(frozen=True)
class FrameLayout:
    """One DBC message compiled to a struct layout over its authentic (pre-trailer) bytes."""

    name: str
    frame_id: int
    length: int  # CAN FD DLC in bytes, trailer included
    cycle_s: float  # GenMsgCycleTime from the DBC (0 = event only)
    boundary: str  # SecOCKey from the DBC as a key kind of sitl_core.keys: "smi-core" or "smi-scm"
    fields: tuple[_Field, ...]
    packer: struct.Struct

    def __post_init__(self) -> None:
        # Flat tuples for the hot path (attribute lookups on _Field per signal cost more than the maths).
        object.__setattr__(self, "names", tuple(f.name for f in self.fields))
        object.__setattr__(self, "integral", all(f.integral for f in self.fields))
        object.__setattr__(self, "_conv", tuple((f.scale, f.offset, f.raw_min, f.raw_max) for f in self.fields))
        object.__setattr__(self, "_so", tuple((f.scale, f.offset) for f in self.fields))
        object.__setattr__(
            self, "_scaled", tuple((i, f.scale, f.offset) for i, f in enumerate(self.fields) if not f.integral)
        )
        enc, dec = _specialise(self)
        object.__setattr__(self, "_enc", enc)
        object.__setattr__(self, "_dec", dec)

    @property
    def auth_len(self) -> int:
        return self.length - TRAILER_LEN


def _specialise(lay: FrameLayout) -> tuple[Any, Any]:
    """Per-layout encode/decode functions with the signal names and scalings written in (as namedtuple
    and dataclasses generate code): the same expressions as the generic loops — round(v) unscaled,
    round((v - offset) / scale) scaled, raw * scale + offset on decode — in one call, no per-signal loop.
    Encoding unpacks `seq` into exactly as many values as signals (ValueError otherwise, as a short or
    long `seq` was refused before); NaN, ±inf and out-of-range values raise for the caller's fallback."""
    n = len(lay.fields)
    args = [f"a{i}" for i in range(n)]
    enc_terms = [f"_r({a})" if f.integral else f"_r(({a} - {f.offset!r}) / {f.scale!r})" for a, f in zip(args, lay.fields, strict=True)]
    dec_terms = [f"{f.name!r}: {a}" if f.integral else f"{f.name!r}: {a} * {f.scale!r} + {f.offset!r}"
                 for a, f in zip(args, lay.fields, strict=True)]
    unpack = ", ".join(args) + ("," if n == 1 else "")
    src = (f"def enc(seq):\n    {unpack} = seq\n    return _pack({', '.join(enc_terms)})\n"
           f"def dec(auth):\n    {unpack} = _unpack(auth)\n    return {{{', '.join(dec_terms)}}}\n") if n else (
           "def enc(seq):\n    () = seq\n    return _pack()\n"
           "def dec(auth):\n    _unpack(auth)\n    return {}\n")
    ns: dict[str, Any] = {"_r": round, "_pack": lay.packer.pack, "_unpack": lay.packer.unpack}
    exec(compile(src, f"<smi codec {lay.name}>", "exec"), ns)  # noqa: S102  (names and numbers come from the DBC, quoted by repr)
    return ns["enc"], ns["dec"]


def _boundary(msg: Message, db: Database) -> str:
    """The trust boundary (key kind) of a frame: the DBC's SecOCKey enum attribute, SMI_CORE -> smi-core."""
    definition = db.dbc.attribute_definitions["SecOCKey"] if db.dbc is not None else None
    if definition is None:
        raise SmiCodecError("the DBC defines no SecOCKey attribute")
    attr = msg.dbc.attributes.get("SecOCKey") if msg.dbc is not None else None
    value = definition.default_value if attr is None else attr.value
    if isinstance(value, int):
        value = definition.choices[value]
    return str(value).lower().replace("_", "-")


def _compile(msg: Message, db: Database) -> FrameLayout:
    auth_len = msg.length - TRAILER_LEN
    fmt, fields, pos = "<", [], 0
    for sig in sorted((s for s in msg.signals if s.name not in SEC_SIGNALS), key=lambda s: s.start):
        key = (sig.length, sig.is_signed)
        if sig.byte_order != "little_endian" or sig.start % 8 or key not in _STRUCT_CHAR:
            raise SmiCodecError(f"{msg.name}.{sig.name}: only byte-aligned little-endian 8/16/32-bit signals")
        gap = sig.start // 8 - pos
        if gap < 0:
            raise SmiCodecError(f"{msg.name}.{sig.name} overlaps the previous signal")
        fmt += "x" * gap + _STRUCT_CHAR[key]
        pos = sig.start // 8 + sig.length // 8
        lo, hi = (-(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1) if sig.is_signed else (0, (1 << sig.length) - 1)
        scale, offset = float(sig.scale), float(sig.offset)
        fields.append(_Field(sig.name, scale, offset, lo, hi, scale == 1.0 and offset == 0.0))
    if pos > auth_len:
        raise SmiCodecError(f"{msg.name}: signals ({pos} B) overlap the {TRAILER_LEN}-byte SecOC trailer")
    fmt += "x" * (auth_len - pos)
    cycle = msg.cycle_time or 0
    return FrameLayout(msg.name, msg.frame_id, msg.length, cycle / 1000.0, _boundary(msg, db), tuple(fields),
                       struct.Struct(fmt))


def _raw(v: float, scale: float, offset: float, lo: int, hi: int) -> int:
    if v != v:  # NaN: 'no data'
        return hi
    if v in (math.inf, -math.inf):
        return hi if v > 0 else lo
    raw = round((v - offset) / scale)
    return lo if raw < lo else hi if raw > hi else raw


class SmiCodec:
    """Struct codec compiled from the DBC. `encode` saturates out-of-range values (a sensor reading
    beyond the signal range is sent as the range end, never as a wrapped number)."""

    def __init__(self, db: Database | None = None) -> None:
        self.db = db or database()
        self.layouts: dict[str, FrameLayout] = {m.name: _compile(m, self.db) for m in self.db.messages}
        self.by_id: dict[int, FrameLayout] = {lay.frame_id: lay for lay in self.layouts.values()}
        self.boundary_of: dict[int, str] = {lay.frame_id: lay.boundary for lay in self.layouts.values()}

    def layout(self, name: str) -> FrameLayout:
        try:
            return self.layouts[name]
        except KeyError:
            raise SmiCodecError(f"no SMI frame named {name!r}") from None

    def choices(self, name: str, signal: str) -> dict[str, int]:
        """Value table of a signal from the DBC (VAL_), name -> raw value."""
        sig = self.db.get_message_by_name(name).get_signal_by_name(signal)
        return {str(v): int(k) for k, v in (sig.choices or {}).items()}

    def encode(self, name: str, values: dict[str, float]) -> bytes:
        """Authentic payload (`auth_len` bytes) for frame `name`; missing signals are sent as 0."""
        lay = self.layout(name)
        get = values.get
        return self.encode_seq(lay, [get(n, 0.0) for n in lay.names])  # type: ignore[attr-defined]

    def encode_seq(self, lay: FrameLayout, seq: list[float]) -> bytes:
        """Hot-path encode: `seq` holds the physical values in the layout's signal order."""
        try:  # fast path: finite, in-range values (NaN/inf raise in round, out-of-range in pack)
            # round(v) is round((v - 0.0) / 1.0) exactly, so unscaled signals skip the arithmetic.
            return lay._enc(seq)  # type: ignore[attr-defined]
        except (ValueError, OverflowError, IndexError, struct.error):  # ValueError too: seq of the wrong length
            raws = [_raw(float(v), *c) for v, c in zip(seq, lay._conv, strict=True)]  # type: ignore[attr-defined]
            return lay.packer.pack(*raws)

    def decode(self, frame_id: int, auth: bytes) -> tuple[str, dict[str, float]]:
        """Decode the authentic payload of frame `frame_id` into physical values."""
        lay = self.by_id.get(frame_id)
        if lay is None:
            raise SmiCodecError(f"unknown SMI frame id 0x{frame_id:03x}")
        if len(auth) != lay.auth_len:
            raise SmiCodecError(f"{lay.name}: {len(auth)} authentic bytes, expected {lay.auth_len}")
        return lay.name, lay._dec(auth)  # type: ignore[attr-defined]


class CantoolsCodec:
    """Reference codec through cantools itself (slow; used by tests and capture decoding)."""

    def __init__(self, db: Database | None = None) -> None:
        self.db = db or database()

    def encode(self, name: str, values: dict[str, float]) -> bytes:
        msg = self.db.get_message_by_name(name)
        full: dict[str, Any] = {s.name: values.get(s.name, 0) for s in msg.signals}
        full.update({k: 0 for k in SEC_SIGNALS})
        return bytes(msg.encode(full, padding=False, strict=True)[: msg.length - TRAILER_LEN])

    def decode(self, frame_id: int, auth: bytes) -> tuple[str, dict[str, float]]:
        msg = self.db.get_message_by_frame_id(frame_id)
        vals = msg.decode(bytes(auth) + bytes(TRAILER_LEN), decode_choices=False, scaling=True)
        assert isinstance(vals, dict)
        return msg.name, {k: float(v) for k, v in vals.items() if k not in SEC_SIGNALS}  # type: ignore[arg-type]
