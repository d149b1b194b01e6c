"""The companion's (SCM's) port on the SMI: read the FMU's health vector, send the SCM heartbeat.

    port = ScmPort(bus, auth, agent_id)
    port.step(now, state=fsm_state_code, mesh_hb_age=age_s_or_None)   # every companion tick
    port.health            -> HealthVector | None   (None until the first authentic FMU_HEALTH)
    port.health_t          -> float | None          (arrival time of the latest FMU_HEALTH)
    port.health_changed_t  -> float | None          (when the vector last changed: propagation stamp)
    port.failed_motor      -> int                   (1..6, 0 = none)
    port.faults            -> swarm_proto.health.Fault flags
    port.supervision       -> swarm_proto.supervision.Supervision | None (what the FMU currently imposes)
    port.attestation       -> attestation.Attestation | None (the FMU's latest signed health, to relay)
    port.on_health         = callback(now, HealthVector) on every change (optional)

The SCM reads only what the FMU addresses to it under the FMU-SCM key (FMU_SCM_STATUS, FMU_ATTEST_A/B):
it holds no key of the frames the FMU and the vehicle exchange, so it can neither forge nor replay them.

`step` polls and sends the heartbeat at the DBC cycle (SCM_HEARTBEAT, 50 ms); `poll(now)` and
`send_heartbeat(now, ...)` are there to do the two separately. The heartbeat must come from the
SCM's own main loop, not from a side thread: it is how the FMU notices a crashed or frozen SCM
(paper §IV-A). `mesh_hb_age` is the age (s) of the last valid mesh heartbeat from any neighbour,
None while the SCM has no neighbour; the FMU's C_comm uses it for t - t_last_hb > TAU_TIMEOUT.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from sitl_core.secoc import SmiAuth
from sitl_core.smi_bus import SmiBus
from sitl_core.smi_endpoint import SmiEndpoint
from swarm_proto import attestation, smi
from swarm_proto.health import Fault, HealthVector
from swarm_proto.smi import Sigma
from swarm_proto.supervision import Action, Supervision


class ScmPort:
    def __init__(self, bus: SmiBus, auth: SmiAuth, agent_id: int) -> None:
        self.agent_id = agent_id
        self.ep = SmiEndpoint(bus, auth, accept={smi.FMU_SCM_STATUS, smi.FMU_ATTEST_A, smi.FMU_ATTEST_B})
        self.attestation: attestation.Attestation | None = None
        self._attest_a: dict[str, float] | None = None
        self.health: HealthVector | None = None
        self.health_t: float | None = None
        self.health_changed_t: float | None = None
        self.faults = Fault.NONE
        self.failed_motor = 0
        self.supervision: Supervision | None = None
        self.on_health: Callable[[float, HealthVector], None] | None = None
        self._counter = 0
        self._cycle = self.ep.codec.layout(smi.SCM_HEARTBEAT).cycle_s
        self._next_hb = -math.inf

    def step(self, now: float, state: int = 0, mesh_hb_age: float | None = None) -> None:
        self.poll(now)
        if now + 1e-9 >= self._next_hb:
            self._next_hb = now + self._cycle
            self.send_heartbeat(now, state, mesh_hb_age)

    def poll(self, now: float) -> None:
        for name, v in self.ep.poll(now):
            if name == smi.FMU_SCM_STATUS:
                self._status(now, v)
            elif name == smi.FMU_ATTEST_A:
                self._attest_a = v
            elif name == smi.FMU_ATTEST_B:
                a = self._attest_a
                if a is not None and int(a["HealthSeq"]) & 0xFFFF == int(v["SeqLo"]):
                    words = [int(a[f"Sig{i:02d}"]) for i in range(8)] + [int(v[f"Sig{i:02d}"]) for i in range(8, 16)]
                    self.attestation = attestation.Attestation(
                        int(a["Agent"]), int(a["SigmaNav"]), int(a["SigmaProp"]), int(a["SigmaComm"]), int(a["ModeCmd"]),
                        int(a["FailedMotor"]), int(a["SocPct"]), int(a["HealthSeq"]), int(a["TimeS"]), int(a["TimeMs"]),
                        int(v["PosN"]), int(v["PosE"]), attestation.from_words(words))

    def _status(self, now: float, v: dict[str, float]) -> None:
        vec = HealthVector(Sigma(int(v["SigmaNav"])), Sigma(int(v["SigmaProp"])), Sigma(int(v["SigmaComm"])))
        flags = int(v["FaultFlags"]) | int(v["FaultFlagsHi"]) << 16  # rows 0..15 and 16..31
        self.faults = Fault(flags & sum(int(f) for f in Fault))
        self.failed_motor = int(v["FailedMotor"])
        if vec != self.health:
            self.health_changed_t = now
            if self.on_health is not None:
                self.on_health(now, vec)
        self.health, self.health_t = vec, now
        mode = int(v["ModeCmd"])
        self.supervision = Supervision(
            mode=Action(mode) if mode in Action._value2member_map_ else Action.NONE,
            envelope=bool(v["EnvelopeActive"]), v_safe=v["VSafe"], allocation=bool(v["AllocActive"]),
            motor_mask=int(v["MotorMask"]), rtb_alt=v["RtbAlt"],
        )

    def send_heartbeat(self, now: float, state: int = 0, mesh_hb_age: float | None = None) -> None:
        self._counter = (self._counter + 1) % 256
        age = smi.NOT_AVAILABLE_U16 if mesh_hb_age is None else min(mesh_hb_age * 1000.0, smi.NOT_AVAILABLE_U16 - 1)
        self.ep.send(smi.SCM_HEARTBEAT, {"Counter": self._counter, "State": state & 0xFF, "MeshHbAgeMs": age}, now)

    def close(self) -> None:
        self.ep.close()
