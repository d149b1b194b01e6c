"""The CLI as a user meets it: help for every command, one-line errors naming the field, exit codes."""

from __future__ import annotations

import os
import stat
import subprocess
import sys

import pytest

from swarm_sitl.cli import COMMANDS, main


def cli(*args: str, cwd=None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "swarm_sitl", *args], capture_output=True, text=True, timeout=120,
                          cwd=cwd)


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_command_has_help(command):
    r = cli(command, "--help")
    assert r.returncode == 0, r.stderr
    assert "usage" in r.stdout.lower()


def test_broken_scenario_is_one_line_naming_file_field_and_reason(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n[[faults]]\nt_s = 1\nagent = "A"\nkind = "motr"\n')
    r = cli("sim", "--scenario", str(bad), "--out", str(tmp_path / "run"), "--keys", str(tmp_path / "k"))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1
    assert "ScenarioError" in lines[0] and "bad.toml" in lines[0] and "faults[0].kind" in lines[0] and "motr" in lines[0]
    assert not (tmp_path / "run").exists()  # nothing was started


def test_unknown_scenario_name_is_refused(tmp_path):
    r = cli("sim", "--scenario", "no-such-scenario", "--keys", str(tmp_path / "k"))
    assert r.returncode == 2 and "no-such-scenario" in r.stderr


def test_keys_are_generated_private_and_kept(tmp_path, capsys):
    d = tmp_path / "keys"
    assert main(["keys", "--agents", "2", "--dir", str(d)]) == 0
    from sitl_core.keys import KINDS, key_name

    files = sorted(p.name for p in d.iterdir())
    assert files == sorted(key_name(k, i if kind.per_agent else None) for k, kind in KINDS.items()
                           for i in (range(2) if kind.per_agent else (0,)))  # one key per trust boundary
    for p in d.iterdir():
        assert stat.S_IMODE(os.stat(p).st_mode) == 0o600
    before = (d / "swarm.key").read_text()
    assert main(["keys", "--agents", "2", "--dir", str(d)]) == 0
    assert (d / "swarm.key").read_text() == before  # existing keys are never silently replaced
    assert "0 key file(s)" in capsys.readouterr().out


def test_analyze_passes_its_options_through(capsys):
    assert main(["analyze", "--lambda-fc", "1e-5"]) == 0
    out = capsys.readouterr().out
    assert "0.9991" in out and "λ_FC = 1e-05" in out


def test_compose_writes_a_file(tmp_path, capsys):
    out = tmp_path / "dc.yml"
    assert main(["compose", "--agents", "2", "-o", str(out)]) == 0
    text = out.read_text()
    assert "agent-b" in text.lower() or "agent1" in text.lower()
