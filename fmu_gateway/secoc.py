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
import stat
import struct
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms

from fmu_gateway.errors import SmiConfigError

FV_LEN = 6
MAC_LEN = 8
TRAILER_LEN = FV_LEN + MAC_LEN
FV_MAX = (1 << (8 * FV_LEN)) - 1
KEY_LEN = 16
FRESHNESS_EPOCH_UNIX = 1420070400  # 2015-01-01, the MAVLink signing epoch
FRESHNESS_TICKS_PER_S = 100_000

REASONS = ("length", "bad_mac", "replay", "stale_first")


def wallclock_freshness(unix_s: float | None = None) -> int:
    """A freshness seed from the wall clock (10 µs ticks since 2015): monotonic across restarts."""
    t = time.time() if unix_s is None else unix_s
    return int((t - FRESHNESS_EPOCH_UNIX) * FRESHNESS_TICKS_PER_S)


def load_key(path: str | Path) -> bytes:
    """A 16-byte SMI key from a file: 32 hex digits (sitl_core.keys format) or 16 raw bytes.

    Refuses a file that group or others may read, like ssh does with private keys."""
    p = Path(path)
    try:
        mode = p.stat().st_mode
        raw = p.read_bytes()
    except OSError as exc:
        raise SmiConfigError(f"SMI key {p}: {exc.strerror}; create keys with `swarm-sitl keys --agents N`") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise SmiConfigError(f"SMI key {p}: permissions {oct(mode & 0o777)} too open; run chmod 600 {p}")
    text = raw.strip()
    if len(text) == 2 * KEY_LEN:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    if len(raw) == KEY_LEN:
        return raw
    raise SmiConfigError(f"SMI key {p}: expected {2 * KEY_LEN} hex digits or {KEY_LEN} raw bytes")


def generate_key_file(path: str | Path, overwrite: bool = False) -> Path:
    """Write a fresh random 16-byte key as hex, mode 0600 (created that way, never chmod-ed later)."""
    p = Path(path)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    try:
        fd = os.open(p, flags, 0o600)
    except FileExistsError:
        raise SmiConfigError(f"SMI key {p} exists; pass overwrite=True to replace it") from None
    with os.fdopen(fd, "w") as f:
        f.write(os.urandom(KEY_LEN).hex() + "\n")
    return p


class SmiAuth:
    """Protects outgoing and verifies incoming SMI payloads for one node of one agent.

    `freshness_start`: first FV this sender uses (0 in lockstep for determinism; `wallclock_freshness()`
    in real time so a restarted sender is still ahead of what receivers saw).
    `min_first_freshness`: optional callable giving the lowest FV accepted for a data id never seen before;
    in real time it closes the window where a freshly started receiver would accept one old recording.
    """

    def __init__(
        self,
        key: bytes,
        agent_id: int,
        freshness_start: int = 0,
        min_first_freshness: Callable[[], int] | None = None,
    ) -> None:
        if len(key) != KEY_LEN:
            raise SmiConfigError(f"SMI key must be {KEY_LEN} bytes, got {len(key)}")
        if not 0 <= agent_id < 1 << 16:
            raise SmiConfigError(f"agent id {agent_id} out of range 0..65535")
        self.agent_id = agent_id
        self._cmac = cmac.CMAC(algorithms.AES(key))  # copied per frame: 3x cheaper than a new CMAC
        self._tx_fv = max(0, freshness_start - 1)
        self._rx_fv: dict[int, int] = {}
        self._data_id: dict[int, bytes] = {}
        self._min_first = min_first_freshness
        self.rejected: Counter[str] = Counter()
        self.accepted = 0
        self.sent = 0

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def _mac(self, can_id: int, auth: bytes, fv: int) -> bytes:
        prefix = self._data_id.get(can_id)
        if prefix is None:  # data_id bytes per CAN id, packed once
            prefix = self._data_id[can_id] = struct.pack(">I", (self.agent_id << 16) | can_id)
        c = self._cmac.copy()
        c.update(prefix + auth + fv.to_bytes(8, "big"))
        return c.finalize()[:MAC_LEN]

    def protect(self, can_id: int, auth: bytes) -> bytes:
        """Authentic payload → full payload with trailer, using the next freshness value."""
        self._tx_fv += 1
        if self._tx_fv > FV_MAX:
            raise SmiConfigError("SMI freshness exhausted; re-key the agent")
        self.sent += 1
        fv = self._tx_fv
        return auth + fv.to_bytes(FV_LEN, "little") + self._mac(can_id, auth, fv)

    def verify(self, can_id: int, data: bytes, auth_len: int) -> bytes | None:
        """Return the authentic bytes if the frame is authentic and fresh, else None (counted)."""
        return self.check(can_id, data, auth_len)[0]

    def check(self, can_id: int, data: bytes, auth_len: int) -> tuple[bytes | None, str]:
        """Like `verify`, also saying why a frame was refused ("" when accepted)."""
        if len(data) < auth_len + TRAILER_LEN:
            return self._refuse("length")
        auth = bytes(data[:auth_len])
        fv = int.from_bytes(data[auth_len : auth_len + FV_LEN], "little")
        tag = bytes(data[auth_len + FV_LEN : auth_len + TRAILER_LEN])
        if not hmac.compare_digest(tag, self._mac(can_id, auth, fv)):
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
