"""Scenario files: every built-in loads, broken files are refused with file, field and reason."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from swarm_proto.faults import FaultKind
from swarm_sitl.scenario import (
    DEFAULT_SCENARIO,
    FAULT_KINDS,
    ScenarioError,
    agent_id,
    agent_index,
    geo_to_local,
    list_scenarios,
    load_scenario,
    local_to_geo,
    parse_scenario,
    point_in_polygon,
    with_agents,
    with_overrides,
)

REQUIRED = {
    "conops-motor-fault", "gnss-degradation", "link-loss", "battery-sag", "scm-crash",
    "scm-rogue-setpoints", "agent-loss", "mass-rtb", "forged-health",
}  # fmt: skip

MINIMAL = """
name = "t"
duration_s = 100
[agents]
count = 3
[[faults]]
t_s = 10
agent = "B"
kind = "motor_off"
instance = 2
"""


def test_all_required_builtins_exist_and_load() -> None:
    names = set(list_scenarios())
    assert names >= REQUIRED
    for n in names:
        sc = load_scenario(n)
        assert sc.name == n
        assert 60 <= sc.duration_s <= 300  # modest, so lockstep runs finish quickly
        # geofence-wind: the wind is the hazard; the OD&CAS encounters: the re-taskings that set them up;
        # odcas-mass-rtb: the companions' own return threshold ([params.planner] BAT_CRIT_THR)
        assert sc.faults or sc.retasks or n in ("geofence-wind", "odcas-mass-rtb"), f"{n} injects nothing"
        for f in sc.faults:
            assert f.kind in FAULT_KINDS and 0 <= f.agent < sc.agents.count and f.t_s < sc.duration_s


def test_default_is_the_papers_conops() -> None:
    sc = load_scenario(DEFAULT_SCENARIO)
    assert sc.agents.count == 4 and sc.agent_ids == ["A", "B", "C", "D"]
    (f,) = sc.faults
    assert (f.agent_id, f.vehicle_kind, f.instance, f.magnitude) == ("D", FaultKind.MOTOR_EFFICIENCY, 5, 0.4)
    # Homes are distinct and outside nothing: the geofence contains homes and the whole area.
    fence = sc.geofence_polygon()
    assert len(set(sc.homes())) == 4
    assert all(point_in_polygon(p, fence) for p in sc.homes() + list(sc.area.polygon))
    assert all(point_in_polygon(p, sc.area.polygon) for p in sc.target_positions())
    assert sc.sector_count == 4


def test_load_by_path_and_minimal_defaults(tmp_path: Path) -> None:
    p = tmp_path / "mine.toml"
    p.write_text(MINIMAL)
    sc = load_scenario(p)
    assert sc.agents.count == 3 and sc.faults[0].agent == 1 and sc.faults[0].kind == "motor_off"
    assert sc.duration_s == 100.0 and sc.source.endswith("mine.toml")


def _err(text: str, tmp_path: Path) -> ScenarioError:
    p = tmp_path / "x.toml"
    p.write_text(text)
    with pytest.raises(ScenarioError) as ei:
        load_scenario(p)
    return ei.value


@pytest.mark.parametrize(
    ("edit", "field", "reason"),
    [
        (('kind = "motor_off"', 'kind = "motr"'), "faults[0].kind", "unknown kind 'motr' (expected one of motor_efficiency"),
        (('agent = "B"', 'agent = "Q"'), "faults[0].agent", "agent 'Q' does not exist"),
        (("t_s = 10", "t_s = 500"), "faults[0].t_s", "after the end of the run"),
        (("instance = 2", "instance = 9"), "faults[0].instance", "motor 1..6"),
        # a motor fault has no end in any runtime: a duration would be silently ignored, so it is refused
        (("instance = 2", "instance = 2\nduration_s = 5"), "faults[0].duration_s", "motor_off lasts to the end of the run"),
        (("count = 3", "count = 0"), "agents.count", "out of range"),
        (("count = 3", 'count = "three"'), "agents.count", "expected an integer"),
        (("duration_s = 100", "duratoin_s = 100"), "duratoin_s", "unknown key"),
        (("instance = 2", "instance = 2\ncolour = 1"), "faults[0].colour", "unknown key"),
        (("[agents]", "[agents]\nlayout = 'spiral'"), "agents.layout", "unknown layout 'spiral'"),
        (("[agents]", "[wind]\nn = 99\n[agents]"), "wind.n", "out of range"),
        (("[agents]", "[area]\npolygon = [[0, 0], [1]]\n[agents]"), "area.polygon[1]", "pair of numbers"),
        (("[agents]", "[geofence]\nalt_min_m = 50\nalt_max_m = 10\n[agents]"), "geofence.alt_max_m", "above alt_min_m"),
        (("[agents]", "[params.fmu]\nV_SAFE = 'fast'\n[agents]"), "params.fmu.V_SAFE", "expected a number"),
        (("[agents]", "[params.autopilot]\nX = 1\n[agents]"), "params.autopilot", "unknown key"),
        (("[agents]", "[params.fmu]\nV_SAF = 2\n[agents]"), "params.fmu.V_SAF", "unknown fmu parameter (expected one of"),
        (("[agents]", "[params.vehicle]\nMIS_TAKEOFF_ALT = 9000\n[agents]"), "params.vehicle.MIS_TAKEOFF_ALT", "out of range"),
    ],
)
def test_broken_files_name_file_field_and_reason(tmp_path: Path, edit: tuple[str, str], field: str, reason: str) -> None:
    e = _err(MINIMAL.replace(*edit), tmp_path)
    assert e.field == field
    assert reason in e.reason
    line = f"{type(e).__name__}: {e}"
    assert "\n" not in line
    assert line.startswith("ScenarioError: ") and "x.toml: " + field + ": " in line


def test_toml_syntax_error_is_one_line(tmp_path: Path) -> None:
    e = _err("name = \n", tmp_path)
    assert e.field == "toml" and "line 1" in e.reason and "\n" not in str(e)


def test_unknown_builtin_lists_the_known_ones() -> None:
    with pytest.raises(ScenarioError) as ei:
        load_scenario("no-such-scenario")
    assert "conops-motor-fault" in ei.value.reason


def test_polygon_in_latlon_is_converted_to_local_metres() -> None:
    sc = load_scenario(DEFAULT_SCENARIO)
    corners = [local_to_geo(sc.origin, n, e) for n, e in sc.area.polygon]
    text = "[area]\npolygon_latlon = [" + ", ".join(f"[{la!r}, {lo!r}]" for la, lo in corners) + "]\n"
    got = parse_scenario(text).area.polygon
    for (n0, e0), (n1, e1) in zip(sc.area.polygon, got, strict=True):
        assert math.isclose(n0, n1, abs_tol=1e-6) and math.isclose(e0, e1, abs_tol=1e-6)
    with pytest.raises(ScenarioError, match="not both"):
        parse_scenario(text.replace("[area]\n", "[area]\npolygon = [[0,0],[0,1],[1,1]]\n"))


def test_geo_round_trip_and_scale() -> None:
    sc = load_scenario(DEFAULT_SCENARIO)
    lat, lon = local_to_geo(sc.origin, 111.0, 0.0)
    assert math.isclose(lat - sc.origin.lat, 0.000997, rel_tol=0.01)  # ~111 km per degree
    n, e = geo_to_local(sc.origin, *local_to_geo(sc.origin, 123.4, -56.7))
    assert math.isclose(n, 123.4, abs_tol=1e-6) and math.isclose(e, -56.7, abs_tol=1e-6)


def test_agent_ids_round_trip() -> None:
    assert [agent_id(i) for i in (0, 3, 25, 26, 27)] == ["A", "D", "Z", "AA", "AB"]
    assert all(agent_index(agent_id(i)) == i for i in range(800))
    with pytest.raises(ValueError):
        agent_index("A1")


def test_with_agents_regenerates_homes_and_drops_missing_faults() -> None:
    sc = load_scenario(DEFAULT_SCENARIO)
    big = with_agents(sc, 9)
    assert big.agent_ids[-1] == "I" and len(set(big.homes())) == 9 and big.sector_count == 9
    assert big.faults == sc.faults and not big.notes
    small = with_agents(sc, 2)
    assert small.faults == () and "agent D dropped" in small.notes[0]
    with pytest.raises(ScenarioError):
        with_agents(sc, 0)


def test_homes_keep_their_spacing_in_every_layout() -> None:
    for layout in ("line", "grid", "circle"):
        sc = parse_scenario(f"[agents]\ncount = 10\nlayout = '{layout}'\nspacing_m = 5\n")
        homes = sc.homes()
        d = min(math.dist(a, b) for i, a in enumerate(homes) for b in homes[i + 1 :])
        assert d >= 5.0 - 1e-6, layout


def test_known_parameters_are_accepted() -> None:
    sc = parse_scenario("[params.fmu]\nV_SAFE = 1.5\nEPS_RPM = 200\n[params.vehicle]\nMIS_TAKEOFF_ALT = 15\n[params.planner]\nW_D = 2\n")
    assert sc.params.fmu == {"V_SAFE": 1.5, "EPS_RPM": 200.0} and sc.params.vehicle == {"MIS_TAKEOFF_ALT": 15.0}
    assert sc.params.planner == {"W_D": 2.0}


def test_overrides() -> None:
    sc = load_scenario(DEFAULT_SCENARIO)
    short = with_overrides(sc, seed=7, duration_s=30.0)
    assert short.seed == 7 and short.duration_s == 30.0 and short.faults == () and short.notes
    assert with_overrides(sc, duration_s=100.0).faults == sc.faults


def test_scenario_to_toml_round_trips_every_builtin_and_overrides() -> None:
    from dataclasses import replace

    from swarm_sitl.scenario import Params, Targets, scenario_to_toml

    for n in list_scenarios():
        sc = with_agents(load_scenario(n), 6)
        assert replace(parse_scenario(scenario_to_toml(sc)), source=sc.source, notes=sc.notes) == sc, n
    odd = replace(load_scenario(DEFAULT_SCENARIO), description='say "hi" \\ bye', targets=Targets(1, ((30.0, 1.0),)),
                  params=Params({"V_SAFE": 2.0}, {}, {"LAMBDA_DEG": 3.5}))  # fmt: skip
    assert replace(parse_scenario(scenario_to_toml(odd)), source=odd.source) == odd


def test_run_folder_keeps_the_scenario_as_flown(tmp_path: Path) -> None:
    from swarm_sitl.runfolder import RunFolder

    sc = with_agents(load_scenario(DEFAULT_SCENARIO), 2)
    p = RunFolder.create(tmp_path / "r", sc.name).save_scenario(sc)
    text = p.read_text()
    assert "# note: fault motor_efficiency" in text
    again = load_scenario(p)
    assert again.agents.count == 2 and again.faults == ()


def test_every_fmu_parameter_has_a_range_and_a_detector_cannot_be_switched_off_from_a_file() -> None:
    from dataclasses import fields

    from fmu_gateway.params import FmuParams
    from swarm_sitl.scenario import FMU_PARAM_RANGES

    p = FmuParams()
    assert {f.name for f in fields(FmuParams)} == set(FMU_PARAM_RANGES)
    assert all(lo <= getattr(p, k) <= hi for k, (lo, hi) in FMU_PARAM_RANGES.items())
    for field_, value in (("N_PERSIST_CMDMON", "1e6"), ("EPS_INV", "1e300"), ("N_PERSIST_FROZEN", "0"),
                          ("SOC_JUMP", "nan"), ("FMU_GF_MARGIN", "-1.0")):
        with pytest.raises(ScenarioError, match=rf"params\.fmu\.{field_}"):
            parse_scenario(f"[params.fmu]\n{field_} = {value}\n", "x.toml")
