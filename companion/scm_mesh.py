"""The SwarmCoordinator's mesh side: the swarm dialect in and out, with the claim checks.

In: every SWARM_* frame, its identity signature checked (companion.claims), its content checked against
its sender (companion.wire), health claims taken only as far as the sender's FMU attestation goes, bids
only as far as the charge and the position it attested go (`_charge_checked`); the roster (heard, lost, rejoined). Out: own state, coverage and claims, signed with the agent's identity
key, and the FMU's attestation relayed unchanged.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

from companion import wire
from companion.auction import AwardChunk, BidChunk, PeerView, over_charge, position_off, position_tolerance_m
from companion.claims import (
    SIGNED_CLAIMS,
    attestation_from_msg,
    attestation_msg,
    attested_position,
    effective_health,
)
from companion.config import SwarmConfig
from companion.health import Health
from companion.scm_base import Peer, ScmBase
from swarm_proto.geo import ne_to_latlon


class ScmMesh(ScmBase):
    """Mesh input (roster, claims, attestations) and output (state, coverage, signed claims)."""

    # ------------------------------------------------------------------ input
    def _mesh_hb_age(self, now: float) -> float | None:
        heard = [p.last_heard for p in self.peers.values()]
        return now - max(heard) if heard else None

    def _read_mesh(self, now: float) -> list[BidChunk | AwardChunk | PeerView]:
        inbox: list[BidChunk | AwardChunk | PeerView] = []
        sysid_of = SwarmConfig.mesh_sysid
        for m in self.mesh.recv():
            kind = m.get_type()
            if not kind.startswith("SWARM_"):
                continue
            if kind == "SWARM_HEALTH_ATTESTATION":
                self._on_attestation(now, m)
                continue
            if self.claims is not None and kind in SIGNED_CLAIMS:
                reason = self.claims.check(m)
                if reason:
                    self.stats.rejected_identity += 1
                    self._emit("rejection", link="mesh", reason=reason, msgid=m.get_msgId(),
                               claimed=int(m.agent_id), src=[m.get_srcSystem(), m.get_srcComponent()])
                    continue
            try:
                a = int(m.agent_id)
                if sysid_of(a) != m.get_srcSystem() or a == self.agent_id:
                    raise wire.WireError(f"agent {a} from sysid {m.get_srcSystem()}")
                if kind == "SWARM_AGENT_STATE":
                    self._on_state(now, m)
                    if not self.out_of_market(a):
                        inbox.append(wire.peer_view(m))
                elif kind == "SWARM_BID":
                    b = wire.decode_bid(m, sysid_of)
                    eff = self._peer_health(now, a, b.health)
                    self.stats.attested_overrides += eff != b.health
                    self._heard(now, a, health=eff)
                    used = None if self.out_of_market(a) else self._charge_checked(now, b)
                    if used is not None:
                        inbox.append(used)
                elif kind == "SWARM_AWARD":
                    award = wire.decode_award(m, sysid_of)
                    if not self.out_of_market(a):
                        inbox.append(award)
                    self._heard(now, a)
                elif kind == "SWARM_COVERAGE":
                    self.coverage.merge(int(m.offset), m.bitmap)
                    self._heard(now, a)
                elif kind == "SWARM_TARGET_REPORT":
                    self._heard(now, a)
                    if int(m.target_id) not in self.targets_found:
                        self.targets_found[int(m.target_id)] = (now, a)
            except (wire.WireError, ValueError) as exc:
                self.stats.inconsistent += 1
                self._emit("rejection", link="mesh", reason="inconsistent", detail=str(exc)[:80])
        return inbox

    def _heard(self, now: float, agent: int, health: Health | None = None) -> Peer:
        p = self.peers.get(agent)
        if p is None:
            p = self.peers[agent] = Peer(agent, now, health_t=now)
            self._emit("agent_heard", peer=agent)
        if p.lost:
            p.lost = False
            self._emit("agent_rejoined", peer=agent)
        p.last_heard = now
        if health is not None and health != p.health:
            p.health, p.health_t = health, now
            self._emit("health_seen", peer=agent, health=health.names())
        return p

    def _peer_health(self, now: float, agent: int, claimed: Health) -> Health:
        if self.attested is None:
            return claimed
        eff = effective_health(claimed, self.attested.current(agent, self._epoch_unix + now))
        if eff != claimed and agent not in self.distrusted:
            # A lie, or an attestation withheld or lost: the peer leaves the market (see _run_market), which
            # reopens without it, as for a lost agent.
            self.distrusted.add(agent)
            self._emit("claim_contradicted", peer=agent, claimed=claimed.names(), attested=eff.names())
        elif eff == claimed and agent in self.distrusted:
            self.distrusted.discard(agent)
            self._emit("claim_consistent", peer=agent, health=eff.names())
        return eff

    def out_of_market(self, agent: int) -> bool:
        """A peer whose claims contradict its FMU (health: until they agree again; a bid over its attested
        charge: for good): its bids are neither used nor waited for, its epochs and views cannot make us churn."""
        return agent in self.distrusted or agent in self.overbid

    def _charge_checked(self, now: float, b: BidChunk) -> BidChunk | None:
        """Peer b.agent's bid chunk as the market may use it (FHA F5 at the receiver, companion.auction's
        "Charge"): judged once per (agent, epoch, chunk) on the charge it names, if its FMU attested it
        (companion.claims.AttestedCharges), with companion.auction.over_charge. A task over an attested
        charge (or a charge its FMU did not attest): the bidder is out of the market for good
        (`overbid`), the chunk unused. Without an attested charge (none named, stale, never heard) only the
        tasks it holds are used (its own rule); a charge not heard yet is waited for up to the book's
        max age. The position too (companion.auction "Position"): with an attested charge, the attestation must
        carry a position (else only the tasks it holds: "no_position"), and the bid's must be within
        `position_tolerance_m` of it (else "position_off": out of the market for good, as an over-charge);
        the charge is then charged from the attested position. Counted (`rejected_charge`, `rejected_position`)
        with an event `bid_refused` saying why."""
        if self.charges is None or b.agent not in self.charges.keys or not b.costs:
            return b  # no FMU known for it (coordination-only rigs) or nothing bid
        key = (b.agent, b.epoch, b.chunk)
        if key in self._charge_judged:
            return self._charge_judged[key]
        now_unix = self._epoch_unix + now
        soc, why = self.charges.judge(b.agent, b.att_seq, b.att_soc, now_unix)
        if why == "pending":
            since = self._charge_pending.setdefault(key, now)  # per chunk: a new seq each copy waits no longer
            if now - since <= self.charges.max_age_s:
                return None  # its re-broadcast comes back once the attestation is here
            why = "unattested"
        where, place = None, {}
        if why == "":  # the charge is attested: so must the position be, and the bid's within reach of it
            att = self.charges.named(b.agent, b.att_seq)
            where = None if att is None else attested_position(att, self.config.homes.get(b.agent))
            age = now_unix - att.unix if att is not None else math.nan
            if where is None:
                soc, why = None, "no_position"  # as without an attested charge: only what it holds
            elif position_off(b.pos, where, age):
                why = "position_off"
                place = {"off_m": round(math.dist(b.pos, where), 2), "tol_m": round(position_tolerance_m(age), 2)}
        held = self.market.assignment.winners() if self.market.assignment is not None else None
        over = over_charge(self.market.params, self.mission.tasks, b, soc, 100.0 * self.config.fsm.bat_crit_thr, held,
                           where)
        used: BidChunk | None = b
        if why in ("not_attested", "position_off") or (over and soc is not None):
            used = None
            self.overbid.add(b.agent)  # the market re-opens without it, as for a lost agent
        elif over:
            used = replace(b, costs=tuple((t, c) for t, c in b.costs if t not in over))
        if used is not b:
            if why == "position_off":
                self.stats.rejected_position += 1
            else:
                self.stats.rejected_charge += 1
            self._emit("bid_refused", peer=b.agent, epoch=b.epoch, chunk=b.chunk, reason=why or "over_charge",
                       att_seq=b.att_seq, soc=b.att_soc, tasks=list(over) if why != "position_off" else
                       [t for t, _ in b.costs], out_of_market=used is None, pos=[round(v, 2) for v in b.pos], **place)
        if len(self._charge_judged) > 1024:
            self._charge_judged = {k: v for k, v in self._charge_judged.items() if k[1] >= self.market.epoch}
            self._charge_pending = {k: v for k, v in self._charge_pending.items() if k[1] >= self.market.epoch}
        self._charge_judged[key] = used
        return used

    def _on_attestation(self, now: float, m: Any) -> None:
        if self.attested is None:
            return
        try:
            att = attestation_from_msg(m)
        except (TypeError, ValueError):
            att = None
        reason = "malformed" if att is None else self.attested.offer(att, self._epoch_unix + now)
        if att is not None and reason in ("", "old") and self.charges is not None:
            self.charges.offer(att)  # the charges its bids may name
        if reason and reason != "old":
            self.stats.rejected_attestation += 1
            self._emit("rejection", link="mesh", reason=f"attestation_{reason}", claimed=int(m.agent),
                       src=[m.get_srcSystem(), m.get_srcComponent()])

    def _relay_attestation(self, now: float, fresh_only: bool) -> None:
        """Put our FMU's attestation on the mesh unchanged: at once when it is new, and with each state."""
        att = getattr(self.smi, "attestation", None)
        if att is None or (fresh_only and att is self._relayed):
            return
        self._relayed = att
        if self.attested is not None:
            self.attested.offer(att, self._epoch_unix + now)  # our own, as the peers will judge it
        self.mesh.send(attestation_msg(self.mesh.mav, att))
        self.stats.attestations_relayed += 1

    def _on_state(self, now: float, m: Any) -> None:
        claimed = wire.state_health(m)
        eff = self._peer_health(now, int(m.agent_id), claimed)
        self.stats.attested_overrides += eff != claimed
        p = self._heard(now, int(m.agent_id), health=eff)
        p.pos = (float(m.x), float(m.y), float(m.z))
        p.vel = (float(m.vx), float(m.vy), float(m.vz))
        p.state = int(m.fsm_state)

    def _update_roster(self, now: float) -> None:
        for p in self.peers.values():
            if not p.lost and now - p.last_heard > self.config.agent_timeout_s:
                p.lost = True
                self._emit("agent_lost", peer=p.agent, last_heard=round(p.last_heard, 4))

    # ------------------------------------------------------------------ output
    def _send_claim(self, msg: Any) -> None:
        self.mesh.send(self.signer.sign(msg) if self.signer is not None else msg)

    def _send_coverage_chunk(self, k: int) -> None:
        off, bits = self.coverage.chunk(k)
        self._send_claim(self.mesh.mav.swarm_coverage_encode(off, self.mission.cells_total, self.agent_id, bits))
        self.stats.coverage_frames += 1

    def _send_state(self, now: float) -> None:
        tm = self.telemetry
        pos = self._position()
        task = next(iter(self.bundle), wire.NO_TASK)
        lat, lon = tm.geo if tm.geo is not None else (self._origin.lat_deg, self._origin.lon_deg)
        if self.report_offset != (0.0, 0.0):  # lying_position: the position it reports is not where it is
            on, oe = self.report_offset
            pos = (pos[0] + on, pos[1] + oe, pos[2])
            lat, lon = ne_to_latlon(lat, lon, on, oe)
        charge, _ = self.charge(now)  # what its FSM decides on: the attested SoC, not the gauge (FHA F5)
        batt = -1 if charge is None or not 0.0 <= charge <= 1.0 else int(round(100 * charge))
        h = self.health
        self._relay_attestation(now, fresh_only=False)
        self._send_claim(self.mesh.mav.swarm_agent_state_encode(
            int(now * 1000) & 0xFFFFFFFF, self.market.epoch, self.market.digest, self.market.cleared_epoch,
            int(lat * 1e7), int(lon * 1e7), pos[0], pos[1], -pos[2], tm.vel[0], tm.vel[1], tm.vel[2],
            task, self.health_seq, min(self.coverage.count, 65535), self.agent_id,
            int(h.nav), int(h.prop), int(h.comm), int(self.fsm.state), int(self.role), batt,
        ))
        self._next["state"] = now + 1.0 / self.config.state_rate_hz
