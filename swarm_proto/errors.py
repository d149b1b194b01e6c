"""One root for every error the project raises on purpose; subclasses say who can fix it. The SMI's errors are
here because every SMI node raises them (the codec here, the bus and SecOC in sitl_core, the FMU's parameters)."""

from __future__ import annotations


class SwarmError(Exception):
    """Root of every error raised on purpose by the project's packages."""


class UserError(SwarmError):
    """Something the user can fix (a flag, a file, a scenario value); printed by the CLI as one line."""


class SmiConfigError(UserError, ValueError):
    """An SMI bus URL, key file or FMU parameter is unusable; the message says what to change."""


class SmiBackendUnavailable(SmiConfigError):
    """The requested CAN backend cannot run on this host (e.g. socketcan without AF_CAN)."""


class SmiCodecError(SwarmError, ValueError):
    """A frame that does not match the DBC (unknown id, wrong length)."""
