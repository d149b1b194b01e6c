"""Protocol facts live in smi.dbc only: every cycle time and enum the code uses equals the DBC's (issue 9)."""

from __future__ import annotations

import cantools

from companion.health import Sigma as CompanionSigma
from fmu_gateway.health import CYCLE_FRAME, HealthDeriver, Sigma, dbc_cycles
from fmu_gateway.params import FmuParams
from swarm_proto import smi
from swarm_proto.supervision import Action

DB = cantools.database.load_file(str(smi.DBC_PATH))


def test_staleness_limits_are_the_dbc_cycle_times() -> None:
    want = {g: DB.get_message_by_name(f).cycle_time / 1000.0 for g, f in CYCLE_FRAME.items()}
    assert dbc_cycles() == want
    assert HealthDeriver(FmuParams(), 0.0).cycles == want  # the default of unit tests is the running one


def test_health_and_mode_enums_are_the_dbc_value_tables() -> None:
    for frame in (smi.FMU_HEALTH, smi.FMU_SCM_STATUS, smi.FMU_ATTEST_A):
        for sig in ("SigmaNav", "SigmaProp", "SigmaComm"):
            choices = DB.get_message_by_name(frame).get_signal_by_name(sig).choices
            if choices:  # every table present says the same
                assert {str(v): int(k) for k, v in choices.items()} == {s.name: s.value for s in Sigma}
    assert {s.name: s.value for s in Sigma} == {s.name: s.value for s in CompanionSigma}
    for frame in (smi.FMU_SUPERVISORY, smi.FMU_SCM_STATUS):
        table = {str(v): int(k) for k, v in DB.get_message_by_name(frame).get_signal_by_name("ModeCmd").choices.items()}
        modes = (Action.NONE, Action.HOLD, Action.RTB, Action.LAND)  # the flight-mode actions ModeCmd carries
        assert table == {a.name: a.value for a in modes}


def test_every_frame_has_a_trust_boundary_and_the_scm_sends_only_its_heartbeat() -> None:
    codec = smi.SmiCodec()
    assert set(codec.boundary_of.values()) == {"smi-core", "smi-scm"}
    scm_sent = {m.name for m in DB.messages if "SCM" in m.senders}
    assert scm_sent == {smi.SCM_HEARTBEAT} and codec.layout(smi.SCM_HEARTBEAT).boundary == "smi-scm"
    for m in DB.messages:  # what the SCM may read is under its key; what the vehicle obeys is not
        lay = codec.layout(m.name)
        if m.name in (smi.FMU_SCM_STATUS, smi.FMU_ATTEST_A, smi.FMU_ATTEST_B):
            assert lay.boundary == "smi-scm"
        if m.name in (smi.FMU_SUPERVISORY, smi.FMU_HEARTBEAT, smi.FMU_HEALTH, smi.MOTOR_RPM, smi.FCS_STATUS):
            assert lay.boundary == "smi-core"
