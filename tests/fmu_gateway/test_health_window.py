"""The supply-voltage window's running max/min must equal a full rescan after every sample."""

from __future__ import annotations

import random

from fmu_gateway.health import HealthDeriver
from fmu_gateway.params import FmuParams


def test_running_window_extremes_match_a_rescan() -> None:
    rng = random.Random(4)
    h = HealthDeriver(FmuParams(), 0.0)
    rpm = [3000.0] * 6
    v = 25.0
    for k in range(3000):
        # slow sag with repeats, jumps both ways, and invalid readings that must be skipped
        v = round(v + rng.choice((0.0, 0.0, 0.0, -0.01, 0.01, -0.5, 0.7)), 2) if k % 97 else rng.uniform(18, 26)
        h.on_motor_sample(rpm, rpm, 0.004, v if k % 211 else float("nan"))
        assert h._v_hi == max(h._v_window) and h._v_lo == min(h._v_window)
