"""The SwarmCoordinator's tasking: the market-based auction's glue and the search itself.

When the market (companion.auction, pure) opens, joins or re-opens an epoch, and with what snapshot of
this agent (position, health, completed cells, sector entries, able to fly); what it sends goes out as
signed claims. The search: the goal of the current role, the cells this agent marks searched and the
targets its camera model detects.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import replace

from companion import wire
from companion.auction import AwardChunk, BidChunk, PeerView, Snapshot, charge_allows
from companion.fsm import Role, State
from companion.mission import RELAY, SEARCH, detect
from companion.scm_mesh import ScmMesh

SOC_REBID_RISE = 5.0  # % : an attested charge this much above the one bid on re-opens the market


class ScmTasking(ScmMesh):
    """The auction's triggers and traffic, the role's goal, cell marking and target detection."""

    # A lying (hostile) companion: what it does to its own bids' snapshot (fault kinds lying_charge,
    # lying_bid_position: swarm_sitl.companion_lie); None in every honest run.
    bid_lie: Callable[[Snapshot], Snapshot] | None = None

    # ------------------------------------------------------------------ market
    def _bundle_done_with_work_left(self) -> bool:
        if not (self.market.cleared and self.bundle and self.health.nominal) or self._done_epoch == self.market.epoch:
            return False
        if self.role != Role.NONE or self.coverage.complete():
            return False
        return any(not self.coverage.sector_done(self.mission, t) for t in self.mission.search_task_ids())

    def _run_market(self, now: float, inbox: list[BidChunk | AwardChunk | PeerView]) -> None:
        if not self.started or not self.health_known:
            return
        if not self._first_trigger_done:
            everyone = set(self.config.agents) <= self.alive()
            charged = not self.soc_required or self._bid_soc(now) is not None  # bids need the charge
            if not (everyone and charged) and now - (self._t0 or 0.0) < self.config.roster_grace_s:
                return
            self._first_trigger_done = True
            if self.market.epoch == 0:
                self.market.trigger("mission start")
        soc = self._bid_soc(now) if self.soc_required else None

        def snap() -> Snapshot:  # built only when the market opens or joins an epoch
            pos = self._position()
            entries, work = self._resume()
            self._soc_bid = soc
            own = Snapshot((pos[0], pos[1]), self.health, self.coverage.completed_mask(self.mission),
                           entries, self._able(), soc, self.soc_required, work, self._soc_reserve_pct(),
                           self._charge_ref(now))
            return own if self.bid_lie is None else self.bid_lie(own)

        if self.soc_required:
            self._charge_triggers(soc)
        if self._bundle_done_with_work_left():
            # Our bundle is done while sectors remain: re-auction so that idle hands take them.
            self._done_epoch = self.market.epoch
            self.market.trigger("bundle done")
        # A peer whose claims contradict its FMU's attestation (ScmMesh.out_of_market) is out of the market:
        # its bids are not used (nor waited for), and its epochs and views cannot make us churn.
        out = self.market.step(now, self.alive() - self.distrusted - self.overbid, snap, inbox)
        for ev in self.market.events:
            name = str(ev.pop("event"))
            self._emit(name, **ev)
        self.market.events.clear()
        for msg in out:
            if isinstance(msg, BidChunk):
                self._send_claim(wire.encode_bid(self.mesh.mav, msg))
            else:
                self._send_claim(wire.encode_award(self.mesh.mav, msg))

    def _charge_triggers(self, soc: float | None) -> None:
        """Re-open the market when the attested charge changes what this agent may bid: it arrived after
        bids made without one, or the bundle it holds no longer fits in it (its work goes to others)."""
        if self.market.epoch == 0:
            return
        if soc is not None and (self._soc_bid is None or soc >= self._soc_bid + SOC_REBID_RISE):
            self.market.trigger("attested SoC")  # bids made without it, or on a charge since corrected up
            return
        if soc is None or self._soc_short_epoch == self.market.epoch or not self._able():
            return
        pos = self._position()
        entries, work = self._resume(self.bundle)
        p = self.market.params
        for t in self.bundle:
            task = self.mission.tasks[t]
            task = replace(task, entry=entries.get(t, task.entry), work_m=work.get(t, task.work_m))
            if not charge_allows(p, (pos[0], pos[1]), soc, task, self._soc_reserve_pct()):
                self._soc_short_epoch = self.market.epoch
                self.market.trigger(f"attested SoC {soc:.0f} % short for task {t}")
                return

    def _bid_soc(self, now: float) -> float | None:
        """The attested charge the bids go on: `attested_soc` when its attestation also carries the FMU's
        position (the peers judge a bid's position against it, and without one take only the tasks it held:
        companion.scm_mesh `no_position`), else None: no new work, as without an attested charge."""
        soc = self.attested_soc(now)
        return soc if soc is not None and self._charge_ref(now) is not None else None

    def _charge_ref(self, now: float) -> tuple[int, int] | None:
        """(health_seq, SoC %) of the attestation `attested_soc` takes the charge from, for the bids to name
        (the peers judge them on it); None without one, or one without the FMU's position."""
        soc = self.attested_soc(now)
        if soc is None:
            return None
        att = (self.attested.current(self.agent_id, self._epoch_unix + now) if self.attested is not None
               else getattr(self.smi, "attestation", None))
        return None if att is None or att.position is None else (int(att.seq), int(soc))

    def _soc_reserve_pct(self) -> float:
        """The bids' reserve: the charge at which the FSM turns home (BAT_CRIT_THR), one parameter for both."""
        return 100.0 * self.config.fsm.bat_crit_thr

    # ------------------------------------------------------------------ mission
    def _resume(self, tasks: Iterable[int] | None = None) -> tuple[dict[int, tuple[float, float]], dict[int, float]]:
        """Per search task with cells left (of `tasks`, default all): where its work resumes (the next
        unsearched cell) and the sweep left from there (its length pro rata of the cells left)."""
        entries, work = {}, {}
        for t in self.mission.search_task_ids() if tasks is None else tasks:
            task = self.mission.tasks[t]
            if task.kind != SEARCH:
                continue
            left = [c for c in task.cells if not self.coverage.bits[c]]
            if left:
                entries[t] = self.mission.grid.centres[left[0]]
                work[t] = task.work_m * len(left) / len(task.cells)
        return entries, work

    def _goal(self, role: Role) -> tuple[float, float] | None:
        if role == Role.RELAY:
            relay = next(t for t in self.bundle if self.mission.tasks[t].kind == RELAY)
            return self.mission.tasks[relay].entry
        if role == Role.SEARCH:
            c = self._next_cell()
            return self.mission.grid.centres[c] if c is not None else None
        return None

    def _mark_and_detect(self, now: float) -> None:
        if self.fsm.state != State.SEARCH or self.telemetry.pos is None:
            return
        n, e, alt = self.telemetry.pos
        if abs(alt - self.config.fsm.search_alt_m) > 2.0 * self.config.fsm.alt_tol_m:
            return
        mine = {c for t in self.bundle for c in self.mission.tasks[t].cells}
        c = self.mission.grid.index_at(n, e)
        near = c is not None and c in mine and math.dist((n, e), self.mission.grid.centres[c]) <= self._mark_r
        if near and c is not None and self.coverage.mark(c):
            self.searched_by_me[c] = now
            self._emit("cell_searched", cell=c)
            self._send_coverage_chunk(c // self.coverage.CHUNK_CELLS)
        if now >= self._next["camera"] and self.config.targets:
            self._next["camera"] = now + 1.0 / self.config.camera_hz
            reach = self.mission.grid.size * math.sqrt(0.5)  # footprint corner
            for t, p in detect((n, e), self.config.targets, set(self.targets_found), reach, self.rng):
                self.targets_found[t.target_id] = (now, self.agent_id)
                self._emit("target_found", target=t.target_id, p=round(p, 3), pos=[round(n, 2), round(e, 2)])
                self._send_claim(self.mesh.mav.swarm_target_report_encode(
                    int(now * 1000) & 0xFFFFFFFF, t.north, t.east, p, t.target_id, self.agent_id))
