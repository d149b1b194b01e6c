"""`swarm-sitl node`: what each docker-compose container runs is accepted by that component's own parser,
matches the compose file, and a node actually starts and stops."""

from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

from sitl_core.keys import generate_keys
from swarm_sitl.compose import component_command
from swarm_sitl.node import COMPONENTS, component_argv
from swarm_sitl.scenario import load_scenario


def _ns(**kw):
    base = {"scenario": "conops-motor-fault", "api_url": None, "gcs_url": None, "mesh_bind": None, "speed": 1.0}
    return argparse.Namespace(**{**base, **kw})


def _component_parser(component: str) -> argparse.ArgumentParser:
    if component == "sim_bridge":
        from sim_bridge.process import build_parser
    elif component == "fmu_gateway":
        from fmu_gateway.__main__ import build_parser
    else:
        from companion.__main__ import _parser as build_parser
    return build_parser()


@pytest.mark.parametrize("component", COMPONENTS)
def test_component_argv_is_accepted_by_the_components_own_parser(component, tmp_path):
    sc = load_scenario("conops-motor-fault")
    argv = component_argv(component, sc, 3, str(tmp_path), "udpmc://", _ns(
        api_url="udpin://0.0.0.0:14543", gcs_url="udpout://gcs-relay:14560", mesh_bind="0.0.0.0:14600"))
    ns = _component_parser(component).parse_args(argv)  # an unknown or malformed flag exits here
    assert str(tmp_path) in " ".join(argv)
    assert vars(ns)  # parsed into the component's own options


def test_compose_commands_are_node_commands():
    for comp, name in (("sim", "sim_bridge"), ("fmu", "fmu_gateway"), ("scm", "companion")):
        cmd = component_command(comp, 1, "conops-motor-fault")
        assert cmd[:3] == ["swarm-sitl", "node", name] and "--agent" in cmd


def test_unknown_agent_is_refused():
    r = subprocess.run([sys.executable, "-m", "swarm_sitl", "node", "fmu_gateway", "--agent", "9", "--smi", "udpmc://"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--agent 9" in r.stderr


def test_fmu_node_starts_and_stops_on_sigterm(tmp_path):
    generate_keys(tmp_path, 4)
    p = subprocess.Popen([sys.executable, "-m", "swarm_sitl", "node", "fmu_gateway", "--agent", "1", "--keys",
                          str(tmp_path), "--smi", "udpmc://[ff11:7079:7468:6f6e:6465:6d6f:6d63:6173]:25999"],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        import time

        time.sleep(4.0)
        assert p.poll() is None, p.stdout.read() if p.stdout else ""
        p.terminate()
        p.wait(20)
        assert p.returncode in (0, -15)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
