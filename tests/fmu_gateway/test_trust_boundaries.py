"""The SMI's trust boundaries (DESIGN §2, issue 8): the SCM, an attacker holding its own keys, cannot get
past the Safety Monitor on the SMI, and the FMU's attested health cannot be made up by anyone else.

Each test drives a real in-process CAN bus (python-can `local://`) with the real vehicle, SMI node, FMU
and SCM port of one agent (tests/fmu_gateway/fmu_rig.py), each holding only its own boundaries' keys."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from fmu_rig import ATTEST_KEY, KEY, SCM_KEY, Rig

from fmu_gateway.health import Sigma
from sitl_core.mav import MavEndpoint
from sitl_core.secoc import FV_MAX, SmiAuth, receiver_floor, wallclock_freshness
from sitl_core.smi_bus import open_smi_bus
from sitl_core.smi_endpoint import SmiEndpoint
from swarm_proto import attestation, smi
from swarm_proto.errors import SmiConfigError
from swarm_proto.faults import FaultKind
from swarm_proto.supervision import Action

FMU_PUB = ATTEST_KEY.public_key()


def _scm_keyring_endpoint(rig: Rig) -> SmiEndpoint:
    """What a hostile SCM can build: its own boundary key, used for any frame id (a raw keyring)."""
    return SmiEndpoint(open_smi_bus(rig.url), SmiAuth(SCM_KEY, 0, freshness_start=FV_MAX - 10))


def test_scm_keyring_cannot_protect_frames_of_the_fmu_vehicle_boundary() -> None:
    rig = Rig()
    ep = SmiEndpoint(open_smi_bus(rig.url), SmiAuth({"smi-scm": SCM_KEY}, 0))
    with pytest.raises(SmiConfigError, match="no key"):
        ep.send(smi.FMU_SUPERVISORY, {"ModeCmd": int(Action.NONE)}, 0.0)
    ep.send(smi.SCM_HEARTBEAT, {"Counter": 1, "State": 1, "MeshHbAgeMs": 0}, 0.0)  # its own frame: fine
    rig.close()
    ep.close()


def test_scm_forging_fmu_supervisory_at_max_freshness_does_not_lock_out_the_monitor() -> None:
    """Landed-tree probe: with the one shared SMI key, the SCM's FMU_SUPERVISORY at FV 2^48-1 made the
    vehicle reject every genuine FMU frame after it. Now it fails the vehicle's MAC check instead."""
    rig = Rig().fly()
    forger = _scm_keyring_endpoint(rig)
    forger.send(smi.FMU_SUPERVISORY, {"ModeCmd": int(Action.NONE), "Revision": 200}, rig.t)
    forger.send(smi.FMU_HEARTBEAT, {"Counter": 1, "State": 1}, rig.t)
    rig.run(0.2)
    assert rig.node.ep.rejected["bad_mac"] >= 2
    accepted = rig.node.ep.auth.accepted
    rig.v.inject_fault(FaultKind.GNSS_DEGRADE, 0, 8.0)
    rig.run(12.0)
    assert rig.node.ep.auth.accepted > accepted + 100  # genuine FMU frames still get through
    assert rig.fmu.supervision.mode is Action.LAND and rig.v.state.mode.name == "AUTO_LAND"
    rig.close()
    forger.close()


def test_scm_forging_vehicle_frames_is_refused_by_the_fmu() -> None:
    rig = Rig().fly()
    forger = _scm_keyring_endpoint(rig)
    meas = {f"RpmMeas{i}": 0.0 for i in range(1, 7)}
    for _ in range(5):
        forger.send(smi.MOTOR_RPM, {**{f"RpmCmd{i}": 5000.0 for i in range(1, 7)}, **meas}, rig.t)
        rig.run(0.02)
    assert rig.fmu.counters.rejected["bad_mac"] >= 5
    rig.run(1.0)
    assert rig.fmu.vector.prop is Sigma.NOMINAL and not rig.fmu.detections  # the lie changed nothing
    rig.close()
    forger.close()


def test_scm_reads_only_its_own_frames_and_the_vehicle_never_takes_them() -> None:
    rig = Rig().fly()
    assert rig.scm.health is not None and rig.scm.supervision is not None
    # The SCM port skips the FMU <-> vehicle frames before any crypto (it has no key for them) ...
    assert rig.scm.ep.ignored > 0 and rig.scm.ep.rejected_total == 0
    # ... and the vehicle's node never accepts a frame of the SCM's boundary, even one the FMU sent.
    scm_ids = {lay.frame_id for lay in rig.node.ep.codec.layouts.values() if lay.boundary == "smi-scm"}
    assert scm_ids >= {rig.node.ep.codec.layout(smi.FMU_SCM_STATUS).frame_id}
    assert not any(rig.node.ep.auth.holds(i) for i in scm_ids)
    rig.close()


def test_a_fresh_receiver_refuses_an_hour_old_recording() -> None:
    old = SmiAuth({"smi-core": KEY}, 0, freshness_start=wallclock_freshness() - 3600 * 100_000)
    codec = SmiEndpoint(open_smi_bus("local://rec-old"), old).codec
    lay = codec.layout(smi.FMU_SUPERVISORY)
    old.bind(codec.boundary_of)
    frame = old.protect(lay.frame_id, codec.encode(smi.FMU_SUPERVISORY, {"ModeCmd": 0}))
    rx = SmiAuth({"smi-core": KEY}, 0, min_first_freshness=receiver_floor)
    rx.bind(codec.boundary_of)
    assert rx.check(lay.frame_id, frame, lay.auth_len) == (None, "stale_first")


def test_frames_longer_than_the_dbc_length_are_refused() -> None:
    tx, rx = SmiAuth(KEY, 0), SmiAuth(KEY, 0)
    frame = tx.protect(0x10, bytes(10))
    assert rx.check(0x10, frame + bytes(8), 10) == (None, "length")
    assert rx.check(0x10, frame, 10)[0] == bytes(10)


# ------------------------------------------------------------------------------------- attestation
def test_the_scm_receives_a_verifiable_attestation_that_follows_the_fmu() -> None:
    rig = Rig().fly()
    att = rig.scm.attestation
    assert att is not None and attestation.verify(att, FMU_PUB)
    assert att.sigmas == (0, 0, 0) and att.agent == 0
    rig.v.inject_fault(FaultKind.MOTOR_EFFICIENCY, 5, 0.4)
    rig.run(0.5)
    later = rig.scm.attestation
    assert later is not None and later.seq > att.seq and later.unix > att.unix
    assert later.sigmas == (0, int(Sigma.DEGRADED), 0) and later.failed_motor == 5
    assert attestation.verify(later, FMU_PUB)
    # A companion that edits the attestation (claims NOMINAL again) breaks the signature.
    lie = dataclasses.replace(later, sigma_prop=0, failed_motor=0)
    assert not attestation.verify(lie, FMU_PUB)
    rig.close()


def test_the_attestation_carries_the_fmus_own_navigation_solution_signed() -> None:
    """PosN/PosE (FMU_ATTEST_B): the NAV solution the FMU fences on, to the cm, signed with the rest; a companion
    that moves it (to bid from elsewhere) breaks the signature; no NAV frame, or a non-finite one: none attested."""
    rig = Rig().fly()
    att = rig.scm.attestation
    assert att is not None and attestation.verify(att, FMU_PUB) and att.position is not None
    s = rig.fmu.signals
    assert s.nav_t is not None and abs(att.position[0] - s.pos_n) < 0.5 and abs(att.position[1] - s.pos_e) < 0.5
    assert rig.fmu.attestation == att  # the SCM got over the SMI exactly what the FMU signed (both frames)
    moved = dataclasses.replace(att, pos_n_cm=att.pos_n_cm + 5000)
    assert not attestation.verify(moved, FMU_PUB)
    rig.close()
    t = 1.8e9
    for pos in (None, (float("nan"), 0.0), (0.0, float("inf")), (3e7, 0.0)):
        none = attestation.make(ATTEST_KEY, 0, (0, 0, 0), 0, 0, 80.0, 1, t, pos)
        assert none.position is None and none.pos_n_cm == attestation.POS_NOT_AVAILABLE
        assert attestation.verify(none, FMU_PUB)
    assert attestation.make(ATTEST_KEY, 0, (0, 0, 0), 0, 0, 80.0, 1, t, (-12.344, 678.9)).position == (-12.34, 678.9)


def test_attestation_book_rules() -> None:
    other = Ed25519PrivateKey.generate()
    t = 1.8e9
    book = attestation.AttestationBook({0: FMU_PUB, 1: other.public_key()}, max_age_s=3.0, max_skew_s=5.0)
    a1 = attestation.make(ATTEST_KEY, 0, (0, 1, 0), 0, 5, 80.0, 1, t)
    assert book.offer(a1, t) == "" and book.current(0, t + 1.0) == a1
    assert book.offer(a1, t) == ""  # a repeat is fine and changes nothing
    # An agent's attestation under another agent's key, an unknown agent, an edited one: refused.
    forged = attestation.make(other, 0, (0, 0, 0), 0, 0, 80.0, 2, t + 0.5)
    assert book.offer(forged, t + 0.5) == "bad_signature"
    assert book.offer(dataclasses.replace(a1, agent=7), t) == "unknown_agent"
    # Older (a replay of a superseded one) and signed in the future: refused; the held one stays.
    a2 = attestation.make(ATTEST_KEY, 0, (0, 0, 0), 0, 0, 79.0, 2, t + 1.0)
    assert book.offer(a2, t + 1.0) == ""
    assert book.offer(a1, t + 1.1) == "old"
    future = attestation.make(ATTEST_KEY, 0, (0, 0, 0), 0, 0, 79.0, 3, t + 60.0)
    assert book.offer(future, t + 1.2) == "future"
    assert book.current(0, t + 1.2) == a2
    assert book.current(0, t + 5.0) is None  # stale: the caller treats the agent conservatively
    assert book.current(1, t) is None  # never heard


# ------------------------------------------------------------------------------ the autopilot's link
def test_the_autopilot_takes_commands_only_under_the_gateways_key() -> None:
    """Landed-tree probe: one link key shared by companion, gateway and autopilot let any path to the
    autopilot's port skip the gateway. The autopilot's FMU link now holds only link-ap."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "sim_bridge"))
    from autopilot_harness import Harness, M

    link_ap, link_scm = bytes(range(32)), bytes(range(32, 64))
    h = Harness(key=link_ap)
    rogue = MavEndpoint(h.wire, 1, 191, key=link_scm, clock=lambda: 1_800_000_000.0 + h.now)  # the companion's key
    rogue.send(rogue.mav.command_long_encode(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
    h.run(0.5)
    assert h.ep.counters.rejected_bad_signature == 1 and not h.vehicle.state.armed
    ack = h.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)  # the gateway's key: accepted
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED and h.vehicle.state.armed


def test_the_world_wires_a_key_per_hop_and_c_comm_from_the_vehicles_radio(tmp_path: Path) -> None:
    from swarm_sitl.runfolder import RunFolder
    from swarm_sitl.runner import key_loader
    from swarm_sitl.scenario import load_scenario, with_overrides
    from swarm_sitl.world import World

    sc = with_overrides(load_scenario("conops-motor-fault"), duration_s=1.0)
    world = World(sc, RunFolder.create(tmp_path / "run", sc.name), key_loader(tmp_path / "keys", 4), capture=False)
    try:
        world.run()
        for a in world.agents:  # the companion's key is never the autopilot's (landed tree: one shared key)
            scm_key = a.endpoints["scm"].mav.signing.secret_key
            ap_key = a.endpoints["autopilot"].mav.signing.secret_key
            assert scm_key and ap_key and scm_key != ap_key
        ages = [a.smi_node._link_hb_age for a in world.agents]
        assert all(age is not None and 0.0 <= age < 0.2 for age in ages), ages  # the radio heard its peers
        assert all(a.fmu.signals.link_hb_age is not None for a in world.agents)  # and the FMU got it on LINK
    finally:
        world.close()
