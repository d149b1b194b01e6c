"""docs/traceability.md names only tests that exist: every `tests/<file>.py::<name>` (and the short forms
the doc uses: `::<name>` for the file last named, `test_<file>.py::<name>`, a trailing `*` for a family)
must be a test function in that file, and every named test file must exist."""

from __future__ import annotations

import fnmatch
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "traceability.md"
TOKEN = re.compile(r"`([^`\n]+)`")
REF = re.compile(r"^(?P<file>(?:tests/)?[\w/]*test_\w+\.py)?(?:::(?P<name>[\w*]+))?$")


def _resolve(file: str, last: Path | None) -> Path | None:
    if file.startswith("tests/"):
        return ROOT / file
    found = sorted((ROOT / "tests").rglob(file))
    if last is not None and last.name == file:
        return last
    return found[0] if len(found) == 1 else None


def _functions(path: Path) -> set[str]:
    return set(re.findall(r"^(?:async )?def (test_\w+)\(", path.read_text(encoding="utf-8"), re.M))


def references() -> list[tuple[str, Path | None, str | None]]:
    """(token, resolved file, test name or None) for every test reference in the doc, in order."""
    out: list[tuple[str, Path | None, str | None]] = []
    last: Path | None = None
    for token in TOKEN.findall(DOC.read_text(encoding="utf-8")):
        m = REF.match(token.strip())
        if m is None or not (m["file"] or m["name"]):
            continue
        if m["name"] is not None and not m["name"].startswith("test_"):
            continue
        path = _resolve(m["file"], last) if m["file"] else last
        if m["file"]:
            last = path
        out.append((token, path, m["name"]))
    return out


def test_every_test_the_traceability_doc_names_exists() -> None:
    refs = references()
    assert len(refs) > 80  # the parser still sees the doc's references
    missing = []
    for token, path, name in refs:
        if path is None or not path.is_file():
            missing.append(f"{token}: no such test file")
        elif name is not None and not fnmatch.filter(_functions(path), name):
            missing.append(f"{token}: no test {name} in {path.relative_to(ROOT)}")
    assert missing == []


def test_table_vii_has_every_hazard_row_of_the_paper() -> None:
    text = DOC.read_text(encoding="utf-8")
    section = text[text.index("## Table VII"):]
    for hazard in ("H-01", "H-02", "H-03", "H-06", "H-07"):
        assert f"| {hazard}" in section
