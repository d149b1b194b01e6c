"""The SMI facts have one reader (swarm_proto.smi) and one source (swarm_proto/smi.dbc): every cycle time
and VAL_ table is read independently from the DBC here (cantools, straight from the file) and compared
with what the package hands out and what the code uses (issue 9)."""

from __future__ import annotations

import cantools
from cantools.database.can import Database

from companion.health import Sigma as CompanionSigma
from fmu_gateway.health import Sigma as FmuSigma
from sim_bridge.api import Allocation
from sitl_core.smi_endpoint import default_codec
from swarm_proto import smi
from swarm_proto.supervision import Action
from swarm_proto.vehicle import FlightMode

DB = cantools.database.load_file(str(smi.DBC_PATH))
assert isinstance(DB, Database)


def _table(frame: str, signal: str) -> dict[str, int]:
    choices = DB.get_message_by_name(frame).get_signal_by_name(signal).choices or {}
    return {str(v): int(k) for k, v in choices.items()}


def test_every_value_table_of_the_dbc_is_one_enum_of_the_package() -> None:
    tables = {(m.name, s.name) for m in DB.messages for s in m.signals if s.choices}
    assert tables == set(smi.VALUE_ENUMS)  # none missing, none invented
    for (frame, signal), enum_cls in smi.VALUE_ENUMS.items():
        assert {e.name: e.value for e in enum_cls} == _table(frame, signal), (frame, signal)
        assert smi.value_table(frame, signal) == _table(frame, signal)


def test_every_cycle_time_of_the_dbc_is_what_the_package_and_the_codec_use() -> None:
    want = {m.name: (m.cycle_time or 0) / 1000.0 for m in DB.messages}
    assert smi.cycle_times() == want
    codec = default_codec()
    for name, cycle in want.items():
        assert smi.cycle_s(name) == cycle
        assert codec.layout(name).cycle_s == cycle  # the send periods of the monitor, SMI node and SCM port


def test_the_codes_enums_are_the_dbc_tables() -> None:
    sigma = {e.name: e.value for e in smi.Sigma}
    assert {e.name: e.value for e in FmuSigma} == sigma
    assert FmuSigma is smi.Sigma  # the FMU reads the package's too (no copy in fmu_gateway/health.py)
    assert CompanionSigma is smi.Sigma  # the companion reads the package's
    mode_cmd = {a.name: a.value for a in Action if a.name in smi.ModeCmd.__members__}
    assert mode_cmd == {e.name: e.value for e in smi.ModeCmd}  # the flight-mode actions ModeCmd carries
    assert [m.name for m in FlightMode] == [m.name for m in smi.FcsMode]  # FCS_STATUS.Mode names the modes
    assert [a.name.upper() for a in Allocation] == [a.name for a in smi.AllocationCode]


def test_the_codec_reads_the_one_database_of_the_package() -> None:
    assert smi.SmiCodec().db is smi.database()
    assert smi.DBC_PATH.parent.name == "swarm_proto"  # shipped with the package (pyproject package-data)
