"""The run folder of DESIGN.md §5: everything a run leaves behind, enough to rebuild its report.

Public API:
- `RunFolder.create(out_dir: str | Path | None, scenario_name: str, root="runs", now=None) -> RunFolder`
  (default ``runs/<scenario>-<UTC timestamp>/``): always a fresh folder, never one an earlier run wrote
  into: an `out_dir` (or default name) that exists and is not empty gets ``-2``, ``-3``, ... appended.
  The scenario name is made safe (`scenario.safe_name`), so the default folder is always inside `root`.
  `RunFolderError` (one line) when it cannot be made. `RunFolder.open(path)` for an existing one.
  `.save_scenario(scenario) -> Path` (scenario.toml as flown). Paths: `.summary`, `.events`, `.report`, `.trajectory`, `.coverage`, `.geometry`, `.scenario_copy`,
  `.tlog(agent_id)` -> agent_<id>.tlog, `.smi_log(agent_id, ext="log")` -> smi_<id>.log.
- `EventLog(path)`: `.emit(t, agent, event, **fields)` writes one JSON object per line, flushed per line;
  `.close()`, context manager. `read_events(path) -> list[dict]` skips a torn last line.
- `Summary` and its parts `FaultResult`, `CoverageResult`, `TaskResult`, `TargetResult`, `SafetyResult`,
  `SecurityResult` (dataclasses; `Summary.to_dict()`, `Summary.from_dict(d)`), exactly the §5 contract.
- `validate_summary(d: dict) -> None` raises `SummaryError` naming the offending field. `complete` is
  true and `reason` null for a run that reached its end; false with the reason (signal, write error,
  crash) otherwise. `incomplete_summary(scenario, mode, seed, agents, reason, ...)`: a valid one for a run
  that stopped before it had anything to count.
- `write_summary(path_or_folder, summary: Summary | dict) -> Path`, `read_summary(path_or_folder) -> dict`.
- `Recorder(folder, min_interval_s=0.5)`: the world feeds it during a run:
  `.set_geometry(area, sectors=(), cell_m=10, geofence=(), alt_band=None, homes=None, targets=(), origin=None,
  sector_cells=(), **extra)`,
  `.geometry_from_scenario(scenario, sectors=(), sector_cells=(), cell_m=None)`, `.searched_cells(centres)`,
  `.sample(t, agent, north, east, alt, mode, health_vector, task, battery_soc)` (throttled per agent),
  `.coverage(t, fraction)`, `.flush()`, `.close()`. Files: trajectory.csv, coverage.csv, geometry.json
  (written with allow_nan=False: a non-finite number is refused, never written as NaN).
- `read_trajectory(path) -> dict[agent_id, list[row dict]]`, `read_coverage(path) -> list[(t, fraction)]`.

Agents are named by their letter id ("A") in these files; summary.json's `faults[].agent` is the 0-based
index (A = 0) as the §5 contract says int.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import errno
import json
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from swarm_proto.errors import SwarmError, UserError

if TYPE_CHECKING:
    from swarm_sitl.scenario import Scenario

MODES = ("lockstep", "realtime")
SIGMA_VALUES = ("NOMINAL", "DEGRADED", "FAILED")
TRAJECTORY_FIELDS = ("t", "agent", "north", "east", "alt", "mode", "sigma_nav", "sigma_prop", "sigma_comm", "task", "battery_soc")


class RunFolderError(UserError, OSError):
    """A run folder that cannot be made or written; one line naming the folder and the reason."""


class SummaryError(SwarmError, ValueError):
    """summary.json does not match the contract; `field` is the dotted path of the first wrong field."""

    def __init__(self, field_name: str, reason: str) -> None:
        super().__init__(f"summary.{field_name}: {reason}")
        self.field = field_name
        self.reason = reason


# ---------------------------------------------------------------- folder


@dataclass(frozen=True)
class RunFolder:
    path: Path

    @classmethod
    def create(
        cls, out_dir: str | os.PathLike[str] | None, scenario_name: str, root: str | os.PathLike[str] = "runs",
        now: datetime | None = None,
    ) -> RunFolder:  # fmt: skip
        if out_dir is not None:
            base = Path(out_dir)
        else:
            from swarm_sitl.scenario import safe_name

            stamp = (now or datetime.now(UTC)).strftime("%Y%m%dT%H%M%SZ")
            base = Path(root) / f"{safe_name(scenario_name)}-{stamp}"
        try:
            return cls(_fresh_dir(base, reuse_empty=out_dir is not None))
        except OSError as e:
            why = e.strerror or str(e)
            if isinstance(e, FileExistsError) and e.filename and not Path(e.filename).is_dir():
                why = f"{e.filename} is a file, not a folder"
            raise RunFolderError(f"{base}: cannot make a run folder: {why}") from None

    @classmethod
    def open(cls, path: str | os.PathLike[str]) -> RunFolder:
        p = Path(path)
        if not p.is_dir():
            raise FileNotFoundError(f"{p}: not a run folder")
        return cls(p)

    @property
    def summary(self) -> Path:
        return self.path / "summary.json"

    @property
    def events(self) -> Path:
        return self.path / "events.jsonl"

    @property
    def report(self) -> Path:
        return self.path / "report.html"

    @property
    def trajectory(self) -> Path:
        return self.path / "trajectory.csv"

    @property
    def coverage(self) -> Path:
        return self.path / "coverage.csv"

    @property
    def geometry(self) -> Path:
        return self.path / "geometry.json"

    @property
    def scenario_copy(self) -> Path:
        return self.path / "scenario.toml"

    def save_scenario(self, sc: Scenario) -> Path:
        """The scenario as flown (overrides applied), so the run can be repeated from the folder."""
        from swarm_sitl.scenario import scenario_to_toml

        def comment(text: str) -> str:
            return "".join(c if c.isprintable() else "?" for c in text)

        notes = "".join(f"# note: {comment(n)}\n" for n in sc.notes)
        self.scenario_copy.write_text(f"# flown from {comment(sc.source)}\n{notes}" + scenario_to_toml(sc),
                                      encoding="utf-8")
        return self.scenario_copy

    def tlog(self, agent: str) -> Path:
        return self.path / f"agent_{agent}.tlog"

    def smi_log(self, agent: str, ext: str = "log") -> Path:
        """python-can log: ext "log" (can.CanutilsLogWriter, text) or "blf"/"asc" (can.Logger picks by suffix)."""
        return self.path / f"smi_{agent}.{ext}"


def _fresh_dir(base: Path, reuse_empty: bool) -> Path:
    """`base` if it can be made (or, with `reuse_empty`, exists and is empty), else the first of base-2,
    base-3, ... that can be made."""
    base.parent.mkdir(parents=True, exist_ok=True)
    p = base
    for i in range(2, 1000):
        try:
            p.mkdir(exist_ok=False)
            return p
        except FileExistsError:
            if reuse_empty and p == base and p.is_dir() and not p.is_symlink() and not any(p.iterdir()):
                return p  # an empty --out made for this run (mktemp -d, a test's tmp dir)
        p = base.with_name(f"{base.name}-{i}")
    raise FileExistsError(errno.EEXIST, f"{base}-2 .. -999 all exist")


# ---------------------------------------------------------------- events


def _jsonable(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if hasattr(v, "name") and hasattr(v, "value") and not isinstance(v, int | float | str):
        return v.name  # enums: SigmaState.DEGRADED -> "DEGRADED"
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return {k: _jsonable(x) for k, x in dataclasses.asdict(v).items()}
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple | set | frozenset):
        return [_jsonable(x) for x in v]
    if isinstance(v, Path):
        return str(v)
    return v


class EventLog:
    """events.jsonl writer: one object per line, flushed each line so a crash loses at most one event."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self._f: IO[str] | None = self.path.open("a", encoding="utf-8")
        self.count = 0

    def emit(self, t: float, agent: str | int | None, event: str, **fields: Any) -> None:
        if self._f is None:
            raise ValueError(f"{self.path}: event log is closed")
        rec = {"t": round(float(t), 6), "agent": agent, "event": event}
        rec.update({k: _jsonable(v) for k, v in fields.items()})
        self._f.write(json.dumps(rec, separators=(",", ":"), default=str) + "\n")
        self._f.flush()
        self.count += 1

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    def __enter__(self) -> EventLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_events(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    p = Path(path)
    if not p.exists():
        return []
    out = []
    for line in p.read_text(encoding="utf-8").splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue  # a torn line from a killed run
        if isinstance(rec, dict):
            out.append(rec)
    return out


# ---------------------------------------------------------------- summary (DESIGN.md §5, exactly)


@dataclass
class FaultResult:
    agent: int
    kind: str
    onset_s: float
    detected_s: float | None = None
    enforced_s: float | None = None
    propagated_s: float | None = None
    reallocated_s: float | None = None
    health_vector: list[str] = field(default_factory=lambda: ["NOMINAL", "NOMINAL", "NOMINAL"])
    contained: bool = False
    max_tilt_deg: float = 0.0


@dataclass
class CoverageResult:
    cells_total: int = 0
    cells_searched: int = 0
    fraction: float = 0.0
    complete_s: float | None = None


@dataclass
class TaskResult:
    auctions: int = 0
    orphaned: int = 0
    duplicated: int = 0


@dataclass
class TargetResult:
    total: int = 0
    found: int = 0
    first_found_s: float | None = None


@dataclass
class SafetyResult:
    crashes: int = 0
    geofence_breaches: int = 0
    min_separation_m: float = 0.0
    spurious_enforcements: int = 0


@dataclass
class SecurityResult:
    rejected_unsigned: int = 0
    rejected_bad_signature: int = 0
    rejected_replay: int = 0
    rejected_smi_auth: int = 0
    more: dict[str, int] = field(default_factory=dict)  # the block may grow (DESIGN §5): every other counter

    @classmethod
    def from_dict(cls, d: dict[str, int]) -> SecurityResult:
        core = {k: d[k] for k in _OBJS["security"]}
        return cls(**core, more={k: v for k, v in d.items() if k not in core})


@dataclass
class Summary:
    scenario: str
    mode: str
    seed: int
    agents: int
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    real_time_factor: float = 0.0
    faults: list[FaultResult] = field(default_factory=list)
    coverage: CoverageResult = field(default_factory=CoverageResult)
    tasks: TaskResult = field(default_factory=TaskResult)
    targets: TargetResult = field(default_factory=TargetResult)
    safety: SafetyResult = field(default_factory=SafetyResult)
    security: SecurityResult = field(default_factory=SecurityResult)
    complete: bool = True
    reason: str | None = None
    odcas: dict[str, Any] | None = None  # the optional `odcas` block, as written (None: the run had none)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        if d["odcas"] is None:
            del d["odcas"]
        d["security"].update(d["security"].pop("more"))
        d["faults"] = [{**f, "health_vector": list(f["health_vector"])} for f in d["faults"]]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Summary:
        validate_summary(d)
        return cls(
            scenario=d["scenario"], mode=d["mode"], seed=d["seed"], agents=d["agents"], sim_time_s=d["sim_time_s"],
            wall_time_s=d["wall_time_s"], real_time_factor=d["real_time_factor"],
            faults=[FaultResult(**f) for f in d["faults"]], coverage=CoverageResult(**d["coverage"]),
            tasks=TaskResult(**d["tasks"]), targets=TargetResult(**d["targets"]), safety=SafetyResult(**d["safety"]),
            security=SecurityResult.from_dict(d["security"]), complete=d["complete"], reason=d["reason"],
            odcas=d.get("odcas"),
        )  # fmt: skip


OPEN_ENDED = ("security",)  # objects that may carry more integer counters than the minimum below
# field -> (type tag); "f" float, "f?" float|null, "i" int, "s" str, "s?" str|null, "b" bool
_TOP = {"scenario": "s", "mode": "s", "seed": "i", "agents": "i", "sim_time_s": "f", "wall_time_s": "f",
        "real_time_factor": "f", "faults": "list", "coverage": "obj", "tasks": "obj", "targets": "obj",
        "safety": "obj", "security": "obj", "complete": "b", "reason": "s?"}  # fmt: skip
_FAULT = {"agent": "i", "kind": "s", "onset_s": "f", "detected_s": "f?", "enforced_s": "f?", "propagated_s": "f?",
          "reallocated_s": "f?", "health_vector": "hv", "contained": "b", "max_tilt_deg": "f"}  # fmt: skip
_OBJS = {
    "coverage": {"cells_total": "i", "cells_searched": "i", "fraction": "f", "complete_s": "f?"},
    "tasks": {"auctions": "i", "orphaned": "i", "duplicated": "i"},
    "targets": {"total": "i", "found": "i", "first_found_s": "f?"},
    "safety": {"crashes": "i", "geofence_breaches": "i", "min_separation_m": "f", "spurious_enforcements": "i"},
    "security": {"rejected_unsigned": "i", "rejected_bad_signature": "i", "rejected_replay": "i", "rejected_smi_auth": "i"},
}
# Blocks a summary may carry (every run since issue 13 writes them; older run folders stay readable).
_OPTIONAL_OBJS = {
    "odcas": {"reactive": "b", "strategic": "b", "reported": "i", "activations": "i", "setpoints": "i",
              "tau_od_p50_s": "f?", "tau_od_max_s": "f?", "d_min_m": "f", "v_rel_max_mps": "f",
              "d_min_over_v_rel_s": "f?", "pairs": "list"},
}
_PAIR = {"a": "s", "b": "s", "min_separation_m": "f", "at_s": "f?", "closing_max_mps": "f"}


def _check(where: str, v: Any, tag: str) -> None:
    is_num = isinstance(v, int | float) and not isinstance(v, bool)
    if tag == "s":
        ok, want = isinstance(v, str), "a string"
    elif tag == "i":
        ok, want = isinstance(v, int) and not isinstance(v, bool), "an integer"
    elif tag == "s?":
        ok, want = v is None or isinstance(v, str), "a string or null"
    elif tag == "b":
        ok, want = isinstance(v, bool), "true or false"
    elif tag == "f":
        ok, want = is_num and math.isfinite(v), "a finite number"
    elif tag == "f?":
        ok, want = v is None or (is_num and math.isfinite(v)), "a number or null"
    elif tag == "hv":
        ok = isinstance(v, list) and len(v) == 3 and all(s in SIGMA_VALUES for s in v)
        want = f"[sigma_nav, sigma_prop, sigma_comm], each one of {', '.join(SIGMA_VALUES)}"
    else:
        raise AssertionError(tag)
    if not ok:
        raise SummaryError(where, f"expected {want}, got {v!r}")


def _check_keys(where: str, d: Any, spec: dict[str, str], open_ended: bool = False) -> None:
    if not isinstance(d, dict):
        raise SummaryError(where or "<root>", f"expected an object, got {type(d).__name__}")
    prefix = f"{where}." if where else ""
    for k in spec:
        if k not in d:
            raise SummaryError(prefix + k, "missing")
    for k in d:
        if k not in spec and not open_ended:
            raise SummaryError(prefix + str(k), "not in the DESIGN.md §5 contract")
        if k not in spec:
            _check(prefix + str(k), d[k], "i")


def validate_summary(d: Any) -> None:
    """Raise SummaryError at the first field that breaks the DESIGN.md §5 contract (names and types)."""
    extra = {k: "obj" for k in _OPTIONAL_OBJS if isinstance(d, dict) and k in d}
    _check_keys("", d, {**_TOP, **extra})
    for k, tag in _TOP.items():
        if tag not in ("list", "obj"):
            _check(k, d[k], tag)
    if d["mode"] not in MODES:
        raise SummaryError("mode", f"expected one of {', '.join(MODES)}, got {d['mode']!r}")
    if not isinstance(d["faults"], list):
        raise SummaryError("faults", f"expected a list, got {type(d['faults']).__name__}")
    for i, f in enumerate(d["faults"]):
        _check_keys(f"faults[{i}]", f, _FAULT)
        for k, tag in _FAULT.items():
            _check(f"faults[{i}].{k}", f[k], tag)
    for name, spec in _OBJS.items():
        _check_keys(name, d[name], spec, open_ended=name in OPEN_ENDED)
        for k, tag in spec.items():
            _check(f"{name}.{k}", d[name][k], tag)
    for name in extra:
        _check_keys(name, d[name], _OPTIONAL_OBJS[name])
        for k, tag in _OPTIONAL_OBJS[name].items():
            if tag != "list":
                _check(f"{name}.{k}", d[name][k], tag)
    if "odcas" in d:
        if not isinstance(d["odcas"]["pairs"], list):
            raise SummaryError("odcas.pairs", f"expected a list, got {type(d['odcas']['pairs']).__name__}")
        for i, pr in enumerate(d["odcas"]["pairs"]):
            _check_keys(f"odcas.pairs[{i}]", pr, _PAIR)
            for k, tag in _PAIR.items():
                _check(f"odcas.pairs[{i}].{k}", pr[k], tag)
    if not 0.0 <= d["coverage"]["fraction"] <= 1.0:
        raise SummaryError("coverage.fraction", f"expected 0..1, got {d['coverage']['fraction']!r}")
    if d["complete"] and d["reason"] is not None:
        raise SummaryError("reason", f"a complete run has no reason, got {d['reason']!r}")
    if not d["complete"] and not d["reason"]:
        raise SummaryError("reason", "an incomplete run says why (signal, write error, crash)")


def incomplete_summary(scenario: str, mode: str, seed: int, agents: int, reason: str, sim_time_s: float = 0.0,
                       wall_time_s: float = 0.0) -> dict[str, Any]:
    """A valid summary for a run that stopped before it had anything to count (every count zero)."""
    s = Summary(scenario=scenario, mode=mode, seed=seed, agents=agents, sim_time_s=round(sim_time_s, 3),
                wall_time_s=round(wall_time_s, 3), complete=False, reason=reason)
    s.safety.min_separation_m = -1.0
    return s.to_dict()


def _summary_path(p: str | os.PathLike[str] | RunFolder) -> Path:
    if isinstance(p, RunFolder):
        return p.summary
    q = Path(p)
    return q / "summary.json" if q.is_dir() else q


def write_summary(path: str | os.PathLike[str] | RunFolder, summary: Summary | dict[str, Any]) -> Path:
    """Validate, then write atomically (a reader never sees half a summary)."""
    d = summary.to_dict() if isinstance(summary, Summary) else summary
    validate_summary(d)
    out = _summary_path(path)
    tmp = out.with_suffix(".json.tmp")
    try:
        tmp.write_text(json.dumps(d, indent=2, allow_nan=False) + "\n", encoding="utf-8")
        os.replace(tmp, out)
    except OSError:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    return out


def read_summary(path: str | os.PathLike[str] | RunFolder) -> dict[str, Any]:
    d = json.loads(_summary_path(path).read_text(encoding="utf-8"))
    validate_summary(d)
    return d


# ---------------------------------------------------------------- recorder


def _sigma(v: Any) -> str:
    return str(getattr(v, "name", v)).upper()


class Recorder:
    """Trajectory, coverage and geometry of a run, as CSV/JSON in the folder; throttled to ~2 Hz per agent."""

    def __init__(self, folder: RunFolder, min_interval_s: float = 0.5) -> None:
        self.folder = folder
        self.min_interval_s = min_interval_s
        self._last: dict[str, float] = {}
        self._last_cov = -math.inf
        self._traj_f = folder.trajectory.open("w", newline="", encoding="utf-8")
        self._traj = csv.writer(self._traj_f)
        self._traj.writerow(TRAJECTORY_FIELDS)
        self._cov_f = folder.coverage.open("w", newline="", encoding="utf-8")
        self._cov = csv.writer(self._cov_f)
        self._cov.writerow(("t", "fraction"))
        self._cov_rows = 0
        self.samples = 0
        self._geo: dict[str, Any] = {}

    def set_geometry(
        self, area: Sequence[Sequence[float]], sectors: Iterable[Sequence[Sequence[float]]] = (), cell_m: float = 10.0,
        geofence: Sequence[Sequence[float]] = (), alt_band: tuple[float, float] | None = None,
        homes: dict[str, Sequence[float]] | None = None, targets: Iterable[Sequence[float]] = (),
        origin: dict[str, float] | None = None, sector_cells: Iterable[Iterable[Sequence[float]]] = (), **extra: Any,
    ) -> None:  # fmt: skip
        """Polygons are lists of (north, east) metres. Sectors either as polygons (`sectors`) or, as the
        planner makes them, as the centres of their cells (`sector_cells[k]`, squares of `cell_m`)."""
        geo: dict[str, Any] = {
            "area": [list(map(float, p)) for p in area],
            "sectors": [[list(map(float, p)) for p in s] for s in sectors],
            "cell_m": float(cell_m),
            "geofence": [list(map(float, p)) for p in geofence],
            "alt_band": list(alt_band) if alt_band else None,
            "homes": {k: list(map(float, v)) for k, v in (homes or {}).items()},
            "targets": [list(map(float, p)) for p in targets],
            "origin": origin or {},
            "sector_cells": [[[round(float(c), 3) for c in p] for p in cells] for cells in sector_cells],
            "searched_cells": [],
        }
        geo.update({k: _jsonable(v) for k, v in extra.items()})
        self._geo = geo
        self._write_geometry()

    def searched_cells(self, centres: Iterable[Sequence[float]]) -> None:
        """The cells searched by the end of the run (centres), drawn darker on the map."""
        self._geo["searched_cells"] = [[round(float(c), 3) for c in p] for p in centres]
        self._write_geometry()

    def _write_geometry(self) -> None:
        tmp = self.folder.geometry.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self._geo, indent=1, allow_nan=False), encoding="utf-8")
        os.replace(tmp, self.folder.geometry)

    def geometry_from_scenario(
        self, sc: Scenario, sectors: Iterable[Sequence[Sequence[float]]] = (),
        sector_cells: Iterable[Iterable[Sequence[float]]] = (), cell_m: float | None = None,
    ) -> None:  # fmt: skip
        self.set_geometry(
            sc.area.polygon, sectors=sectors, sector_cells=sector_cells, cell_m=cell_m or sc.area.cell_m, geofence=sc.geofence_polygon(),
            alt_band=(sc.geofence.alt_min_m, sc.geofence.alt_max_m), homes=dict(zip(sc.agent_ids, sc.homes(), strict=True)),
            targets=sc.target_positions(), origin={"lat": sc.origin.lat, "lon": sc.origin.lon, "alt": sc.origin.alt},
            scenario=sc.name,
        )  # fmt: skip

    def sample(
        self, t: float, agent: str | int, north: float, east: float, alt: float, mode: Any,
        health_vector: Sequence[Any], task: Any, battery_soc: float, force: bool = False,
    ) -> bool:  # fmt: skip
        """Record one agent's state unless it was sampled less than `min_interval_s` ago. Returns recorded."""
        if isinstance(agent, int):
            from swarm_sitl.scenario import agent_id

            agent = agent_id(agent)
        last = self._last.get(agent, -math.inf)
        if not force and t - last < self.min_interval_s:
            return False
        self._last[agent] = t
        hv = [_sigma(s) for s in health_vector] + ["NOMINAL"] * (3 - len(health_vector))
        mode_s = str(getattr(mode, "name", mode))
        self._traj.writerow((f"{t:.3f}", agent, f"{north:.2f}", f"{east:.2f}", f"{alt:.2f}", mode_s, *hv[:3],
                             "" if task is None else str(task), f"{battery_soc:.3f}"))  # fmt: skip
        self.samples += 1
        if self.samples % 64 == 0:
            self._traj_f.flush()
        return True

    def coverage(self, t: float, fraction: float, force: bool = False) -> bool:
        if not force and t - self._last_cov < self.min_interval_s:
            return False
        self._last_cov = t
        self._cov.writerow((f"{t:.3f}", f"{fraction:.4f}"))
        self._cov_rows += 1
        if self._cov_rows % 16 == 0:
            self._cov_f.flush()
        return True

    def flush(self) -> None:
        self._traj_f.flush()
        self._cov_f.flush()

    def close(self) -> None:
        """Close both files, the second even when the first cannot be flushed (a full disk)."""
        try:
            if not self._traj_f.closed:
                self._traj_f.close()
        finally:
            if not self._cov_f.closed:
                self._cov_f.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_trajectory(path: str | os.PathLike[str]) -> dict[str, list[dict[str, Any]]]:
    out: dict[str, list[dict[str, Any]]] = {}
    p = Path(path)
    if not p.exists():
        return out
    with p.open(newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            try:
                rec: dict[str, Any] = dict(row)
                for k in ("t", "north", "east", "alt", "battery_soc"):
                    rec[k] = float(row[k])
            except (TypeError, ValueError):
                continue  # torn last line
            out.setdefault(row["agent"], []).append(rec)
    return out


def read_coverage(path: str | os.PathLike[str]) -> list[tuple[float, float]]:
    p = Path(path)
    if not p.exists():
        return []
    out = []
    with p.open(newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            try:
                out.append((float(row["t"]), float(row["fraction"])))
            except (TypeError, ValueError, KeyError):
                continue
    return out
