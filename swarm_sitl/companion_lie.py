"""The companion's own lies (lying_companion, lying_position, lying_charge, lying_bid_position): one class,
whoever hosts the companion.

Every kind changes what a companion itself sends, so `CompanionLie` does them to one SCM, one tick of the
attack's 10 Hz grid (attack_frames.attack_ticks, tick_due) at a time, in every mode:

- lockstep: the world's Attacker (swarm_sitl/attacks.py) calls it for its in-process companion;
- real time and compose: the companion process (companion/__main__.py `--lie-control FILE`) runs a
  `LieControl` on its own loop, switched by the control files (`<FILE>.<ns>`, one per lie, consumed) the
  launcher (`swarm-sitl run`) or the agent's compose companion node (swarm_sitl/node_faults.py) writes with
  `write_lie`.

Per tick:

- lying_position: the SCM's `report_offset` is `magnitude` m towards `instance` x 10 deg (every
  SWARM_AGENT_STATE it sends carries it); (0, 0) again at the end;
- lying_charge: its market bids as though its FMU attested `magnitude` x 100 % (0..1; 1: a full pack), naming
  the attestation its FMU did sign (it cannot sign another): the SCM's `bid_lie` raises the Snapshot's charge
  (its own charge rule then lets every task through); its peers judge the bids on the attested charge
  (companion.auction.over_charge) and put it out of the market;
- lying_bid_position: its bids are made from `magnitude` m towards `instance` x 10 deg of where it is (its J_ij
  and the charge its own rule takes): `bid_lie` moves the Snapshot's position; its SWARM_AGENT_STATE is left
  alone (that is lying_position); its peers judge the position against its FMU's attested one
  (companion.auction.position_off). Both re-open the market at their first tick (the lie is in the bids of
  the next epoch) and take `bid_lie` away again at the end;
- lying_companion: the SCM's SMI port is wrapped in attack_frames.LyingPort (it claims NOMINAL and relays only the
  last NOMINAL attestation; for the rest of the run, as lockstep's), and a SWARM_BID and a SWARM_AGENT_STATE
  in agent Y's name (Y = `instance`, A = 1; 0: the next agent), signed with its own swarm and identity keys,
  go out from a mesh endpoint with Y's sysid (`insider(Y)`).

The world's events are the same in every mode: `fault_onset` from the executor, `attack_end` (source
"world", the ticks sent) when the lie ends, by the Attacker in lockstep and by the companion process here.

A lying companion holds what a hostile companion holds, nothing more: its own keys and its radio. Its
claims in Y's name go out on its own mesh link, in every mode: in real time through its vehicle's radio to
the Mesh Hub (`LieAir`), which relays them from the liar's radio (its position, its node loss) to every
other agent, Y included, and learns no route or position from them (companion.mesh_hub); to its mesh
peers under compose; in lockstep on the liar's own radio in the world's mesh (attacks.Attacker._insider),
with the same range and loss. A radio does not hear itself: the liar's own SCM never receives its lie,
so both modes count the same refusals (its peers', none of its own).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from companion.auction import Snapshot
from swarm_sitl.attack_frames import (
    DEFAULT_ATTACK_S,
    LyingPort,
    attack_ticks,
    catch_up,
    forged_bid,
    forged_state,
)
from swarm_sitl.scenario import FaultSpec

COMPANION_LIES = {"lying_companion", "lying_position", "lying_charge", "lying_bid_position"}
BID_LIES = {"lying_charge", "lying_bid_position"}  # lies in its own bids (the SCM's bid_lie)
BEARING_STEPS = 36  # lying_position's and lying_bid_position's instance: 0..35 x 10 deg


class LieAir:
    """The lying companion's mesh link (wraps its own: the SCM's endpoint sends and receives on it). `speak()`
    is a link for frames in another agent's name, sent on the same radio (module docstring)."""

    def __init__(self, link: Any) -> None:
        self.link = link

    def send(self, data: bytes) -> None:
        self.link.send(data)

    def recv(self) -> list[bytes]:
        return list(self.link.recv())

    def close(self) -> None:
        self.link.close()

    def __getattr__(self, name: str) -> Any:  # the wrapped link's counters (rejected_aead) and ports
        return getattr(self.link, name)

    def speak(self) -> _Speaker:
        return _Speaker(self)


class _Speaker:
    """A Link (sitl_core.links) for an endpoint in another agent's name on a LieAir: it hears nothing itself."""

    def __init__(self, air: LieAir) -> None:
        self.air = air

    def send(self, data: bytes) -> None:
        self.air.link.send(data)

    def recv(self) -> list[bytes]:
        return []

    def close(self) -> None:
        pass


def lie_offset(f: FaultSpec) -> tuple[float, float]:
    """lying_position's and lying_bid_position's (north, east) offset in metres."""
    bearing = math.radians(10.0 * f.instance)
    return (f.magnitude * math.cos(bearing), f.magnitude * math.sin(bearing))


def bid_lie(f: FaultSpec) -> Callable[[Snapshot], Snapshot]:
    """What lie `f` (lying_charge, lying_bid_position) does to the snapshot the SCM bids from."""
    if f.kind == "lying_charge":
        soc = 100.0 * min(1.0, max(0.0, f.magnitude))
        return lambda s: replace(s, soc_pct=soc) if s.soc_required else s
    on, oe = lie_offset(f)
    return lambda s: replace(s, pos=(s.pos[0] + on, s.pos[1] + oe))


def lie_victim(f: FaultSpec, agents: int) -> int:
    """The agent lying_companion speaks for: `instance` (A = 1), 0 the next agent after the liar."""
    return (f.instance - 1) if f.instance else (f.agent + 1) % agents


class CompanionLie:
    """Agent `scm.agent_id`'s companion lying, one tick at a time (module docstring). `insider(Y)`: a mesh
    endpoint of this companion with Y's sysid; `signer()`: its identity (a ClaimSigner, None: unsigned claims);
    `victim_epoch(Y)`: the market epoch the bid in Y's name carries; `pos()`: the position it reports for Y."""

    def __init__(self, scm: Any, agents: int, insider: Callable[[int], Any], signer: Callable[[], Any],
                 victim_epoch: Callable[[int], int], pos: Callable[[], tuple[float, float, float]]) -> None:
        self.scm, self.agents, self.insider, self.signer = scm, agents, insider, signer
        self.victim_epoch, self.pos = victim_epoch, pos

    def tick(self, now: float, f: FaultSpec, k: int) -> None:
        """The k-th tick (1-based) of lie `f`."""
        if f.kind == "lying_position":  # re-set every tick
            self.scm.report_offset = lie_offset(f)
            return
        if f.kind in BID_LIES:
            self.scm.bid_lie = bid_lie(f)
            if k == 1 and self.scm.market.epoch > 0:
                self.scm.market.trigger(f"{f.kind}")  # its next bids carry the lie
            return
        if self.scm.smi is not None and not isinstance(self.scm.smi, LyingPort):
            self.scm.smi = LyingPort(self.scm.smi)
        victim = lie_victim(f, self.agents)
        ep = self.insider(victim)
        signer = self.signer()
        sign = signer.sign if signer is not None else (lambda m: m)
        ep.send(sign(forged_bid(ep.mav, victim, self.victim_epoch(victim))))
        ep.send(sign(forged_state(ep.mav, now, victim, self.pos(), self.scm.epoch, self.scm.cleared_epoch,
                                  60000 + k)))

    def end(self, f: FaultSpec) -> None:
        if f.kind == "lying_position":
            self.scm.report_offset = (0.0, 0.0)
        elif f.kind in BID_LIES:
            self.scm.bid_lie = None


# ---------------------------------------------------------------------------- the control file
def write_lie(path: Path, f: FaultSpec) -> Path:
    """Tell agent f.agent's companion process to start lie `f`: one file `<path>.<ns>` per lie (two lies of one
    pass both arrive), written atomically (it never reads half a file); returns it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    out = path.with_name(f"{path.name}.{time.time_ns()}")
    tmp = path.with_name(f".{out.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(asdict(f)), encoding="utf-8")
    os.replace(tmp, out)
    return out


def pending_lies(path: Path) -> list[Path]:
    """The lie files written for control path `path` and not yet consumed, oldest first."""
    return sorted(path.parent.glob(f"{path.name}.*"), key=lambda p: (len(p.name), p.name))


def read_lie(text: str, agent: int) -> FaultSpec:
    """The lie a control file asks of agent `agent`'s companion; ValueError for anything else (fail closed:
    an unknown kind, another agent, a non-finite or out-of-range number starts nothing)."""
    try:
        d = json.loads(text)
    except (ValueError, RecursionError):
        raise ValueError("not JSON") from None
    if not isinstance(d, dict) or d.get("kind") not in COMPANION_LIES or d.get("agent") != agent:
        raise ValueError(f"not a lie for agent {agent}: {text[:80]!r}")
    inst, mag, dur = d.get("instance", 0), d.get("magnitude", 1.0), d.get("duration_s")
    if isinstance(inst, bool) or not isinstance(inst, int) or not 0 <= inst < BEARING_STEPS:
        raise ValueError(f"instance {inst!r}: expected 0..{BEARING_STEPS - 1}")
    for name, v in (("magnitude", mag), ("duration_s", dur), ("t_s", d.get("t_s", 0.0))):
        if v is None and name == "duration_s":
            continue
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
            raise ValueError(f"{name} {v!r}: expected a finite number >= 0")
    return FaultSpec(float(d.get("t_s", 0.0)), agent, d["kind"], inst, float(mag),
                     None if dur is None else float(dur))


@dataclass
class _Lying:
    fault: FaultSpec
    t0: float
    until: float
    ticks: int
    k: int = 0  # ticks of the grid passed
    sent: int = 0


class LieControl:
    """The companion process's end of the control file: `step(now)` on every loop pass reads a new lie
    (the file is consumed), plays its ticks on the attack's grid from the pass that read it, and at its end
    emits world/attack_end as lockstep's Attacker does, then `on_idle()` once none runs. `close(now)` ends
    what still runs."""

    def __init__(self, path: Path, agent: int, lie: CompanionLie, emit: Callable[[dict[str, Any]], None],
                 warn: Callable[[str], None] = print, on_idle: Callable[[], None] | None = None) -> None:
        self.path, self.agent, self.lie, self.emit, self.warn = path, agent, lie, emit, warn
        self.on_idle = on_idle  # called when the last running lie ended (the host frees what it opened for it)
        self.running: list[_Lying] = []

    def step(self, now: float) -> None:
        self._read(now)
        for r in self.running:
            r.k, send = catch_up(r.t0, r.k, r.ticks, now)
            for _ in range(send):
                r.sent += 1
                self.lie.tick(now, r.fault, r.sent)
        for r in [r for r in self.running if now >= r.until]:
            self._end(now, r)

    def close(self, now: float) -> None:
        for r in list(self.running):
            self._end(now, r)

    def _read(self, now: float) -> None:
        for p in pending_lies(self.path):
            try:
                text = p.read_text(encoding="utf-8")
            except (OSError, UnicodeDecodeError):
                text = ""
            p.unlink(missing_ok=True)
            try:
                f = read_lie(text, self.agent)
            except ValueError as exc:
                self.warn(f"companion {self.agent}: lie control file {p} refused: {exc}")
                continue
            duration = f.duration_s or DEFAULT_ATTACK_S
            self.running.append(_Lying(f, now, now + duration, attack_ticks(duration)))

    def _end(self, now: float, r: _Lying) -> None:
        self.running.remove(r)
        self.lie.end(r.fault)
        self.emit({"t": round(now, 4), "agent": self.agent, "event": "attack_end", "source": "world",
                   "kind": r.fault.kind, "sent": r.sent})
        if not self.running and self.on_idle is not None:
            self.on_idle()
