"""The health vector H_i = <sigma_nav, sigma_prop, sigma_comm> and the FMU's fault rows, as the SMI carries them.

The vocabulary the FMU and the SCM share (FMU_HEALTH, FMU_SCM_STATUS): `Sigma` is the DBC's SigmaNav/Prop/Comm
table (`swarm_proto.smi`), `Fault` the bits of FaultFlags (rows 0..15) and FaultFlagsHi (rows 16..31). Which
row degrades which component is the FMU's policy (`fmu_gateway.health.FAULT_EFFECT`, `health_vector`).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from swarm_proto.smi import Sigma


class Fault(enum.IntFlag):
    """Atomic fault rows; the value is the bit in FMU_HEALTH.FaultFlags."""

    NONE = 0
    RPM_MISMATCH = 1 << 0
    V_CRIT = 1 << 1
    HDOP = 1 << 2
    HB_TIMEOUT = 1 << 3
    SNR = 1 << 4
    STALE_MOTORS = 1 << 5
    STALE_BATTERY = 1 << 6
    STALE_GNSS = 1 << 7
    STALE_LINK = 1 << 8
    STALE_FCS = 1 << 9
    FCS_FAULT = 1 << 10
    GNSS_FIX = 1 << 11
    SCM_LOST = 1 << 12  # set by the SCM watchdog (contracts), shown in the same flags
    ROTOR_DIVERGENCE = 1 << 13  # rotation the reported rotor speeds do not explain, with a current step
    FC_OUTPUT = 1 << 14  # the flight computer's motor outputs disagree with its own rate law (CMD/MON)
    MOTOR_STUCK_ON = 1 << 15  # a motor above its command (runaway), or commanded off (masked) and still turning
    SOC_MISMATCH = 1 << 16  # FHA F5: the gauge's SoC disagrees with the charge drawn since the first report,
    # or the pack's open-circuit voltage (V + I R_int) with every charge between the gauge's and that count's
    GEOFENCE = 1 << 17  # H-01: the NAV solution within FMU_GF_MARGIN of the fence's edge or beyond it
    GNSS_CHANNEL = 1 << 18  # F2: one GNSS channel lost (excluded or no fix), flying on the other (nav_consistency)
    NAV_INCONSISTENT = 1 << 19  # F2: no consistent GNSS channel left (both lost, or a disagreement not resolved)


@dataclass(frozen=True)
class HealthVector:
    nav: Sigma = Sigma.NOMINAL
    prop: Sigma = Sigma.NOMINAL
    comm: Sigma = Sigma.NOMINAL

    def as_list(self) -> list[str]:
        """The summary.json form: ["NOMINAL", "DEGRADED", "NOMINAL"]."""
        return [self.nav.name, self.prop.name, self.comm.name]

    @property
    def nominal(self) -> bool:
        return self.nav == self.prop == self.comm == Sigma.NOMINAL
