"""Errors of the fmu_gateway package: one root under the project's (`swarm_proto.errors`). The SMI's own
(`SmiConfigError`, `SmiBackendUnavailable`, `SmiCodecError`) are in `swarm_proto.errors`: every SMI node raises them."""

from __future__ import annotations

from swarm_proto.errors import SwarmError


class FmuGatewayError(SwarmError):
    """Root of every error raised on purpose by fmu_gateway."""
