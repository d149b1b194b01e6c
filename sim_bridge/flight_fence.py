"""The flight core's own geofence, with PX4's GF_* semantics. PURE.

This is the flight-critical core's layer of H-01 ("Flight Core enforces geofencing limits"), independent
of the companion and of the FMU: the autopilot compares its own position estimate with a cylinder around
home and, on a breach, takes the action GF_ACTION names, as PX4 does.

- `GF_MAX_HOR_DIST` (m, 0 = off): horizontal distance from home; `GF_MAX_VER_DIST` (m, 0 = off): height
  above home.
- `GF_ACTION` (PX4's values): 0 none, 1 warning (a CRITICAL STATUSTEXT), 2 hold (AUTO_LOITER), 3 return
  (AUTO_RTL), 4 flight termination, 5 land (AUTO_LAND). Termination kills the motors, so, as in PX4, it
  is disabled by the circuit breaker `CBRK_FLIGHTTERM` (121212, the default, disables it); with the
  breaker engaged a termination action lands instead, and says so.

While the vehicle is outside, the action is held: a mode the action outranks (offboard, mission) is
taken back at the next guidance step, so a companion cannot fly it further out by re-entering offboard.
A mode that outranks the action is left alone (an FMU-imposed LAND is never turned into a hold). The
operator keeps the modes at or above the action's rank: with a hold action, a reposition (a hold at a
new point) brings the vehicle back inside. The warning is sent once per breach, on the way out.

A position that is not finite cannot be shown inside the fence and counts as a breach (fail closed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

from swarm_proto.vehicle import FlightMode

CBRK_FLIGHTTERM_ENGAGED = 121212.0  # PX4's magic value: flight termination disabled


class GfAction(IntEnum):
    NONE = 0
    WARN = 1
    LOITER = 2
    RTL = 3
    TERMINATE = 4
    LAND = 5


# How far a mode outranks another when it comes to leaving the vehicle alone (higher = more final).
_RANK = {FlightMode.AUTO_LOITER: 1, FlightMode.AUTO_RTL: 2, FlightMode.AUTO_LAND: 3}
_ACTION_MODE = {GfAction.LOITER: FlightMode.AUTO_LOITER, GfAction.RTL: FlightMode.AUTO_RTL,
                GfAction.LAND: FlightMode.AUTO_LAND}


def breach(n: float, e: float, alt_rel: float, max_hor: float, max_ver: float) -> str | None:
    """Why the position (north, east, height above home; m) is outside the fence, or None if inside."""
    if not (math.isfinite(n) and math.isfinite(e) and math.isfinite(alt_rel)):
        return "position not finite"
    if max_hor > 0.0 and math.hypot(n, e) > max_hor:
        return f"max distance {max_hor:g} m exceeded"
    if max_ver > 0.0 and alt_rel > max_ver:
        return f"max altitude {max_ver:g} m exceeded"
    return None


@dataclass(frozen=True)
class FenceResponse:
    mode: FlightMode | None = None  # the mode to enter, if any
    terminate: bool = False
    texts: tuple[str, ...] = ()  # CRITICAL STATUSTEXTs to send (each within MAVLink's 50 characters)


def respond(reason: str | None, was_breached: bool, action: GfAction, mode: FlightMode,
            cbrk_flightterm: float) -> FenceResponse:
    """What the flight core does this step: `reason` from `breach()`, `was_breached` the last step's verdict."""
    if reason is None or action is GfAction.NONE:
        return FenceResponse()
    texts: tuple[str, ...] = () if was_breached else (f"Geofence: {reason}",)
    if action is GfAction.WARN:
        return FenceResponse(texts=texts)
    if action is GfAction.TERMINATE:
        if cbrk_flightterm != CBRK_FLIGHTTERM_ENGAGED:
            return FenceResponse(terminate=not was_breached, texts=texts and (*texts, "Geofence: flight termination"))
        action = GfAction.LAND
        texts = texts and (*texts, "Geofence: termination disabled, landing")
    target = _ACTION_MODE[action]
    if _RANK.get(mode, 0) >= _RANK[target]:
        return FenceResponse(texts=texts)
    return FenceResponse(mode=target, texts=texts)


def action_of(value: float) -> GfAction:
    """GF_ACTION as the enum; the parameter's own range check admits only 0..5 integers."""
    return GfAction(int(value))
