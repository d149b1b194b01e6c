# Image for one swarm-sitl component (sim_bridge, fmu_gateway, companion) or the GCS relay.
# Built by docker-compose.yml (`swarm-sitl compose --agents N`); the entrypoint picks the SMI transport.
FROM python:3.11-slim

# iproute2: the entrypoint creates vcan0 where the host allows it (NET_ADMIN + vcan module).
RUN apt-get update \
 && apt-get install -y --no-install-recommends iproute2 \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/swarm-sitl
# Only the sources: keys/ and runs/ of the build context never enter the image.
COPY pyproject.toml ./
COPY sitl_core ./sitl_core
COPY sim_bridge ./sim_bridge
COPY fmu_gateway ./fmu_gateway
COPY companion ./companion
COPY swarm_sitl ./swarm_sitl
COPY scenarios ./scenarios
COPY docker/entrypoint.sh /usr/local/bin/swarm-sitl-entrypoint
# The mesh dialect is generated once at build time (mavgen), not by every container at start.
RUN pip install --no-cache-dir -e . \
 && python -c "from companion.dialect import load_dialect; load_dialect()" \
 && chmod 0755 /usr/local/bin/swarm-sitl-entrypoint

# Root inside the container: the sim container creates vcan0 (NET_ADMIN) in the agent's namespace.

# Built-in scenarios by name, wherever the package is installed.
ENV SWARM_SITL_SCENARIOS=/opt/swarm-sitl/scenarios \
    PYTHONUNBUFFERED=1 \
    MPLBACKEND=Agg

ENTRYPOINT ["/usr/local/bin/swarm-sitl-entrypoint"]
CMD ["swarm-sitl", "--help"]
