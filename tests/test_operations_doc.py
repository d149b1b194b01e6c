"""docs/operations.md names every fault kind a scenario file may use (swarm_proto.faults), and no other."""

from __future__ import annotations

import re
from pathlib import Path

from swarm_proto.faults import FaultKind, SwarmFaultKind

DOC = Path(__file__).resolve().parents[1] / "docs" / "operations.md"


def _fault_kinds_section() -> str:
    text = DOC.read_text(encoding="utf-8")
    start = text.index("Fault kinds (`kind`)")
    return text[start : text.index("A broken file is refused", start)]


def test_every_fault_kind_is_documented_and_only_those() -> None:
    section = _fault_kinds_section()
    named = set(re.findall(r"`([a-z][a-z0-9_]*)`", section))
    kinds = {k.value for k in FaultKind} | {k.value for k in SwarmFaultKind}
    assert kinds - named == set(), "fault kinds missing from docs/operations.md"
    # every snake_case name in backticks there that looks like a kind is one (no stale, renamed kinds)
    not_kinds = {"kind", "duration_s"}
    assert {n for n in named if "_" in n or n in {"clear", "replay"}} - kinds - not_kinds == set()
