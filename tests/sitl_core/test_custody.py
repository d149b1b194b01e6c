"""Key custody per part (sitl_core.custody): each process's directory holds only its part's keys."""

from __future__ import annotations

import os
import signal
import stat
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
from custody_python import run_as

from sitl_core import keys
from sitl_core.custody import (
    HUB,
    OWNER_FILE,
    PARTS,
    Custody,
    CustodyError,
    Holder,
    Owner,
    orphaned,
    part_files,
    part_uid,
    plan,
    sweep,
    this_process,
)
from sitl_core.keys import HOLDERS, KINDS, key_name

AGENTS = 3


def _holders(n: int = AGENTS) -> list[Holder]:
    out = [Holder("mesh_hub", HUB, None, part_files(HUB, None, n))]
    return out + [Holder(f"{i}.{p}", p, i, part_files(p, i, n)) for i in range(n) for p in PARTS]


@pytest.fixture
def source(tmp_path: Path) -> Path:
    keys.generate_keys(tmp_path / "keys", AGENTS)
    return tmp_path / "keys"


@pytest.fixture
def private_tmp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """The system temp dir, for these tests a fresh one: what Custody leaves behind is visible."""
    t = tmp_path / "tmp"
    t.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(t))
    yield t


def _kinds(files: tuple[str, ...]) -> set[str]:
    return {f.removesuffix(".key").split(".")[-1] for f in files}


# ------------------------------------------------------------------------------ pure: who holds what
def test_each_part_holds_exactly_its_holders_kinds_and_the_companion_every_public_key() -> None:
    for i in range(AGENTS):
        for part in PARTS:
            files = part_files(part, i, AGENTS)
            extra = {key_name(k, j) for j in range(AGENTS) for k in keys.PUBLIC_KINDS} if part == "companion" else set()
            want = {key_name(k, None if k == "swarm" else i) for k in HOLDERS[part]} | extra
            assert set(files) == want and len(files) == len(want)
    assert set(part_files(HUB, None, AGENTS)) == {"swarm.key", "hub-control.key"}


def test_no_part_gets_a_key_to_the_layer_that_polices_it() -> None:
    """DESIGN.md §2: the companion no smi-core, link-ap, fmu-sign, hub-control or another's id-sign; only the
    FMU signs attestations; no agent part commands the air."""
    for i in range(AGENTS):
        comp = part_files("companion", i, AGENTS)
        assert not _kinds(comp) & {"smi-core", "link-ap", "fmu-sign", "hub-control"}
        assert [f for f in comp if f.endswith(".id-sign.key")] == [key_name("id-sign", i)]
        assert "fmu-sign" not in _kinds(part_files("vehicle", i, AGENTS))
        assert all("hub-control" not in _kinds(part_files(p, i, AGENTS)) for p in PARTS)
    with pytest.raises(CustodyError):
        part_files("companion", AGENTS, AGENTS)  # no such agent
    with pytest.raises(CustodyError):
        part_files("gcs", 0, AGENTS)


def test_every_process_of_the_largest_swarm_has_its_own_uid() -> None:
    uids = [part_uid(HUB, None)] + [part_uid(p, i) for i in range(keys.MAX_AGENTS) for p in PARTS]
    assert len(set(uids)) == len(uids) and min(uids) == part_uid(HUB, None)
    dirs = plan(Path("/x"), _holders(), 5000)
    assert dirs["1.fmu"].uid == dirs["1.fmu"].gid == 5000 + 1 + 3 * 1 + 1
    assert all(d.uid is None for d in plan(Path("/x"), _holders(), None).values())
    assert dirs["0.fmu"].key("fmu-sign", 0) == "/x/0.fmu/keys/agent0.fmu-sign.key"
    with pytest.raises(CustodyError, match="holds no agent0.fmu-sign.key"):
        dirs["0.companion"].key("fmu-sign", 0)


# ------------------------------------------------------------------------------ the directories
def test_each_directory_holds_only_its_files_0600_in_0700_outside_the_run_folder(
        source: Path, private_tmp: Path, tmp_path: Path) -> None:  # fmt: skip
    with Custody.open(source, _holders(), isolate=False, avoid=tmp_path / "run") as c:
        assert c.mode == "dir" and c.reason == "--no-isolate"
        assert c.root.parent == private_tmp.resolve() and not c.root.is_relative_to(tmp_path / "run")
        assert stat.S_IMODE(c.root.stat().st_mode) == 0o700
        for d in c.dirs.values():
            assert stat.S_IMODE(d.path.stat().st_mode) == 0o700 == stat.S_IMODE(d.keys.stat().st_mode)
            assert sorted(p.name for p in d.keys.iterdir()) == sorted(d.holder.files)
            for f in d.holder.files:
                assert stat.S_IMODE((d.keys / f).stat().st_mode) == 0o600
            for f in d.holder.files:  # the same key as the source's, read by the one loader
                stem = f.removesuffix(".key")
                kind, agent = (stem.split(".", 1)[1], int(stem.split(".")[0][5:])) if stem.startswith("agent") else (stem, None)
                assert keys.load(d.keys, kind, agent) == keys.load(source, kind, agent)
        rec = c.record()
        procs = rec["processes"]
        assert rec["mode"] == "dir" and isinstance(procs, dict) and set(procs) == {h.name for h in _holders()}
        root = c.root
    assert not root.exists(), "the keys outlive the run"


def test_a_key_override_in_the_environment_is_what_the_part_gets(source: Path, private_tmp: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(keys.env_name(key_name("swarm")), "ab" * 32)
    with Custody.open(source, _holders(), isolate=False) as c:
        assert keys.read_key_file(c.dirs["0.companion"].keys / "swarm.key", 32) == bytes.fromhex("ab" * 32)


def test_a_bad_source_key_or_a_temp_dir_inside_the_run_folder_leaves_nothing_behind(
        source: Path, private_tmp: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    (source / key_name("fmu-sign", 1)).chmod(0o644)  # too open: keys.py refuses it
    with pytest.raises(keys.KeyMaterialError, match="too open"):
        Custody.open(source, _holders(), isolate=False)
    assert list(private_tmp.iterdir()) == []
    (source / key_name("fmu-sign", 1)).chmod(0o600)
    run = tmp_path / "run"
    (run / "t").mkdir(parents=True)
    monkeypatch.setattr(tempfile, "tempdir", str(run / "t"))
    with pytest.raises(CustodyError, match="shared evidence"):
        Custody.open(source, _holders(), isolate=False, avoid=run)
    assert list((run / "t").iterdir()) == []


def test_the_epoch_reaches_every_directory_and_each_ready_marker_is_seen(source: Path, private_tmp: Path) -> None:
    with Custody.open(source, _holders(1), isolate=False) as c:
        (c.dirs["0.fmu"].path / "start_epoch.ready.4242").touch()
        (c.dirs["mesh_hub"].path / "start_epoch.ready.junk").touch()
        assert c.ready_pids() == {4242}
        c.publish("start_epoch", "123.500000")
        for d in c.dirs.values():
            assert d.start_file.read_text() == "123.500000"
            assert stat.S_IMODE(d.start_file.stat().st_mode) == 0o644
        assert not [p for d in c.dirs.values() for p in d.path.glob(".start_epoch.*")]


def test_without_root_the_mode_is_dir_and_says_why(source: Path, private_tmp: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(os, "geteuid", lambda: 1234)
    with Custody.open(source, _holders(1), isolate=True) as c:
        assert c.mode == "dir" and "not root" in c.reason and all(d.uid is None for d in c.dirs.values())


# ------------------------------------------------------------------------------ as root: the kernel keeps them apart
def test_as_root_each_part_owns_its_directory_and_the_companion_cannot_open_the_fmus_key(
        source: Path, python_for_parts: str) -> None:  # fmt: skip
    with Custody.open(source, _holders(2), isolate=True) as c:
        assert c.mode == "uid" and c.reason == ""
        assert stat.S_IMODE(c.root.stat().st_mode) == 0o711
        fmu, comp = c.dirs["0.fmu"], c.dirs["0.companion"]
        for d in c.dirs.values():
            assert d.uid is not None
            for p in (d.path, d.keys, *(d.keys / f for f in d.holder.files)):
                assert (p.stat().st_uid, p.stat().st_gid) == (d.uid, d.gid)
        sign = fmu.key("fmu-sign", 0)
        denied = run_as(comp.uid or 0, python_for_parts, f"open({sign!r}, 'rb')")
        assert denied.returncode != 0 and "PermissionError" in denied.stderr, denied.stderr
        listing = run_as(comp.uid or 0, python_for_parts, f"import os; os.listdir({str(c.root)!r})")
        assert "PermissionError" in listing.stderr, "a part can list the other parts' directories"
        other = run_as(c.dirs["1.companion"].uid or 0, python_for_parts, f"open({comp.key('id-sign', 0)!r}, 'rb')")
        assert "PermissionError" in other.stderr, "one companion reads another's identity key"
        own = run_as(fmu.uid or 0, python_for_parts,
                  f"from sitl_core import keys; print(len(keys.load({str(fmu.keys)!r}, 'fmu-sign', 0)))")
        assert own.returncode == 0 and own.stdout.strip() == "32", own.stderr
        assert c.probe(Path("/"), [python_for_parts, "-c", "pass"]) is None
        assert "cannot run" in (c.probe(Path("/"), [python_for_parts, "-c", "raise SystemExit(3)"]) or "")
        c.demote("a test")
        assert c.mode == "dir" and all(d.uid is None and d.path.stat().st_uid == os.getuid() for d in c.dirs.values())
    assert not c.root.exists()


def test_a_uid_that_belongs_to_a_user_is_refused(source: Path, private_tmp: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    if os.geteuid() != 0:
        pytest.skip("uid custody needs root")
    import pwd

    taken = next((u.pw_uid for u in pwd.getpwall() if 1000 <= u.pw_uid < 2**31 - 40), None)
    if taken is None:
        pytest.skip("no user with a uid >= 1000 on this machine")
    monkeypatch.setenv("SWARM_SITL_PART_UID_BASE", str(taken))
    with pytest.raises(CustodyError, match="belongs to user"):
        Custody.open(source, _holders(1), isolate=True)
    assert list(private_tmp.iterdir()) == []


# ------------------------------------------------------------------------------ a launcher killed with SIGKILL
def test_a_root_is_orphaned_when_its_pid_runs_no_process_started_then_or_the_boot_is_another() -> None:
    here = Owner(100, 5000, "boot-a", 7)
    mine = Owner(42, 1234, "boot-a", 7)
    assert not orphaned(mine, here, 1234)  # the very process: alive
    assert orphaned(mine, here, None)  # no process has pid 42
    assert orphaned(mine, here, 9999)  # pid 42 reused by a process started later
    assert orphaned(Owner(42, 1234, "boot-b", 7), here, 1234)  # an earlier boot: every process of it is gone
    assert not orphaned(Owner(42, 1234, "boot-a", 8), here, None)  # another pid namespace: not ours to judge
    assert Owner.parse(mine.text()) == mine
    assert Owner.parse("42 x boot 7") is None and Owner.parse("") is None


LAUNCHER = """
import sys
from pathlib import Path
from sitl_core.custody import Custody, Holder, part_files
holders = [Holder("0.fmu", "fmu", 0, part_files("fmu", 0, 1)), Holder("0.companion", "companion", 0, part_files("companion", 0, 1))]
with Custody.open(Path(sys.argv[1]), holders, isolate=False) as c:
    print(c.root, flush=True)
    sys.stdin.read()  # until killed, or told to end (stdin closed)
"""


def _keys_under(root: Path) -> int:
    return len(list(root.rglob("*.key")))


def test_a_sigkilled_launchers_keys_are_gone_after_the_next_start(source: Path, private_tmp: Path) -> None:
    """A launcher (Custody.open in its own process) killed with SIGKILL leaves its root; the next open
    removes it and says so (swept), and leaves alone a live launcher's, one not yet recorded and another pid
    namespace's."""
    env = dict(os.environ, TMPDIR=str(private_tmp))
    procs = [subprocess.Popen([sys.executable, "-c", LAUNCHER, str(source)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True, env=env) for _ in range(2)]
    try:
        killed, live = (Path((p.stdout.readline() if p.stdout else "").strip()) for p in procs)
        assert killed.parent == live.parent == private_tmp.resolve()
        assert _keys_under(killed) == _keys_under(live) == len(part_files("fmu", 0, 1)) + len(part_files("companion", 0, 1))
        os.kill(procs[0].pid, signal.SIGKILL)
        assert procs[0].wait(60) == -signal.SIGKILL
        assert _keys_under(killed) > 0, "SIGKILL removed nothing: the test shows nothing"
        here = this_process()
        assert here is not None
        foreign = private_tmp / "swarm-sitl-keys-foreign"  # another pid namespace's launcher (a shared /tmp)
        (foreign / "x").mkdir(parents=True)
        (foreign / OWNER_FILE).write_text(Owner(procs[0].pid, 1, here.boot, here.pidns + 1).text())
        unrecorded = private_tmp / "swarm-sitl-keys-new"  # a launcher between mkdtemp and its owner line
        unrecorded.mkdir()
        with Custody.open(source, _holders(1), isolate=False) as c:
            assert c.swept == 1 and c.record()["swept"] == 1
            assert not killed.exists() and _keys_under(live) > 0 and foreign.exists() and unrecorded.exists()
            assert (c.root / OWNER_FILE).read_text() == here.text()
            assert stat.S_IMODE((c.root / OWNER_FILE).stat().st_mode) == 0o600
        assert sweep(private_tmp) == []  # the live one stays while its launcher runs
        assert procs[1].stdin is not None
        procs[1].stdin.close()
        assert procs[1].wait(60) == 0
        assert not live.exists(), "a launcher that ends removes its own root"
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()


def test_every_kind_is_held_by_someone() -> None:
    held = {k for i in range(AGENTS) for p in (*PARTS, HUB) for k in _kinds(part_files(p, None if p == HUB else i, AGENTS))}
    assert held == set(KINDS)
