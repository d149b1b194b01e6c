"""Per-class detection on the one-agent harness: N runs of each named class drawn from the default fault
model (the campaign's draw, restricted to the class), classified by the campaign's one rule.

    .venv/bin/python bench/bench_det_classes.py --runs 20 --seed 7 fc_output_frozen fc_output_inverted

Prints, per class: covered / late / hazardous / benign, detection latency p50 / p99 (ms), spurious
enforcements, and every late or hazardous run's seed (replay: `swarm-sitl campaign --replay SEED`).
Timings are printed, never asserted.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time
from typing import Any

import numpy as np

from swarm_sitl.classify import Outcome, classify
from swarm_sitl.faultmodel import load_fault_model, run_seed, sample
from swarm_sitl.harness import run_spec


def _one(d: dict[str, Any]) -> dict[str, Any]:
    r = run_spec(d)
    v = classify(r["fault"])
    return {"seed": d["seed"], "outcome": v.outcome.value, "latency": v.latency_s, "spurious": r["spurious"],
            "reasons": list(v.reasons), "tilt": r["fault"].get("max_tilt_deg")}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("classes", nargs="+")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    model = load_fault_model()
    specs = []
    for c in a.classes:
        specs += [sample(model, run_seed(a.seed, i), [c]).to_dict() for i in range(a.runs)]
    t0 = time.perf_counter()
    with mp.get_context("fork").Pool(a.workers) as pool:
        out = pool.map(_one, specs, chunksize=1)
    wall = time.perf_counter() - t0
    by: dict[str, list[dict[str, Any]]] = {}
    for s, r in zip(specs, out, strict=True):
        by.setdefault(s["fault_class"], []).append(r)
    print(f"{'class':22s} cov late haz ben  p50ms  p99ms  spurious  late/hazardous seeds")
    for c, rs in by.items():
        n = {o.value: sum(r["outcome"] == o.value for r in rs) for o in Outcome}
        lat = [r["latency"] * 1000 for r in rs if r["latency"] is not None]
        p50, p99 = (np.percentile(lat, 50), np.percentile(lat, 99)) if lat else (float("nan"), float("nan"))
        bad = [f"{r['seed']}({r['outcome'][0]},{(r['latency'] or 0) * 1000:.0f}ms,{r['tilt'] or 0:.0f}deg)"
               for r in rs if r["outcome"] in ("late", "hazardous")]
        print(f"{c:22s} {n['covered']:3d} {n['late']:4d} {n['hazardous']:3d} {n['benign']:3d} {p50:6.0f} {p99:6.0f}"
              f"  {sum(r['spurious'] for r in rs):8d}  {' '.join(bad)}")
    print(f"{len(specs)} runs in {wall:.0f} s wall on {a.workers} workers")


if __name__ == "__main__":
    main()
