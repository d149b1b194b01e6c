"""The FMU's supervisory actions and what it imposes, as FMU_SUPERVISORY and FMU_SCM_STATUS carry them.

`Action` is the vocabulary: its flight modes (NONE, HOLD, RTB, LAND) are the ModeCmd VAL_ table of the DBC,
its constraints (envelope, allocation, standby flight computer, ESC cut) travel as their own signals.
`Supervision` is one frame's content. Which fault demands which action is the FMU's policy
(`fmu_gateway.contracts`).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class Action(enum.IntEnum):
    """Supervisory actions, ordered by severity (a later one takes precedence)."""

    NONE = 0
    ENFORCE_SAFE_ENVELOPE = 1
    DEGRADED_ALLOCATION = 2
    HOLD = 3
    RTB = 4
    LAND = 5
    SWITCH_FC = 6  # a constraint like the allocation (not a flight mode): the standby flight computer flies
    CUT_ESC = 7  # a constraint: the supply of a motor's ESC is cut (cause "motor:<n>")


MODE_ACTIONS = (Action.HOLD, Action.RTB, Action.LAND)


@dataclass(frozen=True)
class Supervision:
    """What the FMU imposes on the flight core; the content of FMU_SUPERVISORY."""

    mode: Action = Action.NONE  # NONE, HOLD, RTB or LAND
    envelope: bool = False
    v_safe: float = 0.0
    allocation: bool = False
    motor_mask: int = 0
    rtb_alt: float = 0.0
    fc_backup: bool = False  # the standby flight computer drives the motors (FC_OUTPUT)
    esc_cut: int = 0  # bit i: ESC i+1 without supply (MOTOR_STUCK_ON)

    @property
    def failed_motor(self) -> int | None:
        """Lowest masked motor (the one hex-to-quad is built around), None if none."""
        for i in range(6):
            if self.motor_mask & (1 << i):
                return i + 1
        return None

    def actions(self) -> list[Action]:
        """Active actions, most severe first."""
        out: list[Action] = [self.mode] if self.mode is not Action.NONE else []
        if self.fc_backup:
            out.append(Action.SWITCH_FC)
        if self.esc_cut:
            out.append(Action.CUT_ESC)
        if self.allocation:
            out.append(Action.DEGRADED_ALLOCATION)
        if self.envelope:
            out.append(Action.ENFORCE_SAFE_ENVELOPE)
        return out
