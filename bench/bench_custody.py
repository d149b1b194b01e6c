"""What key custody (sitl_core.custody) adds to a real-time run's start, printed side by side:

- materialising every process's key directory for N agents, in dir mode and (as root) uid mode,
  median of `--rounds` (ms);
- the probe a root launcher runs under a part's uid before it starts them (`--python`: an interpreter
  other uids can run; the project's venv may point into /root).

    python bench/bench_custody.py [--agents 4 10] [--rounds 7] [--python /tmp/.../bin/python]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from sitl_core import keys
from sitl_core.custody import HUB, PARTS, Custody, Holder, part_files
from swarm_sitl.realtime import PROBE


def holders(n: int) -> list[Holder]:
    return [Holder("mesh_hub", HUB, None, part_files(HUB, None, n))] + [
        Holder(f"{i}.{p}", p, i, part_files(p, i, n)) for i in range(n) for p in PARTS]


def time_open(source: Path, n: int, isolate: bool, rounds: int) -> tuple[float, str]:
    out, mode = [], ""
    for _ in range(rounds):
        t0 = time.perf_counter()
        c = Custody.open(source, holders(n), isolate=isolate)
        out.append(time.perf_counter() - t0)
        mode = c.mode
        c.close()
    return 1000 * statistics.median(out), mode


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--agents", type=int, nargs="+", default=[4, 10])
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--python", default=sys.executable)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        print(f"{'agents':>6} {'files':>6} {'dir mode ms':>12} {'uid mode ms':>12}")
        for n in a.agents:
            source = Path(tmp) / f"keys{n}"
            keys.generate_keys(source, n)
            files = sum(len(h.files) for h in holders(n))
            d, _ = time_open(source, n, False, a.rounds)
            u, mode = time_open(source, n, True, a.rounds) if os.geteuid() == 0 else (float("nan"), "dir")
            print(f"{n:>6} {files:>6} {d:>12.1f} {u:>12.1f}" + ("" if mode == "uid" else "  (uid: not root)"))
        if os.geteuid() == 0:
            source = Path(tmp) / f"keys{a.agents[0]}"
            with Custody.open(source, holders(a.agents[0]), isolate=True) as c:
                (Path(tmp) / "scenario.toml").write_text("")
                os.chmod(tmp, 0o755)
                times = []
                for _ in range(3):
                    t0 = time.perf_counter()
                    why = c.probe(Path(tmp), [a.python, "-c", PROBE.format("scenario.toml")])
                    times.append(time.perf_counter() - t0)
                print(f"probe under a part's uid ({a.python}): {1000 * statistics.median(times):.0f} ms, "
                      f"{'ran' if why is None else why}")


if __name__ == "__main__":
    main()
