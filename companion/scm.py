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
data between them and the links.

Swarm frame: local metres (north, east) from `config.origin`; altitudes are metres above home (the
vehicle's relative altitude), positive up.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from companion import wire
from companion.auction import AwardChunk, BidChunk, Market, PeerView, Snapshot
from companion.claims import (
    SIGNED_CLAIMS,
    ClaimSigner,
    ClaimVerifier,
    attestation_from_msg,
    attestation_msg,
    effective_health,
)
from companion.config import SwarmConfig
from companion.fsm import FsmInput, FsmState, Role, State
from companion.fsm import step as fsm_step
from companion.health import NOMINAL_HEALTH, Health, as_health
from companion.mission import RELAY, SEARCH, CoverageMap, Mission, build_mission, detect
from companion.odcas import Contact, ReactiveLayer
from companion.separation import deconflict
from fmu_gateway.attestation import AttestationBook
from swarm_proto.geo import GeoPoint, geo_to_ned
from swarm_proto.vehicle import FlightMode

Event = dict[str, Any]
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_NAV_LAND = 21
MAV_CMD_DO_SET_MODE = 176
MAV_MODE_BASE = 129  # custom mode enabled | safety armed, as MAVSDK sends it
POSITION_ONLY = 0x0DF8  # SET_POSITION_TARGET type_mask: ignore velocity, acceleration, yaw, yaw rate
VELOCITY_ONLY = 0x0DC7  # ignore position, acceleration, yaw, yaw rate (the reactive layer's setpoints)
MAV_FRAME_LOCAL_NED = 1
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8


@dataclass
class Telemetry:
    """Own vehicle as last reported through the FMU link."""

    heartbeat_t: float | None = None
    armed: bool = False
    mode: str | None = None
    pos: tuple[float, float, float] | None = None  # swarm frame n, e, altitude above home
    vel: tuple[float, float, float] = (0.0, 0.0, 0.0)
    geo: tuple[float, float] | None = None  # lat, lon
    home: tuple[float, float] | None = None  # swarm frame
    home_amsl: float | None = None
    battery: float | None = None
    landed_state: int | None = None
    acks: list[tuple[int, int]] = field(default_factory=list)


@dataclass
class Peer:
    agent: int
    last_heard: float
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)  # swarm frame, z down
    vel: tuple[float, float, float] = (0.0, 0.0, 0.0)
    health: Health = NOMINAL_HEALTH
    health_t: float = 0.0
    state: int = 0
    lost: bool = False


@dataclass
class ScmStats:
    inconsistent: int = 0  # signed frames whose content contradicts their sender (refused)
    rejected_identity: int = 0  # claims in agent j's name not signed by j's identity key
    rejected_attestation: int = 0  # health attestations that do not verify (or are old / from the future)
    attestations_relayed: int = 0
    attested_overrides: int = 0  # bids or states whose claimed health is better than the FMU attested
    commands_sent: int = 0
    commands_refused: int = 0  # COMMAND_ACK other than accepted / in progress
    setpoints_sent: int = 0
    coverage_frames: int = 0


class SwarmCoordinator:
    def __init__(
        self,
        agent_id: int,
        config: SwarmConfig,
        mesh: Any,
        fmu: Any | None = None,
        smi: Any | None = None,
        *,
        health_fn: Callable[[float], Any] | None = None,
        on_event: Callable[[Event], None] | None = None,
        rng: np.random.Generator | None = None,
        mission: Mission | None = None,
        identity: Ed25519PrivateKey | None = None,
        peer_ids: Mapping[int, Ed25519PublicKey] | None = None,
        fmu_keys: Mapping[int, Ed25519PublicKey] | None = None,
        epoch_unix: float = 0.0,
    ) -> None:
        """`identity`: this agent's own Ed25519 key (its claims are signed with it); `peer_ids`: every
        agent's identity public key (claims are taken only in the name of the key that signed them);
        `fmu_keys`: every agent's FMU public key (health is taken only from FMU attestations, see
        companion.claims). Runs always pass all three; without them (coordination-only unit rigs) those
        checks are off. `epoch_unix`: unix time at `now` = 0, to judge attestation age."""
        self.agent_id = agent_id
        self.config = config
        self.mesh = mesh
        self.fmu = fmu
        self.smi = smi
        self.health_fn = health_fn
        self.on_event = on_event
        self.rng = rng if rng is not None else np.random.default_rng(agent_id)
        self.mission = mission or build_mission(config.mission)
        self.market = Market(agent_id, self.mission.tasks, config.auction)
        self.coverage = CoverageMap(self.mission.cells_total)
        self.fsm = FsmState(agent_id=agent_id)
        self.telemetry = Telemetry()
        self.peers: dict[int, Peer] = {}
        self.health: Health = NOMINAL_HEALTH
        self.health_known = smi is None and health_fn is None
        self._health_raw: Any = None  # last frozen health input and its conversion (as_health per step)
        self._health_conv: Health = NOMINAL_HEALTH
        self._role_of: tuple[Any, CoverageMap, int, Role] | None = None  # (assignment, coverage, version, role)
        self.health_seq = 0
        self.imposed: str | None = None  # FMU supervision: None, "HOLD", "RTB", "LAND"
        self.searched_by_me: dict[int, float] = {}
        self.targets_found: dict[int, tuple[float, int]] = {}  # target id -> (t, finder)
        self.stats = ScmStats()
        self.started = False
        self._ap = config.ap_sysid(agent_id)
        self._next = {"state": -math.inf, "setpoint": -math.inf, "coverage": -math.inf, "camera": -math.inf,
                      "hb": -math.inf}
        self._streaming_since: float | None = None
        self._yielding: int | None = None
        self.odcas = ReactiveLayer(config.odcas)  # reactive OD&CAS: fed by the proximity sensor, never the mesh
        self._first_trigger_done = False
        self._done_epoch = -1
        self._last_fsm_state = self.fsm.state
        self._now = 0.0
        self._t0: float | None = None
        self._mark_r = config.mark_radius_m if config.mark_radius_m is not None else 0.5 * self.mission.grid.size
        self._origin = GeoPoint(*config.origin)
        dialect = getattr(mesh, "dialect", None)
        self.signer = ClaimSigner(dialect, identity) if identity is not None and dialect is not None else None
        self.claims = ClaimVerifier(peer_ids) if peer_ids is not None else None
        self.attested = AttestationBook(fmu_keys) if fmu_keys is not None else None
        self._epoch_unix = epoch_unix
        self._relayed: Any = None  # the last own attestation put on the mesh
        self.distrusted: set[int] = set()  # peers whose claimed health contradicts their FMU's attestation
        self._chain_reject()

    # ------------------------------------------------------------------ public view
    @property
    def state(self) -> State:
        return self.fsm.state

    @property
    def epoch(self) -> int:
        return self.market.epoch

    @property
    def cleared_epoch(self) -> int:
        return self.market.cleared_epoch

    @property
    def digest(self) -> int:
        return self.market.digest

    @property
    def bundle(self) -> tuple[int, ...]:
        a = self.market.assignment
        return a.bundle(self.agent_id) if a else ()

    @property
    def role(self) -> Role:
        # Asked several times per step; it changes only with the (frozen) assignment or a searched cell.
        a, cov = self.market.assignment, self.coverage
        cached = self._role_of
        if cached is not None and cached[0] is a and cached[1] is cov and cached[2] == cov.version:
            return cached[3]
        role = self._derive_role()
        self._role_of = (a, cov, cov.version, role)
        return role

    def _derive_role(self) -> Role:
        kinds = {self.mission.tasks[t].kind for t in self.bundle}
        if RELAY in kinds:
            return Role.RELAY
        if SEARCH in kinds and self._next_cell() is not None:
            return Role.SEARCH
        return Role.NONE

    def alive(self) -> set[int]:
        """The roster: self and every agent heard within agent_timeout_s."""
        return {self.agent_id} | {a for a, p in self.peers.items() if not p.lost}

    def security(self) -> dict[str, int]:
        c = self.mesh.counters
        return {"rejected_unsigned": c.rejected_unsigned, "rejected_bad_signature": c.rejected_bad_signature,
                "rejected_replay": c.rejected_replay, "rejected_malformed": c.rejected_malformed,
                "rejected_inconsistent": self.stats.inconsistent, "rejected_identity": self.stats.rejected_identity,
                "rejected_attestation": self.stats.rejected_attestation,
                "attested_overrides": self.stats.attested_overrides}

    def summary(self) -> dict[str, Any]:
        return {
            "agent": self.agent_id, "state": self.state.name, "role": self.role.name, "bundle": list(self.bundle),
            "epoch": self.epoch, "cleared_epoch": self.cleared_epoch, "digest": self.digest,
            "auctions": self.market.stats.clearings, "market": dict(self.market.stats.__dict__),
            "health": self.health.names(), "cells_searched_by_me": len(self.searched_by_me),
            "cells_known_searched": self.coverage.count, "cells_total": self.mission.cells_total,
            "targets_found": sorted(self.targets_found), "security": self.security(),
            "scm": dict(self.stats.__dict__),
        }

    def go(self) -> None:
        """Start the mission now (otherwise it starts at config.start_s)."""
        self.started = True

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

    # ------------------------------------------------------------------ inputs
    def _emit(self, event: str, **fields: Any) -> None:
        if self.on_event is not None:
            self.on_event({"t": round(self._now, 4), "agent": self.agent_id, "event": event, **fields})

    def _chain_reject(self) -> None:
        prev = getattr(self.mesh, "on_reject", None)

        def on_reject(r: Any) -> None:
            self._emit("rejection", link="mesh", reason=r.reason, msgid=r.msgid, src=r.src, detail=r.detail)
            if prev is not None:
                prev(r)

        if hasattr(self.mesh, "on_reject"):
            self.mesh.on_reject = on_reject

    def _read_fmu(self, now: float) -> None:
        if self.fmu is None:
            return
        tm = self.telemetry
        for m in self.fmu.recv():
            kind = m.get_type()
            if m.get_srcSystem() != self._ap:
                continue
            if kind == "HEARTBEAT" and m.get_srcComponent() == self.config.autopilot_compid:
                tm.heartbeat_t = now
                armed = bool(m.base_mode & 128)
                cm = int(m.custom_mode)
                fm = FlightMode.from_custom_mode(cm)
                mode = fm.name if fm else f"custom_{cm:#x}"
                if mode != tm.mode or armed != tm.armed:
                    self._emit("mode_change", mode=mode, armed=armed, previous=tm.mode)
                tm.mode, tm.armed = mode, armed
            elif kind == "GLOBAL_POSITION_INT":
                tm.geo = (m.lat / 1e7, m.lon / 1e7)
                n, e, _ = geo_to_ned(self._origin, GeoPoint(m.lat / 1e7, m.lon / 1e7, self._origin.alt_amsl_m))
                tm.pos = (n, e, m.relative_alt / 1000.0)
                tm.vel = (m.vx / 100.0, m.vy / 100.0, m.vz / 100.0)
                if tm.home_amsl is None:
                    tm.home_amsl = m.alt / 1000.0 - m.relative_alt / 1000.0
            elif kind == "HOME_POSITION":
                n, e, _ = geo_to_ned(self._origin, GeoPoint(m.latitude / 1e7, m.longitude / 1e7, self._origin.alt_amsl_m))
                tm.home = (n, e)
                tm.home_amsl = m.altitude / 1000.0
            elif kind == "SYS_STATUS" and m.battery_remaining >= 0:
                tm.battery = m.battery_remaining / 100.0
            elif kind == "EXTENDED_SYS_STATE":
                tm.landed_state = int(m.landed_state)
            elif kind == "COMMAND_ACK":
                tm.acks.append((int(m.command), int(m.result)))
                del tm.acks[:-16]
                if m.result not in (0, 5):  # ACCEPTED, IN_PROGRESS
                    self.stats.commands_refused += 1
                    self._emit("rejection", link="fmu", command=int(m.command), result=int(m.result))
            elif kind == "STATUSTEXT":
                self._emit("statustext", severity=int(m.severity), text=str(m.text).rstrip("\x00"))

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

    def _able(self) -> bool:
        """Can this agent fly tasks? Not when the FMU (or a GCS) has taken it home or down."""
        if self.imposed in ("RTB", "LAND"):
            return False
        return self.fsm.state not in (State.RETURN, State.LAND, State.EMERGENCY_LAND, State.LANDED)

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
                    if a not in self.distrusted:
                        inbox.append(wire.peer_view(m))
                elif kind == "SWARM_BID":
                    b = wire.decode_bid(m, sysid_of)
                    eff = self._peer_health(now, a, b.health)
                    self.stats.attested_overrides += eff != b.health
                    self._heard(now, a, health=eff)
                    if a not in self.distrusted:
                        inbox.append(b)
                elif kind == "SWARM_AWARD":
                    award = wire.decode_award(m, sysid_of)
                    if a not in self.distrusted:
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

    def _on_attestation(self, now: float, m: Any) -> None:
        if self.attested is None:
            return
        try:
            att = attestation_from_msg(m)
        except (TypeError, ValueError):
            att = None
        reason = "malformed" if att is None else self.attested.offer(att, self._epoch_unix + now)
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

    def _send_claim(self, msg: Any) -> None:
        self.mesh.send(self.signer.sign(msg) if self.signer is not None else msg)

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

    # ------------------------------------------------------------------ market
    def _position(self) -> tuple[float, float, float]:
        if self.telemetry.pos is not None:
            return self.telemetry.pos
        h = self.config.homes.get(self.agent_id, (0.0, 0.0))
        return (h[0], h[1], 0.0)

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
            if not everyone and now - (self._t0 or 0.0) < self.config.roster_grace_s:
                return
            self._first_trigger_done = True
            if self.market.epoch == 0:
                self.market.trigger("mission start")
        def snap() -> Snapshot:  # built only when the market opens or joins an epoch
            pos = self._position()
            return Snapshot((pos[0], pos[1]), self.health, self.coverage.completed_mask(self.mission),
                            self._entries(), self._able())

        if self._bundle_done_with_work_left():
            # Our bundle is done while sectors remain: re-auction so that idle hands take them.
            self._done_epoch = self.market.epoch
            self.market.trigger("bundle done")
        # A peer whose claims contradict its FMU's attestation is out of the market until they agree again:
        # its bids are not used (nor waited for), and its epochs and views cannot make us churn.
        out = self.market.step(now, self.alive() - self.distrusted, snap, inbox)
        for ev in self.market.events:
            name = str(ev.pop("event"))
            self._emit(name, **ev)
        self.market.events.clear()
        for msg in out:
            if isinstance(msg, BidChunk):
                self._send_claim(wire.encode_bid(self.mesh.mav, msg))
            else:
                self._send_claim(wire.encode_award(self.mesh.mav, msg))

    # ------------------------------------------------------------------ mission
    def _entries(self) -> dict[int, tuple[float, float]]:
        out = {}
        for t in self.mission.search_task_ids():
            nxt = next((c for c in self.mission.tasks[t].cells if not self.coverage.bits[c]), None)
            if nxt is not None:
                out[t] = self.mission.grid.centres[nxt]
        return out

    def _next_cell(self) -> int | None:
        for t in self.bundle:
            task = self.mission.tasks[t]
            if task.kind != SEARCH:
                continue
            for c in task.cells:
                if not self.coverage.bits[c]:
                    return c
        return None

    def _goal(self, role: Role) -> tuple[float, float] | None:
        if role == Role.RELAY:
            relay = next(t for t in self.bundle if self.mission.tasks[t].kind == RELAY)
            return self.mission.tasks[relay].entry
        if role == Role.SEARCH:
            c = self._next_cell()
            return self.mission.grid.centres[c] if c is not None else None
        return None

    def _home(self) -> tuple[float, float]:
        if self.telemetry.home is not None:
            return self.telemetry.home
        return self.config.homes.get(self.agent_id, (0.0, 0.0))

    def _run_fsm(self, now: float) -> None:
        tm = self.telemetry
        role = self.role
        pos = self._position()
        landed = tm.landed_state == 1 if tm.landed_state is not None else (not tm.armed and pos[2] < 0.5)
        inp = FsmInput(
            now=now, health=self.health, pos=pos, home=self._home(), armed=tm.armed, landed=landed, mode=tm.mode,
            battery=tm.battery, start=self.started and self.health_known and self.market.cleared_epoch > 0,
            role=role, goal=self._goal(role), mission_complete=self.coverage.complete(),
            cleared_epoch=self.market.cleared_epoch, streaming_since=self._streaming_since, imposed=self.imposed,
        )
        out = fsm_step(self.fsm, inp, self.config.fsm)
        self.fsm = out.state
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

    def sense(self, scan_t: float, contacts: list[Contact]) -> None:
        """The proximity sensor's newest picture (taken at `scan_t`): the reactive layer's only input."""
        self.odcas.sense(scan_t, contacts)

    def _setpoint_with_odcas(self, now: float, planned: tuple[float, float, float]) -> None:
        """Every step: the reactive layer looks at the picture; an avoiding velocity goes out at once
        when it starts acting (τ_OD), then at the setpoint rate like the planner's setpoints."""
        sp = self._strategic(now, planned)
        pos = self.telemetry.pos
        assert pos is not None
        was = self.odcas.threat
        vel, events = self.odcas.step(now, pos, self.telemetry.vel, sp)
        for name, fields in events:
            self._emit(name, **fields)
        onset = vel is not None and was is None
        if now >= self._next["setpoint"] or onset:
            self._next["setpoint"] = now + 1.0 / self.config.setpoint_rate_hz
            if vel is None:
                self._send_setpoint(now, sp)
            else:
                self._send_velocity(now, vel)

    def _strategic(self, now: float, sp: tuple[float, float, float]) -> tuple[float, float, float]:
        return self._separated(now, sp) if self.config.odcas.strategic else sp

    def _separated(self, now: float, sp: tuple[float, float, float]) -> tuple[float, float, float]:
        if self.telemetry.pos is None:
            return sp
        peers = [(p.agent, (p.pos[0], p.pos[1], -p.pos[2]), (p.vel[0], p.vel[1]))
                 for p in self.peers.values() if not p.lost and now - p.last_heard < 1.0 and -p.pos[2] > 1.0]
        out, yielded = deconflict(self.agent_id, self.telemetry.pos, sp, peers)
        if yielded != self._yielding:
            if yielded is not None:
                self._emit("yield", peer=yielded)
            else:
                self._emit("yield_end", peer=self._yielding)
            self._yielding = yielded
        return out

    def _command(self, cmd: str, takeoff_alt: float | None) -> None:
        if self.fmu is None:
            return
        nan = math.nan
        if cmd == "arm":
            args = (MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        elif cmd == "takeoff":
            amsl = nan
            if takeoff_alt is not None and self.telemetry.home_amsl is not None:
                amsl = self.telemetry.home_amsl + takeoff_alt
            args = (MAV_CMD_NAV_TAKEOFF, nan, 0.0, 0.0, nan, nan, nan, amsl)
        elif cmd == "offboard":
            args = (MAV_CMD_DO_SET_MODE, float(MAV_MODE_BASE), 6.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        elif cmd == "land":
            args = (MAV_CMD_NAV_LAND, 0.0, 0.0, 0.0, nan, nan, nan, nan)
        else:
            raise ValueError(f"unknown FSM command {cmd!r}")
        self.fmu.send(self.fmu.mav.command_long_encode(self._ap, self.config.autopilot_compid, args[0], 0, *args[1:]))
        self.stats.commands_sent += 1
        self._emit("command", command=cmd)

    def _send_setpoint(self, now: float, sp: tuple[float, float, float]) -> None:
        if self.fmu is None:
            return
        hn, he = self._home()
        self.fmu.send(self.fmu.mav.set_position_target_local_ned_encode(
            int(now * 1000) & 0xFFFFFFFF, self._ap, self.config.autopilot_compid, MAV_FRAME_LOCAL_NED, POSITION_ONLY,
            sp[0] - hn, sp[1] - he, -sp[2], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
        ))
        self.stats.setpoints_sent += 1

    def _send_velocity(self, now: float, v: tuple[float, float, float]) -> None:
        if self.fmu is None:
            return
        self.fmu.send(self.fmu.mav.set_position_target_local_ned_encode(
            int(now * 1000) & 0xFFFFFFFF, self._ap, self.config.autopilot_compid, MAV_FRAME_LOCAL_NED, VELOCITY_ONLY,
            0.0, 0.0, 0.0, v[0], v[1], v[2], 0.0, 0.0, 0.0, 0.0, 0.0,
        ))
        self.stats.setpoints_sent += 1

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

    # ------------------------------------------------------------------ outputs
    def _send_coverage_chunk(self, k: int) -> None:
        off, bits = self.coverage.chunk(k)
        self._send_claim(self.mesh.mav.swarm_coverage_encode(off, self.mission.cells_total, self.agent_id, bits))
        self.stats.coverage_frames += 1

    def _send_state(self, now: float) -> None:
        tm = self.telemetry
        pos = self._position()
        task = next(iter(self.bundle), wire.NO_TASK)
        lat, lon = tm.geo if tm.geo is not None else (self._origin.lat_deg, self._origin.lon_deg)
        batt = -1 if tm.battery is None else int(round(100 * tm.battery))
        h = self.health
        self._relay_attestation(now, fresh_only=False)
        self._send_claim(self.mesh.mav.swarm_agent_state_encode(
            int(now * 1000) & 0xFFFFFFFF, self.market.epoch, self.market.digest, self.market.cleared_epoch,
            int(lat * 1e7), int(lon * 1e7), pos[0], pos[1], -pos[2], tm.vel[0], tm.vel[1], tm.vel[2],
            task, self.health_seq, min(self.coverage.count, 65535), self.agent_id,
            int(h.nav), int(h.prop), int(h.comm), int(self.fsm.state), int(self.role), batt,
        ))
        self._next["state"] = now + 1.0 / self.config.state_rate_hz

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
