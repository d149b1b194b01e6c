"""FHA F5 in the SCM (issue 13): it bids, returns and reports on the state of charge its FMU attests, never on the gauge.

A real JSBSim vehicle, SmiNode, SafetyMonitor and ScmPort on one SMI (fmu_rig), and a SwarmCoordinator
reading that port: the pack is at 30 % when the gauge sticks at 38 % (soc_wrong). That is within
SOC_DIFF_MAX, so the FMU raises nothing and imposes nothing; its attestation carries the lower of the
gauge and its own estimate (the charge drawn since the first report), and the agent's bids go only as
far as that charge carries it. The FSM's return (`Flight`: the companion flying the vehicle through the FMU's
gateway and the autopilot) and the battery its SWARM_AGENT_STATE carries take the same attested charge.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from fmu_rig import ATTEST_KEY, Rig

from companion.auction import bids_for
from companion.config import SwarmConfig
from companion.dialect import load_dialect
from companion.fsm import FsmParams
from companion.health import NOMINAL_HEALTH
from companion.mesh import LockstepMesh
from companion.mission import SEARCH, MissionSpec
from companion.scm import SwarmCoordinator
from fmu_gateway.gateway import LockFilterGateway
from sim_bridge.autopilot import Autopilot
from sitl_core.links import memory_pair
from sitl_core.mav import MavEndpoint
from swarm_proto.faults import FaultKind
from swarm_proto.supervision import Action

EPOCH_UNIX = 1.8e9  # fmu_rig's FMU clock
# One 20 x 100 m sector 20 m north of home: ~25 m to its entry plus ~200 m of sweep is ~7 % of the pack.
AREA = ((20.0, -10.0), (20.0, 10.0), (120.0, 10.0), (120.0, -10.0))


def _coordinator(rig: Rig) -> SwarmCoordinator:
    dialect = load_dialect()
    mesh = LockstepMesh(np.random.default_rng(1), lambda: rig.t)
    ep = MavEndpoint(mesh.attach(0), 1, 191, dialect=dialect, key=os.urandom(32), clock=lambda: EPOCH_UNIX + rig.t)
    cfg = SwarmConfig(agents=(0,), mission=MissionSpec(AREA, 1, footprint_m=10.0), origin=(47.397742, 8.545594, 488.0),
                      homes={0: (0.0, 0.0)})
    return SwarmCoordinator(0, cfg, ep, None, smi=rig.scm, fmu_keys={0: ATTEST_KEY.public_key()},
                            epoch_unix=EPOCH_UNIX)


def _bid_tasks(c: SwarmCoordinator) -> set[int]:
    return {t for ch in c.market._mine for t, _ in ch.costs}


def test_bids_follow_the_attested_charge_not_a_gauge_stuck_above_it() -> None:
    rig = Rig()
    rig.v.battery.soc = 0.30  # the pack as it is when the FMU first hears the gauge
    rig.fly()
    rig.v.inject_fault(FaultKind.SOC_WRONG, 0, 0.38)  # F5: the gauge sticks at 38 % while the pack depletes
    rig.run(0.5)
    c = _coordinator(rig)
    rig.scm_alive = False  # from here the coordinator steps the port (and sends the heartbeat) itself
    for k in range(int(round(3.0 / rig.v.dt))):
        rig.tick()
        if k % 5 == 0:  # 50 Hz, config.rate_hz
            c.step(rig.t)
    gauge = rig.v.battery.soc_reported * 100.0
    att = rig.scm.attestation
    assert att is not None and gauge > 37.0
    assert abs(att.soc_pct - rig.v.battery.soc * 100.0) <= 1.0  # the FMU's own estimate, near the truth
    assert c.attested_soc(rig.t) == att.soc_pct
    # the FMU cannot act on it (8 % is within SOC_DIFF_MAX) and the agent is healthy
    assert "SOC_MISMATCH" not in {d.fault for d in rig.fmu.detections}
    assert rig.fmu.supervision.mode is Action.NONE and c.health == NOMINAL_HEALTH
    sector = next(t for t, task in c.mission.tasks.items() if task.kind == SEARCH)
    # the gauge's charge would have carried the sector, the attested one does not: no bid on it
    on_gauge = bids_for(0, c.epoch, c.mission.tasks, (0.0, 0.0), NOMINAL_HEALTH, 0, c.market.params,
                        soc_pct=gauge, soc_required=True, soc_reserve_pct=100.0 * c.config.fsm.bat_crit_thr)
    assert sector in {t for ch in on_gauge for t, _ in ch.costs}
    assert c.epoch > 0 and sector not in _bid_tasks(c) and sector not in c.bundle
    rig.close()


def test_without_an_attestation_the_agent_takes_no_work() -> None:
    rig = Rig()
    rig.fmu._attest_key = None  # an FMU that signs nothing (python -m fmu_gateway without --attest-key)
    rig.fly()
    c = _coordinator(rig)
    rig.scm_alive = False
    for k in range(int(round(3.0 / rig.v.dt))):
        rig.tick()
        if k % 5 == 0:
            c.step(rig.t)
    assert rig.scm.health is not None and c.attested_soc(rig.t) is None
    assert c.epoch > 0 and _bid_tasks(c) == set() and c.bundle == ()  # fail closed: opened, bid nothing
    rig.close()


# ---------------------------------------------------------------------------------- the FSM's return (F5)
class Flight:
    """The rig plus the vehicle's MAVLink side, as in a run (swarm_sitl.world): the companion flies the JSBSim
    vehicle through the FMU's LockFilterGateway to the PX4-style autopilot, one signing key per hop, and a
    listener on the mesh decodes what a peer hears of it (SWARM_AGENT_STATE)."""

    def __init__(self, area: tuple[tuple[float, float], ...], soc: float) -> None:
        rig = self.rig = Rig()
        rig.v.battery.soc = soc  # the pack as it is when the FMU first hears the gauge (before the autopilot reads it)
        clock = lambda: EPOCH_UNIX + rig.t  # noqa: E731 - the FMU's clock
        scm_end, gw_up = memory_pair()
        gw_down, ap_end = memory_pair()
        link_scm, link_ap = os.urandom(32), os.urandom(32)
        self.autopilot = Autopilot(rig.v, 1, [MavEndpoint(ap_end, 1, 1, key=link_ap, clock=clock)], profiles=["fmu"],
                                   epoch_unix=EPOCH_UNIX)
        self.gateway = LockFilterGateway(0, gw_up, gw_down, rig.fmu, params=rig.params, key=link_scm, ap_key=link_ap,
                                         clock=clock)
        dialect = load_dialect()
        mesh = LockstepMesh(np.random.default_rng(1), lambda: rig.t)
        swarm_key = os.urandom(32)
        cfg = SwarmConfig(agents=(0,), mission=MissionSpec(area, 1, footprint_m=10.0, altitude_m=10.0),
                          origin=(47.397742, 8.545594, 488.0),
                          homes={0: (0.0, 0.0)}, fsm=FsmParams(search_alt_m=10.0, rtb_base_alt_m=15.0))
        self.events: list[dict[str, Any]] = []
        self.scm = SwarmCoordinator(
            0, cfg, MavEndpoint(mesh.attach(0), 1, 191, dialect=dialect, key=swarm_key, clock=clock),
            MavEndpoint(scm_end, 1, 191, key=link_scm, clock=clock), smi=rig.scm, on_event=self.events.append,
            fmu_keys={0: ATTEST_KEY.public_key()}, epoch_unix=EPOCH_UNIX)
        self.peer = MavEndpoint(mesh.attach(1), 2, 191, dialect=dialect, key=swarm_key, clock=clock)
        self.heard: list[tuple[float, int]] = []  # (t, battery %) of every SWARM_AGENT_STATE the peer hears
        rig.scm_alive = False  # the coordinator steps the port (and sends the heartbeat) itself

    def run(self, seconds: float, until: Callable[[], bool] = lambda: False) -> None:
        rig, v = self.rig, self.rig.v
        for k in range(int(round(seconds / v.dt))):
            rig.tick()
            if k % 5 == 0:  # 50 Hz: the world's LINK_HZ and config.rate_hz
                self.gateway.poll(rig.t)
                self.autopilot.poll(rig.t)
                self.scm.step(rig.t)
                self.heard += [(rig.t, int(m.battery)) for m in self.peer.recv()
                               if m.get_type() == "SWARM_AGENT_STATE" and m.agent_id == 0]
                if until():
                    return

    def returned(self) -> dict[str, Any] | None:
        return next((e for e in self.events if e["event"] == "fsm" and e["state"] == "RETURN"), None)


def test_the_fsm_returns_on_the_attested_charge_before_a_gauge_stuck_above_the_threshold() -> None:
    """F5 on a real flight: the pack at 28 %, the gauge stuck at 30 % from 0.1 s, above BAT_CRIT_THR (25 %) and
    within SOC_DIFF_MAX of the FMU's count (no SOC_MISMATCH for another ~5 % of the pack). The companion takes
    off, flies and turns home when the *attested* charge reaches 25 %: on the gauge it would not have (30 %
    > 25 %, for as long as the gauge sticks) and the FMU has imposed nothing yet. The peer hears the attested
    charge in every SWARM_AGENT_STATE, never the gauge's 30 %. (On the gauge, before issue 13, the companion
    flew on until the FMU imposed RTB on SOC_MISMATCH: at 66.1 s instead of 20.8 s.)"""
    f = Flight(((15.0, -5.0), (15.0, 5.0), (45.0, 5.0), (45.0, -5.0)), 0.28)  # one 30 m lane: ~1.5 % of the pack
    f.run(0.1)  # the FMU hears the gauge's 28 % (its count starts there) ...
    assert f.rig.fmu.health.soc_estimate == pytest.approx(28.0, abs=0.01)
    f.rig.v.inject_fault(FaultKind.SOC_WRONG, 0, 0.30)  # ... then the gauge sticks at 30 %
    f.run(90.0, until=lambda: f.returned() is not None)
    ret = f.returned()
    assert ret is not None and ret["reason"] == "battery 25%: RTB possible", ret
    assert ret["previous"] == "EXECUTE_CONTINGENCY" and f.rig.t > 10.0  # after the climb, in flight
    flown = {e["state"] for e in f.events if e["event"] == "fsm"}
    assert {"TAKEOFF", "TRANSIT"} <= flown
    # on the gauge the FSM would still fly on: the companion hears 30 % (SYS_STATUS), above BAT_CRIT_THR
    assert f.scm.telemetry.battery == pytest.approx(0.30) and f.scm.config.fsm.bat_crit_thr < 0.30
    assert f.rig.v.battery.soc_reported == pytest.approx(0.30)
    # the FMU has not acted (the return is the SCM's own, earlier than the FMU's SOC_MISMATCH RTB) ...
    assert "SOC_MISMATCH" not in {d.fault for d in f.rig.fmu.detections}
    assert f.rig.fmu.supervision.mode is Action.NONE and f.scm.imposed is None
    # ... and the attested charge is the FMU's own count, near the truth
    assert f.scm.attested_soc(f.rig.t) == 25.0 and abs(f.rig.v.battery.soc * 100.0 - 25.0) <= 1.0
    # what the peer hears: the attested charge, never the gauge
    assert f.heard and {b for _, b in f.heard} <= set(range(25, 29)) and f.heard[-1][1] == 25
    f.rig.close()


def test_without_an_attestation_the_return_falls_back_on_the_gauge_past_the_grace() -> None:
    """An FMU that signs nothing: no new work (fail closed) and, past SOC_GRACE_S, the return decided on the
    lower of what the SCM knows, here the gauge alone; the peer hears that charge."""
    f = Flight(((15.0, -5.0), (15.0, 5.0), (45.0, 5.0), (45.0, -5.0)), 0.27)
    f.rig.fmu._attest_key = None
    f.run(90.0, until=lambda: f.returned() is not None)
    ret = f.returned()
    assert ret is not None and ret["reason"] == "battery 25%: RTB possible", ret
    assert f.scm.attested_soc(f.rig.t) is None and f.scm.bundle == ()  # flew as a reserve: no work taken
    assert f.scm.telemetry.battery == pytest.approx(0.25) and f.heard[-1][1] == 25
    f.rig.close()
