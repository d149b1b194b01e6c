"""docker-compose for N agents, whose own nodes play their agents' scenario faults, and the world service
that relays MAVLink between the vehicles and every ground station and keeps the run folder.

Per agent X (service names ``agent-x-sim``, ``agent-x-fmu``, ``agent-x-scm``) the three components run
in three containers that share the sim container's network namespace (``network_mode: service:…``), as
the three processes of one vehicle share its internal network. The SMI there is ``socketcan://vcan0``
when the entrypoint could create vcan (host has the module, the sim container has NET_ADMIN), else
``udpmc://`` on an interface-local (ff11::) group, which stays inside that namespace. The swarm mesh goes
between agents by unicast to the peers' service names (container networks carry multicast poorly and
overlay networks not at all): there is no Mesh Hub, so no route is learned from frames and none can be
stolen by a container signing in another agent's name (the real-time launcher binds its hub's routes
instead, swarm_sitl.hub_routes). Docker disables IPv6 in containers on a bridge without IPv6
(``net.ipv6.conf.{all,lo}.disable_ipv6=1``), which the ff11:: SMI needs: each sim service sets both
sysctls to 0 for its namespace. Keys are docker secrets from ``./keys/`` (``swarm-sitl keys``; never
committed), each container getting only the keys it needs, under ``/run/secrets/``.

The ``gcs-relay`` service runs ``swarm-sitl node world`` (swarm_sitl.compose_world): vehicle i's GCS link
lands on its port 15500+10i, ground stations send to its 14550 (each agent's faults are played at their
times by that agent's own nodes, swarm_sitl.node_faults), and the run folder is written to ``./runs/<scenario>-<time>/`` (bind-mounted at /runs in every container: the
nodes write their events, tlogs and SMI captures there) when the scenario's duration is reached or on
``docker-compose down``, which stops it last (every sim depends on it; ``stop_grace_period`` leaves it
time to write the report).

When the scenario flies the reactive OD&CAS layer (``[odcas] reactive``), the world plays every agent's
proximity sensor on the vehicles' telemetry (swarm_sitl.sensor_feed, as ``swarm-sitl run``'s launcher) and
sends each scan over the ``swarm`` bridge network (it stays on the host) from its fixed feed port
(``gcs-relay:15491``, Ports.feed) to agent i's namespace, ``agent-x-sim:15505+10i`` (Ports.sensor, the world's
``--sensor-to``); the companion binds that port on the namespace's interface (``--sensor-host 0.0.0.0``) and
takes scans from the world's address alone (``--sensor-from gcs-relay:15491``, resolved when it starts).
The companion containers run without NET_RAW (``cap_drop``), so none can send from a forged source address.

Ports published on the host's loopback: ``14540+i`` (MAVSDK, ``udpout://127.0.0.1:14540+i``) on agent
i's sim, and 14550 on ``gcs-relay`` (QGroundControl: a UDP link to server 127.0.0.1:14550).

The scenario: a built-in flown as is goes by name (the image has the built-ins); any other (a file, or a
built-in adapted to ``--agents``) is embedded in the compose file (``x-scenario``) and written by the
entrypoint to ``/run/swarm-sitl/scenario.toml`` in each container, so the containers need no host file.

Public API:
- `render_compose(agents, image=IMAGE, scenario=DEFAULT_SCENARIO, keys_dir="./keys", publish_host="127.0.0.1",
  scenario_toml=None, context=".", runs_dir="./runs", host_port_offset=0) -> str` (deterministic; the
  committed docker-compose.yml is `render_compose(4)`).
- `plan_compose(scenario=None, agents=None) -> ComposePlan`: what `swarm-sitl compose --scenario --agents`
  renders; a scenario whose ``agents.count`` differs from ``--agents`` is refused (ScenarioError).
- `compose_main(args) -> int`: the `swarm-sitl compose` command (its options are in swarm_sitl/cli.py); with
  `--stack` or `--k8s` the CLI runs `swarm_sitl.deploy.deploy_main` (swarm-mode stack, Kubernetes) instead.
- `component_command(component, agent, scenario, reactive=False) -> list[str]`, `sensor_options(agent,
  feed_host=WORLD_SERVICE) -> list[str]`,
  `world_command(scenario, sensor_to=()) -> list[str]`, `sensor_targets(agents) -> list[str]`,
  `api_port(agent) -> int`, `sim_service(agent) -> str`, `COMPONENTS`, `MESH_PORT`, `GCS_PORT`, `WORLD_SERVICE`.
- `secret_names(agent) -> dict[str, str]` (secret name -> file name inside /run/secrets).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass

from sitl_core.keys import HOLDERS, KINDS, LAUNCHER_KINDS, PUBLIC_KINDS, key_name
from swarm_sitl.realtime import Ports
from swarm_sitl.scenario import (
    DEFAULT_SCENARIO,
    ScenarioError,
    agent_id,
    load_scenario,
    parse_scenario,
    scenario_to_toml,
    scenarios_dir,
    with_agents,
)

IMAGE = "swarm-sitl:latest"
GCS_PORT = 14550  # QGroundControl
API_PORT = 14540  # + i: MAVSDK / offboard API of agent i
MESH_PORT = 14600  # companion <-> companion, unicast between agents' namespaces
COMPONENTS = ("sim", "fmu", "scm")
WORLD_SERVICE = "gcs-relay"  # the world (swarm_sitl.compose_world): relay, faults, proximity sensors, run folder
SECRETS_DIR = "/run/secrets"
SCENARIO_FILE = "/run/swarm-sitl/scenario.toml"  # where the entrypoint writes an embedded scenario
RUNS_MOUNT = "/runs"  # ./runs on the host: the run folder of every container
WORLD_STOP_GRACE = "90s"  # down: the world merges the events and draws the report after the agents stopped
MAX_AGENTS = 26 * 27
# The ff11:: SMI fallback needs IPv6, which Docker turns off in containers on a bridge without it.
IPV6_SYSCTLS = {"net.ipv6.conf.all.disable_ipv6": "0", "net.ipv6.conf.lo.disable_ipv6": "0"}

# One place that says how each component is started; options the lead's launcher uses too.
_COMPONENT_SUBCOMMAND = {"sim": "sim_bridge", "fmu": "fmu_gateway", "scm": "companion"}


def api_port(agent: int) -> int:
    """PX4's 14540+i; from the 11th agent on 14700+i, since 14540+10 would be the QGC port."""
    return API_PORT + agent if API_PORT + agent < GCS_PORT else 14700 + agent


def sim_service(agent: int) -> str:
    """Agent `agent`'s sim service: the owner of its network namespace, so the name its fmu and scm are reached by."""
    return f"agent-{agent_id(agent).lower()}-sim"


def sensor_targets(agents: int) -> list[str]:
    """Where the world sends each agent's proximity scans: HOST:PORT of agent i's companion, by index."""
    return [f"{sim_service(i)}:{Ports().sensor(i)}" for i in range(agents)]


def component_command(component: str, agent: int, scenario: str, reactive: bool = False) -> list[str]:
    """The process of one component of agent `agent` (0-based), as the entrypoint execs it; `reactive`: the
    scenario flies the reactive OD&CAS layer, so the companion takes the world's proximity scans."""
    base = ["swarm-sitl", "node", _COMPONENT_SUBCOMMAND[component], "--agent", str(agent), "--scenario", scenario,
            "--keys", SECRETS_DIR]  # fmt: skip
    if component == "sim":
        base += ["--api-url", f"udpin://0.0.0.0:{api_port(agent)}",
                 "--gcs-url", f"udpout://gcs-relay:{Ports().relay(agent)}"]  # fmt: skip
    if component == "scm":
        base += ["--mesh-bind", f"0.0.0.0:{MESH_PORT}"]
        base += sensor_options(agent) if reactive else []
    return base + ["--runs", RUNS_MOUNT]


def sensor_options(agent: int, feed_host: str = WORLD_SERVICE) -> list[str]:
    """The companion's proximity-sensor wire: its port on its namespace's interface, and the world's feed
    (`feed_host`, the name its address resolves by; swarm_sitl.deploy gives its own) the one source."""
    return ["--sensor-port", str(Ports().sensor(agent)), "--sensor-host", "0.0.0.0",
            "--sensor-from", f"{feed_host}:{Ports().feed}"]  # fmt: skip


def world_command(scenario: str, sensor_to: Sequence[str] = ()) -> list[str]:
    """The world (gcs-relay service): relay, fault injection, run folder (swarm_sitl.compose_world), and with
    `sensor_to` (sensor_targets) every agent's proximity sensor, each scan sent to its companion."""
    out = ["swarm-sitl", "node", "world", "--scenario", scenario, "--runs", RUNS_MOUNT, "--gcs-listen",
           f"0.0.0.0:{GCS_PORT}"]  # fmt: skip
    return out + (["--sensor-to", ",".join(sensor_to)] if sensor_to else [])


def _secret(kind: str, agent: int | None) -> tuple[str, str]:
    """(docker secret name, file name under /run/secrets) of one key."""
    f = key_name(kind, agent)
    return f.replace(".key", "").replace(".", "_").replace("-", "_"), f


def secret_names(agent: int) -> dict[str, str]:
    """Every secret of agent `agent` (and the swarm key), name -> file name. Never the launcher's own keys
    (LAUNCHER_KINDS: the Mesh Hub's control key; compose has no hub), so no container can be given one."""
    out = dict([_secret("swarm", None)])
    out.update(_secret(k, agent) for k in KINDS if k != "swarm" and k not in LAUNCHER_KINDS)
    return out


def _needs(component: str, agent: int, agents: int) -> list[str]:
    """Only the keys of this component's trust boundaries (sitl_core.keys.HOLDERS): the companion never gets
    a key of the FMU <-> vehicle frames or of the autopilot's link; only it holds the swarm key; every
    companion reads every agent's public keys to check attestations and claims."""
    part = {"sim": "vehicle", "fmu": "fmu", "scm": "companion"}[component]
    names = [_secret(k, None if k == "swarm" else agent)[0] for k in HOLDERS[part]]
    if part == "companion":
        names += [_secret(k, j)[0] for j in range(agents) for k in PUBLIC_KINDS]
    return names


def _q(s: str) -> str:
    """YAML double-quoted scalar (safe for ':' and spaces)."""
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


@dataclass(frozen=True)
class _Render:
    """What every service of one file shares."""

    agents: int
    image: str
    scenario: str  # as the containers load it (a built-in's name or SCENARIO_FILE)
    embedded: bool
    publish_host: str
    context: str
    runs_dir: str
    host_port_offset: int
    reactive: bool  # the scenario flies the reactive OD&CAS layer: the world feeds the companions' sensors

    def common(self) -> list[str]:
        return [f"    image: {self.image}", "    build:", f"      context: {self.context}",
                "      dockerfile: docker/Dockerfile", "    init: true", "    volumes:",
                f"      - {_q(f'{self.runs_dir}:{RUNS_MOUNT}')}"]  # fmt: skip

    def publish(self, port: int) -> str:
        return f"      - {_q(f'{self.publish_host}:{port + self.host_port_offset}:{port}/udp')}"


def _service(component: str, agent: int, r: _Render) -> list[str]:
    a, agents = agent_id(agent).lower(), r.agents
    name = f"agent-{a}-{component}"
    peers = ",".join(f"{sim_service(j)}:{MESH_PORT}" for j in range(agents) if j != agent)
    env = {"SWARM_SITL_AGENT": str(agent), "SWARM_SITL_COMPONENT": component, "SWARM_SITL_SMI": "auto"}
    if component == "scm":
        env["SWARM_SITL_MESH_PEERS"] = peers
    env_lines = [f"      {k}: {_q(v)}" for k, v in env.items()]
    if r.embedded:
        env_lines.append("      SWARM_SITL_SCENARIO_TOML: *scenario")
    out = [f"  {name}:", *r.common()]
    if component == "sim":
        # The namespace owner: the fmu/scm containers join it, so its sysctls are theirs too.
        out += ["    hostname: " + name, "    cap_add:", "      - NET_ADMIN", "    sysctls:"]
        out += [f"      {k}: {_q(v)}" for k, v in IPV6_SYSCTLS.items()]
        out += ["    networks:", "      - swarm", "    depends_on:", "      - gcs-relay",  # its GCS link resolves the name
                "    ports:", r.publish(api_port(agent))]  # fmt: skip
    else:
        prev = "sim" if component == "fmu" else "fmu"
        out += [f"    network_mode: {_q('service:agent-' + a + '-sim')}", "    depends_on:", f"      - agent-{a}-{prev}"]
        if component == "scm":  # it resolves its mesh peers' names when it starts: they must exist by then
            out += [f"      - agent-{agent_id(j).lower()}-sim" for j in range(agents) if j != agent]
            # No raw sockets: a hostile companion cannot forge another's source address on the bridge (the
            # world's feed address its peers' sensors are pinned to, --sensor-from); it needs none.
            out += ["    cap_drop:", "      - NET_RAW"]
    out += ["    environment:"] + env_lines
    out += ["    command:"] + [f"      - {_q(c)}" for c in component_command(component, agent, r.scenario, r.reactive)]
    out += ["    secrets:"]
    targets = {}
    for j in range(agents):
        targets.update(secret_names(j))
    for s in _needs(component, agent, agents):
        out += [f"      - source: {s}", f"        target: {targets[s]}"]
    out += ["    restart: \"no\""]  # a crashed component is reported, not silently restarted
    return out


def _world_service(r: _Render) -> list[str]:
    out = [f"  {WORLD_SERVICE}:", *r.common(), "    networks:", "      - swarm", "    ports:", r.publish(GCS_PORT),
           "    environment:", '      SWARM_SITL_COMPONENT: "world"']  # fmt: skip
    if r.embedded:
        out.append("      SWARM_SITL_SCENARIO_TOML: *scenario")
    out += ["    command:"] + [f"      - {_q(c)}" for c in world_command(r.scenario, sensor_targets(r.agents) if r.reactive else ())]
    return out + [f"    stop_grace_period: {WORLD_STOP_GRACE}", '    restart: "no"']


def _yaml_block(text: str) -> list[str]:
    """A YAML literal block scalar (``|``) of `text`, indented for a top-level key."""
    body = text if text.endswith("\n") else text + "\n"
    return ["  " + line if line else "" for line in body.splitlines()]


def render_compose(
    agents: int, image: str = IMAGE, scenario: str = DEFAULT_SCENARIO, keys_dir: str = "./keys",
    publish_host: str = "127.0.0.1", scenario_toml: str | None = None, context: str = ".",
    runs_dir: str = "./runs", host_port_offset: int = 0,
) -> str:  # fmt: skip
    """The compose file for `agents` agents; same inputs give the same bytes.

    `scenario` is what the containers load by name (a built-in of the image). With `scenario_toml`
    the scenario's text is embedded instead and the containers load it from SCENARIO_FILE; `scenario`
    then only names it in the header. `context` is the build context (the repository root), `runs_dir`
    the host directory of the run folders, `host_port_offset` shifts the published host ports (a second
    swarm or a test beside a live one)."""
    if not 1 <= agents <= MAX_AGENTS:
        raise ValueError(f"agents must be 1..{MAX_AGENTS}, got {agents}")
    embedded = scenario_toml is not None
    gcs, api0 = GCS_PORT + host_port_offset, API_PORT + host_port_offset
    what = f"{agents} agents, scenario {scenario}" + (" (embedded below)" if embedded else "")
    lines = [f"# Generated by `swarm-sitl compose` (swarm_sitl/compose.py): {what}; do not edit by hand.",
             "# Keys: run `swarm-sitl keys --agents N` first (writes ./keys/, never committed).",
             f"# QGroundControl: UDP link to 127.0.0.1:{gcs}.  MAVSDK agent i: udpout://127.0.0.1:<{api0}+i>",
             "# (14700+i from the 11th agent on); the containers listen, the client sends first.",
             f"# Run folder: {runs_dir}/<scenario>-<time>/, written at the end of the scenario or on `down`.",
             'version: "3.8"', ""]  # fmt: skip
    if scenario_toml is not None:
        lines += [f"# The scenario flown ({scenario}), written to {SCENARIO_FILE} by the entrypoint.",
                  "x-scenario: &scenario |"] + _yaml_block(scenario_toml) + [""]  # fmt: skip
    lines += ["services:"]
    sc = parse_scenario(scenario_toml) if scenario_toml is not None else load_scenario(scenario)
    r = _Render(agents, image, SCENARIO_FILE if embedded else scenario, embedded, publish_host, context, runs_dir,
                host_port_offset, sc.odcas.reactive)  # fmt: skip
    for i in range(agents):
        for c in COMPONENTS:
            lines += _service(c, i, r)
    lines += _world_service(r)
    lines += ["", "networks:", "  swarm:", "    driver: bridge", "", "secrets:"]
    every = dict([_secret("swarm", None)])
    for i in range(agents):
        every.update(secret_names(i))
    for s, f in every.items():
        lines += [f"  {s}:", f"    file: {keys_dir}/{f}"]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------- the `swarm-sitl compose` command


@dataclass(frozen=True)
class ComposePlan:
    """What `swarm-sitl compose` renders: the agent count, the scenario's name, its text when embedded."""

    agents: int
    scenario: str  # a built-in's name as the containers load it, or the name of the embedded scenario
    scenario_toml: str | None  # None: the containers load `scenario` by name from the image
    notes: tuple[str, ...] = ()  # what adapting the scenario to the agent count dropped


def _is_builtin_name(s: str) -> bool:
    """True when `load_scenario(s)` would read the built-in of that name (the image has it too)."""
    looks_like_path = s.endswith(".toml") or "/" in s or os.sep in s
    return not (looks_like_path and os.path.exists(s)) and (scenarios_dir() / f"{s}.toml").exists()


def plan_compose(scenario: str | None = None, agents: int | None = None) -> ComposePlan:
    """`--scenario` and `--agents` of `swarm-sitl compose`: neither gives the 4-agent default; only
    --scenario takes its agent count; only --agents adapts the default scenario (faults on agents that
    do not exist are dropped, see `notes`); both must agree, else ScenarioError naming agents.count."""
    sc = load_scenario(scenario or DEFAULT_SCENARIO)
    if agents is not None and not 1 <= agents <= MAX_AGENTS:
        raise ScenarioError(sc.source, "agents.count", f"--agents must be 1..{MAX_AGENTS}, got {agents}")
    if scenario is not None and agents is not None and agents != sc.agents.count:
        raise ScenarioError(
            sc.source, "agents.count",
            f"the scenario has {sc.agents.count} agents but --agents is {agents} "
            f"(give only one of them, or a scenario for {agents} agents)",
        )  # fmt: skip
    flown = with_agents(sc, agents) if agents is not None else sc
    if not 1 <= flown.agents.count <= MAX_AGENTS:
        raise ScenarioError(sc.source, "agents.count", f"compose supports 1..{MAX_AGENTS} agents, got {flown.agents.count}")
    name = scenario or DEFAULT_SCENARIO
    if flown is sc and _is_builtin_name(name):
        return ComposePlan(sc.agents.count, name, None, flown.notes)
    return ComposePlan(flown.agents.count, flown.name, scenario_to_toml(flown), flown.notes)


def compose_main(a: argparse.Namespace) -> int:
    """`swarm-sitl compose` (options defined in swarm_sitl/cli.py): writes the file, says what it adapted.
    With --stack or --k8s the CLI calls `swarm_sitl.deploy.deploy_main` instead."""
    plan = noted_plan(a)
    text = render_compose(plan.agents, scenario=plan.scenario, scenario_toml=plan.scenario_toml)
    if write_output(a.output, text):
        # Made here, by the user: docker would make a missing bind-mount source as root.
        os.makedirs(os.path.join(os.path.dirname(os.path.abspath(a.output)), "runs"), exist_ok=True)
        how = "embedded in the file" if plan.scenario_toml is not None else "built-in of the image"
        print(f"wrote {a.output} for {plan.agents} agents, scenario {plan.scenario} ({how}); run folders in ./runs/")
    return 0


def noted_plan(a: argparse.Namespace) -> ComposePlan:
    """The plan of `swarm-sitl compose`'s options; what it adapted printed on stderr."""
    plan = plan_compose(a.scenario, a.agents)
    for note in plan.notes:
        print(f"swarm-sitl compose: note: {note}", file=sys.stderr)
    return plan


def write_output(output: str, text: str) -> bool:
    """`text` to stdout for "-", else into the file `output`; True when a file was written."""
    if output == "-":
        sys.stdout.write(text)
        return False
    with open(output, "w", encoding="utf-8") as f:
        f.write(text)
    return True


if __name__ == "__main__":  # ``python -m swarm_sitl.compose …``: the same as `swarm-sitl compose`
    from swarm_sitl.cli import main  # a script's own entry, not an import of this module: no cycle

    raise SystemExit(main(["compose", *sys.argv[1:]]))
