"""Live terminal dashboard (rich) of a running swarm, fed by a snapshot callable.

Public API:
- `AgentView(id, mode, health, task, battery_soc, link, armed=True, alive=True, position=None)` and
  `SwarmView(t, agents, coverage, events=(), title="", real_time_factor=None)`: what one frame shows.
  `health` is (σ_nav, σ_prop, σ_comm) as strings or enums (their `.name`); `link` a short text ("ok 12 ms").
- `render(view) -> rich renderable` (a Group: agents table, coverage bar, last events).
- `render_text(view, width=110) -> str`: one frame as plain text (tests, logs).
- `run_dashboard(snapshot, stop, refresh_hz=4.0, console=None, max_s=None) -> int`: rich.Live loop until
  `stop()` is true (or `max_s` wall seconds); returns frames drawn. A snapshot that raises is shown as an
  error line, not a crash: the dashboard must never take the run down.
"""

from __future__ import annotations

import io
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from rich.console import Console, Group, RenderableType
from rich.live import Live
from rich.panel import Panel
from rich.progress_bar import ProgressBar
from rich.table import Table
from rich.text import Text

SIGMA_STYLE = {"NOMINAL": "bold green", "DEGRADED": "bold yellow", "FAILED": "bold red"}
SIGMA_SHORT = {"NOMINAL": "NOM", "DEGRADED": "DEG", "FAILED": "FAIL"}


@dataclass(frozen=True)
class AgentView:
    id: str
    mode: str
    health: Sequence[Any]
    task: str
    battery_soc: float
    link: str
    armed: bool = True
    alive: bool = True
    position: tuple[float, float, float] | None = None  # north, east, alt


@dataclass(frozen=True)
class SwarmView:
    t: float
    agents: Sequence[AgentView]
    coverage: float  # 0..1
    events: Sequence[str] = field(default_factory=tuple)
    title: str = ""
    real_time_factor: float | None = None


def _sigma_text(health: Sequence[Any]) -> Text:
    out = Text()
    for i, s in enumerate(list(health)[:3]):
        name = str(getattr(s, "name", s)).upper()
        if i:
            out.append(" ")
        out.append(SIGMA_SHORT.get(name, name[:4]), style=SIGMA_STYLE.get(name, "white"))
    return out


def _battery(soc: float) -> Text:
    style = "green" if soc > 0.4 else "yellow" if soc > 0.2 else "bold red"
    return Text(f"{100 * soc:5.1f} %", style=style)


def _agents_table(view: SwarmView) -> Table:
    tbl = Table(expand=True, header_style="bold", pad_edge=False)
    for col, just in (("agent", "left"), ("mode", "left"), ("health ⟨nav prop comm⟩", "left"), ("task", "left"),
                      ("battery", "right"), ("link", "left"), ("position n/e/alt", "right")):  # fmt: skip
        tbl.add_column(col, justify=just, no_wrap=True)  # type: ignore[arg-type]
    for a in view.agents:
        mode = Text(a.mode if a.alive else "LOST", style="" if a.alive else "bold red")
        if a.alive and not a.armed:
            mode.append(" (disarmed)", style="dim")
        pos = "—" if a.position is None else f"{a.position[0]:6.1f} {a.position[1]:6.1f} {a.position[2]:5.1f}"
        tbl.add_row(Text(a.id, style="bold"), mode, _sigma_text(a.health), a.task or "—", _battery(a.battery_soc), a.link, pos)
    return tbl


def render(view: SwarmView) -> RenderableType:
    head = Text(f"{view.title or 'swarm-sitl'}   t = {view.t:7.1f} s", style="bold")
    if view.real_time_factor is not None:
        head.append(f"   {view.real_time_factor:.1f}× real time", style="dim")
    cov = Table.grid(padding=(0, 1))
    cov.add_column(no_wrap=True)
    cov.add_column(ratio=1)
    cov.add_column(no_wrap=True)
    frac = min(max(view.coverage, 0.0), 1.0)
    cov.add_row("coverage", ProgressBar(total=1.0, completed=frac), f"{100 * frac:5.1f} %")
    ev = Text("\n".join(view.events[-8:]) if view.events else "(no events yet)", style="" if view.events else "dim")
    return Group(head, _agents_table(view), cov, Panel(ev, title="last events", title_align="left", border_style="dim"))


def render_text(view: SwarmView, width: int = 110) -> str:
    console = Console(record=True, width=width, force_terminal=False, color_system=None, file=io.StringIO())
    console.print(render(view))
    return console.export_text()


def run_dashboard(
    snapshot: Callable[[], SwarmView], stop: Callable[[], bool], refresh_hz: float = 4.0,
    console: Console | None = None, max_s: float | None = None,
) -> int:  # fmt: skip
    period = 1.0 / max(refresh_hz, 0.1)
    t_end = None if max_s is None else time.monotonic() + max_s
    frames = 0

    def frame() -> RenderableType:
        try:
            return render(snapshot())
        except Exception as e:  # noqa: BLE001 — the dashboard must not take the run down
            return Text(f"dashboard: snapshot failed: {type(e).__name__}: {e}", style="bold red")

    with Live(frame(), console=console, refresh_per_second=refresh_hz, transient=False) as live:
        frames = 1
        while not stop() and (t_end is None or time.monotonic() < t_end):
            time.sleep(period)
            live.update(frame())
            frames += 1
    return frames
