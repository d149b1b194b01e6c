"""The FTA's AND gate made visible (issue 13, paper Fig. 5 / Table VII H-01): over N seeds per encounter
scenario, the minimum separation with the strategic layer only, the reactive OD&CAS only, both, and
neither (the baseline that shows the encounter really happens).

`swarm-sitl separation --seeds N --out DIR [--scenario NAME ...] [--modes ...] [--workers W]`: every
(scenario, mode, seed) is one lockstep run (`runner.run_lockstep`, the real stack: JSBSim vehicles, FMU,
gateway, companions, mesh) in a process pool; each leaves its run folder under DIR/runs/, and the table is
computed from those summary.json files only (`table_from_runs`), so it can be recomputed from the folders.
Outputs: the printed table, DIR/separation.csv (one row per run), DIR/separation.png and DIR/report.html.

A seed varies, besides the scenario's own seed (sensor noise, mesh draws): each re-tasking's point
(±`JITTER_M`), its time after the start (±`JITTER_T_S`) and altitude (±`JITTER_ALT_M`), the wind
(±`WIND_MS` per axis, which changes ground speeds) and the proximity sensor's noise, dropout and latency
(`SENSOR_SPREAD`). Collisions: a run whose closest approach is below `classify.MIN_SEPARATION_M`.

Cost (issue 13: the table over >= 100 seeds must fit in ~2 h on two cores): a run ends at the first
simulated second its encounters are over (`EncounterOver`, on the agents' ground truth: every pair has
passed or is down or still for good), at most `STUDY_DURATION_S` in; `none` (the baseline that only shows the encounter happens) may
fly fewer seeds (`--seeds-none`); and the study resumes: a (scenario, mode, seed) whose folder holds a
complete summary.json is not flown again (the CPU it took is kept beside it, in study.json).
"""

from __future__ import annotations

import csv
import dataclasses
import html
import json
import math
import os
import shutil
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from swarm_sitl.classify import MIN_SEPARATION_M
from swarm_sitl.scenario import Odcas, Retask, Scenario, Wind, load_scenario

SCENARIOS = ("odcas-head-on", "odcas-crossing", "odcas-lying-peer", "odcas-mass-rtb", "odcas-mesh-blackout")
MODES: dict[str, tuple[bool, bool]] = {  # name -> (strategic, reactive)
    "none": (False, False), "strategic": (True, False), "reactive": (False, True), "both": (True, True),
}  # fmt: skip
STUDY_DURATION_S = 40.0  # at most this many simulated seconds per run (EncounterOver ends most runs earlier)
STUDY_DURATION_BY_SCENARIO = {"odcas-mass-rtb": 60.0}  # the whole file: the return, the descents, the landings
SETTLED_MS = 0.5  # ground speed under which a flying agent has settled (hovering: wind and noise stay below it)
ARRIVED_M = 3.0  # a re-tasked agent has arrived within this of its last re-tasking point (horizontally)
PASS_M = 5.0  # a pair has met once it closed by this much since the last re-tasking ...
CLEAR_M = 20.0  # ... and passed once it is this far apart again and opening (2 H_SEP, 3 R_PROT)
JITTER_M = 2.0  # sd of each re-tasking point's north/east, clipped at 2.5 sd
JITTER_T_S = 0.3  # re-tasking times after the start: uniform ±
JITTER_ALT_M = 0.5  # re-tasking altitudes: uniform ±
WIND_MS = 2.0  # wind north/east: uniform ±
SENSOR_SPREAD = {"sigma_m": (0.1, 0.6), "sigma_v": (0.1, 0.6), "dropout": (0.0, 0.15), "latency_s": (0.05, 0.2)}


def variant(sc: Scenario, mode: str, seed: int) -> Scenario:
    """Scenario `sc` flown with the layers of `mode` and the seeded variation of `seed` (module docstring)."""
    strategic, reactive = MODES[mode]
    rng = np.random.default_rng([seed, 0x5E9])  # the same geometry for every mode of a seed
    retasks = []
    for r in sc.retasks:
        dn, de = np.clip(rng.normal(0.0, JITTER_M, 2), -2.5 * JITTER_M, 2.5 * JITTER_M)
        dt = rng.uniform(-JITTER_T_S, JITTER_T_S) if r.t_s > 0.0 else 0.0
        da = rng.uniform(-JITTER_ALT_M, JITTER_ALT_M)
        retasks.append(Retask(max(0.0, r.t_s + float(dt)), r.agent, (r.to[0] + float(dn), r.to[1] + float(de)),
                              r.alt_m + float(da)))
    wn, we = rng.uniform(-WIND_MS, WIND_MS, 2)
    sensor = dataclasses.replace(sc.odcas.sensor, **{k: float(rng.uniform(lo, hi)) for k, (lo, hi) in SENSOR_SPREAD.items()})
    odcas = Odcas(reactive=reactive, strategic=strategic, sensor=sensor, one_corridor=sc.odcas.one_corridor)
    return dataclasses.replace(
        sc, name=f"{sc.name}-{mode}-{seed}", seed=seed, duration_s=min(sc.duration_s, STUDY_DURATION_BY_SCENARIO.get(sc.name, STUDY_DURATION_S)), odcas=odcas, retasks=tuple(sorted(retasks, key=lambda r: (r.t_s, r.agent))),
        wind=Wind(sc.wind.n + float(wn), sc.wind.e + float(we), sc.wind.gust),
    )  # fmt: skip


class EncounterOver:
    """The study's end condition, `until(now, snaps)` of `World.run`, on simulated state only (the agents'
    ground-truth snaps, once per simulated second). True once the scenario's last re-tasking is behind and
    every pair of agents is done, i.e. can no longer come closer than the run has already seen:

    - one of the two has crashed, or landed after it flew (the separation watch counts airborne pairs);
    - they have passed (re-tasking scenarios): closed by PASS_M or more since the last re-tasking, and now
      at least CLEAR_M apart and opening (the two fly on to their far ends, away from each other);
    - both are still for good: hovering within ARRIVED_M of their last re-tasking point, or descending in
      AUTO_LAND, each under SETTLED_MS; a pair with a descent in it only when its horizontal distance,
      which bounds every later 3D distance from below, is no less than the closest approach seen so far.

    An agent waiting abeam, flying, searching, or lost but not down keeps the run going.

    A scenario that raises the companions' return threshold (`[params.planner] BAT_CRIT_THR`: the mass RTB)
    has its encounter on the way home, after its re-taskings: there an agent hovering at its last re-tasking
    point is not still for good and a pair that has passed on the way out may meet again, so only the first
    and the last rules hold (down; both descending in AUTO_LAND)."""

    def __init__(self, sc: Scenario) -> None:
        self.returns = "BAT_CRIT_THR" in sc.params.planner
        self.retasked = bool(sc.retasks) and not self.returns
        self.after = max((r.t_s for r in sc.retasks), default=0.0)
        self.point = {r.agent: r.to for r in sorted(sc.retasks, key=lambda r: r.t_s)}  # the last one wins
        self.flown: set[int] = set()
        self.closest = math.inf  # over the snaps seen here: >= the watch's, which samples far more often
        self.armed: dict[tuple[int, int], float] = {}  # pair -> range at the first look after the last re-tasking
        self.least: dict[tuple[int, int], float] = {}
        self.last: dict[tuple[int, int], float] = {}

    def __call__(self, now: float, snaps: Sequence[Any]) -> bool:
        if any(s is None for s in snaps):
            return False
        over = now > self.after
        for s in snaps:
            if not s.landed:
                self.flown.add(s.agent)
        verdicts = []
        for n, a in enumerate(snaps):
            for b in snaps[n + 1:]:
                key, d = (a.agent, b.agent), math.dist(a.pos, b.pos)
                if not (a.landed or b.landed):
                    self.closest = min(self.closest, d)
                prev = self.last.get(key)
                self.last[key] = d
                if over:
                    self.armed.setdefault(key, d)
                    self.least[key] = min(self.least.get(key, d), d)
                    verdicts.append(self._done(key, a, b, d, prev))
        return over and all(verdicts)

    def _down(self, s: Any) -> bool:
        return bool(s.crashed or (s.landed and s.agent in self.flown))

    def _still(self, s: Any) -> bool:
        if not math.hypot(s.vel[0], s.vel[1]) < SETTLED_MS or s.landed:
            return False
        if s.mode == "AUTO_LAND":
            return True
        if self.returns:
            return False
        to = self.point.get(s.agent)
        return s.scm_running and to is not None and math.hypot(s.pos[0] - to[0], s.pos[1] - to[1]) < ARRIVED_M

    def _done(self, key: tuple[int, int], a: Any, b: Any, d: float, prev: float | None) -> bool:
        if self._down(a) or self._down(b):
            return True
        if (self.retasked and prev is not None and self.least[key] <= self.armed[key] - PASS_M
                and d >= CLEAR_M and d > prev):
            return True
        if not (self._still(a) and self._still(b)):
            return False
        if "AUTO_LAND" not in (a.mode, b.mode):
            return True
        return math.hypot(a.pos[0] - b.pos[0], a.pos[1] - b.pos[1]) >= self.closest


def done(folder: Path) -> bool:
    """A run of the study that need not be flown again: its folder holds a complete summary.json."""
    try:
        return bool(json.loads((folder / "summary.json").read_text()).get("complete"))
    except (OSError, ValueError):
        return False


def _one(job: tuple[Scenario, str, str]) -> tuple[str, float]:
    """One run in a pool worker: its folder and the CPU seconds it took (this process's), also written to
    the folder's study.json (a resumed study keeps it)."""
    from swarm_sitl.runner import run_lockstep

    sc, out, keys = job
    shutil.rmtree(out, ignore_errors=True)  # an interrupted run's leftovers
    t0 = time.process_time()
    s = run_lockstep(sc, out=out, keys_dir=keys, report=False, capture=False, workers=1, until=EncounterOver(sc))
    cpu = time.process_time() - t0
    (Path(s["_folder"]) / "study.json").write_text(json.dumps({"cpu_s": cpu}) + "\n")
    return str(s["_folder"]), cpu


def plan(scenarios: Sequence[str], modes: Sequence[str], seeds: Sequence[int], out: Path,
         seeds_none: Sequence[int] | None = None) -> tuple[list[tuple[str, str, int, Path]], int]:
    """The (scenario, mode, seed, folder) still to fly, the longest first (mass RTB: 4 agents), and how
    many are already done (`done`). `none` flies `seeds_none` (default: `seeds`)."""
    todo, skipped = [], 0
    for s in scenarios:
        for m in modes:
            for k in (seeds_none if m == "none" and seeds_none is not None else seeds):
                folder = out / "runs" / s / m / f"seed-{k}"
                if done(folder):
                    skipped += 1
                else:
                    todo.append((s, m, k, folder))
    todo.sort(key=lambda j: j[0] != "odcas-mass-rtb")  # stable: the pool's last runs are the short ones
    return todo, skipped


def run_study(scenarios: Sequence[str], modes: Sequence[str], seeds: Sequence[int], out: Path, workers: int,
              keys: Path | None = None, seeds_none: Sequence[int] | None = None) -> list[dict[str, Any]]:
    """Fly every (scenario, mode, seed) not yet done (`plan`); return the table's rows (`table_from_runs`
    over every folder under out/runs, the ones of an earlier, interrupted study included)."""
    out.mkdir(parents=True, exist_ok=True)
    keys = keys or out / "keys"
    base = {name: load_scenario(name) for name in scenarios}
    todo, skipped = plan(scenarios, modes, seeds, out, seeds_none)
    if skipped:
        print(f"{skipped} runs already complete under {out / 'runs'}: not flown again; {len(todo)} to fly")
    jobs = [(variant(base[s], m, k), str(folder), str(keys)) for s, m, k, folder in todo]
    from swarm_sitl.runner import key_loader

    key_loader(keys, max(sc.agents.count for sc in base.values()))  # generate the keys once, here, not in each worker
    cpu: dict[str, float] = {}
    with ProcessPoolExecutor(max_workers=max(1, workers)) as pool:
        for folder, s in pool.map(_one, jobs):
            cpu[folder] = s
    runs = read_runs(out / "runs", cpu)
    rows = table_from_runs(runs)
    write_outputs(out, runs, rows)
    return rows


def read_runs(root: Path, cpu: dict[str, float] | None = None) -> list[dict[str, Any]]:
    """One record per run folder under root/<scenario>/<mode>/seed-<k>/, from its summary.json."""
    runs = []
    for f in sorted(root.glob("*/*/seed-*/summary.json")):
        s = json.loads(f.read_text())
        if str(f.parent) not in (cpu or {}) and (f.parent / "study.json").is_file():
            cpu = {**(cpu or {}), str(f.parent): float(json.loads((f.parent / "study.json").read_text())["cpu_s"])}
        od = s.get("odcas") or {}
        runs.append({
            "scenario": f.parents[2].name, "mode": f.parents[1].name, "seed": int(s["seed"]),
            "min_separation_m": s["safety"]["min_separation_m"], "tau_od_max_s": od.get("tau_od_max_s"),
            "tau_od_p50_s": od.get("tau_od_p50_s"), "v_rel_max_mps": od.get("v_rel_max_mps"),
            "d_min_over_v_rel_s": od.get("d_min_over_v_rel_s"), "activations": od.get("activations", 0),
            "complete": bool(s["complete"]), "cpu_s": (cpu or {}).get(str(f.parent)),
            "sim_s": s.get("sim_time_s"),
        })  # fmt: skip
    return runs


def _pct(xs: Sequence[float], q: float) -> float | None:
    return float(np.percentile(xs, q)) if xs else None


def table_from_runs(runs: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (scenario, mode): N, closest approach (min / p5 / p50), collisions (< MIN_SEPARATION_M), τ_OD
    (p50 of the runs' p50, max of their max), the smallest d_min / v_rel_max, and CPU per run."""
    rows = []
    keys = sorted({(r["scenario"], r["mode"]) for r in runs}, key=lambda k: (k[0], list(MODES).index(k[1])))
    for scenario, mode in keys:
        rs = [r for r in runs if r["scenario"] == scenario and r["mode"] == mode]
        seps = [float(r["min_separation_m"]) for r in rs if r["min_separation_m"] is not None]
        tau50 = [float(r["tau_od_p50_s"]) for r in rs if r["tau_od_p50_s"] is not None]
        taumax = [float(r["tau_od_max_s"]) for r in rs if r["tau_od_max_s"] is not None]
        ratio = [float(r["d_min_over_v_rel_s"]) for r in rs if r["d_min_over_v_rel_s"] is not None]
        cpu = [float(r["cpu_s"]) for r in rs if r["cpu_s"] is not None]
        sim = [float(r["sim_s"]) for r in rs if r.get("sim_s") is not None]
        rows.append({
            "scenario": scenario, "mode": mode, "n": len(rs), "incomplete": sum(not r["complete"] for r in rs),
            "sep_min_m": min(seps) if seps else None, "sep_p5_m": _pct(seps, 5), "sep_p50_m": _pct(seps, 50),
            "collisions": sum(1 for s in seps if s < MIN_SEPARATION_M),
            "tau_od_p50_s": _pct(tau50, 50), "tau_od_max_s": max(taumax) if taumax else None,
            "d_min_over_v_rel_min_s": min(ratio) if ratio else None,
            "sim_per_run_s": sum(sim) / len(sim) if sim else None, "cpu_per_run_s": sum(cpu) / len(cpu) if cpu else None,
        })  # fmt: skip
    return rows


COLUMNS = (("scenario", "scenario"), ("mode", "layers"), ("n", "N"), ("sep_min_m", "sep min m"),
           ("sep_p5_m", "p5 m"), ("sep_p50_m", "p50 m"), ("collisions", "< 3 m"), ("tau_od_p50_s", "τ_OD p50 s"),
           ("tau_od_max_s", "τ_OD max s"), ("d_min_over_v_rel_min_s", "d_min/v_rel_max s"),
           ("sim_per_run_s", "sim/run s"), ("cpu_per_run_s", "CPU/run s"))  # fmt: skip


def _cell(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.2f}" if math.isfinite(v) else str(v)
    return str(v)


def format_table(rows: Sequence[dict[str, Any]], markdown: bool = False) -> str:
    head = [h for _, h in COLUMNS]
    body = [[_cell(r[k]) for k, _ in COLUMNS] for r in rows]
    if markdown:
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        return "\n".join(lines + ["| " + " | ".join(b) + " |" for b in body])
    w = [max(len(x) for x in col) for col in zip(head, *body, strict=True)]
    return "\n".join("  ".join(x.rjust(n) for x, n in zip(line, w, strict=True)) for line in [head, *body])


def plot(runs: Sequence[dict[str, Any]], path: Path) -> None:
    """Closest approach per run, one panel per scenario, one column of dots per mode; the 3 m line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenarios = sorted({r["scenario"] for r in runs})
    fig, axes = plt.subplots(1, max(1, len(scenarios)), figsize=(4.5 * max(1, len(scenarios)), 4), squeeze=False)
    for ax, sc in zip(axes[0], scenarios, strict=False):
        modes = [m for m in MODES if any(r["scenario"] == sc and r["mode"] == m for r in runs)]
        for x, m in enumerate(modes):
            ys = [r["min_separation_m"] for r in runs if r["scenario"] == sc and r["mode"] == m
                  and r["min_separation_m"] is not None]  # fmt: skip
            jit = np.random.default_rng(x).uniform(-0.15, 0.15, len(ys))
            ax.scatter(x + jit, ys, s=12, alpha=0.7)
        ax.axhline(MIN_SEPARATION_M, color="red", lw=1, ls="--", label=f"collision ({MIN_SEPARATION_M:g} m)")
        ax.set_xticks(range(len(modes)), modes)
        ax.set_title(sc)
        ax.set_ylabel("closest approach (m)")
        ax.set_ylim(bottom=0)
        ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_outputs(out: Path, runs: Sequence[dict[str, Any]], rows: Sequence[dict[str, Any]]) -> None:
    with (out / "separation.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(runs[0]) if runs else ["scenario"])
        w.writeheader()
        w.writerows(runs)
    (out / "table.json").write_text(json.dumps(list(rows), indent=1) + "\n")
    plot(runs, out / "separation.png")
    n = sorted({r["n"] for r in rows})
    cells = "".join("<tr>" + "".join(f"<td>{html.escape(_cell(r[k]))}</td>" for k, _ in COLUMNS) + "</tr>" for r in rows)
    head = "".join(f"<th>{html.escape(h)}</th>" for _, h in COLUMNS)
    (out / "report.html").write_text(
        "<!doctype html><meta charset='utf-8'><title>separation study</title>"
        f"<h1>Separation: strategic / reactive / both (N = {', '.join(map(str, n))} seeds)</h1>"
        f"<p>Closest approach of the pair per run; a collision is below {MIN_SEPARATION_M:g} m.</p>"
        f"<table border='1' cellpadding='3'><tr>{head}</tr>{cells}</table>"
        "<p><img src='separation.png' alt='closest approach per run'></p>\n"
    )


def main(a: Any) -> int:
    from swarm_sitl.scenario import check_integer

    n = check_integer("--seeds", "seeds", a.seeds, 1, 100_000)
    first = check_integer("--first-seed", "first_seed", a.first_seed, 0, 2**31)
    for m in a.modes:
        if m not in MODES:
            from swarm_sitl.scenario import ScenarioError

            raise ScenarioError("--modes", "modes", f"unknown mode {m!r} (expected one of {', '.join(MODES)})")
    n_none = n if a.seeds_none is None else check_integer("--seeds-none", "seeds_none", a.seeds_none, 0, n)
    workers = a.workers or os.cpu_count() or 1
    out = Path(a.out)
    t0 = time.monotonic()
    seeds = range(first, first + n)
    rows = run_study(a.scenario or list(SCENARIOS), a.modes, seeds, out, workers, seeds_none=seeds[:n_none])
    print(format_table(rows))
    print(f"{sum(r['n'] for r in rows)} runs on {workers} workers in {time.monotonic() - t0:.0f} s; "
          f"{out / 'report.html'}, {out / 'separation.png'}, {out / 'separation.csv'}")
    for line in projection(rows, os.cpu_count() or 1):
        print(line)
    return 0


def projection(rows: Sequence[dict[str, Any]], workers: int, seeds: int = 100, seeds_none: int = 20) -> list[str]:
    """What the lead's study would cost from this one's CPU per run: `seeds` per layer set, `seeds_none`
    for the baseline, on `workers` cores (CPU / workers: a pool of one worker per core keeps every core busy)."""
    per = {(r["scenario"], r["mode"]): r["cpu_per_run_s"] for r in rows if r["cpu_per_run_s"] is not None}
    if not per:
        return []
    cpu = sum(c * (seeds_none if m == "none" else seeds) for (_, m), c in per.items())
    n = sum(seeds_none if m == "none" else seeds for _, m in per)
    return [f"projected for --seeds {seeds} --seeds-none {seeds_none} over these {len(per)} (scenario, layers): "
            f"{n} runs, {cpu / 3600:.2f} CPU h, {cpu / 3600 / max(1, workers):.2f} h wall on {workers} workers"]
