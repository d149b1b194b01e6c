"""Key custody in real time (sitl_core.custody): a short `swarm-sitl run` in real processes, looked at from
outside while it flies: each child's command line names only key files of its part's kinds, its key
directory holds only those, and (as root) each runs under its own uid, so the companion's uid cannot open
its FMU's fmu-sign file; the run still flies and leaves its folder as before, and no key in it."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from custody_python import run_as, try_writes
from procs import stop
from rt_ports import claim_port_offset

from sitl_core.custody import HUB, part_files, part_uid
from swarm_sitl.realtime import merge_events
from swarm_sitl.runfolder import RunFolder, read_summary, validate_summary

ROOT = Path(__file__).resolve().parents[2]
AGENTS = 2
MODULE_PART = {"sim_bridge": "vehicle", "fmu_gateway": "fmu", "companion": "companion", "companion.mesh_hub": HUB}


def _offset() -> int:
    return claim_port_offset()


def _launch(python: str, tmp_path: Path, *args: str, umask: int = -1, tmpdir: Path | None = None) -> subprocess.Popen[bytes]:
    env = dict(os.environ, SWARM_SITL_PORT_OFFSET=str(_offset()), PYTHONUNBUFFERED="1")
    if tmpdir is not None:  # where its key custody directories go (tempfile: $TMPDIR)
        env["TMPDIR"] = str(tmpdir)
    out = open(tmp_path / "launcher.out", "wb")  # noqa: SIM115 - the child owns it
    cmd = [python, "-m", "swarm_sitl", "run", "--no-dashboard", "--agents", str(AGENTS), "--out",
           str(tmp_path / "run"), "--keys", str(tmp_path / "keys"), *args]
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
                            umask=umask)


def _children(pid: int) -> dict[int, list[str]]:
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            if ppid == pid:
                out[int(d.name)] = (d / "cmdline").read_bytes().rstrip(b"\0").decode().split("\0")
        except (OSError, IndexError, ValueError):
            continue
    return out


def _uid(pid: int) -> int:
    line = next(x for x in Path(f"/proc/{pid}/status").read_text().splitlines() if x.startswith("Uid:"))
    return int(line.split()[1])


def _part(argv: list[str]) -> tuple[str, int | None]:
    part = MODULE_PART[argv[argv.index("-m") + 1]]
    if part == HUB:
        return part, None
    return part, int(argv[argv.index("--id" if part == "vehicle" else "--agent") + 1])


def _watch_children(proc: subprocess.Popen[bytes], tmp_path: Path) -> dict[int, list[str]]:
    """The launcher's 7 children once the start barrier is past (the custody line printed)."""
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        kids = _children(proc.pid)
        if len(kids) == 1 + 3 * AGENTS and "simulated time 0 now" in (tmp_path / "launcher.out").read_text():
            return kids
        time.sleep(0.5)
    raise AssertionError((tmp_path / "launcher.out").read_text()[-3000:])


def _check_key_files(kids: dict[int, list[str]], run: Path) -> dict[tuple[str, int | None], Path]:
    """Each child names only key files of its part's kinds, all in its own directory, which holds only
    those; returns each part's directory."""
    dirs: dict[tuple[str, int | None], Path] = {}
    for _pid, argv in kids.items():
        part, agent = _part(argv)
        allowed = set(part_files(part, agent, AGENTS))
        named = [Path(a) for a in argv if a.endswith(".key")]
        keydir = Path(argv[argv.index("--keys") + 1]) if "--keys" in argv else None
        assert named or keydir is not None, argv
        assert {p.name for p in named} <= allowed, (part, agent, named)
        assert not any(Path(a).name == "keys" and a != str(keydir) for a in argv)
        held = keydir or named[0].parent
        assert all(p.parent == held for p in named), argv
        assert sorted(p.name for p in held.iterdir()) == sorted(allowed), (part, agent)
        assert not held.is_relative_to(run) and not held.is_relative_to(run.parent / "keys")
        dirs[(part, agent)] = held
    assert len({d for d in dirs.values()}) == len(kids), "two processes share a key directory"
    return dirs


def _check_run(proc: subprocess.Popen[bytes], tmp_path: Path, mode: str) -> dict[str, Any]:
    rc = proc.wait(120)
    log = (tmp_path / "launcher.out").read_text()
    assert rc == 0, log[-3000:]
    run = tmp_path / "run"
    summary = read_summary(run)
    validate_summary(summary)
    assert summary["mode"] == "realtime" and summary["agents"] == AGENTS
    procs = [p for p in json.loads((run / "processes.json").read_text()) if p["process"] != "launcher"]
    assert len(procs) == 1 + 3 * AGENTS and all(p["exit_code"] == 0 for p in procs), procs
    events = [json.loads(x) for x in (run / "events.jsonl").read_text().splitlines()]
    (custody,) = [e for e in events if e["event"] == "key_custody"]
    assert custody["mode"] == mode, custody
    assert {e["source"] for e in events} >= {"world", "gateway", "scm"}  # the FMU process writes both
    assert sum(e["event"] == "award" for e in events) >= 1, "the companions did not fly the mission"
    assert not list(run.rglob("*.key")), "a key in the run folder"
    for a in "AB":
        assert (run / f"agent_{a}.tlog").stat().st_size > 10_000 and (run / f"smi_{a}.log").stat().st_size > 10_000
    return custody


def _companion_cannot_write_the_fmus_files(run: Path, python: str) -> None:
    """Under A's companion's uid, in the run folder as the companion runs (its parents are root's, 0700):
    writing, creating, unlinking or replacing A's FMU's files of the run (its events, capture, log), the
    launcher's world events, or any new file in the folder fails with EACCES; its own event file it can
    append to (so the refusals are the files', not a folder it cannot reach)."""
    hostile: list[tuple[str, str, str | None]] = [
        ("append", "events/A.fmu.jsonl", None),
        ("append", "smi_A.log", None),
        ("append", "logs/A.fmu.log", None),
        ("append", "events/launcher.world.jsonl", None),
        ("unlink", "events/A.fmu.jsonl", None),
        ("replace", "events/A.scm.jsonl", "events/A.fmu.jsonl"),
        ("create", "events/A.gateway.jsonl", None),
        ("create", "logs/A.fmu.exit.json", None),
        ("create", "control", None),
    ]
    got = try_writes(part_uid("companion", 0), python, [*hostile, ("append", "events/A.scm.jsonl", None)], cwd=str(run))
    assert got == ["EACCES"] * len(hostile) + ["ok"], list(zip(hostile, got, strict=False))


@pytest.mark.slow
def test_as_root_each_process_runs_as_its_own_uid_and_the_companion_cannot_open_the_fmus_key(
        tmp_path: Path, python_for_parts: str) -> None:  # fmt: skip
    proc = _launch(python_for_parts, tmp_path, "--duration", "18", umask=0)  # the folder must not rely on it
    try:
        kids = _watch_children(proc, tmp_path)
        dirs = _check_key_files(kids, tmp_path / "run")
        for pid, argv in kids.items():
            part, agent = _part(argv)
            assert _uid(pid) == part_uid(part, agent), (part, agent)
            assert dirs[(part, agent)].stat().st_uid == part_uid(part, agent)
        sign = dirs[("fmu", 0)] / "agent0.fmu-sign.key"
        for who in (("companion", 0), ("vehicle", 0), ("companion", 1), (HUB, None)):
            uid = part_uid(*who)
            r = run_as(uid, python_for_parts, f"open({str(sign)!r}, 'rb')")
            assert r.returncode != 0 and "PermissionError" in r.stderr, (who, r.stderr)
        own = run_as(part_uid("fmu", 0), python_for_parts, f"open({str(sign)!r}, 'rb')")
        assert own.returncode == 0, "the FMU cannot read its own key"
        _companion_cannot_write_the_fmus_files(tmp_path / "run", python_for_parts)
        root = dirs[("fmu", 0)].parents[1]
    finally:
        if proc.poll() is None:
            proc.wait(120)
        stop(proc)
    custody = _check_run(proc, tmp_path, "uid")
    assert custody["processes"]["A.companion"]["uid"] == part_uid("companion", 0)
    assert not root.exists(), "the key directories outlive the run"
    assert all(p.stat().st_uid == os.getuid() for p in (tmp_path / "run" / "events").iterdir())


@pytest.mark.slow
def test_with_no_isolate_each_process_still_gets_only_its_own_keys(tmp_path: Path) -> None:
    proc = _launch(sys.executable, tmp_path, "--duration", "15", "--no-isolate")
    try:
        kids = _watch_children(proc, tmp_path)
        dirs = _check_key_files(kids, tmp_path / "run")
        assert {_uid(pid) for pid in kids} == {os.getuid()}
        root = dirs[("fmu", 0)].parents[1]
    finally:
        if proc.poll() is None:
            proc.wait(120)
        stop(proc)
    custody = _check_run(proc, tmp_path, "dir")
    assert custody["reason"] in ("--no-isolate",) or "not root" in custody["reason"]
    assert "key custody: a directory per process" in (tmp_path / "launcher.out").read_text()
    assert not root.exists()


def test_an_event_is_the_files_source_whatever_its_line_says(tmp_path: Path) -> None:
    """A companion writes only its own event file, but a line in it that names the gateway as its source
    (a forged detection) is merged as the companion's: the merge takes the source from the file."""
    folder = RunFolder.create(tmp_path / "run", "x")
    (folder.path / "events").mkdir()
    (folder.path / "events" / "A.scm.jsonl").write_text(
        '{"t": 1.0, "agent": 0, "event": "detection", "source": "gateway"}\n{"t": 2.0, "agent": 0, "event": "award"}\n')
    (folder.path / "events" / "A.fmu.jsonl").write_text('{"t": 3.0, "agent": 0, "event": "detection", "source": "scm"}\n')
    got = [(e["event"], e["source"]) for e in merge_events(folder)]
    assert got == [("detection", "scm"), ("award", "scm"), ("detection", "fmu")]


def _gone(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True


@pytest.mark.slow
def test_a_sigkilled_launchers_keys_are_removed_by_the_next_start(tmp_path: Path) -> None:
    """`swarm-sitl run` killed with SIGKILL cannot remove its key directories; the next run's start does
    (sitl_core.custody.sweep) and says so in its key_custody event (swept 1); no key is left."""
    keys_tmp = tmp_path / "tmp"
    keys_tmp.mkdir()
    (tmp_path / "first").mkdir()
    proc = _launch(sys.executable, tmp_path / "first", "--duration", "60", "--no-isolate", tmpdir=keys_tmp)
    kids: dict[int, list[str]] = {}
    try:
        kids = _watch_children(proc, tmp_path / "first")
        (root,) = list(keys_tmp.iterdir())
        held = len(list(root.rglob("*.key")))
        assert held == sum(len(part_files(*_part(argv), AGENTS)) for argv in kids.values())
        os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait(60) == -signal.SIGKILL
    finally:
        stop(proc)
        for pid in kids:  # its children, orphaned (each leads its own session): stopped by their pids
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
    deadline = time.monotonic() + 30
    while not all(_gone(pid) for pid in kids) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert len(list(root.rglob("*.key"))) == held, "the SIGKILLed launcher's keys are in the temp dir"
    (tmp_path / "second").mkdir()
    nxt = _launch(sys.executable, tmp_path / "second", "--duration", "3", "--no-isolate", "--vehicles-only",
                  tmpdir=keys_tmp)
    try:
        rc = nxt.wait(120)
    finally:
        stop(nxt)
    assert rc == 0, (tmp_path / "second" / "launcher.out").read_text()[-3000:]
    assert not root.exists() and list(keys_tmp.rglob("*.key")) == [] and list(keys_tmp.iterdir()) == []
    events = [json.loads(x) for x in (tmp_path / "second" / "run" / "events.jsonl").read_text().splitlines()]
    (custody,) = [e for e in events if e["event"] == "key_custody"]
    assert custody["swept"] == 1, custody
