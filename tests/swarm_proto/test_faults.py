"""The fault/cause vocabulary (issue 9): one typed set of names, the text on disk unchanged."""

from __future__ import annotations

import ast
import json
from pathlib import Path

import pytest

import sim_bridge.api
from fmu_gateway.contracts import _mask_from_cause
from swarm_proto.faults import (
    CLEAR_ALL,
    CLEAR_BATTERY,
    CLEAR_FC,
    CLEAR_GNSS,
    CLEAR_RADIO,
    GNSS_BIAS_INSTANCE_MAX,
    MOTOR_PREFIX,
    MOTORS,
    Cause,
    FaultKind,
    SwarmFaultKind,
    gnss_bias_instance,
    gnss_bias_of,
    motor_cause,
    motor_of,
)
from swarm_sitl.scenario import FAULT_KINDS, SWARM_FAULT_KINDS

ROOT = Path(__file__).resolve().parents[2]


def test_motor_causes_round_trip_and_anything_else_names_no_rotor() -> None:
    for n in range(1, MOTORS + 1):
        assert motor_cause(n) == f"motor:{n}" and motor_of(motor_cause(n)) == n  # the on-disk text
        assert _mask_from_cause(motor_cause(n)) == 1 << (n - 1)
    for text in ("motor:0", "motor:7", "motor:", "motor:x", "motor:-1", "motor: 5", "motor:５", "V_CRIT", "", "scm lost"):
        assert motor_of(text) is None, text
        assert _mask_from_cause(text) == 0, text  # fail closed: no rotor taken out on a malformed cause
    for bad in (0, 7, -1, True):
        with pytest.raises(ValueError):
            motor_cause(bad)


def test_causes_are_written_as_the_same_text() -> None:
    assert json.dumps({"cause": Cause.SCM_HEARTBEAT_TIMEOUT}) == '{"cause": "scm heartbeat timeout"}'
    assert Cause.SCM_LOST == "scm lost"


def test_scenario_kinds_are_the_vocabulary() -> None:
    assert tuple(k.value for k in SwarmFaultKind) == SWARM_FAULT_KINDS
    assert tuple(k.value for k in FaultKind) + SWARM_FAULT_KINDS == FAULT_KINDS
    assert not {k.value for k in FaultKind} & set(SWARM_FAULT_KINDS)


def test_the_vehicle_kinds_have_one_home() -> None:
    """FaultKind is defined in swarm_proto.faults and nowhere else: the vehicle's surface does not re-export it."""
    assert FaultKind.__module__ == "swarm_proto.faults"
    assert not hasattr(sim_bridge.api, "FaultKind")
    clears = (CLEAR_BATTERY, CLEAR_GNSS, CLEAR_RADIO, CLEAR_FC)
    assert CLEAR_ALL == 0 and len(set(clears)) == len(clears) and not set(clears) & set(range(1, MOTORS + 1))


def test_gnss_bias_instances_round_trip_and_the_rest_is_refused() -> None:
    seen = set()
    for receivers in (1, 2, 0):
        for direction in range(36):
            i = gnss_bias_instance(direction, receivers)
            assert gnss_bias_of(i) == (10.0 * direction, receivers)
            seen.add(i)
    assert seen == set(range(GNSS_BIAS_INSTANCE_MAX + 1)) and GNSS_BIAS_INSTANCE_MAX == 107
    assert gnss_bias_instance(9, 1) == 9 and gnss_bias_instance(18, 2) == 36 + 18 and gnss_bias_instance(0, 0) == 72
    for bad in ((36, 1), (-1, 1), (0, 3)):
        with pytest.raises(ValueError):
            gnss_bias_instance(*bad)
    for bad_i in (-1, GNSS_BIAS_INSTANCE_MAX + 1):
        with pytest.raises(ValueError):
            gnss_bias_of(bad_i)


def test_the_contracts_copy_no_cause_of_the_vocabulary() -> None:
    """No Demand in fmu_gateway/contracts.py spells a vocabulary cause itself (a copy drifts from its parsers):
    motor causes come from `motor_cause`, the fixed ones from `Cause`."""
    tree = ast.parse((ROOT / "fmu_gateway" / "contracts.py").read_text(encoding="utf-8"))
    demands = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Name) and n.func.id == "Demand"]
    assert len(demands) >= 8
    copies = []
    for d in demands:
        cause = d.args[1]
        if isinstance(cause, ast.JoinedStr) and MOTOR_PREFIX in ast.unparse(cause):
            copies.append(ast.unparse(d))
        if isinstance(cause, ast.Constant) and (cause.value in set(Cause) or str(cause.value).startswith(MOTOR_PREFIX)):
            copies.append(ast.unparse(d))
    assert copies == []
