"""The geofence scenarios (issue 13, Geofence containment and Navigation), flown in lockstep: one agent, 60 s.

- geofence-gnss-drift: both receivers of A drift together 0.5 m/s west (gnss_bias instance 99): the pair
  stays consistent, the NAV holds its track, the vehicle walks east toward the fence 15 m away; the FMU's
  inertial check (fmu_gateway.nav_consistency) finds the NAV off the inertial track, sigma_nav FAILED, C_nav
  lands A, and A touches down inside the fence.
- geofence-wind: a 23 m/s wind gusting 4 m/s (beyond what the 28 deg tilt limit holds) blows A past the flight
  core's fence (GF_MAX_HOR_DIST 26 m); GF_ACTION 3 returns it (docs/scenarios.md: it makes no headway).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import pytest

from swarm_sitl.runner import run_lockstep
from swarm_sitl.scenario import ScenarioError, load_scenario, parse_scenario

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"


def _fly(name: str, tmp: Path) -> tuple[dict[str, Any], list[dict[str, Any]], list[dict[str, str]]]:
    s = run_lockstep(load_scenario(name), tmp / "run", tmp / "keys", report=False)
    folder = Path(s["_folder"])
    events = [json.loads(line) for line in (folder / "events.jsonl").read_text().splitlines() if line]
    with open(folder / "trajectory.csv") as fh:
        traj = list(csv.DictReader(fh))
    return s, events, traj


@pytest.fixture(scope="module")
def drift(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], list[dict[str, Any]], list[dict[str, str]]]:
    return _fly("geofence-gnss-drift", tmp_path_factory.mktemp("drift"))


def test_gnss_bias_reaches_both_receivers_from_a_scenario_file() -> None:
    sc = load_scenario("geofence-gnss-drift")
    assert sc.faults[0].kind == "gnss_bias" and sc.faults[0].instance == 99  # 27 x 10 deg + 72: both receivers
    text = (SCENARIOS / "geofence-gnss-drift.toml").read_text()
    with pytest.raises(ScenarioError, match="instance"):
        parse_scenario(text.replace("instance = 99", "instance = 108"))
    with pytest.raises(ScenarioError, match="instance"):
        parse_scenario(text.replace('kind = "gnss_bias"', 'kind = "gnss_off"').replace("instance = 99", "instance = 65"))


@pytest.mark.slow
def test_common_mode_drift_is_caught_by_the_inertial_check_and_lands_inside_the_fence(drift) -> None:
    s, events, traj = drift
    f = s["faults"][0]
    assert f["kind"] == "gnss_bias" and f["health_vector"] == ["FAILED", "NOMINAL", "NOMINAL"] and f["contained"]
    # 0.5 m/s against K_INS x sqrt(2 EPH^2 + sigma_ins(10 s)^2) = 2.8 m: about 6 s (bench/bench_nav_inertial.py)
    assert 4.0 <= f["detected_s"] - f["onset_s"] <= 10.0
    det = [e for e in events if e["event"] == "detection" and e.get("source") == "fmu"]
    assert [e["fault"] for e in det] == ["NAV_INCONSISTENT"]  # not GNSS_CHANNEL: the pair stayed consistent
    assert any(e["event"] == "supervisory_applied" and e.get("action") == "LAND" for e in events)
    assert s["safety"]["geofence_breaches"] == 0 and s["safety"]["crashes"] == 0
    assert s["safety"]["spurious_enforcements"] == 0
    # The vehicle really walked toward the east edge (15 m from the lane) and came down short of it.
    east = [float(r["east"]) for r in traj if float(r["t"]) >= f["onset_s"]]
    landed = [float(r["east"]) for r in traj if float(r["t"]) >= s["sim_time_s"] - 1.0 and float(r["alt"]) < 0.2]
    assert landed and 8.0 < max(east) < 15.0


@pytest.mark.slow
def test_wind_beyond_what_the_vehicle_holds_trips_the_flight_fence_which_returns_it(tmp_path: Path) -> None:
    s, events, traj = _fly("geofence-wind", tmp_path)
    trip = [e for e in events if e["event"] == "statustext" and "Geofence: max distance 26 m exceeded" in e["text"]]
    assert trip, "the flight core's fence (GF_MAX_HOR_DIST) never tripped"
    t0 = trip[0]["t"]
    # The true position was past the cylinder (within the navigation error) when it tripped, and not before 20 s.
    at = min(traj, key=lambda r: abs(float(r["t"]) - t0))
    assert t0 > 20.0 and math.hypot(float(at["north"]), float(at["east"])) > 25.0
    # GF_ACTION 3: return, held while outside (the companion's OFFBOARD does not take it back).
    after = [r["mode"] for r in traj if float(r["t"]) > t0 + 0.5]
    assert after and set(after) == {"AUTO_RTL"}
    assert s["safety"]["crashes"] == 0
