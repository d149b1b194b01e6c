"""Many hosts on one machine: Linux network namespaces stand in for two drone hosts and a ground station.

    netns h1 (10.213.77.1): agents A, B        netns h2 (10.213.77.2): agents C, D
        each agent: `swarm-sitl node sim_bridge|fmu_gateway|companion ... --runs RUNS` (compose's code path),
        the SMI on an interface-local ff11:: group (a port per agent), the mesh by unicast to the peers
    netns gcs (10.213.77.3): `swarm-sitl node world` (relay, fault injection, run folder) and a pymavlink GCS
    netns br: the bridge br0 joining the three veth pairs; no interface of the host's own namespace is used

Nothing leaves the host: every address is inside namespaces this test creates, and they are deleted in a
finally (with every process started here, stopped by its pid). Skipped where `ip netns add` is not
permitted (not root, no CAP_SYS_ADMIN, no iproute2).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
import uuid
from pathlib import Path

import pytest

from sitl_core.keys import HOLDERS, PUBLIC_KINDS, generate_keys, key_name
from swarm_sitl.realtime import Ports
from swarm_sitl.runfolder import read_events, read_summary
from swarm_sitl.scenario import agent_id, load_scenario, scenario_to_toml, with_overrides

REPO = Path(__file__).resolve().parents[2]
IP = shutil.which("ip")
SUBNET = "10.213.77"
SMI_GROUP = "ff11:7079:7468:6f6e:6465:6d6f:6d63:6173"  # interface-local: the kernel never transmits it
MESH_PORT = 14600
DURATION_S = 75.0  # the ConOps fault on D is at 50 s


def _netns_refusal() -> str | None:
    """None when namespaces can be made here, else why not (the skip reason)."""
    if IP is None:
        return "no `ip` command (iproute2)"
    if os.geteuid() != 0:
        return "network namespaces need root"
    name = f"swn-probe-{uuid.uuid4().hex[:6]}"
    r = subprocess.run([IP, "netns", "add", name], capture_output=True, text=True, timeout=20)
    if r.returncode != 0:
        return f"`ip netns add` not permitted: {r.stderr.strip()[:200]}"
    subprocess.run([IP, "netns", "del", name], capture_output=True, timeout=20)
    return None


NO_NETNS = _netns_refusal()
pytestmark = [pytest.mark.slow, pytest.mark.skipif(NO_NETNS is not None, reason=str(NO_NETNS))]


def _ip(*args: str) -> None:
    assert IP is not None
    r = subprocess.run([IP, *args], capture_output=True, text=True, timeout=20)
    assert r.returncode == 0, f"ip {' '.join(args)}: {r.stderr}"


class Hosts:
    """Namespaces h1, h2, gcs on a bridge in namespace br; `close()` deletes them all."""

    def __init__(self, tag: str) -> None:
        self.ns = {h: f"swn-{tag}-{h}" for h in ("br", "h1", "h2", "gcs")}
        self.addr = {"h1": f"{SUBNET}.1", "h2": f"{SUBNET}.2", "gcs": f"{SUBNET}.3"}
        self.made: list[str] = []

    def build(self) -> None:
        for ns in self.ns.values():
            _ip("netns", "add", ns)
            self.made.append(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        br = self.ns["br"]
        _ip("-n", br, "link", "add", "br0", "type", "bridge")
        _ip("-n", br, "link", "set", "br0", "up")
        for h, a in self.addr.items():
            _ip("-n", br, "link", "add", f"v-{h}", "type", "veth", "peer", "name", "eth0", "netns", self.ns[h])
            _ip("-n", br, "link", "set", f"v-{h}", "master", "br0", "up")
            _ip("-n", self.ns[h], "addr", "add", f"{a}/24", "dev", "eth0")
            _ip("-n", self.ns[h], "link", "set", "eth0", "up")  # also gives the ff00::/8 route the SMI joins on

    def close(self) -> None:
        assert IP is not None
        for ns in reversed(self.made):
            subprocess.run([IP, "netns", "del", ns], capture_output=True, timeout=20)


class Procs:
    """Processes started inside namespaces; every one stopped by its own pid."""

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        logs.mkdir(parents=True, exist_ok=True)

    def start(self, name: str, ns: str, argv: list[str], env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
        assert IP is not None
        with open(self.logs / f"{name}.log", "wb") as log:
            p = subprocess.Popen([IP, "netns", "exec", ns, *argv], stdout=log, stderr=subprocess.STDOUT, cwd=REPO,
                                 env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}, start_new_session=True)  # fmt: skip
        self.procs[name] = p
        return p

    def stop_all(self) -> None:
        live = [p for p in self.procs.values() if p.poll() is None]
        for p in live:
            p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 20.0
        for p in live:
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def _keys_for(keys: Path, out: Path, part: str, agent: int, agents: int) -> Path:
    """A directory with only the keys of `part`'s trust boundaries (as compose's secrets give them)."""
    out.mkdir(mode=0o700, parents=True)
    names = [key_name(k, None if k == "swarm" else agent) for k in HOLDERS[part]]
    if part == "companion":
        names += [key_name(k, j) for j in range(agents) for k in PUBLIC_KINDS]
    for n in names:
        shutil.copy2(keys / n, out / n)
    return out


GCS_SCRIPT = textwrap.dedent("""
    import json, sys, time
    from pymavlink import mavutil
    c = mavutil.mavlink_connection("udpout:127.0.0.1:14550", source_system=255)
    seen, last, t_end = {}, 0.0, time.monotonic() + float(sys.argv[1])
    while time.monotonic() < t_end and len(seen) < int(sys.argv[2]):
        if time.monotonic() - last > 1.0:
            c.mav.heartbeat_send(6, 8, 0, 0, 0)
            last = time.monotonic()
        m = c.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
        if m is not None and m.get_srcComponent() == 1:
            seen.setdefault(m.get_srcSystem(), m.custom_mode)
    print(json.dumps(sorted(seen)))
""")


def test_four_agents_on_two_namespaced_hosts_agree_on_the_reallocation(tmp_path: Path) -> None:
    sc = with_overrides(load_scenario("conops-motor-fault"), duration_s=DURATION_S)
    n = sc.agents.count
    scenario = tmp_path / "scenario.toml"
    scenario.write_text(scenario_to_toml(sc), encoding="utf-8")
    generate_keys(tmp_path / "keys", n)
    runs = tmp_path / "runs"
    hosts = Hosts(uuid.uuid4().hex[:6])
    procs = Procs(tmp_path / "logs")
    py = [sys.executable, "-m", "swarm_sitl"]
    where = {i: "h1" if i < n // 2 else "h2" for i in range(n)}
    gcs_out = ""
    try:
        hosts.build()
        world = procs.start("world", hosts.ns["gcs"], [*py, "node", "world", "--scenario", str(scenario), "--runs",
                                                       str(runs), "--gcs-listen", "0.0.0.0:14550"])  # fmt: skip
        for i in range(n):
            h, ident = where[i], agent_id(i)
            common = ["--agent", str(i), "--scenario", str(scenario), "--runs", str(runs),
                      "--smi", f"udpmc://[{SMI_GROUP}]:{Ports().smi(i)}"]  # fmt: skip
            peers = ",".join(f"{hosts.addr[where[j]]}:{MESH_PORT + j}" for j in range(n) if j != i)
            for comp, part, extra in (
                ("sim_bridge", "vehicle", ["--api-url", f"udpin://0.0.0.0:{14540 + i}",
                                           "--gcs-url", f"udpout://{hosts.addr['gcs']}:{Ports().relay(i)}"]),
                ("fmu_gateway", "fmu", []),
                ("companion", "companion", ["--mesh-bind", f"{hosts.addr[h]}:{MESH_PORT + i}"]),
            ):  # fmt: skip
                keys = _keys_for(tmp_path / "keys", tmp_path / "keys-by-part" / f"{ident}.{part}", part, i, n)
                procs.start(f"{ident}.{part}", hosts.ns[h], [*py, "node", comp, *common, "--keys", str(keys), *extra],
                            env={"SWARM_SITL_MESH_PEERS": peers})  # fmt: skip
        gcs = procs.start("gcs", hosts.ns["gcs"], [sys.executable, "-c", GCS_SCRIPT, "150", str(n)])
        gcs.wait(200)
        gcs_out = (tmp_path / "logs" / "gcs.log").read_text()
        world.wait(DURATION_S + 240.0)  # bounded: start-up, the scenario, the exit lines, the report
    finally:
        procs.stop_all()
        hosts.close()
    logs = {p.name: p.read_text(errors="replace")[-1500:] for p in (tmp_path / "logs").glob("*.log")}
    assert json.loads(gcs_out.strip().splitlines()[-1]) == [1, 2, 3, 4], (gcs_out, logs.get("world.log"))
    assert world.returncode == 0, logs.get("world.log")
    (run,) = [p for p in runs.iterdir() if p.is_dir()]
    summary = read_summary(run)
    (fault,) = summary["faults"]
    assert fault["agent"] == 3 and fault["detected_s"] is not None and fault["reallocated_s"] is not None, fault
    # The ConOps reallocation agreed across namespaces: every companion's last assignment after the fault,
    # A and B on host h1, C and D on host h2, is the same (epoch, digest).
    last = {}
    for i in range(n):
        mine = [e for e in read_events(run / "events" / f"{agent_id(i)}.scm.jsonl")
                if e["event"] == "assignment" and e["t"] > fault["onset_s"]]  # fmt: skip
        assert mine, f"{agent_id(i)} held no new assignment after the fault"
        last[agent_id(i)] = (mine[-1]["epoch"], mine[-1]["digest"])
    assert len(set(last.values())) == 1, last
    ended = {p["process"]: p["exit_code"] for p in json.loads((run / "processes.json").read_text())}
    assert all(ended[f"{agent_id(i)}.{c}"] == 0 for i in range(n) for c in ("vehicle", "fmu", "companion")), ended
