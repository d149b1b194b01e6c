"""Geofence containment at run time (H-01; Table VII "Flight Core enforces geofencing limits"; issue 13).

On main the fence only filtered the companion's setpoints: a vehicle pushed or drifting towards the
edge (wind, a controller fault, a command that bypassed the gateway) was never noticed. The FMU now
watches the NAV solution on the SMI against the fence with a margin.
"""

from __future__ import annotations

import math

import pytest
from fmu_rig import Rig

from fmu_gateway.contracts import ContractState, evaluate_contracts
from fmu_gateway.geofence import Geofence
from fmu_gateway.health import HealthDeriver, Signals
from fmu_gateway.params import FmuParams
from sim_bridge.api import FlightMode
from swarm_proto.health import Fault
from swarm_proto.supervision import Action

P = FmuParams()


def test_margin_is_signed_distance_to_the_nearest_limit() -> None:
    f = Geofence.square(50.0, 0.0, 100.0)
    assert f.margin(0.0, 0.0, 10.0) == pytest.approx(50.0)
    assert f.margin(45.0, 0.0, 10.0) == pytest.approx(5.0)
    assert f.margin(60.0, 0.0, 10.0) == pytest.approx(-10.0)
    assert f.margin(0.0, 0.0, 97.0) == pytest.approx(3.0)  # the ceiling
    assert f.margin(0.0, 0.0, 0.0) == pytest.approx(50.0)  # the floor is where it lands
    assert f.margin(math.nan, 0.0, 10.0) == -math.inf


def _deriver(n: float, e: float, alt: float, seconds: float = 0.5) -> HealthDeriver:
    h = HealthDeriver(P, 0.0, fence=Geofence.square(50.0))
    s = Signals(nav_t=0.0, pos_n=n, pos_e=e, alt_rel=alt)
    for k in range(round(seconds * P.FMU_RATE_HZ)):
        s.nav_t = k * P.dt
        h.evaluate(k * P.dt, s)
    return h


def test_inside_with_margin_is_nothing_near_the_edge_returns_outside_lands() -> None:
    assert not _deriver(20.0, 0.0, 10.0).latched & Fault.GEOFENCE
    near = _deriver(47.0, 0.0, 10.0)
    rep = near.evaluate(1.0, Signals(nav_t=1.0, pos_n=47.0, pos_e=0.0, alt_rel=10.0))
    assert rep.faults & Fault.GEOFENCE and not rep.fence_outside
    state, _ = evaluate_contracts(1.0, rep, None, ContractState(), P)
    assert state.supervision.mode is Action.RTB
    out = _deriver(80.0, 0.0, 10.0)
    rep = out.evaluate(1.0, Signals(nav_t=1.0, pos_n=80.0, pos_e=0.0, alt_rel=10.0))
    assert rep.faults & Fault.GEOFENCE and rep.fence_outside
    state, _ = evaluate_contracts(1.0, rep, None, ContractState(), P)
    assert state.supervision.mode is Action.LAND
    nan = _deriver(math.nan, 0.0, 10.0)  # an unusable solution is no proof of being inside
    assert nan.latched & Fault.GEOFENCE


def test_a_vehicle_driven_towards_the_edge_is_returned_before_it_crosses() -> None:
    rig = Rig(fence=Geofence.square(40.0)).fly()
    rig.v.reposition(60.0, 0.0, 10.0)  # past the edge: a command that did not pass the gateway's filter
    rig.run(25.0)
    det = next(d for d in rig.fmu.detections if d.fault == "GEOFENCE")
    assert "RTB" in det.actions and det.enforced_s is not None
    assert rig.fmu.contracts.causes["RTB"].startswith("GEOFENCE")
    st = rig.v.state
    assert st.mode in (FlightMode.AUTO_RTL, FlightMode.AUTO_LAND)
    assert max(abs(st.pos_ned[0]), abs(st.pos_ned[1])) < 40.0  # came back inside
    rig.close()


def test_no_fence_configured_no_containment() -> None:
    rig = Rig().fly()
    rig.v.reposition(60.0, 0.0, 10.0)
    rig.run(10.0)
    assert rig.fmu.detections == []
    rig.close()
