"""The FMU's own check of the dual GNSS channel (C_nav, paper F2 / SSR-FLT-01) on a stepped clock."""

from __future__ import annotations

import math

from fmu_gateway import smi
from fmu_gateway.contracts import Action, C_nav, ContractState
from fmu_gateway.health import Fault, HealthDeriver, HealthReport, HealthVector, Sigma, Signals
from fmu_gateway.monitor import MODULE_FRAMES
from fmu_gateway.nav_consistency import (
    ChannelSample,
    NavConsistencyParams,
    NavConsistencyState,
    nav_consistency,
    sample_of,
)
from fmu_gateway.params import FmuParams

PRM = NavConsistencyParams()
EPH = 0.48  # HDOP 0.8 x 0.6 m


def _sample(p1: tuple[float, float] = (0.0, 0.0), p2: tuple[float, float] = (0.3, -0.2), *, fix1: int = 3,
            fix2: int = 3, excluded: int = 0, channel: int = 1, inconsistent: bool = False) -> ChannelSample:
    return ChannelSample(p1, p2, EPH, EPH, fix1, fix2, excluded, channel, inconsistent)


def _run(frames: list[ChannelSample], nav: tuple[float, float] | None = (0.0, 0.0), dt: float = 0.1,
         state: NavConsistencyState | None = None, t0: float = 0.0) -> list[NavConsistencyState]:
    st = state or NavConsistencyState()
    out = []
    for k, s in enumerate(frames):
        t = t0 + k * dt
        st = nav_consistency(t, t, s, nav, st, PRM)
        out.append(st)
    return out


def test_a_consistent_pair_is_nominal() -> None:
    states = _run([_sample()] * 100)
    assert all(s.sigma is Sigma.NOMINAL for s in states) and states[-1].ratio < 0.5


def test_one_channel_excluded_degrades_after_the_persistence() -> None:
    drift = [_sample(p1=(0.3 * k, 0.0), excluded=1 if k >= 12 else 0, channel=2 if k >= 12 else 1)
             for k in range(30)]
    states = _run(drift, nav=(0.3, -0.2))
    first = next(k for k, s in enumerate(states) if s.sigma is not Sigma.NOMINAL)
    assert first == 12 + PRM.N_PERSIST_NAV - 1
    assert states[-1].sigma is Sigma.DEGRADED and states[-1].reason == "one GNSS channel lost"


def test_one_receiver_without_fix_degrades() -> None:
    states = _run([_sample(fix2=1)] * 5)
    assert states[-1].sigma is Sigma.DEGRADED


def test_both_channels_lost_fails() -> None:
    states = _run([_sample(excluded=1, channel=2)] * 5 + [_sample(excluded=1, fix2=0, channel=0)] * 5)
    assert states[4].sigma is Sigma.DEGRADED
    assert states[-1].sigma is Sigma.FAILED and states[-1].reason == "no GNSS channel left"


def test_an_inconsistency_the_flight_core_does_not_resolve_fails() -> None:
    # The receivers 5 m apart, nobody excluded: after T_EXCL the FMU lands on its own finding.
    states = _run([_sample(p2=(5.0, 0.0))] * 20)
    t_fail = next(k for k, s in enumerate(states) if s.sigma is Sigma.FAILED) * 0.1
    assert states[-1].reason == "receivers inconsistent, none excluded"
    assert PRM.T_EXCL <= t_fail <= PRM.T_EXCL + 0.1 * (2 * PRM.N_PERSIST_NAV + 1)


def test_the_bound_scales_with_the_receivers_accuracy() -> None:
    # Just inside and just outside K_NAV x the combined EPH (2.7 m at HDOP 0.8).
    tol = PRM.K_NAV * math.hypot(EPH, EPH)
    inside = _run([_sample(p2=(0.95 * tol, 0.0))] * 30)
    outside = _run([_sample(p2=(1.05 * tol, 0.0))] * 30)
    assert inside[-1].sigma is Sigma.NOMINAL and outside[-1].sigma is Sigma.FAILED
    wide = [ChannelSample((0.0, 0.0), (1.05 * tol, 0.0), 5 * EPH, 5 * EPH, 3, 3, 0, 1, False)] * 30
    assert _run(wide)[-1].sigma is Sigma.NOMINAL  # HDOP 4: the same distance is within the receivers' scatter


def test_non_finite_input_fails_closed() -> None:
    nan = math.nan
    assert _run([_sample(p2=(nan, 0.0))] * 5)[-1].sigma is Sigma.DEGRADED  # receiver 2 unusable
    bad_eph = [ChannelSample((0.0, 0.0), (0.1, 0.0), EPH, nan, 3, 3, 0, 1, False)] * 5
    assert _run(bad_eph)[-1].sigma is Sigma.DEGRADED
    assert _run([_sample()] * 40, nav=(nan, nan))[-1].sigma is Sigma.FAILED  # a NaN solution is off track


def test_the_solution_must_follow_the_channel_it_names() -> None:
    # The NAV claims receiver 2 after excluding 1, but its solution stays 4 m from it: FAILED after T_TRACK.
    frames = [_sample(p1=(6.0, 0.0), p2=(0.0, 0.0), excluded=1, channel=2)] * 40
    states = _run(frames, nav=(4.0, 0.0))
    assert states[5].sigma is Sigma.DEGRADED
    assert states[-1].sigma is Sigma.FAILED and states[-1].reason == "NAV solution off channel 2"
    assert _run(frames, nav=(0.5, 0.0))[-1].sigma is Sigma.DEGRADED  # following it: flying on one receiver


def test_the_nav_flying_on_a_lost_channel_fails() -> None:
    states = _run([_sample(excluded=1, channel=1)] * 5)
    assert states[-1].sigma is Sigma.FAILED and "lost" in states[-1].reason


def test_a_silent_channel_frame_shows_no_redundancy() -> None:
    st = _run([_sample()] * 3)[-1]
    st = nav_consistency(0.2 + PRM.STALE_S + 0.05, 0.2, _sample(), (0.0, 0.0), st, PRM)
    assert st.sigma is Sigma.DEGRADED
    assert nav_consistency(5.0, None, None, None, NavConsistencyState(), PRM).sigma is Sigma.NOMINAL  # never heard


def test_health_latches_the_rows_and_c_nav_lands_only_when_no_channel_is_left() -> None:
    p = FmuParams()
    h = HealthDeriver(p, 0.0)
    s = Signals()
    t = 0.0
    for k in range(10):  # receiver 1 excluded by the flight core: DEGRADED, no action
        t = 0.1 * k
        s.chan_t, s.chan = t, _sample(excluded=1, channel=2)
        s.nav_t, s.pos_n, s.pos_e = t, 0.3, -0.2
        r = h.evaluate(t, s)
    assert r.faults & Fault.GNSS_CHANNEL and not r.faults & Fault.NAV_INCONSISTENT
    assert r.vector.nav is Sigma.DEGRADED
    state, _ = C_nav(t, r, ContractState(), p)
    assert state.supervision.mode is Action.NONE
    for k in range(10, 20):  # then receiver 2 loses its fix: no channel left
        t = 0.1 * k
        s.chan_t, s.chan = t, _sample(excluded=1, fix2=0, channel=0)
        r = h.evaluate(t, s)
    assert r.faults & Fault.NAV_INCONSISTENT and r.vector.nav is Sigma.FAILED
    state, demands = C_nav(t, r, state, p)
    assert state.supervision.mode is Action.LAND and demands[0].cause == "NAV_INCONSISTENT"
    only = HealthReport(HealthVector.from_faults(Fault.NAV_INCONSISTENT), Fault.NAV_INCONSISTENT, Fault.NONE,
                        frozenset())
    assert C_nav(0.0, only, ContractState(), p)[0].supervision.mode is Action.LAND


def test_the_frame_is_a_core_frame_the_monitor_reads() -> None:
    codec = smi.SmiCodec()
    lay = codec.layout(smi.GNSS_CHANNELS)
    assert lay.boundary == "smi-core" and lay.cycle_s == 0.1  # authenticated like every vehicle frame
    assert smi.GNSS_CHANNELS in MODULE_FRAMES
    v = {"PosN1": 1.5, "PosE1": -2.25, "PosN2": 3.0, "PosE2": 4.0, "Eph1": 0.48, "Eph2": 0.5, "Fix1": 3, "Fix2": 1,
         "Excluded": 1, "NavChannel": 2, "Inconsistent": 0}
    _, back = codec.decode(lay.frame_id, codec.encode(smi.GNSS_CHANNELS, v))
    assert sample_of(back) == ChannelSample((1.5, -2.25), (3.0, 4.0), 0.48, 0.5, 3, 1, 1, 2, False)
    assert back == smi.CantoolsCodec().decode(lay.frame_id, codec.encode(smi.GNSS_CHANNELS, v))[1]
