"""docker-compose for N agents, and the small GCS relay that lets one QGroundControl see them all.

Per agent X (service names ``agent-x-sim``, ``agent-x-fmu``, ``agent-x-scm``) the three components run
in three containers that share the sim container's network namespace (``network_mode: service:…``), as
the three processes of one vehicle share its internal network. The SMI there is ``socketcan://vcan0``
when the entrypoint could create vcan (host has the module, the sim container has NET_ADMIN), else
``udpmc://`` on an interface-local (ff11::) group, which stays inside that namespace. The swarm mesh goes
between agents by unicast to the peers' service names (container networks carry multicast poorly and
overlay networks not at all). Keys are docker secrets from ``./keys/`` (``swarm-sitl keys``; never
committed), each container getting only the keys it needs, under ``/run/secrets/``.

Ports published on the host's loopback: ``14540+i`` (MAVSDK, ``udpout://127.0.0.1:14540+i``) on agent
i's sim, and 14550 on ``gcs-relay`` (QGroundControl: a UDP link to server 127.0.0.1:14550).

Public API:
- `render_compose(agents, image=IMAGE, scenario=DEFAULT_SCENARIO, keys_dir="./keys", publish_host="127.0.0.1") -> str`
  (deterministic; the committed docker-compose.yml is `render_compose(4)`).
- `component_command(component, agent, scenario) -> list[str]`, `api_port(agent) -> int`, `COMPONENTS`, `MESH_PORT`, `GCS_PORT`.
- `secret_names(agent) -> dict[str, str]` (secret name -> file name inside /run/secrets).
- `GcsRelay(vehicle_addr, gcs_addr, max_peers=64)`: `.poll(timeout)`, `.run(stop, max_s)`, `.close()`.
- `relay_main(argv) -> int`; ``python -m swarm_sitl.compose relay --gcs HOST:PORT --vehicles HOST:PORT``.
"""

from __future__ import annotations

import argparse
import selectors
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from swarm_sitl.scenario import DEFAULT_SCENARIO, agent_id

IMAGE = "swarm-sitl:latest"
GCS_PORT = 14550  # QGroundControl
GCS_RELAY_VEHICLE_PORT = 14560  # where every sim's GCS stream goes, inside the compose network
API_PORT = 14540  # + i: MAVSDK / offboard API of agent i
MESH_PORT = 14600  # companion <-> companion, unicast between agents' namespaces
COMPONENTS = ("sim", "fmu", "scm")
SECRETS_DIR = "/run/secrets"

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


def secret_names(agent: int) -> dict[str, str]:
    return {"swarm_key": "swarm.key", f"agent{agent}_link_key": f"agent{agent}.link.key",
            f"agent{agent}_smi_key": f"agent{agent}.smi.key"}  # fmt: skip


def _needs(component: str, agent: int) -> list[str]:
    names = list(secret_names(agent))
    # Only the companion talks on the mesh: only it holds the swarm key.
    return names if component == "scm" else names[1:]


def _q(s: str) -> str:
    """YAML double-quoted scalar (safe for ':' and spaces)."""
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _service(component: str, agent: int, agents: int, image: str, scenario: str, publish_host: str) -> list[str]:
    a = agent_id(agent).lower()
    name = f"agent-{a}-{component}"
    peers = ",".join(f"agent-{agent_id(j).lower()}-sim:{MESH_PORT}" for j in range(agents) if j != agent)
    env = {"SWARM_SITL_AGENT": str(agent), "SWARM_SITL_COMPONENT": component, "SWARM_SITL_SMI": "auto"}
    if component == "scm":
        env["SWARM_SITL_MESH_PEERS"] = peers
    out = [f"  {name}:", f"    image: {image}", "    build:", "      context: .", "      dockerfile: docker/Dockerfile",
           "    init: true"]  # fmt: skip
    if component == "sim":
        out += ["    hostname: " + name, "    cap_add:", "      - NET_ADMIN", "    networks:", "      - swarm",
                "    ports:", f"      - {_q(f'{publish_host}:{api_port(agent)}:{api_port(agent)}/udp')}"]  # fmt: skip
    else:
        prev = "sim" if component == "fmu" else "fmu"
        out += [f"    network_mode: {_q('service:agent-' + a + '-sim')}", "    depends_on:", f"      - agent-{a}-{prev}"]
    out += ["    environment:"] + [f"      {k}: {_q(v)}" for k, v in env.items()]
    out += ["    command:"] + [f"      - {_q(c)}" for c in component_command(component, agent, scenario)]
    out += ["    secrets:"]
    targets = secret_names(agent)
    for s in _needs(component, agent):
        out += [f"      - source: {s}", f"        target: {targets[s]}"]
    out += ["    restart: \"no\""]  # a crashed component is reported, not silently restarted
    return out


def render_compose(
    agents: int, image: str = IMAGE, scenario: str = DEFAULT_SCENARIO, keys_dir: str = "./keys",
    publish_host: str = "127.0.0.1",
) -> str:  # fmt: skip
    """The compose file for `agents` agents; same inputs give the same bytes."""
    if not 1 <= agents <= 26 * 27:
        raise ValueError(f"agents must be 1..702, got {agents}")
    lines = [f"# Generated by `swarm-sitl compose --agents {agents}` (swarm_sitl/compose.py); do not edit by hand.",
             "# Keys: run `swarm-sitl keys --agents N` first (writes ./keys/, never committed).",
             "# QGroundControl: UDP link to 127.0.0.1:14550.  MAVSDK agent i: udpout://127.0.0.1:1454<i>.",
             'version: "3.8"', "", "services:"]  # fmt: skip
    for i in range(agents):
        for c in COMPONENTS:
            lines += _service(c, i, agents, image, scenario, publish_host)
    lines += ["  gcs-relay:", f"    image: {image}", "    build:", "      context: .", "      dockerfile: docker/Dockerfile",
              "    init: true", "    networks:", "      - swarm", "    ports:", f"      - {_q(f'{publish_host}:{GCS_PORT}:{GCS_PORT}/udp')}",
              "    environment:", '      SWARM_SITL_COMPONENT: "relay"', "    command:"]  # fmt: skip
    lines += [f"      - {_q(c)}" for c in ["python", "-m", "swarm_sitl.compose", "relay", "--gcs", f"0.0.0.0:{GCS_PORT}",
                                             "--vehicles", f"0.0.0.0:{GCS_RELAY_VEHICLE_PORT}"]]  # fmt: skip
    lines += ['    restart: "no"', "", "networks:", "  swarm:", "    driver: bridge", "", "secrets:"]
    for s, f in secret_names(0).items():
        if s == "swarm_key":
            lines += [f"  {s}:", f"    file: {keys_dir}/{f}"]
    for i in range(agents):
        for s, f in list(secret_names(i).items())[1:]:
            lines += [f"  {s}:", f"    file: {keys_dir}/{f}"]
    return "\n".join(lines) + "\n"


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
    import sys

    args = sys.argv[1:] if argv is None else argv
    if args[:1] == ["relay"]:
        return relay_main(args[1:])
    ap = argparse.ArgumentParser(prog="python -m swarm_sitl.compose", description="print the compose file for N agents")
    ap.add_argument("--agents", type=int, default=4)
    sys.stdout.write(render_compose(ap.parse_args(args).agents))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
