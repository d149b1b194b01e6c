"""The Safety Monitor's own check of the dual-channel navigation (paper F2, SSR-FLT-01; C_nav). PURE.

The flight core's NAV (DAL C, `sim_bridge.models.GnssNav`) fuses the two GNSS receivers and excludes a
faulty one. The FMU (DAL B) does not take that exclusion on trust: from the GNSS_CHANNELS frame (both
receivers' fixes as measured, their EPH and fix type, and the NAV's verdict) and the NAV frame (the
solution flown) it decides itself, every new frame:

- a channel is *lost* when its receiver has no 3D fix (or reports a non-finite position or EPH) or the NAV
  excluded it;
- the pair is *inconsistent* when both are usable and |p1 - p2| > K_NAV * sqrt(EPH1^2 + EPH2^2) (the
  receivers' own accuracy: 2.7 m at the nominal HDOP; a NaN disagrees);
- sigma_nav is FAILED when no channel is left (both lost, or the NAV is dead reckoning), when the pair is
  inconsistent and the NAV has not excluded exactly one channel within T_EXCL (it could not tell, or
  did not look), or when the solution flown has been farther than EPS_TRACK from the channel it names for
  T_TRACK (the NAV is not flying on what it reports);
- sigma_nav is DEGRADED when one channel is lost and the other is usable and consistent with the
  solution: the vehicle keeps flying on one receiver, with no redundancy left;
- the inertial reference (the frame's InsN/InsE: the flight core's inertial-only velocity integrated, no GNSS
  in it): a receiver is *off the inertial track* when, over any of the lags INS_LAGS_S, its displacement
  minus the inertial displacement exceeds K_INS * sqrt(2 EPH^2 + sigma_ins(lag)^2), where sigma_ins(lag)
  is the horizontal 1-sigma of the inertial error integrated over the lag (the vehicle's model:
  INS_SIGMA_V, INS_TAU_S; `sim_bridge.models.InertialVelocity`). sigma_nav is FAILED when every receiver
  left is off the inertial track (a drift common to both: spoofing of the antenna site), or when the one
  the NAV flies on has been off it for T_EXCL while the NAV did not switch (a wrong attribution);
- each verdict must hold N_PERSIST_NAV consecutive frames before it counts; a frame that stopped
  (after it was first heard) for STALE_S shows no redundancy: DEGRADED.

What it cannot see: a drift common to both receivers slower than the inertial error lets through
(K_INS x the bound over the longest lag: 4.8 m in 30 s, i.e. below ~0.15 m/s; docs/safety_monitor.md has
the measured sweep), and an inertial reference that itself lies in step with the GNSS.

Public API: `NavConsistencyParams`, `ChannelSample`, `NavConsistencyState`, `nav_consistency()`,
`sample_of(values)`.
"""

from __future__ import annotations

import math
from bisect import bisect_left
from dataclasses import dataclass, replace

from swarm_proto.smi import Sigma


@dataclass(frozen=True)
class NavConsistencyParams:
    K_NAV: float = 4.0  # consistency bound in units of the pair's combined EPH (nominal max seen: 3.6 in 40 h)
    N_PERSIST_NAV: int = 3  # consecutive frames (0.3 s at the 100 ms cycle)
    T_EXCL: float = 1.0  # s the NAV has to exclude one channel once the FMU found the pair inconsistent
    EPS_TRACK: float = 3.0  # m between the solution flown and the channel it names ...
    T_TRACK: float = 3.0  # s ... for this long (an exclusion moves the solution over with the NAV's 1 s lag)
    STALE_S: float = 1.0  # s without a GNSS_CHANNELS frame (10 cycles)
    GNSS_MIN_FIX: int = 3  # 3D fix
    K_INS: float = 5.0  # inertial bound in units of the residual's rms (nominal peak 3.76 in 40 h: 0.75 of it)
    INS_LAGS_S: tuple[float, ...] = (3.0, 10.0, 30.0)  # windows the displacements are compared over
    INS_SIGMA_V: float = 0.02  # m/s per axis: the inertial velocity's error (Gauss-Markov) ...
    INS_TAU_S: float = 20.0  # ... and its correlation time (sim_bridge.models.InertialVelocity)


def sigma_ins(lag_s: float, prm: NavConsistencyParams) -> float:
    """Horizontal 1-sigma (m) of the inertial reference's displacement error over `lag_s`: per axis
    2 sigma^2 tau^2 (lag/tau - 1 + exp(-lag/tau)), both axes."""
    x = lag_s / prm.INS_TAU_S
    return math.sqrt(4.0 * prm.INS_SIGMA_V ** 2 * prm.INS_TAU_S ** 2 * (x - 1.0 + math.exp(-x)))


@dataclass(frozen=True)
class ChannelSample:
    """One GNSS_CHANNELS frame, physical values."""

    p1: tuple[float, float]  # receiver 1: north, east (m from home)
    p2: tuple[float, float]
    eph1: float
    eph2: float
    fix1: int
    fix2: int
    excluded: int  # bit 0 receiver 1, bit 1 receiver 2 (the NAV's exclusion)
    channel: int  # 1, 2, 0 = none: what the NAV says it flies on
    inconsistent: bool  # the NAV's own "could not tell"
    ins: tuple[float, float] = (0.0, 0.0)  # the inertial displacement since power-on: north, east (m)


def sample_of(v: dict[str, float]) -> ChannelSample:
    """The decoded GNSS_CHANNELS frame as a ChannelSample."""
    return ChannelSample((v["PosN1"], v["PosE1"]), (v["PosN2"], v["PosE2"]), v["Eph1"], v["Eph2"], int(v["Fix1"]),
                         int(v["Fix2"]), int(v["Excluded"]), int(v["NavChannel"]), bool(v["Inconsistent"]),
                       (v["InsN"], v["InsE"]))


@dataclass(frozen=True)
class NavConsistencyState:
    sigma: Sigma = Sigma.NOMINAL  # the verdict: latched by the health deriver, not here
    reason: str = ""
    sample_t: float | None = None  # arrival time of the last frame evaluated
    n_degraded: int = 0  # consecutive frames with a DEGRADED (or worse) candidate
    n_failed: int = 0
    n_pair: int = 0  # consecutive inconsistent frames
    inconsistent_since: float | None = None
    off_track_since: float | None = None
    ratio: float = 0.0  # |p1 - p2| / (K_NAV * combined EPH) at the last frame: > 1 inconsistent
    # The inertial check: (t, n1, e1, n2, e2, ins_n, ins_e) per frame over the longest lag (NaN: not usable)
    hist: tuple[tuple[float, float, float, float, float, float, float], ...] = ()
    ins_off_since: float | None = None  # the channel flown off the inertial track since
    ins_ratio: float = 0.0  # the largest residual / bound over the lags and the receivers left, last frame


def _usable(p: tuple[float, float], eph: float, fix: int, prm: NavConsistencyParams) -> bool:
    return fix >= prm.GNSS_MIN_FIX and math.isfinite(p[0]) and math.isfinite(p[1]) and math.isfinite(eph) and eph >= 0.0


def nav_consistency(now: float, sample_t: float | None, sample: ChannelSample | None, nav: tuple[float, float] | None,
                    state: NavConsistencyState, prm: NavConsistencyParams) -> NavConsistencyState:
    """sigma_nav of the dual channel. `sample_t`/`sample`: the last GNSS_CHANNELS frame and when it arrived
    (None: never heard - no verdict); `nav`: the last NAV solution (north, east), None if none yet."""
    if sample_t is None or sample is None:
        return state
    if sample_t == state.sample_t:  # no new frame: only the staleness can change
        if now - sample_t > prm.STALE_S and state.sigma is Sigma.NOMINAL:
            return replace(state, sigma=Sigma.DEGRADED, reason="GNSS_CHANNELS silent")
        return state
    s = sample
    ok1, ok2 = _usable(s.p1, s.eph1, s.fix1, prm), _usable(s.p2, s.eph2, s.fix2, prm)
    left = [i for i, ok in ((1, ok1), (2, ok2)) if ok and not s.excluded & (1 << (i - 1))]
    ratio = state.ratio
    n_pair = 0
    if ok1 and ok2:
        tol = prm.K_NAV * math.hypot(s.eph1, s.eph2)
        ratio = math.hypot(s.p1[0] - s.p2[0], s.p1[1] - s.p2[1]) / tol if tol > 0.0 else math.inf
        n_pair = state.n_pair + 1 if not ratio <= 1.0 else 0
    pair_bad = n_pair >= prm.N_PERSIST_NAV or s.inconsistent  # the FMU's finding, or the NAV's own
    since = (state.inconsistent_since if state.inconsistent_since is not None else sample_t) if pair_bad else None
    # The solution flown against the channel the NAV names (finite only: a NaN solution is off track).
    off = None
    if s.channel in (1, 2) and nav is not None:
        pc = s.p1 if s.channel == 1 else s.p2
        far = not math.hypot(nav[0] - pc[0], nav[1] - pc[1]) <= prm.EPS_TRACK
        off = (state.off_track_since if state.off_track_since is not None else sample_t) if far else None
    hist, off_ins, ins_ratio = _inertial(sample_t, s, ok1, ok2, left, state.hist, prm)
    all_off = bool(left) and all(off_ins)
    flown_off = s.channel in left and off_ins[left.index(s.channel)]
    ins_since = (state.ins_off_since if state.ins_off_since is not None else sample_t) if flown_off else None
    failed = ""
    if not left or s.channel == 0:
        failed = "no GNSS channel left"
    elif s.channel not in left:
        failed = f"NAV flies on channel {s.channel}, which is lost"
    elif since is not None and len(left) == 2 and sample_t - since >= prm.T_EXCL:
        failed = "receivers inconsistent, none excluded"
    elif off is not None and sample_t - off >= prm.T_TRACK:
        failed = f"NAV solution off channel {s.channel}"
    elif all_off:
        failed = "GNSS off the inertial track" + (" (both receivers)" if len(left) == 2 else "")
    elif ins_since is not None and sample_t - ins_since >= prm.T_EXCL:
        failed = f"NAV flies on channel {s.channel}, off the inertial track"
    degraded = "one GNSS channel lost" if len(left) == 1 else ""
    n_f = state.n_failed + 1 if failed else 0
    n_d = state.n_degraded + 1 if failed or degraded else 0
    sigma, reason = state.sigma, state.reason
    if n_f >= prm.N_PERSIST_NAV and sigma < Sigma.FAILED:
        sigma, reason = Sigma.FAILED, failed
    elif n_d >= prm.N_PERSIST_NAV and sigma < Sigma.DEGRADED:
        sigma, reason = Sigma.DEGRADED, degraded or failed
    return NavConsistencyState(sigma, reason, sample_t, n_d, n_f, n_pair, since, off, ratio, hist, ins_since,
                               ins_ratio)


def _inertial(t: float, s: ChannelSample, ok1: bool, ok2: bool, left: list[int],
              hist: tuple[tuple[float, float, float, float, float, float, float], ...], prm: NavConsistencyParams
              ) -> tuple[tuple[tuple[float, float, float, float, float, float, float], ...], list[bool], float]:
    """The history with this frame, whether each receiver in `left` is off the inertial track over any lag,
    and the largest residual / bound. A receiver without a usable fix at a lag's start has no reference over
    that lag (skipped); a non-finite inertial displacement is off the track (fail closed)."""
    nan = math.nan
    q1 = s.p1 if ok1 else (nan, nan)
    q2 = s.p2 if ok2 else (nan, nan)
    entry = (t, q1[0], q1[1], q2[0], q2[1], s.ins[0], s.ins[1])
    k0 = bisect_left(hist, t - max(prm.INS_LAGS_S) - prm.STALE_S, key=lambda h: h[0])
    hist = (*hist[k0:], entry)
    off = [False] * len(left)
    worst = 0.0
    for lag in prm.INS_LAGS_S:
        j = bisect_left(hist, t - lag, key=lambda h: h[0])  # the oldest frame at most `lag` old
        a = hist[j]
        age = t - a[0]
        if age < 0.9 * lag:  # not flown that long yet (or frames lost): no verdict over this lag
            continue
        sig2 = sigma_ins(age, prm) ** 2
        dn, de = entry[5] - a[5], entry[6] - a[6]
        for k, c in enumerate(left):
            i = 1 if c == 1 else 3
            if not (math.isfinite(a[i]) and math.isfinite(a[i + 1])):
                continue
            eph = s.eph1 if c == 1 else s.eph2
            tol = prm.K_INS * math.sqrt(2.0 * eph * eph + sig2)
            r = math.hypot(entry[i] - a[i] - dn, entry[i + 1] - a[i + 1] - de)
            ratio = r / tol if tol > 0.0 else math.inf
            if not ratio <= 1.0:  # NaN (the inertial reference) is off
                off[k] = True
                ratio = ratio if math.isfinite(ratio) else math.inf
            worst = max(worst, ratio)
    return hist, off, worst
