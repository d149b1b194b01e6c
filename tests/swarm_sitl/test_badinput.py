"""Bad input (issue 12): every probe gets one line naming source, field and reason (exit 2), never a
traceback, a silently wrong run or a folder outside runs/. Scenario files and CLI values meet the same
limits (one validation layer, swarm_sitl.scenario), and hypothesis fuzzes both."""

from __future__ import annotations

import contextlib
import io
import math
import os
import subprocess
import sys
import tracemalloc
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fmu_gateway.params import FmuParams
from swarm_sitl.scenario import (
    MAX_AGENTS,
    Scenario,
    ScenarioError,
    load_scenario,
    parse_scenario,
    scenario_to_toml,
    with_agents,
    with_overrides,
)

ROOT = Path(__file__).resolve().parents[2]


def refused(text: str) -> ScenarioError:
    with pytest.raises(ScenarioError) as ei:
        parse_scenario(text, source="probe.toml")
    e = ei.value
    assert "\n" not in str(e) and str(e).startswith("probe.toml: "), str(e)
    return e


SQUARE_100KM = "[[0, 0], [0, 100000], [100000, 100000], [100000, 0]]"


@pytest.mark.parametrize(
    ("text", "field", "reason"),
    [
        # RTB corridors: 239..256 agents used to end in "RTL_RETURN_ALT 501 > 500" (a traceback)
        ("[agents]\ncount = 239", "agents.count",
         "above geofence.alt_max_m = 60 m less the FMU's breach margin 5 m: at most 16 agents fit"),
        ("[agents]\ncount = 256", "agents.count", "RTB corridors up to"),
        ("[agents]\ncount = 17", "agents.count", "at most 16 agents fit"),
        ("[agents]\ncount = 239\n[geofence]\nalt_max_m = 2000\n[params.planner]\nRTB_STEP_M = 2",
         "agents.count", "above RTL_RETURN_ALT's limit of 500 m: at most 238 agents fit"),
        ("[agents]\ncount = 1000000", "agents.count", "out of range [1, 256]"),
        # non-finite positions: accepted before, vehicles "crashed" at t = 0.004 and geometry.json held NaN
        ("[agents]\ncount = 2\nhomes = [[nan, 0], [0, 6]]", "agents.homes[0]", "finite"),
        ("[agents]\ncount = 2\nhomes = [[0, 0], [0, inf]]", "agents.homes[1]", "finite"),
        ("[area]\npolygon = [[20, -40], [20, nan], [140, 40], [140, -40]]", "area.polygon[1]", "finite"),
        ("[area]\npolygon = [[20, -40], [20, inf], [140, 40]]", "area.polygon[1]", "finite"),
        ("[geofence]\npolygon = [[-50, -50], [-50, 50], [nan, 50]]", "geofence.polygon[2]", "finite"),
        ("[targets]\npositions = [[30, 1], [-inf, 2]]", "targets.positions[1]", "finite"),
        ("[area]\npolygon_latlon = [[47.4, 8.5], [47.4, nan], [47.5, 8.6]]", "area.polygon_latlon[1]", "finite"),
        ("[area]\npolygon_latlon = [[47.4, 8.5], [147.4, 8.6], [47.5, 8.6]]", "area.polygon_latlon[1]", "beyond ±90"),
        # sizes: MemoryError / OverflowError before
        (f"[area]\npolygon = {SQUARE_100KM}\ncell_m = 0.5", "area.cell_m", "use cell_m >= "),
        ("[area]\npolygon = [[0, 0], [0, 1e12], [1e12, 1e12], [1e12, 0]]", "area.polygon[1]", "beyond ±200000 m"),
        ("[area]\npolygon = [[0, 0], [0, 5000], [5000, 5000], [5000, 0]]\ncell_m = 5", "area.cell_m", "65535 cells"),
        # run-folder names: the folder was made outside runs/, at an absolute path, or with \n and BEL in it
        ('name = "../../escaped-run"', "name", "not a safe run-folder name"),
        ('name = "/tmp/abs"', "name", "not a safe run-folder name"),
        ('name = "run\\n\\u0007bell"', "name", "not a safe run-folder name"),
        # parameters out of their range: tracebacks in world.py / numpy before
        ("[params.planner]\nRTB_BASE_ALT_M = 1e30", "params.planner.RTB_BASE_ALT_M", "out of range [2, 500]"),
        ("[params.planner]\nRATE_HZ = 0", "params.planner.RATE_HZ", "out of range"),
        ("[params.planner]\nRTB_STPE_M = 2", "params.planner.RTB_STPE_M", "unknown planner parameter"),
        ("[params.fmu]\nFMU_RATE_HZ = 1e-300", "params.fmu.FMU_RATE_HZ", "out of range"),
        ("[params.fmu]\nN_PERSIST_RPM = 2.5", "params.fmu.N_PERSIST_RPM", "whole number"),
        ("[params.vehicle]\nRTL_RETURN_ALT = nan", "params.vehicle.RTL_RETURN_ALT", "finite"),
        ("seed = -1", "seed", "out of range"),
        ("seed = 99999999999999999999", "seed", "out of range [0, 4294967295]"),
        ("duration_s = nan", "duration_s", "finite"),
        ("duration_s = inf", "duration_s", "finite"),
        ("x = " + "[" * 3000 + "]" * 3000, "toml", ""),
        ("n = " + "9" * 5000, "toml", ""),
    ],
)
def test_each_bad_scenario_value_is_one_line_naming_the_field(text: str, field: str, reason: str) -> None:
    e = refused(text)
    assert e.field == field, str(e)
    assert reason in e.reason, str(e)


def test_a_huge_grid_is_refused_before_anything_is_allocated() -> None:
    tracemalloc.start()
    try:
        refused(f"[area]\npolygon = {SQUARE_100KM}\ncell_m = 0.5")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 20_000_000  # the 4e10-cell grid would need tens of TiB


def test_the_largest_swarm_that_is_accepted_flies_its_corridors_inside_the_limits() -> None:
    from sim_bridge.vehicle import Vehicle
    from sim_bridge.vehicle_params import PARAM_SPECS
    from swarm_sitl.scenario import vehicle_params

    sc = parse_scenario("[agents]\ncount = 16\n")
    alts = [vehicle_params(sc, i)["RTL_RETURN_ALT"] for i in range(16)]
    assert max(alts) <= sc.geofence.alt_max_m - FmuParams().FMU_GF_MARGIN and len(set(alts)) == 16
    big = parse_scenario("[agents]\ncount = 238\n[geofence]\nalt_max_m = 2000\n[params.planner]\nRTB_STEP_M = 2\n")
    top = vehicle_params(big, 237)
    assert top["RTL_RETURN_ALT"] <= PARAM_SPECS["RTL_RETURN_ALT"].hi
    Vehicle(sysid=238, params=top)  # the vehicle takes it (it raised "RTL_RETURN_ALT 501 > 500" at 239)


def test_cli_overrides_meet_the_same_limits_as_the_file() -> None:
    sc = load_scenario("conops-motor-fault")
    for n, reason in ((1_000_000, "out of range [1, 256]"), (0, "out of range"), (239, "at most 16 agents fit")):
        with pytest.raises(ScenarioError) as ei:
            with_agents(sc, n)
        assert ei.value.path == "--agents" and ei.value.field == "agents.count" and reason in ei.value.reason
    for bad in (math.nan, math.inf, -math.inf, 0.5, 1e9):
        with pytest.raises(ScenarioError) as ei:
            with_overrides(sc, duration_s=bad)
        assert ei.value.path == "--duration" and ei.value.field == "duration_s"
    for seed in (-1, 2**32, 10**30):
        with pytest.raises(ScenarioError) as ei:
            with_overrides(sc, seed=seed)
        assert ei.value.path == "--seed" and ei.value.field == "seed"


def test_a_file_that_is_not_a_scenario_is_refused_without_reading_it_all(tmp_path: Path) -> None:
    big = tmp_path / "big.toml"
    big.write_bytes(b"# " + b"x" * (2 << 20) + b"\n")
    with pytest.raises(ScenarioError, match="larger than"):
        load_scenario(big)
    with pytest.raises(ScenarioError, match="not a regular file"):
        load_scenario(tmp_path)  # a directory
    fifo = tmp_path / "pipe.toml"
    os.mkfifo(fifo)
    with pytest.raises(ScenarioError, match="not a regular file"):
        load_scenario(fifo)  # would block forever on read
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(binary)


def test_a_file_name_that_is_no_safe_folder_name_gives_a_safe_default_name(tmp_path: Path) -> None:
    p = tmp_path / "my run\x07 (v2).toml"
    p.write_text("duration_s = 60\n")
    sc = load_scenario(p)
    assert sc.name == "my-run-v2"


def test_strings_with_control_characters_round_trip_through_the_saved_scenario() -> None:
    sc = parse_scenario('description = "line one\\nline two\\ttab \\u0007 bell \\"q\\" \\\\ back"\n')
    again = parse_scenario(scenario_to_toml(sc))
    assert again.description == sc.description


# ------------------------------------------------------------------------------ the CLI, as a user meets it
def cli(tmp_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "swarm_sitl", *args], capture_output=True, text=True, timeout=180,
                          cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(ROOT)})


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("--agents", "1000000"), "--agents: agents.count: 1000000 is out of range [1, 256]"),
        (("--agents", "239"), "--agents: agents.count: 239 agents need RTB corridors"),
        (("--agents", "0"), "--agents: agents.count: 0 is out of range"),
        (("--duration", "nan"), "--duration: duration_s: nan is not a finite number"),
        (("--duration", "inf"), "--duration: duration_s: inf is not a finite number"),
        (("--duration", "1e400"), "--duration: duration_s: inf is not a finite number"),
        (("--seed", "-1"), "--seed: seed: -1 is out of range"),
        (("--agents", "many"), "argument --agents: invalid int value: 'many'"),
    ],
)
def test_cli_values_are_one_line_and_exit_2_before_anything_is_written(tmp_path: Path, args: tuple[str, ...],
                                                                       needle: str) -> None:
    r = cli(tmp_path, "sim", *args, "--out", "run", "--keys", "k")
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert not (tmp_path / "run").exists() and not (tmp_path / "runs").exists()
    assert not (tmp_path / "k").exists() or not any((tmp_path / "k").iterdir())  # no key files for 10^6 agents


def test_cli_scenario_with_an_escaping_name_is_refused(tmp_path: Path) -> None:
    (tmp_path / "esc.toml").write_text('name = "../../escaped-run"\nduration_s = 60\n')
    r = cli(tmp_path, "sim", "--scenario", "esc.toml", "--keys", "k")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "esc.toml: name:" in r.stderr
    assert not (tmp_path.parent.parent / "escaped-run").exists() and not (tmp_path / "runs").exists()


def test_an_out_dir_that_cannot_be_made_is_one_line(tmp_path: Path) -> None:
    (tmp_path / "a-file").write_text("in the way")
    r = cli(tmp_path, "sim", "--out", "a-file/run", "--keys", "k", "--no-report")
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "RunFolderError" in lines[0] and "a-file is a file, not a folder" in lines[0], r.stderr


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a read-only folder")
def test_an_unwritable_out_dir_is_one_line(tmp_path: Path) -> None:
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        r = cli(tmp_path, "sim", "--out", "ro/run", "--keys", "k", "--no-report")
    finally:
        ro.chmod(0o700)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "RunFolderError" in r.stderr


# ------------------------------------------------------------------------------ fuzz: the loader
def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return '"' + "".join(f"\\u{ord(c):04x}" if not c.isalnum() else c for c in v) + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f'"{k}" = {_toml_value(x)}' for k, x in v.items()) + "}"
    raise TypeError(v)


def _toml(doc: dict[str, Any]) -> str:
    out = [f'"{k}" = {_toml_value(v)}' for k, v in doc.items() if not isinstance(v, dict)]
    for k, v in doc.items():
        if isinstance(v, dict):
            out.append(f'["{k}"]')
            out += [f'"{kk}" = {_toml_value(vv)}' for kk, vv in v.items()]
    return "\n".join(out) + "\n"


KEYS = {
    "": ["name", "description", "duration_s", "seed", "faults"],
    "origin": ["lat", "lon", "alt"],
    "agents": ["count", "layout", "spacing_m", "homes"],
    "area": ["polygon", "polygon_latlon", "sectors", "cell_m"],
    "camera": ["altitude_m", "footprint_m", "speed_ms"],
    "wind": ["n", "e", "gust"],
    "mesh": ["loss", "delay_s", "range_m", "aead"],
    "geofence": ["polygon", "alt_min_m", "alt_max_m", "margin_m"],
    "targets": ["count", "positions"],
}
numbers = st.one_of(
    st.integers(-(2**63), 2**63 - 1), st.integers(-5, 300),
    st.floats(allow_nan=True, allow_infinity=True), st.floats(-1e4, 1e4),
    st.sampled_from([0, 1, 2, 4, 18, 19, 238, 239, 256, 257, 0.5, 1e12, 1e30, -1e-300, 86_400, 86_401]),
)  # fmt: skip
pairs = st.lists(st.one_of(st.lists(numbers, min_size=2, max_size=2), numbers, st.lists(numbers, max_size=3)),
                 max_size=6)
scalars = st.one_of(numbers, st.booleans(), st.text(max_size=12),
                    st.sampled_from(["line", "grid", "circle", "A", "D", "motor_off", "motor_efficiency",
                                     "gnss_degrade", "agent_loss", "../x", "ok-name"]))
values = st.one_of(scalars, pairs, st.lists(scalars, max_size=3))
pair = st.lists(st.one_of(st.floats(-500, 500), numbers), min_size=2, max_size=2)
polygons = st.one_of(st.lists(pair, min_size=3, max_size=6),
                     st.sampled_from([[[0, 0], [0, 100], [100, 100], [100, 0]], [[20, -40], [20, 40], [140, 40]]]))
# Mostly a value of the right kind (so the loader gets past the first field), sometimes anything.
TYPED: dict[str, Any] = {
    "name": st.sampled_from(["ok-name", "r1", "r1", "r1", "../x", "a b", ".hidden", "x\ny"]),
    "description": st.text(max_size=30), "layout": st.sampled_from(["line", "grid", "circle", "spiral"]),
    "homes": st.lists(pair, max_size=5), "polygon": polygons, "positions": st.lists(pair, max_size=4),
    "polygon_latlon": st.lists(st.lists(st.floats(-200, 200), min_size=2, max_size=2), min_size=3, max_size=4),
    "aead": st.booleans(),
    "count": st.one_of(st.integers(0, 300), st.sampled_from([1, 2, 4, 18, 19, 238, 239, 256])),
    "seed": st.integers(-5, 2**33), "sectors": st.integers(-1, 2000),
    "lat": st.floats(-95, 95), "lon": st.floats(-185, 185), "alt": st.floats(-600, 9500),
}


def typed(key: str) -> st.SearchStrategy[Any]:
    good = TYPED.get(key, st.one_of(st.floats(-1e3, 1e5), st.integers(-10, 10_000), numbers))
    return st.integers(0, 29).flatmap(lambda i: good if i else values)  # 1 in 30: a value of any kind
fault = st.fixed_dictionaries(
    {"t_s": st.one_of(st.floats(-1, 300), scalars), "agent": st.one_of(st.sampled_from(["A", "B", "D", "Q", 0, 3]), scalars),
     "kind": st.one_of(st.sampled_from(["motor_off", "motor_efficiency", "gnss_degrade", "agent_loss", "scm_crash"]),
                       scalars)},
    optional={"instance": st.one_of(st.integers(-1, 8), scalars), "magnitude": st.one_of(st.floats(-1, 2), scalars),
              "duration_s": numbers, "x": scalars},
)  # fmt: skip
params = st.dictionaries(st.sampled_from(["fmu", "vehicle", "planner"]),
                         st.dictionaries(st.sampled_from(["V_SAFE", "FMU_RATE_HZ", "N_PERSIST_RPM", "RTL_RETURN_ALT",
                                                          "MIS_TAKEOFF_ALT", "RTB_BASE_ALT_M", "RTB_STEP_M", "RATE_HZ",
                                                          "W_D", "nope", "bad-name"]), scalars, max_size=3),
                         max_size=3)


@st.composite
def scenario_docs(draw: st.DrawFn) -> str:
    doc: dict[str, Any] = {}
    for table, keys in KEYS.items():
        chosen = draw(st.lists(st.sampled_from(keys), unique=True, max_size=2))
        items: dict[str, Any] = {}
        for k in chosen:
            if k == "faults":
                continue
            items[k] = draw(typed(k))
        if table:
            if items or draw(st.booleans()):
                doc[table] = items
        else:
            doc.update(items)
    text = _toml(doc)
    p = draw(params)
    for g, vals in p.items():
        text += f'\n["params"."{g}"]\n' + "".join(f'"{k}" = {_toml_value(v)}\n' for k, v in vals.items())
    for f in draw(st.lists(fault, max_size=3)):
        text += "\n[[faults]]\n" + "".join(f'"{k}" = {_toml_value(v)}\n' for k, v in f.items())
    return text


def _check_flyable(sc: Scenario) -> None:
    """What the run needs of an accepted scenario: finite geometry, parameters the parts take, corridors."""
    import json

    from fmu_gateway.params import FmuParams
    from sim_bridge.vehicle_params import PARAM_SPECS
    from swarm_sitl.scenario import vehicle_params

    assert 1 <= sc.agents.count <= MAX_AGENTS and math.isfinite(sc.duration_s)
    json.dumps([sc.homes(), sc.geofence_polygon(), sc.target_positions(), list(sc.area.polygon)], allow_nan=False)
    FmuParams().with_updates(**sc.params.fmu)
    for i in (0, sc.agents.count - 1):
        for k, v in vehicle_params(sc, i).items():
            assert PARAM_SPECS[k].lo <= v <= PARAM_SPECS[k].hi, (k, v)
    again = parse_scenario(scenario_to_toml(sc))  # what the run folder keeps loads again, the same
    assert scenario_to_toml(again) == scenario_to_toml(sc)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenario_docs())
def test_fuzz_any_scenario_document_is_a_scenario_or_one_line_error(text: str) -> None:
    try:
        sc = parse_scenario(text, source="fuzz.toml")
    except ScenarioError as e:
        assert "\n" not in str(e) and "\r" not in str(e)
        assert str(e).startswith("fuzz.toml: ")
        return
    _check_flyable(sc)


def _toml_doc(d: dict[str, Any], prefix: str = "") -> str:
    """Any dict of TOML values as a document: scalars, then [tables], then [[arrays of tables]]."""
    def is_aot(v: Any) -> bool:
        return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)

    out = [f'"{k}" = {_toml_value(v)}\n' for k, v in d.items() if not isinstance(v, dict) and not is_aot(v)]
    for k, v in d.items():
        name = f'{prefix}"{k}"'
        if isinstance(v, dict):
            out.append(f"\n[{name}]\n" + _toml_doc(v, name + "."))
        elif is_aot(v):
            out += [f"\n[[{name}]]\n" + _toml_doc(x, name + ".") for x in v]
    return "".join(out)


BASE = None


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from(sorted((t, k) for t, ks in KEYS.items() for k in ks if k != "faults")),
                          st.integers(0, 3)), min_size=1, max_size=3), st.data())
def test_fuzz_one_field_of_a_builtin_at_a_time(edits: list[tuple[tuple[str, str], int]], data: st.DataObject) -> None:
    """The default scenario with a few fields changed: near every limit, most documents are accepted, and
    an accepted one must be flyable (finite geometry, parameters in range, corridors that fit)."""
    import tomllib

    global BASE
    if BASE is None:
        BASE = tomllib.loads(scenario_to_toml(load_scenario("conops-motor-fault")))
    doc = {k: (dict(v) if isinstance(v, dict) else v) for k, v in BASE.items()}
    for (table, key), how in edits:
        v = data.draw(TYPED.get(key, numbers) if how else values)
        (doc.setdefault(table, {}) if table else doc)[key] = v
    text = _toml_doc(doc)
    try:
        sc = parse_scenario(text, source="fuzz.toml")
    except ScenarioError as e:
        assert "\n" not in str(e) and str(e).startswith("fuzz.toml: ")
        return
    _check_flyable(sc)


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=200))
def test_fuzz_any_text_is_a_scenario_or_one_line_error(text: str) -> None:
    try:
        parse_scenario(text, source="fuzz.toml")
    except ScenarioError as e:
        assert "\n" not in str(e)


# ------------------------------------------------------------------------------ fuzz: the CLI's numbers
cli_numbers = st.one_of(
    st.integers(-(10**12), 10**12).map(str), st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(["nan", "inf", "-inf", "1e400", "-0", "0", "1", "18", "19", "256", "257", "1_000", " 7 ",
                     "0x10", "", "many", "4294967295", "4294967296", "1e-300", "86400", "86401", "٣"]),
    st.text(max_size=8),
)  # fmt: skip


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(["sim", "run", "campaign"]), cli_numbers, cli_numbers, cli_numbers, cli_numbers)
def test_fuzz_the_cli_numeric_options(command: str, agents: str, seed: str, duration: str, other: str) -> None:
    """Parsed and turned into a scenario exactly as the commands do: a Scenario within the limits, or a
    one-line error (argparse's exit 2 or a ScenarioError/UserError), never another exception."""
    from swarm_sitl.campaign import MAX_RUNS, CampaignError, plan_runs
    from swarm_sitl.cli import _parser
    from swarm_sitl.runner import scenario_from_args

    argv = [command, f"--agents={agents}", f"--seed={seed}", f"--duration={duration}"]
    argv.append(f"--speed={other}" if command == "run" else f"--runs={other}" if command == "campaign" else "--no-report")
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        try:
            a = _parser().parse_args(argv)
        except SystemExit as e:
            assert e.code == 2 and len(err.getvalue().strip().splitlines()) == 1, err.getvalue()
            return
        try:
            sc = scenario_from_args(a)
        except ScenarioError as e:
            assert "\n" not in str(e) and e.path in ("--agents", "--seed", "--duration")
            return
    assert sc.agents.count == a.agents and sc.seed == a.seed and sc.duration_s == a.duration
    assert 1 <= sc.agents.count <= MAX_AGENTS and 0 <= sc.seed < 2**32 and 1 <= sc.duration_s <= 86_400
    if command == "campaign" and not 1 <= a.runs <= MAX_RUNS:
        with pytest.raises(CampaignError):
            plan_runs(sc, a.runs, ["motor_efficiency"])
