"""The FMU's own check of the dual GNSS channel (C_nav, paper F2 / SSR-FLT-01) on a stepped clock."""

from __future__ import annotations

import math
from dataclasses import replace

from fmu_gateway.contracts import C_nav, ContractState
from fmu_gateway.health import HealthDeriver, HealthReport, Sigma, Signals, health_vector
from fmu_gateway.monitor import MODULE_FRAMES
from fmu_gateway.nav_consistency import (
    ChannelSample,
    NavConsistencyParams,
    NavConsistencyState,
    nav_consistency,
    sample_of,
    sigma_ins,
)
from fmu_gateway.params import FmuParams
from swarm_proto import smi
from swarm_proto.health import Fault
from swarm_proto.supervision import Action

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
    only = HealthReport(health_vector(Fault.NAV_INCONSISTENT), Fault.NAV_INCONSISTENT, Fault.NONE,
                        frozenset())
    assert C_nav(0.0, only, ContractState(), p)[0].supervision.mode is Action.LAND


def test_the_frame_is_a_core_frame_the_monitor_reads() -> None:
    codec = smi.SmiCodec()
    lay = codec.layout(smi.GNSS_CHANNELS)
    assert lay.boundary == "smi-core" and lay.cycle_s == 0.1  # authenticated like every vehicle frame
    assert smi.GNSS_CHANNELS in MODULE_FRAMES
    v = {"PosN1": 1.5, "PosE1": -2.25, "PosN2": 3.0, "PosE2": 4.0, "Eph1": 0.48, "Eph2": 0.5, "Fix1": 3, "Fix2": 1,
         "Excluded": 1, "NavChannel": 2, "Inconsistent": 0, "InsN": -1234.56, "InsE": 7.5}
    _, back = codec.decode(lay.frame_id, codec.encode(smi.GNSS_CHANNELS, v))
    assert sample_of(back) == ChannelSample((1.5, -2.25), (3.0, 4.0), 0.48, 0.5, 3, 1, 1, 2, False, (-1234.56, 7.5))
    assert back == smi.CantoolsCodec().decode(lay.frame_id, codec.encode(smi.GNSS_CHANNELS, v))[1]


# ------------------------------------------------------------------ the inertial reference (common-mode drift)


def _track(seconds: float, v: tuple[float, float] = (4.0, 3.0), drift: tuple[float, float] = (0.0, 0.0),
           drift_from: float = 0.0, *, excluded: int = 0, channel: int = 1, drift1_only: bool = False,
           ins_nan_at: float | None = None) -> list[NavConsistencyState]:
    """A vehicle at `v` m/s; both receivers (or receiver 1 only) walk off at `drift` m/s from `drift_from` s;
    the inertial displacement is the true one."""
    st = NavConsistencyState()
    out = []
    for k in range(round(seconds / 0.1)):
        t = 0.1 * k
        n, e = v[0] * t, v[1] * t
        dt = max(0.0, t - drift_from)
        p1 = (n + drift[0] * dt, e + drift[1] * dt)
        p2 = (n + 0.3, e - 0.2) if drift1_only else (p1[0] + 0.3, p1[1] - 0.2)
        ins = (math.nan, e) if ins_nan_at is not None and t >= ins_nan_at else (n, e)
        s = ChannelSample(p1, p2, EPH, EPH, 3, 3, excluded, channel, False, ins)
        st = nav_consistency(t, t, s, p1 if channel == 1 else p2, st, PRM)
        out.append(st)
    return out


def test_sigma_ins_is_the_models_integrated_gauss_markov_error() -> None:
    # Per axis 0.185 m over 10 s, 0.481 m over 30 s (sim_bridge.models.InertialVelocity): both axes x sqrt 2.
    assert math.isclose(sigma_ins(10.0, PRM), 0.1846 * math.sqrt(2.0), rel_tol=1e-3)
    assert math.isclose(sigma_ins(30.0, PRM), 0.4810 * math.sqrt(2.0), rel_tol=1e-3)


def test_a_vehicle_manoeuvring_on_a_true_inertial_track_is_nominal() -> None:
    states = _track(90.0)
    assert all(s.sigma is Sigma.NOMINAL for s in states) and states[-1].ins_ratio < 0.2
    assert len(states[-1].hist) <= round((max(PRM.INS_LAGS_S) + PRM.STALE_S) / 0.1) + 2  # the window, not the flight


def test_a_drift_common_to_both_receivers_fails_on_the_inertial_track() -> None:
    # Both receivers walk at 0.5 m/s from t = 40 s: the pair stays consistent, the inertial displacement does not.
    states = _track(80.0, drift=(0.3, 0.4), drift_from=40.0)
    assert all(s.ratio < 0.2 for s in states)  # the dual-channel check alone sees nothing
    k = next(k for k, s in enumerate(states) if s.sigma is Sigma.FAILED)
    assert states[k].reason == "GNSS off the inertial track (both receivers)"
    # The residual over 10 s crosses K_INS x sqrt(2 EPH^2 + sigma_ins^2) at 0.5 m/s, plus the persistence.
    cross = PRM.K_INS * math.sqrt(2 * EPH ** 2 + sigma_ins(10.0, PRM) ** 2) / 0.5
    assert cross <= 0.1 * k - 40.0 <= cross + 0.1 * (PRM.N_PERSIST_NAV + 1)


def test_a_drift_slower_than_the_inertial_error_allows_is_not_seen() -> None:
    assert _track(120.0, drift=(0.05, 0.0), drift_from=30.0)[-1].sigma is Sigma.NOMINAL  # 0.05 m/s: 4.5 m in 90 s


def test_the_nav_flying_on_the_drifting_receiver_after_excluding_the_healthy_one_fails() -> None:
    # A wrong but self-consistent attribution: receiver 2 excluded, the solution on receiver 1, which drifts.
    states = _track(60.0, drift=(1.0, 0.0), drift_from=30.0, excluded=2, channel=1, drift1_only=True)
    assert states[290].sigma is Sigma.DEGRADED  # one channel lost, before the drift
    assert states[-1].sigma is Sigma.FAILED and states[-1].reason == "GNSS off the inertial track"


def test_one_drifting_receiver_the_nav_keeps_flying_fails_after_t_excl() -> None:
    # Receiver 1 drifts, receiver 2 follows the inertial track, and the NAV neither excludes nor switches.
    # (The pair check would also trip: the inertial one names what is wrong.)
    prm = replace(PRM, K_NAV=100.0)
    st = NavConsistencyState()
    for k in range(500):
        t = 0.1 * k
        d = max(0.0, t - 30.0)
        s = ChannelSample((t + 1.0 * d, 0.0), (t, 0.0), EPH, EPH, 3, 3, 0, 1, False, (t, 0.0))
        st = nav_consistency(t, t, s, s.p1, st, prm)
    assert st.sigma is Sigma.FAILED and st.reason == "NAV flies on channel 1, off the inertial track"


def test_a_non_finite_inertial_reference_fails_closed() -> None:
    states = _track(40.0, ins_nan_at=35.0)
    assert states[340].sigma is Sigma.NOMINAL and states[-1].sigma is Sigma.FAILED
    assert math.isinf(states[-1].ins_ratio)


def test_a_receiver_without_a_fix_at_the_lags_start_is_not_judged_over_it() -> None:
    st = NavConsistencyState()
    for k in range(400):  # receiver 2 regains its fix at 20 s 50 m from where it was lost: no reference across
        t = 0.1 * k
        p2 = (50.0, 0.0) if t >= 20.0 else (0.0, 0.0)
        s = ChannelSample((0.0, 0.0), p2 if t >= 20.0 else (0.0, 0.0), EPH, EPH, 3, 3 if t >= 20.0 else 1, 0, 1,
                          False, (0.0, 0.0))
        st = nav_consistency(t, t, s, (0.0, 0.0), st, replace(PRM, K_NAV=1000.0))
    assert st.sigma is Sigma.DEGRADED and st.reason == "one GNSS channel lost" and st.ins_ratio < 0.2  # not FAILED


def test_health_and_c_nav_land_on_a_common_mode_drift() -> None:
    p = FmuParams()
    h = HealthDeriver(p, 0.0)
    s = Signals()
    state = ContractState()
    r = None
    for k in range(700):  # hover; both receivers walk 1 m/s north from 40 s
        t = 0.1 * k
        d = max(0.0, t - 40.0)
        s.chan_t, s.chan = t, ChannelSample((d, 0.0), (d + 0.3, -0.2), EPH, EPH, 3, 3, 0, 1, False, (0.0, 0.0))
        s.nav_t, s.pos_n, s.pos_e = t, d, 0.0
        r = h.evaluate(t, s)
        state, _ = C_nav(t, r, state, p)
        if state.supervision.mode is Action.LAND:
            break
    assert r is not None and r.faults & Fault.NAV_INCONSISTENT and r.vector.nav is Sigma.FAILED
    assert state.supervision.mode is Action.LAND and 40.0 + 2.5 < t < 40.0 + 5.0
