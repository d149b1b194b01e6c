"""SecOC-like authentication of every SMI frame (SSR-SEC-01).

Frame payload = ``authentic bytes ‖ FV (6 B, little-endian) ‖ MAC (8 B)``, where
``MAC = AES-128-CMAC(key, data_id ‖ authentic bytes ‖ FV as 8 bytes big-endian)[:8]`` and
``data_id = agent_id << 16 | can_id`` (4 bytes), so a frame cannot be moved to another id or agent.

Why these sizes (AUTOSAR profile 1 sends 8 freshness + 24 MAC bits):
- the **full** 48-bit freshness value is transmitted, so the receiver never has to guess the high bits:
  any number of lost frames (udp_multicast drops bursts) leaves sender and receiver in sync;
  48 bits in 10 µs ticks (the MAVLink signing clock) last 89 years, so a sender seeded from the wall
  clock stays monotonic across restarts;
- a 64-bit tag makes a blind forgery succeed with p = 2^-64 per attempt: ~10^11 years at the 8,000
  frames/s a 1 Mbit/s bus carries, where 24 bits would fall in ~35 minutes.
  Both fit the CAN FD payloads used (24 / 48 bytes) with the signals.

Receiver rules, in this order (the order matters, see FACTS.md on pymavlink): length, MAC compared in
constant time (`hmac.compare_digest`), then freshness strictly above the last accepted value of that
data id; only an authentic, fresh frame updates the freshness state. Rejections are counted by reason.
"""

from __future__ import annotations

import hmac
import os
import struct
import time
from collections import Counter
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms

from sitl_core.keys import KeyMaterialError, read_key_file, write_secret
from swarm_proto.errors import SmiConfigError
from swarm_proto.smi import FV_LEN, MAC_LEN, TRAILER_LEN  # the DBC's SecFreshness and SecMac

FV_MAX = (1 << (8 * FV_LEN)) - 1
KEY_LEN = 16
FRESHNESS_EPOCH_UNIX = 1420070400  # 2015-01-01, the MAVLink signing epoch
FRESHNESS_TICKS_PER_S = 100_000

REASONS = ("length", "no_key", "bad_mac", "replay", "stale_first")
ANY_BOUNDARY = "*"  # a single-key SmiAuth: every frame id under one key


def wallclock_freshness(unix_s: float | None = None) -> int:
    """A freshness seed from the wall clock (10 µs ticks since 2015): monotonic across restarts."""
    t = time.time() if unix_s is None else unix_s
    return int((t - FRESHNESS_EPOCH_UNIX) * FRESHNESS_TICKS_PER_S)


FIRST_FRAME_MAX_AGE_S = 60.0  # like MAVLink signing: a new stream may lag at most a minute


def receiver_floor() -> int:
    """`min_first_freshness` of a real-time receiver: a frame id never seen before must be younger than
    FIRST_FRAME_MAX_AGE_S by the wall clock (senders seed their FV from it), so a fresh receiver does not
    accept an old recording."""
    return wallclock_freshness() - int(FIRST_FRAME_MAX_AGE_S * FRESHNESS_TICKS_PER_S)


def load_key(path: str | Path) -> bytes:
    """A 16-byte SMI key from a file through the project's one key loader (sitl_core.keys): hex or raw,
    0600, never a symlink."""
    try:
        return read_key_file(path, KEY_LEN)
    except KeyMaterialError as exc:
        raise SmiConfigError(f"SMI {exc}") from None


def generate_key_file(path: str | Path, overwrite: bool = False) -> Path:
    """Write a fresh random 16-byte key as hex, mode 0600 (sitl_core.keys' writer)."""
    p = Path(path)
    try:
        if not write_secret(p, os.urandom(KEY_LEN), overwrite):
            raise SmiConfigError(f"SMI key {p} exists; pass overwrite=True to replace it")
    except KeyMaterialError as exc:
        raise SmiConfigError(f"SMI {exc}") from None
    return p


class SmiAuth:
    """Protects outgoing and verifies incoming SMI payloads for one node of one agent.

    `key`: one 16-byte key (every frame id under it: unit tests, a single-boundary bus), or a keyring
    {boundary: key} holding only the boundaries this node belongs to (`smi-core`: FMU and vehicle
    modules; `smi-scm`: FMU and SCM). Which boundary a frame id belongs to is the DBC's `SecOCKey`
    attribute, bound by the endpoint (`bind`). A node cannot protect a frame of a boundary whose key it
    does not hold, and refuses such a frame on receipt (`no_key`): so the SCM, holding only `smi-scm`,
    can neither forge an FMU_SUPERVISORY the vehicle would obey nor move the freshness of any frame
    the FMU and the vehicle exchange.

    `freshness_start`: first FV this sender uses (0 in lockstep for determinism; `wallclock_freshness()`
    in real time so a restarted sender is still ahead of what receivers saw).
    `min_first_freshness`: optional callable giving the lowest FV accepted for a data id never seen before;
    in real time it closes the window where a freshly started receiver would accept one old recording.
    """

    def __init__(
        self,
        key: bytes | Mapping[str, bytes],
        agent_id: int,
        freshness_start: int = 0,
        min_first_freshness: Callable[[], int] | None = None,
    ) -> None:
        ring = {ANY_BOUNDARY: key} if isinstance(key, bytes | bytearray) else dict(key)
        for name, k in ring.items():
            if len(k) != KEY_LEN:
                raise SmiConfigError(f"SMI key {name} must be {KEY_LEN} bytes, got {len(k)}")
        if not 0 <= agent_id < 1 << 16:
            raise SmiConfigError(f"agent id {agent_id} out of range 0..65535")
        self.agent_id = agent_id
        # copied per frame: 3x cheaper than a new CMAC
        self._cmacs = {name: cmac.CMAC(algorithms.AES(bytes(k))) for name, k in ring.items()}
        self._boundary_of: dict[int, str] = {}
        self._tx_fv = max(0, freshness_start - 1)
        self._rx_fv: dict[int, int] = {}
        self._per_id: dict[int, tuple[bytes, Any] | None] = {}
        self._min_first = min_first_freshness
        self.rejected: Counter[str] = Counter()
        self.accepted = 0
        self.sent = 0

    @property
    def boundaries(self) -> frozenset[str]:
        return frozenset(self._cmacs)

    def bind(self, boundary_of: Mapping[int, str]) -> None:
        """Tell the keyring which trust boundary each frame id belongs to (from the DBC)."""
        self._boundary_of = dict(boundary_of)
        self._per_id.clear()

    def holds(self, can_id: int) -> bool:
        return self._entry(can_id) is not None

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def _entry(self, can_id: int) -> tuple[bytes, Any] | None:
        """(data_id bytes, CMAC) of a frame id, or None when this node holds no key for its boundary."""
        try:
            return self._per_id[can_id]
        except KeyError:
            pass
        boundary = ANY_BOUNDARY if ANY_BOUNDARY in self._cmacs else self._boundary_of.get(can_id)
        c = self._cmacs.get(boundary) if boundary is not None else None
        entry = None if c is None else (struct.pack(">I", (self.agent_id << 16) | can_id), c)
        self._per_id[can_id] = entry
        return entry

    def protect(self, can_id: int, auth: bytes) -> bytes:
        """Authentic payload → full payload with trailer, using the next freshness value."""
        entry = self._per_id.get(can_id) or self._entry(can_id)
        if entry is None:
            raise SmiConfigError(f"this SMI node holds no key for frame 0x{can_id:03x}'s trust boundary")
        self._tx_fv += 1
        if self._tx_fv > FV_MAX:
            raise SmiConfigError("SMI freshness exhausted; re-key the agent")
        self.sent += 1
        fv = self._tx_fv
        prefix, base = entry  # MAC = CMAC(data_id ‖ auth ‖ FV as 8 bytes big-endian)[:8], inline (hot path)
        c = base.copy()
        c.update(prefix + auth + fv.to_bytes(8, "big"))
        return auth + fv.to_bytes(FV_LEN, "little") + c.finalize()[:MAC_LEN]

    def verify(self, can_id: int, data: bytes, auth_len: int) -> bytes | None:
        """Return the authentic bytes if the frame is authentic and fresh, else None (counted)."""
        return self.check(can_id, data, auth_len)[0]

    def check(self, can_id: int, data: bytes, auth_len: int) -> tuple[bytes | None, str]:
        """Like `verify`, also saying why a frame was refused ("" when accepted)."""
        if len(data) != auth_len + TRAILER_LEN:  # exactly the DBC length: no junk after the tag
            return self._refuse("length")
        entry = self._per_id.get(can_id) or self._entry(can_id)
        if entry is None:
            return self._refuse("no_key")
        if type(data) is not bytes:
            data = bytes(data)
        auth = data[:auth_len]
        fv_end = auth_len + FV_LEN
        fv = int.from_bytes(data[auth_len:fv_end], "little")
        prefix, base = entry  # the MAC as protect() computes it
        c = base.copy()
        c.update(prefix + auth + fv.to_bytes(8, "big"))
        if not hmac.compare_digest(data[fv_end:], c.finalize()[:MAC_LEN]):  # length checked above
            return self._refuse("bad_mac")
        last = self._rx_fv.get(can_id)
        if last is not None and fv <= last:
            return self._refuse("replay")
        if last is None and self._min_first is not None and fv < self._min_first():
            return self._refuse("stale_first")
        self._rx_fv[can_id] = fv
        self.accepted += 1
        return auth, ""

    def _refuse(self, reason: str) -> tuple[None, str]:
        self.rejected[reason] += 1
        return None, reason
