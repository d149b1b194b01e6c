"""The FMU's inertial check of the navigation (fmu_gateway.nav_consistency, C_nav): nominal margin and the drifts
it catches. Printed, never asserted.

The vehicle's own models at the GNSS_CHANNELS cycle (10 Hz): two receivers (`Gnss`, HDOP 0.8), the inertial
velocity (`InertialVelocity`) integrated by the NAV (`GnssNav.inertial_ne`), a true track that accelerates and
turns (a 5 m/s circle of 60 m radius, 0.42 m/s^2 centripetal, so the trapezoid integration is not flattered).

    nice -n 5 .venv/bin/python bench/bench_nav_inertial.py [--hours 40] [--seeds 8]

1. nominal: the peak of the check's ratio (residual / bound, > 1 trips) over the hours, per seed and overall;
2. a drift common to both receivers (`gnss_bias` instance 72..107) from t = 60 s: the time from the onset to
   sigma_nav FAILED and the distance walked by then, per speed, over the seeds; 'miss' = not in 300 s.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from fmu_gateway.nav_consistency import (
    ChannelSample,
    NavConsistencyParams,
    NavConsistencyState,
    nav_consistency,
)
from sim_bridge.models import Gnss, GnssNav, GnssParams, InertialVelocity, NavParams
from swarm_proto.smi import Sigma

DT = 0.1
R, V = 60.0, 5.0


class Rig:
    def __init__(self, seed: int) -> None:
        ss = np.random.SeedSequence([seed, 13]).spawn(3)
        self.g1, self.g2 = (Gnss(GnssParams(), np.random.default_rng(s)) for s in ss[:2])
        self.ins = InertialVelocity(np.random.default_rng(ss[2]), DT)
        self.nav = GnssNav(NavParams(), DT)
        self.state = NavConsistencyState()
        self.prm = NavConsistencyParams()

    def step(self, t: float) -> tuple[float, float]:
        w = V / R
        n, e = R * math.sin(w * t), R * (1.0 - math.cos(w * t))
        vn, ve = V * math.cos(w * t), V * math.sin(w * t)
        g1, g2 = self.g1, self.g2
        g1.update()
        g2.update()
        p1, p2 = (n + g1.err_n, e + g1.err_e), (n + g2.err_n, e + g2.err_e)
        nav = self.nav
        ch = nav.update(p1, p2, g1.fix_type >= 3, g2.fix_type >= 3, g1.eph_m, g2.eph_m, self.ins.measure(vn, ve))
        s = ChannelSample(p1, p2, g1.eph_m, g2.eph_m, g1.fix_type, g2.fix_type, nav.excluded, ch,
                          nav.inconsistent, nav.inertial_ne)
        self.state = nav_consistency(t, t, s, p1 if ch == 1 else p2, self.state, self.prm)
        return n, e


def nominal(hours: float, seeds: int) -> None:
    n = round(hours * 3600.0 / DT / seeds)
    peaks, pair = [], []
    t0 = time.perf_counter()
    for seed in range(seeds):
        rig = Rig(seed)
        pk = pp = 0.0
        for k in range(n):
            rig.step(k * DT)
            pk = max(pk, rig.state.ins_ratio)
            pp = max(pp, rig.state.ratio)
        assert rig.state.sigma is Sigma.NOMINAL, (seed, rig.state.reason)
        peaks.append(pk)
        pair.append(pp)
    print(f"nominal, {seeds} seeds x {n * DT / 3600.0:.1f} h = {seeds * n * DT / 3600.0:.0f} h "
          f"({time.perf_counter() - t0:.0f} s): inertial ratio peak {max(peaks):.3f} "
          f"(per seed {' '.join(f'{p:.2f}' for p in peaks)}), pair ratio peak {max(pair):.3f}, 0 trips")


def drift(speeds: list[float], seeds: int) -> None:
    print("common-mode drift from t = 60 s: speed m/s | caught | t to FAILED p50 / max s | walked p50 / max m")
    for v in speeds:
        ts, ds, miss = [], [], 0
        for seed in range(seeds):
            rig = Rig(100 + seed)
            for k in range(600):
                rig.step(k * DT)
            rig.g1.drift_ne = rig.g2.drift_ne = (v * math.cos(1.0), v * math.sin(1.0))
            for k in range(600, 3600):
                rig.step(k * DT)
                if rig.state.sigma is Sigma.FAILED:
                    dt = (k - 600) * DT
                    ts.append(dt)
                    ds.append(v * dt)
                    break
            else:
                miss += 1
        if ts:
            ts.sort()
            ds.sort()
            print(f"  {v:5.2f} | {len(ts)}/{seeds} | {ts[len(ts) // 2]:6.1f} / {ts[-1]:6.1f} | "
                  f"{ds[len(ds) // 2]:5.1f} / {ds[-1]:5.1f}" + (f" | {miss} miss" if miss else ""))
        else:
            print(f"  {v:5.2f} | 0/{seeds} | miss")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--hours", type=float, default=40.0)
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--speeds", default="0.05,0.08,0.1,0.12,0.15,0.2,0.3,0.5,1,2")
    a = ap.parse_args()
    drift([float(x) for x in a.speeds.split(",")], a.seeds)
    if a.hours > 0:
        nominal(a.hours, a.seeds)


if __name__ == "__main__":
    main()
