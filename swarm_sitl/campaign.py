"""`swarm-sitl campaign`: many lockstep runs with randomised faults; the monitor's measured coverage.

Each run flies the base scenario with its own faults replaced by one drawn fault: a random agent, kind
(from `--kinds`), onset while the swarm is searching, and a magnitude from the kind's range below. A
fault counts as *covered* when the FMU detected it and the vehicle stayed contained (summary.json
`faults[].contained`), the event whose rate the paper's C_monitor stands for (§V-B). The campaign
prints per-kind coverage with Wilson 95 % bounds and detection latencies, and writes `campaign.json`
(every run's summary) that `swarm-sitl analyze --campaign` checks against the required coverage.

Draws come from `random.Random(seed)`, so a campaign is repeatable.
"""

from __future__ import annotations

import argparse
import json
import random
import statistics
from dataclasses import replace
from pathlib import Path
from typing import Any

from swarm_sitl.runner import run_lockstep, scenario_from_args
from swarm_sitl.scenario import FaultSpec, Scenario

# kind -> (instance range, magnitude range). Magnitudes are the ones each model defines (sim_bridge.api).
FAULT_DRAWS: dict[str, tuple[tuple[int, int], tuple[float, float]]] = {
    "motor_efficiency": ((1, 6), (0.3, 0.6)),  # thrust loss of one motor
    "gnss_degrade": ((0, 0), (6.0, 15.0)),  # HDOP reached
    "battery_sag": ((0, 0), (0.8, 1.0)),
    "radio_loss": ((0, 0), (1.0, 1.0)),
}
SEARCH_START_S = 30.0  # agents are searching by then in the built-in scenarios
AFTER_FAULT_S = 20.0  # each run ends this long after its fault


class CampaignError(ValueError):
    pass


def draw_fault(rng: random.Random, sc: Scenario, kinds: list[str]) -> FaultSpec:
    kind = rng.choice(kinds)
    (i0, i1), (m0, m1) = FAULT_DRAWS[kind]
    latest = max(SEARCH_START_S, sc.duration_s - AFTER_FAULT_S)
    return FaultSpec(t_s=round(rng.uniform(SEARCH_START_S, latest), 3), agent=rng.randrange(sc.agents.count),
                     kind=kind, instance=rng.randint(i0, i1), magnitude=round(rng.uniform(m0, m1), 3))


def plan_runs(base: Scenario, runs: int, kinds: list[str]) -> list[Scenario]:
    unknown = [k for k in kinds if k not in FAULT_DRAWS]
    if unknown:
        raise CampaignError(f"--kinds: unknown {', '.join(unknown)} (choose from {', '.join(FAULT_DRAWS)})")
    if runs < 1:
        raise CampaignError("--runs must be at least 1")
    rng = random.Random(base.seed)
    plans = []
    for r in range(runs):
        f = draw_fault(rng, base, kinds)
        plans.append(replace(base, name=f"{base.name}-c{r:03d}", seed=base.seed + r, faults=(f,),
                             duration_s=min(base.duration_s, f.t_s + AFTER_FAULT_S)))
    return plans


def wilson(k: int, n: int) -> tuple[float, float]:
    from swarm_sitl.analyze import wilson_interval

    return wilson_interval(k, n, 0.95)


def digest(summaries: list[dict[str, Any]]) -> dict[str, Any]:
    by_kind: dict[str, list[dict[str, Any]]] = {}
    for s in summaries:
        for f in s["faults"]:
            by_kind.setdefault(f["kind"], []).append(f)
    out: dict[str, Any] = {}
    for kind, faults in sorted(by_kind.items()):
        covered = [f for f in faults if f["detected_s"] is not None and f["contained"]]
        lat = [1000 * (f["detected_s"] - f["onset_s"]) for f in faults if f["detected_s"] is not None]
        lo, hi = wilson(len(covered), len(faults))
        out[kind] = {"injected": len(faults), "covered": len(covered), "wilson95": [round(lo, 4), round(hi, 4)],
                     "detect_ms_p50": round(statistics.median(lat), 1) if lat else None,
                     "detect_ms_max": round(max(lat), 1) if lat else None}
    return out


def campaign_main(a: argparse.Namespace) -> int:
    base = scenario_from_args(a)
    kinds = [k.strip() for k in a.kinds.split(",") if k.strip()]
    plans = plan_runs(base, a.runs, kinds)
    root = Path(a.out or f"runs/campaign-{base.name}-seed{base.seed}")
    root.mkdir(parents=True, exist_ok=True)
    summaries = []
    for k, sc in enumerate(plans):
        # No SMI capture: at ~40 kB per agent per simulated second it would dominate a campaign's disk use.
        s = run_lockstep(sc, out=root / sc.name, keys_dir=a.keys, report=False, capture=False)
        f = s["faults"][0]
        det = "-" if f["detected_s"] is None else f"{1000 * (f['detected_s'] - f['onset_s']):.0f} ms"
        print(f"[{k + 1}/{len(plans)}] {f['kind']} agent {f['agent']} at {f['onset_s']:.1f} s: detect {det}, "
              f"contained {f['contained']}", flush=True)
        summaries.append(s)
    table = digest(summaries)
    (root / "campaign.json").write_text(json.dumps({"runs": summaries, "coverage": table}, indent=1))
    print(f"\n{'kind':18} {'covered':>9} {'Wilson 95%':>18} {'detect p50':>11} {'max':>8}")
    for kind, row in table.items():
        lo, hi = row["wilson95"]
        p50 = "-" if row["detect_ms_p50"] is None else f"{row['detect_ms_p50']:.0f} ms"
        mx = "-" if row["detect_ms_max"] is None else f"{row['detect_ms_max']:.0f} ms"
        print(f"{kind:18} {row['covered']:>4}/{row['injected']:<4} [{lo:.3f}, {hi:.3f}]{'':>2} {p50:>11} {mx:>8}")
    print(f"\ncampaign.json: {root / 'campaign.json'}  (check it: swarm-sitl analyze --campaign {root})")
    return 0
