"""The MAVLink parameter protocol of the autopilot shim (PX4 personality).

The table is the vehicle's own parameters (`VehicleAPI.get_params()`, which own their ranges and raise
ValueError when a value is out of range) merged with a few the shim itself answers for, because
clients ask for them (MAVSDK reads SYS_FAILURE_EN on connect; QGroundControl looks at SYS_AUTOSTART and
MAV_SYS_ID). A vehicle parameter of the same name wins.

PX4 carries INT32 parameters *bytewise* in PARAM_VALUE's float field (the int's four bytes
reinterpreted as a float), and MAVSDK decodes them that way (FACTS: otherwise it reads 1 as
1065353216). The api has no parameter types, so which names are INT32 is decided here: a fixed set of
PX4 names plus PX4's naming habits for integer parameters (`*_EN`, `*_ACT`, `*_MODE`, `CBRK_*`, ...).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from sim_bridge.api import VehicleAPI

PARAM_TYPE_INT32 = mavlink2.MAV_PARAM_TYPE_INT32
PARAM_TYPE_REAL32 = mavlink2.MAV_PARAM_TYPE_REAL32

# Names PX4 declares as INT32 that this project serves; anything else follows the suffix rule below.
_INT32_NAMES = frozenset(
    {"SYS_FAILURE_EN", "MAV_SYS_ID", "MAV_COMP_ID", "MAV_TYPE", "SYS_AUTOSTART", "SYS_HITL", "COM_RC_IN_MODE",
     "NAV_DLL_ACT", "NAV_RCL_ACT", "COM_OBL_RC_ACT", "COM_ARM_WO_GPS", "GF_ACTION", "MIS_DIST_1WP"}
)
_INT32_SUFFIXES = ("_EN", "_ACT", "_MODE", "_ID", "_TYPE", "_CNT", "_IDX")
_INT32_PREFIXES = ("CBRK_",)


@dataclass(frozen=True)
class ShimParam:
    """A parameter the shim answers for when the vehicle does not have it."""

    default: float
    lo: float
    hi: float
    read_only: bool = False


def shim_defaults(sysid: int) -> dict[str, ShimParam]:
    return {
        "SYS_FAILURE_EN": ShimParam(0, 0, 1),  # gates MAV_CMD_INJECT_FAILURE, as in PX4
        "MIS_TAKEOFF_ALT": ShimParam(2.5, 0.5, 500.0),  # PX4 default; takeoff with NaN altitude uses it
        "RTL_RETURN_ALT": ShimParam(30.0, 0.0, 500.0),
        "MPC_XY_CRUISE": ShimParam(5.0, 0.5, 20.0),
        "MAV_SYS_ID": ShimParam(sysid, 1, 255, read_only=True),
        "MAV_TYPE": ShimParam(mavlink2.MAV_TYPE_HEXAROTOR, 0, 255, read_only=True),
        "SYS_AUTOSTART": ShimParam(6001, 0, 9999999, read_only=True),  # PX4 "Generic Hexarotor x"
        "COM_RC_IN_MODE": ShimParam(4, 0, 4),  # 4 = no RC: stops QGC's "no RC" prearm complaints
        "NAV_DLL_ACT": ShimParam(0, 0, 6),
    }


def is_int32(name: str) -> bool:
    return name in _INT32_NAMES or name.endswith(_INT32_SUFFIXES) or name.startswith(_INT32_PREFIXES)


def encode_value(value: float, ptype: int) -> float:
    """The float PARAM_VALUE carries for `value` (PX4 bytewise encoding for INT32)."""
    if ptype == PARAM_TYPE_INT32:
        return float(struct.unpack("<f", struct.pack("<i", int(value)))[0])
    return float(value)


def decode_value(raw: float, sent_type: int, ptype: int) -> float | None:
    """The value a PARAM_SET means, or None if it cannot be one of ours.

    A client that says INT32 sends the int bytewise (MAVSDK, QGC). A client that says REAL32 for one of
    our INT32 parameters has cast the number (MAVProxy and simple scripts do); accept it if integral.
    """
    if not math.isfinite(raw) and not (sent_type == PARAM_TYPE_INT32 and ptype == PARAM_TYPE_INT32):
        return None
    if ptype == PARAM_TYPE_INT32:
        if sent_type in (PARAM_TYPE_INT32, mavlink2.MAV_PARAM_TYPE_UINT32):
            (ival,) = struct.unpack("<i", struct.pack("<f", raw))
            return float(ival)
        return float(raw) if float(raw).is_integer() else None
    return float(raw)


class ParamTable:
    """Names, indices, types and values of the parameters the autopilot serves."""

    def __init__(self, vehicle: VehicleAPI, sysid: int) -> None:
        self._vehicle = vehicle
        self._shim = shim_defaults(sysid)
        self._vehicle_names = set(vehicle.get_params())
        self._shim_values = {n: p.default for n, p in self._shim.items() if n not in self._vehicle_names}
        self.names: list[str] = sorted(self._vehicle_names | set(self._shim_values))
        self.index = {n: i for i, n in enumerate(self.names)}
        self.types = {n: PARAM_TYPE_INT32 if is_int32(n) else PARAM_TYPE_REAL32 for n in self.names}

    def __len__(self) -> int:
        return len(self.names)

    def get(self, name: str) -> float:
        if name in self._shim_values:
            return self._shim_values[name]
        return float(self._vehicle.get_params()[name])

    def set(self, name: str, value: float) -> None:
        """Store a value; raises ValueError (with the reason) when it is refused."""
        if name in self._shim_values:
            spec = self._shim[name]
            if spec.read_only:
                raise ValueError(f"{name} is read-only")
            if not spec.lo <= value <= spec.hi:
                raise ValueError(f"{name}={value:g} out of range {spec.lo:g}..{spec.hi:g}")
            self._shim_values[name] = value
            return
        self._vehicle.set_param(name, value)

    def encode(self, mav: object, name: str) -> object:
        """The PARAM_VALUE message for one parameter."""
        ptype = self.types[name]
        return mav.param_value_encode(  # type: ignore[attr-defined]
            name.encode("ascii"), encode_value(self.get(name), ptype), ptype, len(self.names), self.index[name]
        )
