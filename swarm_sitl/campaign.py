"""`swarm-sitl campaign`: fault-injection campaigns that measure the monitor's coverage C_monitor.

Two worlds:

- `--world harness` (default): ONE agent per run (swarm_sitl.harness: vehicle, SMI, FMU, gateway and a
  scripted companion, in lockstep, a short window around the fault), drawn from the fault model
  (swarm_sitl.faultmodel, `--faults FILE`, default scenarios/faults/default.toml): class by rate,
  magnitude by distribution, onset and agent state, each run from its own seed
  (`faultmodel.run_seed(--seed, index)`), so a run is the same bit for bit wherever it runs.
- `--world swarm`: the whole scenario per run with one drawn fault (FAULT_DRAWS below), for
  reallocation evidence; each run is a run folder under the campaign folder (replay: `swarm-sitl sim
  --scenario <folder>/<run>/scenario.toml`). Its folder is fresh (an existing non-empty one gets -2,
  -3, ...); SIGINT/SIGTERM stop it after the run in progress (`"complete": false`).

Execution: all cores by default (a process pool, `--workers N`; 1 = in this process), or a Dask
cluster (`--cluster tcp://HOST:8786`, or `--cluster local[:N]` for a LocalCluster here). A progress
bar with ETA. A harness campaign is resumable: every finished run is appended to `results.jsonl` at
once; an interrupted campaign rerun with the same folder, seed and fault model runs only what is
missing (and `--runs` may grow). Every run is classified by the one rule (swarm_sitl.classify); the
campaign prints per class and overall Clopper-Pearson bounds, latency percentiles, the rate-weighted
C_monitor, and a replay command for every hazardous or late case; `campaign.json` is what
`swarm-sitl analyze --campaign DIR` reads.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from swarm_proto.errors import UserError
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


class CampaignError(UserError, ValueError):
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
        live = [k for k in w if out[k]["trials"]]
        total = sum(w[k] for k in live)
        if total > 0:
            overall["rate_weighted"] = round(sum(w[k] * out[k]["coverage"] for k in live) / total, 6)
            # A conservative bound on the weighted sum: every class's one-sided bound at 1 - (1-conf)/K
            # (Bonferroni: all K hold together with probability >= conf), weighted the same way.
            conf_k = 1.0 - (1.0 - confidence) / len(live)
            overall["rate_weighted_lower"] = round(sum(
                w[k] * clopper_pearson_lower(out[k]["covered"], out[k]["trials"], conf_k) for k in live) / total, 6)
    return {"classes": out, "overall": overall, "confidence": confidence}




# ---------------------------------------------------------------- execution engines

ResultFn = Callable[[int, dict[str, Any]], None]


def _term_as_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides; workers finish their run


def _swarm_job(args: tuple[Scenario, str, str]) -> dict[str, Any]:
    sc, out, keys = args
    return run_lockstep(sc, out=out, keys_dir=keys, report=False, capture=False)


def default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def run_jobs(fn: Callable[[Any], dict[str, Any]], jobs: Sequence[tuple[int, Any]], on_result: ResultFn,
             workers: int | None = None, cluster: str | None = None) -> str:
    """Run `fn(job)` for every (index, job), calling on_result(index, result) in the caller's thread as
    each finishes (any order). Returns the engine used. KeyboardInterrupt stops submitting, lets the
    runs in progress finish (their results still arrive) and is raised again."""
    if not jobs:
        return "none"
    if cluster:
        return _run_dask(fn, jobs, on_result, cluster, workers)
    n = default_workers() if workers is None else max(1, workers)
    if n == 1 or len(jobs) == 1:
        for i, job in jobs:
            on_result(i, fn(job))
        return "in-process"
    import concurrent.futures as cf
    import multiprocessing as mp

    # spawn: the parent may run a progress thread, and forking a threaded process can deadlock.
    with cf.ProcessPoolExecutor(max_workers=min(n, len(jobs)), mp_context=mp.get_context("spawn"),
                                initializer=_ignore_sigint) as pool:
        futures = {pool.submit(fn, job): i for i, job in jobs}
        try:
            for fut in cf.as_completed(futures):
                on_result(futures[fut], fut.result())
        except KeyboardInterrupt:
            for fut in futures:
                fut.cancel()
            for fut in futures:  # the ones already running finish; keep what they found
                if not fut.cancelled():
                    try:
                        on_result(futures[fut], fut.result())
                    except (cf.CancelledError, KeyboardInterrupt):
                        break
            raise
    return f"process pool ({min(n, len(jobs))} workers)"


def _run_dask(fn: Callable[[Any], dict[str, Any]], jobs: Sequence[tuple[int, Any]], on_result: ResultFn,
              address: str, workers: int | None) -> str:
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError as exc:
        raise CampaignError(f"--cluster needs Dask's distributed (pip install 'swarm-sitl[campaign]'): {exc}") from None
    cluster = None
    if address == "local" or address.startswith("local:"):
        n = int(address.split(":", 1)[1]) if ":" in address else (workers or default_workers())
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None)
        client = Client(cluster)
    else:
        try:
            client = Client(address, timeout=30)
        except OSError as exc:
            raise CampaignError(f"--cluster {address}: cannot reach the scheduler ({exc})") from None
    try:
        return _dask_loop(client, fn, jobs, on_result, as_completed, address)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _dask_loop(client: Any, fn: Callable[[Any], dict[str, Any]], jobs: Sequence[tuple[int, Any]],
               on_result: ResultFn, as_completed: Any, label: str) -> str:
    futures = [client.submit(fn, job, key=f"swarm-sitl-run-{i}-{os.getpid()}", pure=False) for i, job in jobs]
    index = {f.key: i for f, (i, _) in zip(futures, jobs, strict=True)}
    try:
        for fut in as_completed(futures):
            on_result(index[fut.key], fut.result())
    except KeyboardInterrupt:
        client.cancel([f for f in futures if not f.done()])
        for fut in futures:
            if fut.done() and fut.status == "finished":
                on_result(index[fut.key], fut.result())
        raise
    return f"dask ({label}, {len(client.scheduler_info().get('workers', {}))} workers)"


def run_dask_client(client: Any, fn: Callable[[Any], dict[str, Any]], jobs: Sequence[tuple[int, Any]],
                    on_result: ResultFn) -> str:
    """run_jobs on an existing distributed.Client (tests hand in their own LocalCluster)."""
    from distributed import as_completed

    return _dask_loop(client, fn, jobs, on_result, as_completed, "client")


class Progress:
    """A rich progress bar with ETA on a terminal; otherwise a line every ~10 % (or 60 s)."""

    def __init__(self, total: int, done: int, label: str, enabled: bool = True) -> None:
        self.total, self.done, self.label = total, done, label
        self.t0 = time.monotonic()
        self.started_at = done
        self._bar: Any = None
        self._last_line = self.t0
        self.enabled = enabled
        if enabled and sys.stderr.isatty():
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )
            from rich.progress import Progress as RichProgress

            self._bar = RichProgress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                     TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(), transient=False)
            self._task = self._bar.add_task(label, total=total, completed=done)
            self._bar.start()

    def advance(self, note: str = "") -> None:
        self.done += 1
        if self._bar is not None:
            self._bar.update(self._task, completed=self.done, description=f"{self.label} {note}".rstrip())
            return
        if not self.enabled:
            return
        now = time.monotonic()
        step = max(1, self.total // 10)
        if self.done == self.total or self.done % step == 0 or now - self._last_line > 60:
            self._last_line = now
            ran = self.done - self.started_at
            eta = (now - self.t0) / ran * (self.total - self.done) if ran else math.nan
            print(f"[{self.done}/{self.total}] {now - self.t0:.0f} s elapsed, ETA {eta:.0f} s", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()


# ---------------------------------------------------------------- the harness campaign

RESULTS = "results.jsonl"
PLAN = "plan.json"


def _plan_header(seed: int, model: Any, classes: list[str] | None, start: str) -> dict[str, Any]:
    # `start`: how each run begins (harness.RunSpec.start); a folder of cold-start runs is not continued warm
    return {"world": "harness", "seed": seed, "fault_model": {"source": model.source, "sha256": model.digest},
            "classes": classes, "start": start}


def read_results(root: Path) -> dict[int, dict[str, Any]]:
    """Finished runs of a campaign folder (a last line cut short by a kill is ignored)."""
    out: dict[int, dict[str, Any]] = {}
    f = root / RESULTS
    if not f.is_file():
        return out
    for line in f.read_text(encoding="utf-8").splitlines():
        try:
            r = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(r, dict) and isinstance(r.get("index"), int):
            out[r["index"]] = r
    return out


def replay_command(result: dict[str, Any], faults_path: str | None, classes: Sequence[str] | None = None) -> str:
    """The command that flies this run again: its seed draws the run from the same model and class pool."""
    extra = f" --faults {faults_path}" if faults_path else ""
    extra += f" --classes {','.join(classes)}" if classes else ""
    return f"swarm-sitl campaign --replay {result['seed']}{extra}"


def harness_campaign(root: Path, seed: int, runs: int, *, faults: str | None = None, classes: list[str] | None = None,
                     workers: int | None = None, cluster: str | None = None, progress: bool = True,
                     client: Any = None, on_result: ResultFn | None = None, quiet: bool = False) -> dict[str, Any]:
    """Run (or resume) a harness campaign in `root`; write results.jsonl and campaign.json; return the latter.
    `client`: an existing distributed.Client instead of `cluster`. `on_result(index, result)` is called
    after each new result is stored (tests interrupt from there)."""
    from swarm_sitl.faultmodel import FaultModelError, load_fault_model, plan
    from swarm_sitl.harness import result_digest, run_spec

    if not 1 <= runs <= MAX_RUNS:
        raise CampaignError(f"--runs {runs}: expected 1..{MAX_RUNS}")
    try:
        model = load_fault_model(faults)
        specs = plan(model, seed, runs, classes)
    except FaultModelError as exc:
        raise CampaignError(str(exc)) from None
    root.mkdir(parents=True, exist_ok=True)
    header = _plan_header(seed, model, classes, specs[0].start)
    plan_file = root / PLAN
    if plan_file.is_file():
        old = json.loads(plan_file.read_text(encoding="utf-8"))
        old.setdefault("start", "cold")  # plans written before the warm start
        mismatch = [k for k in ("world", "seed", "classes", "start") if old.get(k) != header[k]]
        if old.get("fault_model", {}).get("sha256") != model.digest:
            mismatch.append("fault model")
        if mismatch:
            raise CampaignError(f"{root} holds another campaign ({', '.join(mismatch)} differ): choose another --out")
    plan_file.write_text(json.dumps({**header, "runs": runs}, indent=1), encoding="utf-8")
    done = {i: r for i, r in read_results(root).items() if i < runs}
    for i, r in done.items():  # what was stored must be what the plan says it is
        if r.get("seed") != specs[i].seed:
            raise CampaignError(f"{root / RESULTS}: run {i} has seed {r.get('seed')}, the plan {specs[i].seed}")
    todo = [(i, specs[i].to_dict()) for i in range(runs) if i not in done]
    bar = Progress(runs, len(done), f"harness campaign seed {seed}", enabled=progress and not quiet)
    results = dict(done)
    out = (root / RESULTS).open("a", encoding="utf-8")
    wall0 = time.perf_counter()
    interrupted = False

    def store(i: int, r: dict[str, Any]) -> None:
        r = {"index": i, **r, "digest": result_digest(r)}
        out.write(json.dumps(r, separators=(",", ":")) + "\n")
        out.flush()
        results[i] = r
        bar.advance(str(r.get("spec", {}).get("fault_class", "")))
        if on_result is not None:
            on_result(i, r)

    engine = "none"
    previous_term = None
    if threading.current_thread() is threading.main_thread():  # SIGTERM ends a campaign as Ctrl-C does
        previous_term = signal.signal(signal.SIGTERM, _term_as_interrupt)
    try:
        if client is not None:
            engine = run_dask_client(client, run_spec, todo, store)
        else:
            engine = run_jobs(run_spec, todo, store, workers, cluster)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        out.close()
        bar.close()
        if previous_term is not None:
            signal.signal(signal.SIGTERM, previous_term)
    wall = time.perf_counter() - wall0
    ordered = [results[i] for i in sorted(results)]
    doc = summarize_campaign(ordered, model, header, runs, faults)
    doc["timing"] = {"wall_s": round(wall, 2), "engine": engine, "ran": len(results) - len(done),
                     "reused": len(done), "interrupted": interrupted}
    doc["complete"] = len(results) == runs
    (root / "campaign.json").write_text(json.dumps(doc, indent=1), encoding="utf-8")
    if not quiet:
        print_harness(doc, root)
    if interrupted:
        raise KeyboardInterrupt
    return doc


def summarize_campaign(results: list[dict[str, Any]], model: Any, header: dict[str, Any], runs: int,
                       faults: str | None) -> dict[str, Any]:
    from swarm_sitl.classify import classify

    fc_names = {c.name for c in model.classes if c.lambda_fc}
    missed, errors = [], []
    for r in results:
        if r.get("fault") is None:
            errors.append({"index": r["index"], "seed": r["seed"], "error": r.get("error"),
                           "replay": replay_command(r, faults, header["classes"])})
            continue
        v = classify(r["fault"])
        if v.missed:
            missed.append({"index": r["index"], "seed": r["seed"], "class": r["fault"].get("class"),
                           "outcome": v.outcome.value, "reasons": list(v.reasons), "instance": r["fault"].get("instance"),
                           "magnitude": r["fault"].get("magnitude"), "phase": r["fault"].get("phase"),
                           "digest": r.get("digest"), "replay": replay_command(r, faults, header["classes"])})
    sim = sum(float(r.get("sim_s", 0.0)) for r in results)
    cpu = sum(float(r.get("wall_s", 0.0)) for r in results)
    return {
        **header, "runs_planned": runs, "runs_done": len(results),
        "coverage": digest(results, model.rates),
        "coverage_lambda_fc": digest([r for r in results if (r.get("spec") or {}).get("fault_class") in fc_names]),
        "missed": missed, "errors": errors,
        "sim_s_total": round(sim, 1), "run_wall_s_total": round(cpu, 1),
        "results": results,
    }


def print_harness(doc: dict[str, Any], root: Path) -> None:
    t = doc["timing"]
    print(f"\n{doc['runs_done']}/{doc['runs_planned']} runs ({t['ran']} now, {t['reused']} from before) in "
          f"{t['wall_s']:.0f} s on {t['engine']}; {doc['sim_s_total']:.0f} s simulated, "
          f"{doc['run_wall_s_total']:.0f} s of run time"
          + (f" ({doc['run_wall_s_total'] / max(1, t['ran'] + t['reused']):.2f} s per run)" if doc["runs_done"] else ""))
    print_table(doc["coverage"])
    fc = doc["coverage_lambda_fc"]["overall"]
    if fc["injected"]:
        lo = "-" if fc["cp_lower"] is None else f"{fc['cp_lower']:.5f}"
        print(f"flight-computer (λ_FC) classes only: {fc['covered']}/{fc['trials']} covered, CP lower {lo}")
    if doc["missed"]:
        print(f"\n{len(doc['missed'])} hazardous or late runs (each replays bit for bit):")
        for m in doc["missed"]:
            print(f"  #{m['index']:<5} {m['class']:20} {m['outcome']:9} {'; '.join(m['reasons'])}\n         {m['replay']}")
    for e in doc["errors"]:
        print(f"  run #{e['index']} failed: {e['error']}  ({e['replay']})")
    if not doc["complete"]:
        print(f"\nincomplete: rerun the same command to continue ({doc['runs_done']}/{doc['runs_planned']} kept)")
    print(f"\ncampaign.json: {root / 'campaign.json'}  (check it: swarm-sitl analyze --campaign {root})")


def replay_main(seed: int, faults: str | None, out: str | None, classes: Sequence[str] | None = None) -> int:
    """Run one harness run from its seed and print it (the same record, digest included, as the campaign's).
    A campaign over some classes only (`--classes`) draws its runs from those: its replay needs them too."""
    from swarm_sitl.classify import classify
    from swarm_sitl.faultmodel import FaultModelError, load_fault_model, sample
    from swarm_sitl.harness import Harness, result_digest

    try:
        spec = sample(load_fault_model(faults), seed, classes)
    except FaultModelError as exc:
        raise CampaignError(str(exc)) from None
    h = Harness(spec)
    r = h.run()
    r["digest"] = result_digest(r)
    print(json.dumps(r["spec"]))
    f = r["fault"]
    if f is None:
        print(f"run failed: {r['error']}")
    else:
        v = classify(f)
        lat = "-" if v.latency_s is None else f"{v.latency_s * 1000:.0f} ms"
        print(f"{spec.fault_class} ({spec.kind} instance {spec.instance} magnitude {spec.magnitude:g}, {spec.phase}): "
              f"{v.outcome.value}; detect {lat} (bound {v.bound_s * 1000:.0f} ms), max tilt {f['max_tilt_deg']}°, "
              f"end: {r['end']} at {r['sim_s']:.2f} s" + (f"; {'; '.join(v.reasons)}" if v.reasons else ""))
    print(f"digest {r['digest']}")
    if out:
        d = Path(out)
        d.mkdir(parents=True, exist_ok=True)
        (d / "result.json").write_text(json.dumps(r, indent=1), encoding="utf-8")
        (d / "events.jsonl").write_text("".join(json.dumps(e) + "\n" for e in h.events), encoding="utf-8")
        print(f"result and events: {d}")
    return 0


# ---------------------------------------------------------------- the swarm campaign


def swarm_campaign(a: argparse.Namespace, workers: int | None, cluster: str | None) -> int:
    base = scenario_from_args(a)
    kinds = [k.strip() for k in a.kinds.split(",") if k.strip()]
    plans = plan_runs(base, a.runs, kinds)
    root = RunFolder.create(a.out or f"runs/campaign-{base.name}-seed{base.seed}", base.name).path
    from sitl_core import keys as keyfiles

    keyfiles.generate_keys(a.keys, base.agents.count)  # once, here: the runs only read them
    summaries: dict[int, dict[str, Any]] = {}
    reason: str | None = None
    progress = Progress(len(plans), 0, f"swarm campaign {base.name}", enabled=not getattr(a, "no_progress", False))

    def store(i: int, s: dict[str, Any]) -> None:
        nonlocal reason
        if not s.get("complete", True):
            reason = reason or s.get("reason")
            return
        summaries[i] = s
        f = s["faults"][0]
        det = "-" if f["detected_s"] is None else f"{1000 * (f['detected_s'] - f['onset_s']):.0f} ms"
        progress.advance(f"{f['kind']} detect {det}")

    n = default_workers() if workers is None else workers
    if n == 1 and not cluster:
        with StopSignals() as stop:
            for k, sc in enumerate(plans):
                # No SMI capture: at ~40 kB per agent per simulated second it would dominate a campaign's disk use.
                store(k, run_lockstep(sc, out=root / sc.name, keys_dir=a.keys, report=False, capture=False, stop=stop))
                if reason is not None:
                    break
        exit_code = stop.exit_code if reason is not None and stop.signum else 0
    else:
        try:
            run_jobs(_swarm_job, [(k, (sc, str(root / sc.name), a.keys)) for k, sc in enumerate(plans)], store, n, cluster)
            exit_code = 0
        except KeyboardInterrupt:
            reason, exit_code = "interrupted by SIGINT", 130
    progress.close()
    ordered = [summaries[i] for i in sorted(summaries)]
    table = digest(ordered)
    missed = []
    from swarm_sitl.classify import classify_doc

    for i in sorted(summaries):
        if any(v.missed for v in classify_doc(summaries[i])):
            missed.append({"index": i, "replay": f"swarm-sitl sim --scenario {root / plans[i].name / 'scenario.toml'}"})
    (root / "campaign.json").write_text(json.dumps({"world": "swarm", "runs": ordered, "coverage": table,
                                                    "missed": missed, "complete": reason is None, "reason": reason},
                                                   indent=1))
    print_table(table)
    for m in missed:
        print(f"  #{m['index']}: {m['replay']}")
    print(f"\ncampaign.json: {root / 'campaign.json'}  (check it: swarm-sitl analyze --campaign {root})")
    return exit_code


def campaign_main(a: argparse.Namespace) -> int:
    workers = getattr(a, "workers", None)
    cluster = getattr(a, "cluster", None)
    if workers is not None and workers < 1:
        raise CampaignError(f"--workers {workers}: expected at least 1")
    faults = getattr(a, "faults", None)
    classes = [c.strip() for c in (getattr(a, "classes", None) or "").split(",") if c.strip()] or None
    if getattr(a, "replay", None) is not None:
        return replay_main(a.replay, faults, a.out, classes)
    if getattr(a, "world", "harness") == "swarm":
        return swarm_campaign(a, workers, cluster)
    seed = 1 if a.seed is None else a.seed
    root = Path(a.out or f"runs/campaign-harness-seed{seed}")
    try:
        doc = harness_campaign(root, seed, a.runs, faults=faults, classes=classes, workers=workers, cluster=cluster,
                               progress=not getattr(a, "no_progress", False))
    except KeyboardInterrupt:
        print(f"interrupted: finished runs are kept in {root / RESULTS}; rerun the same command to continue",
              file=sys.stderr)
        return 130
    return 0 if doc["complete"] else 1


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
        print(f"rate-weighted overall C_monitor: {table['overall']['rate_weighted']:.5f} (point), "
              f"{table['overall']['rate_weighted_lower']:.5f} (lower bound, per-class {conf:.0%} Bonferroni)")
