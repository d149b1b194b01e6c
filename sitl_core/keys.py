"""Key material, one key per trust boundary: generated on the user's machine, never committed.

The companion (SCM, DAL D) is untrusted (paper §IV): no part holds a key under which frames of a part
that polices it would verify (DESIGN.md §2). A symmetric key that lets a party verify also lets it
forge, so where a less trusted party must check a more trusted one the key is a signature key pair.

  kind            file                     bytes  held by                    authenticates
  swarm           swarm.key                32     every companion, hub       mesh membership (MAVLink 2 signing)
  hub-control     hub-control.key          32     launcher, hub only         the Mesh Hub's control datagrams
  smi-core        agent<i>.smi-core.key    16     FMU, vehicle modules       SMI frames FMU <-> FCS/BMS/GNSS/COM
  smi-scm         agent<i>.smi-scm.key     16     FMU, companion             SMI frames FMU <-> SCM
  link-scm        agent<i>.link-scm.key    32     companion, FMU gateway     MAVLink companion <-> gateway
  link-ap         agent<i>.link-ap.key     32     FMU gateway, autopilot     MAVLink gateway <-> autopilot
  fmu-sign        agent<i>.fmu-sign.key    32     FMU only                   Ed25519: the FMU's health attestation
  fmu-pub         agent<i>.fmu-pub.key     32     everyone                   verifies agent i's attestation
  id-sign         agent<i>.id-sign.key     32     agent i's companion only   Ed25519: agent i's mesh claims
  id-pub          agent<i>.id-pub.key      32     everyone                   verifies agent i's claims

So the companion cannot forge an FMU or vehicle frame (it holds neither smi-core nor link-ap), one
companion cannot speak for another (it holds only its own id-sign), and no companion can forge a health
attestation (only FMUs hold fmu-sign). The Mesh Hub plays the air, which carries every companion's
transmissions (routes, per-node loss, the launcher's tap): its control key is the launcher's and the
hub's alone (LAUNCHER_KINDS), in no agent part's key set (HOLDERS), so no companion can command the air.

Files hold hex (one line) or the raw bytes; mode 0600, and a file that group or others can read is
refused (as ssh does with private keys). A variable SWARM_SITL_KEY_<FILE> (file name upper-cased, dots
and dashes -> underscores, hex) overrides a file, for container secrets injected as variables.
"""

from __future__ import annotations

import os
import stat
from dataclasses import dataclass
from pathlib import Path

from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from swarm_proto.errors import UserError

MAX_AGENTS = 256


@dataclass(frozen=True)
class KeyKind:
    name: str
    size: int
    per_agent: bool
    secret: bool  # False: a public key, still written 0600 for one rule, but may be shared


KINDS: dict[str, KeyKind] = {k.name: k for k in (
    KeyKind("swarm", 32, False, True),
    KeyKind("hub-control", 32, False, True),
    KeyKind("smi-core", 16, True, True),
    KeyKind("smi-scm", 16, True, True),
    KeyKind("link-scm", 32, True, True),
    KeyKind("link-ap", 32, True, True),
    KeyKind("fmu-sign", 32, True, True),
    KeyKind("fmu-pub", 32, True, False),
    KeyKind("id-sign", 32, True, True),
    KeyKind("id-pub", 32, True, False),
)}
# Which parts of an agent read which kinds (compose secrets, real-time key custody: sitl_core.custody, docs,
# and the trust-boundary test use this).
HOLDERS: dict[str, tuple[str, ...]] = {
    "vehicle": ("smi-core", "link-ap"),
    "fmu": ("smi-core", "smi-scm", "link-scm", "link-ap", "fmu-sign"),
    "companion": ("swarm", "smi-scm", "link-scm", "id-sign"),  # + every agent's fmu-pub and id-pub
}
PUBLIC_KINDS = ("fmu-pub", "id-pub")
LAUNCHER_KINDS = ("hub-control",)  # the launcher's and the hub's only: in no agent part's key set


class KeyMaterialError(UserError, ValueError):
    """A key that is missing or malformed; the message says which file and what to run."""


def _kind(kind: str) -> KeyKind:
    try:
        return KINDS[kind]
    except KeyError:
        raise KeyMaterialError(f"unknown key kind {kind!r} (one of {', '.join(KINDS)})") from None


def key_name(kind: str, agent: int | None = None) -> str:
    k = _kind(kind)
    if not k.per_agent:
        return f"{kind}.key"
    if agent is None:
        raise KeyMaterialError(f"{kind} keys belong to an agent")
    return f"agent{agent}.{kind}.key"


def env_name(file_name: str) -> str:
    return "SWARM_SITL_KEY_" + file_name.upper().replace(".", "_").replace("-", "_")


# ------------------------------------------------------------------------------------------ reading
def parse_key(raw: bytes, size: int, where: str) -> bytes:
    """`size` bytes from hex text (whitespace around it allowed) or from exactly `size` raw bytes."""
    text = raw.strip()
    if len(text) == 2 * size:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    if len(raw) == size:
        return raw
    raise KeyMaterialError(f"{where}: expected {2 * size} hex digits or {size} raw bytes")


def read_key_file(path: str | Path, size: int) -> bytes:
    """The one loader of every key file: refuses group/world-readable files and symlinks' surprises."""
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NOFOLLOW)
    except OSError as exc:
        if exc.errno == 40:  # ELOOP: a symlink (O_NOFOLLOW); a key is read from a real file only
            raise KeyMaterialError(f"key {p}: is a symbolic link; point at the file itself") from None
        hint = "; run `swarm-sitl keys --agents N` to generate keys" if not p.exists() else ""
        raise KeyMaterialError(f"key {p}: {exc.strerror}{hint}") from None
    with os.fdopen(fd, "rb") as f:
        mode = os.fstat(f.fileno()).st_mode
        if not stat.S_ISREG(mode):
            raise KeyMaterialError(f"key {p}: not a regular file")
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise KeyMaterialError(f"key {p}: permissions {oct(mode & 0o777)} too open; run chmod 600 {p}")
        raw = f.read(4 * size + 64)
    return parse_key(raw, size, f"key {p}")


def load(directory: str | Path, kind: str, agent: int | None = None) -> bytes:
    """Key `kind` of `agent` from `directory` (or its SWARM_SITL_KEY_* variable)."""
    k = _kind(kind)
    name = key_name(kind, agent)
    env = env_name(name)
    text = os.environ.get(env)
    if text is not None:
        return parse_key(text.encode(), k.size, env)
    return read_key_file(Path(directory) / name, k.size)


# ------------------------------------------------------------------------------------------ writing
def write_secret(path: Path, data: bytes, overwrite: bool) -> bool:
    """Write `data` as hex, mode 0600, never through a symlink; replace only with `overwrite`."""
    if path.is_symlink():
        raise KeyMaterialError(f"key {path}: is a symbolic link; refusing to write through it")
    if path.exists() and not overwrite:
        return False
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(data.hex() + "\n")
        os.replace(tmp, path)  # replaces the name itself (a new inode, 0600), never the target of a link
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return True


def _ed25519_pair() -> tuple[bytes, bytes]:
    sk = Ed25519PrivateKey.generate()
    raw = serialization.Encoding.Raw
    priv = sk.private_bytes(raw, serialization.PrivateFormat.Raw, serialization.NoEncryption())
    pub = sk.public_key().public_bytes(raw, serialization.PublicFormat.Raw)
    return priv, pub


def generate_keys(directory: str | Path, agents: int, overwrite: bool = False) -> list[Path]:
    """Write fresh random keys for `agents` agents; keep existing files unless `overwrite`.

    A directory this call creates is made 0700; an existing one is left as it is (never chmod-ed)."""
    if not 1 <= agents <= MAX_AGENTS:
        raise KeyMaterialError(f"--agents {agents}: out of range 1..{MAX_AGENTS}")
    d = Path(directory)
    if d.is_symlink() or (d.exists() and not d.is_dir()):
        raise KeyMaterialError(f"key directory {d}: not a directory")
    if not d.exists():
        d.mkdir(mode=0o700, parents=True)
    written = []
    for kind in ("swarm", *LAUNCHER_KINDS):
        if write_secret(d / key_name(kind), os.urandom(KINDS[kind].size), overwrite):
            written.append(d / key_name(kind))
    for i in range(agents):
        for kind in ("smi-core", "smi-scm", "link-scm", "link-ap"):
            p = d / key_name(kind, i)
            if write_secret(p, os.urandom(KINDS[kind].size), overwrite):
                written.append(p)
        for sign, pub in (("fmu-sign", "fmu-pub"), ("id-sign", "id-pub")):
            ps, pp = d / key_name(sign, i), d / key_name(pub, i)
            if (ps.exists() and pp.exists()) and not overwrite:
                continue
            priv, public = _ed25519_pair()  # a pair is written together, so they always match
            write_secret(ps, priv, True)
            write_secret(pp, public, True)
            written += [ps, pp]
    return written


# ------------------------------------------------------------------------------------------ signing
def signer(private: bytes) -> Ed25519PrivateKey:
    try:
        return Ed25519PrivateKey.from_private_bytes(private)
    except ValueError as exc:
        raise KeyMaterialError(f"Ed25519 private key: {exc}") from None


def verifier(public: bytes) -> Ed25519PublicKey:
    try:
        return Ed25519PublicKey.from_public_bytes(public)
    except ValueError as exc:
        raise KeyMaterialError(f"Ed25519 public key: {exc}") from None
