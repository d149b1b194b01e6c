"""The SMI facts, read out of `fmu_gateway/smi.dbc`: the one reader of that file.

The DBC is the only place the SMI frames are written down. This module loads it once and hands out
what the code needs of it: cycle times (GenMsgCycleTime → staleness limits and send periods) and the
value tables (VAL_) as enums. The enums below are spelled out so that type checkers see the members;
`tests/swarm_proto/test_smi_facts.py` proves each equals its VAL_ table and that every table has one.

The frame codec (`fmu_gateway.smi.SmiCodec`) compiles its struct layouts from `database()`.
"""

from __future__ import annotations

import enum
from functools import cache
from pathlib import Path

import cantools
from cantools.database.can import Database

# Where the DBC lives until it moves into this package (it sits beside the FMU that owns the bus).
DBC_PATH = Path(__file__).resolve().parents[1] / "fmu_gateway" / "smi.dbc"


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
