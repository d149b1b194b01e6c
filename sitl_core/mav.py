"""A MAVLink 2 endpoint over a `Link`, with signing checked the safe way, counters and a tlog.

pymavlink's own receive-side signing has three pitfalls (FACTS.md): its `allow_unsigned_callback` is
also asked about frames with a *bad* signature, the stream timestamp is recorded before the signature
is compared, and tags are compared with `!=`. So this endpoint parses with a key-less pymavlink object
(which only strips the signature) and verifies each signed frame itself:

1. the 48-bit tag = SHA-256(key ‖ frame without tag)[:6], compared with `hmac.compare_digest`;
2. only then the replay check: per stream (link id, sysid, compid) the timestamp must rise, and a new
   stream may not lag our own clock by more than one minute (MAVLink 2 signing spec);
3. only then is the stream's timestamp recorded.

Sending uses pymavlink's signing (correct on that side) with the timestamp taken from `clock`, so a
lockstep run signs with simulated time and stays deterministic.
"""

from __future__ import annotations

import hashlib
import hmac
import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any, BinaryIO

from pymavlink.dialects.v20 import common as mavlink2

from sitl_core.links import Link

SIGNING_EPOCH_UNIX = 1420070400  # 2015-01-01T00:00:00Z
SIGNING_TICKS_PER_S = 100_000  # 10 µs units
NEW_STREAM_MAX_LAG_TICKS = 60 * SIGNING_TICKS_PER_S
SIGNATURE_LEN = 13  # link id (1) + timestamp (6) + tag (6)


def signing_timestamp(unix_s: float) -> int:
    return int((unix_s - SIGNING_EPOCH_UNIX) * SIGNING_TICKS_PER_S)


def load_key(path: str) -> bytes:
    """A 32-byte MAVLink signing key from a file (raw 32 bytes or 64 hex characters)."""
    with open(path, "rb") as f:
        raw = f.read().strip()
    if len(raw) == 64:
        try:
            return bytes.fromhex(raw.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    if len(raw) != 32:
        raise ValueError(f"signing key {path}: expected 32 raw bytes or 64 hex digits, got {len(raw)} bytes")
    return raw


@dataclass
class LinkCounters:
    """What an endpoint accepted and refused. Names match summary.json's `security` block."""

    received: int = 0
    accepted_signed: int = 0
    accepted_unsigned: int = 0
    rejected_unsigned: int = 0
    rejected_bad_signature: int = 0
    rejected_replay: int = 0
    rejected_malformed: int = 0
    sent: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass
class Rejection:
    reason: str  # "unsigned" | "bad_signature" | "replay" | "malformed"
    msgid: int | None
    src: tuple[int, int] | None
    detail: str = ""


@dataclass
class _SigningState:
    key: bytes
    streams: dict[tuple[int, int, int], int] = field(default_factory=dict)
    newest: int = 0  # highest timestamp seen or sent, our notion of "now"


class MavEndpoint:
    """Send and receive MAVLink 2 messages on a link.

    `key` set: outgoing frames are signed; incoming frames must carry a valid, fresh signature unless
    their message id is in `allow_unsigned` (or `require_signed=False`, used on links where MAVSDK,
    which cannot sign, is a client). `on_reject` is told about every refused frame.
    """

    def __init__(
        self,
        link: Link,
        srcsys: int,
        srccomp: int,
        *,
        dialect: ModuleType = mavlink2,
        key: bytes | None = None,
        require_signed: bool = True,
        allow_unsigned: Iterable[int] = (),
        link_id: int = 0,
        clock: Callable[[], float] | None = None,
        tlog: BinaryIO | None = None,
        on_reject: Callable[[Rejection], None] | None = None,
    ) -> None:
        if key is not None and len(key) != 32:
            raise ValueError("MAVLink signing key must be 32 bytes")
        self.link = link
        self.dialect = dialect
        self.clock = clock
        self.tlog = tlog
        self.on_reject = on_reject
        self.counters = LinkCounters()
        self.require_signed = require_signed
        self.allow_unsigned = frozenset(allow_unsigned)
        self.mav: Any = dialect.MAVLink(None, srcSystem=srcsys, srcComponent=srccomp)
        self.mav.robust_parsing = True
        self._parser: Any = dialect.MAVLink(None, srcSystem=srcsys, srcComponent=srccomp)
        self._parser.robust_parsing = True
        self._signing: _SigningState | None = None
        if key is not None:
            now = signing_timestamp(clock()) if clock else 0
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = now
            self.mav.signing.link_id = link_id
            self._signing = _SigningState(key=key, newest=now)

    # ---------------------------------------------------------------- sending
    def send(self, msg: Any) -> bytes:
        if self._signing is not None and self.clock is not None:
            now = signing_timestamp(self.clock())
            self.mav.signing.timestamp = max(self.mav.signing.timestamp, now, self._signing.newest + 1)
        buf: bytes = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        if self._signing is not None:
            self._signing.newest = max(self._signing.newest, self.mav.signing.timestamp)
        self.link.send(buf)
        self.counters.sent += 1
        self._log(buf)
        return buf

    def send_raw(self, buf: bytes) -> None:
        """Forward an already-encoded frame unchanged (a relay or a fuzz test)."""
        self.link.send(buf)
        self.counters.sent += 1
        self._log(buf)

    # -------------------------------------------------------------- receiving
    def recv(self) -> list[Any]:
        out: list[Any] = []
        for datagram in self.link.recv():
            out.extend(self.parse(datagram))
        return out

    def parse(self, datagram: bytes) -> list[Any]:
        """Decode one datagram; return the accepted messages, count and report the rest."""
        try:
            msgs = self._parser.parse_buffer(datagram) or []
        except Exception as exc:  # pymavlink raises bare MAVError/struct errors on odd input
            self._reset_parser()
            self._reject(Rejection("malformed", None, None, str(exc)[:120]))
            return []
        accepted = []
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self._reject(Rejection("malformed", None, None, str(getattr(m, "reason", ""))[:120]))
                continue
            self.counters.received += 1
            if self._admit(m):
                accepted.append(m)
                self._log(bytes(m.get_msgbuf()))
        if self._parser.buf_len() > 0 and not msgs:
            # A truncated frame with nothing after it; datagrams carry whole frames, so drop it.
            self._reset_parser()
            self._reject(Rejection("malformed", None, None, "truncated frame"))
        return accepted

    def _admit(self, m: Any) -> bool:
        buf = bytes(m.get_msgbuf())
        signed = len(buf) > 0 and buf[0] == 0xFD and (buf[2] & mavlink2.MAVLINK_IFLAG_SIGNED) != 0
        src = (m.get_srcSystem(), m.get_srcComponent())
        if self._signing is None:
            self.counters.accepted_signed += signed
            self.counters.accepted_unsigned += not signed
            return True
        if not signed:
            if not self.require_signed or m.get_msgId() in self.allow_unsigned:
                self.counters.accepted_unsigned += 1
                return True
            return self._reject(Rejection("unsigned", m.get_msgId(), src))
        return self._check_signature(buf, m.get_msgId(), src)

    def _check_signature(self, buf: bytes, msgid: int, src: tuple[int, int]) -> bool:
        assert self._signing is not None
        tag = hashlib.sha256(self._signing.key + buf[:-6]).digest()[:6]
        if not hmac.compare_digest(tag, buf[-6:]):
            return self._reject(Rejection("bad_signature", msgid, src))
        link_id = buf[-SIGNATURE_LEN]
        (timestamp,) = struct.unpack("<Q", buf[-12:-6] + b"\x00\x00")
        stream = (link_id, src[0], src[1])
        last = self._signing.streams.get(stream)
        if last is not None and timestamp <= last:
            return self._reject(Rejection("replay", msgid, src, f"timestamp {timestamp} <= {last}"))
        if last is None and timestamp + NEW_STREAM_MAX_LAG_TICKS < self._signing.newest:
            return self._reject(Rejection("replay", msgid, src, "new stream older than one minute"))
        self._signing.streams[stream] = timestamp
        self._signing.newest = max(self._signing.newest, timestamp)
        self.counters.accepted_signed += 1
        return True

    def _reject(self, r: Rejection) -> bool:
        name = f"rejected_{r.reason}"
        setattr(self.counters, name, getattr(self.counters, name) + 1)
        if self.on_reject is not None:
            self.on_reject(r)
        return False

    def _reset_parser(self) -> None:
        self._parser.buf = bytearray()
        self._parser.buf_index = 0
        self._parser.expected_length = mavlink2.HEADER_LEN_V1 + 2

    def _log(self, buf: bytes) -> None:
        if self.tlog is None:
            return
        t = self.clock() if self.clock else 0.0
        self.tlog.write(struct.pack(">Q", int(t * 1e6)) + buf)

    def statustext(self, severity: int, text: str) -> None:
        """Send a STATUSTEXT, cut to the 50 characters a single frame carries."""
        self.send(self.mav.statustext_encode(severity, text[:50].encode("ascii", "replace")))

    def close(self) -> None:
        self.link.close()
