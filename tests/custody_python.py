"""A Python interpreter that processes under other uids can run, for the key-custody tests (as root).

A part run under its own uid (sitl_core.custody) must be able to execute the interpreter and read the
standard library. The project's venv may point at an interpreter in a home directory only root can
pass (pyenv in /root: the launcher then falls back to one uid and says so). For the tests, this builds
a venv in a world-readable temporary directory from a system interpreter of the same minor version,
which sees the project's venv's site-packages (the same installed packages), or uses sys.executable
itself when other users can already run it.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from sitl_core.custody import BASE_UID

PROBE_UID = BASE_UID + 999  # a free uid no part of a run uses


def runs_as_other_user(python: str) -> bool:
    try:
        r = subprocess.run([python, "-c", "import sitl_core.custody, jsbsim"], user=PROBE_UID, group=PROBE_UID,
                           extra_groups=[], capture_output=True, cwd="/", timeout=60, check=False,
                           env={**os.environ, "HOME": "/"})
    except OSError:  # e.g. EACCES: the interpreter is under a directory only root can pass
        return False
    return r.returncode == 0


@contextmanager
def other_user_python() -> Iterator[str | None]:
    """An interpreter path another uid can run with the project's packages, or None (then skip)."""
    if os.geteuid() != 0:
        yield None
        return
    if runs_as_other_user(sys.executable):
        yield sys.executable
        return
    ver = f"{sys.version_info.major}.{sys.version_info.minor}"
    system = shutil.which(f"python{ver}", path="/usr/bin:/usr/local/bin:/bin")
    if system is None:
        yield None
        return
    base = Path(tempfile.mkdtemp(prefix="custody-python-", dir="/tmp"))
    try:
        base.chmod(0o755)
        r = subprocess.run([system, "-m", "venv", "--without-pip", str(base / "py")], capture_output=True,
                           timeout=120, check=False)
        if r.returncode != 0:
            yield None
            return
        site = Path(sysconfig.get_paths()["purelib"])  # this venv's site-packages (and its editable install)
        target = base / "py" / "lib" / f"python{ver}" / "site-packages" / "project_venv.pth"
        target.write_text(f"import site; site.addsitedir({str(site)!r})\n")
        python = str(base / "py" / "bin" / "python")
        yield python if runs_as_other_user(python) else None
    finally:
        shutil.rmtree(base, ignore_errors=True)


def run_as(uid: int, python: str, code: str, cwd: str = "/") -> subprocess.CompletedProcess[str]:
    """`python -c code` under `uid` (its own gid, no supplementary groups), a minimal environment."""
    return subprocess.run([python, "-c", code], user=uid, group=uid, extra_groups=[], capture_output=True,
                          text=True, cwd=cwd, timeout=60, env={"PATH": "/usr/bin:/bin", "HOME": "/"}, check=False)


WRITES = """
import errno, json, os
out = []
for op, path, target in json.loads({ops!r}):
    try:
        if op == "append":
            open(path, "a").close()
        elif op == "create":
            open(path, "x").close()
        elif op == "replace":
            os.replace(path, target)
        else:
            os.unlink(path)
        out.append("ok")
    except OSError as exc:
        out.append(errno.errorcode.get(exc.errno or 0, str(exc.errno)))
print(json.dumps(out))
"""


def try_writes(uid: int, python: str, ops: list[tuple[str, str, str | None]], cwd: str = "/") -> list[str]:
    """Each (op, path, target) under `uid` in `cwd` (entered before the uid change, as a part's), in order:
    append to, create (kept), replace `target` with, or unlink `path`; "ok" or the errno's name (e.g.
    "EACCES") for each."""
    import json

    r = run_as(uid, python, WRITES.format(ops=json.dumps(ops)), cwd=cwd)
    assert r.returncode == 0, r.stderr
    return list(json.loads(r.stdout.strip().splitlines()[-1]))
