"""Agent X's own scenario faults under compose, played by X's own nodes (issue 9).

`swarm-sitl node sim_bridge|companion --agent X --runs R` runs one of X's components in its process; when
the scenario has faults for X, a thread of the node also runs swarm_sitl.executor's ScenarioExecutor for
X's `[[faults]]` alone, on the run's shared clock (simulated = speed x wall seconds since the epoch the
world wrote into the node's start file). Two ports split X's faults by who can play them:

`VehicleNodeFaults`, in X's vehicle node (it lives the whole run, so X's later faults fire after a
silenced companion), every kind but the companion's own attacks and lies:

    inject_vehicle_fault   MAV_CMD_INJECT_FAILURE from sysid 250 to the vehicle's own API link (udpin),
                           from inside the agent's namespace (127.0.0.1), after SYS_FAILURE_EN = 1; resent
                           until a COMMAND_ACK (realtime.InjectionRetry, the launcher's)
    silence                <run>/control/<X.companion>: the companion node sends itself SIGKILL or SIGSTOP
                           (swarm_sitl.node.obey_control)
    set_mesh_loss, start_attack
                           not played: the mesh is unicast between the companions (no hub to drop or tap
                           frames), the mesh attacks need the hub's tap; each says so in a
                           world/fault_injection with via "none"
    events                 <run>/events/<X>.world.jsonl

`CompanionNodeFaults`, in X's companion node (it holds X's link-scm key, as the rogue software would),
COMPANION_KINDS only: rt_attacks.GATEWAY_ATTACKS (scm_rogue_setpoint, companion_breakout), the launcher's
RtAttacker without a hub, sending to the gateway's SCM port on 127.0.0.1; and the companion's own lies
(lying_companion, lying_position), which the companion process tells itself once the node writes
<run>/control/<X.companion.lie>.<ns>, one file per lie (swarm_sitl.companion_lie, the class lockstep's Attacker runs; its claims in
another agent's name go to the mesh peers); events in <run>/events/<X>-scm.world.jsonl (the lie's
attack_end: the companion's own <X>.scm.jsonl).

The world merges those files with every other: the summary derives the faults from them as in lockstep.
The vehicle node's socket is one more peer of the API link (which answers its 8 latest senders): a MAVSDK
client on that port keeps its stream.
"""

from __future__ import annotations

import contextlib
import math
import socket
import time
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from pymavlink.dialects.v20 import common as mavlink2

from sitl_core.keys import KeyMaterialError
from swarm_proto.errors import UserError
from swarm_sitl.companion_lie import COMPANION_LIES, write_lie
from swarm_sitl.executor import ScenarioExecutor
from swarm_sitl.gcs_relay import (
    LAUNCHER_COMPID,
    LAUNCHER_SYSID,
    MAX_DRAIN,
    Telemetry,
    failure_enable_msg,
    inject_failure_msg,
    note_reply,
)
from swarm_sitl.realtime import (
    INJECT,
    SIGNAL_FAULTS,
    InjectionRetry,
    Ports,
    failure_args,
    lie_control,
    part_folder,
)
from swarm_sitl.rt_attacks import GATEWAY_ATTACKS
from swarm_sitl.runfolder import EventLog
from swarm_sitl.scenario import FaultSpec, Scenario, agent_id

ENABLE_PERIOD_S = 0.1  # wall: PARAM_SET SYS_FAILURE_EN until the vehicle says it is 1 ...
ENABLE_MAX_TRIES = 50  # ... at most this many times (as the launcher)
REPLY_MSGIDS = {22, 77}  # PARAM_VALUE, COMMAND_ACK: the only replies parsed (the API stream is not)
NO_MESH = "not on the mesh under compose: the mesh is unicast between the companions (no hub to drop frames)"
NO_ATTACK = "not supported under compose: the attack needs the mesh hub's tap"
COMPANION_KINDS = GATEWAY_ATTACKS | COMPANION_LIES  # what the agent's companion node plays


def _msgid(data: bytes) -> int | None:
    """The message id of a MAVLink 1/2 datagram (None: not a frame start)."""
    if len(data) >= 10 and data[0] == 0xFD:
        return int.from_bytes(data[7:10], "little")
    if len(data) >= 6 and data[0] == 0xFE:
        return data[5]
    return None


class VehicleCommand:
    """The node's MAVLink socket to its vehicle's API link (a udpin URL: HOST:PORT, 0.0.0.0 is 127.0.0.1)."""

    def __init__(self, api_url: str | None, sysid: int) -> None:
        parts = urlsplit(api_url or "")
        if parts.scheme != "udpin" or parts.port is None:
            raise UserError(f"--api-url {api_url!r}: the node injects its agent's vehicle faults over the API link, "
                            "which must then be udpin://HOST:PORT")
        host = parts.hostname or "127.0.0.1"
        self.dest = ("127.0.0.1" if host in ("0.0.0.0", "") else host, parts.port)
        self.sysid = sysid
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1" if self.dest[0] == "127.0.0.1" else "0.0.0.0", 0))
        self.sock.setblocking(False)
        self.mav = mavlink2.MAVLink(None, srcSystem=LAUNCHER_SYSID, srcComponent=LAUNCHER_COMPID)
        self._parser = mavlink2.MAVLink(None)
        self._parser.robust_parsing = True
        self.replies = Telemetry()  # failure_injection_enabled, acks

    def poll(self) -> None:
        for _ in range(MAX_DRAIN):
            try:
                data = self.sock.recv(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue
            if _msgid(data) not in REPLY_MSGIDS:
                continue
            try:
                msgs = self._parser.parse_buffer(data) or []
            except Exception:  # noqa: BLE001 - a bad frame is dropped, never the node's problem
                self._parser.buf = bytearray()
                continue
            for m in msgs:
                note_reply(self.replies, m)

    def send(self, msg: Any) -> None:
        with contextlib.suppress(OSError):  # the vehicle is not up (yet): the retry sends again
            self.sock.sendto(msg.pack(self.mav), self.dest)

    def enable_failure_injection(self) -> None:
        self.send(failure_enable_msg(self.mav, self.sysid))

    def inject(self, f: FaultSpec) -> None:
        self.replies.acks.pop(mavlink2.MAV_CMD_INJECT_FAILURE, None)
        self.send(inject_failure_msg(self.mav, self.sysid, *failure_args(f)))

    def close(self) -> None:
        self.sock.close()


class NodeFaults:
    """What both ports share: the executor over `faults` (agent `agent`'s), the run's clock, the event file.
    `step()` from a node thread; a port method the subclass does not play says so."""

    def __init__(self, faults: list[FaultSpec], agent: int, run_dir: Path, start_file: Path, speed: float,
                 events_name: str) -> None:
        self.agent, self.run_dir, self.start_file, self.speed = agent, run_dir, start_file, speed
        self.executor = ScenarioExecutor(faults, self, agents=[agent])
        self.events = EventLog(run_dir / "events" / events_name)
        self.epoch_unix = math.inf

    def now(self) -> float:
        return (time.time() - self.epoch_unix) * self.speed

    def step(self) -> None:
        if self.epoch_unix == math.inf:
            try:
                self.epoch_unix = float(self.start_file.read_text(encoding="ascii"))
            except (OSError, ValueError):
                return  # the world has not given the epoch yet
        now = self.now()
        if now >= 0:
            self._tick(now)

    def _tick(self, now: float) -> None:
        self.executor.step(now)

    def close(self) -> None:
        self.events.close()

    def emit(self, t: float, agent: int | None, event: str, **fields: Any) -> None:
        self.events.emit(max(0.0, t), agent, event, source="world", **fields)

    def _not_here(self, f: FaultSpec, why: str) -> None:
        self.emit(self.now(), f.agent, "fault_injection", kind=f.kind, via="none", result=why)

    def inject_vehicle_fault(self, f: FaultSpec) -> None:
        self._not_here(f, "not played by this node")

    def set_mesh_loss(self, f: FaultSpec) -> None:
        self._not_here(f, NO_MESH)

    def silence(self, f: FaultSpec) -> None:
        self._not_here(f, "not played by this node")

    def start_attack(self, f: FaultSpec) -> None:
        self._not_here(f, NO_ATTACK)


class VehicleNodeFaults(NodeFaults):
    """Agent `agent`'s faults but GATEWAY_ATTACKS, from its vehicle node (module docstring)."""

    def __init__(self, sc: Scenario, agent: int, run_dir: Path, start_file: Path, speed: float,
                 api_url: str | None) -> None:
        super().__init__([f for f in sc.faults if f.kind not in COMPANION_KINDS], agent, run_dir, start_file, speed,
                         f"{agent_id(agent)}.world.jsonl")
        vehicle_faults = any(f.is_vehicle_fault for f in self.executor.pending)
        self.vehicle = VehicleCommand(api_url, agent + 1) if vehicle_faults else None
        self.injections = InjectionRetry(self._inject, self._ack, self.emit, speed)
        self._enable_tries = 0
        self._enable_sent = -math.inf

    @staticmethod
    def wanted(sc: Scenario, agent: int) -> bool:
        return any(f.agent == agent and f.kind not in COMPANION_KINDS for f in sc.faults)

    def _tick(self, now: float) -> None:
        if self.vehicle is not None:
            self.vehicle.poll()
            mono = time.monotonic()
            if (not self.vehicle.replies.failure_injection_enabled and self._enable_tries < ENABLE_MAX_TRIES
                    and mono - self._enable_sent >= ENABLE_PERIOD_S):
                self._enable_tries += 1
                self._enable_sent = mono
                self.vehicle.enable_failure_injection()
        self.executor.step(now)
        self.injections.step(now)

    def close(self) -> None:
        if self.vehicle is not None:
            self.vehicle.close()
        super().close()

    def inject_vehicle_fault(self, f: FaultSpec) -> None:
        if f.kind not in INJECT or self.vehicle is None:
            self._not_here(f, "not supported in real time (no MAV_CMD_INJECT_FAILURE unit for it)")
            return
        self.injections.start(f, self.now())

    def silence(self, f: FaultSpec) -> None:
        name, sig = f"{agent_id(f.agent)}.companion", SIGNAL_FAULTS[f.kind]
        control = part_folder(self.run_dir, "control", f"{agent_id(f.agent)}.vehicle") / name  # node.control_files
        tmp = control.with_name(f".{name}.fault.tmp")
        tmp.write_text(sig.name, encoding="ascii")
        tmp.replace(control)
        self.emit(self.now(), f.agent, "fault_injection", kind=f.kind, via=f"{sig.name} to {name} (control file)",
                  process=name)

    def _inject(self, f: FaultSpec) -> None:
        assert self.vehicle is not None
        self.vehicle.inject(f)

    def _ack(self, f: FaultSpec) -> int | None:
        assert self.vehicle is not None
        return self.vehicle.replies.acks.get(mavlink2.MAV_CMD_INJECT_FAILURE)


class CompanionNodeFaults(NodeFaults):
    """Agent `agent`'s COMPANION_KINDS, from its companion node with its own keys (module docstring)."""

    def __init__(self, sc: Scenario, agent: int, run_dir: Path, start_file: Path, speed: float,
                 keys_dir: str, ports: Ports | None = None) -> None:
        import numpy as np

        from companion.config import SwarmConfig
        from swarm_sitl.rt_attacks import RtAttacker

        super().__init__([f for f in sc.faults if f.kind in COMPANION_KINDS], agent, run_dir, start_file, speed,
                         f"{agent_id(agent)}-scm.world.jsonl")
        ports = ports or Ports()  # the layout of `swarm-sitl run`, which the agent's namespace uses (swarm_sitl.node)
        self.attacker = RtAttacker(Path(keys_dir), None, ports.gw_scm, ports.smi_url, lambda i: None,
                                   lambda: self.epoch_unix + self.now(),
                                   np.random.default_rng(sc.seed + 104729 + agent), SwarmConfig.from_scenario(sc),
                                   on_end=lambda f, n: self.emit(self.now(), f.agent, "attack_end", kind=f.kind, sent=n))

    @staticmethod
    def wanted(sc: Scenario, agent: int) -> bool:
        return any(f.agent == agent and f.kind in COMPANION_KINDS for f in sc.faults)

    def _tick(self, now: float) -> None:
        self.executor.step(now)
        self.attacker.step(now)

    def close(self) -> None:
        self.attacker.close()  # an attack still running ends here: its attack_end says how many ticks it sent
        super().close()

    def start_attack(self, f: FaultSpec) -> None:
        if f.kind in COMPANION_LIES:
            path = lie_control(self.run_dir, f.agent)
            write_lie(path, f)
            self.emit(self.now(), f.agent, "fault_injection", kind=f.kind,
                      via=f"control file {path.name} to {agent_id(f.agent)}.companion", duration_s=f.duration_s)
            return
        try:
            via = self.attacker.start(f, self.now())
        except (OSError, ValueError, KeyMaterialError) as exc:
            self._not_here(f, f"error: {exc}")
            return
        self.emit(self.now(), f.agent, "fault_injection", kind=f.kind, via=via, rate_hz=10, duration_s=f.duration_s)
