"""The campaign's fault model as data, and a seeded sampler that turns a run seed into a harness RunSpec.

The model is a TOML file (default `scenarios/faults/default.toml`, format in its header): fault classes
with relative rates, instance and magnitude distributions and a detection bound, plus the distributions
of the agent's state when the fault comes (leg phase, speed, heading, altitude, wind, state of charge,
onset). `sample(model, seed)` draws class by rate, then instance and magnitude, then the state, from
`numpy.random.default_rng(seed)` alone, so a run seed is a complete replay key. `run_seed(campaign_seed, i)`
derives the i-th run's seed (SeedSequence), independent of how many runs there are or who runs them.

Public API: `FaultClass`, `FaultModel`, `load_fault_model(path=None)`, `default_model_path()`,
`sample(model, seed, classes=None) -> RunSpec`, `run_seed(campaign_seed, index) -> int`,
`plan(model, campaign_seed, runs, classes=None) -> list[RunSpec]`, `tau_max_s(loss)`, `FaultModelError`.
"""

from __future__ import annotations

import hashlib
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fmu_gateway.params import FmuParams
from sim_bridge.fdm import ARM_M, IXX, MASS_KG
from swarm_proto.errors import UserError
from swarm_sitl.harness import HARNESS_KINDS, VEHICLE_KINDS, RunSpec
from swarm_sitl.scenario import scenarios_dir

G = 9.80665
HOVER_THRUST_N = MASS_KG * G / 6.0  # per motor
NEVER_S = 60.0  # a bound longer than any harness window (POST_S = 20 s): a fault that does not grow
DISTS = ("const", "uniform", "loguniform", "int", "choice", "mixture")
STATE_KEYS = ("onset_s", "phase", "speed_ms", "heading_deg", "altitude_m", "wind_ms", "wind_dir_deg", "gust_ms",
              "soc0", "lane_side")


class FaultModelError(UserError, ValueError):
    """A fault model file that cannot be used; the message names the file and the field."""


def default_model_path() -> Path:
    return scenarios_dir() / "faults" / "default.toml"


def tau_max_s(loss: float, phi_max_deg: float = 30.0) -> float:
    """Paper §III-C: τ_max = sqrt(2 Δφ_max / φ̈), φ̈ = ΔF·l/I_xx, ΔF = loss × hover thrust of one motor;
    never below TAU_MAX (a 100 % loss gives 0.18 s, 40 % 0.28 s; a 1 % loss hardly tilts at all)."""
    tau = FmuParams().TAU_MAX
    df = max(0.0, loss) * HOVER_THRUST_N
    if df <= 0.0:
        return NEVER_S
    return max(tau, min(NEVER_S, math.sqrt(2.0 * math.radians(phi_max_deg) / (df * ARM_M / IXX))))


def _check_dist(where: str, d: Any) -> dict[str, Any]:
    if not isinstance(d, Mapping):
        return {"dist": "const", "value": d}
    kind = d.get("dist")
    if kind not in DISTS:
        raise FaultModelError(f"{where}: dist must be one of {', '.join(DISTS)}, got {kind!r}")
    need = {"const": ("value",), "uniform": ("lo", "hi"), "loguniform": ("lo", "hi"), "int": ("lo", "hi"),
            "choice": ("values",), "mixture": ("parts",)}[kind]
    for k in need:
        if k not in d:
            raise FaultModelError(f"{where}: {kind} needs {k!r}")
    if kind == "loguniform" and not 0 < d["lo"] <= d["hi"]:
        raise FaultModelError(f"{where}: loguniform needs 0 < lo <= hi")
    if kind in ("uniform", "int") and d["lo"] > d["hi"]:
        raise FaultModelError(f"{where}: lo > hi")
    if kind == "choice":
        w = d.get("weights")
        if not d["values"] or (w is not None and (len(w) != len(d["values"]) or min(w) < 0 or sum(w) <= 0)):
            raise FaultModelError(f"{where}: choice needs values and matching non-negative weights")
    if kind == "mixture":
        parts = [_check_dist(f"{where}.parts[{i}]", p) for i, p in enumerate(d["parts"])]
        if not parts or any(float(p.get("weight", 1.0)) < 0 for p in d["parts"]):
            raise FaultModelError(f"{where}: mixture needs parts with non-negative weights")
        return {**d, "parts": [{**p, "weight": float(q.get("weight", 1.0))} for p, q in zip(parts, d["parts"], strict=True)]}
    return dict(d)


def draw(rng: np.random.Generator, d: Mapping[str, Any]) -> Any:
    kind = d["dist"]
    if kind == "const":
        return d["value"]
    if kind == "uniform":
        return float(rng.uniform(d["lo"], d["hi"]))
    if kind == "loguniform":
        return float(math.exp(rng.uniform(math.log(d["lo"]), math.log(d["hi"]))))
    if kind == "int":
        return int(rng.integers(d["lo"], d["hi"] + 1))
    if kind == "choice":
        w = np.asarray(d.get("weights") or [1.0] * len(d["values"]), dtype=float)
        return d["values"][int(rng.choice(len(w), p=w / w.sum()))]
    parts = d["parts"]
    w = np.asarray([p["weight"] for p in parts], dtype=float)
    return draw(rng, parts[int(rng.choice(len(parts), p=w / w.sum()))])


def _check_bound(where: str, b: Any) -> float | str | dict[str, float]:
    def positive(x: Any) -> bool:
        return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) and x > 0

    if b == "tau_max" or positive(b):
        return b
    if isinstance(b, dict) and set(b) == {"crossing_m", "then_s"} and all(positive(v) for v in b.values()):
        return {k: float(v) for k, v in b.items()}
    raise FaultModelError(f"{where} must be seconds > 0, \"tau_max\", or {{crossing_m = m > 0, then_s = s > 0}} "
                          f"(a drift), got {b!r}")


@dataclass(frozen=True)
class FaultClass:
    name: str
    kind: str
    rate: float
    instance: dict[str, Any] = field(default_factory=lambda: {"dist": "const", "value": 0})
    magnitude: dict[str, Any] = field(default_factory=lambda: {"dist": "const", "value": 1.0})
    bound: float | str | Mapping[str, float] = 0.1  # seconds, "tau_max", or {crossing_m, then_s} (a drift)
    lambda_fc: bool = False  # one of the flight-computer classes the CTMC's λ_FC stands for
    state: dict[str, dict[str, Any]] = field(default_factory=dict)  # per-class overrides of the state

    def bound_for(self, magnitude: float) -> float:
        """The detection bound of one injection: a fixed time; TAU_MAX or the time the lost thrust needs to tilt
        the hexa 30° ("tau_max"); or, for a fault whose error grows at `magnitude` m/s from nothing (a drift),
        the time it needs to grow to `crossing_m` (the least error the sensors can tell from their own noise)
        plus `then_s` to detect it (at most NEVER_S)."""
        if self.bound == "tau_max":
            return tau_max_s(magnitude)
        if isinstance(self.bound, Mapping):
            return min(NEVER_S, self.bound["crossing_m"] / magnitude + self.bound["then_s"]) if magnitude > 0 else NEVER_S
        return float(self.bound)


@dataclass(frozen=True)
class FaultModel:
    classes: tuple[FaultClass, ...]
    state: dict[str, dict[str, Any]]
    source: str = "<string>"
    digest: str = ""  # SHA-256 of the file's bytes: a campaign records which model it drew from

    def by_name(self) -> dict[str, FaultClass]:
        return {c.name: c for c in self.classes}

    @property
    def rates(self) -> dict[str, float]:
        return {c.name: c.rate for c in self.classes}


def parse_fault_model(text: str, source: str = "<string>") -> FaultModel:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise FaultModelError(f"{source}: {exc}") from None
    state_raw = data.get("state", {})
    state = {k: _check_dist(f"{source}: state.{k}", v) for k, v in state_raw.items()}
    missing = [k for k in STATE_KEYS if k not in state]
    if missing:
        raise FaultModelError(f"{source}: state: missing {', '.join(missing)}")
    known = set(VEHICLE_KINDS) | set(HARNESS_KINDS)
    classes = []
    for i, c in enumerate(data.get("class", [])):
        where = f"{source}: class[{i}]"
        name = c.get("name")
        if not isinstance(name, str) or not name:
            raise FaultModelError(f"{where}: name missing")
        if c.get("kind") not in known:
            raise FaultModelError(f"{where} ({name}): kind: unknown {c.get('kind')!r} (expected one of {', '.join(sorted(known))})")
        rate = c.get("rate")
        if not isinstance(rate, int | float) or isinstance(rate, bool) or not rate >= 0:
            raise FaultModelError(f"{where} ({name}): rate must be a number >= 0")
        bound = _check_bound(f"{where} ({name}): bound_s", c.get("bound_s", 0.1))
        over = {k: _check_dist(f"{where}.state.{k}", v) for k, v in c.get("state", {}).items()}
        classes.append(FaultClass(
            name, c["kind"], float(rate), _check_dist(f"{where}.instance", c.get("instance", 0)),
            _check_dist(f"{where}.magnitude", c.get("magnitude", 1.0)), bound, bool(c.get("lambda_fc", False)), over))
    if not classes:
        raise FaultModelError(f"{source}: no [[class]]")
    if len({c.name for c in classes}) != len(classes):
        raise FaultModelError(f"{source}: class names must be unique")
    if sum(c.rate for c in classes) <= 0:
        raise FaultModelError(f"{source}: every rate is 0")
    return FaultModel(tuple(classes), state, source, hashlib.sha256(text.encode()).hexdigest())


def load_fault_model(path: str | Path | None = None) -> FaultModel:
    p = Path(path) if path is not None else default_model_path()
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise FaultModelError(f"{p}: cannot read ({exc.strerror or exc})") from None
    return parse_fault_model(text, str(p))


def run_seed(campaign_seed: int, index: int) -> int:
    """The index-th run's seed: a 63-bit integer from SeedSequence([campaign_seed, index])."""
    return int(np.random.SeedSequence([int(campaign_seed), int(index)]).generate_state(1, np.uint64)[0] >> np.uint64(1))


def sample(model: FaultModel, seed: int, classes: Sequence[str] | None = None) -> RunSpec:
    """One run, drawn from `seed` alone: class by rate, instance, magnitude, then the agent's state."""
    pool = [c for c in model.classes if classes is None or c.name in classes]
    if not pool:
        raise FaultModelError(f"{model.source}: none of the classes {list(classes or [])} is in the model")
    rng = np.random.default_rng(seed)
    w = np.asarray([c.rate for c in pool], dtype=float)
    if w.sum() <= 0:
        w = np.ones(len(pool))
    fc = pool[int(rng.choice(len(pool), p=w / w.sum()))]
    instance = int(draw(rng, fc.instance))
    magnitude = round(float(draw(rng, fc.magnitude)), 4)
    st = {k: draw(rng, {**model.state, **fc.state}[k]) for k in STATE_KEYS}
    wdir = math.radians(float(st["wind_dir_deg"]))
    return RunSpec(
        seed=int(seed), fault_class=fc.name, kind=fc.kind, instance=instance, magnitude=magnitude,
        onset_s=round(float(st["onset_s"]), 3), phase=str(st["phase"]), speed_ms=round(float(st["speed_ms"]), 2),
        heading_deg=round(float(st["heading_deg"]), 1), altitude_m=round(float(st["altitude_m"]), 1),
        wind_n=round(float(st["wind_ms"]) * math.cos(wdir), 2), wind_e=round(float(st["wind_ms"]) * math.sin(wdir), 2),
        gust=round(float(st["gust_ms"]), 2), soc0=round(float(st["soc0"]), 3), lane_side=int(st["lane_side"]),
        bound_s=round(fc.bound_for(magnitude), 4),
    )


def plan(model: FaultModel, campaign_seed: int, runs: int, classes: Sequence[str] | None = None) -> list[RunSpec]:
    return [sample(model, run_seed(campaign_seed, i), classes) for i in range(runs)]
