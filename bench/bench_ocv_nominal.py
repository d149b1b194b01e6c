"""The open-circuit cross-check (SOC_MISMATCH's voltage witness) in nominal flight: its largest residual against
its tolerance, so the margin is measured, not assumed.

    python bench/bench_ocv_nominal.py [--nominal-s 3600] [--extremes-s 240] [--seed 1]

One agent — JSBSim Vehicle + SmiNode + SafetyMonitor + ScmPort on one in-process bus, lockstep 250 Hz
(bench_fmu_latency's Agent). Two parts:
  nominal   bench_fmu_latency's nominal legs, the same draws (seed): repositions every 20 s within 150 m
            and 10-40 m, wind up to 8.5 m/s + 3 m/s gusts, a fresh 50 Ah pack per 20 min (the FMU told so);
  extremes  a 16 Ah pack from full and from 15 %, climbing 10 <-> 60 m every 15 s in the same wind
            (high current, the curve's flat top and steep bottom), the low one until 6 % or V_CRIT.
Per BATTERY sample (50 Hz) the FMU's own residual |V + I R - OCV(charge)| and its tolerance
EPS_OCV + EPS_R_INT |I|; printed: the largest residual, the largest residual / tolerance (1 / margin),
the current and voltage ranges, and every FMU detection (none is expected but V_CRIT at the low end).
Measurements on this machine, not assertions.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_fmu_latency import Agent, fly_nominal  # noqa: E402

from fmu_gateway.params import FmuParams  # noqa: E402


class Watch:
    """The FMU's open-circuit residual at each BATTERY sample, and the battery's ranges."""

    def __init__(self) -> None:
        self.max_res = self.max_ratio = self.max_i = self.max_v = 0.0
        self.min_v = self.min_soc = math.inf
        self.max_soc = -math.inf
        self.at_max_ratio = ""
        self.samples = 0
        self.detections: list[str] = []
        self._t: float | None = None

    def see(self, a: Agent, label: str) -> None:
        h, s = a.fmu.health, a.fmu.signals
        if s.battery_t is None or s.battery_t == self._t:
            return
        self._t = s.battery_t
        self.samples += 1
        r, tol = h.ocv_residual, h.ocv_tolerance
        self.max_res = max(self.max_res, r)
        if tol > 0.0 and r / tol > self.max_ratio:
            self.max_ratio = r / tol
            self.at_max_ratio = f"{label} t={s.battery_t:.1f} s: {r:.3f} V of {tol:.3f} V, I {s.i_batt:.1f} A, " \
                                f"V {s.v_batt:.2f} V, SoC {s.soc:.1f} %"
        self.max_i, self.max_v = max(self.max_i, s.i_batt), max(self.max_v, s.v_batt)
        self.min_v = min(self.min_v, s.v_batt)
        self.min_soc, self.max_soc = min(self.min_soc, s.soc), max(self.max_soc, s.soc)

    def done(self, a: Agent, label: str) -> None:
        self.detections += [f"{label}: {d.fault} at {d.detected_s:.1f} s" for d in a.fmu.detections]
        self._t = None
        for n in (a.node, a.fmu, a.scm):
            n.close()


def nominal(seconds: float, seed: int, w: Watch) -> float:
    """bench_fmu_latency's nominal legs (fly_nominal: the same rng draws and agent seeds)."""
    done, _ = fly_nominal(seconds, seed, "local", "bench-ocv", lambda a, _i: w.see(a, "nominal"),
                          lambda a: w.done(a, "nominal"))
    return done


def extreme(soc0: float, seconds: float, seed: int, w: Watch) -> float:
    """A 16 Ah pack from `soc0`, climbing 10 <-> 60 m every 15 s in 8.5 m/s wind; until 6 % or V_CRIT."""
    a = Agent(f"local://bench-ocv-x{soc0:.2f}", seed + 77, FmuParams())
    a.v.battery.soc = soc0  # before the first step: the pack's curve starts there
    a.v.set_wind(6.0, -6.0, 3.0)
    a.fly(10.0)
    a.fresh_fmu()
    t0, k = a.v.state.t, 0
    label = f"extreme SoC0 {soc0:.2f}"
    while a.v.state.t - t0 < seconds and a.v.battery.soc > 0.06 and not any(d.fault == "V_CRIT" for d in a.fmu.detections):
        k += 1
        a.v.reposition(20.0 * (k % 3), -15.0 * (k % 2), 60.0 if k % 2 else 10.0)
        for _ in range(int(15.0 / a.v.dt)):
            a.tick()
            w.see(a, label)
    w.done(a, label)
    return a.v.state.t - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--nominal-s", type=float, default=3600.0)
    ap.add_argument("--extremes-s", type=float, default=240.0)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    p = FmuParams()
    for name, run in (("nominal", lambda w: nominal(a.nominal_s, a.seed, w)),
                      ("extremes", lambda w: extreme(1.0, a.extremes_s, a.seed, w) + extreme(0.15, a.extremes_s, a.seed, w))):
        w, w0 = Watch(), time.perf_counter()
        sim = run(w)
        print(f"\n{name}: {sim:.0f} s simulated ({time.perf_counter() - w0:.0f} s wall), {w.samples} BATTERY samples")
        print(f"  largest open-circuit residual {w.max_res:.3f} V (EPS_OCV {p.EPS_OCV:g} V + EPS_R_INT "
              f"{p.EPS_R_INT:g} ohm x |I|)")
        print(f"  largest residual / tolerance {w.max_ratio:.4f} (margin x{1.0 / max(w.max_ratio, 1e-9):.0f}): {w.at_max_ratio}")
        print(f"  current up to {w.max_i:.1f} A; V_batt {w.min_v:.2f}..{w.max_v:.2f} V; gauge SoC {w.min_soc:.1f}..{w.max_soc:.1f} %")
        print(f"  FMU detections: {', '.join(w.detections) or 'none'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
