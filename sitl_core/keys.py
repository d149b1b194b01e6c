"""Key material: generated on the user's machine, loaded from files or the environment, never committed.

Layout of a key directory (default `keys/`, git-ignored), one file per secret, mode 0600:
  swarm.key            32 bytes, MAVLink 2 signing key of the swarm mesh
  agent<i>.link.key    32 bytes, MAVLink 2 signing key of agent i's companion <-> FMU <-> autopilot links
  agent<i>.smi.key     16 bytes, AES-128-CMAC key of agent i's SMI (SecOC-like)
An environment variable SWARM_SITL_KEY_<NAME> (NAME upper-cased, dots -> underscores, hex) overrides a
file, for container secrets injected as variables.
"""

from __future__ import annotations

import os
from pathlib import Path

KEY_SIZES = {"swarm": 32, "link": 32, "smi": 16}


class KeyMaterialError(Exception):
    """A key that is missing or malformed; the message says which file and what to run."""


def key_name(kind: str, agent: int | None = None) -> str:
    if kind == "swarm":
        return "swarm.key"
    if agent is None:
        raise ValueError(f"{kind} keys belong to an agent")
    return f"agent{agent}.{kind}.key"


def generate_keys(directory: str | Path, agents: int, overwrite: bool = False) -> list[Path]:
    """Write fresh random keys for `agents` agents; keep existing files unless `overwrite`."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    wanted = [("swarm", None)] + [(k, i) for i in range(agents) for k in ("link", "smi")]
    written = []
    for kind, agent in wanted:
        path = d / key_name(kind, agent)
        if path.exists() and not overwrite:
            continue
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(os.urandom(KEY_SIZES[kind]).hex() + "\n")
        written.append(path)
    return written


def load(directory: str | Path, kind: str, agent: int | None = None) -> bytes:
    name = key_name(kind, agent)
    env = "SWARM_SITL_KEY_" + name.upper().replace(".", "_")
    text = os.environ.get(env)
    path = Path(directory) / name
    if text is None:
        if not path.exists():
            raise KeyMaterialError(f"{path}: missing; run `swarm-sitl keys --agents N` to generate keys")
        text = path.read_text()
    try:
        key = bytes.fromhex(text.strip())
    except ValueError as exc:
        raise KeyMaterialError(f"{env if env in os.environ else path}: not hex ({exc})") from None
    if len(key) != KEY_SIZES[kind]:
        raise KeyMaterialError(f"{path}: {kind} key must be {KEY_SIZES[kind]} bytes, found {len(key)}")
    return key
