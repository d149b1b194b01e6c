"""Command-line value parsing shared by the process mains (each wraps the ValueError in its own
usage error, so the message a user sees names the option and what was expected)."""

from __future__ import annotations

from collections.abc import Iterable


def parse_name_values(items: Iterable[str], option: str = "--param") -> dict[str, float]:
    """`["NAME=1.5", ...]` -> {"NAME": 1.5}; raises ValueError naming the bad item."""
    out: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise ValueError(f"{option} {item!r}: expected NAME=VALUE")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise ValueError(f"{option} {item!r}: expected NAME=VALUE with a number") from None
    return out
