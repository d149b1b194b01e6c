"""The SwarmCoordinator's health and FSM glue: the FMU's health vector and supervision in, the mission FSM run.

Health comes from the SMI (`ScmPort.step`, which also sends the SCM heartbeat the FMU watches) or from a
`health_fn`; a change re-opens the market and is propagated at once. FMU supervision (HOLD/RTB/LAND) is
followed, never fought. The FSM (companion.fsm, pure) gets one FsmInput per step; its transitions,
commands and setpoints go to the market, the vehicle link and the mesh.
"""

from __future__ import annotations

from typing import Any

from companion.fsm import FsmInput, State
from companion.fsm import step as fsm_step
from companion.health import as_health
from companion.scm_tasking import ScmTasking
from companion.scm_vehicle import ScmVehicle


class ScmHealth(ScmTasking, ScmVehicle):
    """Health vector and FMU supervision in; the mission FSM stepped and its outputs dispatched."""

    # ------------------------------------------------------------------ health
    def _read_health(self, now: float) -> None:
        raw: Any = None
        if self.smi is not None:
            age = self._mesh_hb_age(now)
            self.smi.step(now, state=int(self.fsm.state), mesh_hb_age=age)
            raw = getattr(self.smi, "health", None)
            self._read_supervision(now, getattr(self.smi, "supervision", None))
        elif self.health_fn is not None:
            raw = self.health_fn(now)
        if raw is None:
            return
        if raw is self._health_raw:  # the SMI port replaces its (frozen) vector on every FMU_HEALTH frame
            h = self._health_conv
        else:
            h = as_health(raw)
            params = getattr(type(raw), "__dataclass_params__", None)
            if params is not None and params.frozen:  # only an immutable input may be remembered by identity
                self._health_raw, self._health_conv = raw, h
        self.health_known = True
        if h != self.health:
            old, self.health = self.health, h
            self.health_seq = (self.health_seq + 1) % 65536
            self._emit("health_change", health=h.names(), previous=old.names())
            self.market.trigger(f"health {'/'.join(h.names())}")
            self._send_state(now)  # propagate at once, not at the next heartbeat tick

    def _read_supervision(self, now: float, sup: Any) -> None:
        mode = getattr(getattr(sup, "mode", None), "name", None)
        imposed = mode if mode in ("HOLD", "RTB", "LAND") else None
        if imposed != self.imposed:
            self._emit("fmu_supervision", imposed=imposed, previous=self.imposed)
            if imposed in ("RTB", "LAND") or self.imposed in ("RTB", "LAND"):
                self.market.trigger(f"FMU imposes {imposed}")  # we can no longer fly tasks: re-auction
            self.imposed = imposed

    # ------------------------------------------------------------------ FSM
    def _retasked(self, now: float, sp: tuple[float, float, float]) -> tuple[float, float, float]:
        """The newest operator re-tasking of this agent that is due ([[retasks]]) replaces the task's setpoint."""
        due = [r for r in self.config.retasks if r[0] == self.agent_id and r[1] <= now]
        if not due:
            return sp
        _, t_s, n, e, alt = due[-1]
        if t_s != self._retask_t:
            self._retask_t = t_s
            self._emit("retask", to=[n, e], alt_m=alt)
        return (n, e, alt)

    def _run_fsm(self, now: float) -> None:
        tm = self.telemetry
        role = self.role
        pos = self._position()
        landed = tm.landed_state == 1 if tm.landed_state is not None else (not tm.armed and pos[2] < 0.5)
        charge, unknown = self.charge(now)  # the attested SoC (FHA F5), never the gauge alone
        inp = FsmInput(
            now=now, health=self.health, pos=pos, home=self._home(), armed=tm.armed, landed=landed, mode=tm.mode,
            battery=charge, battery_unknown=unknown,
            start=self.started and self.health_known and self.market.cleared_epoch > 0,
            role=role, goal=self._goal(role), mission_complete=self.coverage.complete(),
            cleared_epoch=self.market.cleared_epoch, streaming_since=self._streaming_since, imposed=self.imposed,
        )
        out = fsm_step(self.fsm, inp, self.config.fsm)
        self.fsm = out.state
        if out.setpoint is not None and self.fsm.state in (State.TRANSIT, State.SEARCH, State.RELAY):
            out.setpoint = self._retasked(now, out.setpoint)
        leaving = (State.RETURN, State.LAND, State.EMERGENCY_LAND, State.LANDED)
        for old, new, why in out.transitions:
            self._emit("fsm", previous=old.name, state=new.name, reason=why)
            if new in leaving and old not in leaving and self.bundle and not self.coverage.complete():
                self.market.trigger(f"leaving the mission ({why})")  # its tasks go to the others
        for cmd in out.commands:
            self._command(cmd, out.takeoff_alt)
        if out.setpoint is None:
            self._streaming_since = None
        else:
            if self._streaming_since is None:
                self._streaming_since = now
            if self.config.odcas.reactive and self.telemetry.pos is not None:
                self._setpoint_with_odcas(now, out.setpoint)
            elif now >= self._next["setpoint"]:
                self._next["setpoint"] = now + 1.0 / self.config.setpoint_rate_hz
                self._send_setpoint(now, self._strategic(now, out.setpoint))
        if self.fsm.state != self._last_fsm_state:
            self._last_fsm_state = self.fsm.state
            self._send_state(now)
