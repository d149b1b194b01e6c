"""Scenarios: what a run flies, read from a TOML file and checked field by field.

Public API:
- `Scenario` (+ `Origin`, `Agents`, `Area`, `Camera`, `Wind`, `Mesh`, `Geofence`, `FaultSpec`, `Targets`,
  `Params`): frozen dataclasses. Positions are local metres (north, east) from `origin`.
- `load_scenario(name_or_path) -> Scenario`: a built-in name (``conops-motor-fault``) or a path to a file.
- `parse_scenario(text, source="<string>") -> Scenario`: the same from TOML text.
- `list_scenarios() -> list[str]`, `scenarios_dir() -> Path`, `DEFAULT_SCENARIO`.
- `with_agents(scenario, n) -> Scenario`: `--agents N`; regenerates the homes, drops faults on agents that
  no longer exist (listed in `Scenario.notes` so the CLI can say so).
- `with_overrides(scenario, seed=None, duration_s=None) -> Scenario`.
- `scenario_to_toml(scenario) -> str`: what was actually flown (after overrides), loadable again; the run
  folder keeps it as scenario.toml.
- `agent_id(index) -> str` ("A", "B", ..., "Z", "AA", ...) and `agent_index(id) -> int` (0-based).
- `local_to_geo(origin, north, east) -> (lat, lon)`, `geo_to_local(origin, lat, lon) -> (north, east)`.
- `FAULT_KINDS`, `VEHICLE_FAULT_KINDS` (= `swarm_proto.faults.FaultKind` values), `SWARM_FAULT_KINDS`.
- `ScenarioError(path, field, reason)`: str() is "file: field: reason", one line (control characters escaped).
- The one validation layer for scenario files and CLI values: `check_number`, `check_integer` (one field),
  `validate_scenario(scenario, source)` (what needs several fields: the grid's size and memory, the RTB
  corridors against the geofence and RTL_RETURN_ALT's range); `with_agents`/`with_overrides` run the same
  checks as the file, so `--agents 1000000` meets the file's limit. `safe_name(text)`: a run-folder name.
  Limits: `MAX_AGENTS`, `MAX_COORD_M`, `MAX_GRID_CELLS`, `MAX_GRID_BYTES`, `MAX_SEED`, `DURATION_RANGE`,
  `MAX_FILE_BYTES`; `PLANNER_PARAMS`, `FMU_PARAM_RANGES` (name -> range).

Built-ins live in the repository's ``scenarios/`` folder; `$SWARM_SITL_SCENARIOS` points elsewhere
(the docker image sets it), so the same names work from an editable install and from the image.
"""

from __future__ import annotations

import math
import os
import random
import re
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from sitl_core.geometry import point_in_polygon
from swarm_proto.errors import UserError
from swarm_proto.faults import GNSS_BIAS_INSTANCE_MAX, SILENT_KINDS, FaultKind, SwarmFaultKind
from swarm_proto.geo import latlon_to_ne, ne_to_latlon
from swarm_sitl.proximity import RANGES, ProximityParams

DEFAULT_SCENARIO = "conops-motor-fault"
VEHICLE_FAULT_KINDS: tuple[str, ...] = tuple(k.value for k in FaultKind)
# Faults the swarm world injects itself (the vehicle model knows nothing of them): swarm_proto.faults.
SWARM_FAULT_KINDS: tuple[str, ...] = tuple(k.value for k in SwarmFaultKind)
FAULT_KINDS: tuple[str, ...] = VEHICLE_FAULT_KINDS + SWARM_FAULT_KINDS
# Kinds that last to the end of the run: no runtime plays an end for them, so a duration_s is refused.
ENDLESS_KINDS: frozenset[str] = frozenset(VEHICLE_FAULT_KINDS) | frozenset(SILENT_KINDS)
HOME_LAYOUTS = ("line", "grid", "circle")

# ---- limits: the same for a value from a file and from the command line
MAX_AGENTS = 256  # = sitl_core.keys.MAX_AGENTS; also capped by the RTB corridors (validate_scenario)
DURATION_RANGE = (1.0, 86_400.0)  # simulated seconds
MAX_SEED = 2**32 - 1
MAX_COORD_M = 200_000.0  # |north|, |east| of any local point: the flat-earth frame is meant for a few km
MAX_POINTS = 10_000  # vertices of a polygon, explicit targets
MAX_GRID_CELLS = 65_535  # the mesh numbers coverage cells in 16 bits (SWARM_COVERAGE offset, cells_total)
MAX_GRID_SCAN = 4 * MAX_GRID_CELLS  # bounding-box cells the grid builder visits (a thin polygon's box is big)
GRID_BYTES_PER_CELL = 400  # per agent: every companion builds its own grid and coverage map (~340 B measured)
MAX_GRID_BYTES = 1 << 30  # refuse a grid whose estimate is above this, before anything is allocated
MAX_FILE_BYTES = 1 << 20  # a scenario file is a few kB
MAX_NAME = 64
_SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")

Point = tuple[float, float]


class ScenarioError(UserError, ValueError):
    """A scenario that cannot be flown. `str()` names the file, the field and the reason on one line."""

    def __init__(self, path: str, field_name: str, reason: str) -> None:
        path, field_name, reason = _one_line(str(path)), _one_line(str(field_name)), _one_line(str(reason))
        super().__init__(f"{path}: {field_name}: {reason}")
        self.path = path
        self.field = field_name
        self.reason = reason


def _one_line(text: str) -> str:
    """`text` with control and other unprintable characters escaped, so an error is always one line."""
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii") for c in text)


def _show(v: Any, limit: int = 60) -> str:
    r = repr(v)
    return r if len(r) <= limit else r[: limit - 3] + "..."


def _fmt(x: float | None, missing: str) -> str:
    return missing if x is None else f"{x:g}"


def check_number(source: str, field_name: str, v: Any, lo: float | None = None, hi: float | None = None) -> float:
    """A finite number in [lo, hi], else ScenarioError(source, field, reason). File values and CLI values alike."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ScenarioError(source, field_name, f"expected a number, got {_show(v)}")
    if isinstance(v, int) and abs(v) > 1e300:
        raise ScenarioError(source, field_name, f"{_show(v)} is out of range [{_fmt(lo, '-inf')}, {_fmt(hi, 'inf')}]")
    f = float(v)
    if not math.isfinite(f):
        raise ScenarioError(source, field_name, f"{f} is not a finite number")
    if (lo is not None and f < lo) or (hi is not None and f > hi):
        raise ScenarioError(source, field_name, f"{f:g} is out of range [{_fmt(lo, '-inf')}, {_fmt(hi, 'inf')}]")
    return f


def check_integer(source: str, field_name: str, v: Any, lo: int | None = None, hi: int | None = None) -> int:
    """An integer in [lo, hi], else ScenarioError(source, field, reason)."""
    if isinstance(v, bool) or not isinstance(v, int):
        raise ScenarioError(source, field_name, f"expected an integer, got {_show(v)}")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        shown = str(v) if abs(v) < 10**30 else _show(v)
        raise ScenarioError(source, field_name, f"{shown} is out of range [{lo}, {hi if hi is not None else 'inf'}]")
    return int(v)


def safe_name(text: str, default: str = "scenario") -> str:
    """`text` as a run-folder name: letters, digits, '.', '_', '-' (others become '-'), starting with a
    letter or digit, at most MAX_NAME characters; never a path."""
    out = re.sub(r"[^A-Za-z0-9._-]+", "-", text).lstrip(".-_")[:MAX_NAME].rstrip(".-_")
    return out or default


def is_safe_name(text: str) -> bool:
    return len(text) <= MAX_NAME and _SAFE_NAME.fullmatch(text) is not None


@dataclass(frozen=True)
class Origin:
    lat: float = 47.397742
    lon: float = 8.545594
    alt: float = 488.0  # AMSL metres of the local frame's zero


@dataclass(frozen=True)
class Agents:
    count: int = 4
    layout: str = "line"  # how homes are generated when `homes` is not given
    spacing_m: float = 6.0
    homes: tuple[Point, ...] = ()  # explicit homes; empty = generated from the layout

    @property
    def ids(self) -> list[str]:
        return [agent_id(i) for i in range(self.count)]


@dataclass(frozen=True)
class Area:
    polygon: tuple[Point, ...] = ((20.0, -40.0), (20.0, 40.0), (140.0, 40.0), (140.0, -40.0))
    sectors: int | None = None  # None = one per agent
    cell_m: float = 10.0  # coverage grid cell edge


@dataclass(frozen=True)
class Camera:
    altitude_m: float = 20.0  # search altitude above home
    footprint_m: float = 10.0  # swath width on the ground
    speed_ms: float = 5.0  # search speed


@dataclass(frozen=True)
class Wind:
    n: float = 0.0
    e: float = 0.0
    gust: float = 0.0


@dataclass(frozen=True)
class Mesh:
    loss: float = 0.0  # packet loss probability 0..1
    delay_s: float = 0.01
    range_m: float = 1000.0
    aead: bool = False  # encrypt every mesh datagram (ChaCha20-Poly1305, companion/aead.py; paper H-07)


@dataclass(frozen=True)
class Odcas:
    """The avoidance layers (`companion.odcas`): which are on, and the proximity sensor (`swarm_sitl.proximity`)."""

    reactive: bool = False  # the reactive OD&CAS layer (sensor-fed); off by default in this release
    strategic: bool = True  # the planner's deconfliction (companion.separation, mesh-fed)
    sensor: ProximityParams = ProximityParams()
    one_corridor: bool = False  # every agent's transit/return corridor at one altitude (encounter scenarios)


@dataclass(frozen=True)
class Retask:
    """An operator's re-tasking (`[[retasks]]`): from `t_s` on, agent `agent`'s companion flies to `to`
    (north, east, swarm frame) at `alt_m` above home while it is on its mission, instead of its task."""

    t_s: float
    agent: int
    to: Point
    alt_m: float


@dataclass(frozen=True)
class Geofence:
    polygon: tuple[Point, ...] = ()  # empty = area and homes with `margin_m` around them
    alt_min_m: float = 0.0
    alt_max_m: float = 60.0
    margin_m: float = 30.0


@dataclass(frozen=True)
class FaultSpec:
    t_s: float
    agent: int  # 0-based index (A = 0)
    kind: str
    instance: int = 0
    magnitude: float = 1.0
    duration_s: float | None = None  # None = lasts to the end of the run

    @property
    def agent_id(self) -> str:
        return agent_id(self.agent)

    @property
    def is_vehicle_fault(self) -> bool:
        return self.kind in VEHICLE_FAULT_KINDS

    @property
    def vehicle_kind(self) -> FaultKind | None:
        return FaultKind(self.kind) if self.is_vehicle_fault else None


@dataclass(frozen=True)
class Targets:
    count: int = 0
    positions: tuple[Point, ...] = ()  # explicit; otherwise `count` drawn inside the area from the seed


@dataclass(frozen=True)
class Params:
    fmu: dict[str, float] = field(default_factory=dict)
    vehicle: dict[str, float] = field(default_factory=dict)
    planner: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str = ""
    duration_s: float = 180.0
    seed: int = 1
    origin: Origin = Origin()
    agents: Agents = Agents()
    area: Area = Area()
    camera: Camera = Camera()
    wind: Wind = Wind()
    mesh: Mesh = Mesh()
    odcas: Odcas = Odcas()
    geofence: Geofence = Geofence()
    faults: tuple[FaultSpec, ...] = ()
    retasks: tuple[Retask, ...] = ()
    targets: Targets = Targets()
    params: Params = field(default_factory=Params)
    source: str = "<string>"
    notes: tuple[str, ...] = ()  # things the loader changed and the user should be told

    @property
    def agent_ids(self) -> list[str]:
        return self.agents.ids

    @property
    def sector_count(self) -> int:
        return self.area.sectors if self.area.sectors is not None else self.agents.count

    def homes(self) -> list[Point]:
        """Home of each agent, local metres (north, east) from the origin."""
        if self.agents.homes:
            return list(self.agents.homes)
        return layout_homes(self.agents.count, self.agents.layout, self.agents.spacing_m)

    def geofence_polygon(self) -> list[Point]:
        """The geofence, or the bounding box of area and homes grown by the margin."""
        if self.geofence.polygon:
            return list(self.geofence.polygon)
        pts = list(self.area.polygon) + self.homes()
        m = self.geofence.margin_m
        n0, n1 = min(p[0] for p in pts) - m, max(p[0] for p in pts) + m
        e0, e1 = min(p[1] for p in pts) - m, max(p[1] for p in pts) + m
        return [(n0, e0), (n0, e1), (n1, e1), (n1, e0)]

    def target_positions(self) -> list[Point]:
        """Explicit targets, or `count` points inside the area drawn from the scenario's seed."""
        if self.targets.positions:
            return list(self.targets.positions)
        rng = random.Random(self.seed * 7919 + 17)
        poly = list(self.area.polygon)
        n0, n1 = min(p[0] for p in poly), max(p[0] for p in poly)
        e0, e1 = min(p[1] for p in poly), max(p[1] for p in poly)
        out: list[Point] = []
        for _ in range(10_000):  # bounded rejection sampling
            if len(out) >= self.targets.count:
                break
            p = (rng.uniform(n0, n1), rng.uniform(e0, e1))
            if point_in_polygon(p, poly):
                out.append((round(p[0], 2), round(p[1], 2)))
        return out

    def home_geo(self, index: int) -> tuple[float, float, float]:
        n, e = self.homes()[index]
        lat, lon = local_to_geo(self.origin, n, e)
        return lat, lon, self.origin.alt


# ---------------------------------------------------------------- geometry helpers


def agent_id(index: int) -> str:
    """0 -> "A", 25 -> "Z", 26 -> "AA" (spreadsheet columns)."""
    if index < 0:
        raise ValueError(f"agent index must be >= 0, got {index}")
    s = ""
    i = index + 1
    while i:
        i, r = divmod(i - 1, 26)
        s = chr(ord("A") + r) + s
    return s


def agent_index(ident: str | int) -> int:
    """"A" -> 0, "AA" -> 26; an int is taken as a 0-based index already."""
    if isinstance(ident, int):
        return ident
    s = ident.strip().upper()
    if not s or not s.isalpha() or not s.isascii():
        raise ValueError(f"not an agent id: {ident!r}")
    n = 0
    for ch in s:
        n = n * 26 + (ord(ch) - ord("A") + 1)
    return n - 1


def layout_homes(count: int, layout: str, spacing_m: float) -> list[Point]:
    """Homes around the origin: a line along east, a square grid, or a circle."""
    if layout == "line":
        off = (count - 1) / 2.0
        return [(0.0, round((i - off) * spacing_m, 3)) for i in range(count)]
    if layout == "grid":
        cols = max(1, math.ceil(math.sqrt(count)))
        return [(-(i // cols) * spacing_m, (i % cols - (cols - 1) / 2.0) * spacing_m) for i in range(count)]
    if layout == "circle":
        # The chord between neighbours is 2 r sin(pi/n): pick r so it equals the spacing.
        r = spacing_m / (2 * math.sin(math.pi / count)) if count > 1 else 0.0
        r = max(r, spacing_m)
        return [(r * math.cos(2 * math.pi * i / count), r * math.sin(2 * math.pi * i / count)) for i in range(count)]
    raise ValueError(f"unknown layout {layout!r} (expected one of {', '.join(HOME_LAYOUTS)})")


def vehicle_params(sc: Scenario, agent: int) -> dict[str, float]:
    """Agent `agent`'s vehicle parameters: the scenario's, plus its RTB altitude corridor (paper §IV-B:
    pre-allocated altitudes by agent id) as RTL_RETURN_ALT, so an RTB the FMU enforces flies in the same
    corridor as one the companion chooses. A scenario that sets RTL_RETURN_ALT keeps its value."""
    from companion.config import SwarmConfig  # the companion's corridor rule; only needed here

    corridor = SwarmConfig.from_scenario(sc).fsm.corridor_alt(agent)
    return {"RTL_RETURN_ALT": round(corridor, 2), **sc.params.vehicle}


def local_to_geo(origin: Origin, north: float, east: float) -> tuple[float, float]:
    """(lat, lon) of a point of the scenario's local frame: the vehicle's WGS-84 tangent plane (swarm_proto.geo)."""
    return ne_to_latlon(origin.lat, origin.lon, north, east)


def geo_to_local(origin: Origin, lat: float, lon: float) -> tuple[float, float]:
    """(north, east) metres of (lat, lon) from the origin; inverse of `local_to_geo`."""
    return latlon_to_ne(origin.lat, origin.lon, lat, lon)




def polygon_area(poly: list[Point] | tuple[Point, ...]) -> float:
    s = 0.0
    for i in range(len(poly)):
        x1, y1 = poly[i]
        x2, y2 = poly[(i + 1) % len(poly)]
        s += x1 * y2 - x2 * y1
    return abs(s) / 2.0


# ---------------------------------------------------------------- loading


def scenarios_dir() -> Path:
    env = os.environ.get("SWARM_SITL_SCENARIOS")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[1] / "scenarios"


def list_scenarios() -> list[str]:
    d = scenarios_dir()
    return sorted(p.stem for p in d.glob("*.toml")) if d.is_dir() else []


def _display_path(path: Path) -> str:
    """Relative to the working directory when inside it (as the user typed it), else absolute."""
    cwd = Path.cwd().resolve()
    if cwd == Path(cwd.anchor):
        return str(path.resolve())
    try:
        return str(path.resolve().relative_to(cwd))
    except ValueError:
        return str(path)


def load_scenario(name_or_path: str | os.PathLike[str]) -> Scenario:
    """A built-in by name, or a TOML file by path. Raises ScenarioError naming file, field and reason."""
    s = os.fspath(name_or_path)
    path = Path(s)
    if not (s.endswith(".toml") or os.sep in s or "/" in s) or not path.exists():
        builtin = scenarios_dir() / f"{s}.toml"
        if builtin.exists():
            path = builtin
        elif not path.exists():
            known = ", ".join(list_scenarios()) or "none found in " + str(scenarios_dir())
            raise ScenarioError(s, "scenario", f"no such file or built-in scenario (built-ins: {known})")
    shown = _display_path(path)
    try:
        if not path.is_file():
            raise ScenarioError(shown, "file", "not a regular file")
        with path.open("rb") as f:
            raw = f.read(MAX_FILE_BYTES + 1)
        if len(raw) > MAX_FILE_BYTES:
            raise ScenarioError(shown, "file", f"larger than {MAX_FILE_BYTES // 1024} KiB: not a scenario")
        text = raw.decode("utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ScenarioError(shown, "file", f"cannot read: {e}") from None
    return parse_scenario(text, source=shown, default_name=safe_name(path.stem))


def parse_scenario(text: str, source: str = "<string>", default_name: str = "scenario") -> Scenario:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(source, "toml", str(e)) from None
    except RecursionError:
        raise ScenarioError(source, "toml", "nested too deeply") from None
    except ValueError as e:  # e.g. an integer of more digits than Python converts
        raise ScenarioError(source, "toml", str(e)) from None
    sc = _build(_Table(data, source, ""), default_name)
    validate_scenario(sc, source)
    return sc


class _Table:
    """Reads one TOML table, knows its dotted path for error messages, and refuses unknown keys."""

    def __init__(self, data: Any, source: str, path: str) -> None:
        self.source = source
        self.path = path
        if not isinstance(data, dict):
            self.fail("", f"expected a table, got {type(data).__name__}")
        self.data: dict[str, Any] = data
        self.used: set[str] = set()

    def where(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path and key else (key or self.path or "<root>")

    def fail(self, key: str, reason: str) -> None:
        raise ScenarioError(self.source, self.where(key), reason)

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any = None) -> Any:
        self.used.add(key)
        return self.data.get(key, default)

    def num(self, key: str, default: float, lo: float | None = None, hi: float | None = None) -> float:
        return check_number(self.source, self.where(key), self.raw(key, default), lo, hi)

    def integer(self, key: str, default: int, lo: int | None = None, hi: int | None = None) -> int:
        return check_integer(self.source, self.where(key), self.raw(key, default), lo, hi)

    def flag(self, key: str, default: bool) -> bool:
        v = self.raw(key, default)
        if not isinstance(v, bool):
            self.fail(key, f"expected true or false, got {_show(v)}")
        return v

    def text(self, key: str, default: str, max_len: int = 10_000) -> str:
        v = self.raw(key, default)
        if not isinstance(v, str):
            self.fail(key, f"expected a string, got {_show(v)}")
        if len(v) > max_len:
            self.fail(key, f"longer than {max_len} characters")
        return str(v)

    def sub(self, key: str) -> _Table:
        return _Table(self.raw(key, {}), self.source, self.where(key))

    def points(self, key: str, min_len: int = 0, bounds: tuple[float, float] = (MAX_COORD_M, MAX_COORD_M),
               units: str = "m") -> tuple[Point, ...]:
        """[a, b] pairs of finite numbers with |a| <= bounds[0], |b| <= bounds[1]."""
        v = self.raw(key, [])
        if not isinstance(v, list):
            self.fail(key, f"expected a list of [a, b] pairs, got {_show(v)}")
        if len(v) > MAX_POINTS:
            self.fail(key, f"{len(v)} points, more than {MAX_POINTS}")
        out: list[Point] = []
        for i, p in enumerate(v):
            ok = isinstance(p, list) and len(p) == 2
            ok = ok and all(isinstance(c, int | float) and not isinstance(c, bool) for c in p)
            if not ok:
                self.fail(f"{key}[{i}]", f"expected a pair of numbers, got {_show(p)}")
            pair = []
            for c, bound in zip(p, bounds, strict=True):
                if isinstance(c, int) and abs(c) > 1e300:
                    self.fail(f"{key}[{i}]", f"{_show(c)} is beyond ±{bound:g} {units}")
                c = float(c)
                if not math.isfinite(c):
                    self.fail(f"{key}[{i}]", f"{p!r}: coordinates must be finite numbers")
                if abs(c) > bound:
                    self.fail(f"{key}[{i}]", f"{c:g} is beyond ±{bound:g} {units}")
                pair.append(c)
            out.append((pair[0], pair[1]))
        if v and len(out) < min_len:
            self.fail(key, f"needs at least {min_len} points, got {len(out)}")
        return tuple(out)

    def done(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            self.fail(unknown[0], f"unknown key (expected one of {', '.join(sorted(self.used))})")


def _build(root: _Table, default_name: str) -> Scenario:
    name = root.text("name", safe_name(default_name), max_len=1000)
    if root.has("name") and not is_safe_name(name):
        root.fail("name", f"{_show(name)} is not a safe run-folder name (letters, digits, '.', '_', '-', "
                          f"starting with a letter or digit, at most {MAX_NAME}; e.g. {safe_name(name)!r})")
    description = root.text("description", "")
    duration = root.num("duration_s", 180.0, *DURATION_RANGE)
    seed = root.integer("seed", 1, lo=0, hi=MAX_SEED)
    origin = _origin(root.sub("origin"))
    agents = _agents(root.sub("agents"))
    area = _area(root.sub("area"), origin, agents.count)
    camera = _camera(root.sub("camera"))
    wind_t = root.sub("wind")
    wind = Wind(wind_t.num("n", 0.0, -30, 30), wind_t.num("e", 0.0, -30, 30), wind_t.num("gust", 0.0, 0, 30))
    wind_t.done()
    mesh_t = root.sub("mesh")
    mesh = Mesh(mesh_t.num("loss", 0.0, 0, 1), mesh_t.num("delay_s", 0.01, 0, 10), mesh_t.num("range_m", 1000.0, 1),
                mesh_t.flag("aead", False))
    mesh_t.done()
    od_t = root.sub("odcas")
    sensor = ProximityParams(**{k: od_t.num(k, getattr(ProximityParams(), k), lo, hi) for k, (lo, hi) in RANGES.items()})
    odcas = Odcas(od_t.flag("reactive", False), od_t.flag("strategic", True), sensor, od_t.flag("one_corridor", False))
    od_t.done()
    geofence = _geofence(root.sub("geofence"), origin)
    faults = _faults(root, agents.count, duration)
    retasks = _retasks(root, agents.count, duration)
    targets = _targets(root.sub("targets"))
    params = _params(root.sub("params"))
    root.done()
    return Scenario(
        name=name, description=description, duration_s=duration, seed=seed, origin=origin, agents=agents,
        area=area, camera=camera, wind=wind, mesh=mesh, odcas=odcas, geofence=geofence, faults=faults,
        retasks=retasks, targets=targets, params=params, source=root.source,
    )  # fmt: skip


def _origin(t: _Table) -> Origin:
    o = Origin(t.num("lat", Origin.lat, -89.0, 89.0), t.num("lon", Origin.lon, -180.0, 180.0), t.num("alt", Origin.alt, -500, 9000))
    t.done()
    return o


def _agents(t: _Table) -> Agents:
    count = t.integer("count", 4, lo=1, hi=MAX_AGENTS)
    layout = t.text("layout", "line")
    if layout not in HOME_LAYOUTS:
        t.fail("layout", f"unknown layout {layout!r} (expected one of {', '.join(HOME_LAYOUTS)})")
    spacing = t.num("spacing_m", 6.0, lo=1.0, hi=1000.0)
    homes = t.points("homes")
    if homes and len(homes) != count:
        t.fail("homes", f"{len(homes)} homes given for count = {count}")
    t.done()
    return Agents(count, layout, spacing, homes)


def _polygon(t: _Table, origin: Origin, required: bool) -> tuple[Point, ...]:
    """`polygon` in local metres [north, east], or `polygon_latlon` in degrees [lat, lon]."""
    local = t.points("polygon", min_len=3)
    geo = t.points("polygon_latlon", min_len=3, bounds=(90.0, 180.0), units="degrees")
    if local and geo:
        t.fail("polygon_latlon", "give either polygon (metres) or polygon_latlon (degrees), not both")
    if geo:
        local = tuple(geo_to_local(origin, lat, lon) for lat, lon in geo)
        for i, (n, e) in enumerate(local):
            if max(abs(n), abs(e)) > MAX_COORD_M:
                t.fail(f"polygon_latlon[{i}]", f"{max(abs(n), abs(e)) / 1000:.0f} km from the origin, beyond "
                                               f"{MAX_COORD_M / 1000:g} km")
    if local and polygon_area(local) < 1.0:
        t.fail("polygon", "polygon has no area")
    if required and not local:
        t.fail("polygon", "missing (a list of at least 3 [north, east] points)")
    return local


def _area(t: _Table, origin: Origin, count: int) -> Area:
    poly = _polygon(t, origin, required=False) or Area.polygon
    sectors: int | None = None
    if t.has("sectors"):
        sectors = t.integer("sectors", count, lo=1, hi=1024)
    cell = t.num("cell_m", 10.0, lo=0.5, hi=1000.0)
    t.done()
    return Area(poly, sectors, cell)


def _camera(t: _Table) -> Camera:
    c = Camera(t.num("altitude_m", 20.0, 2.0, 500.0), t.num("footprint_m", 10.0, 0.5, 500.0), t.num("speed_ms", 5.0, 0.1, 30.0))
    t.done()
    return c


def _geofence(t: _Table, origin: Origin) -> Geofence:
    poly = _polygon(t, origin, required=False)
    lo = t.num("alt_min_m", 0.0, -100.0, 10_000.0)
    hi = t.num("alt_max_m", 60.0, -100.0, 10_000.0)
    if hi <= lo:
        t.fail("alt_max_m", f"must be above alt_min_m ({hi:g} <= {lo:g})")
    margin = t.num("margin_m", 30.0, 0.0, 10_000.0)
    t.done()
    return Geofence(poly, lo, hi, margin)


def _array_of_tables(root: _Table, key: str) -> Iterator[_Table]:
    """The `[[key]]` entries of the scenario in order, each a table named `key[i]` in error messages."""
    raw = root.raw(key, [])
    if not isinstance(raw, list):
        root.fail(key, f"expected an array of tables ([[{key}]])")
    for i, item in enumerate(raw):
        yield _Table(item, root.source, f"{key}[{i}]")


def _faults(root: _Table, count: int, duration: float) -> tuple[FaultSpec, ...]:
    out = []
    for t in _array_of_tables(root, "faults"):
        t_s = t.num("t_s", 0.0, lo=0.0)
        if not t.has("t_s"):
            t.fail("t_s", "missing (seconds after the start)")
        if t_s > duration:
            t.fail("t_s", f"{t_s:g} s is after the end of the run (duration_s = {duration:g})")
        agent = _fault_agent(t, count)
        kind = t.text("kind", "")
        if kind not in FAULT_KINDS:
            t.fail("kind", f"unknown kind {kind!r} (expected one of {', '.join(FAULT_KINDS)})")
        # gnss_bias: direction 0..35 + 36 x (receiver 1, receiver 2, both) = 0..107 (swarm_proto.faults)
        instance = t.integer("instance", 0, lo=0, hi=GNSS_BIAS_INSTANCE_MAX if kind == FaultKind.GNSS_BIAS.value else 64)
        if kind in (FaultKind.MOTOR_EFFICIENCY.value, FaultKind.MOTOR_OFF.value) and not 1 <= instance <= 6:
            t.fail("instance", f"motor faults need instance = motor 1..6, got {instance}")
        magnitude = t.num("magnitude", 1.0, lo=0.0, hi=1000.0)
        if kind in ("lying_position", "lying_bid_position") and instance > 35:
            t.fail("instance", f"{kind} takes a direction 0..35 (x 10 deg), got {instance}")
        if kind in ("motor_efficiency", "battery_sag", "radio_loss", "mesh_loss", "lying_charge") and magnitude > 1.0:
            t.fail("magnitude", f"{kind} takes a fraction 0..1, got {magnitude:g}")
        dur: float | None = None
        if t.has("duration_s"):
            if kind in ENDLESS_KINDS:  # no end is played: it would be silently ignored
                t.fail("duration_s", f"{kind} lasts to the end of the run (only mesh_loss and the attacks and lies "
                                     "take a duration); remove duration_s")
            dur = t.num("duration_s", 0.0, lo=0.0)
        t.done()
        out.append(FaultSpec(t_s, agent, kind, instance, magnitude, dur))
    return tuple(sorted(out, key=lambda f: f.t_s))


def _retasks(root: _Table, count: int, duration: float) -> tuple[Retask, ...]:
    out = []
    for t in _array_of_tables(root, "retasks"):
        if not t.has("t_s"):
            t.fail("t_s", "missing (seconds after the start)")
        t_s = t.num("t_s", 0.0, lo=0.0, hi=duration)
        agent = _fault_agent(t, count)
        v = t.raw("to", None)
        if not isinstance(v, list) or len(v) != 2:
            t.fail("to", f"expected a [north, east] point in metres, got {_show(v)}")
        n, e = (check_number(root.source, t.where("to"), c, -MAX_COORD_M, MAX_COORD_M) for c in v)
        alt = t.num("alt_m", 25.0, lo=2.0, hi=500.0)
        t.done()
        out.append(Retask(t_s, agent, (n, e), alt))
    return tuple(sorted(out, key=lambda r: (r.t_s, r.agent)))


def _fault_agent(t: _Table, count: int) -> int:
    v = t.raw("agent", None)
    if v is None:
        t.fail("agent", "missing (a letter A, B, ... or a 0-based index)")
    if isinstance(v, bool) or not isinstance(v, int | str):
        t.fail("agent", f"expected a letter or an index, got {v!r}")
    try:
        idx = agent_index(v)
    except ValueError as e:
        t.fail("agent", str(e))
    if not 0 <= idx < count:
        t.fail("agent", f"agent {v!r} does not exist (agents.count = {count}: {agent_id(0)}..{agent_id(count - 1)})")
    return idx


def _targets(t: _Table) -> Targets:
    positions = t.points("positions")
    count = t.integer("count", len(positions), lo=0, hi=10_000)
    if positions and count != len(positions):
        t.fail("count", f"{count} does not match the {len(positions)} positions given")
    t.done()
    return Targets(count, positions)


# [params.planner]: the names companion.config.SwarmConfig.from_scenario reads (any case), with the ranges
# in which the swarm still makes sense (rates that the world's tick can keep, fractions 0..1, altitudes).
PLANNER_PARAMS: dict[str, tuple[float, float]] = {
    "W_D": (0.0, 1000.0), "LAMBDA_DEG": (0.0, 1e6), "W_WORK": (0.0, 1000.0),
    "AGENT_TIMEOUT_S": (0.1, 600.0), "RATE_HZ": (1.0, 250.0), "STATE_RATE_HZ": (0.1, 50.0),
    "RTB_BASE_ALT_M": (2.0, 500.0), "RTB_STEP_M": (1.0, 100.0), "RELAY_HOP_M": (10.0, 1e6),
    "BAT_CRIT_THR": (0.0, 1.0), "BAT_EMERGEN_THR": (0.0, 1.0), "CONTINGENCY_WAIT_S": (0.0, 3600.0),
    "START_S": (0.0, DURATION_RANGE[1]), "ROSTER_GRACE_S": (0.0, 600.0),
}  # fmt: skip
# [params.fmu]: ranges of fmu_gateway.params.FmuParams (its own validate() only checks signs). Every field has
# one (tests/swarm_sitl/test_scenario.py fails on a new FMU parameter without): a detector cannot be switched off
# from a scenario file by a persistence of a day or a threshold of 1e300. The bounds are wide enough to explore.
FMU_PARAM_RANGES: dict[str, tuple[float, float]] = {
    "FMU_RATE_HZ": (1.0, 1000.0), "TAU_MAX": (0.001, 10.0), "EPS_RPM": (1.0, 10_000.0),
    "EPS_RPM_MEAN": (1.0, 10_000.0), "TAU_RPM_MEAN": (0.004, 10.0),  # the RPM row's mean (its threshold, its time constant)
    "N_PERSIST_RPM": (1, 100_000), "MOTOR_TAU": (0.001, 10.0), "MOTOR_RPM_MAX": (100.0, 100_000.0),
    "MOTOR_V_NOM": (1.0, 100.0), "V_CRIT": (0.0, 100.0), "N_PERSIST_BATT": (1, 100_000),
    "HDOP_MAX": (0.1, 100.0), "GNSS_MIN_FIX": (0, 6), "N_PERSIST_GNSS": (1, 100_000),
    "TAU_TIMEOUT": (0.01, 600.0), "SNR_MIN": (-50.0, 100.0), "N_PERSIST_SNR": (1, 100_000),
    "STALE_PERIODS": (1.0, 10_000.0), "STALE_MIN_S": (0.0, 60.0), "STARTUP_GRACE_S": (0.0, 600.0),
    "V_SAFE": (0.1, 30.0), "RTB_ALT": (0.0, 500.0), "SCM_GRACE_S": (0.0, 600.0), "FMU_HB_TIMEOUT": (0.01, 60.0),
    # the vehicle model the correlated detector and CMD/MON replicate
    "MOTOR_THRUST_MAX": (1.0, 1000.0), "ROTOR_ARM_M": (0.05, 5.0), "ROTOR_K_Q": (0.001, 0.5),
    "VEH_IXX": (0.001, 100.0), "VEH_IYY": (0.001, 100.0), "VEH_IZZ": (0.001, 100.0),
    # correlated detection (rotor divergence, current step)
    "ALPHA_WINDOW": (1, 250), "EPS_ALPHA": (0.1, 1000.0), "N_PERSIST_ALPHA": (1, 2500), "I_STEP": (0.1, 500.0),
    "T_CORR": (0.004, 5.0), "N_ALPHA_ALONE": (1, 2500),
    # CMD/MON
    "MON_RATE_P": (0.0, 1000.0), "MON_RATE_I": (0.0, 1000.0), "MON_I_LIM": (0.0, 1000.0), "EPS_CMDMON": (0.1, 1000.0),
    "N_PERSIST_CMDMON": (1, 2500), "MON_BIAS_TAU": (0.01, 600.0), "EPS_FROZEN": (0.01, 1000.0),
    "N_PERSIST_FROZEN": (1, 2500), "EPS_FROZEN_DRIFT": (0.001, 1000.0), "EPS_INV": (1e-6, 1000.0), "H_INV": (1e-6, 1e6),
    "N_PERSIST_HOLD": (1, 2500), "MOTOR_RPM_IDLE": (0.0, 6000.0),
    # stuck motor, battery, state of charge, run-time fence
    "STUCK_RPM": (1.0, 100_000.0), "N_PERSIST_STUCK": (1, 25_000), "V_CRIT_HARD": (0.01, 100.0),
    "N_PERSIST_BATT_HARD": (1, 25_000), "BAT_CAPACITY_AH": (0.1, 1000.0), "SOC_DIFF_MAX": (0.1, 100.0),
    "N_PERSIST_SOC": (1, 25_000), "SOC_JUMP": (0.1, 100.0), "N_PERSIST_SOC_JUMP": (1, 25_000),
    "FMU_GF_MARGIN": (0.0, 1000.0), "N_PERSIST_GF": (1, 25_000),
    # the open-circuit cross-check of the pack (its cells, resistance, tolerance and persistence)
    "BAT_CELLS": (1, 32), "BAT_R_INT": (0.0, 1.0), "EPS_OCV": (0.01, 20.0), "EPS_R_INT": (0.0, 0.5),
    "TAU_OCV": (0.004, 10.0),
}  # fmt: skip


def _known_params(group: str) -> tuple[dict[str, tuple[float, float]], set[str]]:
    """Names, ranges and integer-valued names of a parameter group (its owner's own list)."""
    if group == "fmu":
        from fmu_gateway.params import FmuParams

        fs = fields(FmuParams)
        ranges = {f.name: FMU_PARAM_RANGES.get(f.name, (-1e300, 1e300)) for f in fs}  # all listed: a test checks
        return ranges, {f.name for f in fs if f.type in (int, "int")}
    if group == "vehicle":
        from sim_bridge.vehicle_params import PARAM_SPECS

        return {k: (v.lo, v.hi) for k, v in PARAM_SPECS.items()}, set()
    return dict(PLANNER_PARAMS), set()


def _params(t: _Table) -> Params:
    groups: dict[str, dict[str, float]] = {}
    for g in ("fmu", "vehicle", "planner"):
        sub = t.sub(g)
        ranges, integral = _known_params(g) if sub.data else ({}, set())
        vals: dict[str, float] = {}
        for k in list(sub.data):
            if not (k.replace("_", "").isalnum() and k.isascii()):
                sub.fail(k, "parameter names are letters, digits and _")
            name = k.upper() if g == "planner" else k  # the companion reads its names in any case
            if name not in ranges:
                sub.fail(k, f"unknown {g} parameter (expected one of {', '.join(sorted(ranges))})")
            lo, hi = ranges[name]
            vals[k] = sub.num(k, 0.0, lo=lo, hi=hi)
            if name in integral and not vals[k].is_integer():
                sub.fail(k, f"{vals[k]:g}: expected a whole number")
        sub.done()
        groups[g] = vals
    if groups["fmu"]:
        from fmu_gateway.params import FmuParams
        from swarm_proto.errors import SmiConfigError

        try:
            FmuParams().with_updates(**groups["fmu"])
        except SmiConfigError as e:
            t.fail("fmu", str(e))
    t.done()
    return Params(groups["fmu"], groups["vehicle"], groups["planner"])


# ---------------------------------------------------------------- checks of the whole scenario


def validate_scenario(sc: Scenario, source: str | None = None) -> None:
    """What one field cannot say alone; the file's loader and the CLI overrides both end here.
    Raises ScenarioError naming `source` (default the scenario's file), the field and the reason."""
    src = source or sc.source
    _check_grid(sc, src)
    _check_corridors(sc, src)


def grid_estimate(polygon: tuple[Point, ...] | list[Point], cell_m: float) -> tuple[float, float]:
    """(cells the coverage grid will hold, at most; cells of the bounding box the builder visits),
    from the geometry alone: nothing is allocated."""
    ns, es = [p[0] for p in polygon], [p[1] for p in polygon]
    rows = max(1.0, math.ceil((max(ns) - min(ns)) / cell_m))
    cols = max(1.0, math.ceil((max(es) - min(es)) / cell_m))
    perimeter = sum(math.dist(polygon[i], polygon[(i + 1) % len(polygon)]) for i in range(len(polygon)))
    inside = polygon_area(polygon) / cell_m**2 + perimeter / cell_m + len(polygon)
    return min(rows * cols, inside), rows * cols


def _check_grid(sc: Scenario, src: str) -> None:
    poly, cell, n = sc.area.polygon, sc.area.cell_m, sc.agents.count
    cells, scan = grid_estimate(poly, cell)
    ns, es = [p[0] for p in poly], [p[1] for p in poly]
    size = f"a {max(ns) - min(ns):.0f} x {max(es) - min(es):.0f} m area in {cell:g} m cells"
    need = cells * GRID_BYTES_PER_CELL * n
    if cells > MAX_GRID_CELLS or scan > MAX_GRID_SCAN or need > MAX_GRID_BYTES:
        # the smallest cell edge that passes all three bounds (area and scan scale with 1/cell^2)
        k = max(cells / MAX_GRID_CELLS, scan / MAX_GRID_SCAN, need / MAX_GRID_BYTES)
        hint = math.ceil(cell * math.sqrt(k) * 1.05 * 10) / 10
        raise ScenarioError(src, "area.cell_m", f"{size} is a grid of ~{cells:.3g} cells ({scan:.3g} visited), needing "
                            f"~{_bytes(need)} for {n} agents; the limits are {MAX_GRID_CELLS} cells (16-bit cell numbers "
                            f"on the mesh) and {_bytes(MAX_GRID_BYTES)}: use cell_m >= {hint:g} or a smaller area")


def _bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.3g} {unit}"
        n /= 1024
    return f"{n:.3g} TiB"


def _check_corridors(sc: Scenario, src: str) -> None:
    """Every agent's RTB corridor (paper §IV-B: an altitude per agent id, companion.config's rule) must lie
    inside the geofence's altitude band and, as RTL_RETURN_ALT, inside that parameter's range."""
    from companion.config import FMU_GF_MARGIN_M, SwarmConfig
    from sim_bridge.vehicle_params import PARAM_SPECS

    fence_lo = sc.geofence.alt_min_m
    # A corridor within the FMU's breach margin of the ceiling would trip its C_fence row on every return.
    margin = float(sc.params.fmu.get("FMU_GF_MARGIN", FMU_GF_MARGIN_M))
    fence_hi = sc.geofence.alt_max_m - margin
    rtl = PARAM_SPECS["RTL_RETURN_ALT"]
    explicit_rtl = "RTL_RETURN_ALT" in sc.params.vehicle  # then vehicle_params keeps the scenario's value
    limit = fence_hi if explicit_rtl else min(fence_hi, rtl.hi)

    def span(count: int) -> tuple[float, float, float, float]:
        fsm = SwarmConfig.from_scenario(replace(sc, agents=replace(sc.agents, count=count, homes=()))).fsm
        return fsm.corridor_alt(0), fsm.corridor_alt(count - 1), fsm.rtb_base_alt_m, fsm.rtb_step_m

    n = sc.agents.count
    bottom, top, base, step = span(n)
    if bottom < fence_lo:
        raise ScenarioError(src, "params.planner.RTB_BASE_ALT_M", f"the lowest RTB corridor, {bottom:g} m, is below "
                            f"geofence.alt_min_m = {fence_lo:g} m")
    if top <= limit:
        return
    lo, hi = 1, n - 1  # the most agents whose corridors fit, by bisection (the step depends on the count)
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if span(mid)[1] <= limit:
            lo = mid
        else:
            hi = mid - 1
    fits = lo if span(lo)[1] <= limit else 0
    what = (f"geofence.alt_max_m = {sc.geofence.alt_max_m:g} m less the FMU's breach margin {margin:g} m"
            if limit == fence_hi else f"RTL_RETURN_ALT's limit of {rtl.hi:g} m")
    raise ScenarioError(src, "agents.count", f"{n} agents need RTB corridors up to {top:g} m ({base:g} m + {n - 1} x "
                        f"{step:g} m), above {what}: at most {fits} agents fit; raise geofence.alt_max_m or lower "
                        "[params.planner] RTB_BASE_ALT_M / RTB_STEP_M")


# ---------------------------------------------------------------- overrides


def with_agents(sc: Scenario, n: int, source: str = "--agents") -> Scenario:
    """The scenario flown by `n` agents: homes regenerated from the layout; faults on missing agents dropped.
    The same limits as `agents.count` in a file (ScenarioError naming `source`)."""
    check_integer(source, "agents.count", n, 1, MAX_AGENTS)
    if n == sc.agents.count:
        return sc
    kept = tuple(f for f in sc.faults if f.agent < n)
    notes = list(sc.notes)
    notes += [f"fault {f.kind} at {f.t_s:g} s on agent {f.agent_id} dropped: only {n} agents" for f in sc.faults if f.agent >= n]
    agents = replace(sc.agents, count=n, homes=())
    if sc.agents.homes:
        notes.append(f"explicit homes replaced by a {sc.agents.layout} layout for {n} agents")
    retasks = tuple(r for r in sc.retasks if r.agent < n)
    out = replace(sc, agents=agents, faults=kept, retasks=retasks, notes=tuple(notes))
    validate_scenario(out, source)
    return out


def with_overrides(sc: Scenario, seed: int | None = None, duration_s: float | None = None) -> Scenario:
    """`--seed` and `--duration`, within the file's limits; faults after the new end are dropped with a note."""
    out = sc
    if seed is not None:
        out = replace(out, seed=check_integer("--seed", "seed", seed, 0, MAX_SEED))
    if duration_s is not None:
        duration_s = check_number("--duration", "duration_s", duration_s, *DURATION_RANGE)
        late = [f for f in out.faults if f.t_s > duration_s]
        notes = out.notes + tuple(f"fault {f.kind} at {f.t_s:g} s dropped: after --duration {duration_s:g}" for f in late)
        out = replace(out, duration_s=duration_s, faults=tuple(f for f in out.faults if f.t_s <= duration_s), notes=notes)
    return out


# ---------------------------------------------------------------- writing back


_TOML_ESCAPES = {"\\": "\\\\", '"': '\\"', "\n": "\\n", "\t": "\\t", "\r": "\\r", "\b": "\\b", "\f": "\\f"}


def _tv(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + "".join(_TOML_ESCAPES.get(c) or (f"\\u{ord(c):04x}" if ord(c) < 32 or ord(c) == 127 else c)
                             for c in v) + '"'
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, tuple | list):
        return "[" + ", ".join(_tv(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


def scenario_to_toml(sc: Scenario) -> str:
    """TOML text that `parse_scenario` turns back into the same scenario (source and notes aside)."""
    out = [f"name = {_tv(sc.name)}", f"description = {_tv(sc.description)}", f"duration_s = {_tv(sc.duration_s)}",
           f"seed = {sc.seed}"]  # fmt: skip

    def table(name: str, items: dict[str, Any]) -> None:
        out.append(f"\n[{name}]")
        out.extend(f"{k} = {_tv(v)}" for k, v in items.items() if v is not None and v != ())

    table("origin", {"lat": sc.origin.lat, "lon": sc.origin.lon, "alt": sc.origin.alt})
    table("agents", {"count": sc.agents.count, "layout": sc.agents.layout, "spacing_m": sc.agents.spacing_m,
                     "homes": sc.agents.homes})  # fmt: skip
    table("area", {"polygon": sc.area.polygon, "sectors": sc.area.sectors, "cell_m": sc.area.cell_m})
    table("camera", {"altitude_m": sc.camera.altitude_m, "footprint_m": sc.camera.footprint_m, "speed_ms": sc.camera.speed_ms})
    table("wind", {"n": sc.wind.n, "e": sc.wind.e, "gust": sc.wind.gust})
    table("mesh", {"loss": sc.mesh.loss, "delay_s": sc.mesh.delay_s, "range_m": sc.mesh.range_m, "aead": sc.mesh.aead})
    table("odcas", {"reactive": sc.odcas.reactive, "strategic": sc.odcas.strategic, **vars(sc.odcas.sensor),
                    "one_corridor": sc.odcas.one_corridor})  # fmt: skip
    table("geofence", {"polygon": sc.geofence.polygon, "alt_min_m": sc.geofence.alt_min_m, "alt_max_m": sc.geofence.alt_max_m,
                       "margin_m": sc.geofence.margin_m})  # fmt: skip
    table("targets", {"count": sc.targets.count, "positions": sc.targets.positions})
    for group in ("fmu", "vehicle", "planner"):
        table(f"params.{group}", dict(getattr(sc.params, group)))
    for f in sc.faults:
        out.append("\n[[faults]]")
        out += [f"t_s = {_tv(f.t_s)}", f"agent = {_tv(f.agent_id)}", f"kind = {_tv(f.kind)}", f"instance = {f.instance}",
                f"magnitude = {_tv(f.magnitude)}"]  # fmt: skip
        if f.duration_s is not None:
            out.append(f"duration_s = {_tv(f.duration_s)}")
    for r in sc.retasks:
        out.append("\n[[retasks]]")
        out += [f"t_s = {_tv(r.t_s)}", f"agent = {_tv(agent_id(r.agent))}", f"to = {_tv(r.to)}", f"alt_m = {_tv(r.alt_m)}"]
    return "\n".join(out) + "\n"
