"""Paper §V-B done as a CTMC: the return leaves S1, required coverage from the CTMC with a verdict, Table VI
beside ours, Storm on the same PRISM model, Clopper-Pearson against known values, and a campaign's
evidence fed into the CTMC."""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from swarm_sitl.analyze import (
    PAPER_REQUIRED,
    Rates,
    StormUnavailable,
    analyze_main,
    assess_coverage,
    campaign_coverage,
    clopper_pearson_interval,
    clopper_pearson_lower,
    clopper_pearson_upper,
    hazard_closed_form,
    hazard_rate,
    prism_model,
    required_coverage,
    required_coverage_ctmc,
    sensitivity_table,
    solve_ctmc,
    storm_hazard,
    trials_needed,
    verdict,
    wilson_interval,
)


def test_table_vi_first_order_is_the_papers() -> None:
    # Paper Table VI: λ_FC 1e-3..1e-6 -> C_monitor > 0.99991, 0.9991, 0.991, 0.91.
    rows = sensitivity_table()
    assert [r.lambda_fc for r in rows] == [1e-3, 1e-4, 1e-5, 1e-6]
    for r in rows:
        assert math.isclose(r.first_order, PAPER_REQUIRED[r.lambda_fc], rel_tol=0, abs_tol=1e-12)
    assert [r.implementation.split()[0] for r in rows] == ["DAL", "DAL", "DAL", "Software"]


def test_ctmc_rows_and_verdicts() -> None:
    rows = {r.lambda_fc: r for r in sensitivity_table()}
    # λ_FC = 1e-3 with a 10 min return: the secondary failure alone is ~1.7e-7/FH; no coverage meets 1e-7.
    assert not rows[1e-3].ours.achievable and rows[1e-3].verdict_at_paper == "unachievable"
    assert rows[1e-3].ours.text() == "unachievable" and rows[1e-3].ours.hazard_at_full_coverage > 1e-7
    # λ_FC = 1e-4: the return adds ~1.4e-9/FH, the requirement rises a little above the paper's 0.9991.
    c = rows[1e-4].ours.value
    assert c is not None and 0.9991 < c < 0.99912
    assert rows[1e-4].verdict_at_paper == "does not meet"
    assert verdict(Rates(1e-4, c + 1e-7)) == "meets" and verdict(Rates(1e-4, c - 1e-7)) == "does not meet"
    for r in rows.values():
        assert "1.0001" not in r.ours.text()


def test_monitor_hw_above_the_target_is_unachievable_not_a_coverage_above_one() -> None:
    assert required_coverage(1e-4, target=1e-7, lambda_monitor_hw=2e-7) > 1.0  # the paper's formula
    req = required_coverage_ctmc(Rates(1e-4, 1.0, 2e-7))
    assert req.value is None and req.text() == "unachievable"


def test_expm_closed_form_and_first_order_agree() -> None:
    for lf, c in [(1e-4, 0.9991), (1e-3, 0.99991), (1e-5, 0.95), (1e-6, 0.91)]:
        r = Rates(lf, c, 1e-8)
        res = solve_ctmc(r, hours=1.0)
        assert math.isclose(res.p_nominal + res.p_degraded + res.p_safe + res.p_hazard, 1.0, abs_tol=1e-12)
        assert math.isclose(res.p_hazard, hazard_closed_form(r, 1.0), rel_tol=1e-9)
        # Without a secondary failure the CTMC is the paper's first-order equation (to O(λ·T)).
        r0 = replace(r, lambda_safe=0.0)
        assert math.isclose(hazard_closed_form(r0, 1.0), hazard_rate(lf, c), rel_tol=1e-3)
    assert np.allclose(Rates().generator().sum(axis=1), 0.0)


def test_the_return_bounds_the_exposure_in_s1() -> None:
    lf, c = 1e-4, 0.9991
    kept = hazard_closed_form(Rates(lf, c, 1e-8, t_rtb_h=math.inf), 1.0)  # the old model: S1 for the whole hour
    base = hazard_closed_form(Rates(lf, c, 1e-8, lambda_safe=0.0), 1.0)
    ret = hazard_closed_form(Rates(lf, c, 1e-8), 1.0)
    assert math.isclose(kept - base, lf * c * lf / 2, rel_tol=1e-3)  # ~ λ_s · λ_FC·C · T/2
    # With the return: λ_s·λ_FC·C · t_RTB·(1 − t_RTB/T (1 − e^{-T/t_RTB}))
    t = 1 / 6
    assert math.isclose(ret - base, lf * lf * c * t * (1 - t * (1 - math.exp(-6))), rel_tol=1e-3)
    # Leaving S1 for S_safe is what the longer flight shows.
    assert solve_ctmc(Rates(lf, c), 2.0).p_safe > solve_ctmc(Rates(lf, c), 1.0).p_safe


def test_comm_failures_add_to_the_covered_rate() -> None:
    with_comm = Rates(1e-4, 0.9991, 1e-8, lambda_comm=1e-5)
    assert with_comm.to_s1 == pytest.approx(1.1e-4 * 0.9991)
    assert required_coverage_ctmc(with_comm).value > required_coverage_ctmc(Rates(1e-4, 0.9991)).value  # type: ignore[operator]


def test_ctmc_against_storm_on_table_vi_rows(tmp_path: Path) -> None:
    try:
        import stormpy  # noqa: F401
    except ImportError as exc:
        pytest.skip(f"stormpy cannot be imported ({exc}): pip install stormpy")
    for lf, c in PAPER_REQUIRED.items():
        r = Rates(lf, c)
        path = tmp_path / f"m{lf:g}.prism"
        got = storm_hazard(r, 1.0, path=path)
        assert math.isclose(got, hazard_closed_form(r, 1.0), rel_tol=1e-9), lf
        assert math.isclose(got, solve_ctmc(r, 1.0).p_hazard, rel_tol=1e-9), lf
        assert 'label "haz" = s=3;' in path.read_text()


def test_prism_file_is_self_contained() -> None:
    text = prism_model(Rates(1e-4, 0.9991), 1.0)
    assert text.splitlines()[2] == "ctmc" and "const double c_monitor = 0.9991;" in text
    assert "rtb_rate = 6.0" in text and "t_flight = 1.0" in text


def test_storm_unavailable_is_an_error_type() -> None:
    assert issubclass(StormUnavailable, RuntimeError)


def test_clopper_pearson_known_values() -> None:
    # Two-sided 95 % exact intervals (Clopper & Pearson 1934; e.g. R binom.test):
    lo, hi = clopper_pearson_interval(95, 100)
    assert math.isclose(lo, 0.887165, abs_tol=1e-6) and math.isclose(hi, 0.983568, abs_tol=1e-6)
    lo, hi = clopper_pearson_interval(0, 10)
    assert lo == 0.0 and math.isclose(hi, 0.308497, abs_tol=1e-6)
    lo, hi = clopper_pearson_interval(10, 10)
    assert math.isclose(lo, 0.691503, abs_tol=1e-6) and hi == 1.0
    lo, hi = clopper_pearson_interval(5, 10)
    assert math.isclose(lo, 0.187086, abs_tol=1e-6) and math.isclose(hi, 0.812914, abs_tol=1e-6)
    # One-sided: n of n gives (1 - conf)^(1/n) ("rule of three").
    assert math.isclose(clopper_pearson_lower(100, 100), 0.05 ** (1 / 100), rel_tol=1e-9)
    assert math.isclose(clopper_pearson_upper(0, 100), 1 - 0.05 ** (1 / 100), rel_tol=1e-9)
    assert clopper_pearson_lower(0, 10) == 0.0
    assert trials_needed(0.9991) == 3328  # issue 10: 3,328 all-covered injections for C > 0.9991 at 95 %
    n = trials_needed(0.9991)
    assert clopper_pearson_lower(n, n) > 0.9991 >= clopper_pearson_lower(n - 1, n - 1)
    lo, hi = wilson_interval(95, 100)
    assert math.isclose(lo, 0.8882, abs_tol=1e-3) and math.isclose(hi, 0.9785, abs_tol=1e-3)
    with pytest.raises(ValueError):
        clopper_pearson_interval(5, 3)


def test_assessment_feeds_the_lower_bound_into_the_ctmc() -> None:
    a = assess_coverage(300, 300)
    assert not a.meets and a.ctmc_verdict == "does not meet"
    a = assess_coverage(4000, 4000)
    assert a.meets and a.required == pytest.approx(0.9991) and a.trials_for_requirement == trials_needed(0.9991)
    assert a.ctmc_verdict == "meets" and a.ctmc_hazard_at_lower is not None and a.ctmc_hazard_at_lower < 1e-7
    assert assess_coverage(4000, 4000, lambda_fc=1e-3).ctmc_verdict == "unachievable"


def _summary(*faults: tuple[bool, float | None]) -> dict:  # type: ignore[type-arg]
    return {"faults": [{"kind": "motor_efficiency", "onset_s": 1.0, "detected_s": d, "contained": c, "max_tilt_deg": 1.0}
                       for c, d in faults]}


def test_campaign_coverage_reads_summaries_and_main_prints(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for i, f in enumerate([[(True, 1.01), (True, 1.02)], [(True, None)], [(False, 1.01)]]):
        d = tmp_path / f"run{i}"
        d.mkdir()
        (d / "summary.json").write_text(json.dumps(_summary(*f)))
    assert campaign_coverage([tmp_path]) == (2, 3)  # one benign, one hazardous
    assert analyze_main(["--campaign", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "0.99991" in out and "0.9991" in out and "0.991" in out and "0.91" in out and "unachievable" in out
    assert "2 covered, 0 late, 1 hazardous, 1 benign" in out and "2/3 covered" in out
    assert "does NOT support 1e-07/FH" in out and "C > 1.0001" not in out


def test_campaign_file_formats_and_a_partial_namespace(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    camp = tmp_path / "campaign.json"
    camp.write_text(json.dumps({"runs": [{"summary": _summary((True, 1.01), (False, 1.01))}, _summary((True, 1.05))]}))
    assert campaign_coverage(camp) == (2, 3)
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "summary.json").write_text(json.dumps(_summary((True, 1.01))))
    assert campaign_coverage([camp, tmp_path / "run"]) == (3, 4)
    # The CLI's own parser may define only some options; the rest take their defaults.
    ns = argparse.Namespace(command="analyze", lambda_fc=1e-4, lambda_monitor_hw=1e-8, target=1e-7, flight_hours=1.0,
                            campaign=str(camp))  # fmt: skip
    assert analyze_main(ns) == 0
    assert "2/3 covered" in capsys.readouterr().out


def test_main_with_monitor_hw_above_target_says_unachievable(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert analyze_main(["--lambda-monitor-hw", "2e-7", "--prism", str(tmp_path / "m.prism")]) == 0
    out = capsys.readouterr().out
    assert "unachievable" in out and "1.0001" not in out and (tmp_path / "m.prism").is_file()


def test_harness_campaign_reports_the_flight_computer_classes_too(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = {"kind": "fc_output_frozen", "class": "fc_output_frozen", "onset_s": 1.0, "detected_s": None,
           "contained": False, "max_tilt_deg": 31.0}
    doc = {"results": [{"fault": rec}], "coverage_lambda_fc": {"overall": {"covered": 7, "trials": 25}}}
    (tmp_path / "campaign.json").write_text(json.dumps(doc))
    assert analyze_main(["--campaign", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "1 hazardous" in out and "flight-computer classes alone" in out and "7/25 covered" in out
