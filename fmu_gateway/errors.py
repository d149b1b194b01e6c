"""Errors of the fmu_gateway package: one root under the project's (`swarm_proto.errors`), a few kinds a
caller may want to tell apart."""

from __future__ import annotations

from swarm_proto.errors import SwarmError, UserError


class FmuGatewayError(SwarmError):
    """Root of every error raised on purpose by fmu_gateway."""


class SmiConfigError(FmuGatewayError, UserError, ValueError):
    """An SMI bus URL, key file or parameter is unusable; the message says what to change."""


class SmiBackendUnavailable(SmiConfigError):
    """The requested CAN backend cannot run on this host (e.g. socketcan without AF_CAN)."""


class SmiCodecError(FmuGatewayError, ValueError):
    """A frame that does not match the DBC (unknown id, wrong length)."""
