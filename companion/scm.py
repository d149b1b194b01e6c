"""The Swarm Coordination Module of one agent: mesh, market, mission FSM, setpoints through the FMU.

    scm = SwarmCoordinator(agent_id, config, mesh=MavEndpoint(...swarm key, dialect=load_dialect()),
                           fmu=MavEndpoint(...agent link key), smi=ScmPort(...) or None,
                           health_fn=None, on_event=callback, rng=np.random.default_rng(seed))
    every 1/config.rate_hz:  scm.step(now)

Per step: read own telemetry from the FMU link (HEARTBEAT, GLOBAL_POSITION_INT, LOCAL_POSITION_NED,
HOME_POSITION, SYS_STATUS, EXTENDED_SYS_STATE, COMMAND_ACK, STATUSTEXT), the health vector from the SMI
(`ScmPort.step`, which also sends the SCM heartbeat the FMU watches) or from `health_fn(now)`, the mesh
(peers' states, bids, awards, coverage, targets); update the roster; run the market and the FSM; send
commands and the setpoint stream to the autopilot (its sysid, through the FMU gateway), and the mesh
traffic. The decision logic lives in the pure modules (auction, fsm, mission); this class only moves
data between them and the links, in layers of one responsibility each: `scm_base` (state, public view),
`scm_mesh` (mesh in and out, claims), `scm_tasking` (auction glue, search), `scm_vehicle` (FMU link:
telemetry, commands, setpoints), `scm_health` (health vector, supervision, FSM), and here the step.

Swarm frame: local metres (north, east) from `config.origin`; altitudes are metres above home (the
vehicle's relative altitude), positive up.
"""

from __future__ import annotations

from collections.abc import Iterable

from companion.scm_health import ScmHealth
from companion.scm_vehicle import MAV_AUTOPILOT_INVALID, MAV_TYPE_ONBOARD_CONTROLLER


class SwarmCoordinator(ScmHealth):
    """One agent's Swarm Coordination Module: `step(now)` at config.rate_hz (see the module doc)."""

    # ------------------------------------------------------------------ the step
    def step(self, now: float) -> None:
        self._now = now
        if self._t0 is None:
            self._t0 = now
        self._read_fmu(now)
        self._read_health(now)
        self._relay_attestation(now, fresh_only=True)
        inbox = self._read_mesh(now)
        self._update_roster(now)
        if not self.started and now >= self.config.start_s:
            self.started = True
        self._run_market(now, inbox)
        self._run_fsm(now)
        self._mark_and_detect(now)
        self._periodic(now)

    def _periodic(self, now: float) -> None:
        if now >= self._next["state"]:
            self._send_state(now)
        if now >= self._next["coverage"]:
            self._next["coverage"] = now + self.config.coverage_period_s
            if self.coverage.count:
                for k in range(self.coverage.n_chunks()):
                    self._send_coverage_chunk(k)
        if self.fmu is not None and now >= self._next["hb"]:
            self._next["hb"] = now + 1.0
            self.fmu.send(self.fmu.mav.heartbeat_encode(MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0, 4))


# ---------------------------------------------------------------------- swarm-level checks
def swarm_agreed(coords: Iterable[SwarmCoordinator], live: Iterable[int] | None = None) -> bool:
    """True when every live agent holds the same cleared assignment (same epoch and digest)."""
    cs = [c for c in coords if live is None or c.agent_id in set(live)]
    views = {(c.cleared_epoch, c.digest) for c in cs}
    return len(views) == 1 and next(iter(views))[1] != 0



def coverage_audit(coords: Iterable[SwarmCoordinator], live: Iterable[int] | None = None) -> dict[str, int]:
    """Cells searched (by anyone), searched twice (duplicated) and neither searched nor assigned to a
    live agent (orphaned). `live` = agents still able to work (default: all given)."""
    cs = list(coords)
    if not cs:
        return {"cells_total": 0, "cells_searched": 0, "orphaned": 0, "duplicated": 0}
    mission = cs[0].mission
    count: dict[int, int] = {}
    for c in cs:
        for cell in c.searched_by_me:
            count[cell] = count.get(cell, 0) + 1
    live_set = set(live) if live is not None else {c.agent_id for c in cs}
    assigned: set[int] = set()
    for c in cs:
        if c.agent_id in live_set:
            for t in c.bundle:
                assigned.update(mission.tasks[t].cells)
    orphaned = sum(1 for cell in range(mission.cells_total) if cell not in count and cell not in assigned)
    return {"cells_total": mission.cells_total, "cells_searched": len(count), "orphaned": orphaned,
            "duplicated": sum(1 for v in count.values() if v > 1)}

