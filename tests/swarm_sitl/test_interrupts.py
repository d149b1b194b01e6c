"""Runs that do not reach their end (issue 12): SIGINT/SIGTERM, a write error, a reused --out. Every run
that made a folder leaves a valid summary.json (`"complete": false` and the reason when it stopped early),
every file closed and parseable (tlogs end on a frame boundary, SMI captures on a line), buses closed."""

from __future__ import annotations

import csv
import errno
import json
import os
import re
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from rt_ports import claim_port_offset

from swarm_sitl.runfolder import read_events, read_summary, validate_summary
from swarm_sitl.scenario import parse_scenario

ROOT = Path(__file__).resolve().parents[2]
ONE_AGENT = """
name = "one"
duration_s = 120
[agents]
count = 1
[[faults]]
t_s = 1.0
agent = "A"
kind = "motor_efficiency"
instance = 2
magnitude = 0.3
"""
SMI_LINE = re.compile(r"\(\d+\.\d+\) \S+ [0-9A-F]{3,8}#{1,2}[0-9A-F]* [RT]")


def tlog_frames(path: Path) -> int:
    """Frames in a tlog (8-byte time + one MAVLink frame each); asserts it ends exactly on a frame."""
    data = path.read_bytes()
    pos = n = 0
    while pos < len(data):
        head = pos + 8
        assert head + 3 <= len(data) and data[head] in (0xFD, 0xFE), f"{path.name}: torn at byte {pos}"
        if data[head] == 0xFD:
            size = 12 + data[head + 1] + (13 if data[head + 2] & 1 else 0)
        else:
            size = 8 + data[head + 1]
        pos = head + size
        n += 1
    assert pos == len(data), f"{path.name}: ends inside a frame"
    return n


def assert_folder_parses(folder: Path, agents: str = "A") -> dict[str, Any]:
    summary = read_summary(folder)
    validate_summary(summary)
    for line in (folder / "events.jsonl").read_text().splitlines():
        json.loads(line)  # every line whole
    with (folder / "trajectory.csv").open(newline="") as f:
        rows = list(csv.reader(f))
    assert len(rows) > 1 and all(len(r) == len(rows[0]) for r in rows)
    with (folder / "coverage.csv").open(newline="") as f:
        assert all(len(r) == 2 for r in csv.reader(f))
    json.loads((folder / "geometry.json").read_text())
    parse_scenario((folder / "scenario.toml").read_text())
    for a in agents:
        assert tlog_frames(folder / f"agent_{a}.tlog") > 0
        smi = folder / f"smi_{a}.log"
        if smi.exists():
            text = smi.read_text()
            assert text.endswith("\n")
            assert all(SMI_LINE.fullmatch(line) for line in text.splitlines())
    return summary


def start_sim(tmp_path: Path, *args: str, **kw: Any) -> subprocess.Popen[str]:
    (tmp_path / "one.toml").write_text(ONE_AGENT)
    return subprocess.Popen([sys.executable, "-m", "swarm_sitl", "sim", "--scenario", "one.toml", "--keys", "k",
                             "--no-progress", "--no-report", *args], cwd=tmp_path, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env={**os.environ, "PYTHONPATH": str(ROOT)}, **kw)  # fmt: skip


def wait_for_rows(path: Path, rows: int, proc: subprocess.Popen[str], timeout_s: float = 240.0) -> None:
    """Until `path` holds `rows` lines: the run is under way and its streaming files are flushed."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        if path.exists() and len(path.read_text().splitlines()) >= rows:
            return
        time.sleep(0.2)
    proc.kill()
    out, err = proc.communicate()
    raise AssertionError(f"{path} never reached {rows} lines (rc {proc.returncode}): {err[-2000:]}")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_during_sim_leaves_an_incomplete_but_valid_run_folder(tmp_path: Path, sig: signal.Signals) -> None:
    proc = start_sim(tmp_path, "--out", "run")
    folder = tmp_path / "run"
    try:
        wait_for_rows(folder / "trajectory.csv", 4, proc)  # >= 1.5 s simulated, flushed while running
        assert (folder / "agent_A.tlog").stat().st_size > 0 and (folder / "smi_A.log").stat().st_size > 0
        os.kill(proc.pid, sig)
        out, err = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + sig, err
    assert f"incomplete: interrupted by {sig.name}" in err
    s = assert_folder_parses(folder)
    assert s["complete"] is False and s["reason"] == f"interrupted by {sig.name}"
    assert 1.0 <= s["sim_time_s"] < 120 and abs(s["sim_time_s"] - round(s["sim_time_s"])) < 0.005  # a second's tick
    assert [f["kind"] for f in s["faults"]] == ["motor_efficiency"]


def test_the_same_out_twice_writes_a_second_folder_and_leaves_the_first_alone(tmp_path: Path) -> None:
    runs = []
    for _ in range(2):
        p = start_sim(tmp_path, "--out", "run", "--duration", "2")
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
        runs.append(out)
    assert "run folder: run\n" in runs[0] and "run folder: run-2\n" in runs[1]
    first, second = read_summary(tmp_path / "run"), read_summary(tmp_path / "run-2")
    assert first["complete"] and second["complete"] and len(first["faults"]) == len(second["faults"]) == 1
    a, b = read_events(tmp_path / "run" / "events.jsonl"), read_events(tmp_path / "run-2" / "events.jsonl")
    assert sum(e["event"] == "fault_onset" for e in a) == sum(e["event"] == "fault_onset" for e in b) == 1


def test_a_write_error_mid_run_is_one_line_and_leaves_an_incomplete_summary(tmp_path: Path) -> None:
    limit = 96 * 1024  # the SMI capture (~40 kB per simulated second) reaches it after ~2 s

    def small_files() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    p = start_sim(tmp_path, "--out", "run", "--duration", "60", preexec_fn=small_files)
    out, err = p.communicate(timeout=300)
    assert p.returncode == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("swarm-sitl sim: RunAborted: run: write error: File too large"), err
    s = read_summary(tmp_path / "run")
    assert s["complete"] is False and s["reason"].startswith("write error: File too large")
    assert 0 < s["sim_time_s"] < 60
    for line in (tmp_path / "run" / "events.jsonl").read_text().splitlines():
        json.loads(line)


# ------------------------------------------------------------------------------ in process: what gets closed
def _capture_world(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    from swarm_sitl import world as world_mod

    made: list[Any] = []
    init = world_mod.World.__init__

    def spy(self: Any, *a: Any, **k: Any) -> None:
        init(self, *a, **k)
        made.append(self)

    monkeypatch.setattr(world_mod.World, "__init__", spy)
    return made


def _assert_closed(world: Any) -> None:
    for a in world.agents:
        for part in (a.smi_node, a.fmu, a.scm_port):
            assert part.ep.bus._closed and part.ep.bus.bus._is_shutdown
    assert all(f.closed for f in world.tlogs)
    assert world.events._f is None


def test_a_stop_request_ends_the_run_between_ticks_with_every_file_whole(tmp_path: Path,
                                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    from swarm_sitl.runner import run_lockstep

    made = _capture_world(monkeypatch)
    sc = parse_scenario(ONE_AGENT)
    seconds: list[float] = []
    s = run_lockstep(sc, tmp_path / "run", tmp_path / "k", progress=seconds.append, report=False,
                     stop=lambda: "interrupted by SIGTERM" if len(seconds) >= 3 else None)
    assert s["complete"] is False and s["reason"] == "interrupted by SIGTERM" and s["sim_time_s"] == 2.004
    assert_folder_parses(tmp_path / "run")
    _assert_closed(made[0])


def test_a_write_error_inside_the_run_closes_everything_and_says_so(tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    from swarm_sitl.runner import RunAborted, run_lockstep

    made = _capture_world(monkeypatch)

    def full_disk(t: float) -> None:
        if t >= 2.0:
            raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "run" / "smi_A.log"))

    with pytest.raises(RunAborted) as ei:
        run_lockstep(parse_scenario(ONE_AGENT), tmp_path / "run", tmp_path / "k", progress=full_disk, report=False)
    assert "No space left on device" in str(ei.value) and "smi_A.log" in str(ei.value)
    s = read_summary(tmp_path / "run")
    assert s["complete"] is False and s["reason"].startswith("write error: No space left on device")
    _assert_closed(made[0])


def test_when_closing_fails_half_way_the_rest_is_still_closed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from swarm_sitl import world as world_mod
    from swarm_sitl.runner import RunAborted, run_lockstep

    made = _capture_world(monkeypatch)

    def broken_close(self: Any) -> None:
        raise OSError(errno.EFBIG, "File too large")

    monkeypatch.setattr(world_mod.World, "close", broken_close)
    sc = parse_scenario(ONE_AGENT.replace("duration_s = 120", "duration_s = 2"))
    with pytest.raises(RunAborted, match="File too large"):
        run_lockstep(sc, tmp_path / "run", tmp_path / "k", report=False)
    _assert_closed(made[0])
    s = read_summary(tmp_path / "run")
    assert s["complete"] is False and s["sim_time_s"] == 2.0  # the counts of the run are kept


def test_a_bad_key_is_refused_before_a_run_folder_exists(tmp_path: Path) -> None:
    from sitl_core.keys import KeyMaterialError, generate_keys
    from swarm_sitl.runner import run_lockstep

    generate_keys(tmp_path / "k", 1)
    swarm = tmp_path / "k" / "swarm.key"
    swarm.write_bytes(b"\x00\xff" * 5)  # neither 32 bytes nor hex
    swarm.chmod(0o600)
    with pytest.raises(KeyMaterialError):
        run_lockstep(parse_scenario(ONE_AGENT), tmp_path / "run", tmp_path / "k", report=False)
    assert not (tmp_path / "run").exists()


# ------------------------------------------------------------------------------ real time
@pytest.mark.slow
def test_sigterm_during_a_real_time_run_says_incomplete(tmp_path: Path) -> None:
    off = claim_port_offset()
    (tmp_path / "one.toml").write_text(ONE_AGENT)
    proc = subprocess.Popen([sys.executable, "-m", "swarm_sitl", "run", "--scenario", "one.toml", "--vehicles-only",
                             "--no-dashboard", "--out", "run", "--keys", "k", "--duration", "120"],
                            cwd=tmp_path, text=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            env={**os.environ, "PYTHONPATH": str(ROOT), "SWARM_SITL_PORT_OFFSET": str(off)},
                            start_new_session=True)  # fmt: skip
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            if "simulated time 0 now" in line:
                break
        time.sleep(2.0)
        os.kill(proc.pid, signal.SIGTERM)
        proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 128 + signal.SIGTERM
    s = read_summary(tmp_path / "run")
    assert s["mode"] == "realtime" and s["complete"] is False and s["reason"] == "interrupted by SIGTERM"
