"""The vehicle's parameters and the checks every command argument passes: pure, no vehicle needed.

`PARAM_SPECS`: PX4 names where PX4 has the parameter, SIM_* for the simulated airframe (name -> default,
range, meaning, INT32 or not); the autopilot shim serves them as PARAM_VALUE. `check_param` refuses a value
the vehicle must not take, `finite` a command argument that is not a finite number.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class ParamSpec:
    default: float
    lo: float
    hi: float
    doc: str
    integer: bool = False  # an INT32 parameter in PX4: only whole values


# PX4 names where PX4 has the parameter; SIM_* for the simulated airframe itself.
PARAM_SPECS: dict[str, ParamSpec] = {
    "MIS_TAKEOFF_ALT": ParamSpec(10.0, 0.5, 500.0, "takeoff altitude above home, m"),
    "RTL_RETURN_ALT": ParamSpec(30.0, 0.0, 500.0, "RTL cruise altitude above home, m"),
    "MPC_XY_CRUISE": ParamSpec(5.0, 0.5, 20.0, "horizontal speed in AUTO modes, m/s"),
    "MPC_XY_VEL_MAX": ParamSpec(12.0, 0.5, 20.0, "horizontal speed limit, m/s"),
    "MPC_Z_VEL_MAX_UP": ParamSpec(3.0, 0.5, 8.0, "climb rate limit, m/s"),
    "MPC_Z_VEL_MAX_DN": ParamSpec(1.5, 0.5, 4.0, "descent rate limit, m/s"),
    "MPC_TKO_SPEED": ParamSpec(1.5, 0.5, 5.0, "takeoff climb rate, m/s"),
    "MPC_LAND_SPEED": ParamSpec(0.7, 0.2, 2.0, "final landing descent rate, m/s"),
    "MPC_LAND_ALT1": ParamSpec(5.0, 0.5, 50.0, "below this height the descent slows to MPC_LAND_SPEED, m"),
    "MPC_ACC_HOR": ParamSpec(10.0, 0.5, 15.0, "velocity-setpoint slew, m/s^2 (10: setpoints pass as in PX4 offboard)"),
    # 28 deg (PX4: 45) keeps manoeuvre peaks under the paper's 30 deg containment line.
    "MPC_TILTMAX_AIR": ParamSpec(28.0, 10.0, 60.0, "tilt limit, deg"),
    "NAV_ACC_RAD": ParamSpec(1.0, 0.2, 50.0, "default waypoint acceptance radius, m"),
    "COM_DISARM_LAND": ParamSpec(2.0, 0.0, 20.0, "auto-disarm this long after touchdown, s (0: at once)"),
    "COM_DISARM_PRFLT": ParamSpec(10.0, 0.0, 60.0, "auto-disarm if armed but not taken off, s (0: never)"),
    "COM_OF_LOSS_T": ParamSpec(0.5, 0.1, 10.0, "offboard setpoint timeout before hold, s"),
    "SYS_FAILURE_EN": ParamSpec(0.0, 0.0, 1.0, "allow MAV_CMD_INJECT_FAILURE (checked by the shim)"),
    # The flight core's own geofence (sim_bridge.flight_fence), PX4 names, ranges and defaults.
    "GF_ACTION": ParamSpec(1.0, 0.0, 5.0, "geofence breach: 0 none, 1 warn, 2 hold, 3 return, 4 terminate, 5 land",
                           integer=True),
    "GF_MAX_HOR_DIST": ParamSpec(0.0, 0.0, 10000.0, "geofence: max horizontal distance from home, m (0: off)"),
    "GF_MAX_VER_DIST": ParamSpec(0.0, 0.0, 10000.0, "geofence: max height above home, m (0: off)"),
    "CBRK_FLIGHTTERM": ParamSpec(121212.0, 0.0, 121212.0, "121212: flight termination disabled (PX4 breaker)",
                                 integer=True),
    "SIM_MOTOR_TAU": ParamSpec(0.05, 0.005, 0.5, "motor rpm time constant, s"),
    "SIM_MOTOR_TMAX": ParamSpec(40.0, 20.0, 80.0, "thrust of one motor at full rpm, N"),
    "SIM_BAT_CAP": ParamSpec(16000.0, 1000.0, 50000.0, "battery capacity, mAh"),
    "SIM_GPS_UERE": ParamSpec(0.6, 0.05, 5.0, "GNSS horizontal error per unit HDOP, m"),
}


def check_param(name: str, value: float) -> None:
    """Refuse an unknown name, a value that is not a finite number in its range, or a fraction for an INT32."""
    spec = PARAM_SPECS.get(name)
    if spec is None:
        raise ValueError(f"unknown parameter {name!r}")
    if not isinstance(value, int | float) or not math.isfinite(value) or not spec.lo <= value <= spec.hi:
        raise ValueError(f"{name} must be {spec.lo:g}..{spec.hi:g} ({spec.doc}), got {value!r}")
    if spec.integer and value != int(value):
        raise ValueError(f"{name} must be a whole number ({spec.doc}), got {value!r}")


def finite(name: str, v: float) -> float:
    """`v` as a float; ValueError (naming `name`) if it is not a number or not finite (fail closed)."""
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {v!r}") from None
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {v!r}")
    return x
