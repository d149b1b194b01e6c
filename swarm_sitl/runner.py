"""`swarm-sitl sim`: one lockstep run of a scenario, start to run folder.

`run_lockstep(scenario, out=None, keys_dir="keys")` is the programmatic form used by tests,
benchmarks and campaigns; `sim_main(args)` is the CLI around it.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from companion.scm import coverage_audit
from sitl_core import keys as keyfiles
from swarm_sitl.runfolder import RunFolder, validate_summary, write_summary
from swarm_sitl.scenario import Scenario, load_scenario, with_agents, with_overrides
from swarm_sitl.summarize import fault_records, spurious_enforcements


def scenario_from_args(a: argparse.Namespace) -> Scenario:
    sc = load_scenario(a.scenario)
    if getattr(a, "agents", None):
        sc = with_agents(sc, a.agents)
    sc = with_overrides(sc, seed=getattr(a, "seed", None), duration_s=getattr(a, "duration", None))
    for note in sc.notes:
        print(f"note: {note}", file=sys.stderr)
    return sc


def vehicle_params(sc: Scenario, agent: int) -> dict[str, float]:
    """Agent `agent`'s vehicle parameters: the scenario's, plus its RTB altitude corridor (paper §IV-B:
    pre-allocated altitudes by agent id) as RTL_RETURN_ALT, so an RTB the FMU enforces flies in the same
    corridor as one the companion chooses. A scenario that sets RTL_RETURN_ALT keeps its value."""
    from companion.config import SwarmConfig

    corridor = SwarmConfig.from_scenario(sc).fsm.corridor_alt(agent)
    return {"RTL_RETURN_ALT": round(corridor, 2), **sc.params.vehicle}


def key_loader(keys_dir: str | Path, agents: int) -> Callable[[str, int | None], bytes]:
    """Keys from `keys_dir`, generating missing ones there first (0600, never in the repo)."""
    keyfiles.generate_keys(keys_dir, agents)
    return lambda kind, agent: keyfiles.load(keys_dir, kind, agent)


def run_lockstep(scenario: Scenario, out: str | Path | None = None, keys_dir: str | Path = "keys",
                 progress: Callable[[float], None] | None = None, report: bool = True,
                 capture: bool = True) -> dict[str, Any]:
    """Fly `scenario` in lockstep; write the run folder; return summary.json's content."""
    from swarm_sitl.world import World

    folder = RunFolder.create(out, scenario.name)
    world = World(scenario, folder, key_loader(keys_dir, scenario.agents.count), capture=capture)
    try:
        wall = world.run(progress=progress)
        summary = build_summary(world, wall)
    finally:
        world.close()
    write_summary(folder, summary)
    if report:
        from swarm_sitl.report import write_report

        write_report(folder.path)
    summary["_folder"] = str(folder.path)
    return summary


def build_summary(world: Any, wall_s: float) -> dict[str, Any]:
    from swarm_sitl.runfolder import read_events

    events = read_events(world.folder.events)
    sim_t = world.clock.now
    agents = [a.index for a in world.agents]
    live = world.live_agents()
    audit = coverage_audit([a.scm for a in world.agents], live=live)
    found: dict[int, float] = {}
    for a in world.agents:
        for target, (t, _finder) in a.scm.targets_found.items():
            found[target] = min(t, found.get(target, t))
    summary = {
        "scenario": world.sc.name, "mode": "lockstep", "seed": world.sc.seed, "agents": len(agents),
        "sim_time_s": round(sim_t, 3), "wall_time_s": round(wall_s, 3),
        "real_time_factor": round(sim_t / wall_s, 3) if wall_s > 0 else 0.0,
        "faults": fault_records(events, agents, world.watch.tilt, sim_t),
        "coverage": {"cells_total": audit["cells_total"], "cells_searched": audit["cells_searched"],
                     "fraction": round(audit["cells_searched"] / max(1, audit["cells_total"]), 4),
                     "complete_s": world.coverage_complete_s},
        "tasks": {"auctions": max((a.scm.market.stats.clearings for a in world.agents), default=0),
                  "orphaned": audit["orphaned"], "duplicated": audit["duplicated"]},
        "targets": {"total": len(world.sc.target_positions()), "found": len(found),
                    "first_found_s": round(min(found.values()), 3) if found else None},
        "safety": {"crashes": len(world.watch.crashed), "geofence_breaches": world.watch.breaches,
                   "min_separation_m": round(world.watch.min_separation_m, 2)
                   if world.watch.min_separation_m != float("inf") else -1.0,
                   "spurious_enforcements": spurious_enforcements(events)},
        "security": security_counters(world),
    }
    validate_summary(summary)
    return summary


SECURITY_LINK_COUNTERS = ("rejected_unsigned", "rejected_bad_signature", "rejected_replay", "rejected_timestamp",
                          "rejected_malformed")
SECURITY_SCM_COUNTERS = ("rejected_identity", "rejected_attestation", "attested_overrides", "rejected_inconsistent")


def security_counters(world: Any) -> dict[str, int]:
    """summary.json `security`: every refusal of every layer, summed over the agents (DESIGN §5)."""
    security = dict.fromkeys(SECURITY_LINK_COUNTERS + ("rejected_smi_auth", "rejected_aead") + SECURITY_SCM_COUNTERS, 0)
    gateway: dict[str, int] = {}
    for a in world.agents:
        for ep in a.endpoints.values():
            for k in SECURITY_LINK_COUNTERS:
                security[k] += getattr(ep.counters, k, 0)
        security["rejected_smi_auth"] += (a.fmu.counters.rejected_smi_auth + a.smi_node.ep.rejected_total
                                          + a.scm_port.ep.rejected_total)
        security["rejected_aead"] += getattr(a.endpoints["mesh"].link, "rejected_aead", 0)
        scm = a.scm.security()
        for k in SECURITY_SCM_COUNTERS:
            security[k] += scm.get(k, 0)
        for k, v in a.gateway.security().items():
            if k not in security and isinstance(v, int):
                gateway[k] = gateway.get(k, 0) + v
    security.update(sorted(gateway.items()))
    return security


def sim_main(a: argparse.Namespace) -> int:
    sc = scenario_from_args(a)
    bar: Callable[[float], None] | None = None
    if not a.no_progress and sys.stderr.isatty():
        from rich.progress import Progress

        prog = Progress(transient=True)
        task = prog.add_task(f"{sc.name} (lockstep)", total=sc.duration_s)
        prog.start()
        bar = lambda t: prog.update(task, completed=t)  # noqa: E731
    try:
        s = run_lockstep(sc, a.out, a.keys, progress=bar, report=not a.no_report)
    finally:
        if bar is not None:
            prog.stop()
    _print_result(s)
    return 0


def _print_result(s: dict[str, Any]) -> None:
    cov = s["coverage"]
    print(f"{s['scenario']}: {s['agents']} agents, {s['sim_time_s']:.0f} s simulated in {s['wall_time_s']:.1f} s "
          f"({s['real_time_factor']:.1f}x real time)")
    print(f"coverage {cov['fraction'] * 100:.0f}% ({cov['cells_searched']}/{cov['cells_total']} cells), "
          f"targets {s['targets']['found']}/{s['targets']['total']}, crashes {s['safety']['crashes']}, "
          f"min separation {s['safety']['min_separation_m']} m")
    for f in s["faults"]:
        def ms(k: str, f: dict[str, Any] = f) -> str:
            return "-" if f[k] is None else f"{(f[k] - f['onset_s']) * 1000:.0f} ms"
        print(f"fault {f['kind']} on agent {f['agent']} at {f['onset_s']:.1f} s: detect {ms('detected_s')}, "
              f"enforce {ms('enforced_s')}, propagate {ms('propagated_s')}, reallocate {ms('reallocated_s')}, "
              f"H={'/'.join(f['health_vector'])}, contained={f['contained']}")
    print(f"run folder: {s['_folder']}")
