"""report.html rebuilt from a run folder alone: it parses, embeds the plots, and shows the ConOps table."""

from __future__ import annotations

import base64
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import pytest

from swarm_sitl.report import conops_rows, write_report
from swarm_sitl.runfolder import EventLog, FaultResult, Recorder, RunFolder, Summary, write_summary
from swarm_sitl.scenario import load_scenario

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def make_run(root: Path) -> RunFolder:
    """A small run as the world would record it: four agents sweep their sectors, D's motor 5 fails at 60 s."""
    sc = load_scenario("conops-motor-fault")
    folder = RunFolder.create(root / "run", sc.name)
    # Sectors as the planner makes them: runs of 10 m cells, two columns each.
    sector_cells = [[(25.0 + 10 * r, -35.0 + 10 * c) for c in (2 * k, 2 * k + 1) for r in range(8)] for k in range(4)]
    homes = sc.homes()
    with Recorder(folder, min_interval_s=0.5) as rec, EventLog(folder.events) as ev:
        rec.geometry_from_scenario(sc, sector_cells=sector_cells)
        rec.searched_cells([c for cells in sector_cells[:3] for c in cells])
        ev.emit(60.0, "D", "fault_onset", kind="motor_efficiency", instance=5, magnitude=0.4)
        ev.emit(60.032, "D", "health_change", health_vector=["NOMINAL", "DEGRADED", "NOMINAL"])
        for k in range(0, 1201):
            t = k * 0.1
            for i, a in enumerate(sc.agent_ids):
                lane_e = -35 + 20 * i + (10 if (t // 16) % 2 else 0)
                north = 20 + (t % 16) * 5 if t > 4 else homes[i][0] + t * 5
                east = lane_e if t > 4 else homes[i][1]
                degraded = a == "D" and t >= 60.032
                if degraded:
                    north, east = 20.0, -5.0 + 20 * i  # D holds as a relay
                hv = ("NOMINAL", "DEGRADED" if degraded else "NOMINAL", "NOMINAL")
                rec.sample(t, a, north, east, 20.0, "OFFBOARD", hv, "relay" if degraded else f"sector {i}", 1 - t / 600)
            rec.coverage(t, min(1.0, t / 110))
    s = Summary(scenario=sc.name, mode="lockstep", seed=1, agents=4, sim_time_s=120.0, wall_time_s=8.0, real_time_factor=15.0)
    s.faults.append(FaultResult(3, "motor_efficiency", 60.0, 60.032, 60.064, 60.18, 60.71, ["NOMINAL", "DEGRADED", "NOMINAL"], True, 3.1))
    s.coverage.cells_total, s.coverage.cells_searched, s.coverage.fraction, s.coverage.complete_s = 64, 64, 1.0, 110.0
    s.tasks.auctions = 5
    s.safety.min_separation_m = 5.9
    s.security.rejected_unsigned = 2
    write_summary(folder, s)
    return folder


class _Collect(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.imgs: list[str] = []
        self.text: list[str] = []
        self.tags: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.tags.append(tag)
        if tag == "img":
            self.imgs.append(dict(attrs).get("src") or "")

    def handle_data(self, data: str) -> None:
        self.text.append(data)


def test_report_parses_and_embeds_three_pngs(tmp_path: Path) -> None:
    folder = make_run(tmp_path)
    out = write_report(folder.path)
    assert out == folder.report and out.exists()
    p = _Collect()
    p.feed(out.read_text(encoding="utf-8"))
    assert len(p.imgs) == 3
    for src in p.imgs:
        assert src.startswith("data:image/png;base64,")
        png = base64.b64decode(src.split(",", 1)[1])
        assert png.startswith(PNG_MAGIC) and len(png) > 10_000  # a real plot, not an empty canvas
    text = " ".join(p.text)
    for needle in ("Detect", "≤ 50 ms", "32 ms", "≤ 100 ms", "64 ms", "≤ 200 ms", "180 ms", "≤ 500 ms", "710 ms",
                   "over", "contained", "64/64 cells", "2 unsigned", "motor_efficiency on agent D", "distance flown", "relay"):  # fmt: skip
        assert needle in text, needle
    assert "table" in p.tags
    assert "trajectory.csv" in text and "summary.json" in text  # the files section lists what else is there


def test_report_from_a_folder_with_only_a_summary(tmp_path: Path) -> None:
    folder = RunFolder.create(tmp_path / "bare", "x")
    write_summary(folder, Summary(scenario="x", mode="realtime", seed=0, agents=2))
    html = write_report(folder.path).read_text(encoding="utf-8")
    assert "no trajectory recorded" not in html  # that note is drawn into the map PNG, not the text
    assert html.count("data:image/png;base64,") == 3 and "No faults were injected" in html


def test_conops_rows_measure_from_onset() -> None:
    rows = conops_rows({"onset_s": 10.0, "detected_s": 10.04, "enforced_s": 10.2, "propagated_s": None, "reallocated_s": 10.3})
    assert [r.verdict for r in rows] == ["within", "over", "not reached", "within"]
    assert rows[0].budget_ms == 50 and abs((rows[0].measured_ms or 0) - 40.0) < 1e-6


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(CHROMIUM is None, reason="no chromium: headless screenshot of report.html not checked")
def test_report_renders_in_headless_chromium(tmp_path: Path) -> None:
    folder = make_run(tmp_path)
    out = write_report(folder.path)
    shot = tmp_path / "shot.png"
    cmd = [str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}", "--window-size=1000,3200",
           out.resolve().as_uri()]  # fmt: skip
    subprocess.run(cmd, check=False, capture_output=True, timeout=60)
    assert shot.exists() and shot.read_bytes().startswith(PNG_MAGIC) and shot.stat().st_size > 50_000


def test_health_timeline_takes_the_agents_own_health_events(tmp_path: Path) -> None:
    from swarm_sitl.report import _health_series, _load

    folder = RunFolder.create(tmp_path / "ev", "x")
    with EventLog(folder.events) as ev:
        ev.emit(1.0, 3, "fmu_detection", health=["NOMINAL", "DEGRADED", "NOMINAL"])  # agent as index (D)
        ev.emit(1.1, 0, "peer_health", peer=3, health=["NOMINAL", "DEGRADED", "NOMINAL"])  # A's belief about D
        ev.emit(2.0, "D", "health_change", health_vector=["FAILED", "DEGRADED", "NOMINAL"])
    run = _load(folder.path)
    assert _health_series(run, "D") == [(1.0, ["NOMINAL", "DEGRADED", "NOMINAL"]), (2.0, ["FAILED", "DEGRADED", "NOMINAL"])]
    assert _health_series(run, "A") == []


def test_conops_notes_explain_attacks_timeouts_and_tilt() -> None:
    from swarm_sitl.report import conops_html

    base = {"agent": 0, "onset_s": 1.0, "detected_s": None, "enforced_s": None, "propagated_s": None,
            "reallocated_s": None, "health_vector": ["NOMINAL"] * 3, "contained": True, "max_tilt_deg": 2.0}  # fmt: skip
    assert "An attack on the mesh" in conops_html([{**base, "kind": "forged_health"}])
    assert "heartbeat timeout" in conops_html([{**base, "kind": "agent_loss"}])
    html = conops_html([{**base, "kind": "scm_rogue_setpoint", "contained": False, "max_tilt_deg": 33.8}])
    assert "tilt reached 33.8°" in html and "NOT contained" in html
    assert "class=note" not in conops_html([{**base, "kind": "motor_efficiency"}])
