"""The live dashboard: one frame rendered to text shows every agent's state, the coverage and events."""

from __future__ import annotations

import enum
import io

from rich.console import Console

from swarm_sitl.dashboard import AgentView, SwarmView, render_text, run_dashboard


class Sigma(enum.Enum):
    NOMINAL = 0
    DEGRADED = 1
    FAILED = 2


def view(t: float = 61.0) -> SwarmView:
    agents = [
        AgentView("A", "OFFBOARD", ("NOMINAL", "NOMINAL", "NOMINAL"), "sector 0+3", 0.81, "ok 11 ms", position=(40.0, -30.0, 20.0)),
        AgentView("B", "OFFBOARD", (Sigma.NOMINAL, Sigma.NOMINAL, Sigma.NOMINAL), "sector 1", 0.79, "ok 12 ms"),
        AgentView("C", "AUTO_RTL", ("NOMINAL", "NOMINAL", "FAILED"), "rtb", 0.15, "lost 3.2 s"),
        AgentView("D", "OFFBOARD", (Sigma.NOMINAL, Sigma.DEGRADED, Sigma.NOMINAL), "relay", 0.77, "ok 9 ms"),
        AgentView("E", "", ("NOMINAL",) * 3, "", 0.5, "—", alive=False),
    ]
    return SwarmView(t, agents, 0.425, events=[f"{t - 1:.3f} D health_change ⟨NOM DEG NOM⟩", "60.410 * reallocated"],
                     title="conops-motor-fault", real_time_factor=12.5)  # fmt: skip


def test_one_frame_shows_agents_health_coverage_and_events() -> None:
    text = render_text(view())
    lines = text.splitlines()
    cells = [[c.strip() for c in ln.strip("│").split("│")] for ln in lines if ln.startswith("│")]
    row = {c[0]: " | ".join(c) for c in cells if c[0] in ("A", "B", "C", "D", "E")}
    assert set(row) == {"A", "B", "C", "D", "E"}
    assert "NOM DEG NOM" in row["D"] and "relay" in row["D"]
    assert "NOM NOM FAIL" in row["C"] and "AUTO_RTL" in row["C"] and "15.0 %" in row["C"] and "lost 3.2 s" in row["C"]
    assert "LOST" in row["E"]
    assert "40.0" in row["A"] and "-30.0" in row["A"]
    assert "coverage" in text and "42.5 %" in text and "12.5× real time" in text
    assert "reallocated" in text and "t =    61.0 s" in text


def test_live_loop_draws_until_stopped_and_survives_a_bad_snapshot() -> None:
    out = io.StringIO()
    console = Console(file=out, width=100, force_terminal=False, color_system=None)
    calls = {"n": 0}

    def snap() -> SwarmView:
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("world busy")
        return view(float(calls["n"]))

    frames = run_dashboard(snap, stop=lambda: calls["n"] >= 4, refresh_hz=50.0, console=console, max_s=5.0)
    assert frames == 4 and calls["n"] == 4
    assert "conops-motor-fault" in out.getvalue()
