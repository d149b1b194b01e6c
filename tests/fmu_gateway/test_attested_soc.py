"""FHA F5 in the market (issue 13): the SCM bids on the state of charge its FMU attests, never on the gauge.

A real JSBSim vehicle, SmiNode, SafetyMonitor and ScmPort on one SMI (fmu_rig), and a SwarmCoordinator
reading that port: the pack is at 30 % when the gauge sticks at 38 % (soc_wrong). That is within
SOC_DIFF_MAX, so the FMU raises nothing and imposes nothing; its attestation carries the lower of the
gauge and its own estimate (the charge drawn since the first report), and the agent's bids go only as
far as that charge carries it.
"""

from __future__ import annotations

import os

import numpy as np
from fmu_rig import ATTEST_KEY, Rig

from companion.auction import bids_for
from companion.config import SwarmConfig
from companion.dialect import load_dialect
from companion.health import NOMINAL_HEALTH
from companion.mesh import LockstepMesh
from companion.mission import SEARCH, MissionSpec
from companion.scm import SwarmCoordinator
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
                        soc_pct=gauge, soc_required=True)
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
