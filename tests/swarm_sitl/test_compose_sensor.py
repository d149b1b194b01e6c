"""The proximity sensor feed under compose (issue 13): the compose file gives each companion of a scenario
that flies the reactive layer its sensor port on its namespace's interface and the world's feed address as the
one source, and gives the world the targets; the world's feed (run here on loopback, real sockets) resolves
each target once, sends from its fixed port, and a target that does not resolve gets nothing, said. The
launch in containers is in test_compose_e2e.py."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest
from rt_ports import claim_port_offset

from companion.sensor_wire import SensorPort
from swarm_sitl.compose import WORLD_SERVICE, component_command, render_compose, sensor_targets, world_command
from swarm_sitl.compose_world import ComposeWorld, _parser, _targets
from swarm_sitl.node import _parser as node_parser
from swarm_sitl.node import component_argv
from swarm_sitl.realtime import Ports
from swarm_sitl.runfolder import RunFolder
from swarm_sitl.scenario import load_scenario, scenario_to_toml
from swarm_sitl.sensor_feed import Truth
from tests.swarm_sitl.test_compose import _services


def _command(block: str) -> list[str]:
    body = block.split("    command:\n", 1)[1].split("\n    secrets:", 1)[0].split("\n    stop_grace_period", 1)[0]
    return [line.strip()[3:-1] for line in body.splitlines() if line.startswith("      - ")]


def test_a_reactive_scenarios_companions_get_the_worlds_feed_and_the_world_their_ports() -> None:
    sc = load_scenario("odcas-head-on")
    for text in (render_compose(2, scenario=sc.name), render_compose(2, scenario=sc.name, scenario_toml=scenario_to_toml(sc))):
        svc = _services(text)
        p = Ports()
        for i, a in enumerate("ab"):
            cmd = _command(svc[f"agent-{a}-scm"])
            assert cmd[cmd.index("--sensor-port") + 1] == str(p.sensor(i))
            assert cmd[cmd.index("--sensor-host") + 1] == "0.0.0.0"  # the namespace's interface, not loopback
            assert cmd[cmd.index("--sensor-from") + 1] == f"gcs-relay:{p.feed}"  # the world's address only
            assert str(p.sensor(i)) not in svc[f"agent-{a}-sim"]  # never published on the host
            assert "cap_drop:\n      - NET_RAW" in svc[f"agent-{a}-scm"]  # no raw socket: no forged source address
        world = _command(svc["gcs-relay"])
        assert world[world.index("--sensor-to") + 1] == f"agent-a-sim:{p.sensor(0)},agent-b-sim:{p.sensor(1)}"
    assert WORLD_SERVICE == "gcs-relay" and sensor_targets(2) == ["agent-a-sim:15505", "agent-b-sim:15515"]


def test_a_scenario_without_the_reactive_layer_has_no_sensor_wire() -> None:
    text = render_compose(4)
    assert "--sensor" not in text
    assert "--sensor-port" not in component_command("scm", 0, "x") and "--sensor-to" not in world_command("x")


def test_the_companion_node_passes_the_sensor_wire_to_the_companion() -> None:
    sc = load_scenario("odcas-head-on")
    cmd = component_command("scm", 1, sc.name, reactive=True)
    a = node_parser().parse_args([*cmd[2:], "--smi", "udpmc://"])  # as the entrypoint execs it (adds --smi)
    argv = component_argv("companion", sc, 1, a.keys, "udpmc://", a)
    assert argv[argv.index("--sensor-port") + 1] == str(Ports().sensor(1))
    assert argv[argv.index("--sensor-host") + 1] == "0.0.0.0"
    assert argv[argv.index("--sensor-from") + 1] == f"gcs-relay:{Ports().feed}"
    from companion.__main__ import _parser as companion_parser

    ns = companion_parser().parse_args(argv)
    assert (ns.sensor_port, ns.sensor_host, ns.sensor_from) == (Ports().sensor(1), "0.0.0.0", ("gcs-relay", Ports().feed))


def test_the_worlds_sensor_to_is_parsed_strictly() -> None:
    assert _targets("agent-a-sim:15505, agent-b-sim:15515") == [("agent-a-sim", 15505), ("agent-b-sim", 15515)]
    for bad in ("agent-a-sim", "agent-a-sim:0", ":15505", "h:port"):
        with pytest.raises(SystemExit):
            _parser().parse_args(["--runs", "/tmp/x", "--sensor-to", bad])


def test_the_world_feeds_each_resolved_companion_from_its_feed_port_and_skips_one_that_does_not_resolve(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Both sensors of odcas-head-on on loopback (the world bound on 127.0.0.1): A's companion port, pinned to
    the feed's address by name (localhost, resolved as the companion does), takes the world's scans; B's name
    does not resolve, so B's sensor is not run and the world says why."""
    ports = Ports(claim_port_offset())
    monkeypatch.setenv("SWARM_SITL_PORT_OFFSET", str(ports.offset))
    sc = load_scenario("odcas-head-on")
    rx = SensorPort(0, "127.0.0.1", only_from=(socket.gethostbyname("localhost"), ports.feed))
    runs = tmp_path / "runs"
    folder = RunFolder.create(None, sc.name, root=runs)
    target = ("localhost", rx.sock.getsockname()[1])
    world = ComposeWorld(sc, folder, runs, ("127.0.0.1", 0), "127.0.0.1", 1.0, [target, ("no-such-agent.invalid", 9)])
    said: list[str] = []
    world.log = said.append
    try:
        feed = world._sensor_feed()
        assert feed is not None and set(feed.sensors) == {0}
        assert feed.targets[0] == ("127.0.0.1", target[1]) and feed.sock.getsockname() == ("127.0.0.1", ports.feed)
        assert any("B: no-such-agent.invalid does not resolve" in line for line in said), said
        world.feed = feed
        a = Truth((40.0, -10.0, -10.0), (0.0, 2.0, 0.0), 0.0, True, 0.0)
        b = Truth((40.0, 10.0, -10.0), (0.0, -2.0, 0.0), 0.0, True, 0.0)
        got = []
        for k in range(100):  # 1 s of simulated time in 10 ms steps
            feed.step(0.01 * k, [a, b])
            if (scan := rx.poll(0.01 * k)) is not None:
                got.append(scan)
        assert feed.sent[0] > 0 and rx.stats.scans > 0 and rx.stats.refused == 0
        assert any(contacts for _, contacts in got)  # B, 20 m ahead of A, is in A's picture
    finally:
        world.stop()
        rx.close()
