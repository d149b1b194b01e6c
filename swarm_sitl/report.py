"""report.html of a run folder, rebuilt from the folder's files alone (summary.json, events.jsonl,
trajectory.csv, coverage.csv, geometry.json); plots are matplotlib (Agg) PNGs embedded as base64.

Public API:
- `write_report(run_dir) -> Path`: writes ``<run_dir>/report.html`` and returns its path.
- `build_report_html(run_dir) -> str`: the same page as a string.
- `conops_rows(fault: dict) -> list[ConopsRow]`: paper §V-D budget beside the measured time of one fault.
- `CONOPS_BUDGETS`: (step, summary field, budget seconds) for detect / isolate / propagate / reallocate.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # headless: no display on CI or in containers
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.patches import Patch, Polygon, Rectangle  # noqa: E402

from swarm_proto.faults import SILENT_KINDS  # noqa: E402
from swarm_sitl.runfolder import RunFolder, read_coverage, read_events, read_trajectory  # noqa: E402
from swarm_sitl.scenario import agent_id  # noqa: E402

# Paper §V-D, measured from the fault onset.
CONOPS_BUDGETS: tuple[tuple[str, str, float], ...] = (
    ("Detect", "detected_s", 0.050),
    ("Isolate / enforce", "enforced_s", 0.100),
    ("Propagate to the mesh", "propagated_s", 0.200),
    ("Reallocation agreed", "reallocated_s", 0.500),
)
SIGMA_COLOURS = {"NOMINAL": "#2ca02c", "DEGRADED": "#ffbf00", "FAILED": "#d62728"}
SIGMA_NAMES = ("sigma_nav", "sigma_prop", "sigma_comm")
SIGMA_LABELS = ("σ_nav", "σ_prop", "σ_comm")


@dataclass(frozen=True)
class ConopsRow:
    step: str
    budget_ms: float
    measured_ms: float | None

    @property
    def verdict(self) -> str:
        if self.measured_ms is None:
            return "not reached"
        return "within" if self.measured_ms <= self.budget_ms else "over"


def conops_rows(fault: dict[str, Any]) -> list[ConopsRow]:
    onset = float(fault["onset_s"])
    rows = []
    for step, key, budget in CONOPS_BUDGETS:
        t = fault.get(key)
        rows.append(ConopsRow(step, budget * 1000.0, None if t is None else (float(t) - onset) * 1000.0))
    return rows


# ---------------------------------------------------------------- loading


@dataclass
class _Run:
    folder: RunFolder
    summary: dict[str, Any]
    events: list[dict[str, Any]]
    traj: dict[str, list[dict[str, Any]]]
    cov: list[tuple[float, float]]
    geo: dict[str, Any]


def _load(run_dir: str | os.PathLike[str]) -> _Run:
    f = RunFolder.open(run_dir)
    summary: dict[str, Any] = {}
    if f.summary.exists():
        # Read without validating: a report of a half-broken run is still worth having.
        summary = json.loads(f.summary.read_text(encoding="utf-8"))
    geo = json.loads(f.geometry.read_text(encoding="utf-8")) if f.geometry.exists() else {}
    return _Run(f, summary, read_events(f.events), read_trajectory(f.trajectory), read_coverage(f.coverage), geo)


def _png(fig: Figure) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _agents(run: _Run) -> list[str]:
    ids = set(run.traj) | set(run.geo.get("homes", {}))
    n = run.summary.get("agents")
    if isinstance(n, int):
        ids |= {agent_id(i) for i in range(n)}
    return sorted(ids, key=lambda s: (len(s), s))


def _colour(i: int) -> Any:
    return plt.get_cmap("tab10")(i % 10)


def _fault_agent(fault: dict[str, Any]) -> str:
    a = fault.get("agent")
    return agent_id(a) if isinstance(a, int) else str(a)


def _position_at(rows: list[dict[str, Any]], t: float) -> tuple[float, float] | None:
    if not rows:
        return None
    best = min(rows, key=lambda r: abs(r["t"] - t))
    return best["east"], best["north"]


# ---------------------------------------------------------------- figures


def _poly(ax: Any, pts: list[list[float]], **kw: Any) -> None:
    if len(pts) >= 3:
        ax.add_patch(Polygon([(e, n) for n, e in pts], closed=True, **kw))


def _cells(ax: Any, geo: dict[str, Any]) -> None:
    """Planner sectors as their cells (one colour per sector); searched cells drawn darker."""
    size = float(geo.get("cell_m") or 10.0)
    searched = {tuple(p) for p in geo.get("searched_cells", [])}
    for k, cells in enumerate(geo.get("sector_cells", [])):
        rgb = _colour(k)[:3]
        for n, e in cells:
            alpha = 0.35 if (n, e) in searched else 0.12
            ax.add_patch(Rectangle((e - size / 2, n - size / 2), size, size, fc=(*rgb, alpha), ec=(*rgb, 0.4), lw=0.4))
        if cells:
            ax.text(sum(c[1] for c in cells) / len(cells), sum(c[0] for c in cells) / len(cells), f"S{k}", ha="center",
                    va="center", fontsize=8, color="#333")  # fmt: skip


def fig_map(run: _Run) -> str:
    """Paths (east right, north up), area, sectors, geofence, homes, targets, fault markers."""
    fig, ax = plt.subplots(figsize=(7.5, 6.5))
    geo = run.geo
    _poly(ax, geo.get("geofence", []), fill=False, ec="#d62728", ls="--", lw=1.2, label="geofence")
    _poly(ax, geo.get("area", []), fc="#e8f0fe", ec="#1f4e9c", lw=1.5, label="search area")
    _cells(ax, geo)
    for i, sec in enumerate(geo.get("sectors", [])):
        _poly(ax, sec, fc=(*_colour(i)[:3], 0.12), ec=_colour(i), lw=0.8, ls=":")
        if sec:
            ax.text(sum(p[1] for p in sec) / len(sec), sum(p[0] for p in sec) / len(sec), f"S{i}", ha="center",
                    va="center", fontsize=8, color="#555")  # fmt: skip
    agents = _agents(run)
    for i, a in enumerate(agents):
        rows = run.traj.get(a, [])
        if rows:
            ax.plot([r["east"] for r in rows], [r["north"] for r in rows], "-", color=_colour(i), lw=1.4, label=f"agent {a}")
            ax.plot(rows[-1]["east"], rows[-1]["north"], "o", color=_colour(i), ms=5)
        home = geo.get("homes", {}).get(a)
        if home:
            ax.plot(home[1], home[0], "s", color=_colour(i), ms=7, mec="k")
    for t in geo.get("targets", []):
        ax.plot(t[1], t[0], "*", color="#8b008b", ms=11)
    for fault in run.summary.get("faults", []):
        a = _fault_agent(fault)
        pos = _position_at(run.traj.get(a, []), float(fault.get("onset_s", 0.0)))
        if pos:
            ax.plot(*pos, "X", color="#d62728", ms=13, mec="k")
            ax.annotate(f"{fault.get('kind')} ({a}) t={float(fault.get('onset_s', 0)):.1f}s", pos, textcoords="offset points",
                        xytext=(8, 8), fontsize=8, color="#a00")  # fmt: skip
    if not run.traj:
        ax.text(0.5, 0.5, "no trajectory recorded", transform=ax.transAxes, ha="center", color="#a00")
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title("Paths, sectors and faults  (■ home, ● last position, ★ target, ✖ fault onset)")
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", fontsize=8, framealpha=0.8)
    return _png(fig)


def fig_coverage(run: _Run) -> str:
    fig, ax = plt.subplots(figsize=(7.5, 3.0))
    if run.cov:
        ax.plot([c[0] for c in run.cov], [100 * c[1] for c in run.cov], "-", color="#1f4e9c", lw=2, label="area searched")
    else:
        ax.text(0.5, 0.5, "no coverage recorded", transform=ax.transAxes, ha="center", color="#a00")
    for fault in run.summary.get("faults", []):
        ax.axvline(float(fault.get("onset_s", 0.0)), color="#d62728", ls="--", lw=1)
        ax.text(float(fault.get("onset_s", 0.0)), 2, f" {fault.get('kind')} ({_fault_agent(fault)})", color="#a00",
                fontsize=8, rotation=90, va="bottom")  # fmt: skip
    done = (run.summary.get("coverage") or {}).get("complete_s")
    if done is not None:
        ax.axvline(done, color="#2ca02c", ls=":", lw=1.5, label=f"complete at {done:.1f} s")
    ax.set_ylim(0, 105)
    ax.set_xlabel("simulated time (s)")
    ax.set_ylabel("coverage (%)")
    ax.set_title("Coverage over time")
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="lower right", fontsize=8)
    return _png(fig)


def _event_agent(e: dict[str, Any]) -> str | None:
    a = e.get("agent")
    return agent_id(a) if isinstance(a, int) and not isinstance(a, bool) and a >= 0 else a if isinstance(a, str) else None


def _health_series(run: _Run, a: str) -> list[tuple[float, list[str]]]:
    """(t, [σ_nav, σ_prop, σ_comm]) from the trajectory samples and from events that carry the agent's own
    health ("health_vector" or "health"; not peer_health, which is what a neighbour believes), in time order."""
    pts = [(r["t"], [str(r.get(k, "NOMINAL")) for k in SIGMA_NAMES]) for r in run.traj.get(a, [])]
    for e in run.events:
        hv = e.get("health_vector", e.get("health"))
        if "peer" not in e and _event_agent(e) == a and isinstance(hv, list) and len(hv) == 3:
            pts.append((float(e["t"]), [str(s).upper() for s in hv]))
    return sorted(pts, key=lambda p: p[0])


def _runs(series: list[tuple[float, list[str]]], si: int, end: float) -> dict[str, list[tuple[float, float]]]:
    """Merge equal consecutive states of component `si` into (start, width) spans, grouped by state."""
    out: dict[str, list[tuple[float, float]]] = {}
    k = 0
    while k < len(series):
        t0, state = series[k][0], series[k][1][si]
        j = k + 1
        while j < len(series) and series[j][1][si] == state:
            j += 1
        t1 = series[j][0] if j < len(series) else end
        if t1 > t0:
            out.setdefault(state, []).append((t0, t1 - t0))
        k = j
    return out


def fig_health(run: _Run) -> str:
    agents = _agents(run)
    end = float(run.summary.get("sim_time_s") or max((r["t"] for rows in run.traj.values() for r in rows), default=1.0))
    fig, ax = plt.subplots(figsize=(7.5, 0.75 * max(1, len(agents)) + 1.2))
    yticks, ylabels = [], []
    for ai, a in enumerate(agents):
        series = _health_series(run, a)
        for si in range(3):
            y = (len(agents) - 1 - ai) * 4 + (2 - si)
            yticks.append(y + 0.4)
            ylabels.append(f"{a} {SIGMA_LABELS[si]}")
            for state, spans in _runs(series, si, end).items():
                ax.broken_barh(spans, (y, 0.8), color=SIGMA_COLOURS.get(state, "#999"))
    for fault in run.summary.get("faults", []):
        ax.axvline(float(fault.get("onset_s", 0.0)), color="k", ls="--", lw=1)
    ax.set_yticks(yticks, ylabels, fontsize=8)
    ax.set_xlim(0, end)
    ax.set_xlabel("simulated time (s)")
    ax.set_title("Health vector per agent (dashed: fault onset)")
    ax.legend(handles=[Patch(color=c, label=s) for s, c in SIGMA_COLOURS.items()], loc="upper center",
              bbox_to_anchor=(0.5, -0.25), ncol=3, fontsize=8)  # fmt: skip
    return _png(fig)


# ---------------------------------------------------------------- html pieces


def _e(x: Any) -> str:
    return html.escape(str(x))


def _ms(v: float | None) -> str:
    return "—" if v is None else f"{v:.0f} ms" if v >= 10 else f"{v:.1f} ms"


ATTACK_KINDS = ("forged_health", "forged_bid", "replay")


def _kind_note(f: dict[str, Any], tilt_limit: float = 30.0) -> str:
    """Why a fault's table reads as it does: the §V-D budgets are for faults the FMU sees in its signals."""
    kind = str(f.get("kind"))
    why = []
    if kind in ATTACK_KINDS:
        why.append("An attack on the mesh, not a vehicle fault: nothing should be detected, enforced or reallocated; "
                   "see the rejection counters under Security.")  # fmt: skip
    elif kind in SILENT_KINDS:
        why.append("Noticed by a heartbeat timeout (TAU_TIMEOUT), so detection is expected to exceed the 50 ms budget "
                   "written for faults the FMU sees in its signals.")  # fmt: skip
    if not f.get("contained") and float(f.get("max_tilt_deg", 0)) >= tilt_limit:
        why.append(f"Not contained because the tilt reached {float(f['max_tilt_deg']):.1f}° (limit {tilt_limit:.0f}°).")
    return f"<p class=note>{' '.join(why)}</p>" if why else ""


def conops_html(faults: list[dict[str, Any]]) -> str:
    if not faults:
        return "<p>No faults were injected in this run.</p>"
    parts = []
    for i, f in enumerate(faults):
        hv = ", ".join(map(str, f.get("health_vector", [])))
        head = (f"<h3>Fault {i + 1}: {_e(f.get('kind'))} on agent {_e(_fault_agent(f))} at {float(f.get('onset_s', 0)):.3f} s"
                f" — {'contained' if f.get('contained') else '<span class=bad>NOT contained</span>'}, "
                f"H = ⟨{_e(hv)}⟩, max tilt {float(f.get('max_tilt_deg', 0)):.1f}°</h3>")  # fmt: skip
        rows = "".join(
            f"<tr><td>{_e(r.step)}</td><td>≤ {r.budget_ms:.0f} ms</td><td>{_ms(r.measured_ms)}</td>"
            f"<td class='{r.verdict.replace(' ', '-')}'>{r.verdict}</td></tr>"
            for r in conops_rows(f)
        )
        parts.append(head + _kind_note(f) + "<table class=conops><tr><th>step (paper §V-D)</th><th>paper budget</th>"
                     f"<th>measured after onset</th><th></th></tr>{rows}</table>")  # fmt: skip
    return "\n".join(parts)


def summary_html(s: dict[str, Any]) -> str:
    if not s:
        return "<p class=bad>summary.json is missing.</p>"
    cov, tasks, tg = s.get("coverage", {}), s.get("tasks", {}), s.get("targets", {})
    safety, sec = s.get("safety", {}), s.get("security", {})
    faults = s.get("faults", [])
    contained = sum(1 for f in faults if f.get("contained"))
    done = cov.get("complete_s")
    sep = float(safety.get("min_separation_m", 0))
    sep_s = f"{sep:.1f} m" if sep >= 0 else "n/a (fewer than two agents flew)"  # the runner writes -1 then
    cells = [
        ("Run", f"{s.get('mode')} · seed {s.get('seed')} · {s.get('agents')} agents · {float(s.get('sim_time_s', 0)):.1f} s simulated"
                f" in {float(s.get('wall_time_s', 0)):.1f} s wall ({float(s.get('real_time_factor', 0)):.1f}× real time)"),
        ("Coverage", f"{cov.get('cells_searched')}/{cov.get('cells_total')} cells = {100 * float(cov.get('fraction', 0)):.1f} %"
                     + (f", complete at {done:.1f} s" if done is not None else ", not complete")),
        ("Faults", f"{contained}/{len(faults)} contained"),
        ("Tasks", f"{tasks.get('auctions')} auctions, {tasks.get('orphaned')} orphaned, {tasks.get('duplicated')} duplicated"),
        ("Targets", f"{tg.get('found')}/{tg.get('total')} found" + (f", first at {tg['first_found_s']:.1f} s" if tg.get("first_found_s") is not None else "")),
        ("Safety", f"{safety.get('crashes')} crashes, {safety.get('geofence_breaches')} geofence breaches, min separation "
                   f"{sep_s}, {safety.get('spurious_enforcements')} spurious enforcements"),
        ("Security (rejected)", f"{sec.get('rejected_unsigned')} unsigned, {sec.get('rejected_bad_signature')} bad signature, "
                                f"{sec.get('rejected_replay')} replayed, {sec.get('rejected_smi_auth')} SMI authentication"),
    ]  # fmt: skip
    return "<table class=summary>" + "".join(f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in cells) + "</table>"


def agents_html(run: _Run) -> str:
    """Per agent: distance flown, time not NOMINAL, final mode, task and battery (from trajectory.csv)."""
    rows = []
    for a in _agents(run):
        tr = run.traj.get(a, [])
        if not tr:
            rows.append(f"<tr><td>{_e(a)}</td><td colspan=5>no samples</td></tr>")
            continue
        dist = sum(math.dist((p["north"], p["east"]), (q["north"], q["east"])) for p, q in zip(tr, tr[1:], strict=False))
        off = sum(q["t"] - p["t"] for p, q in zip(tr, tr[1:], strict=False) if any(p.get(k) != "NOMINAL" for k in SIGMA_NAMES))
        last = tr[-1]
        rows.append(f"<tr><td>{_e(a)}</td><td>{dist:.0f} m</td><td>{off:.1f} s</td><td>{_e(last.get('mode', ''))}</td>"
                    f"<td>{_e(last.get('task', '') or '—')}</td><td>{100 * last['battery_soc']:.0f} %</td></tr>")  # fmt: skip
    return ("<table class=agents><tr><th>agent</th><th>distance flown</th><th>time not NOMINAL</th><th>final mode</th>"
            "<th>final task</th><th>battery at end</th></tr>" + "".join(rows) + "</table>")  # fmt: skip


def events_html(events: list[dict[str, Any]], limit: int = 400) -> str:
    rows = []
    for e in events[:limit]:
        rest = {k: v for k, v in e.items() if k not in ("t", "agent", "event")}
        rows.append(f"<tr><td>{float(e.get('t', 0)):.3f}</td><td>{_e(e.get('agent') or '')}</td><td>{_e(e.get('event'))}</td>"
                    f"<td><code>{_e(json.dumps(rest, separators=(',', ':')))[:300]}</code></td></tr>")  # fmt: skip
    more = f"<p>… {len(events) - limit} more in events.jsonl</p>" if len(events) > limit else ""
    return (f"<details><summary>{len(events)} events</summary><table class=events><tr><th>t (s)</th><th>agent</th>"
            f"<th>event</th><th>fields</th></tr>{''.join(rows)}</table>{more}</details>")  # fmt: skip


_HINTS = (
    (".tlog", "MAVLink telemetry: <code>mavlogdump.py FILE</code> or MAVExplorer"),
    ("smi_", "SMI capture (candump -L format): <code>python -m cantools decode swarm_proto/smi.dbc &lt; FILE</code>"),
    ("events.jsonl", "one JSON event per line"),
    ("summary.json", "the machine-readable result (DESIGN.md §5)"),
)


def files_html(folder: RunFolder) -> str:
    """What else the folder holds and how to open it."""
    rows = []
    for p in sorted(folder.path.iterdir()):
        if not p.is_file() or p.name.endswith(".tmp") or p.name == "report.html":
            continue
        hint = next((h for key, h in _HINTS if key in p.name), "")
        rows.append(f"<tr><td><code>{_e(p.name)}</code></td><td>{p.stat().st_size / 1024:.1f} kB</td><td>{hint}</td></tr>")
    return "<table class=files><tr><th>file</th><th>size</th><th>open with</th></tr>" + "".join(rows) + "</table>"


CSS = """body{font-family:sans-serif;margin:1.5em auto;max-width:980px;color:#222}
h1{font-size:1.5em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:1.4em}h3{font-size:1em}
table{border-collapse:collapse;margin:.4em 0}td,th{border:1px solid #ccc;padding:.25em .6em;text-align:left;font-size:.9em}
th{background:#f3f3f3}.within{color:#1a7f1a;font-weight:bold}.over,.bad{color:#c00;font-weight:bold}
.not-reached{color:#888}.note{color:#555;font-style:italic}img{max-width:100%;border:1px solid #eee}code{font-size:.85em}"""


def build_report_html(run_dir: str | os.PathLike[str]) -> str:
    run = _load(run_dir)
    s = run.summary
    title = f"{s.get('scenario') or run.geo.get('scenario') or run.folder.path.name}"
    imgs = [("Map of paths and sectors", fig_map(run)), ("Coverage over time", fig_coverage(run)),
            ("Health-vector timeline", fig_health(run))]  # fmt: skip
    body = [f"<h1>Swarm SITL run: {_e(title)}</h1>", f"<p>Run folder <code>{_e(run.folder.path)}</code></p>",
            "<h2>Summary</h2>", summary_html(s), agents_html(run), "<h2>ConOps timing (paper §V-D)</h2>", conops_html(s.get("faults", []))]  # fmt: skip
    for name, b64 in imgs:
        body.append(f"<h2>{_e(name)}</h2><img alt='{_e(name)}' src='data:image/png;base64,{b64}'>")
    body += ["<h2>Events</h2>", events_html(run.events), "<h2>Files in this run folder</h2>", files_html(run.folder)]
    return (f"<!DOCTYPE html>\n<html lang=en><head><meta charset=utf-8><title>{_e(title)} — swarm-sitl report</title>"
            f"<style>{CSS}</style></head><body>\n" + "\n".join(body) + "\n</body></html>\n")  # fmt: skip


def write_report(run_dir: str | os.PathLike[str]) -> Path:
    out = RunFolder.open(run_dir).report
    tmp = out.with_suffix(".html.tmp")
    tmp.write_text(build_report_html(run_dir), encoding="utf-8")
    os.replace(tmp, out)
    return out


if __name__ == "__main__":
    import sys

    for d in sys.argv[1:]:
        print(write_report(d))
