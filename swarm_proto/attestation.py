"""FMU-attested health (SSR-SEC-01, paper §I "unlike software self-reporting").

The FMU signs its health vector with an Ed25519 key that only it holds (`agent<i>.fmu-sign.key`):

    body = Agent u16 ‖ σ_nav u8 ‖ σ_prop u8 ‖ σ_comm u8 ‖ ModeCmd u8 ‖ FailedMotor u8 ‖ SocPct u8
           ‖ HealthSeq u32 ‖ TimeS u32 ‖ TimeMs u16 ‖ PosN i32 ‖ PosE i32
                                                             (26 bytes, little-endian, DOMAIN-prefixed)
    signature = Ed25519(fmu-sign, DOMAIN ‖ body)             (64 bytes)

It travels to its own SCM on the SMI (FMU_ATTEST_A / FMU_ATTEST_B, see smi.dbc) and from there, unchanged,
over the mesh (SWARM_HEALTH_ATTESTATION). Every receiver verifies it with that agent's public key
(`agent<i>.fmu-pub.key`); a companion can relay an attestation or withhold it, but cannot make one up,
change one, or pass one off as another agent's (the agent id is inside the signed body).

SocPct is the FMU's state of charge (FHA F5): the lower of the gauge's report and the FMU's own estimate
(the charge drawn since the gauge's first report, `lower_soc`), so a gauge stuck high cannot raise it;
SOC_NOT_AVAILABLE (255) while the FMU has neither. The SCM bids only within it (companion.auction).

PosN, PosE are the FMU's own navigation solution, the one it fences on (the SMI's NAV frame: north, east
of the vehicle's home, in cm, as that frame carries them, int32): a receiver places it in the mission
frame with the bidder's home (the mission's, companion.config homes) and polices the position a bid
claims against it (companion.auction `position_off`). POS_NOT_AVAILABLE (INT32_MIN) while the FMU has no
NAV frame younger than POS_MAX_AGE_S, or a non-finite one. Why cm in int32 and not lat/lon: the FMU
receives no geodetic position, only the NAV frame's local metres from home, and the mission has a local
origin every agent shares; why not an int16 pair of dm: the signed body grows FMU_ATTEST_B from 48 to
64 bytes (CAN FD has no DLC between), the same bytes on the bus for either, and int16 dm would cap the
position at 3.3 km from home where the scenario frame allows 200 km.

Time is the FMU's clock in seconds since the MAVLink signing epoch (2015-01-01); receivers treat an
attestation older than their `max_age_s` as stale (see `AttestationBook`).
"""

from __future__ import annotations

import math
import struct
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat

DOMAIN = b"swarm-sitl/fmu-health/v2\x00"  # v2: the body carries the position
BODY = struct.Struct("<HBBBBBBIIHii")
SIG_LEN = 64
EPOCH_UNIX = 1420070400  # 2015-01-01, as MAVLink signing and SMI freshness
SIG_WORDS = 16  # the signature as 16 little-endian u32 signals (Sig00..Sig15) on the SMI
SOC_NOT_AVAILABLE = 255  # SocPct when the FMU knows no state of charge (no BATTERY frame yet)
POS_NOT_AVAILABLE = -(2**31)  # PosN/PosE when the FMU has no navigation solution to attest
POS_MAX_CM = 2**31 - 1
POS_MAX_AGE_S = 0.5  # a NAV frame older than this (5 of its 100 ms cycles) is not attested as the position


@dataclass(frozen=True)
class Attestation:
    agent: int
    sigma_nav: int
    sigma_prop: int
    sigma_comm: int
    mode: int  # supervision.Action value the FMU imposes
    failed_motor: int
    soc_pct: int
    seq: int
    time_s: int
    time_ms: int
    pos_n_cm: int = POS_NOT_AVAILABLE  # the FMU's navigation solution, cm north of the vehicle's home
    pos_e_cm: int = POS_NOT_AVAILABLE  # cm east
    signature: bytes = b""

    @property
    def unix(self) -> float:
        return EPOCH_UNIX + self.time_s + self.time_ms / 1000.0

    @property
    def sigmas(self) -> tuple[int, int, int]:
        return (self.sigma_nav, self.sigma_prop, self.sigma_comm)

    @property
    def position(self) -> tuple[float, float] | None:
        """(north, east) m of the vehicle's home the FMU attests; None when it attests none."""
        if POS_NOT_AVAILABLE in (self.pos_n_cm, self.pos_e_cm):
            return None
        return (self.pos_n_cm / 100.0, self.pos_e_cm / 100.0)

    def body(self) -> bytes:
        return BODY.pack(self.agent, self.sigma_nav, self.sigma_prop, self.sigma_comm, self.mode,
                         self.failed_motor, self.soc_pct, self.seq, self.time_s, self.time_ms, self.pos_n_cm,
                         self.pos_e_cm)


def _cm(v: float) -> int | None:
    if not math.isfinite(v):
        return None
    cm = round(v * 100.0)
    return cm if -POS_MAX_CM <= cm <= POS_MAX_CM else None


def make(signer: Ed25519PrivateKey, agent: int, sigmas: tuple[int, int, int], mode: int, failed_motor: int,
         soc_pct: float | None, seq: int, unix: float, pos_ne: tuple[float, float] | None = None) -> Attestation:
    """Sign a health vector at FMU time `unix` (fields saturated into their wire ranges). `pos_ne`: the FMU's
    navigation solution (north, east m of home); None, non-finite or beyond int32 cm: POS_NOT_AVAILABLE."""
    t = max(0.0, unix - EPOCH_UNIX)
    soc = SOC_NOT_AVAILABLE if soc_pct is None or not math.isfinite(soc_pct) else int(min(100, max(0, round(soc_pct))))
    n, e = (None, None) if pos_ne is None else (_cm(pos_ne[0]), _cm(pos_ne[1]))
    pn, pe = (POS_NOT_AVAILABLE, POS_NOT_AVAILABLE) if n is None or e is None else (n, e)
    att = Attestation(agent & 0xFFFF, *sigmas, mode & 0xFF, failed_motor & 0xFF, soc, seq & 0xFFFFFFFF,
                      int(t) & 0xFFFFFFFF, int((t - int(t)) * 1000) % 1000, pn, pe)
    return Attestation(**{**att.__dict__, "signature": signer.sign(DOMAIN + att.body())})


def lower_soc(gauge_pct: float, estimate_pct: float) -> float | None:
    """What the FMU attests as its state of charge: the lower of the finite ones, None when neither is."""
    known = [x for x in (gauge_pct, estimate_pct) if math.isfinite(x)]
    return min(known) if known else None


def verify(att: Attestation, public: Ed25519PublicKey) -> bool:
    if any(s not in (0, 1, 2) for s in att.sigmas):
        return False
    return verified(public, att.signature, DOMAIN + att.body())


_VERDICTS: OrderedDict[bytes, bool] = OrderedDict()
VERDICT_CACHE = 4096


def verified(public: Ed25519PublicKey, signature: bytes, data: bytes) -> bool:
    """Ed25519 verification with a process-wide cache of verdicts: the same (key, data, signature) is
    checked once however many receivers hear it (lockstep runs every agent in one process) and however
    often it is re-sent. A verdict depends on nothing else, so sharing it leaks no trust."""
    if len(signature) != SIG_LEN:
        return False
    token = public.public_bytes(Encoding.Raw, PublicFormat.Raw) + signature + data
    ok = _VERDICTS.get(token)
    if ok is None:
        try:
            public.verify(signature, data)
            ok = True
        except InvalidSignature:
            ok = False
        _VERDICTS[token] = ok
        if len(_VERDICTS) > VERDICT_CACHE:
            _VERDICTS.popitem(last=False)
    return ok


def sig_words(signature: bytes) -> list[int]:
    return list(struct.unpack("<16I", signature))


def from_words(words: list[int]) -> bytes:
    return struct.pack("<16I", *words)


class AttestationBook:
    """The latest verified attestation of every agent, as one receiver holds them (pure: takes `now_unix`).

    `offer(att, now_unix)` returns "" when accepted, else the reason it was refused: "unknown_agent"
    (no public key), "bad_signature", "old" (not newer, by FMU time then
    sequence, than what is held: a replay or a reorder),
    "future" (signed more than `max_skew_s` ahead of the receiver's clock). `current(agent, now_unix)`
    gives the held attestation if it is younger than `max_age_s`, else None (missing or stale: the
    caller treats the agent conservatively)."""

    def __init__(self, public_keys: Mapping[int, Ed25519PublicKey], max_age_s: float = 1.0,
                 max_skew_s: float = 5.0) -> None:
        self.keys = dict(public_keys)
        self.max_age_s = max_age_s
        self.max_skew_s = max_skew_s
        self.held: dict[int, Attestation] = {}

    def offer(self, att: Attestation, now_unix: float) -> str:
        key = self.keys.get(att.agent)
        if key is None:
            return "unknown_agent"
        held = self.held.get(att.agent)
        if held is not None and (att.unix, att.seq) <= (held.unix, held.seq):
            return "" if att == held else "old"  # a repeat of the held one costs no verification
        if att.unix > now_unix + self.max_skew_s:
            return "future"
        if not verify(att, key):
            return "bad_signature"
        self.held[att.agent] = att
        return ""

    def current(self, agent: int, now_unix: float) -> Attestation | None:
        att = self.held.get(agent)
        if att is None or now_unix - att.unix > self.max_age_s:
            return None
        return att
