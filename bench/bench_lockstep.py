"""Lockstep speed of the whole swarm: real-time factor of the ConOps scenario, and where the time goes.

    python bench/bench_lockstep.py [--agents 4] [--warmup 25] [--measure 20]
    python bench/bench_lockstep.py --baseline REV [--after REV] [--rounds 3]

Flies the default scenario until the swarm is searching (`--warmup` simulated seconds), then times
`--measure` simulated seconds tick by tick, per component, and prints the real-time factor (simulated
seconds per wall second, one process, one core) beside the issue's aim (≥ 15x for 4 agents), plus CPU
time (process_time) so a shared machine's load shows as the gap between the two.

`--baseline REV`: the same measurement on REV (checked out in a temporary git worktree) and on this
tree (or on `--after REV`), one process each, `--rounds` times alternating which goes first, both at
the same time (one per core, the same load for both); prints the medians side by side, per component
(on CPU time) too, and the ratio. On a shared machine trust only the ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TREE = Path(os.environ.get("BENCH_LOCKSTEP_TREE", ROOT))  # a --baseline run imports its own tree
sys.path.insert(0, str(TREE))

from benchutil import load  # noqa: E402

from swarm_sitl.runfolder import RunFolder  # noqa: E402
from swarm_sitl.runner import key_loader  # noqa: E402
from swarm_sitl.scenario import load_scenario, with_agents, with_overrides  # noqa: E402
from swarm_sitl.world import PHYSICS_HZ, World  # noqa: E402

AIM_RTF = {4: 15.0, 16: 5.0, 32: 2.0}  # issue 9
WORLD = "world (truth, recorder, mesh, faults)"
PARTS = (  # (label, Agent attribute, method) timed by wrapping the bound method
    ("vehicle (JSBSim + models + controller)", "vehicle", "step"),
    ("SMI node (publish + obey)", "smi_node", "step"),
    ("FMU (SMI verify + health + contracts)", "fmu", "step"),
    ("gateway (Lock and Filter)", "gateway", "poll"),
    ("autopilot shim", "autopilot", "poll"),
    ("companion (FSM, market, mesh)", "scm", "step"),
)


def _time_calls(obj: object, method: str, acc: dict[str, float], label: str, pc: Callable[[], float]) -> None:
    inner = getattr(obj, method)

    def timed(*args: object) -> None:
        t0 = pc()
        inner(*args)
        acc[label] += pc() - t0

    setattr(obj, method, timed)


def measure(scenario: str, agents: int, warmup: float, span: float, cpu_split: bool = False) -> dict[str, float]:
    """One measurement in this process: wall and CPU seconds of `span` simulated seconds, and µs per
    agent-tick of each component (wall; CPU time with `cpu_split`)."""
    sc = with_agents(load_scenario(scenario), agents)
    sc = with_overrides(sc, duration_s=warmup + span)
    with tempfile.TemporaryDirectory() as tmp:
        world = World(sc, RunFolder.create(Path(tmp) / "run", sc.name), key_loader(Path(tmp) / "keys", agents))
        world.run(duration_s=warmup)
        acc: dict[str, float] = defaultdict(float)
        split = time.process_time if cpu_split else time.perf_counter
        for ag in world.agents:
            for label, obj, method in PARTS:
                _time_calls(getattr(ag, obj), method, acc, label, split)
        pc = time.perf_counter
        wall0, cpu0 = pc(), time.process_time()
        world.run(duration_s=span)
        wall, cpu = pc() - wall0, time.process_time() - cpu0
        world.close()
    per_tick = 1e6 / (span * PHYSICS_HZ * agents)
    out = {"wall": wall, "cpu": cpu, "rtf": span / wall, "rtf_cpu": span / cpu}
    out.update({name: v * per_tick for name, v in acc.items()})
    out[WORLD] = ((cpu if cpu_split else wall) - sum(acc.values())) * per_tick
    return out


def side_by_side(a: argparse.Namespace) -> None:
    """--baseline: REV and this tree (or --after), alternating, at the same time; medians side by side."""
    trees: list[tuple[str, Path]] = []
    tmp = Path(tempfile.mkdtemp(prefix="bench_lockstep_"))
    try:
        for name, rev in (("before", a.baseline), ("after", a.after)):
            if rev is None:
                trees.append((name, ROOT))
                continue
            path = tmp / name
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), rev], check=True,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            trees.append((name, path))
        args = ["--scenario", a.scenario, "--agents", str(a.agents), "--warmup", str(a.warmup),
                "--measure", str(a.measure), "--json", "--cpu-split"]

        def go(job: tuple[str, Path]) -> tuple[str, dict[str, float]]:
            name, tree = job
            env = {**os.environ, "PYTHONPATH": str(tree), "BENCH_LOCKSTEP_TREE": str(tree)}
            p = subprocess.run([sys.executable, str(Path(__file__).resolve()), *args], cwd=tree, env=env, check=True,
                               capture_output=True, text=True)
            return name, json.loads(p.stdout.splitlines()[-1])

        res: dict[str, list[dict[str, float]]] = {"before": [], "after": []}
        print(f"machine: {load()}")
        for r in range(a.rounds):
            jobs = trees if r % 2 == 0 else trees[::-1]
            with ThreadPoolExecutor(2) as ex:
                for name, row in ex.map(go, jobs):
                    res[name].append(row)
            x, y = res["before"][-1], res["after"][-1]
            print(f"round {r + 1}: CPU real-time factor {x['rtf_cpu']:.2f}x before, {y['rtf_cpu']:.2f}x after "
                  f"(x{y['rtf_cpu'] / x['rtf_cpu']:.3f})   {load()}")
    finally:
        for _, path in trees:
            if path != ROOT:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(path)], check=False,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    med = {n: {k: statistics.median(row[k] for row in rows) for k in rows[0]} for n, rows in res.items()}
    ratios = [y["rtf_cpu"] / x["rtf_cpu"] for x, y in zip(res["before"], res["after"], strict=True)]
    this = "this tree" if a.after is None else a.after
    print(f"\n{a.scenario}, {a.agents} agents, {a.measure:.0f} s after {a.warmup:.0f} s; medians of {a.rounds} rounds: "
          f"before = {a.baseline}, after = {this}")
    print(f"{'':42} {'before':>9} {'after':>9} {'change':>8}")
    print("(components: CPU µs per agent-tick)")
    for key, label in (("rtf", "real-time factor, wall"), ("rtf_cpu", "real-time factor, CPU")):
        u, v = med["before"][key], med["after"][key]
        print(f"{label:42} {u:8.2f}x {v:8.2f}x {100 * (v / u - 1):+7.1f}%")
    names = [n for n, *_ in PARTS] + [WORLD]
    for n in sorted(names, key=lambda n: -med["before"][n]):
        u, v = med["before"][n], med["after"][n]
        print(f"{n:42} {u:9.1f} {v:9.1f} {100 * (v / u - 1):+7.1f}%")
    u, v = (sum(med[x][n] for n in names) for x in ("before", "after"))
    print(f"{'total':42} {u:9.1f} {v:9.1f} {100 * (v / u - 1):+7.1f}%")
    print(f"CPU real-time factor after/before per round: {', '.join(f'x{r:.3f}' for r in ratios)} "
          f"(median x{statistics.median(ratios):.3f})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="conops-motor-fault")
    ap.add_argument("--agents", type=int, default=4)
    ap.add_argument("--warmup", type=float, default=25.0)
    ap.add_argument("--measure", type=float, default=20.0)
    ap.add_argument("--baseline", default=None, help="git revision to measure side by side with this tree")
    ap.add_argument("--after", default=None, help="with --baseline: this revision instead of this tree")
    ap.add_argument("--rounds", type=int, default=3, help="with --baseline: pairs of runs")
    ap.add_argument("--json", action="store_true", help="print one JSON line (what --baseline reads)")
    ap.add_argument("--cpu-split", action="store_true", help="time the components on CPU time (process_time)")
    a = ap.parse_args()
    if a.baseline:
        side_by_side(a)
        return
    m = measure(a.scenario, a.agents, a.warmup, a.measure, a.cpu_split)
    if a.json:
        print(json.dumps(m))
        return
    aim = AIM_RTF.get(a.agents)
    print(f"{a.scenario}, {a.agents} agents, {a.measure:.0f} s simulated after {a.warmup:.0f} s warm-up")
    print(f"real-time factor {m['rtf']:.1f}x wall, {m['rtf_cpu']:.1f}x CPU   "
          f"(aim {'>= ' + format(aim, '.0f') + 'x' if aim else 'none at this size'}; wall/CPU = {m['cpu'] / m['wall']:.2f})")
    print(f"{'component':42} {'us/agent-tick':>14} {'share':>7}")
    names = [n for n, *_ in PARTS] + [WORLD]
    total = sum(m[n] for n in names)
    for n in sorted(names, key=lambda n: -m[n]):
        print(f"{n:42} {m[n]:14.1f} {100 * m[n] / total:6.1f}%")


if __name__ == "__main__":
    main()
