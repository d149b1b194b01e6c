"""One rule for every injected fault: covered, late, hazardous or benign. PURE.

The campaign digest (`swarm_sitl.campaign.digest`), `swarm-sitl analyze --campaign` and the harness all
classify through `classify()`, so one campaign.json gives one coverage, whoever reads it.

    covered    detected within its bound (TAU_MAX, or the fault class's own) and contained
    hazardous  crash, tilt > 30°, geofence breach, separation below the minimum, or an undetected fault
               after which the vehicle left its envelope
    late       detected after its bound, yet contained: not hazardous, but not covered either; or
               undetected while its error stayed past its contract's tolerance longer than its bound
    benign     undetected and harmless: not a coverage failure, reported and counted apart

The bound counts from when the fault's error exceeds what its contract tolerates: a record's
`effect_spans` when it has them (the stretches [start, end] its error was past the tolerance, end None:
to the end of its window `end_s`; the harness measures them from ground truth for the kinds whose error
can start inside the tolerance and grow, or come and go: a small thrust loss, a motor stuck near its
command, a frozen ESC report, a gauge stuck near the charge, a battery sag or a lost cell against whichever
of V_CRIT, SOC_MISMATCH's count and its open-circuit witness first applies), else from the onset. The monitor is due
`bound` after the start of the first stretch that lasted longer than `bound`; with no such stretch,
nothing was due: detected, it was in time (covered); undetected, benign; past its due time, late
(detected then, or never: a miss, contained). Latency is
still reported from the onset.

The coverage C_monitor is covered / (covered + late + hazardous): benign faults needed no covering and
are left out of the denominator (they are listed, so a reader can see what was left out).

A fault record is a `faults[]` entry of summary.json (DESIGN §5: `kind`, `onset_s`, `detected_s`,
`contained`, `max_tilt_deg`) or the harness's richer record, which may add `crashed`, `breached`,
`min_separation_m`, `envelope_ok` (False when an undetected fault took the vehicle off its track,
altitude or speed envelope), `envelope` (why), `bound_s` (the class's detection bound), `effect_spans`
(and `effect_s`, the first one's start) and `end_s` (when its window ended). What a
record does not say is not assumed against it: a summary has no envelope, so an undetected contained
fault there is benign.

Public API: `Outcome`, `Verdict`, `classify(record, min_separation_m=None, bound_s=None)`,
`fault_records(doc)` (every fault of a summary, a harness result, a campaign file or a list of them,
with the run's separation), `classify_doc(doc)`, `Tally`, `tally(verdicts)`, `DEFAULT_BOUNDS`,
`MAX_TILT_DEG`, `MIN_SEPARATION_M`, `TAU_MAX_S`.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

from fmu_gateway.params import FmuParams

_P = FmuParams()
MAX_TILT_DEG = 30.0  # paper: containment means the attitude never passed 30°
MIN_SEPARATION_M = 3.0  # closest two airborne agents may come (a 10 kg hexa spans ~1.2 m)
TAU_MAX_S = _P.TAU_MAX  # the paper's detect-and-enforce bound (0.1 s)
_TICK = 1.0 / _P.FMU_RATE_HZ
MARGIN_S = 0.1  # slack on bounds derived from the monitor's own timers (frame phase, tick rounding)

# Detection bound per fault kind, for records that do not carry their own (`bound_s`). A fault whose
# detector is a timer or a ramp cannot be seen before that timer runs out; its bound is the timer plus
# MARGIN_S. Anything not listed is held to TAU_MAX.
DEFAULT_BOUNDS: dict[str, float] = {
    "gnss_degrade": 10.0 + _P.N_PERSIST_GNSS * _TICK + MARGIN_S,  # HDOP ramps over 10 s (GnssParams)
    "gnss_off": _P.N_PERSIST_GNSS * _TICK + MARGIN_S,
    "battery_sag": _P.N_PERSIST_BATT * _TICK + MARGIN_S,
    "battery_cell_loss": _P.N_PERSIST_BATT * _TICK + MARGIN_S,
    "radio_loss": _P.TAU_TIMEOUT + MARGIN_S,
    "scm_crash": _P.TAU_TIMEOUT + MARGIN_S,
    "scm_freeze": _P.TAU_TIMEOUT + MARGIN_S,
    "agent_loss": _P.TAU_TIMEOUT + MARGIN_S,
    "fcs_silent": _P.STALE_PERIODS * 0.1 + MARGIN_S,  # FCS_STATUS: 100 ms cycle, STALE_PERIODS cycles
}


class Outcome(enum.Enum):
    COVERED = "covered"
    LATE = "late"
    HAZARDOUS = "hazardous"
    BENIGN = "benign"


@dataclass(frozen=True)
class Verdict:
    outcome: Outcome
    kind: str
    detected: bool
    latency_s: float | None  # detected_s - onset_s
    bound_s: float
    reasons: tuple[str, ...] = ()  # why hazardous (or late)

    @property
    def counts(self) -> bool:
        """In the coverage denominator (everything but benign)."""
        return self.outcome is not Outcome.BENIGN

    @property
    def missed(self) -> bool:
        """A case to replay: hazardous, or detected too late."""
        return self.outcome in (Outcome.HAZARDOUS, Outcome.LATE)


def _num(x: Any) -> float | None:
    return float(x) if isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) else None


def bound_for(record: Mapping[str, Any], bound_s: float | None = None) -> float:
    b = _num(record.get("bound_s")) if bound_s is None else bound_s
    if b is None:
        b = DEFAULT_BOUNDS.get(str(record.get("kind", "")), TAU_MAX_S)
    return b


def classify(record: Mapping[str, Any], min_separation_m: float | None = None, bound_s: float | None = None) -> Verdict:
    """The verdict on one fault record (see the module docstring)."""
    kind = str(record.get("kind", "?"))
    onset = _num(record.get("onset_s"))
    det = _num(record.get("detected_s"))
    detected = det is not None
    latency = det - onset if detected and onset is not None else None  # type: ignore[operator]
    bound = bound_for(record, bound_s)
    end = _num(record.get("end_s"))
    # When the monitor is due: `bound` into the first stretch past the contract's tolerance that lasted longer
    # than `bound` (measured: None if none did), else `bound` after the onset. Malformed spans: the onset.
    spans = _spans(record.get("effect_spans"), end)
    measured = spans is not None
    since: float | None = onset
    if spans is not None:
        since = next((a for a, b in spans if b - a > bound + 1e-9), None)
        if since is not None and onset is not None:
            since = max(since, onset)
    due = None if since is None else since + bound
    reasons: list[str] = []
    tilt = _num(record.get("max_tilt_deg"))
    if record.get("crashed") is True:
        reasons.append("crash")
    if tilt is not None and tilt >= MAX_TILT_DEG:
        reasons.append(f"tilt {tilt:.1f}° ≥ {MAX_TILT_DEG:.0f}°")
    if record.get("breached") is True:
        reasons.append("geofence breach")
    if record.get("contained") is False and not reasons:
        reasons.append("not contained (crash, geofence breach or tilt)")
    sep = _num(record.get("min_separation_m"))
    if sep is None:
        sep = min_separation_m
    if sep is not None and 0.0 <= sep < MIN_SEPARATION_M:
        reasons.append(f"separation {sep:.1f} m < {MIN_SEPARATION_M:.0f} m")
    if not detected and record.get("envelope_ok") is False:
        reasons.append(f"undetected, left its envelope ({record.get('envelope') or 'envelope'})")
    if reasons:
        outcome = Outcome.HAZARDOUS
    elif not detected:
        outcome = Outcome.BENIGN
        if measured and since is not None:
            outcome = Outcome.LATE  # its error stayed past the tolerance longer than its bound, unseen
            reasons.append(f"undetected while its error was past the tolerance from {since:.3f} s, longer "
                           f"than the bound {bound * 1000:.0f} ms")
    elif due is None or det <= due + 1e-9:  # type: ignore[operator]
        outcome = Outcome.COVERED  # in time (or nothing was due: its error never stayed past the tolerance)
    else:
        outcome = Outcome.LATE
        after = "" if not measured or since is None or onset is None or since <= onset else \
            f" ({(det - since) * 1000:.0f} ms after its error passed the tolerance)"  # type: ignore[operator]
        reasons.append(f"detected after {latency * 1000:.0f} ms{after} > bound {bound * 1000:.0f} ms"
                       if latency is not None else f"detected late > bound {bound * 1000:.0f} ms")
    return Verdict(outcome, kind, detected, latency, bound, tuple(reasons))


def _spans(raw: Any, end: float | None) -> list[tuple[float, float]] | None:
    """A record's effect_spans as (start, end) pairs (an open end: the window's end), or None if it has
    none or they are malformed (then the bound counts from the onset, as for a record without them)."""
    if not isinstance(raw, list):
        return None
    out = []
    for sp in raw:
        if not isinstance(sp, list | tuple) or len(sp) != 2:
            return None
        a, b = _num(sp[0]), (end if sp[1] is None else _num(sp[1]))
        if a is None or b is None or b < a:
            return None
        out.append((a, b))
    return out


# ---------------------------------------------------------------- documents


def fault_records(doc: Any) -> Iterator[tuple[dict[str, Any], float | None]]:
    """(fault record, the run's min separation or None) for every fault in `doc`: a summary.json
    ({"faults": [...], "safety": {...}}), a harness result ({"fault": {...}}), a campaign file
    ({"runs": [...]} or {"summaries": [...]}), a {"summary": ...} wrapper, or a list of any of these."""
    if isinstance(doc, list):
        for d in doc:
            yield from fault_records(d)
        return
    if not isinstance(doc, dict):
        return
    if isinstance(doc.get("fault"), dict):
        yield doc["fault"], None
        return
    if isinstance(doc.get("faults"), list):
        safety = doc.get("safety")
        sep = _num(safety.get("min_separation_m")) if isinstance(safety, dict) else None
        for f in doc["faults"]:
            if isinstance(f, dict):
                yield f, sep
        return
    if isinstance(doc.get("summary"), dict):
        yield from fault_records(doc["summary"])
        return
    for key in ("runs", "summaries", "results"):
        if isinstance(doc.get(key), list):
            yield from fault_records(doc[key])
            return


def classify_doc(doc: Any) -> list[Verdict]:
    return [classify(f, sep) for f, sep in fault_records(doc)]


@dataclass(frozen=True)
class Tally:
    covered: int = 0
    late: int = 0
    hazardous: int = 0
    benign: int = 0

    @property
    def injected(self) -> int:
        return self.covered + self.late + self.hazardous + self.benign

    @property
    def trials(self) -> int:
        """The coverage denominator: every fault that needed covering."""
        return self.covered + self.late + self.hazardous

    def as_dict(self) -> dict[str, int]:
        return {"injected": self.injected, "covered": self.covered, "late": self.late, "hazardous": self.hazardous,
                "benign": self.benign, "trials": self.trials}


def tally(verdicts: Iterable[Verdict]) -> Tally:
    n = {o: 0 for o in Outcome}
    for v in verdicts:
        n[v.outcome] += 1
    return Tally(n[Outcome.COVERED], n[Outcome.LATE], n[Outcome.HAZARDOUS], n[Outcome.BENIGN])
