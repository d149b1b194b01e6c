"""Campaign speed: harness runs per second per core, and a whole campaign's wall time on every core.

    python bench/bench_campaign.py [--runs 24] [--campaign 48] [--seed 1] [--workers N] [--faults FILE]
                                   [--project 3400] [--baseline GIT_REV [--after GIT_REV]] [--profile N]

1. `--runs` harness runs of the default fault model (seed + 1000, not the campaign's), CPU time
   (process_time) per run, simulated seconds per run, real-time factor. Without --baseline one after
   another in this process; with `--baseline REV` the same runs also on REV, checked out in a temporary
   git worktree: every worker process holds one tree, and the two trees' workers run the runs in
   alternating chunks at the same time (the same load for both), so the before/after ratio is fair on a
   shared machine. Each worker warms up with one uncounted run. The outcome of every run (the one
   classification rule) is compared too: a speed-up must not change what the campaign concludes.
   `--after REV` compares with a second revision instead of this working tree (when others are
   editing it meanwhile).
2. A `--campaign`-run campaign through `swarm_sitl.campaign.harness_campaign` on the process pool
   (every core unless --workers): its wall time.
3. The projection for `--project` injections (issue 10 asks for >= 3,400 within 30 minutes on this
   2-core machine): from the pool's measured throughput, and from the CPU time per run if every core
   were free (the load average is printed: on a shared machine the first is pessimistic).

`--profile N`: cProfile of N warm harness runs (nothing else is run).

Timings printed here are measurements on this machine, not assertions.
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
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
TREE = Path(os.environ.get("BENCH_CAMPAIGN_TREE", ROOT))  # a --baseline worker imports its own tree
sys.path.insert(0, str(TREE))

from benchutil import load  # noqa: E402

from swarm_sitl.campaign import default_workers, harness_campaign  # noqa: E402
from swarm_sitl.classify import classify  # noqa: E402
from swarm_sitl.faultmodel import load_fault_model, plan  # noqa: E402
from swarm_sitl.harness import run_spec  # noqa: E402

WORKER_FLAG = "--_worker"


def timed_run(spec: Any) -> dict[str, Any]:
    c0 = time.process_time()
    w0 = time.perf_counter()
    r = run_spec(spec)
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    v = classify(r["fault"]) if r.get("fault") else None
    return {"cpu": cpu, "wall": wall, "sim": r["sim_s"], "outcome": v.outcome.value if v else r["end"],
            "class": r["spec"]["fault_class"], "spurious": r["spurious"]}


def worker_main() -> int:
    """`bench_campaign.py --_worker SEED FAULTS INDEX...`: runs of this tree's plan, one JSON line each."""
    seed, faults, *idx = sys.argv[2:]
    model = load_fault_model(faults or None)
    indices = [int(i) for i in idx]
    specs = plan(model, int(seed), max(indices) + 1)
    run_spec(specs[indices[0]])  # warm-up: imports, DBC, dialects (not counted)
    for i in indices:
        print(json.dumps({"index": i, "digest_model": model.digest, **timed_run(specs[i])}), flush=True)
    return 0


def side_by_side(rev: str, seed: int, runs: int, faults: str | None, workers: int, chunk: int = 4,
                 after: str | None = None) -> dict[str, list[dict[str, Any]]]:
    """The same runs on REV (a temporary worktree) and on this tree (or on revision `after`, also a
    temporary worktree: what was committed, without what is being edited in this tree meanwhile), in
    alternating chunks on `workers` worker processes at once."""
    out: dict[str, list[dict[str, Any]]] = {"before": [], "after": []}
    with tempfile.TemporaryDirectory(prefix="bench_campaign_") as tmp:
        base = Path(tmp) / "base"
        trees = [(base, rev)]
        if after is not None:
            trees.append((Path(tmp) / "after", after))
        for path, r in trees:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), r], check=True,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        new = ROOT if after is None else Path(tmp) / "after"
        try:
            jobs = []
            for k in range(0, runs, chunk):
                idx = [str(i) for i in range(k, min(runs, k + chunk))]
                jobs += [("before", base, idx), ("after", new, idx)] if (k // chunk) % 2 == 0 else \
                        [("after", new, idx), ("before", base, idx)]

            def go(job: tuple[str, Path, list[str]]) -> tuple[str, list[dict[str, Any]]]:
                name, tree, idx = job
                env = {**os.environ, "PYTHONPATH": str(tree), "BENCH_CAMPAIGN_TREE": str(tree)}
                p = subprocess.run([sys.executable, str(ROOT / "bench" / "bench_campaign.py"), WORKER_FLAG, str(seed),
                                    faults or "", *idx], cwd=tree, env=env, check=True, capture_output=True, text=True)
                return name, [json.loads(line) for line in p.stdout.splitlines() if line.startswith("{")]

            with ThreadPoolExecutor(workers) as ex:
                for name, rows in ex.map(go, jobs):
                    out[name] += rows
        finally:
            for path, _ in trees:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(path)], check=False,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    for rows in out.values():
        rows.sort(key=lambda r: r["index"])
    return out


def describe(name: str, rows: list[dict[str, Any]]) -> float:
    cpu = statistics.mean(r["cpu"] for r in rows)
    sim = sum(r["sim"] for r in rows)
    print(f"   {name:24s}: CPU {cpu:.3f} s/run (p50 {statistics.median(r['cpu'] for r in rows):.3f}, "
          f"max {max(r['cpu'] for r in rows):.2f}), {sim / len(rows):.2f} s simulated/run, real-time factor "
          f"{sim / sum(r['cpu'] for r in rows):.1f} on CPU; {1 / cpu:.3f} runs/s per core; "
          f"{sum(r['spurious'] for r in rows)} spurious enforcements")
    return cpu


def profile(model: Any, seed: int, runs: int) -> int:
    """cProfile of `runs` warm harness runs of the plan (after one uncounted run: imports, DBC,
    dialects), sorted by cumulative and by own time. Profiling inflates pure-Python calls against C
    ones: a sampling profiler (py-spy record) shows the split without that bias."""
    import cProfile
    import pstats

    specs = plan(model, seed, runs + 1)
    run_spec(specs[0])
    prof = cProfile.Profile()
    prof.enable()
    for s in specs[1:]:
        run_spec(s)
    prof.disable()
    st = pstats.Stats(prof)
    print(f"\n{runs} warm harness runs (plan seed {seed}), {st.total_tt:.1f} s under cProfile")  # type: ignore[attr-defined]
    st.sort_stats("cumulative").print_stats(40)
    st.sort_stats("tottime").print_stats(40)
    return 0


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == WORKER_FLAG:
        return worker_main()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=24, help="single-core sample size")
    ap.add_argument("--campaign", type=int, default=48, help="runs of the whole-campaign measurement (0: skip)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--faults", default=None)
    ap.add_argument("--project", type=int, default=3400)
    ap.add_argument("--baseline", default=None, help="git revision to run the same runs on, side by side")
    ap.add_argument("--after", default=None, help="with --baseline: compare with this revision instead of this tree")
    ap.add_argument("--profile", type=int, default=0, metavar="N",
                    help="cProfile N warm harness runs of the plan (one warm-up run first) and print the top 40")
    a = ap.parse_args()
    print(f"machine: {load()}")
    workers = a.workers or default_workers()
    model = load_fault_model(a.faults)
    if a.profile:
        return profile(model, a.seed + 1000, a.profile)
    if a.baseline:
        this = "this tree" if a.after is None else a.after
        print(f"\n1. {a.runs} harness runs (plan seed {a.seed + 1000}) on {a.baseline} and on {this}, side by side "
              f"on {workers} worker processes:")
        res = side_by_side(a.baseline, a.seed + 1000, a.runs, a.faults, workers, after=a.after)
        before = describe(f"before ({a.baseline})", res["before"])
        cpu_per_run = describe(f"after ({this})", res["after"])
        same = sum(b["outcome"] == c["outcome"] for b, c in zip(res["before"], res["after"], strict=True))
        print(f"   x{before / cpu_per_run:.2f} less CPU per run; same outcome in {same}/{a.runs} runs")
        for b, c in zip(res["before"], res["after"], strict=True):
            if b["outcome"] != c["outcome"]:
                print(f"     run {b['index']} ({b['class']}): {b['outcome']} before, {c['outcome']} after")
        if res["before"] and res["before"][0]["digest_model"] != res["after"][0]["digest_model"]:
            print("   note: the two trees' default fault models differ, so the runs are not the same draws")
    else:
        specs = plan(model, a.seed + 1000, a.runs)  # a different seed from the campaign below
        run_spec(specs[0])  # warm-up: imports, DBC, dialects
        rows = [timed_run(s) for s in specs]
        print(f"\n1. {a.runs} harness runs on one core: wall {statistics.mean(r['wall'] for r in rows):.2f} s/run")
        cpu_per_run = describe("this tree", rows)
    print(f"   machine now: {load()}")
    if a.campaign > 0:
        with tempfile.TemporaryDirectory() as d:
            w0 = time.perf_counter()
            doc = harness_campaign(Path(d), a.seed, a.campaign, faults=a.faults, workers=workers, progress=False,
                                   quiet=True)
            wall = time.perf_counter() - w0
        per_run = wall / a.campaign
        print(f"\n2. campaign of {a.campaign} runs on {doc['timing']['engine']}: {wall:.1f} s wall "
              f"({a.campaign / wall:.3f} runs/s, {a.campaign / wall / workers:.3f} runs/s per worker)")
        print(f"   machine now: {load()}")
        print(f"\n3. {a.project} injections: {a.project * per_run / 60:.0f} min at the throughput just measured; "
              f"{a.project * cpu_per_run / workers / 60:.1f} min if {workers} cores were free "
              f"(CPU time per run x runs / cores); aim: 30 min")
    else:
        print(f"\n3. {a.project} injections: {a.project * cpu_per_run / workers / 60:.1f} min if {workers} cores were free "
              f"(CPU time per run x runs / cores); aim: 30 min")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
