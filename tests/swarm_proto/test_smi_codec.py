"""The SMI DBC and its compiled codec: same bytes and values as cantools, priorities as designed."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm_proto import smi
from swarm_proto.errors import SmiCodecError

CODEC = smi.SmiCodec()
REF = smi.CantoolsCodec(CODEC.db)
FD_LENGTHS = {0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64}


def test_every_frame_is_can_fd_with_a_trailer_slot() -> None:
    for msg in CODEC.db.messages:
        assert msg.is_fd, msg.name
        assert msg.length in FD_LENGTHS
        assert not msg.is_extended_frame
        names = {s.name for s in msg.signals}
        assert set(smi.SEC_SIGNALS) <= names


def test_safety_commands_win_arbitration() -> None:
    ids = {m.name: m.frame_id for m in CODEC.db.messages}
    assert ids[smi.FMU_SUPERVISORY] == min(ids.values())
    fmu_out = [ids[n] for n in (smi.FMU_SUPERVISORY, smi.FMU_HEALTH, smi.FMU_HEARTBEAT)]
    modules = [ids[n] for n in (smi.SCM_HEARTBEAT, smi.FCS_STATUS, smi.MOTOR_RPM, smi.BATTERY, smi.GNSS, smi.LINK)]
    assert max(fmu_out) < min(modules)


def test_cycle_times_come_from_the_dbc() -> None:
    assert CODEC.layout(smi.MOTOR_RPM).cycle_s == pytest.approx(1 / 250)
    assert CODEC.layout(smi.BATTERY).cycle_s == pytest.approx(1 / 50)
    assert CODEC.layout(smi.GNSS).cycle_s == pytest.approx(0.1)


def _values_for(name: str) -> st.SearchStrategy[dict[str, float]]:
    msg = CODEC.db.get_message_by_name(name)
    parts = {}
    for sig in msg.signals:
        if sig.name in smi.SEC_SIGNALS:
            continue
        lo, hi = (-(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1) if sig.is_signed else (0, (1 << sig.length) - 1)
        if sig.minimum is not None:  # cantools (strict) refuses values outside the DBC range
            lo = max(lo, round((sig.minimum - sig.offset) / sig.scale))
        if sig.maximum is not None:
            hi = min(hi, round((sig.maximum - sig.offset) / sig.scale))
        parts[sig.name] = st.integers(lo, hi).map(lambda r, s=sig: r * s.scale + s.offset)
    return st.fixed_dictionaries(parts)


@settings(max_examples=60, deadline=None)
@given(data=st.data(), name=st.sampled_from([m.name for m in CODEC.db.messages]))
def test_compiled_codec_matches_cantools(data: st.DataObject, name: str) -> None:
    values = data.draw(_values_for(name))
    ours = CODEC.encode(name, values)
    assert ours == REF.encode(name, values)
    frame_id = CODEC.layout(name).frame_id
    got_name, got = CODEC.decode(frame_id, ours)
    ref_name, ref = REF.decode(frame_id, ours)
    assert got_name == ref_name == name
    assert got.keys() == ref.keys()
    for k in got:
        assert got[k] == pytest.approx(ref[k])


def test_out_of_range_values_saturate_instead_of_wrapping() -> None:
    raw = CODEC.encode(smi.MOTOR_RPM, {"RpmCmd1": 1e9, "RpmMeas1": -5.0, "RpmCmd2": float("nan")})
    _, vals = CODEC.decode(CODEC.layout(smi.MOTOR_RPM).frame_id, raw)
    assert vals["RpmCmd1"] == 65535 and vals["RpmMeas1"] == 0 and vals["RpmCmd2"] == smi.NOT_AVAILABLE_U16


def test_bad_frames_raise_codec_errors() -> None:
    with pytest.raises(SmiCodecError):
        CODEC.decode(0x7FF, b"\x00" * 10)
    with pytest.raises(SmiCodecError):
        CODEC.decode(CODEC.layout(smi.BATTERY).frame_id, b"\x00" * 3)
    with pytest.raises(SmiCodecError):
        CODEC.layout("NO_SUCH_FRAME")


def test_hot_path_encode_refuses_a_sequence_of_the_wrong_length() -> None:
    lay = CODEC.layout(smi.MOTOR_RPM)
    seq = [100.0] * len(lay.fields)
    assert CODEC.encode_seq(lay, seq) == CODEC.encode(smi.MOTOR_RPM, dict(zip(lay.names, seq, strict=True)))  # type: ignore[attr-defined]
    for bad in (seq[:-1], [*seq, 1.0]):
        with pytest.raises(ValueError):
            CODEC.encode_seq(lay, bad)
