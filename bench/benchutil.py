"""What the bench scripts share: the machine's load, printed beside every timing (these cores are shared)."""

from __future__ import annotations

import os


def load() -> str:
    try:
        a, b, c = os.getloadavg()
        return f"load average {a:.1f} / {b:.1f} / {c:.1f} on {os.cpu_count()} cores"
    except OSError:
        return "load average unknown"
