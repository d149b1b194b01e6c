"""Campaign planning is repeatable and draws only sensible faults; one tiny campaign runs end to end."""

from __future__ import annotations

import argparse
import json

import pytest

from swarm_sitl.campaign import FAULT_DRAWS, CampaignError, campaign_main, plan_runs
from swarm_sitl.scenario import load_scenario


def test_plans_are_repeatable_and_inside_the_mission():
    base = load_scenario("conops-motor-fault")
    a = plan_runs(base, 20, list(FAULT_DRAWS))
    b = plan_runs(base, 20, list(FAULT_DRAWS))
    assert [p.faults for p in a] == [p.faults for p in b]
    assert len({p.seed for p in a}) == 20
    for p in a:
        (f,) = p.faults
        assert 0 <= f.agent < base.agents.count
        assert f.t_s >= 30.0 and p.duration_s <= f.t_s + 20.0 + 1e-9
        (i0, i1), (m0, m1) = FAULT_DRAWS[f.kind]
        assert i0 <= f.instance <= i1 and m0 <= f.magnitude <= m1


def test_unknown_kind_is_refused_with_the_field_named():
    with pytest.raises(CampaignError, match="--kinds: unknown motr"):
        plan_runs(load_scenario("conops-motor-fault"), 3, ["motr"])


@pytest.mark.slow
def test_one_run_campaign_writes_campaign_json(tmp_path, capsys):
    args = argparse.Namespace(scenario="conops-motor-fault", agents=2, seed=3, duration=55.0, out=str(tmp_path / "c"),
                              keys=str(tmp_path / "keys"), runs=1, kinds="motor_efficiency")
    assert campaign_main(args) == 0
    data = json.loads((tmp_path / "c" / "campaign.json").read_text())
    (summary,) = data["runs"]
    (fault,) = summary["faults"]
    assert fault["kind"] == "motor_efficiency" and fault["detected_s"] is not None
    assert data["coverage"]["classes"]["motor_efficiency"]["injected"] == 1
    assert "CP lower" in capsys.readouterr().out
