"""The lockstep world's attacks (swarm_sitl/attacks.py) played by the real-time launcher on real sockets.

- forged_health: an intruder without keys puts an FMU_HEALTH "everything FAILED" with a random CMAC key
  on agent X's SMI (python-can udp_multicast on X's ff11:: group/port, the URL the processes use), and a
  SWARM_AGENT_STATE claiming FAILED for X, signed with a random key, on the mesh;
- forged_bid: a SWARM_BID for every task in X's name, signed with a random key, on the mesh;
- replay: genuine signed mesh frames the launcher recorded (as a tap of the Mesh Hub) re-sent later;
- scm_rogue_setpoint: X's own companion software gone rogue (it holds X's LINK key) streams
  SET_POSITION_TARGET_LOCAL_NED at `magnitude` m/s (30 if not above 1) and to a point 10 km north
  of home, to X's gateway SCM port;
- radio_loss on the mesh, mesh_loss: a hub control datagram ("loss" for X's mesh sysid, the fault's
  magnitude; mesh_loss's end is the same with magnitude 0).

The hub's control channel is the launcher's alone: its datagrams are authenticated with the hub-control
key (sitl_core.keys LAUNCHER_KINDS), which no companion holds. The attacks that play an insider (mesh_hijack's
swarm-key endpoints) hold the swarm key, as a companion does, and nothing more.

"On the mesh" means through the hub's tap (companion.mesh_hub control "tap"): the hub relays what a
tap sends to every agent without learning an address or position from it, as a radio carries an
intruder's transmission, and copies every agent datagram to the tap (the eavesdropper's recording).
Every attack sends at ATTACK_RATE_HZ for `duration_s` (default DEFAULT_ATTACK_S) simulated seconds:
bounded in count and time. Everything goes to 127.0.0.1 or the ff11:: interface-local group.
"""

from __future__ import annotations

import socket
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from companion.config import SwarmConfig
from companion.dialect import load_dialect
from companion.mesh_hub import control_datagram
from sitl_core import keys as keystore
from sitl_core.links import UdpLink
from sitl_core.mav import MavEndpoint
from sitl_core.secoc import SmiAuth, wallclock_freshness
from sitl_core.smi_bus import open_smi_bus
from sitl_core.smi_endpoint import SmiEndpoint
from swarm_proto import smi
from swarm_sitl.attack_frames import (
    DEFAULT_ATTACK_S,
    FORGED_FMU_HEALTH,
    MAX_SIGNING_UNIX,
    REPLAY_BUFFER,
    attack_ticks,
    breakout_frames,
    catch_up,
    forged_bid,
    forged_state,
    rogue_setpoint,
    shifted_clock,
)
from swarm_sitl.scenario import FaultSpec

MESH_ATTACKS = {"forged_health", "forged_bid", "replay", "mesh_hijack"}
GATEWAY_ATTACKS = {"scm_rogue_setpoint", "companion_breakout"}  # the agent's own companion: its gateway port only
ATTACKS = MESH_ATTACKS | GATEWAY_ATTACKS
MESH_LOSS_KINDS = {"radio_loss", "mesh_loss"}  # a hub control "loss" for the agent's mesh sysid
TAP_KINDS = MESH_ATTACKS | MESH_LOSS_KINDS  # faults that need the hub's control channel
ROGUE_LINK_ID = 1  # the rogue module signs its own stream (the companion's own is link id 0)
REPLAY_MIN_AGE_S = 1.0  # replay frames at least this old (wall): the receivers have seen newer ones
REPLAY_PER_TICK = 8


class HubTap:
    """The launcher's socket at the Mesh Hub: control datagrams (under the launcher's hub-control key, the
    hub's --control-key), the tap's copies, injected frames."""

    def __init__(self, hub_port: int, control_key: bytes) -> None:
        self.hub = ("127.0.0.1", hub_port)
        self.key = control_key
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.recorded: deque[tuple[float, bytes]] = deque(maxlen=REPLAY_BUFFER)  # (wall monotonic, frame)
        self.heard = 0
        self.sent = 0

    def control(self, **body: Any) -> None:
        # `n` rises (ns clock) so the hub refuses a replayed control datagram; sent twice since UDP.
        for _ in range(2):
            self._send(control_datagram(self.key, {**body, "n": time.time_ns()}))

    def send(self, data: bytes) -> None:  # the Link interface, for a forging MavEndpoint
        self._send(data)

    def recv(self) -> list[bytes]:
        return []

    def close(self) -> None:
        self.sock.close()

    def _send(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.hub)
            self.sent += 1
        except OSError:
            pass  # the hub is gone (end of run); an attack does not retry

    def drain(self, max_n: int = 2048) -> list[bytes]:
        out = []
        for _ in range(max_n):
            try:
                data, _ = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                continue
            out.append(data)
        now = time.monotonic()
        self.recorded.extend((now, d) for d in out)
        self.heard += len(out)
        return out


@dataclass
class _Running:
    fault: FaultSpec
    until: float
    t0: float
    ticks: int  # attack_ticks(duration): the frames lockstep sends
    k: int = 0  # ticks of the grid passed (sent or lost to a stalled loop)
    sent: int = 0
    closers: list[Callable[[], None]] = field(default_factory=list)
    parts: dict[str, Any] = field(default_factory=dict)


class RtAttacker:
    """Plays ATTACKS, mesh_loss and the mesh side of radio_loss; `step(now)` from the launcher's loop.
    With `hub_port` None (a compose node: no hub) only GATEWAY_ATTACKS can start; the others raise ValueError."""

    def __init__(self, keys_dir: Path, hub_port: int | None, gw_scm_port: Callable[[int], int],
                 smi_url: Callable[[int], str], pos: Callable[[int], tuple[float, float, float] | None],
                 unix: Callable[[], float], rng: np.random.Generator, cfg: SwarmConfig,
                 on_end: Callable[[FaultSpec, int], None] | None = None) -> None:
        self.on_end = on_end
        self.keys_dir, self.gw_scm_port, self.smi_url, self.pos, self.unix = keys_dir, gw_scm_port, smi_url, pos, unix
        self.rng, self.cfg = rng, cfg
        self.dialect = load_dialect()
        self._parser: Any = self.dialect.MAVLink(None)
        self._parser.robust_parsing = True
        self.tap: HubTap | None = None
        if hub_port is not None:
            self.tap = HubTap(hub_port, keystore.load(keys_dir, "hub-control"))
            self.tap.control(op="tap", on=True)
        self.states: dict[int, Any] = {}  # mesh sysid -> its latest genuine SWARM_AGENT_STATE (from the tap)
        self.running: list[_Running] = []
        self.sent: dict[str, int] = {}

    # ------------------------------------------------------------------ the launcher's side
    def start(self, f: FaultSpec, now: float) -> str:
        """Begin fault `f` at simulated `now`; returns how it is delivered (for world/fault_injection)."""
        if f.kind in MESH_LOSS_KINDS:
            self._hub().control(op="loss", sysid=SwarmConfig.mesh_sysid(f.agent), p=f.magnitude)
            return "mesh hub control loss"
        duration = f.duration_s or DEFAULT_ATTACK_S
        r = _Running(f, now + duration, now, attack_ticks(duration))
        if f.kind == "forged_health":
            try:
                bus = open_smi_bus(self.smi_url(f.agent), f.agent)
            except can.CanError as exc:  # the launcher reports OSError/ValueError as a failed injection
                raise OSError(f"SMI {self.smi_url(f.agent)}: {exc}") from None
            r.closers.append(bus.close)
            r.parts["smi"] = (bus, SmiEndpoint(bus, SmiAuth(self.rng.bytes(16), f.agent,
                                                           freshness_start=wallclock_freshness())))
        if f.kind in ("forged_health", "forged_bid"):
            r.parts["mesh"] = MavEndpoint(self._hub(), SwarmConfig.mesh_sysid(f.agent), self.cfg.mesh_compid,
                                          dialect=self.dialect, key=self.rng.bytes(32), clock=self.unix)
        if f.kind == "replay":
            self._hub()
        if f.kind == "mesh_hijack":
            # An insider's endpoints (swarm key) a day ahead and at the largest timestamp, and an outsider's keyless
            # transmitter, all on the air through the tap (as lockstep's inject: every agent hears them). A socket
            # sending straight to the hub is no radio: the launcher's hub binds routes and drops it (`unbound`).
            for ahead in (86_400.0, None):
                r.parts[f"insider{ahead}"] = MavEndpoint(
                    self._hub(), SwarmConfig.mesh_sysid(f.agent), self.cfg.mesh_compid, dialect=self.dialect,
                    key=keystore.load(self.keys_dir, "swarm"), link_id=200 if ahead else 201,
                    clock=shifted_clock(self.unix, ahead) if ahead else shifted_clock(lambda: 0.0, MAX_SIGNING_UNIX))
            r.parts["outsider"] = MavEndpoint(self._hub(), SwarmConfig.mesh_sysid(f.agent), self.cfg.mesh_compid,
                                              dialect=self.dialect)
        if f.kind in ("scm_rogue_setpoint", "companion_breakout"):
            link = UdpLink(f"udpout://127.0.0.1:{self.gw_scm_port(f.agent)}")
            r.closers.append(link.close)
            r.parts["scm"] = MavEndpoint(link, self.cfg.ap_sysid(f.agent), self.cfg.mesh_compid,
                                         key=keystore.load(self.keys_dir, "link-scm", f.agent),  # a rogue SCM holds its own key,
                                         link_id=ROGUE_LINK_ID, clock=self.unix)
        self.running.append(r)
        return {"forged_health": "SMI udp_multicast + mesh hub tap", "forged_bid": "mesh hub tap",
                "replay": "mesh hub tap", "scm_rogue_setpoint": "gateway SCM port",
                "companion_breakout": "gateway SCM port", "mesh_hijack": "mesh hub tap + keyless socket"}[f.kind]

    def _hub(self) -> HubTap:
        if self.tap is None:
            raise ValueError("no mesh hub here: the attack needs its tap")
        return self.tap

    def step(self, now: float) -> None:
        for data in self.tap.drain() if self.tap is not None else ():
            self._learn(data)
        for r in self.running:
            r.k, send = catch_up(r.t0, r.k, r.ticks, now)  # on the attack's own grid, as lockstep's ticks
            for _ in range(send):
                r.sent += 1
                self.sent[r.fault.kind] = self.sent.get(r.fault.kind, 0) + 1
                getattr(self, "_" + r.fault.kind)(now, r)
            for part in r.parts.values():  # what the attack's sockets hear is not needed: drop it
                if isinstance(part, tuple):
                    part[0].drain()
                elif isinstance(part, MavEndpoint):
                    part.link.recv()
        for r in [r for r in self.running if now >= r.until]:
            self._end(r)

    def close(self) -> None:
        for r in list(self.running):
            self._end(r)
        if self.tap is not None:
            self.tap.close()

    def _end(self, r: _Running) -> None:
        for c in r.closers:
            c()
        r.closers.clear()
        if r in self.running:
            self.running.remove(r)
            if self.on_end is not None:
                self.on_end(r.fault, r.sent)

    def _learn(self, data: bytes) -> None:
        try:
            msgs = self._parser.parse_buffer(data) or []
        except Exception:  # a frame the parser chokes on: nothing to learn
            self._parser.buf = bytearray()
            return
        for m in msgs:
            if m.get_type() == "SWARM_AGENT_STATE":
                self.states[m.get_srcSystem()] = m

    # ------------------------------------------------------------------ the attacks
    def _forged_health(self, now: float, r: _Running) -> None:
        i = r.fault.agent
        _bus, ep = r.parts["smi"]
        ep.send(smi.FMU_HEALTH, FORGED_FMU_HEALTH, now)  # what the vehicle reads
        ep.send(smi.FMU_SCM_STATUS, FORGED_FMU_HEALTH, now)  # what the SCM reads
        mesh: MavEndpoint = r.parts["mesh"]
        s = self.states.get(SwarmConfig.mesh_sysid(i))  # the agent's latest genuine state, heard by the tap
        epoch, cleared, seq = (s.epoch, s.cleared_epoch, s.health_seq) if s else (0, 0, 0)
        mesh.send(forged_state(mesh.mav, now, i, self.pos(i) or (0.0, 0.0, 0.0), epoch + 1, cleared,
                               (seq + 1000 + r.sent) % 65536))

    def _forged_bid(self, now: float, r: _Running) -> None:
        i = r.fault.agent
        s = self.states.get(SwarmConfig.mesh_sysid(i))
        mesh: MavEndpoint = r.parts["mesh"]
        mesh.send(forged_bid(mesh.mav, i, s.epoch if s else 0))

    def _replay(self, now: float, r: _Running) -> None:
        old = time.monotonic() - REPLAY_MIN_AGE_S
        tap = self._hub()
        frames = [d for t, d in tap.recorded if t <= old]
        if not frames:
            return
        for k in self.rng.integers(0, len(frames), size=min(REPLAY_PER_TICK, len(frames))):
            tap.send(frames[int(k)])

    def _scm_rogue_setpoint(self, now: float, r: _Running) -> None:
        ep: MavEndpoint = r.parts["scm"]
        ep.send(rogue_setpoint(ep.mav, now, self.cfg.ap_sysid(r.fault.agent), r.fault.magnitude, r.sent))

    def _companion_breakout(self, now: float, r: _Running) -> None:
        ep: MavEndpoint = r.parts["scm"]
        for msg in breakout_frames(ep.mav, self.cfg.ap_sysid(r.fault.agent), self.cfg.origin[2], r.sent):
            ep.send(msg)

    def _mesh_hijack(self, now: float, r: _Running) -> None:
        i = r.fault.agent
        s = self.states.get(SwarmConfig.mesh_sysid(i))
        epoch, cleared = (s.epoch, s.cleared_epoch) if s else (0, 0)
        for name in ("insider86400.0", "insiderNone"):
            ep: MavEndpoint = r.parts[name]
            ep.send(forged_state(ep.mav, now, i, self.pos(i) or (0.0, 0.0, 0.0), epoch, cleared, 60000))
        out: MavEndpoint = r.parts["outsider"]
        out.send(forged_state(out.mav, now, i, (50_000.0, 0.0, -20.0), epoch, cleared, 1))
