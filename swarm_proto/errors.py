"""One root for every error the project raises on purpose; subclasses say who can fix it."""

from __future__ import annotations


class SwarmError(Exception):
    """Root of every error raised on purpose by the project's packages."""


class UserError(SwarmError):
    """Something the user can fix (a flag, a file, a scenario value); printed by the CLI as one line."""
