"""Per-agent identity of mesh claims and the attested-health rule (companion/claims.py), on real MAVLink frames."""

from __future__ import annotations

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from companion.claims import (
    UNATTESTED,
    ClaimSigner,
    ClaimVerifier,
    attestation_from_msg,
    attestation_msg,
    effective_health,
)
from companion.dialect import load_dialect
from companion.health import Health, Sigma
from swarm_proto import attestation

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
    att = attestation.make(KEYS[2], 2, (0, 1, 0), 0, 5, 77.0, 9, 1.8e9 + 0.25)
    mav = D.MAVLink(None, 3, 191)
    back = attestation_from_msg(_received(attestation_msg(mav, att), sysid=3))
    assert back == att and attestation.verify(back, KEYS[2].public_key())


def test_effective_health_is_never_better_than_claim_or_attestation() -> None:
    a_deg = attestation.make(KEYS[0], 0, (0, 1, 0), 0, 5, 50.0, 1, 1.8e9)
    nominal = Health()
    assert effective_health(nominal, a_deg) == Health(Sigma.NOMINAL, Sigma.DEGRADED, Sigma.NOMINAL)
    assert effective_health(Health(Sigma.FAILED, Sigma.NOMINAL, Sigma.NOMINAL), a_deg).nav is Sigma.FAILED
    assert effective_health(nominal, None) == UNATTESTED  # missing: no agility task
