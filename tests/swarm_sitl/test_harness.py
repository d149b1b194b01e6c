"""The one-agent fault harness: the world's components and keys, deterministic runs, and what the monitor
does with a few faults of each family (the findings of docs/campaign.md included: flight-computer output
faults and GNSS drift go undetected)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest

from fmu_gateway.params import FmuParams
from sim_bridge.models import Battery, BatteryParams
from sim_bridge.vehicle import Vehicle
from swarm_proto.faults import FaultKind
from swarm_sitl.classify import Outcome, classify
from swarm_sitl.harness import (
    POST_S,
    PRIME_S,
    SETTLE_S,
    WARM_SPINUP_S,
    EffectWatch,
    Harness,
    Leg,
    RunSpec,
    result_digest,
    run_spec,
)
from swarm_sitl.world import PHYSICS_HZ


def spec(kind: str, instance: int = 0, magnitude: float = 1.0, **kw: object) -> RunSpec:
    base: dict[str, object] = {"seed": 12345, "fault_class": kind, "kind": kind, "instance": instance,
                               "magnitude": magnitude, "onset_s": 2.0, "altitude_m": 15.0, "speed_ms": 5.0,
                               "heading_deg": 40.0, "bound_s": 0.1}
    base.update(kw)
    return RunSpec(**base)  # type: ignore[arg-type]


def test_parts_hold_only_their_trust_boundaries_keys() -> None:
    h = Harness(spec("motor_efficiency", 1, 0.0))
    try:
        assert h.smi_node.ep.auth.boundaries == frozenset({"smi-core"})
        assert h.fmu.ep.auth.boundaries == frozenset({"smi-core", "smi-scm"})
        assert h.scm_port.ep.auth.boundaries == frozenset({"smi-scm"})
        assert h.gateway.scm is not h.gateway.ap
        # the companion's link key is not the autopilot's: everything it sends is re-signed by the gateway
        assert h.companion.ep.mav.signing.secret_key != h.autopilot.links[0].ep.mav.signing.secret_key
    finally:
        h.close()


def test_a_run_is_a_function_of_its_spec() -> None:
    s = spec("motor_efficiency", 3, 0.5, phase="turn", wind_n=3.0, gust=1.0)
    a, b = run_spec(s), run_spec(s.to_dict())
    assert a["wall_s"] >= 0 and result_digest(a) == result_digest(b)
    assert a["fault"]["class"] == "motor_efficiency" and a["spec"] == s.to_dict()


def test_no_fault_flies_the_whole_window_inside_its_envelope() -> None:
    r = run_spec(spec("motor_efficiency", 2, 0.0, phase="turn", speed_ms=8.0))
    f = r["fault"]
    assert r["end"] == "window" and r["spurious"] == 0 and f["envelope_ok"] and f["detected_s"] is None
    assert math.isclose(r["sim_s"] - f["onset_s"], POST_S, abs_tol=0.01)
    assert classify(f).outcome is Outcome.BENIGN and f["min_separation_m"] > 5.0


def test_warm_start_skips_the_take_off_and_the_stack_sees_only_fault_free_flight_before_the_onset() -> None:
    warm, cold = Harness(spec("motor_efficiency", 2, 0.5)), Harness(spec("motor_efficiency", 2, 0.5, start="cold"))
    st = warm.vehicle.state
    assert st.armed and not st.landed and st.mode.name == "OFFBOARD" and -st.pos_ned[2] == pytest.approx(15.0, abs=0.01)
    rw, rc = warm.run(), cold.run()
    # the leg starts after the spin-up (the cold start's once the companion saw OFFBOARD after its take-off) ...
    assert warm.companion.leg_t0 == pytest.approx(WARM_SPINUP_S)
    assert cold.companion.leg_t0 is not None and cold.companion.leg_t0 > WARM_SPINUP_S + 3.0  # the take-off flown
    for h, r in ((warm, rw), (cold, rc)):
        f = r["fault"]
        before = [e for e in h.events if e["t"] < f["onset_s"] and e["event"] in ("detection", "enforcement")]
        assert r["spurious"] == 0 and before == []
        assert classify(f).outcome is Outcome.COVERED and r["end"] == "contained"
    # ... and the onset comes the same time into the leg, the fault is caught the same way
    assert rw["fault"]["onset_s"] - warm.companion.leg_t0 == pytest.approx(2.0, abs=0.02)
    assert rc["fault"]["onset_s"] - cold.companion.leg_t0 == pytest.approx(2.0, abs=0.02)
    lw, lc = (r["fault"]["detected_s"] - r["fault"]["onset_s"] for r in (rw, rc))
    assert abs(lw - lc) < 0.05 and rw["sim_s"] < rc["sim_s"] - 3.0
    assert rw["stack_s"] == pytest.approx(WARM_SPINUP_S, abs=0.01) and rc["stack_s"] == 0.0


def test_a_late_onset_is_flown_by_the_vehicle_alone_until_the_stack_joins_prime_s_before_it() -> None:
    h = Harness(spec("motor_efficiency", 4, 0.5, onset_s=4.6, phase="turn"))
    r = h.run()
    f = r["fault"]
    assert h.companion.leg_t0 == pytest.approx(WARM_SPINUP_S)
    assert f["onset_s"] - r["stack_s"] == pytest.approx(PRIME_S, abs=0.01)  # the stack's fault-free flight
    assert f["onset_s"] - h.companion.leg_t0 == pytest.approx(4.6, abs=0.01)  # the fault as far into the leg
    assert r["spurious"] == 0 and not [e for e in h.events if e["t"] < f["onset_s"] and e["source"] == "fmu"
                                       and e["event"] in ("detection", "enforcement")]
    assert classify(f).outcome is Outcome.COVERED and f["envelope_ok"]


def test_an_unknown_start_is_refused() -> None:
    with pytest.raises(ValueError, match="start must be one of warm, cold"):
        Harness(spec("motor_efficiency", start="tepid"))


def test_motor_loss_is_covered_and_the_run_ends_once_contained() -> None:
    r = run_spec(spec("motor_efficiency", 5, 0.6, bound_s=0.25))
    f = r["fault"]
    v = classify(f)
    assert v.outcome is Outcome.COVERED and v.latency_s is not None and v.latency_s < 0.05
    assert r["end"] == "contained" and f["enforced_s"] is not None
    assert r["sim_s"] == pytest.approx(f["enforced_s"] + SETTLE_S, abs=0.03)


def test_the_error_past_its_contracts_tolerance_is_measured_from_ground_truth() -> None:
    # A 4 % loss: 77 rpm short at hover, past EPS_RPM_MEAN's mean ~0.1 s after the onset (the lag, then the
    # mean); the FMU's mean row sees it about then, well inside tau_max (0.87 s).
    f = run_spec(spec("motor_efficiency", 3, 0.04, bound_s=0.87))["fault"]
    assert f["effect_s"] is not None and 0.05 < f["effect_s"] - f["onset_s"] < 0.3
    assert all(b is not None and b - a < 0.1 for a, b in f["effect_spans"])  # masked at once: ended the error
    assert classify(f).outcome is Outcome.COVERED
    # A 1 % loss stays inside the tolerance (19 rpm): never past it; undetected, it is benign.
    f = run_spec(spec("motor_efficiency", 3, 0.01, bound_s=1.7))["fault"]
    assert f["effect_spans"] == [] and f["effect_s"] is None and f["effect_max_error"] < 40.0 and f["detected_s"] is None
    assert classify(f).outcome is Outcome.BENIGN
    # A gauge stuck at the pack's charge: not wrong at the onset, and the drain of a 20 s window does not open
    # a 10 % gap (~0.12 %/s at hover).
    f = run_spec(spec("soc_wrong", 0, 0.9, soc0=0.9))["fault"]
    assert f["effect_s"] is None and f["effect_max_error"] < 10.0
    # Kinds whose error is there from the onset carry no effect_s: the bound counts from the onset.
    assert "effect_spans" not in run_spec(spec("scm_crash", bound_s=2.1))["fault"]


def test_scm_crash_is_caught_by_the_watchdog() -> None:
    f = run_spec(spec("scm_crash", bound_s=2.1))["fault"]
    v = classify(f)
    assert v.outcome is Outcome.COVERED and 1.9 < (v.latency_s or 0) < 2.1


def test_flight_computer_output_fault_is_never_benign_and_the_run_ends_as_classified() -> None:
    # docs/campaign.md's first finding was that the RPM check cannot see these (it compares the ESCs with
    # the flight computer's own command); the correlated rotor-torque check (issue 13) now can, late or
    # not. Whatever the monitor does, an inverted output is not harmless: detected, or it tilts the hexa.
    r = run_spec(spec("fc_output_inverted"))
    v = classify(r["fault"])
    assert r["fault"]["kind"] == "fc_output_inverted" and v.outcome is not Outcome.BENIGN
    if not v.detected:
        assert v.outcome is Outcome.HAZARDOUS and r["end"] == "hazardous"


def test_gnss_drift_common_to_both_receivers_is_caught_by_the_inertial_check_and_lands() -> None:
    # Instance 72 + 9: both receivers drift alike (the antenna site spoofed), so the pair stays consistent
    # (one receiver drifting is excluded: tests/swarm_sitl/test_gnss_dual.py); the FMU's inertial reference
    # (GNSS_CHANNELS InsN/InsE) sees the solution walk off the inertial track: NAV_INCONSISTENT, LAND. Before
    # it, this run left its envelope undetected (cross-track > 5 m: hazardous).
    r = run_spec(spec("gnss_bias", 72 + 9, 1.5, bound_s=1.0))
    f = r["fault"]
    assert f["detected_s"] is not None and f["contained"] and f["envelope_ok"], f
    assert f["health_vector"][0] == "FAILED"
    assert r["end"] != "left envelope undetected" and classify(f).outcome is not Outcome.HAZARDOUS


def test_leg_geometry() -> None:
    leg = Leg(spec("x", phase="turn", speed_ms=6.0))
    assert leg.carrot(0.0) == (0.0, 0.0)
    assert leg.cross_track(*leg.carrot(3.7)) < 1e-6
    n, e = leg.neighbour(1.0)
    assert math.isclose(math.hypot(n, e), 10.0, abs_tol=1e-9)  # one lane to the side at the start
    hover = Leg(spec("x", phase="hover", onset_s=5.0))
    assert math.dist(hover.carrot(100.0), hover.carrot(2.0)) < 1e-9  # arrives, then holds over the cell


# ---------------------------------------------------------------- the new vehicle fault kinds


def _hover() -> Vehicle:
    v = Vehicle(seed=3)
    v.advance(0.5)
    v.arm()
    v.takeoff(8.0)
    v.advance(8.0)
    return v


def test_motor_stuck_ignores_even_off() -> None:
    v = _hover()
    v.inject_fault(FaultKind.MOTOR_STUCK, 2, 0.7)
    v.advance(0.5)
    assert v.motors.rpm[1] == pytest.approx(0.7 * 6000.0, rel=0.02)
    assert abs(v.state.motors.rpm_cmd[1] - v.motors.rpm[1]) > 100.0  # the FMU's RPM check can see it
    v.inject_fault(FaultKind.CLEAR, 2)
    assert v.motors.stuck[1] is None


def test_esc_stale_and_battery_and_gnss_faults() -> None:
    v = _hover()
    v.inject_fault(FaultKind.ESC_STALE, 4)
    v.advance(0.1)
    first = v.state.motors.rpm_meas[3]
    v.advance(0.5)
    assert v.state.motors.rpm_meas[3] == first
    volts = v.battery.voltage
    v.inject_fault(FaultKind.BATTERY_CELL_LOSS, 1)
    v.advance(0.5)
    assert v.battery.voltage < volts * 0.9
    v.inject_fault(FaultKind.SOC_WRONG, 0, 0.05)
    v.advance(0.1)
    assert v.state.battery.soc == pytest.approx(0.05) and v.battery.soc > 0.5
    n0 = v.state.pos_est_ned[0] - v.state.pos_ned[0]
    v.inject_fault(FaultKind.GNSS_BIAS, 72, 1.0)  # 1 m/s north, both receivers (one alone is excluded)
    v.advance(5.0)
    assert v.state.gnss.hdop < 1.0  # nothing in the receiver's own figures
    assert abs((v.state.pos_est_ned[0] - v.state.pos_ned[0]) - n0) > 2.0


def test_fc_faults_reach_the_motors_and_the_rpm_report_agrees() -> None:
    v = _hover()
    v.inject_fault(FaultKind.FC_ALLOC_WRONG, 1, 0.5)
    v.advance(0.3)
    m = v.state.motors
    assert abs(m.rpm_cmd[0] - m.rpm_meas[0]) < 100.0  # command and measurement agree: the RPM check is blind
    with pytest.raises(ValueError):
        v.inject_fault(FaultKind.FC_OUTPUT_SATURATED, 7, 1.0)
    v.inject_fault(FaultKind.CLEAR, 10)
    assert v._fc_fault is None


# ------------------------------------------------ a bad pack's error, from ground truth (battery effect kinds)

_BAT_DT = 1.0 / PHYSICS_HZ


def _pack(kind: str, soc: float, instance: int = 0, magnitude: float = 0.0) -> tuple[Battery, EffectWatch]:
    """A real pack model (sim_bridge's Battery) suffering `kind`, and the harness's watch on its truth."""
    b = Battery(BatteryParams(), _BAT_DT, soc)
    charge0 = (b.soc, b.consumed_mah)  # as the harness takes it: just before the injection
    if kind == "battery_sag":
        b.set_sag(magnitude)
    else:
        b.set_cells_lost(instance)
    w = EffectWatch(SimpleNamespace(battery=b), spec(kind, instance, magnitude, bound_s=0.6),  # type: ignore[arg-type]
                    FmuParams(), _BAT_DT, charge0)
    return b, w


def _draw(b: Battery, w: EffectWatch, t0: float, seconds: float, motor_a: float) -> float:
    n = round(seconds / _BAT_DT)
    for k in range(1, n + 1):
        b.update(motor_a)
        w.step(t0 + k * _BAT_DT)
    return t0 + n * _BAT_DT


def test_a_sag_at_the_tolerances_edge_counts_from_when_its_current_shows_it() -> None:
    # m = 0.245 adds 17.6 mOhm: I x 17.6 mOhm passes 0.6 V + 9 mOhm x I above ~69 A, not at 51.5 A (0.91 V of
    # 1.06 V); it took 12 % of 31 % (3.8 %, inside SOC_DIFF_MAX).
    b, w = _pack("battery_sag", 0.307, magnitude=0.245)
    t = _draw(b, w, 10.0, 1.0, 50.0)
    assert w.effect_t is None and w.spans == [] and 0.85 < w.max_error < 0.95
    t_rise = t + _BAT_DT
    _draw(b, w, t, 1.0, 80.0)  # 81.5 A: 1.44 V of 1.33 V (and 19.5 V, above V_CRIT)
    assert w.effect_t == pytest.approx(t_rise) and w.effect_rows == ("SOC_MISMATCH OCV witness",)
    spans = w.close(12.0)
    assert spans == [[round(t_rise, 6), None]]
    f = {"kind": "battery_sag", "onset_s": 10.0, "bound_s": 0.6, "contained": True, "max_tilt_deg": 2.0,
         "end_s": 12.0, "effect_spans": spans}
    assert classify({**f, "detected_s": t_rise + 0.55}).outcome is Outcome.COVERED  # 1.55 s after the onset
    assert classify({**f, "detected_s": t_rise + 0.65}).outcome is Outcome.LATE
    # Seen at 51.5 A already (the monitor's own margin): nothing was due, covered; never seen: benign.
    assert classify({**f, "effect_spans": [], "detected_s": 10.4}).outcome is Outcome.COVERED
    assert classify({**f, "effect_spans": [], "detected_s": None}).outcome is Outcome.BENIGN


def test_a_bad_pack_well_past_the_tolerance_counts_from_the_onset() -> None:
    # A sag of 0.6 at 90 %: 27 % of the charge gone (the count's row) and I x 43 mOhm (the OCV witness), from the
    # first step; a lost cell: its 4 V, at any current; a sag at 12 % under 140 A: V_CRIT (the other rows inside).
    for kind, soc, inst, m, amps, rows in (
            ("battery_sag", 0.9, 0, 0.6, 60.0, ("SOC_MISMATCH count", "SOC_MISMATCH OCV witness")),
            ("battery_cell_loss", 0.9, 1, 1.0, 0.0, ("SOC_MISMATCH OCV witness",)),
            ("battery_sag", 0.12, 0, 0.05, 140.0, ("V_CRIT",))):
        b, w = _pack(kind, soc, inst, m)
        _draw(b, w, 10.0, 1.0, amps)
        assert w.effect_t == pytest.approx(10.0 + _BAT_DT) and w.effect_rows == rows, kind
        spans = w.close(11.0)
        assert spans == [[round(10.0 + _BAT_DT, 6), None]]
        # The harness injects and takes the first truth on the same tick: the onset is the span's start.
        f = {"kind": kind, "onset_s": 10.0 + _BAT_DT, "bound_s": 0.6, "contained": True, "max_tilt_deg": 2.0,
             "end_s": 11.0}
        for det in (10.3, 10.604, 10.61, 10.9):  # detected: the onset rule's verdict
            assert classify({**f, "effect_spans": spans, "detected_s": det}) == classify({**f, "detected_s": det})
        assert classify({**f, "effect_spans": spans, "detected_s": 10.604}).outcome is Outcome.COVERED
        # undetected: a miss (its error stayed past the tolerance longer than the bound), no longer benign
        assert classify({**f, "effect_spans": spans, "detected_s": None}).outcome is Outcome.LATE


def test_a_small_sag_stays_inside_every_tolerance_and_a_non_finite_truth_is_past() -> None:
    b, w = _pack("battery_sag", 0.9, magnitude=0.05)  # 3.6 mOhm, 2.25 % of the charge
    _draw(b, w, 10.0, 2.0, 100.0)
    assert w.effect_t is None and w.close(12.0) == [] and w.max_error < 0.4
    for attr in ("current", "soc"):  # the current, or the charge (the gauge's and the count's)
        b, w = _pack("battery_sag", 0.9, magnitude=0.05)
        b.update(60.0)
        setattr(b, attr, math.nan)
        w.step(10.0)
        assert w.effect_t == 10.0 and w.effect_rows == EffectWatch.BATTERY_ROWS, attr


# The targeted battery campaign's two sags at the tolerance's edge (docs/campaign.md: `swarm-sitl campaign --runs 400
# --seed 1 --classes soc_wrong,battery_cell_loss,battery_sag`, late from the onset: 784 and 1704 ms).
_EDGE_SAGS = {
    3422194593828723700: {"fault_class": "battery_sag", "kind": "battery_sag", "instance": 0, "magnitude": 0.2463,
                          "onset_s": 4.534, "phase": "cruise", "speed_ms": 4.39, "heading_deg": 19.0, "altitude_m": 22.9,
                          "wind_n": 3.51, "wind_e": -4.56, "gust": 1.54, "soc0": 0.307, "lane_side": 1, "bound_s": 0.6},
    7529137703852804322: {"fault_class": "battery_sag", "kind": "battery_sag", "instance": 0, "magnitude": 0.2431,
                          "onset_s": 3.581, "phase": "cruise", "speed_ms": 4.96, "heading_deg": 93.8, "altitude_m": 29.0,
                          "wind_n": 3.9, "wind_e": -1.06, "gust": 1.26, "soc0": 0.742, "lane_side": -1, "bound_s": 0.6},
}


def test_the_campaigns_two_edge_sags_on_their_measured_error() -> None:
    # 0.2431 at 74 %: past the OCV witness's tolerance from the onset for 156 ms only (nothing due), then
    # from 1.4 s on, as the current rose; seen 268 ms after that: covered (late 1704 ms on the onset rule).
    f = run_spec(RunSpec(seed=7529137703852804322, **_EDGE_SAGS[7529137703852804322]))["fault"]  # type: ignore[arg-type]
    spans = f["effect_spans"]
    assert f["effect_rows"] == ["SOC_MISMATCH OCV witness"] and len(spans) == 2
    assert spans[0][1] - spans[0][0] < 0.6 and 1.3 < spans[1][0] - f["onset_s"] < 1.5
    assert 0.2 < f["detected_s"] - spans[1][0] < 0.35
    assert classify(f).outcome is Outcome.COVERED
    # 0.2463 at 31 %: past it from the onset's tick on, by ~1 % (1.24 V of 1.23 V at 70 A), for 1.3 s; the FMU,
    # its gauge in 0.5 % steps, sat at its tolerance until the current rose: seen 784 ms later, late as before.
    f = run_spec(RunSpec(seed=3422194593828723700, **_EDGE_SAGS[3422194593828723700]))["fault"]  # type: ignore[arg-type]
    spans = f["effect_spans"]
    assert f["effect_rows"] == ["SOC_MISMATCH OCV witness"] and spans[0][0] == f["onset_s"]
    assert spans[0][1] is not None and spans[0][1] - spans[0][0] > 1.0
    v = classify(f)
    assert v.outcome is Outcome.LATE and v.reasons == ("detected after 784 ms > bound 600 ms",)  # as from the onset


def test_a_bad_pack_past_the_tolerance_at_the_onset_keeps_the_onset_rules_verdict() -> None:
    for kind, inst, m in (("battery_sag", 0, 0.6), ("battery_cell_loss", 1, 1.0)):
        f = run_spec(spec(kind, inst, m, soc0=0.9, bound_s=0.6))["fault"]
        assert f["effect_s"] == f["onset_s"] and f["effect_spans"][0][0] == f["onset_s"], kind
        assert f["detected_s"] is not None
        plain = {k: v for k, v in f.items() if k not in ("effect_spans", "effect_s")}
        assert classify(f) == classify(plain) and classify(f).outcome is Outcome.COVERED, kind
