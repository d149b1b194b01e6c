"""Benchmark: the full Vehicle.step loop beside raw JSBSim stepping of the same hexa10 model.

For 1, 8 and 16 vehicles in one process, prints vehicle-steps per CPU second and the real-time factor
it allows (simulated seconds per CPU second, for the whole group, on one core) of:
  raw      FGFDMExec.run() alone
  raw+io   run() plus the property I/O a vehicle does (7 writes, 12 reads through cached nodes)
  full     Vehicle.step(): physics + motors + battery + sensors + guidance + cascaded controller
and the ratio full / raw+io. Vehicles hover at 10 m (after an untimed takeoff) so that every part of
the loop is active. Timings depend on the machine and its load; nothing here is asserted.

    python bench/bench_vehicle.py [--seconds 1] [--repeat 3] [--counts 1 8 16]
"""

from __future__ import annotations

import argparse
import time

from sim_bridge.control import G
from sim_bridge.fdm import MASS_KG, HexaFdm
from sim_bridge.vehicle import DEFAULT_HOME, Vehicle

DT = 1.0 / 250.0


def _timed(step_all, n_vehicles: int, seconds: float) -> float:
    """Vehicle-steps per CPU second of `step_all` (which steps every vehicle once), run ~`seconds`.

    CPU time of this process, not wall time: on a shared machine the wall clock also counts the time
    other processes held the core, which says nothing about what a step costs.
    """
    step_all()  # warm up
    rounds = 0
    t0 = time.process_time()
    deadline = time.perf_counter() + seconds
    while True:
        for _ in range(50):
            step_all()
        rounds += 50
        if time.perf_counter() >= deadline:
            return rounds * n_vehicles / (time.process_time() - t0)


def bench_raw(n: int, seconds: float) -> float:
    fdms = [HexaFdm(DEFAULT_HOME, DT) for _ in range(n)]
    runs = [f.exec.run for f in fdms]

    def step_all() -> None:
        for r in runs:
            r()

    return _timed(step_all, n, seconds)


def bench_raw_io(n: int, seconds: float) -> float:
    fdms = [HexaFdm(DEFAULT_HOME, DT) for _ in range(n)]
    t = MASS_KG * G / 6.0

    def step_all() -> None:
        for f in fdms:
            f.step(t, t, t, t, t, t, 0.0)

    return _timed(step_all, n, seconds)


def bench_full(n: int, seconds: float) -> float:
    vehicles = [Vehicle(sysid=i + 1, seed=i, dt=DT) for i in range(n)]
    for v in vehicles:
        v.arm()
        v.takeoff(10.0)
        v.advance(10.0)
    steps = [v.step for v in vehicles]

    def step_all() -> None:
        for s in steps:
            s()

    return _timed(step_all, n, seconds)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=1.0, help="wall seconds per measurement")
    ap.add_argument("--repeat", type=int, default=3, help="interleaved repeats; the best of each is shown")
    ap.add_argument("--counts", type=int, nargs="+", default=[1, 8, 16], help="vehicles per process")
    args = ap.parse_args()
    print(f"dt = {DT * 1000:.1f} ms; steps/s = vehicle-steps per CPU second; RTF = sim s per CPU s (group)")
    print(f"{'N':>3} | {'raw steps/s':>11} {'RTF':>6} | {'raw+io':>9} {'RTF':>6} | {'full':>9} {'RTF':>6} "
          f"| {'us/step':>7} | {'full/raw+io':>11} {'full/raw':>8}")
    for n in args.counts:
        # interleaved repeats, best of each: the machine is shared, so load comes and goes
        raw = rio = full = 0.0
        for _ in range(args.repeat):
            raw = max(raw, bench_raw(n, args.seconds))
            rio = max(rio, bench_raw_io(n, args.seconds))
            full = max(full, bench_full(n, args.seconds))
        print(f"{n:>3} | {raw:>11.0f} {raw * DT / n:>6.1f} | {rio:>9.0f} {rio * DT / n:>6.1f} | "
              f"{full:>9.0f} {full * DT / n:>6.1f} | {1e6 / full:>7.1f} | {full / rio:>11.0%} {full / raw:>8.0%}")


if __name__ == "__main__":
    main()
