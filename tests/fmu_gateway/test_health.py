"""Table IV rows as fault stories on a stepped clock (250 Hz), pure health derivation only."""

from __future__ import annotations

from fmu_story import HOVER_RPM, Story

from fmu_gateway.health import HealthDeriver, Sigma, Signals, health_vector
from fmu_gateway.params import FmuParams
from swarm_proto.health import Fault, HealthVector


def _warm(**kw: object) -> Story:
    return Story(**kw).run(3.0)  # type: ignore[arg-type]


def test_nominal_manoeuvring_flight_with_noise_never_trips() -> None:
    st = Story(rpm_noise=15.0, manoeuvre=True).run(120.0)
    assert st.report.faults == Fault.NONE
    assert st.report.vector == HealthVector()
    assert max(st.h.residual_rpm) < FmuParams().EPS_RPM


def test_raw_command_comparison_would_trip_on_the_lag() -> None:
    # Why the lag model: with the 50 ms lag, |cmd - meas| of a ±25 % step is ~960 rpm for tens of ms.
    st = Story(manoeuvre=True).run(2.0)
    assert st.report.faults == Fault.NONE
    raw = max(abs(c - m) for c, m in zip(st.s.rpm_cmd, st.s.rpm_meas, strict=True))
    assert raw > 0.0  # lagging at the last sample
    assert max(st.h.residual_rpm) < 5.0


def test_motor5_loses_40pct_thrust_degrades_prop_within_50ms() -> None:
    st = _warm(rpm_noise=15.0)
    onset = st.t
    st.eff[4] = 0.6
    st.run(0.2)
    t_detect = st.first_time(lambda rep, _c: rep.faults & Fault.RPM_MISMATCH)
    assert t_detect is not None and t_detect - onset <= 0.05
    assert st.report.failed_motors == {5}
    assert st.report.failed_motor == 5
    assert st.report.vector == HealthVector(Sigma.NOMINAL, Sigma.DEGRADED, Sigma.NOMINAL)


def test_motor_off_is_detected_faster_than_a_partial_loss() -> None:
    st = _warm()
    onset = st.t
    st.eff[1] = 0.0
    st.run(0.1)
    t_detect = st.first_time(lambda rep, _c: rep.faults & Fault.RPM_MISMATCH)
    assert t_detect is not None and t_detect - onset <= 0.025
    assert st.report.failed_motors == {2}


def test_a_4pct_loss_below_eps_rpm_is_seen_by_the_mean_residual() -> None:
    # 4 % thrust: rpm x 0.98, 77 rpm short at hover: under EPS_RPM for good, so the instantaneous row never
    # trips; the residual's mean (TAU_RPM_MEAN) passes EPS_RPM_MEAN ~0.75 TAU_RPM_MEAN after the lag.
    p = FmuParams()
    for manoeuvre in (False, True):
        st = _warm(rpm_noise=15.0, manoeuvre=manoeuvre)
        onset = st.t
        st.eff[2] = 0.96
        st.run(1.0)
        t = st.first_time(lambda rep, _c: rep.faults & Fault.RPM_MISMATCH)
        assert t is not None and t - onset <= p.MOTOR_TAU + 1.5 * p.TAU_RPM_MEAN
        assert st.report.failed_motors == {3} and not st.report.stuck_motors
    # The same hover with the mean out of reach: the instantaneous row alone does not see it.
    st = _warm(p=p.with_updates(EPS_RPM_MEAN=1e6), rpm_noise=15.0)
    st.eff[2] = 0.96
    st.run(1.0)
    assert not st.report.faults & Fault.RPM_MISMATCH


def test_a_1pct_loss_stays_under_the_mean_residual_threshold() -> None:
    # 19 rpm at hover: within the tolerance (EPS_RPM_MEAN); 60 s of noisy manoeuvring never trips.
    st = _warm(rpm_noise=15.0, manoeuvre=True)
    st.eff[0] = 0.99
    st.run(60.0)
    assert not st.report.faults & Fault.RPM_MISMATCH
    assert st.h.max_mean_rpm < FmuParams().EPS_RPM_MEAN


def test_a_motor_held_slightly_fast_is_stuck_on_by_the_mean() -> None:
    # 60 rpm over its command (a stuck-high motor near its command): the mean sees it, and a motor faster
    # than its command allows is MOTOR_STUCK_ON at once (masking it would leave it turning).
    st = _warm(rpm_noise=15.0)
    onset = st.t
    st.eff[4] = (1.0 + 60.0 / HOVER_RPM) ** 2
    st.run(0.5)
    t = st.first_time(lambda rep, _c: rep.faults & Fault.MOTOR_STUCK_ON)
    assert t is not None and t - onset <= 0.3
    assert st.report.failed_motors == {5} and st.report.stuck_motors == {5}


def test_a_nan_rpm_fails_closed() -> None:
    h = HealthDeriver(FmuParams(), 0.0)
    cmd = [HOVER_RPM] * 6
    h.on_motor_sample(cmd, cmd, None)
    h.on_motor_sample(cmd, [HOVER_RPM] * 5 + [float("nan")], 0.004)
    assert h.failed_motors == {6}


def test_commands_beyond_the_voltage_limit_are_not_a_mismatch() -> None:
    st = _warm()
    st.v_batt = 20.0  # top speed 6000*20/25.2 = 4762 rpm
    st.cmd = [5800.0] * 6
    st.run(2.0)
    assert not st.report.faults & Fault.RPM_MISMATCH


def test_battery_transient_below_v_crit_is_filtered_sustained_sag_degrades() -> None:
    st = _warm()
    st.v_batt = 18.5
    st.run(0.3)  # a climb transient: shorter than N_PERSIST_BATT (0.5 s)
    assert not st.report.faults & Fault.V_CRIT
    st.v_batt = 22.0
    st.run(1.0)
    st.v_batt = 18.5
    onset = st.t
    st.run(1.0)
    t = st.first_time(lambda rep, _c: rep.faults & Fault.V_CRIT)
    assert t is not None and 0.45 <= t - onset <= 0.55
    assert st.report.vector.prop == Sigma.DEGRADED


def test_hdop_spike_is_filtered_sustained_hdop_fails_nav() -> None:
    st = _warm()
    st.hdop = 9.0
    st.run(0.1)  # one 10 Hz sample
    st.hdop = 0.8
    st.run(1.0)
    assert not st.report.faults & Fault.HDOP
    st.hdop = 6.0
    st.run(1.0)
    assert st.report.faults & Fault.HDOP
    assert st.report.vector.nav == Sigma.FAILED


def test_lost_3d_fix_fails_nav() -> None:
    st = _warm()
    st.fix = 2
    st.run(1.0)
    assert st.report.faults & Fault.GNSS_FIX and st.report.vector.nav == Sigma.FAILED


def test_snr_fade_is_filtered_sustained_low_snr_fails_comm() -> None:
    st = _warm()
    st.snr = 3.0
    st.run(0.6)
    st.snr = 20.0
    st.run(1.0)
    assert not st.report.faults & Fault.SNR
    st.snr = 3.0
    st.run(1.5)
    assert st.report.faults & Fault.SNR and st.report.vector.comm == Sigma.FAILED


def test_mesh_heartbeat_timeout_fails_comm() -> None:
    st = _warm()
    st.mesh_age = 0.6  # the SCM now reports a growing age: no mesh heartbeat arrives
    onset = st.t - 0.6
    st.run(2.0)
    t = st.first_time(lambda rep, _c: rep.faults & Fault.HB_TIMEOUT)
    assert t is not None and abs((t - onset) - FmuParams().TAU_TIMEOUT) < 0.06
    assert st.report.vector.comm == Sigma.FAILED


def test_radio_heartbeat_age_fails_comm() -> None:
    st = _warm()
    st.link_hb_age = 2.5
    st.run(0.2)
    assert st.report.faults & Fault.HB_TIMEOUT


def test_a_module_that_stops_reporting_is_a_fault_of_its_component() -> None:
    st = _warm()
    st.silent = {"gnss"}
    st.run(0.9)
    assert not st.report.faults & Fault.STALE_GNSS  # 10 cycles of 100 ms = 1 s
    st.run(0.3)
    assert st.report.faults & Fault.STALE_GNSS and st.report.vector.nav == Sigma.FAILED
    st2 = _warm()
    st2.silent = {"motors"}
    st2.run(0.3)
    assert st2.report.faults & Fault.STALE_MOTORS and st2.report.vector.prop == Sigma.DEGRADED


def test_modules_never_heard_from_are_reported_but_not_latched() -> None:
    h = HealthDeriver(FmuParams(), start_t=10.0)
    assert h.evaluate(11.9, Signals()).missing == Fault.NONE  # startup grace
    late = h.evaluate(12.5, Signals())
    assert late.missing & Fault.STALE_MOTORS and late.missing & Fault.STALE_BATTERY
    assert not late.missing & Fault.STALE_GNSS  # its timeout is 10 cycles of 100 ms
    assert late.faults == Fault.NONE and late.vector.prop == Sigma.DEGRADED  # shown, not latched
    assert h.evaluate(13.5, Signals()).missing & Fault.STALE_GNSS
    s = Signals(motors_t=14.0, battery_t=14.0, gnss_t=14.0, link_t=14.0, fcs_t=14.0, rates_t=14.0, v_batt=23.0, hdop=0.8,
                fix_type=3, snr_db=30.0)
    booted = h.evaluate(14.0, s)  # the vehicle process came up late: nothing remains
    assert booted.missing == Fault.NONE and booted.faults == Fault.NONE and booted.vector.nominal


def test_fcs_self_check_failure_degrades_prop() -> None:
    st = _warm()
    st.fcs_ok = False
    st.run(0.2)
    assert st.report.faults & Fault.FCS_FAULT


def test_faults_latch_until_reset() -> None:
    st = _warm()
    st.hdop = 7.0
    st.run(1.0)
    st.hdop = 0.8
    st.run(3.0)
    assert st.report.faults & Fault.HDOP
    st.h.reset(st.t)
    st.run(1.0)
    assert st.report.faults == Fault.NONE


def test_severity_is_ordered() -> None:
    assert Sigma.NOMINAL < Sigma.DEGRADED < Sigma.FAILED
    v = health_vector(Fault.V_CRIT | Fault.HDOP)
    assert v.as_list() == ["FAILED", "DEGRADED", "NOMINAL"]
    assert HOVER_RPM > FmuParams().EPS_RPM * 10


def test_one_near_zero_vbus_sample_does_not_blind_the_rpm_check() -> None:
    # campaign finding 4: the lower edge of the expected rpm followed one 0.3 V sample for 256 ms
    p = FmuParams()
    h = HealthDeriver(p, 0.0)
    cmd = [3840.0] * 6
    h.on_motor_sample(cmd, cmd, None, 23.0)
    t = 0.0
    for _ in range(250):
        h.on_motor_sample(cmd, cmd, p.dt, 23.0)
        t += p.dt
    h.on_motor_sample(cmd, cmd, p.dt, 0.3)  # one sample of a bus dip
    onset = t
    k = 0
    while 5 not in h.failed_motors and k < 250:
        k += 1
        meas = [3840.0] * 4 + [3840.0 * 0.775, 3840.0]  # motor 5 loses 40 % thrust
        h.on_motor_sample(cmd, meas, p.dt, 23.0)
    assert 5 in h.failed_motors and k * p.dt <= 0.05, f"detected after {k * p.dt:.3f} s (onset {onset:.2f})"


def test_a_gauge_that_keeps_reporting_full_while_the_pack_depletes_is_caught() -> None:
    # FHA F5 (incorrect state-of-charge reporting -> unexpected depletion): on main the FMU read no SoC
    p = FmuParams()
    h = HealthDeriver(p, 0.0)
    s = Signals(v_batt=23.0, i_batt=70.0, soc=98.0)
    t, first = 0.0, None
    while t < 150.0 and first is None:
        t = round(t + p.dt, 6)
        if round(t / p.dt) % 5 == 0:
            s.battery_t = t  # 50 Hz BATTERY, the gauge stuck at 98 %
        for name in ("motors_t", "gnss_t", "link_t", "fcs_t", "rates_t"):
            setattr(s, name, t)
        s.hdop, s.fix_type, s.snr_db = 0.8, 3, 30.0
        if h.evaluate(t, s).faults & Fault.SOC_MISMATCH:
            first = t
    drawn_pct = 100.0 * 70.0 * p.N_PERSIST_SOC * p.dt / 3600.0 / p.BAT_CAPACITY_AH
    want = p.SOC_DIFF_MAX / (100.0 * 70.0 / 3600.0 / p.BAT_CAPACITY_AH)  # s until the gap is SOC_DIFF_MAX
    assert first is not None and want <= first <= want + p.N_PERSIST_SOC * p.dt + 0.1 + drawn_pct
    assert h.evaluate(t, s).vector.prop == Sigma.DEGRADED


def _battery_story(p: FmuParams, soc: float, v: float, until: float, s: Signals | None = None,
                   h: HealthDeriver | None = None, t0: float = 0.0, every: int = 25,
                   rows: Fault = Fault.SOC_MISMATCH | Fault.V_CRIT) -> tuple[HealthDeriver, Signals, float | None, float]:
    """A BATTERY sample every `every` ticks (25: 10 Hz; smi.dbc's cycle is 5, 50 Hz) with every other module
    fresh; returns when one of `rows` first tripped."""
    h = HealthDeriver(p, 0.0) if h is None else h
    s = Signals(v_batt=v, i_batt=40.0, soc=soc) if s is None else s
    s.soc, s.v_batt = soc, v
    t, first = t0, None
    while t < until and first is None:
        t = round(t + p.dt, 6)
        if round(t / p.dt) % every == 0:
            s.battery_t = t
        for name in ("motors_t", "gnss_t", "link_t", "fcs_t", "rates_t"):
            setattr(s, name, t)
        s.hdop, s.fix_type, s.snr_db = 0.8, 3, 30.0
        if h.evaluate(t, s).faults & rows:
            first = t
    return h, s, first, t


def test_a_gauge_that_jumps_is_caught_within_the_class_bound() -> None:
    # issue 10 finding 3: detected at 1.0 s against the 0.6 s bound; a jump needs no long persistence
    p = FmuParams()
    for jump, bound in ((30.0, p.N_PERSIST_SOC_JUMP * p.dt + 0.1), (15.0, p.N_PERSIST_SOC * p.dt + 0.1)):
        h, s, first, t = _battery_story(p, 80.0, 23.0, 5.0)  # the integrated charge starts at the gauge's 80 %
        assert first is None
        _, _, first, _ = _battery_story(p, 80.0 - jump, 23.0, t + 2.0, s=s, h=h, t0=t)
        assert first is not None and first - t <= bound <= 0.6


def test_a_hard_sag_is_caught_within_the_class_bound_a_transient_is_not() -> None:
    p = FmuParams()
    h, s, first, t = _battery_story(p, 80.0, 23.0, 3.0)
    _, _, first, t2 = _battery_story(p, 80.0, p.V_CRIT - 0.5, t + 0.4, s=s, h=h, t0=t)  # a thrust transient
    assert first is None
    _, _, first, t3 = _battery_story(p, 80.0, 23.0, t2 + 1.0, s=s, h=h, t0=t2)
    assert first is None
    _, _, first, _ = _battery_story(p, 80.0, p.V_CRIT - p.V_CRIT_HARD - 0.5, t3 + 2.0, s=s, h=h, t0=t3)
    assert first is not None and first - t3 <= p.N_PERSIST_BATT_HARD * p.dt + 0.1 <= 0.6


def test_a_sag_that_takes_charge_and_voltage_together_is_v_crit_not_an_soc_mismatch() -> None:
    # BATTERY_SAG drops the pack's charge with its voltage: one battery event (RTB), not an SoC-return that
    # the V_CRIT following it would turn into a landing (C_prop's V_CRIT-during-RTB rule)
    p = FmuParams()
    h, s, first, t = _battery_story(p, 80.0, 23.0, 3.0)
    h, s, first, t2 = _battery_story(p, 50.0, p.V_CRIT - 0.5, t + 2.0, s=s, h=h, t0=t)
    rep = h.evaluate(t2, s)
    assert first is not None and rep.faults & Fault.V_CRIT and not rep.faults & Fault.SOC_MISMATCH
    assert first - t <= p.N_PERSIST_BATT * p.dt + 0.1


def _ocv_story(p: FmuParams, h: HealthDeriver, s: Signals, t0: float, seconds: float) -> float | None:
    """50 Hz BATTERY (smi.dbc's cycle) with every other module fresh; when SOC_MISMATCH first tripped."""
    return _battery_story(p, s.soc, s.v_batt, t0 + seconds, s=s, h=h, t0=t0, every=5, rows=Fault.SOC_MISMATCH)[2]


def test_a_non_finite_pack_voltage_or_current_fails_the_open_circuit_check_closed() -> None:
    p = FmuParams()
    for field_, bad in (("v_batt", float("nan")), ("i_batt", float("nan")), ("v_batt", float("inf")),
                        ("i_batt", float("-inf"))):
        h = HealthDeriver(p, 0.0)
        # 80 % at 40 A: V = 6 x 4.00 - 40 x 0.018 = 23.28 V, on the curve
        s = Signals(v_batt=23.28, i_batt=40.0, soc=80.0)
        assert _ocv_story(p, h, s, 0.0, 3.0) is None
        setattr(s, field_, bad)
        first = _ocv_story(p, h, s, 3.0, 1.0)
        assert first is not None and first - 3.0 <= p.TAU_OCV + 0.02 + p.dt, (field_, bad, first)
        assert h.ocv_tripped and h.evaluate(first, s).vector.prop == Sigma.DEGRADED


def test_an_open_circuit_disagreement_shorter_than_tau_ocv_is_filtered() -> None:
    p = FmuParams()
    h = HealthDeriver(p, 0.0)
    s = Signals(v_batt=23.28, i_batt=40.0, soc=80.0)
    assert _ocv_story(p, h, s, 0.0, 3.0) is None
    s.v_batt = 23.28 - 2.0  # 2 V short: past EPS_OCV + EPS_R_INT x 40 A = 0.96 V ...
    assert _ocv_story(p, h, s, 3.0, p.TAU_OCV - 0.05) is None  # ... for less than TAU_OCV
    s.v_batt = 23.28
    t = 3.0 + p.TAU_OCV - 0.05
    assert _ocv_story(p, h, s, t, 1.0) is None and not h.ocv_tripped
    assert h.max_ocv_ratio < 0.05  # on the curve
    s.v_batt = 23.28 - 2.0
    first = _ocv_story(p, h, s, t + 1.0, 1.0)
    assert first is not None and h.ocv_tripped


def test_samples_below_v_crit_neither_count_nor_restart_the_open_circuit_check() -> None:
    # Below V_CRIT the V_CRIT row speaks; a pack dipping in and out of it (a lost cell at mid charge under a
    # varying load) must not reset the open-circuit persistence each time, or neither row would ever trip.
    p = FmuParams()
    h = HealthDeriver(p, 0.0)
    s = Signals(v_batt=6 * 3.82 - 70 * 0.018, i_batt=70.0, soc=50.0)
    assert _ocv_story(p, h, s, 0.0, 3.0) is None
    t, first = 3.0, None
    for k in range(20):  # 5 cells: ~19.1-19.3 V at 70 A, alternating 0.1 s above and below V_CRIT
        s.v_batt = p.V_CRIT + (0.1 if k % 2 == 0 else -0.1)
        first = _ocv_story(p, h, s, t, 0.1)
        t = round(t + 0.1, 6)
        if first is not None:
            break
    assert first is not None and first - 3.0 <= p.TAU_OCV + 0.1 + 0.02, first
    assert h.ocv_tripped and not h.latched & Fault.V_CRIT
