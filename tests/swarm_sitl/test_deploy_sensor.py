"""The proximity sensor feed in the swarm-mode stack and the Kubernetes manifests (swarm_sitl.deploy): a
scenario that flies the reactive OD&CAS layer gives each companion its sensor port and the world's address as
the one source, and the world the targets; the names are the ones that resolve to the addresses the datagrams
really come from and go to (swarm mode: the tasks, not the services' virtual IPs; Kubernetes: the pods, through
a headless Service each); a scenario without the layer gets no sensor wire. The YAML is parsed, not grepped."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import pytest

from companion.__main__ import _parser as companion_parser
from swarm_sitl.deploy import K8S_FEED, STACK_FEED, render_k8s, render_stack
from swarm_sitl.node import _parser as node_parser
from swarm_sitl.node import agent_children, component_argv
from swarm_sitl.realtime import Ports
from swarm_sitl.scenario import load_scenario, scenario_to_toml

yaml = pytest.importorskip("yaml", reason="PyYAML not installed")
P = Ports()


def _opt(argv: list[str], name: str) -> str:
    assert argv.count(name) == 1, argv
    return argv[argv.index(name) + 1]


def _renders(render: Any, agents: int, name: str) -> list[Any]:
    """The file by the built-in's name and with the scenario embedded (the containers read it from a file)."""
    sc = load_scenario(name)
    return [render(agents, scenario=name), render(agents, scenario=name, scenario_toml=scenario_to_toml(sc))]


def _k8s_docs(files: dict[str, str]) -> dict[tuple[str, str], Any]:
    return {(d["kind"], d["metadata"]["name"]): d for d in yaml.safe_load_all(files["swarm-sitl.yaml"]) if d}


def _pod_name(by: dict[tuple[str, str], Any], sts: str) -> str:
    """The DNS name of a one-replica StatefulSet's pod: `<set>-0.<governing Service>`, which exists only when
    that Service is headless and selects the pod."""
    spec = by[("StatefulSet", sts)]["spec"]
    governing = by[("Service", spec["serviceName"])]["spec"]
    assert governing["clusterIP"] == "None", f"{sts}: its governing Service is not headless: no pod DNS name"
    labels = spec["template"]["metadata"]["labels"]
    assert governing["selector"].items() <= labels.items(), f"{sts}: its governing Service does not select its pod"
    return f"{sts}-0.{spec['serviceName']}"


def test_the_stack_gives_each_companion_the_world_tasks_feed_and_the_world_the_agents_tasks() -> None:
    for text in _renders(render_stack, 2, "odcas-head-on"):
        svc = yaml.safe_load(text)["services"]
        world = svc["gcs-relay"]["command"]
        # A service name is a virtual IP no datagram comes from: the world sends from, and to, the tasks.
        assert STACK_FEED == "tasks.gcs-relay"
        assert _opt(world, "--sensor-to") == f"tasks.agent-a:{P.sensor(0)},tasks.agent-b:{P.sensor(1)}"
        for i, x in enumerate("ab"):
            cmd = svc[f"agent-{x}"]["command"]
            assert _opt(cmd, "--sensor-port") == str(P.sensor(i))
            assert _opt(cmd, "--sensor-host") == "0.0.0.0"  # the task's overlay interface, not loopback
            assert _opt(cmd, "--sensor-from") == f"{STACK_FEED}:{P.feed}"
            assert {p["target"] for p in svc[f"agent-{x}"]["ports"]} == {14540 + i}  # never published
            # `node agent` (as the entrypoint execs it, adding --smi) hands the wire to its companion alone.
            a = node_parser().parse_args(["sim_bridge", *cmd[3:], "--smi", "udpmc://"])
            vehicle, fmu, companion = agent_children(a)
            assert not any(o.startswith("--sensor") for o in vehicle + fmu)
            node = node_parser().parse_args(companion[4:])
            assert (node.sensor_port, node.sensor_host, node.sensor_from) == (
                P.sensor(i), "0.0.0.0", f"tasks.gcs-relay:{P.feed}")  # fmt: skip
        for target in _opt(world, "--sensor-to").split(","):
            assert target.split(":")[0].removeprefix("tasks.") in svc  # a service of this stack


def test_the_k8s_manifests_feed_each_companion_pod_from_the_world_pod_by_its_own_name() -> None:
    for files in _renders(render_k8s, 2, "odcas-head-on"):
        by = _k8s_docs(files)
        world = by[("StatefulSet", "gcs-relay")]["spec"]["template"]["spec"]["containers"][0]["args"]
        assert K8S_FEED == _pod_name(by, "gcs-relay") == "gcs-relay-0.world"  # not the cluster IP of `gcs-relay`
        want = [f"{_pod_name(by, f'agent-{x}')}:{P.sensor(i)}" for i, x in enumerate("ab")]
        assert _opt(world, "--sensor-to") == ",".join(want) == f"agent-a-0.swarm:{P.sensor(0)},agent-b-0.swarm:{P.sensor(1)}"
        assert {p["port"] for p in by[("Service", "gcs-relay")]["spec"]["ports"]}.isdisjoint({P.feed, P.sensor(0)})
        for i, x in enumerate("ab"):
            pod = by[("StatefulSet", f"agent-{x}")]["spec"]["template"]["spec"]
            sim, fmu, scm = pod["containers"]
            assert not any(o.startswith("--sensor") for o in sim["args"] + fmu["args"])
            assert _opt(scm["args"], "--sensor-port") == str(P.sensor(i))
            assert _opt(scm["args"], "--sensor-host") == "0.0.0.0"  # the pod's interface
            assert _opt(scm["args"], "--sensor-from") == f"{K8S_FEED}:{P.feed}"
            assert _opt(scm["args"], "--runs") == "/runs"
            # No raw socket for the companion: it cannot forge the world pod's address (the sim's NET_ADMIN is its own).
            assert scm["securityContext"] == {"capabilities": {"drop": ["NET_RAW"]}}
            # The node passes the wire through; the companion's own parser takes what the node gives it.
            node = node_parser().parse_args([*scm["args"][2:], "--smi", "udpmc://"])
            assert (node.sensor_port, node.sensor_from) == (P.sensor(i), f"gcs-relay-0.world:{P.feed}")
            argv = component_argv("companion", load_scenario("odcas-head-on"), i, node.keys, "udpmc://", node)
            ns = companion_parser().parse_args(argv)
            assert (ns.sensor_port, ns.sensor_host, ns.sensor_from) == (P.sensor(i), "0.0.0.0", ("gcs-relay-0.world", P.feed))


def _strategic_only() -> str:
    """odcas-head-on with the reactive layer off (the strategic one flies): the same encounter, no sensor."""
    sc = load_scenario("odcas-head-on")
    return scenario_to_toml(replace(sc, odcas=replace(sc.odcas, reactive=False, strategic=True)))


def test_a_scenario_without_the_reactive_layer_gets_no_sensor_wire_in_either() -> None:
    plain = [(4, "conops-motor-fault", None), (2, "odcas-head-on", _strategic_only())]
    for agents, name, toml in plain:
        stack = render_stack(agents, scenario=name, scenario_toml=toml)
        assert "--sensor" not in stack and STACK_FEED not in stack
        k8s = render_k8s(agents, scenario=name, scenario_toml=toml)
        assert "--sensor" not in k8s["swarm-sitl.yaml"] and K8S_FEED not in k8s["swarm-sitl.yaml"]
        by = _k8s_docs(k8s)
        for x in "abcd"[:agents]:
            scm = by[("StatefulSet", f"agent-{x}")]["spec"]["template"]["spec"]["containers"][2]
            assert [p["name"] for p in scm["ports"]] == ["mesh"]
            assert scm["securityContext"] == {"capabilities": {"drop": ["NET_RAW"]}}  # always, as compose's
