"""Per-agent identity of mesh claims and the attested-health rule (companion/claims.py), on real MAVLink frames."""

from __future__ import annotations

import math

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from companion.claims import (
    CHARGE_AGE_SLACK_S,
    CHARGE_AHEAD_SEQS,
    CHARGE_SEQS,
    UNATTESTED,
    AttestedCharges,
    ClaimSigner,
    ClaimVerifier,
    attestation_from_msg,
    attestation_msg,
    attested_position,
    effective_health,
)
from companion.dialect import load_dialect
from companion.health import Health, Sigma
from swarm_proto import attestation
from swarm_proto.attestation import SOC_NOT_AVAILABLE

D = load_dialect()
KEYS = [Ed25519PrivateKey.from_private_bytes(bytes([i]) * 32) for i in range(3)]


def _received(msg: object, sysid: int = 1) -> object:
    """The frame as a receiver gets it: packed by the sender, parsed by a fresh parser."""
    tx = D.MAVLink(None, sysid, 191)
    buf = msg.pack(tx)  # type: ignore[attr-defined]
    rx = D.MAVLink(None)
    (m,) = rx.parse_buffer(bytes(buf))
    return m


def _bid(agent: int, cost: float = 5.0) -> object:
    mav = D.MAVLink(None, agent + 1, 191)
    return mav.swarm_bid_encode(0, 3, 1.0, 2.0, [cost] * 16, list(range(16)), agent, 0, 0, 0, 0, 1, 16)


def test_a_claim_verifies_only_under_its_agents_own_key() -> None:
    v = ClaimVerifier({i: k.public_key() for i, k in enumerate(KEYS)})
    good = _received(ClaimSigner(D, KEYS[1]).sign(_bid(1)), sysid=2)
    assert v.check(good) == ""
    # Agent 0, holding its own key (and the swarm key), bids in agent 1's name: refused.
    forged = _received(ClaimSigner(D, KEYS[0]).sign(_bid(1, cost=0.0)), sysid=2)
    assert v.check(forged) == "bad_identity"
    assert v.check(_received(_bid(1), sysid=2)) == "bad_identity"  # unsigned claim
    assert ClaimVerifier({}).check(good) == "unknown_agent"


def test_any_changed_field_breaks_the_signature() -> None:
    v = ClaimVerifier({1: KEYS[1].public_key()})
    msg = ClaimSigner(D, KEYS[1]).sign(_bid(1))
    msg.cost = [0.0] * 16  # type: ignore[attr-defined]  # the same signature on other costs
    assert v.check(_received(msg, sysid=2)) == "bad_identity"


def test_repeated_frames_are_verified_once_and_still_judged_alike() -> None:
    v1, v2 = (ClaimVerifier({1: KEYS[1].public_key()}) for _ in range(2))  # two receivers, one process
    m = _received(ClaimSigner(D, KEYS[1]).sign(_bid(1, cost=3.25)), sysid=2)
    before = len(attestation._VERDICTS)
    assert [v1.check(m), v2.check(m), v1.check(m)] == ["", "", ""]
    assert len(attestation._VERDICTS) == before + 1  # one Ed25519 verification for the three
    forged = _received(ClaimSigner(D, KEYS[0]).sign(_bid(1, cost=3.25)), sysid=2)
    assert [v1.check(forged), v2.check(forged)] == ["bad_identity", "bad_identity"]  # a cached "no" stays no


def test_attestation_round_trips_through_the_mesh_message_unchanged() -> None:
    mav = D.MAVLink(None, 3, 191)
    for pos in ((-1234.56, 98765.43), None):  # the FMU's position, or none (INT32_MIN on the wire)
        att = attestation.make(KEYS[2], 2, (0, 1, 0), 0, 5, 77.0, 9, 1.8e9 + 0.25, pos)
        back = attestation_from_msg(_received(attestation_msg(mav, att), sysid=3))
        assert back == att and attestation.verify(back, KEYS[2].public_key())
        assert back.position == (None if pos is None else (-1234.56, 98765.43))


def test_the_attested_position_is_placed_in_the_mission_by_the_agents_home_and_fails_closed() -> None:
    att = attestation.make(KEYS[0], 0, (0, 0, 0), 0, 0, 60.0, 1, 1.8e9, (10.0, -2.5))
    assert attested_position(att, (0.0, 9.0)) == (10.0, 6.5)
    assert attested_position(att, None) is None and attested_position(att, (math.nan, 0.0)) is None
    assert attested_position(attestation.make(KEYS[0], 0, (0, 0, 0), 0, 0, 60.0, 1, 1.8e9), (0.0, 9.0)) is None
    book = AttestedCharges({0: KEYS[0].public_key()})
    assert book.named(0, 1) is None and book.offer(att) and book.named(0, 1) == att and book.named(1, 1) is None


def test_effective_health_is_never_better_than_claim_or_attestation() -> None:
    a_deg = attestation.make(KEYS[0], 0, (0, 1, 0), 0, 5, 50.0, 1, 1.8e9)
    nominal = Health()
    assert effective_health(nominal, a_deg) == Health(Sigma.NOMINAL, Sigma.DEGRADED, Sigma.NOMINAL)
    assert effective_health(Health(Sigma.FAILED, Sigma.NOMINAL, Sigma.NOMINAL), a_deg).nav is Sigma.FAILED
    assert effective_health(nominal, None) == UNATTESTED  # missing: no agility task


def test_a_bid_is_judged_only_on_a_charge_its_fmu_attested_recently() -> None:
    book = AttestedCharges({0: KEYS[0].public_key()})
    t0 = 1.8e9
    att = attestation.make(KEYS[0], 0, (0, 0, 0), 0, 0, 62.0, 5, t0)
    assert book.judge(0, 5, 62, t0) == (None, "pending")  # not heard yet: the receiver waits for it
    assert book.offer(att) and book.judge(0, 5, 62, t0 + 0.2) == (62.0, "")
    assert book.judge(0, 5, 90, t0 + 0.2) == (None, "not_attested")  # a charge its FMU did not sign at that seq
    assert book.judge(0, 5, 62, t0 + 1.0 + CHARGE_AGE_SLACK_S + 0.01) == (None, "stale")
    assert book.judge(0, 5, 90, t0 + 1.0 + CHARGE_AGE_SLACK_S + 0.01) == (None, "stale")  # old: no proof of a lie
    assert book.judge(0, 5, 62, math.nan) == (None, "stale")
    assert book.judge(0, 4, 62, t0) == (None, "unattested")  # older than what it holds, never heard
    assert book.judge(0, 6, 62, t0) == (None, "pending")
    assert book.judge(0, 5 + CHARGE_AHEAD_SEQS + 1, 62, t0) == (None, "unattested")  # far ahead: made up
    assert book.judge(0, 5, SOC_NOT_AVAILABLE, t0) == (None, "none")
    # made up or in another's name: not kept
    forged = attestation.Attestation(**{**att.__dict__, "soc_pct": 95, "seq": 6})
    assert not book.offer(forged) and book.judge(0, 6, 95, t0) == (None, "pending")
    assert not book.offer(attestation.make(KEYS[1], 0, (0, 0, 0), 0, 0, 95.0, 7, t0))
    assert not book.offer(attestation.make(KEYS[1], 1, (0, 0, 0), 0, 0, 95.0, 7, t0))  # no FMU key for agent 1
    # bounded: the oldest by FMU time go first
    for k in range(10, 10 + CHARGE_SEQS):
        book.offer(attestation.make(KEYS[0], 0, (0, 0, 0), 0, 0, 60.0, k, t0 + k))
    assert len(book.seen[0]) == CHARGE_SEQS and book.judge(0, 5, 62, t0) == (None, "unattested")
