"""Paper §V-B: the CTMC, the hazard-rate equation, Table VI, and a measured coverage checked against it."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from swarm_sitl.analyze import (
    Rates,
    analyze_main,
    assess_coverage,
    campaign_coverage,
    clopper_pearson_lower,
    hazard_rate,
    required_coverage,
    sensitivity_table,
    solve_ctmc,
    trials_needed,
    wilson_interval,
)


def test_table_vi_required_coverage() -> None:
    # Paper Table VI: λ_FC 1e-3..1e-6 -> C_monitor > 0.99991, 0.9991, 0.991, 0.91.
    got = {r.lambda_fc: r.required for r in sensitivity_table()}
    assert got.keys() == {1e-3, 1e-4, 1e-5, 1e-6}
    for lf, want in {1e-3: 0.99991, 1e-4: 0.9991, 1e-5: 0.991, 1e-6: 0.91}.items():
        assert math.isclose(got[lf], want, rel_tol=0, abs_tol=1e-12), lf
    assert [r.implementation.split()[0] for r in sensitivity_table()] == ["DAL", "DAL", "DAL", "Software"]


def test_hazard_rate_equation_at_the_required_coverage_hits_the_target() -> None:
    assert math.isclose(hazard_rate(1e-4, 0.9991, 1e-8), 1e-7, rel_tol=1e-9)
    assert hazard_rate(1e-4, 0.9992) < 1e-7 < hazard_rate(1e-4, 0.9990)
    # λ_monitor_hw alone above the target: no coverage is enough.
    assert required_coverage(1e-4, target=1e-7, lambda_monitor_hw=2e-7) > 1.0


def test_ctmc_agrees_with_the_first_order_bound_for_a_short_flight() -> None:
    for lf, c in [(1e-4, 0.9991), (1e-3, 0.99991), (1e-5, 0.95)]:
        res = solve_ctmc(Rates(lf, c, 1e-8, lambda_safe=0.0), hours=1.0)
        assert math.isclose(res.p_nominal + res.p_safe + res.p_hazard, 1.0, abs_tol=1e-12)
        assert math.isclose(res.hazard_per_hour, hazard_rate(lf, c), rel_tol=1e-3)


def test_ctmc_secondary_failure_adds_about_lambda_fc_times_p_s1() -> None:
    r0 = solve_ctmc(Rates(1e-4, 0.9991, 1e-8, lambda_safe=0.0), 1.0)
    r1 = solve_ctmc(Rates(1e-4, 0.9991, 1e-8, lambda_safe=1e-4), 1.0)
    # Time spent in S1 over an hour is ~ λ_FC·C/2, so the extra hazard is ~ λ_safe·λ_FC·C/2.
    assert math.isclose(r1.p_hazard - r0.p_hazard, 1e-4 * 1e-4 * 0.9991 / 2, rel_tol=1e-3)
    q = Rates().generator()
    assert np.allclose(q.sum(axis=1), 0.0)


def test_binomial_bounds() -> None:
    lo, hi = wilson_interval(95, 100)
    assert lo < 0.95 < hi and math.isclose(lo, 0.8882, abs_tol=1e-3) and math.isclose(hi, 0.9785, abs_tol=1e-3)
    # Zero failures: exact one-sided lower bound is (1 - conf)^(1/n) ("rule of three").
    assert math.isclose(clopper_pearson_lower(100, 100), 0.05 ** (1 / 100), rel_tol=1e-9)
    assert clopper_pearson_lower(0, 10) == 0.0
    n = trials_needed(0.9991)
    assert clopper_pearson_lower(n, n) > 0.9991 >= clopper_pearson_lower(n - 1, n - 1)
    with pytest.raises(ValueError):
        wilson_interval(5, 3)


def test_assessment_says_whether_the_lower_bound_meets_the_requirement() -> None:
    assert not assess_coverage(300, 300).meets  # too few trials to show 0.9991
    a = assess_coverage(4000, 4000)
    assert a.meets and a.required == pytest.approx(0.9991) and a.trials_for_requirement == trials_needed(0.9991)
    assert assess_coverage(4000, 4000, lambda_fc=1e-6).meets


def _summary(faults: list[bool]) -> dict:  # type: ignore[type-arg]
    return {"faults": [{"contained": c} for c in faults]}


def test_campaign_coverage_reads_summaries_and_main_prints(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for i, f in enumerate([[True, True], [True], [False]]):
        d = tmp_path / f"run{i}"
        d.mkdir()
        (d / "summary.json").write_text(json.dumps(_summary(f)))
    assert campaign_coverage([tmp_path]) == (3, 4)
    assert analyze_main(["--campaign", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "0.99991" in out and "0.9991" in out and "0.991" in out and "0.91" in out
    assert "3/4 contained" in out and "does NOT meet" in out


def test_campaign_file_formats_and_a_partial_namespace(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import argparse

    camp = tmp_path / "campaign.json"
    camp.write_text(json.dumps({"runs": [{"summary": _summary([True, False])}, _summary([True])]}))
    assert campaign_coverage(camp) == (2, 3)
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "summary.json").write_text(json.dumps(_summary([True])))
    assert campaign_coverage([camp, tmp_path / "run"]) == (3, 4)
    # The CLI's own parser may define only some options; the rest take their defaults.
    ns = argparse.Namespace(command="analyze", lambda_fc=1e-4, lambda_monitor_hw=1e-8, target=1e-7, flight_hours=1.0,
                            campaign=str(camp))  # fmt: skip
    assert analyze_main(ns) == 0
    assert "2/3 contained" in capsys.readouterr().out
