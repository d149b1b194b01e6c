"""The reliability model of paper §V-B: a three-state CTMC, the required monitor coverage, and a check of
a campaign's measured coverage against it.

States: S0 nominal, S1 degraded/safe (fault detected and contained), S_Haz hazardous (uncontrolled).
Rates per flight hour: S0 -> S1 at λ_FC·C_monitor, S0 -> S_Haz at λ_FC·(1 − C_monitor) + λ_monitor_hw,
S1 -> S_Haz at λ_safe (the secondary failure during the RTB, omitted by the paper's bound).

Public API:
- `Rates(lambda_fc=1e-4, c_monitor=0.9991, lambda_monitor_hw=1e-8, lambda_safe=None)`; `.generator()` -> Q.
- `solve_ctmc(rates, hours) -> CtmcResult` (state probabilities after `hours` by scipy's expm, and the
  mean hazard rate P_Haz/hours).
- `hazard_rate(lambda_fc, c_monitor, lambda_monitor_hw=1e-8) -> float`: the paper's Eq. (first order).
- `required_coverage(lambda_fc, target=1e-7, lambda_monitor_hw=1e-8) -> float`: C_monitor > this.
- `sensitivity_table(lambda_fcs=(1e-3, 1e-4, 1e-5, 1e-6), ...) -> list[SensitivityRow]` (paper Table VI).
- `wilson_interval(k, n, confidence=0.95)`, `clopper_pearson_lower(k, n, confidence=0.95)`.
- `campaign_coverage(paths) -> (contained, injected)` from summary.json files or folders holding them.
- `assess_coverage(k, n, lambda_fc=1e-4, ...) -> CoverageAssessment` (does the lower bound meet the need?).
- `trials_needed(required, confidence=0.95) -> int` (fault injections with none uncontained).
- `add_analyze_args(parser)`, `analyze_main(args: argparse.Namespace | list[str] | None = None) -> int`.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import stats
from scipy.linalg import expm

HAZARDOUS_TARGET = 1e-7  # per flight hour, H-02 (paper §V-B)
LAMBDA_FC = 1e-4
LAMBDA_MONITOR_HW = 1e-8
T_RTB_H = 1.0 / 6.0  # the paper's bound on the exposure in S1: a 10 min RTB
IMPLEMENTATION = {  # paper Table VI, "Achievable Implementation"
    1e-3: "DAL A CMD/MON architecture",
    1e-4: "DAL B CMD/MON architecture",
    1e-5: "DAL C architecture (e.g. lockstep strategy for detecting random faults)",
    1e-6: "Software monitor sufficient",
}


@dataclass(frozen=True)
class Rates:
    lambda_fc: float = LAMBDA_FC
    c_monitor: float = 0.9991
    lambda_monitor_hw: float = LAMBDA_MONITOR_HW
    lambda_safe: float | None = None  # None: λ_FC (the paper: "dominated by λ_FC")

    def generator(self) -> np.ndarray:
        """Q with rows summing to zero, state order (S0, S1, S_Haz)."""
        if not 0.0 <= self.c_monitor <= 1.0:
            raise ValueError(f"C_monitor must be in [0, 1], got {self.c_monitor}")
        ls = self.lambda_fc if self.lambda_safe is None else self.lambda_safe
        to_safe = self.lambda_fc * self.c_monitor
        to_haz = self.lambda_fc * (1.0 - self.c_monitor) + self.lambda_monitor_hw
        return np.array([[-(to_safe + to_haz), to_safe, to_haz], [0.0, -ls, ls], [0.0, 0.0, 0.0]])


@dataclass(frozen=True)
class CtmcResult:
    hours: float
    p_nominal: float
    p_safe: float
    p_hazard: float

    @property
    def hazard_per_hour(self) -> float:
        return self.p_hazard / self.hours


def solve_ctmc(rates: Rates, hours: float = 1.0) -> CtmcResult:
    """P(t) = p0 · expm(Q t) with p0 = S0."""
    if hours <= 0:
        raise ValueError(f"flight duration must be > 0 h, got {hours}")
    p = np.array([1.0, 0.0, 0.0]) @ expm(rates.generator() * hours)
    return CtmcResult(hours, float(p[0]), float(p[1]), float(p[2]))


def hazard_rate(lambda_fc: float, c_monitor: float, lambda_monitor_hw: float = LAMBDA_MONITOR_HW) -> float:
    """λ_haz ≈ λ_FC · (1 − C_monitor) + λ_monitor_hw (paper Eq. hazard_rate)."""
    return lambda_fc * (1.0 - c_monitor) + lambda_monitor_hw


def required_coverage(lambda_fc: float, target: float = HAZARDOUS_TARGET, lambda_monitor_hw: float = LAMBDA_MONITOR_HW) -> float:
    """Smallest C_monitor with λ_haz < target; above 1 means no coverage can meet it (λ_monitor_hw too high)."""
    return 1.0 - (target - lambda_monitor_hw) / lambda_fc


@dataclass(frozen=True)
class SensitivityRow:
    lambda_fc: float
    required: float
    implementation: str
    ctmc_hazard_at_required: float  # P_Haz per hour from the CTMC at exactly the required coverage


def sensitivity_table(
    lambda_fcs: Sequence[float] = (1e-3, 1e-4, 1e-5, 1e-6), target: float = HAZARDOUS_TARGET,
    lambda_monitor_hw: float = LAMBDA_MONITOR_HW, hours: float = 1.0,
) -> list[SensitivityRow]:  # fmt: skip
    rows = []
    for lf in lambda_fcs:
        c = required_coverage(lf, target, lambda_monitor_hw)
        res = solve_ctmc(Rates(lf, min(max(c, 0.0), 1.0), lambda_monitor_hw, lambda_safe=0.0), hours)
        rows.append(SensitivityRow(lf, c, IMPLEMENTATION.get(lf, ""), res.hazard_per_hour))
    return rows


# ---------------------------------------------------------------- measured coverage


def wilson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided Wilson score interval of a binomial proportion k/n."""
    if n <= 0 or not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n and n > 0, got k={k}, n={n}")
    z = float(stats.norm.ppf(1 - (1 - confidence) / 2))
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, mid - half), min(1.0, mid + half)


def clopper_pearson_lower(k: int, n: int, confidence: float = 0.95) -> float:
    """One-sided exact lower bound: P(coverage >= bound) = confidence."""
    if n <= 0 or not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n and n > 0, got k={k}, n={n}")
    return 0.0 if k == 0 else float(stats.beta.ppf(1 - confidence, k, n - k + 1))


def trials_needed(required: float, confidence: float = 0.95) -> int:
    """Injections, all contained, for the one-sided exact bound to exceed `required`: required^n < 1 − conf."""
    if not 0.0 < required < 1.0:
        raise ValueError(f"required coverage must be in (0, 1), got {required}")
    return math.floor(math.log(1 - confidence) / math.log(required)) + 1


def _faults_of(doc: object) -> list[dict[str, object]]:
    """Faults of a summary, of a campaign file ({"runs": [...]} / {"summaries": [...]}) or of a list of them."""
    if isinstance(doc, list):
        return [f for d in doc for f in _faults_of(d)]
    if not isinstance(doc, dict):
        return []
    if isinstance(doc.get("faults"), list):
        return [f for f in doc["faults"] if isinstance(f, dict)]
    for key in ("runs", "summaries"):
        if isinstance(doc.get(key), list):
            return [f for r in doc[key] for f in _faults_of(r.get("summary", r) if isinstance(r, dict) else r)]
    return []


def campaign_coverage(paths: Iterable[str | Path] | str | Path) -> tuple[int, int]:
    """(contained, injected) over the faults of summary.json files (folders searched) or campaign JSON files."""
    if isinstance(paths, str | Path):
        paths = [paths]
    files: list[Path] = []
    for p in map(Path, paths):
        files += sorted(p.rglob("summary.json")) if p.is_dir() else [p]
    faults = [f for file in files for f in _faults_of(json.loads(file.read_text(encoding="utf-8")))]
    return sum(1 for f in faults if f.get("contained") is True), len(faults)


@dataclass(frozen=True)
class CoverageAssessment:
    contained: int
    injected: int
    confidence: float
    point: float
    wilson: tuple[float, float]
    cp_lower: float
    required: float
    meets: bool  # the exact lower bound is above the requirement
    trials_for_requirement: int


def assess_coverage(
    k: int, n: int, lambda_fc: float = LAMBDA_FC, target: float = HAZARDOUS_TARGET,
    lambda_monitor_hw: float = LAMBDA_MONITOR_HW, confidence: float = 0.95,
) -> CoverageAssessment:  # fmt: skip
    req = required_coverage(lambda_fc, target, lambda_monitor_hw)
    lo = clopper_pearson_lower(k, n, confidence)
    trials = trials_needed(req, confidence) if 0.0 < req < 1.0 else 0
    return CoverageAssessment(k, n, confidence, k / n, wilson_interval(k, n, confidence), lo, req, lo > req, trials)


# ---------------------------------------------------------------- command line


def add_analyze_args(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p.add_argument("--lambda-fc", type=float, default=LAMBDA_FC, help="flight computer failure rate λ_FC per flight hour (default 1e-4)")
    p.add_argument("--lambda-monitor-hw", type=float, default=LAMBDA_MONITOR_HW, help="undetected FMU hardware failure rate (default 1e-8)")
    p.add_argument("--target", type=float, default=HAZARDOUS_TARGET, help="Hazardous target per flight hour (default 1e-7)")
    p.add_argument("--coverage", type=float, default=None, help="C_monitor for the CTMC solution (default: the required one)")
    p.add_argument("--flight-hours", "--hours", dest="flight_hours", type=float, default=1.0,
                   help="flight duration for the CTMC solution (default 1 h)")
    p.add_argument("--lambda-safe", type=float, default=None, help="secondary failure rate from S1 (default λ_FC)")
    p.add_argument("--campaign", nargs="*", default=[], metavar="PATH", help="summary.json files or folders of a campaign")
    p.add_argument("--contained", type=int, default=None, help="contained faults (with --injected) instead of --campaign")
    p.add_argument("--injected", type=int, default=None, help="injected faults")
    p.add_argument("--confidence", type=float, default=0.95, help="confidence of the bounds (default 0.95)")
    return p


def _fmt_c(c: float) -> str:
    # Show the coverage with as many digits as its distance from 1 needs (0.9991, 0.99991).
    if c >= 1.0 or c <= 0.0:
        return f"{c:.6g}"
    digits = max(2, -math.floor(math.log10(1.0 - c)) + 1)
    return f"{c:.{digits}f}".rstrip("0").rstrip(".")


def analyze_main(args: argparse.Namespace | list[str] | None = None) -> int:
    """Print the sensitivity table, the CTMC solution, and (given one) a campaign's coverage check."""
    if not isinstance(args, argparse.Namespace):
        args = add_analyze_args(argparse.ArgumentParser(prog="swarm-sitl analyze", description=__doc__.splitlines()[0])).parse_args(args)
    # A parser built elsewhere (the CLI) may define only some options: the rest take their defaults.
    defaults = vars(add_analyze_args(argparse.ArgumentParser()).parse_args([]))
    args = argparse.Namespace(**{**defaults, **{k: v for k, v in vars(args).items() if v is not None or k not in defaults}})
    if isinstance(args.campaign, str | Path):
        args.campaign = [args.campaign]
    out = sys.stdout
    out.write(f"Required monitor coverage for λ_haz < {args.target:g}/FH (λ_monitor_hw = {args.lambda_monitor_hw:g}/FH), paper Table VI\n")
    out.write(f"{'λ_FC /FH':>10}  {'C_monitor >':>12}  {'CTMC P_Haz/FH (λ_safe=0)':>24}  implementation\n")
    for r in sensitivity_table(target=args.target, lambda_monitor_hw=args.lambda_monitor_hw):
        out.write(f"{r.lambda_fc:>10.0e}  {_fmt_c(r.required):>12}  {r.ctmc_hazard_at_required:>24.3e}  {r.implementation}\n")
    req = required_coverage(args.lambda_fc, args.target, args.lambda_monitor_hw)
    c = req if args.coverage is None else args.coverage
    res = solve_ctmc(Rates(args.lambda_fc, min(max(c, 0.0), 1.0), args.lambda_monitor_hw, args.lambda_safe), args.flight_hours)
    out.write(f"\nCTMC, λ_FC = {args.lambda_fc:g}/FH, C_monitor = {_fmt_c(c)}, {args.flight_hours:g} h: "
              f"P(S0) = {res.p_nominal:.9f}, P(S1) = {res.p_safe:.3e}, P(S_Haz) = {res.p_hazard:.3e} "
              f"({res.hazard_per_hour:.3e}/FH; first order {hazard_rate(args.lambda_fc, c, args.lambda_monitor_hw):.3e}/FH)\n")
    out.write(f"Secondary failure during a {T_RTB_H * 60:.0f} min RTB: ≤ λ_FC·t_RTB = {args.lambda_fc * T_RTB_H:.2e}\n")
    k, n = args.contained, args.injected
    if args.campaign:
        k, n = campaign_coverage(args.campaign)
    if k is None or n is None:
        return 0
    if n == 0:
        out.write("\nThe campaign injected no faults: nothing to assess.\n")
        return 1
    a = assess_coverage(k, n, args.lambda_fc, args.target, args.lambda_monitor_hw, args.confidence)
    out.write(f"\nMeasured coverage: {a.contained}/{a.injected} contained = {a.point:.4f}; "
              f"Wilson {a.confidence:.0%} [{a.wilson[0]:.4f}, {a.wilson[1]:.4f}]; "
              f"Clopper-Pearson {a.confidence:.0%} lower bound {a.cp_lower:.5f}\n")
    verdict = "MEETS" if a.meets else "does NOT meet"
    out.write(f"The lower bound {verdict} the required C_monitor > {_fmt_c(a.required)} for λ_FC = {args.lambda_fc:g}/FH")
    out.write(f" (showing it needs ≥ {a.trials_for_requirement} injections, all contained).\n" if a.trials_for_requirement else ".\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(analyze_main())
