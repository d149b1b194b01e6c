"""Campaign speed: harness runs per second per core, and a whole campaign's wall time on every core.

    python bench/bench_campaign.py [--runs 24] [--campaign 48] [--seed 1] [--workers N] [--faults FILE]
                                   [--project 3400]

1. `--runs` harness runs of the default fault model, one after another in this process (one core):
   wall and CPU time (process_time) per run, simulated seconds per run, real-time factor.
2. A `--campaign`-run campaign through `swarm_sitl.campaign.harness_campaign` on the process pool
   (every core unless --workers): its wall time.
3. The projection for `--project` injections (issue 10 asks for >= 3,400 within 30 minutes on this
   2-core machine): from the pool's measured throughput, and from the CPU time per run if every core
   were free (the load average is printed: on a shared machine the first is pessimistic).

Timings printed here are measurements on this machine, not assertions.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from swarm_sitl.campaign import default_workers, harness_campaign  # noqa: E402
from swarm_sitl.faultmodel import load_fault_model, plan  # noqa: E402
from swarm_sitl.harness import run_spec  # noqa: E402


def load() -> str:
    try:
        a, b, c = os.getloadavg()
        return f"load average {a:.1f} / {b:.1f} / {c:.1f} on {os.cpu_count()} cores"
    except OSError:
        return "load average unknown"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=24, help="single-core sample size")
    ap.add_argument("--campaign", type=int, default=48, help="runs of the whole-campaign measurement (0: skip)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--faults", default=None)
    ap.add_argument("--project", type=int, default=3400)
    a = ap.parse_args()
    print(f"machine: {load()}")
    model = load_fault_model(a.faults)
    specs = plan(model, a.seed + 1000, a.runs)  # a different seed from the campaign below
    run_spec(specs[0])  # warm-up: imports, DBC, dialects
    walls, cpus, sims = [], [], []
    for s in specs:
        w0, c0 = time.perf_counter(), time.process_time()
        r = run_spec(s)
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
        sims.append(r["sim_s"])
    cpu_per_run = statistics.mean(cpus)
    print(f"\n1. {a.runs} harness runs on one core: wall {statistics.mean(walls):.2f} s/run "
          f"(p50 {statistics.median(walls):.2f}, max {max(walls):.2f}), CPU {cpu_per_run:.2f} s/run, "
          f"{statistics.mean(sims):.1f} s simulated per run (real-time factor {sum(sims) / sum(cpus):.1f} on CPU, "
          f"{sum(sims) / sum(walls):.1f} on the wall)")
    print(f"   harness runs per second per core: {1 / statistics.mean(walls):.3f} (wall), {1 / cpu_per_run:.3f} (CPU)")
    print(f"   machine now: {load()}")
    workers = a.workers or default_workers()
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
              f"{a.project * cpu_per_run / workers / 60:.0f} min if {workers} cores were free "
              f"(CPU time per run x runs / cores); aim: 30 min")
    else:
        print(f"\n3. {a.project} injections: {a.project * cpu_per_run / workers / 60:.0f} min if {workers} cores were free")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
