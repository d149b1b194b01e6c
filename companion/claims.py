"""Per-agent identity on the mesh and FMU-attested health (DESIGN §2, issue 8).

The swarm key (MAVLink 2 signing) says only "a member of this swarm sent this frame": every companion
holds it, so with it alone any one compromised companion could speak for another. So every claim an
agent makes (SWARM_AGENT_STATE, SWARM_BID, SWARM_AWARD, SWARM_COVERAGE, SWARM_TARGET_REPORT) also carries
`id_sig`, an Ed25519 signature with that agent's own identity key over

    DOMAIN ‖ message id (3 B, LE) ‖ agent id (1 B) ‖ MAVLink 2 payload of the message with id_sig zero

and a receiver takes a claim in agent j's name only if it verifies under j's public key.

Health in J_ij and clearing is never the claim's own σ alone: it is checked against the agent's FMU
attestation (swarm_proto.attestation), relayed in SWARM_HEALTH_ATTESTATION. `effective_health` is the
rule, one place: the worse, component by component, of what the agent claims and what its FMU attested;
with no fresh attestation the agent is taken as DEGRADED in propulsion. A peer whose claim is better
than its effective health is out of the market (SwarmCoordinator.distrusted) until the two agree again:
its bids are neither used nor waited for, so the others reallocate its work as for a lost agent.

Charge is checked the same way (FHA F5): a bid names the attestation it was computed on (SWARM_BID att_seq,
att_soc) and `AttestedCharges.judge` takes that charge only if the bidder's FMU signed it, recently; the
market rule itself (companion.auction.over_charge) is then a function of the bid alone, so every receiver
refuses the same bids. So is position: the attestation a bid names carries its FMU's navigation
solution, which `attested_position` places in the mission frame by the agent's home, and the bid's position
is judged against it (companion.auction.position_off, in companion.scm_mesh).

Repeated identical frames (the market re-sends its chunks every step until agreement) are verified
once, and so is one frame heard by many receivers in one process (lockstep): the verdict of a
(public key, signed bytes, signature) triple is the same for every receiver, so one cache serves them
all (`swarm_proto.attestation.verified`).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from typing import Any

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from companion.health import Health, Sigma
from swarm_proto.attestation import SOC_NOT_AVAILABLE, Attestation, verified, verify

DOMAIN = b"swarm-sitl/mesh-claim/v1\x00"
SIGNED_CLAIMS = frozenset({"SWARM_AGENT_STATE", "SWARM_BID", "SWARM_AWARD", "SWARM_COVERAGE", "SWARM_TARGET_REPORT"})
SIG_LEN = 64
ZERO_SIG = [0] * SIG_LEN
UNATTESTED = Health(Sigma.NOMINAL, Sigma.DEGRADED, Sigma.NOMINAL)  # no agility task without attestation
CHARGE_SEQS = 64  # attestations of each agent kept to judge bids by (its FMU attests several a second)
# A bid is made on an attestation at most ATTEST_MAX_AGE_S (1 s) old; its receivers allow it this much more
# (the mesh's delay, the re-broadcast that first reaches one) before they call its charge stale.
CHARGE_AGE_SLACK_S = 0.5
CHARGE_AHEAD_SEQS = 4  # a bid may name an attestation this many ahead of the newest heard (not heard yet)


def _agent(msg: Any) -> int:
    return int(msg.agent_id)


class ClaimSigner:
    """Signs this agent's own claims with its identity key (`agent<i>.id-sign.key`)."""

    def __init__(self, dialect: Any, key: Ed25519PrivateKey) -> None:
        self._scratch = dialect.MAVLink(None, 0, 0)
        self._key = key
        self._last: dict[bytes, list[int]] = {}  # Ed25519 is deterministic: a re-sent chunk keeps its signature

    def sign(self, msg: Any) -> Any:
        msg.id_sig = ZERO_SIG
        data = signed_bytes(msg, bytes(copy.copy(msg).pack(self._scratch)))
        sig = self._last.get(data)
        if sig is None:
            if len(self._last) >= 64:
                self._last.clear()
            sig = self._last[data] = list(self._key.sign(data))
        msg.id_sig = sig
        return msg


class ClaimVerifier:
    """Checks that a claim in agent j's name was signed by j's identity key. Pure apart from the cache."""

    def __init__(self, public_keys: Mapping[int, Ed25519PublicKey]) -> None:
        self.keys = dict(public_keys)

    def check(self, msg: Any) -> str:
        """"" when the claim verifies; else "unknown_agent" or "bad_identity"."""
        key = self.keys.get(_agent(msg))
        if key is None:
            return "unknown_agent"
        sig = bytes(getattr(msg, "id_sig", b"") or b"")
        frame = bytes(msg.get_msgbuf() or b"")
        if len(frame) < 10 or frame[0] != 0xFD:  # only a received MAVLink 2 frame can be judged
            return "bad_identity"
        return "" if verified(key, sig, signed_bytes(msg, frame)) else "bad_identity"


def signed_bytes(msg: Any, frame: bytes) -> bytes:
    """DOMAIN ‖ msgid ‖ agent ‖ the frame's MAVLink 2 payload with id_sig (its last 64 bytes) zeroed, in its
    truncated wire form. Taken from the received frame itself: no re-packing on the receive side."""
    full = type(msg).unpacker.size
    payload = frame[10 : 10 + frame[1]].ljust(full, b"\x00")[: full - SIG_LEN].rstrip(b"\x00") or b"\x00"
    return DOMAIN + msg.get_msgId().to_bytes(3, "little") + bytes([_agent(msg) & 0xFF]) + payload


# ------------------------------------------------------------------------------ attested health
def attestation_from_msg(m: Any) -> Attestation:
    return Attestation(int(m.agent), int(m.sigma_nav), int(m.sigma_prop), int(m.sigma_comm), int(m.mode),
                       int(m.failed_motor), int(m.soc), int(m.health_seq), int(m.time_s), int(m.time_ms),
                       int(m.pos_n), int(m.pos_e), bytes(m.signature))


def attestation_msg(mav: Any, a: Attestation) -> Any:
    return mav.swarm_health_attestation_encode(a.seq, a.time_s, a.agent, a.time_ms, a.sigma_nav, a.sigma_prop,
                                               a.sigma_comm, a.mode, a.failed_motor, a.soc_pct, a.pos_n_cm,
                                               a.pos_e_cm, list(a.signature))


def effective_health(claimed: Health, attested: Attestation | None) -> Health:
    """What a receiver uses for agent j: never better than its claim, never better than its FMU says."""
    base = UNATTESTED if attested is None else Health(*(Sigma(s) for s in attested.sigmas))
    return Health(*(Sigma(max(int(c), int(b))) for c, b in zip(claimed, base, strict=True)))



def attested_position(att: Attestation, home: tuple[float, float] | None) -> tuple[float, float] | None:
    """Where agent att.agent's FMU says it was, in the mission frame: its navigation solution (north, east m
    of the vehicle's home) from `home`, the agent's home in the mission (companion.config homes, what every
    agent shares). None (fail closed) without an attested position or a known, finite home."""
    pos = att.position
    if pos is None or home is None or not all(math.isfinite(v) for v in home):
        return None
    return (home[0] + pos[0], home[1] + pos[1])


class AttestedCharges:
    """The recent verified attestations of every agent, by health_seq, to judge the charge a bid names
    (`judge`). Pure apart from the verification cache: `offer` the attestations heard, judge with `now_unix`."""

    def __init__(self, public_keys: Mapping[int, Ed25519PublicKey], max_age_s: float = 1.0) -> None:
        self.keys = dict(public_keys)
        self.max_age_s = max_age_s
        self.seen: dict[int, dict[int, Attestation]] = {}

    def offer(self, att: Attestation) -> bool:
        """Keep `att` if it verifies under its agent's FMU key (also one the book holds as old: a bid may
        name it); the newest by FMU time holds a sequence number (an FMU that restarted counts again)."""
        key = self.keys.get(att.agent)
        if key is None:
            return False
        seen = self.seen.setdefault(att.agent, {})
        held = seen.get(att.seq)
        if held == att:
            return True  # relayed again (with every state): kept, verified once
        if not verify(att, key):
            return False
        if held is None or held.unix < att.unix:
            seen[att.seq] = att
            while len(seen) > CHARGE_SEQS:
                del seen[min(seen, key=lambda q: seen[q].unix)]
        return True

    def named(self, agent: int, seq: int) -> Attestation | None:
        """The verified attestation of `agent` at `seq` this receiver holds (the one a bid names), or None."""
        return self.seen.get(agent, {}).get(seq)

    def judge(self, agent: int, seq: int, soc: int, now_unix: float) -> tuple[float | None, str]:
        """The charge (%) a bid of `agent` naming attestation `seq` with `soc` may be judged on, and why not:
        "" (its FMU attested it: the charge), "none" (the bid names none), "stale" (older than max_age_s +
        CHARGE_AGE_SLACK_S), "not_attested" (its FMU attested another charge at that seq, recently: a lie),
        "unattested" (one this receiver does not hold and will not: older than the newest it holds, or more
        than CHARGE_AHEAD_SEQS ahead of it), "pending" (just ahead of the newest: not heard yet; the caller
        bounds the wait). Fail closed: None for all but "" (only held tasks)."""
        if soc == SOC_NOT_AVAILABLE:
            return None, "none"
        seen = self.seen.get(agent, {})
        att = seen.get(seq)
        if att is None:
            newest = max(seen.values(), key=lambda a: a.unix).seq if seen else None
            ahead = newest is None or newest < seq <= newest + CHARGE_AHEAD_SEQS
            return None, "pending" if ahead else "unattested"
        if not now_unix - att.unix <= self.max_age_s + CHARGE_AGE_SLACK_S:  # NaN: stale
            return None, "stale"
        if att.soc_pct != soc:
            return None, "not_attested"
        return float(soc), ""
