"""EscTelemetry.measure's six-motor path (unrolled, every physics step) gives the products the general
path gives: w * (1 + rpm_rel * z), c * (1 + current_rel * z), from the same noise block, frozen ESCs held."""

from __future__ import annotations

import numpy as np

from sim_bridge.models import EscTelemetry


def reference(esc: EscTelemetry, noise: list[float], k: int, rpm: list[float], cur: list[float]) -> tuple[list[float], list[float]]:
    n = len(rpm)
    return ([w * (1.0 + esc.rpm_rel * noise[k + i]) for i, w in enumerate(rpm)],
            [c * (1.0 + esc.current_rel * noise[k + n + i]) for i, c in enumerate(cur)])


def test_six_motor_path_is_the_general_formula():
    esc = EscTelemetry(np.random.default_rng(4))
    rng = np.random.default_rng(5)
    for step in range(600):  # several noise blocks
        rpm = (rng.uniform(0, 9000, 6)).tolist()
        cur = (rng.uniform(0, 30, 6)).tolist()
        if step == 300:
            esc.frozen[2] = None  # ESC_STALE on motor 3 from here on
        got = esc.measure(rpm, cur)
        want = reference(esc, esc._noise, esc._k - 12, rpm, cur)  # the block and offset it drew from
        if step >= 300:
            held = esc.frozen[2]
            assert held is not None
            want[0][2], want[1][2] = held
        assert got == want
