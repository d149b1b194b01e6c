"""`swarm-sitl campaign`: many lockstep runs with randomised faults; the monitor's measured coverage.

Each run flies the base scenario with its own faults replaced by one drawn fault: a random agent, kind
(from `--kinds`), onset while the swarm is searching, and a magnitude from the kind's range below. A
fault counts as *covered* when the FMU detected it and the vehicle stayed contained (summary.json
`faults[].contained`), the event whose rate the paper's C_monitor stands for (§V-B). The campaign
prints per-kind coverage with Wilson 95 % bounds and detection latencies, and writes `campaign.json`
(every run's summary) that `swarm-sitl analyze --campaign` checks against the required coverage.

Draws come from `random.Random(seed)`, so a campaign is repeatable. The campaign folder is fresh (an
existing one that is not empty gets -2, -3, ...). SIGINT/SIGTERM end the campaign after the run in
progress is stopped (its folder says `"complete": false`); campaign.json then holds the runs that
finished, with `"complete": false` and the reason.
"""

from __future__ import annotations

import argparse
import json
import random
from dataclasses import replace
from typing import Any

import numpy as np

from swarm_sitl.runfolder import RunFolder
from swarm_sitl.runner import StopSignals, run_lockstep, scenario_from_args
from swarm_sitl.scenario import FaultSpec, Scenario

# kind -> (instance range, magnitude range). Magnitudes are the ones each model defines (sim_bridge.api).
FAULT_DRAWS: dict[str, tuple[tuple[int, int], tuple[float, float]]] = {
    "motor_efficiency": ((1, 6), (0.3, 0.6)),  # thrust loss of one motor
    "gnss_degrade": ((0, 0), (6.0, 15.0)),  # HDOP reached
    "battery_sag": ((0, 0), (0.8, 1.0)),
    "radio_loss": ((0, 0), (1.0, 1.0)),
}
MAX_RUNS = 100_000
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
    if not 1 <= runs <= MAX_RUNS:
        raise CampaignError(f"--runs {runs}: expected 1..{MAX_RUNS}")
    rng = random.Random(base.seed)
    plans = []
    for r in range(runs):
        f = draw_fault(rng, base, kinds)
        plans.append(replace(base, name=f"{base.name}-c{r:03d}", seed=base.seed + r, faults=(f,),
                             duration_s=min(base.duration_s, f.t_s + AFTER_FAULT_S)))
    return plans


def digest(docs: list[dict[str, Any]], rates: dict[str, float] | None = None,
           confidence: float = 0.95) -> dict[str, Any]:
    """Per fault class (or kind) and overall: the one rule's tally (swarm_sitl.classify), Clopper-Pearson
    one-sided lower bound and two-sided interval, detection latency percentiles; `rates` (class ->
    relative rate) adds the rate-weighted overall C_monitor."""
    from swarm_sitl.analyze import clopper_pearson_interval, clopper_pearson_lower
    from swarm_sitl.classify import classify, fault_records, tally

    by_key: dict[str, list[tuple[dict[str, Any], Any]]] = {}
    for rec, sep in fault_records(docs):
        key = str(rec.get("class") or rec.get("kind"))
        by_key.setdefault(key, []).append((rec, classify(rec, sep)))
    out: dict[str, Any] = {}

    def row(items: list[tuple[dict[str, Any], Any]]) -> dict[str, Any]:
        t = tally(v for _, v in items)
        lat = sorted(1000.0 * v.latency_s for _, v in items if v.latency_s is not None)
        r: dict[str, Any] = t.as_dict()
        if t.trials:
            lo, hi = clopper_pearson_interval(t.covered, t.trials, confidence)
            r.update(coverage=round(t.covered / t.trials, 6), cp_lower=round(clopper_pearson_lower(t.covered, t.trials, confidence), 6),
                     cp_interval=[round(lo, 6), round(hi, 6)])
        else:
            r.update(coverage=None, cp_lower=None, cp_interval=None)
        r.update({f"detect_ms_p{q}": round(float(np.percentile(lat, q)), 1) if lat else None for q in (50, 90, 99)})
        r["detect_ms_max"] = round(lat[-1], 1) if lat else None
        return r

    for key, items in sorted(by_key.items()):
        out[key] = row(items)
    overall = row([x for items in by_key.values() for x in items])
    if rates:
        # Weight each class by its rate times the share of its injections that needed covering, so a
        # class whose faults are mostly benign weighs by the part that mattered.
        w = {k: rates.get(k, 0.0) * (r["trials"] / r["injected"]) for k, r in out.items() if r["injected"]}
        total = sum(v for k, v in w.items() if out[k]["trials"])
        if total > 0:
            overall["rate_weighted"] = round(sum(w[k] * out[k]["coverage"] for k in w if out[k]["trials"]) / total, 6)
    return {"classes": out, "overall": overall, "confidence": confidence}


def campaign_main(a: argparse.Namespace) -> int:
    base = scenario_from_args(a)
    kinds = [k.strip() for k in a.kinds.split(",") if k.strip()]
    plans = plan_runs(base, a.runs, kinds)
    root = RunFolder.create(a.out or f"runs/campaign-{base.name}-seed{base.seed}", base.name).path
    summaries: list[dict[str, Any]] = []
    reason: str | None = None
    with StopSignals() as stop:
        for k, sc in enumerate(plans):
            # No SMI capture: at ~40 kB per agent per simulated second it would dominate a campaign's disk use.
            s = run_lockstep(sc, out=root / sc.name, keys_dir=a.keys, report=False, capture=False, stop=stop)
            if not s["complete"]:
                reason = s["reason"]
                print(f"[{k + 1}/{len(plans)}] {reason}: campaign stopped, {len(summaries)} runs finished", flush=True)
                break
            f = s["faults"][0]
            det = "-" if f["detected_s"] is None else f"{1000 * (f['detected_s'] - f['onset_s']):.0f} ms"
            print(f"[{k + 1}/{len(plans)}] {f['kind']} agent {f['agent']} at {f['onset_s']:.1f} s: detect {det}, "
                  f"contained {f['contained']}", flush=True)
            summaries.append(s)
    table = digest(summaries)
    (root / "campaign.json").write_text(json.dumps({"runs": summaries, "coverage": table, "complete": reason is None,
                                                    "reason": reason}, indent=1))
    print_table(table)
    print(f"\ncampaign.json: {root / 'campaign.json'}  (check it: swarm-sitl analyze --campaign {root})")
    return stop.exit_code if reason is not None and stop.signum else 0


def print_table(table: dict[str, Any]) -> None:
    conf = table["confidence"]
    print(f"\n{'class':22} {'covered':>11} {'late':>5} {'haz':>5} {'benign':>6} {'CP lower':>9} "
          f"{'CP ' + format(conf, '.0%') + ' two-sided':>20} {'detect p50':>10} {'p99':>8}")
    for key, row in [*table["classes"].items(), ("overall", table["overall"])]:
        cp = "-" if row["cp_interval"] is None else f"[{row['cp_interval'][0]:.4f}, {row['cp_interval'][1]:.4f}]"
        lo = "-" if row["cp_lower"] is None else f"{row['cp_lower']:.5f}"
        p50 = "-" if row["detect_ms_p50"] is None else f"{row['detect_ms_p50']:.0f} ms"
        p99 = "-" if row["detect_ms_p99"] is None else f"{row['detect_ms_p99']:.0f} ms"
        print(f"{key:22} {row['covered']:>5}/{row['trials']:<5} {row['late']:>5} {row['hazardous']:>5} {row['benign']:>6} "
              f"{lo:>9} {cp:>20} {p50:>10} {p99:>8}")
    if "rate_weighted" in table["overall"]:
        print(f"rate-weighted overall C_monitor (point): {table['overall']['rate_weighted']:.5f}")
