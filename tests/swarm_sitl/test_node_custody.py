"""Key custody in `swarm-sitl node agent` (swarm mode's one container per agent): its three children each
get only their part's keys from the container's secrets, and as root each runs under its own uid, so the
companion child cannot read the FMU child's keys; a control file another part's uid wrote is not obeyed; in a
world's run each child writes only its own files (its own logs/ and control/ folders), so the companion's uid
cannot create, forge or replace the FMU's (EACCES) and the run still completes with its record."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import free_udp6_port
from custody_python import run_as, try_writes
from procs import stop
from rt_ports import claim_port_offset

from sitl_core.custody import part_files, part_uid
from sitl_core.keys import generate_keys

ROOT = Path(__file__).resolve().parents[2]
AGENT = 3  # D of conops-motor-fault: its loopback ports (15530..) are clear of the other node tests' (B: 15510..)
COMPONENT_PART = {"sim_bridge": "vehicle", "fmu_gateway": "fmu", "companion": "companion"}


def _children(pid: int) -> dict[int, list[str]]:
    out = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out[int(d.name)] = (d / "cmdline").read_bytes().rstrip(b"\0").decode().split("\0")
            except (OSError, IndexError, ValueError):
                continue
    return out


def _uid(pid: int) -> int:
    return int(next(x for x in Path(f"/proc/{pid}/status").read_text().splitlines() if x.startswith("Uid:")).split()[1])


def _agent(python: str, tmp_path: Path, *extra: str) -> subprocess.Popen[bytes]:
    generate_keys(tmp_path / "secrets", 4)
    out = open(tmp_path / "agent.out", "wb")  # noqa: SIM115 - the child owns it
    cmd = [python, "-m", "swarm_sitl", "node", "agent", "--agent", str(AGENT), "--keys", str(tmp_path / "secrets"),
           "--smi", f"udpmc://[ff11:7079:7468:6f6e:6465:6d6f:6d63:6173]:{free_udp6_port()}", "--mesh-bind", "127.0.0.1:0", *extra]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)


def _three(proc: subprocess.Popen[bytes], tmp_path: Path) -> dict[int, list[str]]:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        kids = _children(proc.pid)
        if len(kids) == 3:
            return kids
        time.sleep(0.3)
    raise AssertionError((tmp_path / "agent.out").read_text()[-3000:])


# What each child says once it has read its keys and bound its sockets (the companion: its first auction,
# held over its signed mesh link).
SET_UP = (f"fmu {AGENT} monitoring", f"vehicle {AGENT} sysid {AGENT + 1} ready", '"event": "auction"')


def _wait_said(proc: subprocess.Popen[bytes], tmp_path: Path, lines: tuple[str, ...], timeout_s: float = 90) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        out = (tmp_path / "agent.out").read_text(errors="replace")
        if all(x in out for x in lines):
            return
        time.sleep(0.2)
    raise AssertionError((tmp_path / "agent.out").read_text(errors="replace")[-3000:])


def _check(kids: dict[int, list[str]]) -> dict[str, Path]:
    dirs = {}
    for argv in kids.values():
        part = COMPONENT_PART[argv[argv.index("node") + 1]]
        keydir = Path(argv[argv.index("--keys") + 1])
        assert sorted(p.name for p in keydir.iterdir()) == sorted(part_files(part, AGENT, 4)), part
        dirs[part] = keydir
    assert len(set(dirs.values())) == 3
    return dirs


def test_as_root_each_child_of_the_agent_has_its_own_uid_and_only_its_keys(tmp_path: Path,
                                                                           python_for_parts: str) -> None:
    proc = _agent(python_for_parts, tmp_path)
    try:
        kids = _three(proc, tmp_path)
        dirs = _check(kids)
        for pid, argv in kids.items():
            part = COMPONENT_PART[argv[argv.index("node") + 1]]
            assert _uid(pid) == part_uid(part, AGENT) == dirs[part].stat().st_uid
        sign = dirs["fmu"] / f"agent{AGENT}.fmu-sign.key"
        comp = part_uid("companion", AGENT)
        r = run_as(comp, python_for_parts, f"open({str(sign)!r}, 'rb')")
        assert r.returncode != 0 and "PermissionError" in r.stderr, r.stderr
        _wait_said(proc, tmp_path, SET_UP)  # the children set up under their uids (keys read, sockets bound)
        assert len(_children(proc.pid)) == 3, (tmp_path / "agent.out").read_text()[-3000:]  # and keep running
    finally:
        stop(proc, 30.0, group=True)
    out = (tmp_path / "agent.out").read_text()
    assert "key custody: a uid per component" in out, out[-2000:]
    assert not dirs["fmu"].parent.parent.exists(), "the keys outlive the agent"
    for pid in kids:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


def test_the_agents_children_get_only_their_own_keys_on_one_uid_too(tmp_path: Path) -> None:
    proc = _agent(sys.executable, tmp_path, "--no-isolate")
    try:
        kids = _three(proc, tmp_path)
        _check(kids)
        assert {_uid(pid) for pid in kids} == {os.getuid()}
    finally:
        stop(proc, 30.0, group=True)
    assert "a directory per component, one uid (--no-isolate)" in (tmp_path / "agent.out").read_text()


OBEY = """
import os, signal, sys
from pathlib import Path
from swarm_sitl.node import obey_control
got = []
signal.signal(signal.SIGTERM, lambda s, f: got.append(s))
path = Path(sys.argv[1])
check = obey_control(path, None, {int(x) for x in sys.argv[2].split(",")})
for _ in range(3):
    check()
print(len(got), path.exists())
"""


def _obey(path: Path, owners: str) -> str:
    return subprocess.run([sys.executable, "-c", OBEY, str(path), owners], capture_output=True, text=True,
                          timeout=60, check=True).stdout.strip().splitlines()[-1]


def test_a_part_folder_when_its_agent_made_one_else_the_flat_folder(tmp_path: Path) -> None:
    from swarm_sitl.node import control_files
    from swarm_sitl.realtime import part_folder

    (tmp_path / "control").mkdir()
    assert part_folder(tmp_path, "control", "D.fmu") == tmp_path / "control"  # compose: flat names
    assert control_files(tmp_path, "D.companion") == [tmp_path / "control" / "D.companion"]
    for name in ("D.companion", "D.vehicle"):
        (tmp_path / "control" / name).mkdir()
    assert part_folder(tmp_path, "control", "D.vehicle") == tmp_path / "control" / "D.vehicle"
    assert control_files(tmp_path, "D.companion") == [tmp_path / "control" / "D.companion" / "D.companion",
                                                      tmp_path / "control" / "D.vehicle" / "D.companion"]
    assert control_files(tmp_path, "D.fmu") == [tmp_path / "control" / "D.fmu"]


def test_a_control_file_is_obeyed_once_and_only_from_its_owners(tmp_path: Path) -> None:
    path = tmp_path / "control" / "D.fmu"
    path.parent.mkdir()
    path.write_text("SIGTERM")
    assert _obey(path, f"{os.getuid()}") == "1 False"  # obeyed and consumed
    path.write_text("SIGTERM")
    assert _obey(path, f"{os.getuid() + 1}") == "0 True"  # written by a uid it does not obey: ignored


def test_as_root_a_control_file_the_child_cannot_consume_is_obeyed_once(tmp_path: Path, python_for_parts: str) -> None:
    """In the stack a vehicle node's signal to its companion is in the vehicle's own control folder
    (swarm_sitl.node.control_files), not the companion's to remove, so the check remembers it rather than
    obey it again (a SIGSTOP twice)."""
    path = tmp_path / "control" / "D.fmu"
    path.parent.mkdir()
    path.parent.chmod(0o755)
    path.write_text("SIGTERM")
    me = part_uid("fmu", AGENT)
    os.chmod(tmp_path, 0o755)  # its cwd (entered before the uid change: tmp_path's parents are root's)
    r = subprocess.run([python_for_parts, "-c", OBEY, "control/D.fmu", "0"], capture_output=True, text=True,
                       timeout=60, check=False, user=me, group=me, extra_groups=[], cwd=tmp_path)
    assert r.returncode == 0 and r.stdout.strip().splitlines()[-1] == "1 True", r.stderr


@pytest.mark.slow
@pytest.mark.parametrize("fault", ["none", "scm_crash"])
def test_as_root_the_agents_children_fly_a_world_run_under_their_own_uids(python_for_parts: str, fault: str) -> None:
    """The stack's shape on one host: `node world` and one `node agent` on a shared runs root. The children,
    each under its own uid, join the world's run, meet its start barrier, write their events, tlog, capture,
    logs and exit records into their own folders of it, and the world's summary is as before. With an
    scm_crash the vehicle node's signal, in its own control folder, is what kills its companion."""
    import json
    import shutil
    import tempfile
    from dataclasses import replace

    from swarm_sitl.realtime import Ports
    from swarm_sitl.runfolder import read_summary, validate_summary
    from swarm_sitl.scenario import FaultSpec, load_scenario, scenario_to_toml

    base = Path(tempfile.mkdtemp(prefix="node-custody-", dir="/tmp"))  # the runs root: the children's too
    procs: list[subprocess.Popen[bytes]] = []
    try:
        base.chmod(0o755)
        sc = load_scenario("conops-motor-fault")
        faults = () if fault == "none" else (FaultSpec(5.0, 0, fault),)
        sc = replace(sc, name="custody-one", duration_s=14.0, faults=faults, agents=replace(sc.agents, count=1, homes=()))
        (base / "one.toml").write_text(scenario_to_toml(sc))
        generate_keys(base / "secrets", 1)
        (base / "secrets").chmod(0o700)
        off = claim_port_offset()
        gcs = 20000 + 100 * (os.getpid() % 80) + 62
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        world = [python_for_parts, "-m", "swarm_sitl", "node", "world", "--scenario", str(base / "one.toml"), "--runs",
                 str(base / "runs"), "--gcs-listen", f"127.0.0.1:{gcs}", "--bind-host", "127.0.0.1", "--no-report"]
        agent = [python_for_parts, "-m", "swarm_sitl", "node", "agent", "--agent", "0", "--scenario", str(base / "one.toml"),
                 "--keys", str(base / "secrets"), "--runs", str(base / "runs"),
                 "--smi", f"udpmc://[ff11:7079:7468:6f6e:6465:6d6f:6d63:6173]:{free_udp6_port()}",
                 "--gcs-url", f"udpout://127.0.0.1:{Ports(off).relay(0)}", "--mesh-bind", "127.0.0.1:0"]
        for name, cmd, extra in (("world", world, {"SWARM_SITL_PORT_OFFSET": str(off)}), ("agent", agent, {})):
            out = open(base / f"{name}.out", "wb")  # noqa: SIM115 - the child owns it
            procs.append(subprocess.Popen(cmd, cwd=ROOT, env={**env, **extra}, stdout=out, stderr=subprocess.STDOUT,
                                          start_new_session=True))
        run = _flying_run(base, procs)
        if fault == "none":
            _companion_cannot_write_the_fmus_files(run, python_for_parts)
        rc = procs[0].wait(180)
        procs[1].wait(60)
        said = (base / "world.out").read_text() + (base / "agent.out").read_text()
        assert rc == 0, said[-4000:]
        assert "key custody: a uid per component" in (base / "agent.out").read_text(), said[-3000:]
        assert [p for p in (base / "runs").iterdir() if p.is_dir()] == [run]
        ended = {"vehicle", "fmu"} | ({"companion"} if fault == "none" else set())  # SIGKILL: no exit record
        for part in ended:  # each one's log and exit record in its own folder
            assert (run / "logs" / f"A.{part}" / f"A.{part}.exit.json").exists()
        for part in ("vehicle", "fmu", "companion"):
            assert (run / "logs" / f"A.{part}" / f"A.{part}.log").stat().st_size > 0
        summary = read_summary(run)
        validate_summary(summary)
        table = json.loads((run / "processes.json").read_text())
        assert sorted((p["process"], p["exit_code"], p["killed_by_fault"]) for p in table if p["process"] != "world") == [
            ("A.companion", 0 if fault == "none" else None, fault != "none"), ("A.fmu", 0, False),
            ("A.vehicle", 0, False)], table
        events = [json.loads(x) for x in (run / "events.jsonl").read_text().splitlines()]
        if fault != "none":
            (inj,) = [e for e in events if e["event"] == "fault_injection"]
            assert inj["process"] == "A.companion" and "control file" in inj["via"], inj
            log = (run / "logs" / "A.companion" / "A.companion.log").read_text()
            assert "SIGKILL by the scenario's fault" in log, log[-2000:]
        (custody,) = [e for e in events if e["event"] == "key_custody"]
        assert custody["mode"] == "uid" and custody["processes"]["A.fmu"]["uid"] == part_uid("fmu", 0)
        assert {e["source"] for e in events} >= {"scm", "gateway", "world"}
        assert (run / "agent_A.tlog").stat().st_size > 10_000 and (run / "smi_A.log").stat().st_size > 10_000
        assert not list(run.rglob("*.key"))
    finally:
        for p in procs:
            stop(p, 30.0, group=True)
        shutil.rmtree(base, ignore_errors=True)


def _flying_run(base: Path, procs: list[subprocess.Popen[bytes]]) -> Path:
    """The world's run folder once the agent's FMU child is at the start barrier in its own folder."""
    deadline = time.monotonic() + 150
    while time.monotonic() < deadline and all(p.poll() is None for p in procs):
        runs = [p for p in (base / "runs").glob("*") if p.is_dir()]
        if runs and list((runs[0] / "logs" / "A.fmu").glob("start.A.fmu.ready.*")):
            return runs[0]
        time.sleep(0.2)
    raise AssertionError(((base / "world.out").read_text() + (base / "agent.out").read_text())[-4000:])


def _companion_cannot_write_the_fmus_files(run: Path, python: str) -> None:
    """Under the companion's uid: every way to write, forge or replace the FMU's files of the run (its log,
    exit record, start barrier, control file, events, capture) or to stop the run in another's name fails
    with EACCES; its own folder it can write (so the refusals are the folders', not a broken probe)."""
    logs, control, own = run / "logs" / "A.fmu", run / "control", run / "logs" / "A.companion"
    hostile: list[tuple[str, str, str | None]] = [
        ("append", str(logs / "A.fmu.log"), None),
        ("create", str(logs / "A.fmu.exit.json"), None),
        ("create", str(run / "logs" / "A.fmu.exit.json"), None),  # where the world looks in compose
        ("create", str(run / "logs" / "start.A.fmu.ready.1"), None),
        ("unlink", str(logs / "A.fmu.log"), None),
        ("create", str(control / "stop"), None),
        ("create", str(control / "A.fmu" / "stop"), None),
        ("create", str(control / "A.fmu" / "A.fmu"), None),
        ("create", str(control / "A.vehicle" / "A.companion"), None),  # a signal in its vehicle's name
        ("append", str(run / "events" / "A.fmu.jsonl"), None),
        ("create", str(run / "events" / "A.gateway.jsonl"), None),
        ("append", str(run / "smi_A.log"), None),
    ]
    ops = [*hostile, ("create", str(own / "probe"), None), ("replace", str(own / "probe"), str(logs / "start.A.fmu"))]
    got = try_writes(part_uid("companion", 0), python, ops)
    assert got[:len(hostile)] == ["EACCES"] * len(hostile), list(zip(hostile, got, strict=False))
    assert got[len(hostile):] == ["ok", "EACCES"], got
