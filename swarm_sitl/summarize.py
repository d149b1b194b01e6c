"""The `faults[]` block of summary.json, derived from a run's events alone.

Both drivers write the same events, so one derivation serves lockstep and real time, and every
number in a summary can be traced to the events that produced it. Events used (source/event):

  world/fault_onset            {kind, instance, magnitude}
  fmu/detection                {fault, health_vector}       the FMU's first breach of a contract
  vehicle/supervisory_applied  {action}                     the flight core carried out an FMU action
  gateway/filter               {verdict, reason}            Lock and Filter clamped or refused SCM traffic
  scm/health_seen              {peer, health}               a companion now holds a peer's new health
  scm/agent_lost               {peer}                       a companion dropped a silent peer
  scm/assignment               {epoch, digest}              a companion's cleared assignment changed
  world/crash, world/geofence_breach

Definitions (DESIGN.md §5): `detected_s` is the FMU's detection for an agent's own fault, or the first
`agent_lost` for an agent whose companion went silent; `enforced_s` the first action applied on the
vehicle; `propagated_s` when the last live neighbour held the new health vector (or had dropped the
silent agent); `reallocated_s` when every live agent held the same new assignment.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from swarm_proto.faults import SILENT_KINDS

NOMINAL_H = ["NOMINAL", "NOMINAL", "NOMINAL"]
LOST_H = ["FAILED", "FAILED", "FAILED"]
MAX_TILT_DEG = 30.0

Event = dict[str, Any]


def _is(e: Event, source: str, event: str) -> bool:
    return e.get("source") == source and e["event"] == event


def _first(events: Sequence[Event], source: str, event: str, agent: int, t0: float, t1: float) -> Event | None:
    for e in events:
        if t0 <= e["t"] < t1 and e.get("agent") == agent and _is(e, source, event):
            return e
    return None


def propagation_time(events: Sequence[Event], subject: int, health: Sequence[str] | None, t0: float,
                     live: Sequence[int]) -> float | None:
    """When the last live neighbour of `subject` knew of its fault: it held the new `health` for it, or
    (a subject whose radio or companion went silent cannot tell anyone) it had dropped it as lost."""
    need = {a for a in live if a != subject}
    if not need:
        return None
    held: dict[int, float] = {}
    for e in events:
        if e["t"] < t0 or e.get("peer") != subject or e["agent"] not in need or e["agent"] in held:
            continue
        seen = _is(e, "scm", "health_seen") and health is not None and list(e["health"]) == list(health)
        if seen or _is(e, "scm", "agent_lost"):
            held[e["agent"]] = e["t"]
            if len(held) == len(need):
                return max(held.values())
    return None


def dropped_after(events: Sequence[Event], t0: float, subject: int) -> set[int]:
    """Agents the others removed from their rosters after t0 (cut off: they cannot agree with the rest).
    What the faulty `subject` itself drops does not count: cut off, it drops everyone else."""
    return {e["peer"] for e in events
            if e["t"] >= t0 and _is(e, "scm", "agent_lost") and e["agent"] != subject}


def agreement_time(events: Sequence[Event], t0: float, live: Sequence[int]) -> float | None:
    """First time at or after `t0` when every agent in `live` holds the same assignment digest, and it
    is a new one for at least one of them (the swarm agreed on a reallocation)."""
    if not live:
        return None
    held: dict[int, str] = {}
    before: dict[int, str] = {}
    for e in events:
        if not _is(e, "scm", "assignment") or e["agent"] not in live:
            continue
        if e["t"] < t0:
            before[e["agent"]] = e["digest"]
            held[e["agent"]] = e["digest"]
            continue
        held[e["agent"]] = e["digest"]
        values = {held.get(a) for a in live}
        if len(values) == 1 and None not in values:
            (d,) = values
            if any(before.get(a) != d for a in live):
                return float(e["t"])
    return None


def fault_records(events: Sequence[Event], agents: Sequence[int], tilt: dict[int, list[tuple[float, float]]],
                  end_s: float) -> list[dict[str, Any]]:
    """One `faults[]` entry per fault_onset event. `tilt[a]` is [(t, tilt_deg)] from the world."""
    onsets = [e for e in events if _is(e, "world", "fault_onset")]
    crashed = {e["agent"]: e["t"] for e in events if _is(e, "world", "crash")}
    breached = {e["agent"]: e["t"] for e in events if _is(e, "world", "geofence_breach")}
    silent_since: dict[int, float] = {}
    for on in onsets:
        if on["kind"] in SILENT_KINDS:
            silent_since.setdefault(on["agent"], on["t"])
    out = []
    for k, on in enumerate(onsets):
        a, t0, kind = on["agent"], on["t"], on["kind"]
        t1 = min([o["t"] for o in onsets[k + 1:] if o["agent"] == a] + [end_s + 1.0])
        live = [x for x in agents if silent_since.get(x, float("inf")) > t0 and x not in crashed]
        rec: dict[str, Any] = {"agent": a, "kind": kind, "onset_s": t0, "detected_s": None, "enforced_s": None,
                               "propagated_s": None, "reallocated_s": None, "health_vector": list(NOMINAL_H)}
        if kind in SILENT_KINDS:
            live_others = [x for x in live if x != a]
            det = next((e for e in events
                        if t0 <= e["t"] < t1 and _is(e, "scm", "agent_lost") and e.get("peer") == a), None)
            fmu_det = _first(events, "fmu", "detection", a, t0, t1)
            if det is not None or fmu_det is not None:
                rec["detected_s"] = min(x["t"] for x in (det, fmu_det) if x is not None)
            rec["health_vector"] = list(LOST_H) if kind == "agent_loss" else list(
                (fmu_det or {}).get("health_vector", NOMINAL_H))
            rec["propagated_s"] = propagation_time(events, a, None, t0, live_others)
            rec["reallocated_s"] = agreement_time(events, t0, live_others)
        else:
            det = _first(events, "fmu", "detection", a, t0, t1)
            if det is None and kind == "scm_rogue_setpoint":
                det = _first(events, "gateway", "filter", a, t0, t1)
            if det is not None:
                rec["detected_s"] = det["t"]
                rec["health_vector"] = list(det.get("health_vector", NOMINAL_H))
            if rec["health_vector"] != NOMINAL_H:
                rec["propagated_s"] = propagation_time(events, a, rec["health_vector"], t0, live)
                cut_off = dropped_after(events, t0, a)
                rec["reallocated_s"] = agreement_time(events, t0, [x for x in live if x not in cut_off])
        # The first action applied on the vehicle, or the FMU seeing its demand already in effect (a HOLD
        # of a vehicle that was loitering anyway needs no action, yet it is enforced from then on).
        applied = [x for x in (_first(events, "vehicle", "supervisory_applied", a, t0, t1),
                               _first_in_effect(events, a, t0, t1)) if x is not None]
        enf = min(applied, key=lambda x: x["t"]) if applied else None
        if enf is None and kind == "scm_rogue_setpoint" and rec["detected_s"] is not None:
            enf = {"t": rec["detected_s"]}  # the gateway's refusal is the enforcement: the setpoint never flew
        if enf is not None:
            rec["enforced_s"] = enf["t"]
        window = [d for (t, d) in tilt.get(a, []) if t0 <= t < t1]
        rec["max_tilt_deg"] = round(max(window, default=0.0), 2)
        rec["contained"] = (a not in crashed or crashed[a] < t0) and (a not in breached or breached[a] < t0) \
            and rec["max_tilt_deg"] < MAX_TILT_DEG
        out.append(rec)
    return out


def _first_in_effect(events: Sequence[Event], agent: int, t0: float, t1: float) -> Event | None:
    for e in events:
        if t0 <= e["t"] < t1 and e.get("agent") == agent and _is(e, "fmu", "enforcement") \
                and e.get("phase") == "in_effect":
            return e
    return None


def spurious_enforcements(events: Sequence[Event]) -> int:
    """FMU actions on an agent that had no fault injected before them: false alarms."""
    first_fault: dict[int, float] = {}
    for e in events:
        if _is(e, "world", "fault_onset"):
            first_fault.setdefault(e["agent"], e["t"])
    return sum(
        1 for e in events
        if _is(e, "fmu", "enforcement") and e.get("phase") == "commanded"
        and e["t"] < first_fault.get(e["agent"], float("inf"))
    )
