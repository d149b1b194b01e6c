"""The one classification rule (swarm_sitl.classify) on hand-made records, and the campaign digest and
`analyze --campaign` reading the same campaign.json the same way."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from swarm_sitl.analyze import campaign_coverage
from swarm_sitl.campaign import digest
from swarm_sitl.classify import DEFAULT_BOUNDS, TAU_MAX_S, Outcome, classify, classify_doc, tally


def rec(**kw: object) -> dict[str, object]:
    base: dict[str, object] = {"agent": 0, "kind": "motor_efficiency", "onset_s": 10.0, "detected_s": 10.012,
                               "enforced_s": 10.016, "contained": True, "max_tilt_deg": 2.0}
    base.update(kw)
    return base


def test_detected_in_time_and_contained_is_covered() -> None:
    v = classify(rec())
    assert v.outcome is Outcome.COVERED and v.detected and v.latency_s == pytest.approx(0.012)
    assert v.bound_s == TAU_MAX_S and v.counts and not v.missed


def test_hazardous_cases() -> None:
    assert classify(rec(crashed=True, contained=False)).reasons == ("crash",)
    v = classify(rec(max_tilt_deg=34.0, contained=False))
    assert v.outcome is Outcome.HAZARDOUS and "tilt 34.0°" in v.reasons[0]
    assert classify(rec(breached=True, contained=False)).outcome is Outcome.HAZARDOUS
    # A summary knows only `contained`: its false is hazardous too.
    assert classify(rec(contained=False)).outcome is Outcome.HAZARDOUS
    # Separation below the minimum, from the record or from the run.
    assert classify(rec(min_separation_m=2.0)).outcome is Outcome.HAZARDOUS
    assert classify(rec(), min_separation_m=1.5).outcome is Outcome.HAZARDOUS
    assert classify(rec(), min_separation_m=-1.0).outcome is Outcome.COVERED  # -1: nobody else airborne
    # Detected and contained, but the vehicle tipped over anyway: hazardous, a detection does not excuse it.
    assert classify(rec(crashed=True, contained=False)).detected


def test_undetected_faults_are_benign_unless_the_vehicle_left_its_envelope() -> None:
    v = classify(rec(detected_s=None, enforced_s=None))
    assert v.outcome is Outcome.BENIGN and not v.counts
    v = classify(rec(detected_s=None, envelope_ok=False, envelope="cross-track 7.2 m > 5 m"))
    assert v.outcome is Outcome.HAZARDOUS and v.missed and "cross-track 7.2 m" in v.reasons[0]
    # Leaving the envelope after a detection is the contract's doing (RTB, LAND): not a hazard by itself.
    assert classify(rec(envelope_ok=False)).outcome is Outcome.COVERED


def test_late_detection_and_class_bounds() -> None:
    v = classify(rec(detected_s=10.25))
    assert v.outcome is Outcome.LATE and v.missed and v.counts
    assert classify(rec(detected_s=10.25, bound_s=0.3)).outcome is Outcome.COVERED
    assert classify(rec(detected_s=10.25), bound_s=0.3).outcome is Outcome.COVERED
    # Timer-based detectors have their timer as the bound.
    assert classify(rec(kind="radio_loss", detected_s=12.05)).outcome is Outcome.COVERED
    assert DEFAULT_BOUNDS["radio_loss"] > 2.0


def _write_campaign(tmp: Path) -> Path:
    runs = [
        {"faults": [rec()], "safety": {"min_separation_m": 8.0}},  # covered
        {"faults": [rec(detected_s=None, enforced_s=None)], "safety": {"min_separation_m": 8.0}},  # benign
        {"faults": [rec(contained=False, max_tilt_deg=40.0)], "safety": {"min_separation_m": 8.0}},  # hazardous
        {"faults": [rec(kind="gnss_degrade", detected_s=18.0)], "safety": {"min_separation_m": 8.0}},  # covered
        {"faults": [rec(detected_s=10.5)], "safety": {"min_separation_m": 8.0}},  # late
        {"fault": rec(kind="fc_output_frozen", detected_s=None, envelope_ok=False, envelope="tilt")},  # hazardous
        {"faults": [rec(), rec(kind="radio_loss", detected_s=11.0)], "safety": {"min_separation_m": 2.0}},  # 2 hazardous
    ]
    d = tmp / "camp"
    d.mkdir()
    (d / "campaign.json").write_text(json.dumps({"runs": runs}))
    return d


def test_the_bound_counts_from_when_the_error_passed_its_tolerance() -> None:
    # A gauge stuck near the charge: its error passes SOC_DIFF_MAX 8 s after the onset; detected 0.4 s later.
    soc = rec(kind="soc_wrong", onset_s=10.0, detected_s=18.4, bound_s=0.6, effect_spans=[[18.0, None]], end_s=20.4)
    v = classify(soc)
    assert v.outcome is Outcome.COVERED and v.latency_s == pytest.approx(8.4)  # latency still from the onset
    # ... but detected 2 s after it passed: late, whatever the onset.
    v = classify({**soc, "detected_s": 20.0})
    assert v.outcome is Outcome.LATE and "(2000 ms after its error passed the tolerance)" in v.reasons[0]
    # Never past the tolerance in its window: detected is in time; undetected is benign.
    assert classify({**soc, "effect_spans": []}).outcome is Outcome.COVERED
    assert classify({**soc, "effect_spans": [], "detected_s": None}).outcome is Outcome.BENIGN
    # Undetected while its error stayed past the tolerance longer than the bound: a miss (late), not benign.
    v = classify({**soc, "detected_s": None, "end_s": 30.0})
    assert v.outcome is Outcome.LATE and v.reasons[0].startswith("undetected while its error was past")
    assert classify({**soc, "detected_s": None, "end_s": 18.5}).outcome is Outcome.BENIGN  # window ended first
    # Stretches shorter than the bound oblige nothing; the first one that lasts sets the due time.
    spans = [[12.0, 12.3], [14.0, 14.5], [16.0, 17.0]]
    assert classify({**soc, "effect_spans": spans, "detected_s": None}).outcome is Outcome.LATE
    assert classify({**soc, "effect_spans": spans[:2], "detected_s": None}).outcome is Outcome.BENIGN
    assert classify({**soc, "effect_spans": spans, "detected_s": 16.6}).outcome is Outcome.COVERED
    assert classify({**soc, "effect_spans": spans, "detected_s": 16.7}).outcome is Outcome.LATE
    # A stretch from before the onset counts from the onset; a record without spans counts from the onset.
    assert classify({**soc, "effect_spans": [[5.0, None]], "detected_s": 10.5}).outcome is Outcome.COVERED
    assert classify({**soc, "effect_spans": [[5.0, None]], "detected_s": 10.7}).outcome is Outcome.LATE
    assert classify({k: v for k, v in soc.items() if k != "effect_spans"}).outcome is Outcome.LATE
    # Malformed spans are no evidence: the onset, and an undetected record stays benign.
    for bad in ("soon", [[18.0]], [["x", None]], [[18.0, 17.0]], [[float("nan"), None]]):
        assert classify({**soc, "effect_spans": bad}).outcome is Outcome.LATE
        assert classify({**soc, "effect_spans": bad, "detected_s": None, "end_s": 30.0}).outcome is Outcome.BENIGN
    # Hazards still come first.
    assert classify({**soc, "crashed": True}).outcome is Outcome.HAZARDOUS


def test_digest_and_analyze_agree(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = _write_campaign(tmp_path)
    doc = json.loads((d / "campaign.json").read_text())
    t = tally(classify_doc(doc))
    assert (t.covered, t.late, t.hazardous, t.benign) == (2, 1, 4, 1)
    table = digest(doc["runs"])
    assert table["overall"]["covered"] == 2 and table["overall"]["trials"] == 7
    assert campaign_coverage(d) == (2, 7) == campaign_coverage(d / "campaign.json")
    assert sum(r["injected"] for r in table["classes"].values()) == 8
    # The synthetic case of issue 10: one undetected fault is benign for both, not "1/1 contained".
    one = [{"faults": [rec(detected_s=None, enforced_s=None)]}]
    (tmp_path / "one.json").write_text(json.dumps({"runs": one}))
    assert campaign_coverage(tmp_path / "one.json") == (0, 0)
    assert digest(one)["overall"]["benign"] == 1 and digest(one)["overall"]["trials"] == 0


def test_rate_weighted_overall() -> None:
    runs = [{"fault": rec(**{"class": "a"})}] * 3 + [{"fault": rec(**{"class": "b", "contained": False})}]
    table = digest(runs, rates={"a": 1.0, "b": 3.0})
    assert table["overall"]["coverage"] == pytest.approx(0.75)
    assert table["overall"]["rate_weighted"] == pytest.approx(0.25)  # b, three times as frequent, never covered


def test_rate_weighted_lower_bound_is_conservative() -> None:
    from swarm_sitl.analyze import clopper_pearson_lower

    runs = [{"fault": rec(**{"class": "a"})}] * 50 + [{"fault": rec(**{"class": "b"})}] * 20
    t = digest(runs, rates={"a": 1.0, "b": 1.0})["overall"]
    assert t["rate_weighted"] == pytest.approx(1.0)
    lo = (clopper_pearson_lower(50, 50, 0.975) + clopper_pearson_lower(20, 20, 0.975)) / 2
    assert t["rate_weighted_lower"] == pytest.approx(lo, abs=1e-6) and lo < t["cp_lower"]
