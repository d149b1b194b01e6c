"""companion.smi_port: the SCM's SMI port reads every fault row the FMU sends it (FaultFlags + FaultFlagsHi).

FMU_SCM_STATUS carries the rows in two 16-bit signals (rows 0..15 in FaultFlags, 16..31 in FaultFlagsHi);
the port must put both together, or the SCM never learns of SOC_MISMATCH, GEOFENCE, GNSS_CHANNEL or
NAV_INCONSISTENT.
"""

from __future__ import annotations

from fmu_rig import SCM_KEY, Rig

from companion.smi_port import ScmPort
from sitl_core.secoc import SmiAuth
from sitl_core.smi_bus import open_smi_bus
from sitl_core.smi_endpoint import SmiEndpoint
from swarm_proto import smi
from swarm_proto.faults import FaultKind
from swarm_proto.health import Fault

ALL_ROWS = sum(int(f) for f in Fault)


def test_every_fault_row_the_fmu_sends_reaches_the_scm() -> None:
    url = "local://scm-port-rows"
    fmu = SmiEndpoint(open_smi_bus(url), SmiAuth({"smi-scm": SCM_KEY}, 0))
    port = ScmPort(open_smi_bus(url), SmiAuth({"smi-scm": SCM_KEY}, 0), 0)
    assert ALL_ROWS >> 16, "the test needs rows above 15"
    for k, rows in enumerate((ALL_ROWS, int(Fault.SOC_MISMATCH), int(Fault.RPM_MISMATCH | Fault.NAV_INCONSISTENT))):
        now = 0.1 * (k + 1)
        # as SafetyMonitor._publish_scm sends it: rows & 0xFFFF in FaultFlags, rows >> 16 in FaultFlagsHi
        assert fmu.send_seq(smi.FMU_SCM_STATUS, [0, 1, 0, 0, rows & 0xFFFF, 0, 0, 0, 0, 0.0, 0.0, k, rows >> 16], now)
        port.poll(now)
        assert int(port.faults) == rows
    fmu.close()
    port.close()


def test_a_state_of_charge_mismatch_is_named_to_the_scm() -> None:
    rig = Rig().fly()
    rig.v.inject_fault(FaultKind.SOC_WRONG, 0, 0.6)  # the gauge jumps to 60 % of a nearly full pack (F5)
    rig.run(2.0)
    assert Fault.SOC_MISMATCH in rig.fmu.report.faults
    assert Fault.SOC_MISMATCH in rig.scm.faults  # row 16: FaultFlagsHi bit 0
    rig.close()
