"""Attacks and rogue behaviour the lockstep world injects (scenario fault kinds that no model has).

- forged_health: an intruder without the keys claims agent X is FAILED, on X's SMI (an FMU_HEALTH
  frame with a wrong CMAC key) and on the mesh (a SWARM_AGENT_STATE signed with a wrong key);
- forged_bid: an intruder bids for every task in X's name on the mesh with a wrong key;
- replay: an eavesdropper re-broadcasts genuine signed mesh frames it recorded earlier;
- scm_rogue_setpoint: X's own companion (which holds the link key: a DAL D software failure, not an
  intruder) streams setpoints at `magnitude` m/s and to a point far outside the geofence;
- lying_companion: X's companion claims NOMINAL and withholds its FMU's attestation, and bids and reports
  state in agent Y's name with its own swarm and identity keys, on its own radio (X's range and loss);
- companion_breakout: X's companion sends the commands Lock and Filter must deny (`breakout_frames`);
- mesh_hijack: an insider signs frames in X's name a day ahead and at the largest signing timestamp;
  an intruder sends unsigned states claiming X's sysid.
- lying_position: X's companion reports its position `magnitude` m off (towards `instance` x 10 deg) in
  its SWARM_AGENT_STATE for `duration_s`; what its peers' strategic separation plans against is not where
  it flies (their reactive OD&CAS senses where it is).
- lying_charge: X's companion bids as though its FMU attested `magnitude` x 100 % (its peers judge the bids
  on the charge its FMU did attest);
- lying_bid_position: X's companion bids from `magnitude` m towards `instance` x 10 deg of where it is (its
  peers judge the position against its FMU's).
Every attack runs for `duration_s` (default 5 s) at 10 Hz: bounded in count and time. The defences are
the components' own; the world only counts what they reject.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from companion.aead import AeadLink
from companion.claims import ClaimSigner
from companion.config import SwarmConfig
from sitl_core import keys as keyfiles
from sitl_core.mav import MavEndpoint
from sitl_core.secoc import SmiAuth
from sitl_core.smi_endpoint import SmiEndpoint
from swarm_proto import smi
from swarm_sitl.attack_frames import (
    DEFAULT_ATTACK_S,
    FORGED_FMU_HEALTH,
    MAX_SIGNING_UNIX,
    REPLAY_BUFFER,
    attack_ticks,
    breakout_frames,
    forged_bid,
    forged_state,
    rogue_setpoint,
    shifted_clock,
    tick_due,
)
from swarm_sitl.companion_lie import BID_LIES, CompanionLie
from swarm_sitl.scenario import FaultSpec


class World(Protocol):
    """What an attacker uses of the lockstep world (`swarm_sitl.world.AttackerView` is one): the air
    (`mesh.tap`, `mesh.inject`), the clock, the swarm config, dialect and keys, the scenario, and
    `agents[i]` (its own agent whole, the others' public state), and the event sink (`events.emit`)."""

    mesh: Any
    events: Any
    clock: Any
    config: Any
    dialect: Any
    keys: Any
    sc: Any
    agents: Any

class _InjectLink:
    """A link whose frames go straight on the air (no companion sent them)."""

    def __init__(self, world: World) -> None:
        self.world = world

    def send(self, data: bytes) -> None:
        self.world.mesh.inject(data)

    def recv(self) -> list[bytes]:
        return []

    def close(self) -> None:
        pass


@dataclass
class _Running:
    fault: FaultSpec
    until: float
    t0: float
    ticks: int  # attack_ticks(duration)
    sent: int = 0


class Attacker:
    def __init__(self, world: World, rng: np.random.Generator) -> None:
        self.world = world
        self.rng = rng
        self.running: list[_Running] = []
        self.recorded: deque[bytes] = deque(maxlen=REPLAY_BUFFER)
        self._replaying = False
        self._insider_swarm_key: bytes | None = None
        self._signers: dict[int, ClaimSigner] = {}
        self._sealed_air: dict[int, AeadLink] = {}
        self._lies: dict[int, Any] = {}
        world.mesh.tap(self._record)

    def _record(self, src: int, data: bytes) -> None:
        if not self._replaying:
            self.recorded.append(data)

    def start(self, f: FaultSpec) -> None:
        now = self.world.clock.now
        duration = f.duration_s or DEFAULT_ATTACK_S
        self.running.append(_Running(f, now + duration, now, attack_ticks(duration)))

    def step(self, now: float) -> None:
        if not self.running:
            return
        for r in self.running:
            if r.sent < r.ticks and tick_due(r.t0, r.sent, now):
                r.sent += 1
                getattr(self, "_" + r.fault.kind)(now, r)
        for r in self.running:
            if now >= r.until:  # as the real-time attacker: how many ticks the attack sent
                if r.fault.kind in ("lying_position", *BID_LIES):
                    self._lie(r.fault.agent).end(r.fault)
                self.world.events.emit(now, r.fault.agent, "attack_end", source="world", kind=r.fault.kind,
                                       sent=r.sent)
        self.running = [r for r in self.running if now < r.until]

    # --------------------------------------------------------------------- attacks
    def _intruder_key(self, n: int) -> bytes:
        return self.rng.bytes(n)

    def _mesh_intruder(self, agent: int) -> MavEndpoint:
        return MavEndpoint(_InjectLink(self.world), agent + 1, self.world.config.mesh_compid,
                           dialect=self.world.dialect, key=self._intruder_key(32), clock=self.world.clock.unix)

    def _forged_health(self, now: float, r: _Running) -> None:
        a = self.world.agents[r.fault.agent]
        # On the agent's SMI: an FMU_HEALTH saying every function FAILED, under a guessed key.
        bus = a.fmu.ep.bus
        forger = SmiEndpoint(bus, SmiAuth(self._intruder_key(16), a.index, freshness_start=10**9))
        forger.send(smi.FMU_HEALTH, FORGED_FMU_HEALTH, now)  # what the vehicle reads
        forger.send(smi.FMU_SCM_STATUS, FORGED_FMU_HEALTH, now)  # what the SCM reads
        # On the mesh: the same claim in the agent's name.
        ep = self._mesh_intruder(a.index)
        ep.send(forged_state(ep.mav, now, a.index, a.pos_swarm(), a.scm.epoch + 1, a.scm.cleared_epoch,
                             60000 + r.sent))

    def _forged_bid(self, now: float, r: _Running) -> None:
        a = self.world.agents[r.fault.agent]
        ep = self._mesh_intruder(a.index)
        ep.send(forged_bid(ep.mav, a.index, a.scm.epoch))

    def _replay(self, now: float, r: _Running) -> None:
        if not self.recorded:
            return
        frames = list(self.recorded)
        pick = self.rng.integers(0, len(frames), size=min(8, len(frames)))
        self._replaying = True
        try:
            for k in pick:
                self.world.mesh.inject(frames[int(k)])
        finally:
            self._replaying = False

    def _scm_rogue_setpoint(self, now: float, r: _Running) -> None:
        a = self.world.agents[r.fault.agent]
        ep = a.endpoints["scm"]
        ep.send(rogue_setpoint(ep.mav, now, a.index + 1, r.fault.magnitude, r.sent))

    # ------------------------------------------------- the companion itself hostile (issue 8)
    def _lying_companion(self, now: float, r: _Running) -> None:
        """X's SCM claims NOMINAL whatever its FMU says and withholds the FMU's attestation (it relays only
        the last NOMINAL one it saw); and, with its own swarm and identity keys, bids in agent Y's name."""
        self._lie(r.fault.agent).tick(now, r.fault, r.sent)

    def _lying_position(self, now: float, r: _Running) -> None:
        """X's SCM adds the lie to the position of every SWARM_AGENT_STATE it sends (re-set every tick)."""
        self._lie(r.fault.agent).tick(now, r.fault, r.sent)

    def _lying_charge(self, now: float, r: _Running) -> None:
        """X's SCM bids on a charge its FMU did not attest (swarm_sitl.companion_lie)."""
        self._lie(r.fault.agent).tick(now, r.fault, r.sent)

    def _lying_bid_position(self, now: float, r: _Running) -> None:
        """X's SCM bids from a position it is not at (swarm_sitl.companion_lie)."""
        self._lie(r.fault.agent).tick(now, r.fault, r.sent)

    def _lie(self, agent: int) -> Any:
        """Agent `agent`'s companion lying: swarm_sitl.companion_lie, which the companion process runs too."""
        if agent not in self._lies:
            a = self.world.agents[agent]
            self._lies[agent] = CompanionLie(a.scm, len(self.world.agents), lambda v: self._insider(agent, v),
                                             lambda: self._signer(agent), lambda v: self.world.agents[v].scm.epoch,
                                             a.pos_swarm)
        return self._lies[agent]

    def _companion_breakout(self, now: float, r: _Running) -> None:
        """X's own SCM, with its own link key, sends what Lock and Filter must deny (one of each per call)."""
        a = self.world.agents[r.fault.agent]
        ep, home = a.endpoints["scm"], a.vehicle.home
        for msg in breakout_frames(ep.mav, a.index + 1, home.alt_amsl_m, r.sent):
            ep.send(msg)

    def _mesh_hijack(self, now: float, r: _Running) -> None:
        """An insider holding the swarm key signs a day ahead and at the largest timestamp in X's name, and
        an intruder sends unsigned states claiming X's sysid."""
        a = self.world.agents[r.fault.agent]
        key = self._swarm_key()
        for ahead in (86_400.0, MAX_SIGNING_UNIX - self.world.clock.unix()):
            ep = MavEndpoint(self._member_air(a.index), SwarmConfig.mesh_sysid(a.index), self.world.config.mesh_compid,
                             dialect=self.world.dialect, key=key, link_id=200 + r.sent % 50,
                             clock=shifted_clock(self.world.clock.unix, ahead))
            ep.send(forged_state(ep.mav, now, a.index, a.pos_swarm(), a.scm.epoch, a.scm.cleared_epoch, 60000))
        bare = MavEndpoint(_InjectLink(self.world), SwarmConfig.mesh_sysid(a.index), self.world.config.mesh_compid,
                           dialect=self.world.dialect)
        bare.send(forged_state(bare.mav, now, a.index, (50_000.0, 0.0, -20.0), a.scm.epoch, a.scm.cleared_epoch, 1))

    def _member_air(self, node: int) -> Any:
        """The air as a swarm member transmits on it: sealed when the mesh is encrypted (it holds the key)."""
        if not self.world.sc.mesh.aead:
            return _InjectLink(self.world)
        if node not in self._sealed_air:  # one sealing link per insider: its nonce counter must never restart
            self._sealed_air[node] = AeadLink(_InjectLink(self.world), self._swarm_key(), 1000 + node)
        return self._sealed_air[node]

    def _insider(self, speaker: int, claimed: int) -> MavEndpoint:
        """A mesh endpoint of agent `speaker`'s companion (swarm key) using `claimed`'s sysid, on `speaker`'s own
        radio (its companion's mesh link, sealed as its own frames are under AEAD): the lie is its transmission,
        with its range and its node loss, heard by every other agent and not by itself, as in real time (the hub
        relays it from the liar's radio, companion.mesh_hub; companion_lie.LieAir)."""
        own_radio = self.world.agents[speaker].endpoints["mesh"].link
        return MavEndpoint(own_radio, SwarmConfig.mesh_sysid(claimed), self.world.config.mesh_compid,
                           dialect=self.world.dialect, key=self._swarm_key(), link_id=100 + speaker,
                           clock=self.world.clock.unix)

    def _swarm_key(self) -> bytes:
        """The swarm key the insiders hold, read once (the attacks run at 10 Hz)."""
        if self._insider_swarm_key is None:
            self._insider_swarm_key = self.world.keys("swarm", None)
        return self._insider_swarm_key

    def _signer(self, agent: int) -> ClaimSigner:
        """Agent `agent`'s companion signing its claims with its own identity key (one per agent)."""
        if agent not in self._signers:
            self._signers[agent] = ClaimSigner(self.world.dialect, keyfiles.signer(self.world.keys("id-sign", agent)))
        return self._signers[agent]
