"""What a companion knows of a vehicle through MAVLink: PX4's flight modes (HEARTBEAT custom_mode)."""

from __future__ import annotations

import enum


class FlightMode(enum.Enum):
    """PX4 flight modes the shim exposes. Value = (main_mode, sub_mode) of PX4's custom_mode."""

    MANUAL = (1, 0)
    POSCTL = (3, 0)
    AUTO_READY = (4, 1)
    AUTO_TAKEOFF = (4, 2)
    AUTO_LOITER = (4, 3)
    AUTO_MISSION = (4, 4)
    AUTO_RTL = (4, 5)
    AUTO_LAND = (4, 6)
    OFFBOARD = (6, 0)

    @property
    def custom_mode(self) -> int:
        main, sub = self.value
        return (main << 16) | (sub << 24)

    @classmethod
    def from_main_sub(cls, main: int, sub: int) -> FlightMode | None:
        for m in cls:
            # Only AUTO (4) uses the sub mode; PX4 ignores it for the others.
            if m.value == (main, sub) or (main != 4 and m.value[0] == main):
                return m
        return None

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> FlightMode | None:
        """The mode of a HEARTBEAT's custom_mode (main << 16 | sub << 24), None if not one of these."""
        return cls.from_main_sub((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)
