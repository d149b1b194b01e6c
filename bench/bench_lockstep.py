"""Lockstep speed of the whole swarm: real-time factor of the ConOps scenario, and where the time goes.

    python bench/bench_lockstep.py [--agents 4] [--warmup 25] [--measure 20]

Flies the default scenario until the swarm is searching (`--warmup` simulated seconds), then times
`--measure` simulated seconds tick by tick, per component, and prints the real-time factor (simulated
seconds per wall second, one process, one core) beside the issue's aim (≥ 10x for 4 agents), plus CPU
time (process_time) so a shared machine's load shows as the gap between the two.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections import defaultdict
from pathlib import Path

from swarm_sitl.runfolder import RunFolder
from swarm_sitl.runner import key_loader
from swarm_sitl.scenario import load_scenario, with_agents, with_overrides
from swarm_sitl.world import PHYSICS_HZ, World

AIM_RTF = 10.0
PARTS = (  # (label, Agent attribute, method) timed by wrapping the bound method
    ("vehicle (JSBSim + models + controller)", "vehicle", "step"),
    ("SMI node (publish + obey)", "smi_node", "step"),
    ("FMU (SMI verify + health + contracts)", "fmu", "step"),
    ("gateway (Lock and Filter)", "gateway", "poll"),
    ("autopilot shim", "autopilot", "poll"),
    ("companion (FSM, market, mesh)", "scm", "step"),
)


def _time_calls(obj: object, method: str, acc: dict[str, float], label: str) -> None:
    inner = getattr(obj, method)
    pc = time.perf_counter

    def timed(*args: object) -> None:
        t0 = pc()
        inner(*args)
        acc[label] += pc() - t0

    setattr(obj, method, timed)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="conops-motor-fault")
    ap.add_argument("--agents", type=int, default=4)
    ap.add_argument("--warmup", type=float, default=25.0)
    ap.add_argument("--measure", type=float, default=20.0)
    a = ap.parse_args()
    sc = with_agents(load_scenario(a.scenario), a.agents)
    sc = with_overrides(sc, duration_s=a.warmup + a.measure)
    with tempfile.TemporaryDirectory() as tmp:
        world = World(sc, RunFolder.create(Path(tmp) / "run", sc.name), key_loader(Path(tmp) / "keys", a.agents))
        world.run(duration_s=a.warmup)
        acc: dict[str, float] = defaultdict(float)
        for ag in world.agents:
            for label, obj, method in PARTS:
                _time_calls(getattr(ag, obj), method, acc, label)
        pc = time.perf_counter
        wall0, cpu0 = pc(), time.process_time()
        world.run(duration_s=a.measure)
        wall, cpu = pc() - wall0, time.process_time() - cpu0
        world.close()
    rtf, rtf_cpu = a.measure / wall, a.measure / cpu
    print(f"{sc.name}, {a.agents} agents, {a.measure:.0f} s simulated after {a.warmup:.0f} s warm-up")
    print(f"real-time factor {rtf:.1f}x wall, {rtf_cpu:.1f}x CPU   (aim >= {AIM_RTF:.0f}x; wall/CPU = {cpu / wall:.2f})")
    per_tick = 1e6 / (a.measure * PHYSICS_HZ * a.agents)
    print(f"{'component':42} {'us/agent-tick':>14} {'share':>7}")
    rest = wall - sum(acc.values())
    for name, v in sorted([*acc.items(), ("world (truth, recorder, mesh, faults)", rest)], key=lambda kv: -kv[1]):
        print(f"{name:42} {v * per_tick:14.1f} {100 * v / wall:6.1f}%")


if __name__ == "__main__":
    main()
