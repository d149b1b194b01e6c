"""The reliability model of paper §V-B done as a CTMC, the coverage it requires, and what a campaign shows.

States: S0 nominal, S1 degraded (a fault detected and contained: the agent returns), S_safe (back on the
ground after the return, absorbing), S_Haz hazardous (absorbing). Rates per flight hour, Λ = λ_FC + λ_comm:

    S0 -> S1     Λ·C_monitor                       a covered fault: contract enforced, return started
    S0 -> S_Haz  Λ·(1 − C_monitor) + λ_monitor_hw  an uncovered fault, or the FMU's own undetected failure
    S1 -> S_safe 1 / t_RTB                         the return ends (exponential, mean t_RTB)
    S1 -> S_Haz  λ_safe (default λ_FC)             a second failure while degraded (no redundancy left)

P(S_Haz) is the transient solution at the end of the flight (scipy.linalg.expm of Q·T, checked against
the closed form); the hazard per flight hour is P(S_Haz)/T. The required coverage is solved from the
CTMC itself (brentq on C ∈ [0, 1]; P_Haz is affine in C): a row is *unachievable* when even C = 1
leaves P_Haz/T above the target, which happens when λ_monitor_hw + λ_safe·λ_FC·t_RTB alone exceed it
(λ_FC = 1e-3 with a 10 min return). The same model is written as a PRISM file (`prism_model`) and
model-checked by Storm (`storm_hazard`, optional: stormpy) as a cross-check.

Public API:
- `Rates(lambda_fc, c_monitor, lambda_monitor_hw, lambda_safe=None, lambda_comm=0.0, t_rtb_h=1/6)`;
  `.generator()` -> Q (state order S0, S1, S_safe, S_Haz).
- `solve_ctmc(rates, hours) -> CtmcResult`, `hazard_closed_form(rates, hours) -> float`.
- `hazard_rate(lambda_fc, c_monitor, lambda_monitor_hw)` (the paper's first-order Eq.) and
  `required_coverage(...)` (the paper's first-order solution, may exceed 1).
- `required_coverage_ctmc(rates, target, hours) -> Requirement` (value or unachievable) and
  `verdict(rates, target, hours) -> "meets" | "does not meet" | "unachievable"`.
- `sensitivity_table(...) -> list[SensitivityRow]` (paper Table VI beside ours).
- `prism_model(rates, hours) -> str`, `storm_hazard(rates, hours) -> float` (raises StormUnavailable).
- `wilson_interval`, `clopper_pearson_lower`, `clopper_pearson_upper`, `clopper_pearson_interval`, `trials_needed`.
- `campaign_coverage(paths) -> (covered, trials)` through `swarm_sitl.classify` (the campaign digest's rule).
- `assess_coverage(k, n, ...) -> CoverageAssessment`; `add_analyze_args`, `analyze_main`.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
from scipy import optimize, stats
from scipy.linalg import expm

from swarm_proto.errors import SwarmError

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
PAPER_REQUIRED = {1e-3: 0.99991, 1e-4: 0.9991, 1e-5: 0.991, 1e-6: 0.91}  # paper Table VI as printed
S0, S1, S_SAFE, S_HAZ = range(4)
STATES = ("S0 nominal", "S1 degraded", "S_safe", "S_Haz")
VerdictText = Literal["meets", "does not meet", "unachievable"]


@dataclass(frozen=True)
class Rates:
    lambda_fc: float = LAMBDA_FC
    c_monitor: float = 0.9991
    lambda_monitor_hw: float = LAMBDA_MONITOR_HW
    lambda_safe: float | None = None  # None: λ_FC (the paper: "dominated by λ_FC")
    lambda_comm: float = 0.0  # paper: a design requirement λ_comm << λ_FC; covered by C_comm like any fault
    t_rtb_h: float = T_RTB_H  # mean time in S1 (the return); inf keeps S1 for the rest of the flight

    def __post_init__(self) -> None:
        if not 0.0 <= self.c_monitor <= 1.0:
            raise ValueError(f"C_monitor must be in [0, 1], got {self.c_monitor}")
        for name in ("lambda_fc", "lambda_monitor_hw", "lambda_comm"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not self.t_rtb_h > 0.0:
            raise ValueError(f"t_RTB must be > 0 h, got {self.t_rtb_h}")

    @property
    def secondary(self) -> float:
        return self.lambda_fc if self.lambda_safe is None else self.lambda_safe

    @property
    def to_s1(self) -> float:
        return (self.lambda_fc + self.lambda_comm) * self.c_monitor

    @property
    def to_haz(self) -> float:
        return (self.lambda_fc + self.lambda_comm) * (1.0 - self.c_monitor) + self.lambda_monitor_hw

    @property
    def rtb_rate(self) -> float:
        return 0.0 if math.isinf(self.t_rtb_h) else 1.0 / self.t_rtb_h

    def generator(self) -> np.ndarray:
        """Q with rows summing to zero, state order (S0, S1, S_safe, S_Haz)."""
        q = np.zeros((4, 4))
        q[S0, S1], q[S0, S_HAZ] = self.to_s1, self.to_haz
        q[S1, S_SAFE], q[S1, S_HAZ] = self.rtb_rate, self.secondary
        np.fill_diagonal(q, -q.sum(axis=1))
        return q


@dataclass(frozen=True)
class CtmcResult:
    hours: float
    p_nominal: float
    p_degraded: float
    p_safe: float
    p_hazard: float

    @property
    def hazard_per_hour(self) -> float:
        return self.p_hazard / self.hours


def solve_ctmc(rates: Rates, hours: float = 1.0) -> CtmcResult:
    """P(T) = p0 · expm(Q T), p0 = S0 (`hazard_closed_form` gives P(S_Haz) with more relative digits)."""
    if hours <= 0:
        raise ValueError(f"flight duration must be > 0 h, got {hours}")
    p = np.array([1.0, 0.0, 0.0, 0.0]) @ expm(rates.generator() * hours)
    return CtmcResult(hours, float(p[S0]), float(p[S1]), float(p[S_SAFE]), float(p[S_HAZ]))


def hazard_closed_form(rates: Rates, hours: float = 1.0) -> float:
    """P(S_Haz at T) of the acyclic chain, with expm1 so small rates keep their digits.

    P0(t) = e^{-a t}, P1(t) = r01/(b − a)·(e^{-a t} − e^{-b t}), P_Haz(T) = r0h ∫P0 + λ_s ∫P1,
    a = r01 + r0h, b = 1/t_RTB + λ_s."""
    r01, r0h, ls = rates.to_s1, rates.to_haz, rates.secondary
    a, b, t = r01 + r0h, rates.rtb_rate + ls, hours

    def integral(rate: float) -> float:  # ∫_0^T e^{-rate·t} dt
        return t if rate == 0.0 else -math.expm1(-rate * t) / rate

    i0 = integral(a)
    if abs(b - a) > 1e-12 * max(a, b, 1e-300):
        i1 = r01 * (i0 - integral(b)) / (b - a)
    else:  # b == a: ∫ r01·t·e^{-a t} dt
        i1 = r01 * (t * t / 2.0 if a == 0.0 else (1.0 - math.exp(-a * t) * (1.0 + a * t)) / (a * a))
    return r0h * i0 + ls * i1


def hazard_rate(lambda_fc: float, c_monitor: float, lambda_monitor_hw: float = LAMBDA_MONITOR_HW) -> float:
    """λ_haz ≈ λ_FC · (1 − C_monitor) + λ_monitor_hw (paper Eq. hazard_rate, first order, S1 omitted)."""
    return lambda_fc * (1.0 - c_monitor) + lambda_monitor_hw


def required_coverage(lambda_fc: float, target: float = HAZARDOUS_TARGET, lambda_monitor_hw: float = LAMBDA_MONITOR_HW) -> float:
    """The paper's first-order requirement 1 − (target − λ_monitor_hw)/λ_FC (above 1: unachievable)."""
    return 1.0 - (target - lambda_monitor_hw) / lambda_fc


@dataclass(frozen=True)
class Requirement:
    """The smallest C_monitor with P_Haz/T ≤ target in the CTMC, or why there is none."""

    value: float | None  # None: unachievable
    hazard_at_full_coverage: float  # P_Haz/T at C = 1: the floor no monitor can go under

    @property
    def achievable(self) -> bool:
        return self.value is not None

    def text(self) -> str:
        return "unachievable" if self.value is None else f"> {fmt_c(self.value, up=True)}"


def _per_hour(rates: Rates, c: float, hours: float) -> float:
    return hazard_closed_form(replace(rates, c_monitor=c), hours) / hours


def required_coverage_ctmc(rates: Rates, target: float = HAZARDOUS_TARGET, hours: float = 1.0) -> Requirement:
    floor = _per_hour(rates, 1.0, hours)
    if floor > target:
        return Requirement(None, floor)
    if _per_hour(rates, 0.0, hours) <= target:
        return Requirement(0.0, floor)
    c = optimize.brentq(lambda x: _per_hour(rates, x, hours) - target, 0.0, 1.0, xtol=1e-15, rtol=1e-15, maxiter=200)
    return Requirement(float(c), floor)


def verdict(rates: Rates, target: float = HAZARDOUS_TARGET, hours: float = 1.0) -> VerdictText:
    """Does this coverage meet the target in the CTMC? 'unachievable' when no coverage could."""
    if _per_hour(rates, 1.0, hours) > target:
        return "unachievable"
    return "meets" if _per_hour(rates, rates.c_monitor, hours) <= target else "does not meet"


@dataclass(frozen=True)
class SensitivityRow:
    lambda_fc: float
    paper_required: float  # Table VI as printed (first order, S1 omitted)
    first_order: float  # 1 − (target − λ_hw)/λ_FC with our target and λ_hw (may exceed 1)
    implementation: str
    ours: Requirement  # from the CTMC
    hazard_at_paper: float  # P_Haz/FH in our CTMC at the paper's coverage
    verdict_at_paper: VerdictText
    note: str


def sensitivity_table(
    lambda_fcs: Sequence[float] = (1e-3, 1e-4, 1e-5, 1e-6), target: float = HAZARDOUS_TARGET,
    lambda_monitor_hw: float = LAMBDA_MONITOR_HW, hours: float = 1.0, t_rtb_h: float = T_RTB_H,
    lambda_safe: float | None = None, lambda_comm: float = 0.0,
) -> list[SensitivityRow]:  # fmt: skip
    rows = []
    for lf in lambda_fcs:
        fo = required_coverage(lf, target, lambda_monitor_hw)
        paper = PAPER_REQUIRED.get(lf, min(max(fo, 0.0), 1.0))
        rates = Rates(lf, min(max(paper, 0.0), 1.0), lambda_monitor_hw, lambda_safe, lambda_comm, t_rtb_h)
        ours = required_coverage_ctmc(rates, target, hours)
        at_paper = _per_hour(rates, rates.c_monitor, hours)
        sec = rates.secondary * lf * min(t_rtb_h, hours)  # the secondary term per hour, roughly
        if lambda_monitor_hw >= target:
            note = f"λ_monitor_hw = {lambda_monitor_hw:g}/FH alone reaches the target: no coverage meets it"
        elif not ours.achievable:
            note = (f"secondary failure during the return ≈ λ_safe·λ_FC·t_RTB = {sec:.1e}/FH"
                    f" (+ λ_hw) > target: no coverage meets it")
        else:
            note = f"secondary term ≈ {sec:.1e}/FH raises the requirement slightly"
        rows.append(SensitivityRow(lf, paper, fo, IMPLEMENTATION.get(lf, ""), ours, at_paper,
                                   verdict(rates, target, hours), note))
    return rows


# ---------------------------------------------------------------- PRISM / Storm cross-check


class StormUnavailable(SwarmError, RuntimeError):
    """stormpy cannot be imported (pip install stormpy; a wheel exists for CPython 3.11-3.13 on x86-64 Linux)."""


def prism_model(rates: Rates, hours: float = 1.0) -> str:
    """The CTMC as a PRISM model (open it in PRISM or Storm: `storm --prism FILE --prop 'P=? [F<=T "haz"]'`)."""
    r = rates

    def lit(x: float) -> str:
        return repr(float(x))

    return "\n".join([
        "// swarm-sitl analyze: the CTMC of paper §V-B with the return (S1 -> S_safe at 1/t_RTB).",
        "// Rates per flight hour; check:  P=? [ F<=T \"haz\" ]  (Storm: storm --prism FILE -pc --prop ...)",
        "ctmc",
        "",
        f"const double lambda_fc = {lit(r.lambda_fc)};",
        f"const double lambda_comm = {lit(r.lambda_comm)};",
        f"const double c_monitor = {lit(r.c_monitor)};",
        f"const double lambda_monitor_hw = {lit(r.lambda_monitor_hw)};",
        f"const double lambda_safe = {lit(r.secondary)};",
        f"const double rtb_rate = {lit(r.rtb_rate)}; // 1 / t_RTB",
        f"const double t_flight = {lit(hours)}; // flight duration, h: P=? [ F<=t_flight \"haz\" ]",
        "",
        "module agent",
        "  s : [0..3] init 0; // 0 nominal, 1 degraded (detected, returning), 2 safe (returned), 3 hazardous",
        "  [] s=0 -> (lambda_fc + lambda_comm) * c_monitor : (s'=1);",
        "  [] s=0 -> (lambda_fc + lambda_comm) * (1 - c_monitor) + lambda_monitor_hw : (s'=3);",
        "  [] s=1 -> rtb_rate : (s'=2);",
        "  [] s=1 -> lambda_safe : (s'=3);",
        "endmodule",
        "",
        'label "haz" = s=3;',
        'label "safe" = s=2;',
        "",
    ])


@contextlib.contextmanager
def _quiet_native() -> Iterator[list[str]]:
    """Storm's C++ log (Fox-Glynn warnings on the fast 1/t_RTB exit) goes to fds 1 and 2 below Python;
    keep it off the terminal and hand it back as lines."""
    captured: list[str] = []
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    saved: list[tuple[int, int]] = []
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        for fd in (1, 2):
            try:
                saved.append((fd, os.dup(fd)))
                os.dup2(tmp.fileno(), fd)
            except OSError:
                pass
        try:
            yield captured
        finally:
            for fd, old in saved:
                os.dup2(old, fd)
                os.close(old)
            tmp.seek(0)
            captured.extend(tmp.read().decode("utf-8", "replace").splitlines())


def storm_hazard(rates: Rates, hours: float = 1.0, path: str | Path | None = None) -> float:
    """P(S_Haz at T) model-checked by Storm on `prism_model(rates, hours)` (written to `path` if given)."""
    try:
        import stormpy
    except ImportError as exc:
        raise StormUnavailable(f"stormpy is not installed ({exc})") from None
    text = prism_model(rates, hours)
    with tempfile.TemporaryDirectory() as d:
        file = Path(path) if path is not None else Path(d) / "ctmc.prism"
        file.write_text(text, encoding="utf-8")
        with _quiet_native():
            prog = stormpy.parse_prism_program(str(file), prism_compatibility=True)
            props = stormpy.parse_properties(f'P=? [ F<={hours!r} "haz" ]', prog)
            model = stormpy.build_model(prog, props)
            result = stormpy.model_checking(model, props[0])
            return float(result.get_value(model.initial_states[0]))


# ---------------------------------------------------------------- measured coverage


def wilson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided Wilson score interval of a binomial proportion k/n."""
    _check_kn(k, n)
    z = float(stats.norm.ppf(1 - (1 - confidence) / 2))
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, mid - half), min(1.0, mid + half)


def _check_kn(k: int, n: int) -> None:
    if n <= 0 or not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n and n > 0, got k={k}, n={n}")


def clopper_pearson_lower(k: int, n: int, confidence: float = 0.95) -> float:
    """One-sided exact lower bound L: P(X >= k | p = L) = 1 - confidence (Beta(1-conf; k, n-k+1))."""
    _check_kn(k, n)
    return 0.0 if k == 0 else float(stats.beta.ppf(1 - confidence, k, n - k + 1))


def clopper_pearson_upper(k: int, n: int, confidence: float = 0.95) -> float:
    """One-sided exact upper bound (Beta(conf; k+1, n-k))."""
    _check_kn(k, n)
    return 1.0 if k == n else float(stats.beta.ppf(confidence, k + 1, n - k))


def clopper_pearson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided exact interval: each tail (1 - confidence)/2."""
    tail = (1.0 - confidence) / 2.0
    return clopper_pearson_lower(k, n, 1.0 - tail), clopper_pearson_upper(k, n, 1.0 - tail)


def trials_needed(required: float, confidence: float = 0.95) -> int:
    """Injections, all covered, for the one-sided exact bound to exceed `required`: required^n < 1 − conf."""
    if not 0.0 < required < 1.0:
        raise ValueError(f"required coverage must be in (0, 1), got {required}")
    return math.floor(math.log(1 - confidence) / math.log(required)) + 1


def _load(paths: Iterable[str | Path] | str | Path) -> list[Any]:
    if isinstance(paths, str | Path):
        paths = [paths]
    docs: list[Any] = []
    for p in map(Path, paths):
        if p.is_dir():
            camp = p / "campaign.json"
            files = [camp] if camp.is_file() else sorted(p.rglob("summary.json"))
        else:
            files = [p]
        docs += [json.loads(f.read_text(encoding="utf-8")) for f in files]
    return docs


def campaign_verdicts(paths: Iterable[str | Path] | str | Path) -> list[Any]:
    """Every fault of the campaign files / summary folders, classified (swarm_sitl.classify)."""
    from swarm_sitl.classify import classify_doc

    return classify_doc(_load(paths))


def campaign_coverage(paths: Iterable[str | Path] | str | Path) -> tuple[int, int]:
    """(covered, trials) by the one rule (swarm_sitl.classify): benign faults are not trials."""
    from swarm_sitl.classify import tally

    t = tally(campaign_verdicts(paths))
    return t.covered, t.trials


@dataclass(frozen=True)
class CoverageAssessment:
    covered: int
    trials: int
    confidence: float
    point: float
    wilson: tuple[float, float]
    cp_interval: tuple[float, float]
    cp_lower: float
    required: float  # first order (paper)
    meets: bool  # the exact lower bound is above the first-order requirement
    trials_for_requirement: int
    ctmc_required: Requirement | None = None
    ctmc_hazard_at_lower: float | None = None  # P_Haz/FH with C = the lower bound
    ctmc_verdict: VerdictText | None = None

    @property
    def contained(self) -> int:  # the former name
        return self.covered

    @property
    def injected(self) -> int:
        return self.trials


def assess_coverage(
    k: int, n: int, lambda_fc: float = LAMBDA_FC, target: float = HAZARDOUS_TARGET,
    lambda_monitor_hw: float = LAMBDA_MONITOR_HW, confidence: float = 0.95, rates: Rates | None = None,
    hours: float = 1.0,
) -> CoverageAssessment:  # fmt: skip
    req = required_coverage(lambda_fc, target, lambda_monitor_hw)
    lo = clopper_pearson_lower(k, n, confidence)
    trials = trials_needed(req, confidence) if 0.0 < req < 1.0 else 0
    base = rates if rates is not None else Rates(lambda_fc, 1.0, lambda_monitor_hw)
    at_lo = replace(base, c_monitor=lo)
    ctmc_req = required_coverage_ctmc(at_lo, target, hours)
    return CoverageAssessment(
        k, n, confidence, k / n, wilson_interval(k, n, confidence), clopper_pearson_interval(k, n, confidence), lo,
        req, lo > req, trials, ctmc_req, _per_hour(at_lo, lo, hours), verdict(at_lo, target, hours))


# ---------------------------------------------------------------- command line


def add_analyze_args(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p.add_argument("--lambda-fc", type=float, default=LAMBDA_FC, help="flight computer failure rate λ_FC per flight hour (default 1e-4)")
    p.add_argument("--lambda-monitor-hw", type=float, default=LAMBDA_MONITOR_HW, help="undetected FMU hardware failure rate (default 1e-8)")
    p.add_argument("--lambda-comm", type=float, default=0.0, help="communication failure rate per FH, covered like λ_FC (default 0: the paper's λ_comm << λ_FC)")
    p.add_argument("--lambda-safe", type=float, default=None, help="secondary failure rate in S1 (default λ_FC)")
    p.add_argument("--t-rtb-min", type=float, default=T_RTB_H * 60.0, help="mean return duration t_RTB, minutes (default 10)")
    p.add_argument("--target", type=float, default=HAZARDOUS_TARGET, help="Hazardous target per flight hour (default 1e-7)")
    p.add_argument("--coverage", type=float, default=None, help="C_monitor for the CTMC solution (default: the required one)")
    p.add_argument("--flight-hours", "--hours", dest="flight_hours", type=float, default=1.0,
                   help="flight duration for the transient solution (default 1 h)")
    p.add_argument("--campaign", nargs="*", default=[], metavar="PATH", help="campaign folders / campaign.json / summary.json files")
    p.add_argument("--contained", "--covered", dest="contained", type=int, default=None, help="covered faults (with --injected) instead of --campaign")
    p.add_argument("--injected", "--trials", dest="injected", type=int, default=None, help="faults that needed covering")
    p.add_argument("--confidence", type=float, default=0.95, help="confidence of the bounds (default 0.95)")
    p.add_argument("--prism", metavar="FILE", default=None, help="write the CTMC (at the shown coverage) as a PRISM model")
    p.add_argument("--storm", action="store_true", help="cross-check every CTMC number with Storm (stormpy)")
    return p


def fmt_c(c: float, up: bool = False) -> str:
    """A coverage with as many digits as its distance from 1 needs (0.9991, 0.99991, 0.999115).
    `up`: round up, so that "C > shown" stays true of a requirement."""
    if c >= 1.0 or c <= 0.0:
        return f"{c:.6g}"
    digits = max(2, -math.floor(math.log10(1.0 - c)) + 2)
    if up:
        scale = 10.0**digits
        c = min(1.0, math.ceil(c * scale - 1e-6) / scale)
    return f"{c:.{digits}f}".rstrip("0").rstrip(".")


_fmt_c = fmt_c  # the former private name


def analyze_main(args: argparse.Namespace | list[str] | None = None) -> int:
    """Print Table VI (paper beside CTMC), the CTMC solution, and (given one) a campaign's evidence."""
    if not isinstance(args, argparse.Namespace):
        args = add_analyze_args(argparse.ArgumentParser(prog="swarm-sitl analyze", description=__doc__.splitlines()[0])).parse_args(args)
    # A parser built elsewhere (the CLI) may define only some options: the rest take their defaults.
    defaults = vars(add_analyze_args(argparse.ArgumentParser()).parse_args([]))
    args = argparse.Namespace(**{**defaults, **{k: v for k, v in vars(args).items() if v is not None or k not in defaults}})
    if isinstance(args.campaign, str | Path):
        args.campaign = [args.campaign]
    out = sys.stdout
    t_rtb = args.t_rtb_min / 60.0
    hours = args.flight_hours
    base = Rates(args.lambda_fc, 1.0, args.lambda_monitor_hw, args.lambda_safe, args.lambda_comm, t_rtb)
    ls = "λ_FC" if args.lambda_safe is None else f"{args.lambda_safe:g}/FH"
    out.write(f"Required monitor coverage for P_Haz < {args.target:g}/FH over a {hours:g} h flight "
              f"(λ_monitor_hw = {args.lambda_monitor_hw:g}/FH, λ_comm = {args.lambda_comm:g}/FH, "
              f"t_RTB = {args.t_rtb_min:g} min, λ_safe = {ls})\n")
    out.write(f"{'λ_FC /FH':>9}  {'paper C >':>10}  {'CTMC C':>13}  {'P_Haz/FH at paper C':>20}  {'verdict at paper C':>18}"
              f"  paper's implementation\n")
    rows = sensitivity_table(target=args.target, lambda_monitor_hw=args.lambda_monitor_hw, hours=hours, t_rtb_h=t_rtb,
                             lambda_safe=args.lambda_safe, lambda_comm=args.lambda_comm)
    for r in rows:
        out.write(f"{r.lambda_fc:>9.0e}  {fmt_c(r.paper_required):>10}  {r.ours.text():>13}  {r.hazard_at_paper:>20.3e}  "
                  f"{r.verdict_at_paper:>18}  {r.implementation}\n")
    out.write("Notes: ")
    out.write("; ".join(f"λ_FC {r.lambda_fc:.0e}: {r.note}" for r in rows) + ".\n")
    out.write("The paper drops S1 -> S_Haz because P_secondary ≤ λ_FC·t_RTB = 1.7e-5 \"is below the Hazardous threshold\";\n"
              "that compares a probability per return with a rate per hour (1.7e-5 > 1e-7). Per flight hour the term is\n"
              "λ_FC·C·λ_safe·t_RTB: negligible at λ_FC ≤ 1e-4, but at λ_FC = 1e-3 it is 1.7e-7/FH by itself.\n")
    if args.storm:
        _storm_rows(out, rows, base, hours)
    fo_req = required_coverage(args.lambda_fc, args.target, args.lambda_monitor_hw)
    ctmc_req = required_coverage_ctmc(base, args.target, hours)
    if args.coverage is not None:
        c = args.coverage
    elif ctmc_req.value is not None:
        c = ctmc_req.value
    else:
        c = 1.0
    rates = replace(base, c_monitor=min(max(c, 0.0), 1.0))
    res = solve_ctmc(rates, hours)
    first = hazard_rate(args.lambda_fc + args.lambda_comm, rates.c_monitor, args.lambda_monitor_hw)
    out.write(f"\nCTMC, λ_FC = {args.lambda_fc:g}/FH, C_monitor = {fmt_c(rates.c_monitor)}, {hours:g} h: "
              f"P(S0) = {res.p_nominal:.9f}, P(S1) = {res.p_degraded:.3e}, P(S_safe) = {res.p_safe:.3e}, "
              f"P(S_Haz) = {res.p_hazard:.4e} ({res.hazard_per_hour:.4e}/FH; first order {first:.4e}/FH): "
              f"{verdict(rates, args.target, hours)}\n")
    out.write(f"Required C_monitor at λ_FC = {args.lambda_fc:g}/FH: CTMC {ctmc_req.text()}"
              f"{'' if ctmc_req.achievable else f' (P_Haz/FH ≥ {ctmc_req.hazard_at_full_coverage:.3e} even at C = 1)'}; "
              f"paper's first order {'> ' + fmt_c(fo_req) if fo_req < 1.0 else 'unachievable (λ_monitor_hw ≥ target)'}\n")
    if args.prism:
        Path(args.prism).write_text(prism_model(rates, hours), encoding="utf-8")
        out.write(f"PRISM model written to {args.prism}  (storm --prism {args.prism} --prop 'P=? [F<={hours:g} \"haz\"]')\n")
    k, n = args.contained, args.injected
    verdicts = None
    if args.campaign:
        from swarm_sitl.classify import tally

        verdicts = campaign_verdicts(args.campaign)
        t = tally(verdicts)
        k, n = t.covered, t.trials
        out.write(f"\nCampaign: {t.injected} injections: {t.covered} covered, {t.late} late, {t.hazardous} hazardous, "
                  f"{t.benign} benign (undetected, harmless: not trials)\n")
    if k is None or n is None:
        return 0
    if n == 0:
        out.write("\nThe campaign has no fault that needed covering: nothing to assess.\n")
        return 1
    a = assess_coverage(k, n, args.lambda_fc, args.target, args.lambda_monitor_hw, args.confidence, base, hours)
    out.write(f"\nMeasured coverage: {a.covered}/{a.trials} covered = {a.point:.5f}; "
              f"Clopper-Pearson {a.confidence:.0%} [{a.cp_interval[0]:.5f}, {a.cp_interval[1]:.5f}], "
              f"one-sided lower bound {a.cp_lower:.5f}; Wilson [{a.wilson[0]:.5f}, {a.wilson[1]:.5f}]\n")
    verdict_fo = "MEETS" if a.meets else "does NOT meet"
    out.write(f"The lower bound {verdict_fo} the paper's first-order C_monitor > {fmt_c(a.required)} for λ_FC = {args.lambda_fc:g}/FH")
    out.write(f" (showing it needs ≥ {a.trials_for_requirement} injections, all covered).\n" if a.trials_for_requirement else ".\n")
    assert a.ctmc_required is not None and a.ctmc_hazard_at_lower is not None
    says = {"meets": "SUPPORTS", "does not meet": "does NOT support", "unachievable": "cannot support"}[a.ctmc_verdict or "does not meet"]
    out.write(f"In the CTMC, C_monitor = {a.cp_lower:.5f} (the lower bound) gives P_Haz = {a.ctmc_hazard_at_lower:.3e}/FH: "
              f"the evidence {says} {args.target:g}/FH (CTMC requirement {a.ctmc_required.text()}).\n")
    fc = _lambda_fc_counts(args.campaign) if args.campaign else None
    if fc is not None and fc[1] > 0:
        f = assess_coverage(fc[0], fc[1], args.lambda_fc, args.target, args.lambda_monitor_hw, args.confidence, base, hours)
        says = {"meets": "SUPPORTS", "does not meet": "does NOT support", "unachievable": "cannot support"}[f.ctmc_verdict or "does not meet"]
        out.write(f"The flight-computer classes alone (what λ_FC stands for): {fc[0]}/{fc[1]} covered, lower bound "
                  f"{f.cp_lower:.5f}: P_Haz = {f.ctmc_hazard_at_lower:.3e}/FH, the evidence {says} {args.target:g}/FH.\n")
    return 0


def _lambda_fc_counts(paths: Iterable[str | Path] | str | Path) -> tuple[int, int] | None:
    """(covered, trials) of a harness campaign's λ_FC classes (campaign.json `coverage_lambda_fc`), if any."""
    k = n = 0
    found = False
    for doc in _load(paths):
        row = doc.get("coverage_lambda_fc", {}).get("overall") if isinstance(doc, dict) else None
        if isinstance(row, dict):
            found = True
            k += int(row.get("covered", 0))
            n += int(row.get("trials", 0))
    return (k, n) if found else None


def _storm_rows(out: Any, rows: list[SensitivityRow], base: Rates, hours: float) -> None:
    try:
        for r in rows:
            rates = replace(base, lambda_fc=r.lambda_fc, c_monitor=min(max(r.paper_required, 0.0), 1.0))
            ours = hazard_closed_form(rates, hours)
            storm = storm_hazard(rates, hours)
            out.write(f"Storm cross-check λ_FC {r.lambda_fc:.0e}: P_Haz = {storm:.12e} vs CTMC {ours:.12e} "
                      f"(relative difference {abs(storm - ours) / ours:.1e})\n")
    except StormUnavailable as exc:
        out.write(f"Storm cross-check skipped: {exc}\n")


if __name__ == "__main__":
    raise SystemExit(analyze_main())
