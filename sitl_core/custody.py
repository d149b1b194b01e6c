"""Key custody per part: each process of a run holds only the keys of its own trust boundary.

DESIGN.md §2: "give no part a key to the layer that polices it". sitl_core.keys.HOLDERS says which part
holds which kind; compose honours it with a secret per container. Here the same map is made for processes
that share one host (`swarm-sitl run`) or one container (`swarm-sitl node agent`): from the launcher's
key directory, one private directory per process, holding copies of its part's key files only

  <root>/                 0711 (uid mode) or 0700, the launcher's, in the system temp dir, never in a run folder
    owner                 0600: who made it (pid, its start time, boot id, pid namespace), for the next start
    <process>/            0700, the part's: its start barrier and control files
      keys/               0700, the part's: HOLDERS[part] of its agent (the companion also every fmu-pub and
                          id-pub; the hub swarm + hub-control), each file 0600 (keys.py refuses wider)

and removed at the end of the run (`close`, also on error). When the launcher is root each part runs
under its own uid and gid (`part_uid`: BASE_UID + a slot, no supplementary groups) and owns its
directory, so the kernel keeps a companion out of its FMU's keys ("uid" mode); otherwise every part has
the launcher's uid and only the directories differ ("dir" mode: the boundary is the code's). The
launcher keeps the source directory (its fault injector and the hub's route binder use it).

A launcher killed with SIGKILL cannot remove its root. So every `Custody.open` first removes the roots in
the temp dir whose launcher is gone (`sweep`): its own uid's, whose `owner` names a pid that now runs no
process started at that time (pid reuse), or an earlier boot. A root made in another pid namespace (a
temp dir shared with a container) is left alone: its pids are not ours to look up.

`plan` is pure (names, paths, uids); `Custody.open` does the I/O.
"""

from __future__ import annotations

import contextlib
import os
import pwd
import shutil
import stat
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

from sitl_core import keys as keystore
from sitl_core.keys import HOLDERS, LAUNCHER_KINDS, PUBLIC_KINDS, KeyMaterialError, key_name

PARTS = ("vehicle", "fmu", "companion")  # an agent's parts, in their uid slot order
HUB = "hub"
HUB_KINDS = ("swarm", *LAUNCHER_KINDS)  # the Mesh Hub verifies the mesh and obeys the launcher's control
BASE_UID = 61000  # below 65536, so it maps inside a user namespace too; $SWARM_SITL_PART_UID_BASE moves it
BASE_UID_ENV = "SWARM_SITL_PART_UID_BASE"
MAX_SLOTS = 1 + len(PARTS) * keystore.MAX_AGENTS
KEY_ENV_PREFIX = "SWARM_SITL_KEY_"  # sitl_core.keys.env_name: overrides no part inherits from its launcher
ROOT_PREFIX = "swarm-sitl-keys-"
OWNER_FILE = "owner"


class CustodyError(KeyMaterialError):
    """Key custody cannot be set up as asked; the message says what and what to do."""


@dataclass(frozen=True)
class Holder:
    """One process's share of the keys: which part of which agent, and the key files it holds."""

    name: str  # the process name, e.g. "A.fmu", "mesh_hub"
    part: str  # one of PARTS or HUB
    agent: int | None  # None: the hub
    files: tuple[str, ...]


@dataclass(frozen=True)
class PartDir:
    """Where one process finds its keys and its barrier, and whose it is (uid None: the launcher's)."""

    holder: Holder
    path: Path
    uid: int | None = None
    gid: int | None = None

    @property
    def name(self) -> str:
        return self.holder.name

    @property
    def keys(self) -> Path:
        return self.path / "keys"

    def key(self, kind: str, agent: int | None = None) -> str:
        """The path of one of this part's key files; a kind it does not hold is refused (CustodyError)."""
        name = key_name(kind, agent)
        if name not in self.holder.files:
            raise CustodyError(f"{self.name} holds no {name} (its part {self.holder.part} holds {self.holder.files})")
        return str(self.keys / name)

    @property
    def start_file(self) -> Path:  # its own start barrier (sitl_core.clock: "<file>.ready.<pid>" beside it)
        return self.path / "start_epoch"


def part_files(part: str, agent: int | None, agents: int) -> tuple[str, ...]:
    """The key file names part `part` of `agent` holds (HOLDERS; the companion every public key too)."""
    if part == HUB:
        return tuple(key_name(k) for k in HUB_KINDS)
    if part not in HOLDERS or agent is None or not 0 <= agent < agents:
        raise CustodyError(f"no key custody for part {part!r} of agent {agent} (of {agents})")
    out = [key_name(k, None if k == "swarm" else agent) for k in HOLDERS[part]]
    if part == "companion":
        out += [key_name(k, j) for j in range(agents) for k in PUBLIC_KINDS]
    return tuple(out)


def part_uid(part: str, agent: int | None, base: int = BASE_UID) -> int:
    """The uid (and gid) a part runs under as root: the hub base, agent i's parts base + 1 + 3i + slot."""
    if part == HUB:
        return base
    if agent is None or not 0 <= agent < keystore.MAX_AGENTS:
        raise CustodyError(f"agent {agent}: out of range 0..{keystore.MAX_AGENTS - 1}")
    return base + 1 + len(PARTS) * agent + PARTS.index(part)


def plan(root: Path, holders: list[Holder], uid_base: int | None) -> dict[str, PartDir]:
    """Each holder's directory under `root` and, with a `uid_base` (uid mode), its uid = gid."""
    out = {}
    for h in holders:
        uid = None if uid_base is None else part_uid(h.part, h.agent, uid_base)
        out[h.name] = PartDir(h, root / h.name, uid, uid)
    return out


@dataclass(frozen=True)
class Owner:
    """The process that made a custody root: its pid, that pid's start time (clock ticks after boot, so a
    reused pid is told apart), the boot and the pid namespace the pid means something in."""

    pid: int
    start: int
    boot: str
    pidns: int

    def text(self) -> str:
        return f"{self.pid} {self.start} {self.boot} {self.pidns}\n"

    @classmethod
    def parse(cls, text: str) -> Owner | None:
        parts = text.split()
        if len(parts) != 4:
            return None
        try:
            return cls(int(parts[0]), int(parts[1]), parts[2], int(parts[3]))
        except ValueError:
            return None


def orphaned(owner: Owner, here: Owner, start_of_pid: int | None) -> bool:
    """Whether `owner`'s launcher is gone, judged from `here` (this process) and the start time of the
    process that now has owner's pid (None: no such process). An earlier boot: gone. Another pid
    namespace: not judged (False). Else gone unless that pid runs the very process (same start time)."""
    if owner.boot != here.boot:
        return True
    if owner.pidns != here.pidns:
        return False
    return start_of_pid != owner.start


def _start_time(pid: int) -> int | None:
    """Field 22 of /proc/<pid>/stat (starttime); None if no such process."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return int(fields[19])
    except (OSError, IndexError, ValueError):
        return None


def this_process() -> Owner | None:
    """This process as an Owner; None where /proc does not say (then nothing is swept, nor recorded)."""
    start = _start_time(os.getpid())
    try:
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
        pidns = os.stat("/proc/self/ns/pid").st_ino
    except OSError:
        return None
    return None if start is None or not boot else Owner(os.getpid(), start, boot, pidns)


def sweep(tmp: Path | None = None) -> list[Path]:
    """Remove the custody roots in `tmp` (the system temp dir) left by launchers that are gone (SIGKILL):
    only real directories of this uid with an owner record `orphaned` says is gone. Returns them."""
    here = this_process()
    if here is None:
        return []
    removed = []
    for root in Path(tmp or tempfile.gettempdir()).glob(ROOT_PREFIX + "*"):
        try:
            st = root.lstat()
            if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.geteuid():
                continue
            owner = Owner.parse((root / OWNER_FILE).read_text(encoding="ascii"))
        except (OSError, UnicodeDecodeError):
            continue  # no record (yet): a launcher between mkdtemp and its owner line, or not ours
        if owner is not None and orphaned(owner, here, _start_time(owner.pid)):
            shutil.rmtree(root, ignore_errors=True)
            removed.append(root)
    return removed


def uid_base_from_env() -> int:
    raw = os.environ.get(BASE_UID_ENV, str(BASE_UID))
    try:
        base = int(raw)
    except ValueError:
        raise CustodyError(f"${BASE_UID_ENV}={raw!r}: expected an integer uid") from None
    if not 1000 <= base <= 2**31 - 1 - MAX_SLOTS:
        raise CustodyError(f"${BASE_UID_ENV}={base}: expected 1000..{2**31 - 1 - MAX_SLOTS}")
    return base


def _check_free(uids: list[int]) -> None:
    """A part's uid must be nobody's: a user's uid would let the part read that user's files, and theirs it."""
    for uid in uids:
        try:
            who = pwd.getpwuid(uid).pw_name
        except KeyError:
            continue
        raise CustodyError(f"uid {uid} belongs to user {who!r}; set ${BASE_UID_ENV} to a free range "
                           f"({MAX_SLOTS} uids) or run with --no-isolate")


class Custody:
    """The private directories of one run, made from `source` and removed by `close()` (a context manager).

    `mode` is "uid" (root: a uid per part) or "dir" (one uid: per-directory only); `reason` says why dir."""

    def __init__(self, root: Path, dirs: dict[str, PartDir], mode: str, reason: str, swept: int = 0) -> None:
        self.root, self.dirs, self.mode, self.reason = root, dirs, mode, reason
        self.swept = swept  # roots of launchers that are gone, removed at this open (sweep)

    @classmethod
    def open(cls, source: str | Path, holders: list[Holder], isolate: bool = True,
             avoid: Path | None = None) -> Custody:
        """Materialise every holder's directory from `source` (each key read and checked as keys.load does,
        so a $SWARM_SITL_KEY_* override counts). `avoid`: a directory the root must not be in (the run folder).
        uid mode when `isolate` and this process is root."""
        reason = ""
        if not isolate:
            reason = "--no-isolate"
        elif os.geteuid() != 0:
            reason = f"the launcher is not root (uid {os.geteuid()}): every part has its uid"
        base = uid_base_from_env() if not reason else None
        swept = sweep()
        root = Path(tempfile.mkdtemp(prefix=ROOT_PREFIX)).resolve()
        try:
            me = this_process()
            if me is not None:  # before any key: a root with keys always says whose it is
                fd = os.open(root / OWNER_FILE, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
                with os.fdopen(fd, "w", encoding="ascii") as f:
                    f.write(me.text())
            if avoid is not None and root.is_relative_to(Path(avoid).resolve()):
                raise CustodyError(f"key custody directory {root} is inside {avoid}: set TMPDIR elsewhere "
                                   "(a run folder is shared evidence, never a place for keys)")
            dirs = plan(root, holders, base)
            if base is not None:
                _check_free([d.uid for d in dirs.values() if d.uid is not None])
                os.chmod(root, 0o711)  # each part may pass through to its own directory, list none
            for d in dirs.values():
                _materialise(Path(source), d)
        except BaseException:
            shutil.rmtree(root, ignore_errors=True)
            raise
        return cls(root, dirs, "dir" if reason else "uid", reason, len(swept))

    def __enter__(self) -> Custody:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        shutil.rmtree(self.root, ignore_errors=True)

    def ready_pids(self) -> set[int]:
        """The pids that said ready at their start barrier (sitl_core.clock: "<start file>.ready.<pid>")."""
        out = set()
        for d in self.dirs.values():
            for f in d.path.glob(f"{d.start_file.name}.ready.*"):
                with contextlib.suppress(ValueError):
                    out.add(int(f.name.rsplit(".", 1)[1]))
        return out

    def publish(self, file_name: str, text: str) -> None:
        """Write `file_name` (e.g. the start epoch) into every process's directory, whole or not at all; the
        launcher's file, readable by the part, in a directory the part owns (never written through a link)."""
        for d in self.dirs.values():
            fd, tmp = tempfile.mkstemp(dir=d.path, prefix=f".{file_name}.")
            try:
                with os.fdopen(fd, "w", encoding="ascii") as f:
                    os.fchmod(f.fileno(), 0o644)
                    f.write(text)
                os.replace(tmp, d.path / file_name)
            except BaseException:
                with contextlib.suppress(OSError):
                    os.unlink(tmp)
                raise

    def probe(self, cwd: Path, argv: list[str], timeout_s: float = 60.0) -> str | None:
        """uid mode: run `argv` in `cwd` as a part would (under one of their uids); None if it ran, else why not
        (e.g. the interpreter, the sources or the run folder not readable by other users)."""
        d = next((d for d in self.dirs.values() if d.uid is not None), None)
        if d is None:
            return None
        env = {k: v for k, v in os.environ.items() if not k.startswith(KEY_ENV_PREFIX)}
        env.update(HOME=str(d.path), PYTHONSAFEPATH="1")
        try:
            r = subprocess.run(argv, cwd=cwd, env=env, user=d.uid, group=d.gid, extra_groups=[],
                               capture_output=True, text=True, timeout=timeout_s, stdin=subprocess.DEVNULL)
        except (OSError, subprocess.SubprocessError) as exc:
            return f"uid {d.uid} cannot start {argv[0]}: {exc}"
        if r.returncode != 0:
            why = (r.stderr.strip().splitlines() or [f"exit code {r.returncode}"])[-1]
            return f"uid {d.uid} cannot run the interpreter or read the run folder: {why}"
        return None

    def demote(self, reason: str) -> None:
        """uid mode -> dir mode (a part's uid could not run): every directory and key the launcher's again."""
        uid, gid = os.getuid(), os.getgid()
        for name, d in self.dirs.items():
            for p in (d.path, d.keys, *(d.keys / n for n in d.holder.files)):
                os.chown(p, uid, gid, follow_symlinks=False)
            self.dirs[name] = PartDir(d.holder, d.path, None, None)
        os.chmod(self.root, 0o700)
        self.mode, self.reason = "dir", reason

    def give(self, path: Path, name: str) -> None:
        """Make `path` (a file, created empty if missing) writable by process `name` (uid mode: chown)."""
        d = self.dirs[name]
        if not path.exists():
            path.touch(mode=0o644)
        if d.uid is not None:
            os.chown(path, d.uid, d.gid if d.gid is not None else -1, follow_symlinks=False)

    def record(self) -> dict[str, object]:
        """The `key_custody` event's fields: the mode, why, how many orphaned roots this start removed, and
        each process's uid and key files."""
        return {"mode": self.mode, "reason": self.reason or None, "swept": self.swept,
                "processes": {n: {"uid": d.uid, "files": list(d.holder.files)} for n, d in self.dirs.items()}}


def seal(path: Path) -> None:
    """uid mode: no part may write what the launcher writes, whatever umask it was started with: this
    process's umask gains 022 (the files it makes from now on) and `path` and everything under it that
    is the launcher's loses group and other write (what it made before)."""
    os.umask(os.umask(0o022) | 0o022)
    for p in (path, *path.rglob("*")):
        with contextlib.suppress(OSError):
            st = p.lstat()
            if not stat.S_ISLNK(st.st_mode) and st.st_uid == os.geteuid() and st.st_mode & 0o022:
                os.chmod(p, stat.S_IMODE(st.st_mode) & ~0o022)


def _materialise(source: Path, d: PartDir) -> None:
    d.path.mkdir(mode=0o700)
    d.keys.mkdir(mode=0o700)
    for name in d.holder.files:
        kind, agent = _parse_name(name)
        keystore.write_secret(d.keys / name, keystore.load(source, kind, agent), overwrite=False)
    if d.uid is not None:
        gid = d.gid if d.gid is not None else d.uid
        for p in (d.path, d.keys, *(d.keys / n for n in d.holder.files)):
            os.chown(p, d.uid, gid, follow_symlinks=False)


def _parse_name(name: str) -> tuple[str, int | None]:
    """key_name's inverse: "agent3.fmu-pub.key" -> ("fmu-pub", 3), "swarm.key" -> ("swarm", None)."""
    stem = name.removesuffix(".key")
    if stem.startswith("agent") and "." in stem:
        idx, kind = stem[len("agent"):].split(".", 1)
        return kind, int(idx)
    return stem, None

