# Image for one swarm-sitl component (sim_bridge, fmu_gateway, companion) or the GCS relay.
# Built by docker-compose.yml (`swarm-sitl compose --agents N`); the entrypoint picks the SMI transport.
#
# Two stages. `build` installs the project and its runtime dependencies (binary wheels; nothing is
# compiled) into a virtual environment and generates the mesh dialect there. The final stage is a fresh
# base with iproute2 and that environment: no pip cache, no build tools, no sources, no tests of the
# dependencies, and no keys (the root .dockerignore is an allowlist; keys are docker secrets at run time).
#
# The containers run the components and the world (relay, faults, run folder, report.html: matplotlib);
# scipy, which only `swarm-sitl analyze` imports, is left out. To have it:
#   docker build --build-arg SKIP_PACKAGES= -f docker/Dockerfile -t swarm-sitl:latest .

FROM python:3.11-slim AS build
ARG SKIP_PACKAGES="scipy"
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PATH=/opt/venv/bin:$PATH
RUN python -m venv /opt/venv
WORKDIR /src
# The dependencies first, in their own layer: rebuilt only when pyproject.toml changes.
COPY pyproject.toml ./
RUN python -c "import re, sys, tomllib; skip = sys.argv[1].split(); \
deps = tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']; \
print(*(d for d in deps if re.split('[^A-Za-z0-9_.-]', d)[0].lower() not in skip), sep='\n')" "$SKIP_PACKAGES" \
      > requirements.txt \
 && cat requirements.txt \
 && pip install --prefer-binary -r requirements.txt
COPY sitl_core ./sitl_core
COPY sim_bridge ./sim_bridge
COPY fmu_gateway ./fmu_gateway
COPY companion ./companion
COPY swarm_proto ./swarm_proto
COPY swarm_sitl ./swarm_sitl
COPY docker/entrypoint.sh /opt/venv/bin/swarm-sitl-entrypoint
# Outside /src, so that the dialect is generated into the installed package, not into the sources.
# The dependencies' own test suites and the venv's pip are not needed at run time.
RUN pip install --no-deps . \
 && cd / && python -c "from companion.dialect import load_dialect; load_dialect()" \
 && site=$(python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])") \
 && for p in numpy scipy matplotlib; do [ ! -d "$site/$p" ] || find "$site/$p" -depth -type d -name tests -exec rm -rf {} +; done \
 && python -m pip uninstall -y -q pip setuptools \
 && chmod 0755 /opt/venv/bin/swarm-sitl-entrypoint

FROM python:3.11-slim
# iproute2: the entrypoint creates vcan0 where the host allows it (NET_ADMIN + vcan module).
# The apt caches go too (python:3.11-slim's apt config skips the .bin caches; other bases may not).
RUN apt-get update \
 && apt-get install -y --no-install-recommends iproute2 \
 && apt-get clean \
 && rm -rf /var/lib/apt/lists/* /var/cache/apt/*.bin /var/log/apt /var/log/dpkg.log
COPY --from=build /opt/venv /opt/venv
COPY scenarios /opt/swarm-sitl/scenarios
WORKDIR /opt/swarm-sitl

# Root inside the container: the sim container creates vcan0 (NET_ADMIN) in the agent's namespace.

# Built-in scenarios by name, wherever the package is installed.
ENV PATH=/opt/venv/bin:$PATH \
    SWARM_SITL_SCENARIOS=/opt/swarm-sitl/scenarios \
    PYTHONUNBUFFERED=1 \
    MPLBACKEND=Agg

# Every component and the relay import in this image (fails the build, not the first `up`).
RUN python -B -c "import sim_bridge.process, fmu_gateway.__main__, companion.__main__, swarm_sitl.node, swarm_sitl.node_faults, swarm_sitl.compose, swarm_sitl.compose_world, swarm_sitl.report"

ENTRYPOINT ["/opt/venv/bin/swarm-sitl-entrypoint"]
CMD ["swarm-sitl", "--help"]
