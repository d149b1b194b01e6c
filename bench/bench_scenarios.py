"""Every built-in fault scenario of docs/scenarios.md's "Measured outcome" table, flown in lockstep exactly as the
end-to-end tests fly it (seed 1, cut where tests/swarm_sitl/lockstep_flights.py cuts it), and the table's rows
printed from each run's summary.json, so the table is regenerated rather than retyped.

    python bench/bench_scenarios.py [--workers 2] [--out DIR] [--only conops,gnss,...]

Times are milliseconds after the fault's onset (summary.json `detected_s - onset_s` and so on); "sim / wall s"
is the simulated time flown and the wall time it took here, with `--workers` runs side by side (measured on
this machine, not asserted).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import multiprocessing
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "swarm_sitl"))

# the runs of the table, in its order (lockstep_flights.FLIGHTS names)
TABLE = ("conops", "gnss", "link_loss", "battery", "scm_crash", "rogue", "agent_loss", "mass_rtb", "forged_health",
         "mesh_attacks")
STEPS = ("detected_s", "enforced_s", "propagated_s", "reallocated_s")


def _fly(name: str, out: str) -> dict[str, Any]:
    from lockstep_flights import FLIGHTS

    from swarm_sitl.runner import run_lockstep

    folder = Path(out) / name
    return run_lockstep(FLIGHTS[name](), folder / "run", folder / "keys", None, False)


def _ms(rec: dict[str, Any], key: str) -> str:
    t = rec.get(key)
    return "–" if t is None else f"{round(1000 * (t - rec['onset_s']))}"


def rows(s: dict[str, Any]) -> list[str]:
    """The table's rows of one run: one per injected fault."""
    rejected = ", ".join(f"{k.removeprefix('rejected_')} {v}" for k, v in s["security"].items()
                         if k.startswith("rejected_") and v) or "–"
    out = []
    for rec in s["faults"]:
        h = "⟨" + ",".join(x[0] for x in rec["health_vector"]) + "⟩"
        tilt = rec.get("max_tilt_deg")
        contained = ("yes" if rec.get("contained") else "**no**") + (f" ({tilt:.1f}°)" if tilt is not None else "")
        out.append(" | ".join([
            "", s["scenario"], f"{chr(ord('A') + rec['agent'])} {rec['kind']} @ {rec['onset_s']:.1f} s", h,
            *(_ms(rec, k) for k in STEPS), contained, f"{round(100 * s['coverage']['fraction'])}%",
            f"{s['sim_time_s']:.0f} / {s['wall_time_s']:.0f}", f"{s['safety']['min_separation_m']:g}", rejected, ""]).strip())
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2, help="runs side by side (default 2, as the table's)")
    ap.add_argument("--out", help="where the run folders go (default: a temporary folder, removed)")
    ap.add_argument("--only", help="comma-separated run names of the table (default: all)")
    a = ap.parse_args(argv)
    names = [n for n in TABLE if not a.only or n in a.only.split(",")]
    with tempfile.TemporaryDirectory(prefix="bench-scenarios-") as tmp:
        out = a.out or tmp
        with cf.ProcessPoolExecutor(max(1, a.workers), mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {n: pool.submit(_fly, n, out) for n in names}
            summaries = {n: f.result() for n, f in futures.items()}
    print("| scenario | fault | H | detect | enforce | propagate | reallocate | contained (max tilt) | coverage at end "
          "| sim / wall s | min sep. m | rejected |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for n in names:
        for row in rows(summaries[n]):
            print(row)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
