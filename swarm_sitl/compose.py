"""docker-compose for N agents, and the small GCS relay that lets one QGroundControl see them all.

Per agent X (service names ``agent-x-sim``, ``agent-x-fmu``, ``agent-x-scm``) the three components run
in three containers that share the sim container's network namespace (``network_mode: service:…``), as
the three processes of one vehicle share its internal network. The SMI there is ``socketcan://vcan0``
when the entrypoint could create vcan (host has the module, the sim container has NET_ADMIN), else
``udpmc://`` on an interface-local (ff11::) group, which stays inside that namespace. The swarm mesh goes
between agents by unicast to the peers' service names (container networks carry multicast poorly and
overlay networks not at all). Docker disables IPv6 in containers on a bridge without IPv6
(``net.ipv6.conf.{all,lo}.disable_ipv6=1``), which the ff11:: SMI needs: each sim service sets both
sysctls to 0 for its namespace. Keys are docker secrets from ``./keys/`` (``swarm-sitl keys``; never
committed), each container getting only the keys it needs, under ``/run/secrets/``.

Ports published on the host's loopback: ``14540+i`` (MAVSDK, ``udpout://127.0.0.1:14540+i``) on agent
i's sim, and 14550 on ``gcs-relay`` (QGroundControl: a UDP link to server 127.0.0.1:14550).

The scenario: a built-in flown as is goes by name (the image has the built-ins); any other (a file, or a
built-in adapted to ``--agents``) is embedded in the compose file (``x-scenario``) and written by the
entrypoint to ``/run/swarm-sitl/scenario.toml`` in each container, so the containers need no host file.

Public API:
- `render_compose(agents, image=IMAGE, scenario=DEFAULT_SCENARIO, keys_dir="./keys", publish_host="127.0.0.1",
  scenario_toml=None) -> str` (deterministic; the committed docker-compose.yml is `render_compose(4)`).
- `plan_compose(scenario=None, agents=None) -> ComposePlan`: what `swarm-sitl compose --scenario --agents`
  renders; a scenario whose ``agents.count`` differs from ``--agents`` is refused (ScenarioError).
- `compose_main(args) -> int`: the `swarm-sitl compose` command (its options are in swarm_sitl/cli.py).
- `component_command(component, agent, scenario) -> list[str]`, `api_port(agent) -> int`, `COMPONENTS`, `MESH_PORT`, `GCS_PORT`.
- `secret_names(agent) -> dict[str, str]` (secret name -> file name inside /run/secrets).
- `GcsRelay(vehicle_addr, gcs_addr, max_peers=64)`: `.poll(timeout)`, `.run(stop, max_s)`, `.close()`.
- `relay_main(argv) -> int`; ``python -m swarm_sitl.compose relay --gcs HOST:PORT --vehicles HOST:PORT``.
"""

from __future__ import annotations

import argparse
import os
import selectors
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from sitl_core.keys import HOLDERS, KINDS, PUBLIC_KINDS, key_name
from swarm_sitl.scenario import (
    DEFAULT_SCENARIO,
    ScenarioError,
    agent_id,
    load_scenario,
    scenario_to_toml,
    scenarios_dir,
    with_agents,
)

IMAGE = "swarm-sitl:latest"
GCS_PORT = 14550  # QGroundControl
GCS_RELAY_VEHICLE_PORT = 14560  # where every sim's GCS stream goes, inside the compose network
API_PORT = 14540  # + i: MAVSDK / offboard API of agent i
MESH_PORT = 14600  # companion <-> companion, unicast between agents' namespaces
COMPONENTS = ("sim", "fmu", "scm")
SECRETS_DIR = "/run/secrets"
SCENARIO_FILE = "/run/swarm-sitl/scenario.toml"  # where the entrypoint writes an embedded scenario
MAX_AGENTS = 26 * 27
# The ff11:: SMI fallback needs IPv6, which Docker turns off in containers on a bridge without it.
IPV6_SYSCTLS = {"net.ipv6.conf.all.disable_ipv6": "0", "net.ipv6.conf.lo.disable_ipv6": "0"}

# One place that says how each component is started; options the lead's launcher uses too.
_COMPONENT_SUBCOMMAND = {"sim": "sim_bridge", "fmu": "fmu_gateway", "scm": "companion"}


def api_port(agent: int) -> int:
    """PX4's 14540+i; from the 11th agent on 14700+i, since 14540+10 would be the QGC port."""
    return API_PORT + agent if API_PORT + agent < GCS_PORT else 14700 + agent


def component_command(component: str, agent: int, scenario: str) -> list[str]:
    """The process of one component of agent `agent` (0-based), as the entrypoint execs it."""
    base = ["swarm-sitl", "node", _COMPONENT_SUBCOMMAND[component], "--agent", str(agent), "--scenario", scenario,
            "--keys", SECRETS_DIR]  # fmt: skip
    if component == "sim":
        base += ["--api-url", f"udpin://0.0.0.0:{api_port(agent)}",
                 "--gcs-url", f"udpout://gcs-relay:{GCS_RELAY_VEHICLE_PORT}"]  # fmt: skip
    if component == "scm":
        base += ["--mesh-bind", f"0.0.0.0:{MESH_PORT}"]
    return base


def _secret(kind: str, agent: int | None) -> tuple[str, str]:
    """(docker secret name, file name under /run/secrets) of one key."""
    f = key_name(kind, agent)
    return f.replace(".key", "").replace(".", "_").replace("-", "_"), f


def secret_names(agent: int) -> dict[str, str]:
    """Every secret of agent `agent` (and the swarm key), name -> file name."""
    out = dict([_secret("swarm", None)])
    out.update(_secret(k, agent) for k in KINDS if k != "swarm")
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


def _service(component: str, agent: int, agents: int, image: str, scenario: str, publish_host: str,
             embedded: bool = False) -> list[str]:  # fmt: skip
    a = agent_id(agent).lower()
    name = f"agent-{a}-{component}"
    peers = ",".join(f"agent-{agent_id(j).lower()}-sim:{MESH_PORT}" for j in range(agents) if j != agent)
    env = {"SWARM_SITL_AGENT": str(agent), "SWARM_SITL_COMPONENT": component, "SWARM_SITL_SMI": "auto"}
    if component == "scm":
        env["SWARM_SITL_MESH_PEERS"] = peers
    env_lines = [f"      {k}: {_q(v)}" for k, v in env.items()]
    if embedded:
        env_lines.append("      SWARM_SITL_SCENARIO_TOML: *scenario")
    out = [f"  {name}:", f"    image: {image}", "    build:", "      context: .", "      dockerfile: docker/Dockerfile",
           "    init: true"]  # fmt: skip
    if component == "sim":
        # The namespace owner: the fmu/scm containers join it, so its sysctls are theirs too.
        out += ["    hostname: " + name, "    cap_add:", "      - NET_ADMIN", "    sysctls:"]
        out += [f"      {k}: {_q(v)}" for k, v in IPV6_SYSCTLS.items()]
        out += ["    networks:", "      - swarm", "    depends_on:", "      - gcs-relay",  # its GCS link resolves the name
                "    ports:", f"      - {_q(f'{publish_host}:{api_port(agent)}:{api_port(agent)}/udp')}"]  # fmt: skip
    else:
        prev = "sim" if component == "fmu" else "fmu"
        out += [f"    network_mode: {_q('service:agent-' + a + '-sim')}", "    depends_on:", f"      - agent-{a}-{prev}"]
        if component == "scm":  # it resolves its mesh peers' names when it starts: they must exist by then
            out += [f"      - agent-{agent_id(j).lower()}-sim" for j in range(agents) if j != agent]
    out += ["    environment:"] + env_lines
    out += ["    command:"] + [f"      - {_q(c)}" for c in component_command(component, agent, scenario)]
    out += ["    secrets:"]
    targets = {}
    for j in range(agents):
        targets.update(secret_names(j))
    for s in _needs(component, agent, agents):
        out += [f"      - source: {s}", f"        target: {targets[s]}"]
    out += ["    restart: \"no\""]  # a crashed component is reported, not silently restarted
    return out


def _yaml_block(text: str) -> list[str]:
    """A YAML literal block scalar (``|``) of `text`, indented for a top-level key."""
    body = text if text.endswith("\n") else text + "\n"
    return ["  " + line if line else "" for line in body.splitlines()]


def render_compose(
    agents: int, image: str = IMAGE, scenario: str = DEFAULT_SCENARIO, keys_dir: str = "./keys",
    publish_host: str = "127.0.0.1", scenario_toml: str | None = None,
) -> str:  # fmt: skip
    """The compose file for `agents` agents; same inputs give the same bytes.

    `scenario` is what the containers load by name (a built-in of the image). With `scenario_toml`
    the scenario's text is embedded instead and the containers load it from SCENARIO_FILE; `scenario`
    then only names it in the header."""
    if not 1 <= agents <= MAX_AGENTS:
        raise ValueError(f"agents must be 1..{MAX_AGENTS}, got {agents}")
    embedded = scenario_toml is not None
    what = f"{agents} agents, scenario {scenario}" + (" (embedded below)" if embedded else "")
    lines = [f"# Generated by `swarm-sitl compose` (swarm_sitl/compose.py): {what}; do not edit by hand.",
             "# Keys: run `swarm-sitl keys --agents N` first (writes ./keys/, never committed).",
             "# QGroundControl: UDP link to 127.0.0.1:14550.  MAVSDK agent i: udpout://127.0.0.1:<14540+i>",
             "# (14700+i from the 11th agent on); the containers listen, the client sends first.",
             'version: "3.8"', ""]  # fmt: skip
    if scenario_toml is not None:
        lines += [f"# The scenario flown ({scenario}), written to {SCENARIO_FILE} by the entrypoint.",
                  "x-scenario: &scenario |"] + _yaml_block(scenario_toml) + [""]  # fmt: skip
    lines += ["services:"]
    flown = SCENARIO_FILE if embedded else scenario
    for i in range(agents):
        for c in COMPONENTS:
            lines += _service(c, i, agents, image, flown, publish_host, embedded)
    lines += ["  gcs-relay:", f"    image: {image}", "    build:", "      context: .", "      dockerfile: docker/Dockerfile",
              "    init: true", "    networks:", "      - swarm", "    ports:", f"      - {_q(f'{publish_host}:{GCS_PORT}:{GCS_PORT}/udp')}",
              "    environment:", '      SWARM_SITL_COMPONENT: "relay"', "    command:"]  # fmt: skip
    lines += [f"      - {_q(c)}" for c in ["python", "-m", "swarm_sitl.compose", "relay", "--gcs", f"0.0.0.0:{GCS_PORT}",
                                             "--vehicles", f"0.0.0.0:{GCS_RELAY_VEHICLE_PORT}"]]  # fmt: skip
    lines += ['    restart: "no"', "", "networks:", "  swarm:", "    driver: bridge", "", "secrets:"]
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
    """`swarm-sitl compose` (options defined in swarm_sitl/cli.py): writes the file, says what it adapted."""
    plan = plan_compose(a.scenario, a.agents)
    for note in plan.notes:
        print(f"swarm-sitl compose: note: {note}", file=sys.stderr)
    text = render_compose(plan.agents, scenario=plan.scenario, scenario_toml=plan.scenario_toml)
    if a.output == "-":
        sys.stdout.write(text)
    else:
        with open(a.output, "w", encoding="utf-8") as f:
            f.write(text)
        how = "embedded in the file" if plan.scenario_toml is not None else "built-in of the image"
        print(f"wrote {a.output} for {plan.agents} agents, scenario {plan.scenario} ({how})")
    return 0


# ---------------------------------------------------------------- GCS relay


def _addr(s: str) -> tuple[str, int]:
    host, _, port = s.rpartition(":")
    return host.strip("[]") or "127.0.0.1", int(port)


@dataclass
class GcsRelay:
    """Fans MAVLink datagrams out: every vehicle's to every GCS, every GCS's to every vehicle.

    Peers are learnt from the source address of what they send (vehicles send first; a GCS such as
    QGroundControl with a UDP link to this port sends its heartbeat first). At most `max_peers` of each,
    oldest forgotten first, so a flood of spoofed sources cannot grow memory. The vehicles filter on
    target_system themselves (FACTS.md), so fanning out GCS commands is safe.
    """

    vehicle_addr: tuple[str, int]
    gcs_addr: tuple[str, int]
    max_peers: int = 64
    vehicles: dict[tuple[str, int], float] = field(default_factory=dict)
    gcs: dict[tuple[str, int], float] = field(default_factory=dict)
    forwarded: int = 0

    def __post_init__(self) -> None:
        self._v = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._g = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for s, a in ((self._v, self.vehicle_addr), (self._g, self.gcs_addr)):
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(a)
            s.setblocking(False)
        self.vehicle_addr, self.gcs_addr = self._v.getsockname(), self._g.getsockname()
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._v, selectors.EVENT_READ, "vehicle")
        self._sel.register(self._g, selectors.EVENT_READ, "gcs")

    def _learn(self, peers: dict[tuple[str, int], float], addr: tuple[str, int]) -> None:
        peers.pop(addr, None)
        peers[addr] = time.monotonic()
        while len(peers) > self.max_peers:
            peers.pop(next(iter(peers)))

    def poll(self, timeout: float = 0.1, max_datagrams: int = 256) -> int:
        """Forward what has arrived (bounded per call). Returns datagrams handled."""
        n = 0
        for key, _ in self._sel.select(timeout):
            src, dst_sock, learn, targets = (
                (self._v, self._g, self.vehicles, self.gcs) if key.data == "vehicle" else (self._g, self._v, self.gcs, self.vehicles)
            )
            while n < max_datagrams:
                try:
                    data, addr = src.recvfrom(65535)
                except BlockingIOError:
                    break
                n += 1
                self._learn(learn, addr[:2])
                for t in list(targets):
                    try:
                        dst_sock.sendto(data, t)
                        self.forwarded += 1
                    except OSError:
                        targets.pop(t, None)  # gone (ICMP unreachable): learn it again when it speaks
        return n

    def run(self, stop: Callable[[], bool] = lambda: False, max_s: float | None = None) -> None:
        t_end = None if max_s is None else time.monotonic() + max_s
        while not stop() and (t_end is None or time.monotonic() < t_end):
            self.poll(0.2)

    def close(self) -> None:
        self._sel.close()
        self._v.close()
        self._g.close()


def relay_main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m swarm_sitl.compose relay", description=GcsRelay.__doc__.splitlines()[0] if GcsRelay.__doc__ else None)
    ap.add_argument("--gcs", default=f"127.0.0.1:{GCS_PORT}", help="address the GCS sends to (HOST:PORT)")
    ap.add_argument("--vehicles", default=f"127.0.0.1:{GCS_RELAY_VEHICLE_PORT}", help="address the vehicles send to")
    ap.add_argument("--max-s", type=float, default=None, help="stop after this many seconds")
    a = ap.parse_args(argv)
    relay = GcsRelay(_addr(a.vehicles), _addr(a.gcs))
    print(f"gcs-relay: vehicles -> {relay.vehicle_addr[0]}:{relay.vehicle_addr[1]}, GCS -> {relay.gcs_addr[0]}:{relay.gcs_addr[1]}", flush=True)
    try:
        relay.run(max_s=a.max_s)
    except KeyboardInterrupt:
        pass
    finally:
        relay.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m swarm_sitl.compose relay …`` (the relay container), else the same as `swarm-sitl compose`."""
    args = sys.argv[1:] if argv is None else argv
    if args[:1] == ["relay"]:
        return relay_main(args[1:])
    from swarm_sitl.cli import main as cli_main

    return cli_main(["compose", *args])


if __name__ == "__main__":
    raise SystemExit(main())
