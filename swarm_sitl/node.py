"""`swarm-sitl node COMPONENT`: one component of one agent, as a container runs it (docker-compose.yml).

    swarm-sitl node sim_bridge  --agent I --scenario NAME --keys /run/secrets --api-url URL --gcs-url URL --smi URL
    swarm-sitl node fmu_gateway --agent I --scenario NAME --keys /run/secrets --smi URL
    swarm-sitl node companion   --agent I --scenario NAME --keys /run/secrets --mesh-bind HOST:PORT --smi URL

The three containers of an agent share one network namespace (compose `network_mode: service:…`),
so the links inside an agent are loopback ports, the same layout as `swarm-sitl run` uses for agent I
(swarm_sitl.realtime.Ports); the mesh goes to the other agents' namespaces by service name
($SWARM_SITL_MESH_PEERS, set by compose). Everything else (home, wind, geofence, parameters) comes
from the scenario, so every container of a swarm flies the same mission. A container is where a user
opts in to traffic beyond loopback, so this command allows non-loopback link hosts.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence

from sitl_core.keys import key_name
from swarm_sitl.cli import UserError
from swarm_sitl.realtime import Ports, _fence_arg
from swarm_sitl.runner import vehicle_params
from swarm_sitl.scenario import Scenario, load_scenario

COMPONENTS = ("sim_bridge", "fmu_gateway", "companion")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="swarm-sitl node", description=__doc__.splitlines()[0])
    p.add_argument("component", choices=COMPONENTS)
    p.add_argument("--agent", type=int, required=True, help="agent index I (0-based; MAVLink sysid I+1)")
    p.add_argument("--scenario", default="conops-motor-fault", help="built-in name or path")
    p.add_argument("--keys", default="/run/secrets", help="directory holding this agent's key files")
    p.add_argument("--smi", required=True, help="SMI bus URL (the entrypoint picks socketcan://vcan0 or udpmc://)")
    p.add_argument("--api-url", help="sim_bridge: MAVSDK/API link URL")
    p.add_argument("--gcs-url", help="sim_bridge: GCS link URL")
    p.add_argument("--mesh-bind", help="companion: HOST:PORT the mesh socket binds")
    p.add_argument("--speed", type=float, default=1.0)
    return p


def component_argv(component: str, sc: Scenario, i: int, keys: str, smi: str, a: argparse.Namespace) -> list[str]:
    """The argv of `python -m <component>` for agent i of scenario `sc` inside its container."""
    ports = Ports()
    k = {kind: os.path.join(keys, key_name(kind, i)) for kind in ("smi-core", "smi-scm", "link-scm", "link-ap", "fmu-sign")}
    speed = f"{a.speed:g}"
    if component == "sim_bridge":
        lat, lon, alt = sc.home_geo(i)
        w = sc.wind
        argv = ["--id", str(i), "--speed", speed, f"--home={lat:.7f},{lon:.7f},{alt:.2f}",
                "--seed", str(sc.seed * 1000 + i), f"--wind={w.n:g},{w.e:g},{w.gust:g}",
                "--fmu-link", f"udpin://127.0.0.1:{ports.fmu_ap(i)}", "--fmu-key", k["link-ap"],
                "--smi", smi, "--smi-key", k["smi-core"]]
        argv += ["--api", a.api_url] if a.api_url else []
        argv += ["--gcs", a.gcs_url] if a.gcs_url else []
        return argv + [f"--param={k}={v:g}" for k, v in vehicle_params(sc, i).items()]
    if component == "fmu_gateway":
        g = sc.geofence
        argv = ["--agent", str(i), "--smi", smi, "--key", k["smi-core"], "--scm-key", k["smi-scm"],
                "--attest-key", k["fmu-sign"], "--scm-link", f"udpin://127.0.0.1:{ports.gw_scm(i)}",
                "--ap-link", f"udpout://127.0.0.1:{ports.fmu_ap(i)}", "--scm-link-key", k["link-scm"],
                "--ap-link-key", k["link-ap"],
                f"--fence-poly={_fence_arg(sc, i)}", f"--fence-alt={g.alt_min_m:g},{g.alt_max_m:g}", "--speed", speed]
        return argv + [f"--param={k}={v:g}" for k, v in sc.params.fmu.items()]
    argv = ["--agent", str(i), "--scenario", a.scenario, "--keys", keys, "--smi", smi,
            "--fmu-link", f"udpout://127.0.0.1:{ports.gw_scm(i)}", "--speed", speed]
    return argv + (["--mesh-bind", a.mesh_bind] if a.mesh_bind else [])


def node_main(argv: Sequence[str]) -> int:
    a = _parser().parse_args(list(argv))
    sc = load_scenario(a.scenario)
    if not 0 <= a.agent < sc.agents.count:
        raise UserError(f"--agent {a.agent}: scenario {sc.name} has agents 0..{sc.agents.count - 1}")
    os.environ.setdefault("SWARM_SITL_ALLOW_REMOTE", "1")
    args = component_argv(a.component, sc, a.agent, a.keys, a.smi, a)
    if a.component == "sim_bridge":
        from sim_bridge.process import main as run
    elif a.component == "fmu_gateway":
        from fmu_gateway.__main__ import main as run
    else:
        from companion.__main__ import main as run
    return int(run(args) or 0)
