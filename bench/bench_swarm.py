"""Benchmark of the coordination layer: health propagation and reallocation agreement over a lossy mesh.

For 4, 8, 16 and 32 agents (SwarmCoordinators over a LockstepMesh, real signed MAVLink frames, 10 %
extra loss on top of the radio model, agents parked at random points of the area; no vehicles, so
this measures the SCM and the mesh only) one random agent's health vector turns prop DEGRADED and we
measure, in simulated time from the step at which its SCM reads the new vector:

- propagated: until the last live neighbour holds the new vector (paper budget 200 ms);
- agreed: until every live agent holds the same new assignment (paper budget 500 ms);
- cost/opt: total J of the one-task-per-agent stage of the cleared assignment over the optimum of the
  same instance (scipy.optimize.linear_sum_assignment on the same bids).

    python bench/bench_swarm.py [--trials 20] [--loss 0.1] [--rate 50] [--sizes 4,8,16,32]
    python bench/bench_swarm.py --workforce 100   # mission success losing 2 of 8 agents (kinematic)
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from companion.config import SwarmConfig  # noqa: E402
from companion.dialect import load_dialect  # noqa: E402
from companion.health import Health, Sigma  # noqa: E402
from companion.mesh import LockstepMesh, radio_link_model  # noqa: E402
from companion.mission import SEARCH, MissionSpec  # noqa: E402
from companion.scm import SwarmCoordinator, swarm_agreed  # noqa: E402
from sitl_core.clock import SimClock  # noqa: E402
from sitl_core.mav import MavEndpoint  # noqa: E402

DEGRADED = Health(Sigma.NOMINAL, Sigma.DEGRADED, Sigma.NOMINAL)


def _area(n: int) -> tuple[tuple[float, float], ...]:
    side = 40.0 * math.ceil(math.sqrt(n)) + 40.0
    return ((20.0, -side / 2), (20.0, side / 2), (20.0 + side, side / 2), (20.0 + side, -side / 2))


def trial(n: int, seed: int, loss: float, rate: float) -> dict[str, float]:
    rng = np.random.default_rng(seed)
    clock = SimClock()
    mesh = LockstepMesh(rng, lambda: clock.now, radio_link_model(base_delay_s=0.002), extra_loss=loss)
    poly = _area(n)
    homes = {i: (float(rng.uniform(poly[0][0], poly[2][0])), float(rng.uniform(poly[0][1], poly[1][1])))
             for i in range(n)}
    cfg = SwarmConfig(agents=tuple(range(n)), mission=MissionSpec(poly, n, footprint_m=20.0), homes=homes,
                      rate_hz=rate, roster_grace_s=1.0)
    key = os.urandom(32)
    dialect = load_dialect()
    health = {i: Health() for i in range(n)}
    coords = []
    for i in range(n):
        ep = MavEndpoint(mesh.attach(i), i + 1, 191, dialect=dialect, key=key, clock=clock.unix)
        mesh.set_position(i, (homes[i][0], homes[i][1], -20.0))
        coords.append(SwarmCoordinator(i, cfg, ep, None, health_fn=lambda now, i=i: health[i]))
    dt = 1.0 / rate

    def tick() -> float:
        now = clock.advance(dt)
        for c in coords:
            c.step(now)
        return now

    for _ in range(int(3.0 * rate)):
        tick()
    if not swarm_agreed(coords):
        return {"error": 1.0}
    ratio = _cost_ratio(coords[0])
    victim = int(rng.integers(n))
    before = coords[0].cleared_epoch
    health[victim] = DEGRADED
    onset = clock.now + dt  # the victim's SCM reads the vector at the next step
    propagated = agreed = math.nan
    for _ in range(int(3.0 * rate)):
        now = tick()
        if math.isnan(propagated) and all(c.peers.get(victim) is not None and c.peers[victim].health == DEGRADED
                                          for c in coords if c.agent_id != victim):
            propagated = now - onset
        if math.isnan(agreed) and swarm_agreed(coords) and coords[0].cleared_epoch > before:
            a = coords[0].market.assignment
            if a is not None and all(coords[0].mission.tasks[t].kind != SEARCH for t in a.bundle(victim)):
                agreed = now - onset
        if not math.isnan(agreed) and not math.isnan(propagated):
            break
    return {"propagated": propagated, "agreed": agreed, "ratio": ratio}


def _cost_ratio(c: SwarmCoordinator) -> float:
    """Stage-1 total of the cleared assignment over the optimum of the same bids."""
    bids = c.market._bids()
    a = c.market.assignment
    assert a is not None
    agents = sorted(b for b in bids if bids[b].costs)
    tasks = sorted(t for t in c.mission.search_task_ids())
    big = 1e9
    cmat = np.array([[bids[ag].costs.get(t, big) for t in tasks] for ag in agents])
    r, col = linear_sum_assignment(cmat)
    opt = float(cmat[r, col].sum())
    ours = sum(bids[ag].costs[a.bundle(ag)[0]] for ag in agents if a.bundle(ag))
    return ours / opt if opt > 0 else 1.0


def pct(xs: list[float], q: float) -> float:
    xs = [x for x in xs if not math.isnan(x)]
    return float(np.percentile(xs, q)) if xs else math.nan


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--loss", type=float, default=0.1)
    ap.add_argument("--rate", type=float, default=50.0, help="SCM step rate, Hz")
    ap.add_argument("--sizes", default="4,8,16,32")
    ap.add_argument("--workforce", type=int, default=0, help="run N seeded 8-agent missions losing 2 agents")
    args = ap.parse_args()
    if args.workforce:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from bench_workforce import workforce  # type: ignore[import-not-found]

        workforce(args.workforce)
        return
    print(f"mesh loss {args.loss:.0%} (+ radio model), SCM at {args.rate:g} Hz, {args.trials} trials per size")
    print(f"{'agents':>6} | {'propagated p50/p99 ms':>22} {'(200)':>6} | {'agreed p50/p99 ms':>18} {'(500)':>6} | "
          f"{'cost/opt mean/max':>18} | {'fails':>5} | {'wall s':>6}")
    for n in [int(s) for s in args.sizes.split(",")]:
        t0 = time.perf_counter()
        trials = max(3, args.trials if n <= 16 else args.trials // 2)
        res = [trial(n, 1000 * n + k, args.loss, args.rate) for k in range(trials)]
        ok = [r for r in res if "error" not in r]
        prop = [1000 * r["propagated"] for r in ok]
        agr = [1000 * r["agreed"] for r in ok]
        ratios = [r["ratio"] for r in ok]
        fails = len(res) - len(ok) + sum(math.isnan(x) for x in agr)
        print(f"{n:>6} | {pct(prop, 50):>10.0f} / {pct(prop, 99):<9.0f} {'ok' if pct(prop, 99) <= 200 else 'OVER':>6} | "
              f"{pct(agr, 50):>8.0f} / {pct(agr, 99):<7.0f} {'ok' if pct(agr, 99) <= 500 else 'OVER':>6} | "
              f"{np.mean(ratios):>8.3f} / {max(ratios):<7.3f} | {fails:>5} | {time.perf_counter() - t0:>6.1f}")


if __name__ == "__main__":
    main()
