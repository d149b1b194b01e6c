"""The SwarmCoordinator's state and public view (companion/scm.py is the whole class; docs/architecture.md).

`ScmBase` holds everything one agent's coordinator knows (own telemetry, peers, health, the market, the
coverage map, the FSM state, counters) and what others may read of it: state, epoch, bundle, role, the
roster, security counters and the summary. The layers on top (scm_mesh, scm_tasking, scm_vehicle,
scm_health) move data between these fields and the links; the decisions stay in the pure modules
(auction, fsm, mission, separation, odcas).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from companion.auction import BidChunk, Market
from companion.claims import (
    AttestedCharges,
    ClaimSigner,
    ClaimVerifier,
)
from companion.config import SwarmConfig
from companion.fsm import FsmState, Role, State, decision_charge
from companion.health import NOMINAL_HEALTH, Health
from companion.mission import RELAY, SEARCH, CoverageMap, Mission, build_mission
from companion.odcas import ReactiveLayer
from swarm_proto.attestation import AttestationBook
from swarm_proto.geo import GeoPoint

Event = dict[str, Any]
ATTEST_MAX_AGE_S = 1.0  # own attestation taken as current this long (as AttestationBook's default)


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
    rejected_charge: int = 0  # peers' bid chunks refused by the charge rule (over the FMU-attested charge)
    rejected_position: int = 0  # peers' bid chunks from a position off the one their FMU attested
    commands_sent: int = 0
    commands_refused: int = 0  # COMMAND_ACK other than accepted / in progress
    setpoints_sent: int = 0
    coverage_frames: int = 0



class ScmBase:
    """One agent's coordinator state and public view; the links are driven by the layers above."""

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
        self._retask_t: float | None = None  # the operator re-tasking being flown ([[retasks]]), by its time
        self.odcas = ReactiveLayer(config.odcas)  # reactive OD&CAS: fed by the proximity sensor, never the mesh
        # A lying (faulty or hostile) companion: metres (north, east) added to the position it reports in its
        # SWARM_AGENT_STATE (fault kind lying_position, swarm_sitl.attacks); (0, 0) in every honest run.
        self.report_offset: tuple[float, float] = (0.0, 0.0)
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
        self.charges = AttestedCharges(fmu_keys) if fmu_keys is not None else None  # bids judged on (scm_mesh)
        self._epoch_unix = epoch_unix
        self._relayed: Any = None  # the last own attestation put on the mesh
        # FHA F5: with an FMU (an SMI port) the bids go only as far as the charge it attests (never the
        # vehicle's gauge); `_soc_bid` is the attested SoC this epoch's bids were made with.
        self.soc_required = smi is not None
        self._soc_bid: float | None = None
        # The FSM's charge (FHA F5, companion.fsm.decision_charge): the last current attested SoC (when, 0..1)
        # and this step's decision, computed once per `now`.
        self._soc_last: tuple[float, float] | None = None
        self._charge_at: tuple[float, float | None, bool] | None = None
        self._soc_short_epoch = -1  # the epoch re-opened because the bundle outgrew the attested charge
        self.distrusted: set[int] = set()  # peers whose claimed health contradicts their FMU's attestation
        self.overbid: set[int] = set()  # peers that bid over their FMU-attested charge: out of the market for good
        self._charge_judged: dict[tuple[int, int, int], BidChunk | None] = {}  # (peer, epoch, chunk) -> its chunk as used
        self._charge_pending: dict[tuple[int, int, int], float] = {}  # chunks naming a charge not heard yet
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

    def _next_cell(self) -> int | None:
        for t in self.bundle:
            task = self.mission.tasks[t]
            if task.kind != SEARCH:
                continue
            for c in task.cells:
                if not self.coverage.bits[c]:
                    return c
        return None

    def alive(self) -> set[int]:
        """The roster: self and every agent heard within agent_timeout_s."""
        return {self.agent_id} | {a for a, p in self.peers.items() if not p.lost}

    def security(self) -> dict[str, int]:
        c = self.mesh.counters
        return {"rejected_unsigned": c.rejected_unsigned, "rejected_bad_signature": c.rejected_bad_signature,
                "rejected_replay": c.rejected_replay, "rejected_malformed": c.rejected_malformed,
                "rejected_inconsistent": self.stats.inconsistent, "rejected_identity": self.stats.rejected_identity,
                "rejected_attestation": self.stats.rejected_attestation,
                "attested_overrides": self.stats.attested_overrides, "rejected_charge": self.stats.rejected_charge,
                "rejected_position": self.stats.rejected_position}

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

    # ------------------------------------------------------------------ shared helpers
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

    def _position(self) -> tuple[float, float, float]:
        if self.telemetry.pos is not None:
            return self.telemetry.pos
        h = self.config.homes.get(self.agent_id, (0.0, 0.0))
        return (h[0], h[1], 0.0)

    def _home(self) -> tuple[float, float]:
        if self.telemetry.home is not None:
            return self.telemetry.home
        return self.config.homes.get(self.agent_id, (0.0, 0.0))

    def attested_soc(self, now: float) -> float | None:
        """Own state of charge (%) as this agent's FMU attests it: from the verified book when the FMU keys
        are known (the one the peers judge), else as the SMI port holds it; None when there is none within
        the book's max age (ATTEST_MAX_AGE_S without one) or it carries no charge (SocPct over 100)."""
        if self.smi is None:
            return None
        t = self._epoch_unix + now
        att = (self.attested.current(self.agent_id, t) if self.attested is not None
               else getattr(self.smi, "attestation", None))
        if att is None or not t - att.unix <= ATTEST_MAX_AGE_S:
            return None
        soc = int(att.soc_pct)
        return float(soc) if 0 <= soc <= 100 else None

    def charge(self, now: float) -> tuple[float | None, bool]:
        """The charge (0..1) this agent's FSM decides on and reports on the mesh, and whether none is known
        past the grace (`companion.fsm.decision_charge`). With an FMU (an SMI port): the attested SoC, falling
        back past SOC_GRACE_S on the lower of the last attested and the gauge; without (coordination-only
        rigs): the vehicle's gauge as it reports it."""
        if self._charge_at is not None and self._charge_at[0] == now:
            return self._charge_at[1], self._charge_at[2]
        gauge = self.telemetry.battery
        if not self.soc_required:
            out: tuple[float | None, bool] = (gauge, False)
        else:
            soc = self.attested_soc(now)
            attested = None if soc is None else soc / 100.0
            if attested is not None:
                self._soc_last = (now, attested)
            t0 = self._t0 if self._t0 is not None else now
            out = decision_charge(now, attested, self._soc_last, gauge, t0)
        self._charge_at = (now, *out)
        return out

    def _able(self) -> bool:
        """Can this agent fly tasks? Not when the FMU (or a GCS) has taken it home or down."""
        if self.imposed in ("RTB", "LAND"):
            return False
        return self.fsm.state not in (State.RETURN, State.LAND, State.EMERGENCY_LAND, State.LANDED)
