"""Deployment files for many hosts: a docker swarm-mode stack and Kubernetes manifests (`swarm-sitl compose
--stack`, `swarm-sitl compose --k8s`). docs/operations.md, "Many agents over several hosts", says why.

Swarm mode (`docker stack deploy`) ignores `network_mode: service:…`, so an agent's three components cannot
share a namespace as compose gives them, and an overlay network carries no multicast, so the SMI cannot
span containers: one container per agent (`swarm-sitl node agent`, which starts the three components as
its children), the SMI on ff11:: inside it, the mesh by unicast to the other agents' service names.

Kubernetes: the containers of a pod share its network namespace, as compose's `network_mode` does, so a
pod per agent keeps one container per component, each with only the keys of its trust boundaries: a
StatefulSet per agent (a stable pod name `agent-x-0`, DNS `agent-x-0.swarm` through the headless Service
`swarm`), a Secret per agent and trust boundary made by kustomize's secretGenerator from the key files
(no key material in any generated file), the world (`gcs-relay`) as a StatefulSet behind a Service with
its UDP ports, and the run folders on a ReadWriteMany volume that every pod mounts at /runs.

A scenario that flies the reactive OD&CAS layer (``[odcas] reactive``) gets the proximity sensor feed as under
compose (swarm_sitl.compose): the world plays every agent's sensor and sends each scan from its fixed feed port
(Ports.feed) to agent i's companion (Ports.sensor(i)), which binds it off loopback and takes scans from the
world's address alone (--sensor-from). That pin compares the datagram's source address with the resolved name,
so the name must resolve to the address the world sends from, not to a load balancer's: in swarm mode a
service name is a virtual IP (no datagram comes from it), so the feed goes between the tasks' own addresses
(``tasks.gcs-relay``, ``tasks.agent-x``); in Kubernetes the ``gcs-relay`` Service's cluster IP is no pod's
either, so the world's StatefulSet is governed by a headless Service ``world`` that gives its pod the name
``gcs-relay-0.world``, and the scans go to ``agent-x-0.swarm``, the pod names the mesh uses.

Public API:
- `render_stack(agents, image=IMAGE, scenario=DEFAULT_SCENARIO, scenario_toml=None, keys_dir="./keys",
  runs_dir=STACK_RUNS) -> str`
- `render_k8s(agents, image=IMAGE, scenario=DEFAULT_SCENARIO, scenario_toml=None) -> dict[str, str]`
  (file name -> text: `swarm-sitl.yaml` and `kustomization.yaml`).
- `agent_secrets(agent, agents) -> dict[str, list[str]]`: per part (vehicle, fmu, companion) the key files.
- `agent_command(agent, scenario, reactive=False) -> list[str]` (swarm mode), `STACK_FEED`, `K8S_FEED`,
  `stack_sensor_targets(agents)`, `k8s_sensor_targets(agents)`.
"""

from __future__ import annotations

import argparse
import json
import os
from typing import Any

from sitl_core.keys import HOLDERS, PUBLIC_KINDS, key_name
from swarm_sitl.compose import (
    GCS_PORT,
    IMAGE,
    MESH_PORT,
    RUNS_MOUNT,
    SCENARIO_FILE,
    SECRETS_DIR,
    WORLD_SERVICE,
    api_port,
    component_command,
    noted_plan,
    sensor_options,
    world_command,
    write_output,
)
from swarm_sitl.realtime import Ports
from swarm_sitl.scenario import DEFAULT_SCENARIO, agent_id, load_scenario, parse_scenario

STACK_RUNS = "/srv/swarm-sitl/runs"  # the same shared directory (NFS) on every node that runs a task
PARTS = {"sim": "vehicle", "fmu": "fmu", "scm": "companion"}  # compose component -> trust boundary (HOLDERS)
RUNS_CLAIM = "swarm-sitl-runs"
SCENARIO_MAP = "swarm-sitl-scenario"
WORLD_PODS = "world"  # Kubernetes: the headless Service governing the world's StatefulSet (its pod's DNS name)
STACK_FEED = f"tasks.{WORLD_SERVICE}"  # swarm mode: the world task's own address (the service name is a VIP)
K8S_FEED = f"{WORLD_SERVICE}-0.{WORLD_PODS}"  # Kubernetes: the world pod's own address


def agent_secrets(agent: int, agents: int) -> dict[str, list[str]]:
    """The key files each part of `agent` holds (sitl_core.keys.HOLDERS; the companion every public key)."""
    out = {}
    for part in PARTS.values():
        files = [key_name(k, None if k == "swarm" else agent) for k in HOLDERS[part]]
        if part == "companion":
            files += [key_name(k, j) for j in range(agents) for k in PUBLIC_KINDS]
        out[part] = files
    return out


def _secret_id(file: str) -> str:
    return file.removesuffix(".key").replace(".", "_").replace("-", "_")


def _dump(doc: Any) -> str:
    """YAML by JSON's rules (a JSON document is YAML 1.2): deterministic, every string quoted."""
    return json.dumps(doc, indent=2) + "\n"


def _peers(agent: int, agents: int, host: str) -> str:
    return ",".join(host.format(x=agent_id(j).lower()) + f":{MESH_PORT}" for j in range(agents) if j != agent)


def _flown(scenario: str, scenario_toml: str | None) -> str:
    return SCENARIO_FILE if scenario_toml is not None else scenario


def _reactive(scenario: str, scenario_toml: str | None) -> bool:
    """The scenario flies the reactive OD&CAS layer: the world feeds the companions' proximity sensors."""
    sc = parse_scenario(scenario_toml) if scenario_toml is not None else load_scenario(scenario)
    return sc.odcas.reactive


def stack_sensor_targets(agents: int) -> list[str]:
    """Swarm mode: where the world sends agent i's scans, its task's own address (`tasks.agent-x`)."""
    return [f"tasks.agent-{agent_id(i).lower()}:{Ports().sensor(i)}" for i in range(agents)]


def k8s_sensor_targets(agents: int) -> list[str]:
    """Kubernetes: where the world sends agent i's scans, its pod (`agent-x-0.swarm`, as the mesh's peers)."""
    return [f"agent-{agent_id(i).lower()}-0.swarm:{Ports().sensor(i)}" for i in range(agents)]


# ---------------------------------------------------------------------------- docker swarm mode
def agent_command(agent: int, scenario: str, reactive: bool = False) -> list[str]:
    """One container per agent: `swarm-sitl node agent` starts its sim_bridge, fmu_gateway and companion
    (which, with `reactive`, takes the world task's proximity scans)."""
    return ["swarm-sitl", "node", "agent", "--agent", str(agent), "--scenario", scenario, "--keys", SECRETS_DIR,
            "--runs", RUNS_MOUNT, "--api-url", f"udpin://0.0.0.0:{api_port(agent)}",
            "--gcs-url", f"udpout://gcs-relay:{Ports().relay(agent)}", "--mesh-bind", f"0.0.0.0:{MESH_PORT}",
            *(sensor_options(agent, STACK_FEED) if reactive else [])]  # fmt: skip


def render_stack(agents: int, image: str = IMAGE, scenario: str = DEFAULT_SCENARIO, scenario_toml: str | None = None,
                 keys_dir: str = "./keys", runs_dir: str = STACK_RUNS) -> str:  # fmt: skip
    """`docker stack deploy -c FILE swarm-sitl`: a service per agent and the world, on an overlay network."""
    flown, reactive = _flown(scenario, scenario_toml), _reactive(scenario, scenario_toml)
    env_scenario = {"SWARM_SITL_SCENARIO_TOML": scenario_toml} if scenario_toml is not None else {}
    runs = {"type": "bind", "source": runs_dir, "target": RUNS_MOUNT}
    services: dict[str, Any] = {}
    every: dict[str, dict[str, str]] = {}
    for i in range(agents):
        files = sorted({f for fs in agent_secrets(i, agents).values() for f in fs})
        every.update({_secret_id(f): {"file": f"{keys_dir}/{f}"} for f in files})
        services[f"agent-{agent_id(i).lower()}"] = {
            "image": image, "init": True, "command": agent_command(i, flown, reactive),
            "environment": {"SWARM_SITL_AGENT": str(i), "SWARM_SITL_COMPONENT": "agent", "SWARM_SITL_SMI": "auto",
                            "SWARM_SITL_MESH_PEERS": _peers(i, agents, "agent-{x}"), **env_scenario},
            # No capability added: the entrypoint picks udpmc:// for SWARM_SITL_COMPONENT=agent (never vcan), and
            # NET_ADMIN would let a hostile agent put the world's address on its interface and pass the pins.
            "cap_drop": ["NET_ADMIN", "NET_RAW"],
            "sysctls": {"net.ipv6.conf.all.disable_ipv6": "0", "net.ipv6.conf.lo.disable_ipv6": "0"},
            "networks": ["swarm"], "volumes": [runs],
            "ports": [{"target": api_port(i), "published": api_port(i), "protocol": "udp", "mode": "host"}],
            "secrets": [{"source": _secret_id(f), "target": f, "mode": 0o400} for f in files],
            "deploy": {"replicas": 1, "restart_policy": {"condition": "none"}},
            "stop_grace_period": "20s",
        }  # fmt: skip
    services["gcs-relay"] = {
        "image": image, "init": True,
        "command": world_command(flown, stack_sensor_targets(agents) if reactive else ()),
        "environment": {"SWARM_SITL_COMPONENT": "world", **env_scenario},
        "networks": ["swarm"], "volumes": [runs],
        "ports": [{"target": GCS_PORT, "published": GCS_PORT, "protocol": "udp"}],
        "deploy": {"replicas": 1, "restart_policy": {"condition": "none"}},
        "stop_grace_period": "90s",
    }  # fmt: skip
    doc = {"version": "3.8", "services": services,
           "networks": {"swarm": {"driver": "overlay", "attachable": True}}, "secrets": every}  # fmt: skip
    head = (f"# Generated by `swarm-sitl compose --stack` (swarm_sitl/deploy.py): {agents} agents, scenario {scenario};\n"
            "# do not edit by hand. `docker stack deploy -c swarm-stack.yml swarm-sitl` from the directory holding\n"
            f"# ./keys (swarm-sitl keys); {runs_dir} must be one shared directory on every node (NFS).\n")  # fmt: skip
    return head + _dump(doc)


# ---------------------------------------------------------------------------- Kubernetes
def _container(component: str, agent: int, agents: int, image: str, flown: str, embedded: bool,
               reactive: bool) -> dict[str, Any]:  # fmt: skip
    env: list[dict[str, Any]] = [{"name": "SWARM_SITL_AGENT", "value": str(agent)},
           {"name": "SWARM_SITL_COMPONENT", "value": component},
           {"name": "SWARM_SITL_SMI", "value": "auto"}]  # fmt: skip
    if component == "scm":
        env.append({"name": "SWARM_SITL_MESH_PEERS", "value": _peers(agent, agents, "agent-{x}-0.swarm")})
    if embedded:
        env.append({"name": "SWARM_SITL_SCENARIO_TOML",
                    "valueFrom": {"configMapKeyRef": {"name": SCENARIO_MAP, "key": "scenario.toml"}}})
    # The three containers share the pod's namespace, not their keys: a Secret volume each.
    args = component_command(component, agent, flown)
    if component == "scm" and reactive:
        args[-2:-2] = sensor_options(agent, K8S_FEED)  # before --runs, as compose's
    c: dict[str, Any] = {
        "name": component, "image": image, "args": args, "env": env,
        "volumeMounts": [{"name": f"keys-{PARTS[component]}", "mountPath": SECRETS_DIR, "readOnly": True},
                         {"name": "runs", "mountPath": RUNS_MOUNT}],
    }  # fmt: skip
    if component == "sim":
        c["securityContext"] = {"capabilities": {"add": ["NET_ADMIN"]}}  # vcan0, where the node has the module
        c["ports"] = [{"containerPort": api_port(agent), "protocol": "UDP", "name": "api"}]
    if component == "scm":
        c["ports"] = [{"containerPort": MESH_PORT, "protocol": "UDP", "name": "mesh"}]
        if reactive:
            c["ports"].append({"containerPort": Ports().sensor(agent), "protocol": "UDP", "name": "sensor"})
        # No raw socket (compose's cap_drop): a hostile companion cannot forge the world pod's source address,
        # which its peers' sensors are pinned to; the sim container's NET_ADMIN is that container's alone.
        c["securityContext"] = {"capabilities": {"drop": ["NET_RAW"]}}
    return c


def _agent_set(agent: int, agents: int, image: str, flown: str, embedded: bool, reactive: bool) -> dict[str, Any]:
    x = agent_id(agent).lower()
    labels = {"app": "swarm-sitl", "role": "agent", "agent": x}
    volumes: list[dict[str, Any]] = [
        {"name": f"keys-{part}", "secret": {"secretName": f"agent-{x}-{part}", "defaultMode": 0o400}}
        for part in PARTS.values()
    ]
    volumes.append({"name": "runs", "persistentVolumeClaim": {"claimName": RUNS_CLAIM}})
    return {
        "apiVersion": "apps/v1", "kind": "StatefulSet", "metadata": {"name": f"agent-{x}", "labels": labels},
        "spec": {
            "serviceName": "swarm", "replicas": 1, "selector": {"matchLabels": labels},
            "template": {"metadata": {"labels": labels}, "spec": {
                "terminationGracePeriodSeconds": 20, "restartPolicy": "Always",
                "containers": [_container(c, agent, agents, image, flown, embedded, reactive) for c in PARTS],
                "volumes": volumes}},
        },
    }  # fmt: skip


def _world(agents: int, image: str, flown: str, embedded: bool, reactive: bool) -> list[dict[str, Any]]:
    labels = {"app": "swarm-sitl", "role": "world"}
    env: list[dict[str, Any]] = [{"name": "SWARM_SITL_COMPONENT", "value": "world"}]
    if embedded:
        env.append({"name": "SWARM_SITL_SCENARIO_TOML",
                    "valueFrom": {"configMapKeyRef": {"name": SCENARIO_MAP, "key": "scenario.toml"}}})
    ports = [{"name": "gcs", "port": GCS_PORT, "protocol": "UDP"}] + [
        {"name": f"gcs-link-{agent_id(i).lower()}", "port": Ports().relay(i), "protocol": "UDP"} for i in range(agents)]
    world = {
        "apiVersion": "apps/v1", "kind": "StatefulSet", "metadata": {"name": "gcs-relay", "labels": labels},
        "spec": {"serviceName": WORLD_PODS, "replicas": 1, "selector": {"matchLabels": labels},
                 "template": {"metadata": {"labels": labels}, "spec": {
                     "terminationGracePeriodSeconds": 90,
                     "containers": [{"name": "world", "image": image, "env": env,
                                     "args": world_command(flown, k8s_sensor_targets(agents) if reactive else ()),
                                     "ports": [{"containerPort": p["port"], "protocol": "UDP", "name": p["name"]}
                                               for p in ports],
                                     "volumeMounts": [{"name": "runs", "mountPath": RUNS_MOUNT}]}],
                     "volumes": [{"name": "runs", "persistentVolumeClaim": {"claimName": RUNS_CLAIM}}]}}},
    }  # fmt: skip
    service = {"apiVersion": "v1", "kind": "Service", "metadata": {"name": "gcs-relay", "labels": labels},
               "spec": {"type": "NodePort", "selector": labels,
                        "ports": [{**p, "targetPort": p["port"]} for p in ports]}}  # fmt: skip
    # Headless: the world pod's own name (gcs-relay-0.world), the address its proximity scans come from.
    pods = {"apiVersion": "v1", "kind": "Service", "metadata": {"name": WORLD_PODS, "labels": labels},
            "spec": {"clusterIP": "None", "selector": labels,
                     "ports": [{"name": "feed", "port": Ports().feed, "protocol": "UDP"}]}}  # fmt: skip
    return [world, service, pods]


def render_k8s(agents: int, image: str = IMAGE, scenario: str = DEFAULT_SCENARIO,
               scenario_toml: str | None = None) -> dict[str, str]:  # fmt: skip
    """`kubectl apply -k DIR` after `cp -r keys DIR/keys`: file name -> text."""
    embedded = scenario_toml is not None
    flown, reactive = _flown(scenario, scenario_toml), _reactive(scenario, scenario_toml)
    docs: list[dict[str, Any]] = [
        {"apiVersion": "v1", "kind": "Service", "metadata": {"name": "swarm", "labels": {"app": "swarm-sitl"}},
         "spec": {"clusterIP": "None", "selector": {"app": "swarm-sitl", "role": "agent"},
                  "ports": [{"name": "mesh", "port": MESH_PORT, "protocol": "UDP"}]}},
        {"apiVersion": "v1", "kind": "PersistentVolumeClaim", "metadata": {"name": RUNS_CLAIM},
         "spec": {"accessModes": ["ReadWriteMany"], "resources": {"requests": {"storage": "2Gi"}}}},
    ]  # fmt: skip
    if embedded:
        docs.append({"apiVersion": "v1", "kind": "ConfigMap", "metadata": {"name": SCENARIO_MAP},
                     "data": {"scenario.toml": scenario_toml}})
    docs += [_agent_set(i, agents, image, flown, embedded, reactive) for i in range(agents)]
    docs += _world(agents, image, flown, embedded, reactive)
    head = (f"# Generated by `swarm-sitl compose --k8s` (swarm_sitl/deploy.py): {agents} agents, scenario {scenario};\n"
            "# do not edit by hand. Applied with kustomization.yaml beside it (kubectl apply -k .).\n")  # fmt: skip
    manifest = head + "---\n".join(_dump(d) for d in docs)
    generators = [{"name": f"agent-{agent_id(i).lower()}-{part}", "files": [f"{f}=keys/{f}" for f in files]}
                  for i in range(agents) for part, files in agent_secrets(i, agents).items()]  # fmt: skip
    kustomization = {"apiVersion": "kustomize.config.k8s.io/v1beta1", "kind": "Kustomization",
                     "resources": ["swarm-sitl.yaml"], "generatorOptions": {"disableNameSuffixHash": True},
                     "secretGenerator": generators}  # fmt: skip
    khead = ("# Generated by `swarm-sitl compose --k8s`: a Secret per agent and trust boundary, from the key files\n"
             "# in ./keys beside this file (cp -r keys k8s/keys; never commit them).\n")
    return {"swarm-sitl.yaml": manifest, "kustomization.yaml": khead + _dump(kustomization)}


def deploy_main(a: argparse.Namespace) -> int:
    """`swarm-sitl compose --stack | --k8s`: the swarm-mode stack file or the Kubernetes manifests."""
    plan = noted_plan(a)  # --stack: one file (default stdout); --k8s: a directory (default ./k8s)
    if getattr(a, "k8s", False):
        out = "k8s" if a.output == "-" else a.output
        os.makedirs(out, exist_ok=True)
        for name, text in render_k8s(plan.agents, scenario=plan.scenario, scenario_toml=plan.scenario_toml).items():
            write_output(os.path.join(out, name), text)
        print(f"wrote {out}/swarm-sitl.yaml and {out}/kustomization.yaml for {plan.agents} agents; "
              f"cp -r keys {out}/keys, then kubectl apply -k {out}")
        return 0
    if write_output(a.output, render_stack(plan.agents, scenario=plan.scenario, scenario_toml=plan.scenario_toml)):
        print(f"wrote {a.output} for {plan.agents} agents (docker stack deploy -c {a.output} swarm-sitl)")
    return 0
