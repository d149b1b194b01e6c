"""One agent's flight core + FMU + SCM port on one in-process SMI, stepped in lockstep.

Order per physics step (the lockstep world should use the same): vehicle.step → SmiNode.step →
SafetyMonitor.step → ScmPort.step.
"""

from __future__ import annotations

import itertools
import math

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from companion.smi_port import ScmPort
from fmu_gateway.geofence import Geofence
from fmu_gateway.monitor import SafetyMonitor
from fmu_gateway.params import FmuParams
from sim_bridge.smi_node import SmiNode
from sim_bridge.vehicle import Vehicle
from sitl_core.secoc import SmiAuth
from sitl_core.smi_bus import open_smi_bus

KEY = bytes(range(16))  # the FMU <-> vehicle boundary (smi-core)
SCM_KEY = bytes(range(16, 32))  # the FMU <-> SCM boundary (smi-scm)
ATTEST_KEY = Ed25519PrivateKey.from_private_bytes(bytes(range(32)))  # the FMU's own signing key
_ids = itertools.count()


class Rig:
    def __init__(self, scheme: str = "local", seed: int = 1, params: FmuParams | None = None, agent: int = 0,
                 fence: Geofence | None = None) -> None:
        url = f"{scheme}://rig{next(_ids)}"
        self.url = url
        self.params = params or FmuParams()
        self.v = Vehicle(sysid=agent + 1, seed=seed)
        # Each node holds only the keys of its own trust boundaries, as in a run.
        self.node = SmiNode(self.v, open_smi_bus(url), SmiAuth({"smi-core": KEY}, agent), agent, self.params.FMU_HB_TIMEOUT)
        self.fmu = SafetyMonitor(agent, open_smi_bus(url), SmiAuth({"smi-core": KEY, "smi-scm": SCM_KEY}, agent),
                                 self.params, attest_key=ATTEST_KEY, epoch_unix=1.8e9, fence=fence)
        self.scm = ScmPort(open_smi_bus(url), SmiAuth({"smi-scm": SCM_KEY}, agent), agent)
        self.scm_alive = True
        self.mesh_age: float | None = None
        self.max_tilt_deg = 0.0
        self.extra: list[object] = []  # callables(t) stepped after the FMU (attackers, floods)

    @property
    def t(self) -> float:
        return self.v.state.t

    def tick(self) -> None:
        self.v.step()
        st = self.v.state
        t = st.t
        self.node.step(t)
        for f in self.extra:
            f(t)  # type: ignore[operator]
        self.fmu.step(t)
        if self.scm_alive:
            self.scm.step(t, 1, self.mesh_age)
        tilt = math.degrees(max(abs(st.euler[0]), abs(st.euler[1])))
        if tilt > self.max_tilt_deg:
            self.max_tilt_deg = tilt

    def run(self, seconds: float) -> Rig:
        for _ in range(int(round(seconds / self.v.dt))):
            self.tick()
        return self

    def fly(self, alt: float = 10.0) -> Rig:
        self.run(0.5)
        self.v.arm()
        self.v.takeoff(alt)
        for _ in range(int(20.0 / self.v.dt)):
            self.tick()
            st = self.v.state
            if -st.pos_ned[2] > alt - 0.3 and abs(st.vel_ned[2]) < 0.3:
                break
        self.run(1.0)
        self.max_tilt_deg = 0.0
        return self

    def close(self) -> None:
        for n in (self.node, self.fmu, self.scm):
            n.close()
