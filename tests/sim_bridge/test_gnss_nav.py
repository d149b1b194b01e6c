"""Two GNSS receivers and the flight core's NAV that excludes a faulty one (paper F2, SSR-FLT-01)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_vehicle import hovering

from sim_bridge.models import Gnss, GnssNav, GnssParams, InertialVelocity, NavParams
from sim_bridge.vehicle import Vehicle
from swarm_proto.faults import FaultKind


def _pair(seed: int) -> tuple[Gnss, Gnss, InertialVelocity, GnssNav]:
    ss = np.random.SeedSequence([seed, 1]).spawn(3)
    g1, g2 = (Gnss(GnssParams(), np.random.default_rng(s)) for s in ss[:2])
    return g1, g2, InertialVelocity(np.random.default_rng(ss[2]), 0.1), GnssNav(NavParams(), 0.1)


def _epoch(g1: Gnss, g2: Gnss, ins: InertialVelocity, nav: GnssNav, t: float, v: tuple[float, float]) -> int:
    g1.update()
    g2.update()
    n, e = v[0] * t, v[1] * t  # the vehicle's true track
    return nav.update((n + g1.err_n, e + g1.err_e), (n + g2.err_n, e + g2.err_e), g1.fix_type >= 3,
                      g2.fix_type >= 3, g1.eph_m, g2.eph_m, ins.measure(*v))


def test_nominal_receivers_are_never_excluded() -> None:
    # 5 h of cruise at 5 m/s over 10 seeds (the normalised distance peaked at 3.6 of K_NAV = 4 in 40 h).
    for seed in range(10):
        g1, g2, ins, nav = _pair(seed)
        for k in range(18000):
            assert _epoch(g1, g2, ins, nav, 0.1 * k, (3.0, 4.0)) == 1
        assert nav.excluded == 0 and not nav.inconsistent


@pytest.mark.parametrize("which", [1, 2])
def test_the_drifting_receiver_is_the_one_excluded(which: int) -> None:
    g1, g2, ins, nav = _pair(4)
    for k in range(50):  # 5 s of history
        _epoch(g1, g2, ins, nav, 0.1 * k, (5.0, 0.0))
    (g1 if which == 1 else g2).drift_ne = (0.0, 0.5)  # 0.5 m/s east, HDOP unchanged
    excluded_at = None
    for k in range(50, 250):
        ch = _epoch(g1, g2, ins, nav, 0.1 * k, (5.0, 0.0))
        if nav.excluded and excluded_at is None:
            excluded_at = 0.1 * (k - 50)
    assert nav.excluded == (1 << (which - 1)) and ch == 3 - which and not nav.inconsistent
    # Excluded once the pair is K_NAV x combined EPH (2.7 m) apart: 5.4 s at 0.5 m/s, plus the persistence.
    assert excluded_at is not None and 4.0 <= excluded_at <= 7.5


def test_two_receivers_drifting_apart_cannot_be_told_apart() -> None:
    g1, g2, ins, nav = _pair(5)
    for k in range(50):
        _epoch(g1, g2, ins, nav, 0.1 * k, (0.0, 0.0))
    g1.drift_ne, g2.drift_ne = (1.0, 0.0), (-1.0, 0.0)
    for k in range(50, 100):
        ch = _epoch(g1, g2, ins, nav, 0.1 * k, (0.0, 0.0))
    assert nav.inconsistent and nav.excluded == 0 and ch == 1  # undecided: stays where it was


def _nav_error(v: Vehicle) -> float:
    st = v.state
    return math.hypot(st.pos_est_ned[0] - st.pos_ned[0], st.pos_est_ned[1] - st.pos_ned[1])


def test_vehicle_keeps_flying_on_receiver_2_when_receiver_1_drifts() -> None:
    v = hovering(seed=3, alt=8.0)
    v.inject_fault(FaultKind.GNSS_BIAS, 9, 1.0)  # receiver 1, 1 m/s east
    worst = 0.0
    for _ in range(100):
        v.advance(0.1)
        worst = max(worst, _nav_error(v))
    assert v.nav.excluded == 1 and v.nav.channel == 2 and v.gnss_used() is v.gnss2
    assert worst < 3.5 and _nav_error(v) < 1.0  # the solution followed receiver 1 until the exclusion, then 2
    ch = v.gnss_channels()
    assert ch[8:11] == (1, 2, 0) and math.hypot(ch[0] - ch[2], ch[1] - ch[3]) > 5.0
    # The inertial reference: the true displacement from the take-off point, within the inertial error.
    st = v.state
    assert math.hypot(ch[11] - st.pos_ned[0], ch[12] - st.pos_ned[1]) < 1.0
    assert "gnss_bias:9:1.00" in v.state.faults
    assert any(t.startswith("GNSS receiver 1 excluded") for _, t in v.drain_messages())  # STATUSTEXT to a GCS


def test_instance_selects_the_receiver() -> None:
    v = hovering(seed=3, alt=8.0)
    v.inject_fault(FaultKind.GNSS_BIAS, 36 + 18, 2.0)  # receiver 2, 2 m/s south
    assert v.gnss2.drift_ne == pytest.approx((-2.0, 0.0), abs=1e-9) and v.gnss.drift_ne == (0.0, 0.0)
    v.inject_fault(FaultKind.GNSS_BIAS, 72, 0.5)  # both, north: the pair stays consistent
    assert v.gnss.drift_ne == v.gnss2.drift_ne == pytest.approx((0.5, 0.0))
    with pytest.raises(ValueError):
        v.inject_fault(FaultKind.GNSS_BIAS, 108, 1.0)
    with pytest.raises(ValueError):
        v.inject_fault(FaultKind.GNSS_OFF, 3)
    v.inject_fault(FaultKind.CLEAR, 8)
    assert v.gnss.drift_ne == v.gnss2.drift_ne == (0.0, 0.0) and v.nav.excluded == 0
    v.inject_fault(FaultKind.GNSS_OFF, 1)  # receiver 1 jammed: the NAV switches, GNSS reports receiver 2
    v.advance(0.3)
    assert v.nav.channel == 2 and v.state.gnss.fix_type == 3 and v.gnss.fix_type == 0
    v.inject_fault(FaultKind.GNSS_OFF, 2)
    v.advance(0.3)
    assert v.nav.channel == 0 and v.state.gnss.fix_type == 0  # dead reckoning


def test_the_old_meaning_of_instance_0_is_both_receivers() -> None:
    v = hovering(seed=3, alt=8.0)
    v.inject_fault(FaultKind.GNSS_DEGRADE, 0, 8.0)
    v.inject_fault(FaultKind.GNSS_OFF, 0)
    assert v.gnss.hdop_target == v.gnss2.hdop_target == 8.0 and not v.gnss.enabled and not v.gnss2.enabled
