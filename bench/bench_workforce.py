"""Mission success under workforce loss (coordination layer, LOGIC study): N seeded 8-agent missions,
each losing 2 agents (silent: power loss) at random times during the search; the share that still
reaches 100 % coverage, with no cell searched twice and none orphaned.

Vehicles are the test-only kinematic points of tests/companion/swarm_kinematic.py (real signed MAVLink
on every link, no flight physics), so this isolates what the market and the FSM contribute; the lead's
campaign runs the same question on JSBSim vehicles.

    python bench/bench_workforce.py [--runs 100] [--loss 0.1]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "companion"))

from swarm_rig import Rig  # type: ignore[import-not-found]  # noqa: E402

AREA = ((20.0, -60.0), (20.0, 60.0), (100.0, 60.0), (100.0, -60.0))


def one(seed: int, loss: float) -> dict[str, object]:
    rng = np.random.default_rng(seed)
    r = Rig(8, seed=seed, loss=loss, polygon=AREA, dt=0.1)
    victims = sorted(int(v) for v in rng.choice(8, size=2, replace=False))
    times = sorted(float(t) for t in rng.uniform(10.0, 40.0, size=2))
    t = 0.0
    for v, tv in zip(victims, times, strict=True):
        r.run(tv - t)
        t = tv
        r.silence(v)
    r.run(300.0 - t, until=lambda r: all(c.coverage.complete() for c in r.live()))
    audit = r.audit()
    ok = audit["cells_searched"] == audit["cells_total"] and audit["duplicated"] == 0 and audit["orphaned"] == 0
    return {"ok": ok, "t": r.clock.now, **audit, "min_sep": r.min_sep}


def workforce(runs: int, loss: float = 0.1) -> None:
    t0 = time.perf_counter()
    res = [one(s, loss) for s in range(runs)]
    ok = sum(bool(r["ok"]) for r in res)
    done = [float(r["t"]) for r in res if r["ok"]]  # type: ignore[arg-type]
    print(f"8 agents, 2 lost at random times (25 % workforce), mesh loss {loss:.0%}: "
          f"{ok}/{runs} complete ({ok / runs:.0%}; author's market study 93 %, aim 99 %)")
    if done:
        print(f"coverage complete at p50 {np.percentile(done, 50):.0f} s, p99 {np.percentile(done, 99):.0f} s; "
              f"duplicated cells total {sum(int(r['duplicated']) for r in res)}; "  # type: ignore[call-overload]
              f"min separation {min(float(r['min_sep']) for r in res):.1f} m; wall {time.perf_counter() - t0:.0f} s")
    for r in res:
        if not r["ok"]:
            print("  failed:", r)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--loss", type=float, default=0.1)
    a = ap.parse_args()
    workforce(a.runs, a.loss)
