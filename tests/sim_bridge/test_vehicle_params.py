"""The vehicle's parameter table and argument checks (sim_bridge.vehicle_params): pure, no vehicle built."""

from __future__ import annotations

import math

import pytest

from sim_bridge.vehicle_params import PARAM_SPECS, check_param, finite


def test_every_default_is_a_value_its_own_check_accepts() -> None:
    for name, spec in PARAM_SPECS.items():
        assert spec.lo <= spec.default <= spec.hi, name
        assert not spec.integer or spec.default == int(spec.default), name
        check_param(name, spec.default)
        check_param(name, spec.lo)
        check_param(name, spec.hi)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, "5", None, 1e9, -1e9])
def test_a_value_that_is_not_a_finite_number_in_range_is_refused(value: object) -> None:
    with pytest.raises(ValueError, match="MPC_XY_CRUISE"):
        check_param("MPC_XY_CRUISE", value)  # type: ignore[arg-type]


def test_an_unknown_name_and_a_fraction_for_an_int32_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown parameter"):
        check_param("NO_SUCH_PARAM", 1.0)
    assert PARAM_SPECS["GF_ACTION"].integer
    check_param("GF_ACTION", 3.0)
    with pytest.raises(ValueError, match="whole number"):
        check_param("GF_ACTION", 2.5)


def test_finite_takes_numbers_and_refuses_the_rest_naming_the_argument() -> None:
    assert finite("x", 3) == 3.0 and finite("x", -0.5) == -0.5 and isinstance(finite("x", 1), float)
    for bad in (math.nan, math.inf, -math.inf, None, "abc", [1.0]):
        with pytest.raises(ValueError, match="alt_rel_m"):
            finite("alt_rel_m", bad)  # type: ignore[arg-type]
