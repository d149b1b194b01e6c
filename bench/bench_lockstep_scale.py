"""Lockstep speed against swarm size: real-time factor at 4, 8, 16, 32 agents, before and after.

    python bench/bench_lockstep_scale.py [--agents 4,8,16,32] [--warmup 20] [--measure 10]
                                         [--workers N] [--baseline REV] [--after REV] [--rounds 1]

Flies `conops-motor-fault` widened to each swarm size (`with_agents`; the geofence ceiling raised so the
RTB corridors of 32 agents fit) for `--warmup` simulated seconds
(take-off, until the swarm searches), then times `--measure` simulated seconds, each measurement in a
fresh process. Per size it runs, one after the other so the machine's load falls on all alike:

- `before`: the tree at REV (a temporary `git worktree`, its own throw-away keys), one process;
- `after, 1 worker`: this tree (or `--after REV`, also in a worktree: on a tree several people edit at
  once, the committed state) with every agent in one process (the per-component split is taken here);
- `after, N workers`: this tree with the agents in N worker processes (default: every core).

It prints the real-time factor (simulated s per wall s) of each, and per size the µs per agent-tick of
each component in CPU time (process_time, this process only) before and after, with the aims of issue 9
(≥ 15x at 4, ≥ 5x at 16, ≥ 2x at 32 agents). Without --baseline only the two "after" columns.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
AIMS = {4: 15.0, 16: 5.0, 32: 2.0}
PARTS = (  # (label, Agent attribute, method) timed by wrapping the bound method (1-worker runs only)
    ("vehicle", "vehicle", "step"),
    ("SMI node", "smi_node", "step"),
    ("FMU", "fmu", "step"),
    ("gateway", "gateway", "poll"),
    ("autopilot", "autopilot", "poll"),
    ("companion", "scm", "step"),
)


def child(agents: int, warmup: float, measure: float, workers: int, split: bool) -> dict[str, Any]:
    """One measurement in this process, with whichever tree is first on sys.path."""
    from swarm_sitl.runfolder import RunFolder
    from swarm_sitl.runner import key_loader
    from swarm_sitl.scenario import load_scenario, with_agents, with_overrides
    from swarm_sitl.world import PHYSICS_HZ, World

    sc = load_scenario("conops-motor-fault")
    top = 25.0 + 2.0 * (agents - 1) + 10.0  # the RTB corridors of a large swarm (25 m + 2 m per agent) under the fence
    if sc.geofence.alt_max_m < top:
        sc = dataclasses.replace(sc, geofence=dataclasses.replace(sc.geofence, alt_max_m=top))
    sc = with_overrides(with_agents(sc, agents), duration_s=warmup + measure)
    kwargs: dict[str, Any] = {}
    if "workers" in inspect.signature(World.__init__).parameters:
        kwargs["workers"] = workers
    elif workers != 1:
        raise SystemExit("this tree has no lockstep workers")
    with tempfile.TemporaryDirectory() as tmp:
        world = World(sc, RunFolder.create(Path(tmp) / "run", sc.name), key_loader(Path(tmp) / "keys", agents), **kwargs)
        world.run(duration_s=warmup)
        acc: dict[str, float] = defaultdict(float)
        if split:
            for ag in world.agents:
                for label, obj, method in PARTS:
                    _time_calls(getattr(ag, obj), method, acc, label)
        wall0, cpu0 = time.perf_counter(), time.process_time()
        world.run(duration_s=measure)
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        world.close()
    per_tick = 1e6 / (measure * PHYSICS_HZ * agents)
    out: dict[str, Any] = {"rtf": measure / wall, "wall_s": wall, "cpu_s": cpu}
    if split:
        parts = {k: v * per_tick for k, v in acc.items()}
        parts["world (mesh, observers, recorder, faults)"] = (cpu - sum(acc.values())) * per_tick
        parts["total"] = cpu * per_tick
        out["us_per_agent_tick"] = parts
    return out


def _time_calls(obj: object, method: str, acc: dict[str, float], label: str) -> None:
    inner = getattr(obj, method)
    pc = time.process_time

    def timed(*args: object) -> None:
        t0 = pc()
        inner(*args)
        acc[label] += pc() - t0

    setattr(obj, method, timed)


def measure_in(tree: Path, agents: int, a: argparse.Namespace, workers: int, split: bool) -> dict[str, Any]:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", str(agents), "--warmup", f"{a.warmup:g}",
           "--measure", f"{a.measure:g}", "--workers", str(workers)] + (["--split"] if split else [])
    env = {"PYTHONPATH": str(tree), "PATH": "/usr/bin:/bin"}
    res = subprocess.run(cmd, cwd=tree, env=env, check=False, capture_output=True, text=True)
    if res.returncode != 0:
        last = (res.stderr.strip().splitlines() or ["no output"])[-1]
        raise SystemExit(f"{tree} with {agents} agents, {workers} workers: {last}")
    return dict(json.loads(res.stdout.strip().splitlines()[-1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", default="4,8,16,32")
    ap.add_argument("--warmup", type=float, default=20.0)
    ap.add_argument("--measure", type=float, default=10.0)
    ap.add_argument("--workers", type=int, default=None, help="workers of the parallel run (default: every core)")
    ap.add_argument("--baseline", help="git revision to compare with (checked out in a temporary worktree)")
    ap.add_argument("--after", help="git revision to measure as 'after' instead of the working tree")
    ap.add_argument("--rounds", type=int, default=1, help="measurements per cell (the median is printed)")
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--split", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child is not None:
        print(json.dumps(child(a.child, a.warmup, a.measure, a.workers or 1, a.split)))
        return
    from swarm_sitl.world import default_workers

    workers = a.workers or default_workers()
    sizes = [int(x) for x in a.agents.split(",")]
    tmp = tempfile.TemporaryDirectory()
    trees: list[Path] = []

    def worktree(rev: str, name: str) -> Path:
        path = Path(tmp.name) / name
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), rev], check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        trees.append(path)
        return path

    try:
        base = worktree(a.baseline, "baseline") if a.baseline else None
        after = worktree(a.after, "after") if a.after else ROOT
        rows = []
        for n in sizes:
            cells: dict[str, list[dict[str, Any]]] = defaultdict(list)
            for _ in range(a.rounds):
                if base is not None:
                    cells["before"].append(measure_in(base, n, a, 1, True))
                cells["after1"].append(measure_in(after, n, a, 1, True))
                cells["afterN"].append(measure_in(after, n, a, workers, False))
            rows.append((n, cells))
            print(f"{n} agents: " + json.dumps(cells), file=sys.stderr, flush=True)  # a long run keeps what it has
    finally:
        for path in trees:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(path)], check=False,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        tmp.cleanup()
    report(rows, a, workers)


def _med(cells: list[dict[str, Any]], key: str = "rtf") -> float:
    return statistics.median(c[key] for c in cells)


def report(rows: list[tuple[int, dict[str, list[dict[str, Any]]]]], a: argparse.Namespace, workers: int) -> None:
    before = bool(a.baseline)
    print(f"conops-motor-fault, {a.warmup:g} s warm-up then {a.measure:g} s measured, median of {a.rounds}; "
          f"after = {a.after or 'the working tree'}; real-time factor on wall time")
    head = "| agents |" + (f" before ({a.baseline}) |" if before else "") + f" after, 1 worker | after, {workers} workers |" \
        + (" change |" if before else "") + " aim |"
    print(head)
    print("|" + "---:|" * (head.count("|") - 1))
    for n, cells in rows:
        b = _med(cells["before"]) if before else 0.0
        one, many = _med(cells["after1"]), _med(cells["afterN"])
        aim = f"≥ {AIMS[n]:g}x" if n in AIMS else ""
        print(f"| {n} |" + (f" {b:.2f}x |" if before else "") + f" {one:.2f}x | **{many:.2f}x** |"
              + (f" ×{many / b:.2f} |" if before else "") + f" {aim} |")
    print()
    print("µs of CPU per agent-tick by component (1 worker; process_time)")
    labels = [p[0] for p in PARTS] + ["world (mesh, observers, recorder, faults)", "total"]
    cols = [(n, k) for n, _ in rows for k in (("before", "after1") if before else ("after1",))]
    print("| component |" + "".join(f" {n} {'before' if k == 'before' else 'after'} |" for n, k in cols))
    print("|---|" + "---:|" * len(cols))
    by_n = dict(rows)
    for label in labels:
        vals = [statistics.median(c["us_per_agent_tick"][label] for c in by_n[n][k]) for n, k in cols]
        print(f"| {label} |" + "".join(f" {v:.1f} |" for v in vals))


if __name__ == "__main__":
    main()
