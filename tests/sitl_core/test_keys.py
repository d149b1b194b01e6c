"""Key material: one key per trust boundary, one loader and one writer for every kind (issues 8 and 12)."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from sitl_core import keys
from sitl_core.keys import HOLDERS, KINDS, LAUNCHER_KINDS, KeyMaterialError, generate_keys, key_name, load


def test_the_companion_holds_no_key_of_a_layer_that_polices_it() -> None:
    # smi-core authenticates FMU <-> vehicle frames, link-ap the autopilot's commands, fmu-sign attestations.
    assert not set(HOLDERS["companion"]) & {"smi-core", "link-ap", "fmu-sign"}
    # and the vehicle cannot speak for the FMU to the SCM, nor sign an attestation
    assert not set(HOLDERS["vehicle"]) & {"smi-scm", "link-scm", "fmu-sign", "swarm"}
    # every symmetric key is shared by exactly the two parts of its boundary
    for kind in ("smi-core", "smi-scm", "link-scm", "link-ap"):
        assert sum(kind in held for held in HOLDERS.values()) == 2, kind


def test_the_hubs_control_key_is_the_launchers_alone() -> None:
    """The Mesh Hub polices every companion's transmissions: its control key is in no agent part's key set."""
    assert LAUNCHER_KINDS == ("hub-control",) and not KINDS["hub-control"].per_agent
    assert not any(set(held) & set(LAUNCHER_KINDS) for held in HOLDERS.values())


def test_generate_writes_every_kind_0600_and_pairs_that_match(tmp_path: Path) -> None:
    d = tmp_path / "keys"
    written = generate_keys(d, 2)
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    assert len(written) == 2 + 2 * (len(KINDS) - 2)  # swarm and hub-control once, the rest per agent
    for p in written:
        assert stat.S_IMODE(p.stat().st_mode) == 0o600
    for kind, k in KINDS.items():
        for agent in ((None,) if not k.per_agent else (0, 1)):
            assert len(load(d, kind, agent)) == k.size
    sk = keys.signer(load(d, "fmu-sign", 1))
    keys.verifier(load(d, "fmu-pub", 1)).verify(sk.sign(b"x"), b"x")  # raises if the pair does not match
    assert load(d, "smi-core", 0) != load(d, "smi-scm", 0) != load(d, "smi-core", 1)
    assert generate_keys(d, 2) == []  # existing keys kept


def test_an_existing_directory_is_never_chmodded(tmp_path: Path) -> None:
    shared = tmp_path / "shared"
    shared.mkdir(mode=0o755)
    os.chmod(shared, 0o755)
    generate_keys(shared, 1)
    assert stat.S_IMODE(shared.stat().st_mode) == 0o755


def test_overwrite_makes_a_new_0600_file_and_never_writes_through_a_symlink(tmp_path: Path) -> None:
    d = tmp_path / "k"
    generate_keys(d, 1)
    p = d / key_name("link-scm", 0)
    os.chmod(p, 0o644)
    old = p.read_text()
    generate_keys(d, 1, overwrite=True)
    assert stat.S_IMODE(p.stat().st_mode) == 0o600 and p.read_text() != old
    target = tmp_path / "victim.txt"
    target.write_text("precious")
    p.unlink()
    p.symlink_to(target)
    with pytest.raises(KeyMaterialError, match="symbolic link"):
        generate_keys(d, 1, overwrite=True)
    assert target.read_text() == "precious"
    with pytest.raises(KeyMaterialError, match="symbolic link"):
        load(d, "link-scm", 0)


def test_loader_refuses_open_permissions_and_accepts_hex_or_binary(tmp_path: Path) -> None:
    d = tmp_path / "k"
    d.mkdir()
    p = d / key_name("smi-core", 0)
    p.write_bytes(bytes(range(16)))  # raw binary, e.g. from a secrets manager
    os.chmod(p, 0o600)
    assert load(d, "smi-core", 0) == bytes(range(16))
    p.write_text(bytes(range(16)).hex() + "\n")
    assert load(d, "smi-core", 0) == bytes(range(16))
    for mode in (0o644, 0o640, 0o666):
        os.chmod(p, mode)
        with pytest.raises(KeyMaterialError, match="chmod 600"):
            load(d, "smi-core", 0)
    os.chmod(p, 0o600)
    p.write_bytes(b"\xff" * 31)  # binary junk of the wrong size: one clear line, never a UnicodeDecodeError
    with pytest.raises(KeyMaterialError, match="32 hex digits or 16 raw bytes"):
        load(d, "smi-core", 0)
    with pytest.raises(KeyMaterialError, match="swarm-sitl keys"):
        load(d, "smi-scm", 0)


def test_environment_overrides_and_limits(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SWARM_SITL_KEY_AGENT3_LINK_AP_KEY", "ab" * 32)
    assert load(tmp_path, "link-ap", 3) == b"\xab" * 32
    monkeypatch.setenv("SWARM_SITL_KEY_SWARM_KEY", "zz")
    with pytest.raises(KeyMaterialError, match="SWARM_SITL_KEY_SWARM_KEY"):
        load(tmp_path, "swarm")
    for n in (0, 257, 1_000_000):
        with pytest.raises(KeyMaterialError, match="out of range"):
            generate_keys(tmp_path / "many", n)
    assert not (tmp_path / "many").exists()
    with pytest.raises(KeyMaterialError, match="unknown key kind"):
        key_name("smi", 0)
