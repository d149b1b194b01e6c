"""A MAVLink 2 endpoint over a `Link`, with signing checked the safe way, counters and a tlog.

pymavlink's own receive-side signing has three pitfalls (FACTS.md): its `allow_unsigned_callback` is
also asked about frames with a *bad* signature, the stream timestamp is recorded before the signature
is compared, and tags are compared with `!=`. So this endpoint parses with a key-less pymavlink object
(which only strips the signature) and verifies each signed frame itself:

1. the 48-bit tag = SHA-256(key ‖ frame without tag)[:6], compared with `hmac.compare_digest`;
2. only then the timestamp checks, all against *our own* clock at receive time, never against what
   others sent: a frame more than `max_ahead_s` (5 s) ahead of it is refused ("timestamp"); per stream
   (link id, sysid, compid) the timestamp must rise, and no frame may be older than our clock minus one
   minute (MAVLink 2 signing spec; "replay"), known stream or not, so the window moves on while we idle;
3. only then is the stream's timestamp recorded.

That check is `SigningVerifier`, also used by `companion.mesh_hub` to decide which frames it may learn
routes from. Sending uses pymavlink's signing (correct on that side) with the timestamp max(own clock,
last sent + 1), clamped to 48 bits (never wrapping); what we receive never moves it. The clock is
`clock` (a lockstep run passes simulated Unix time and stays deterministic: then the wall clock is never
read); an endpoint without one signs and checks against `time.time`.
"""

from __future__ import annotations

import functools
import hashlib
import hmac
import struct
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from types import ModuleType
from typing import Any, BinaryIO

from pymavlink.dialects.v20 import common as mavlink2

from sitl_core.keys import read_key_file
from sitl_core.links import Link

SIGNING_EPOCH_UNIX = 1420070400  # 2015-01-01T00:00:00Z
SIGNING_TICKS_PER_S = 100_000  # 10 µs units
MAX_LAG_S = 60.0  # MAVLink 2 signing: a frame may lag our clock by at most one minute
MAX_AHEAD_S = 5.0  # and may not be further ahead of it than this (clock skew between processes)
MAX_TIMESTAMP = 2**48 - 1
SIGNATURE_LEN = 13  # link id (1) + timestamp (6) + tag (6)
FRAME_MIN_V2 = mavlink2.HEADER_LEN_V2 + 2  # an unsigned MAVLink 2 frame's bytes besides its payload


def signing_timestamp(unix_s: float) -> int:
    return int((unix_s - SIGNING_EPOCH_UNIX) * SIGNING_TICKS_PER_S)


def is_signed(buf: bytes) -> bool:
    """A MAVLink 2 frame with the signed flag set."""
    return len(buf) > 2 and buf[0] == 0xFD and (buf[2] & mavlink2.MAVLINK_IFLAG_SIGNED) != 0


def signature_fields(buf: bytes) -> tuple[int, int]:
    """(link id, timestamp) of a signed frame."""
    (timestamp,) = struct.unpack("<Q", buf[-12:-6] + b"\x00\x00")
    return buf[-SIGNATURE_LEN], timestamp


def load_key(path: str) -> bytes:
    """A 32-byte MAVLink signing key from a file, through the one key loader (sitl_core.keys: raw or hex,
    mode 0600, never through a symlink); a KeyMaterialError is a ValueError naming the file."""
    return read_key_file(path, 32)


_HEADER_V2 = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
_SIGN_LINK_TS = struct.Struct("<BQ")


def _pack_v2(msg: Any, dialect: ModuleType, mav: Any, crc_extra: int, payload: bytes, force_mavlink1: bool = False) -> bytes:
    """pymavlink's `MAVLink_message._pack` for MAVLink 2, statement for statement (trailing zero bytes
    of the payload cut, one kept; header; CRC-16/MCRF4XX with the message's CRC extra; the signature
    SHA-256(key ‖ frame ‖ link id ‖ 48-bit timestamp)[:6], the timestamp then + 1), and the same
    attributes left on the message. tests/sitl_core/test_mav.py compares it with pymavlink's."""
    if force_mavlink1:
        return dialect.MAVLink_message._pack(msg, mav, crc_extra, payload, force_mavlink1=True)
    body = payload.rstrip(b"\x00") or payload[:1]
    signing = mav.signing
    flags = dialect.MAVLINK_IFLAG_SIGNED if signing.sign_outgoing else 0
    msg_id = msg._header.msgId
    mlen, seq, sysid, compid = len(body), mav.seq, mav.srcSystem, mav.srcComponent
    msg._payload = body
    msg._header = dialect.MAVLink_header(msg_id, incompat_flags=flags, compat_flags=0, mlen=mlen, seq=seq,
                                         srcSystem=sysid, srcComponent=compid)
    frame = _HEADER_V2.pack(253, mlen, flags, 0, seq, sysid, compid, msg_id & 0xFFFF, msg_id >> 16) + body
    crc = dialect.x25crc(frame[1:])
    crc.accumulate(bytes((crc_extra,)))
    msg._crc = crc.crc
    frame += _CRC.pack(crc.crc)
    if flags:
        frame += _SIGN_LINK_TS.pack(signing.link_id, signing.timestamp)[:7]
        frame += hashlib.sha256(signing.secret_key + frame).digest()[:6]
        signing.timestamp += 1
    msg._msgbuf = bytearray(frame)
    return frame


# message class -> (CRC extra, unpacker, size, field plan, positions of char[] fields in the field list); the
# plan is the unpacked tuple's index of each field in message order, or (start, end) of an array's items
_MSG_SHAPE: dict[Any, tuple[bytes, Any, int, tuple[Any, ...] | None, tuple[int, ...]]] = {}


def _msg_shape(msgtype: Any) -> tuple[bytes, Any, int, tuple[Any, ...] | None, tuple[int, ...]]:
    """What `_decode_v2` needs of a message class, worked out once: pymavlink's per-frame loops over
    `orders`/`lengths` (`tip = sum(len_map[:order])`, `isinstance(field, bytes)`) depend on the class only
    (a char[] field is one struct item 's', always bytes; no other struct code gives bytes)."""
    unpacker = msgtype.unpacker
    len_map, order_map = msgtype.lengths, msgtype.orders
    zero = unpacker.unpack(bytes(unpacker.size))
    if sum(len_map) == len(len_map):
        plan = None  # no arrays: field i is item order_map[i]
        items = [zero[order_map[i]] for i in range(len(zero))]
    else:
        steps: list[Any] = []
        items = []
        for order in order_map:
            n = len_map[order]
            tip = sum(len_map[:order])
            field = zero[tip]
            if n == 1 or isinstance(field, bytes):
                steps.append(tip)
                items.append(field)
            else:
                steps.append((tip, tip + n))
                items.append(None)
        plan = tuple(steps)
    chars = tuple(i for i, v in enumerate(items) if isinstance(v, bytes))
    return bytes((msgtype.crc_extra,)), unpacker, unpacker.size, plan, chars


def _decode_v2(parser: Any, dialect: ModuleType, frame: bytearray) -> Any:
    """pymavlink's `MAVLink.decode` of one MAVLink 2 frame whose magic, incompatibility flags (at most
    SIGNED) and length the caller has checked, by a parser without a signing key (this module checks
    signatures itself): the same checks in the same order, the same MAVErrors, the same message and
    attributes, with what depends only on the message class looked up once."""
    if parser.signing.secret_key is not None:
        return parser.decode(frame)
    mlen, incompat_flags, compat_flags, seq, src_system, src_component = frame[1:7]
    msg_id = frame[7] | frame[8] << 8 | frame[9] << 16
    signature_len = SIGNATURE_LEN if incompat_flags & dialect.MAVLINK_IFLAG_SIGNED else 0
    msgtype = dialect.mavlink_map.get(msg_id)
    if msgtype is None:
        return dialect.MAVLink_unknown(msg_id, frame)
    shape = _MSG_SHAPE.get(msgtype)
    if shape is None:
        shape = _MSG_SHAPE[msgtype] = _msg_shape(msgtype)
    crc_extra, unpacker, csize, plan, chars = shape
    end = len(frame) - 2 - signature_len
    crc = frame[end] | frame[end + 1] << 8
    crc2 = dialect.x25crc(frame[1:end] + crc_extra)
    if crc != crc2.crc and not dialect.MAVLINK_IGNORE_CRC:
        raise dialect.MAVError(f"invalid MAVLink CRC in msgID {msg_id} 0x{crc:04x} should be 0x{crc2.crc:04x}")
    if signature_len:
        parser.signing.sig_count += 1
    mbuf = frame[10:end]
    if len(mbuf) < csize:
        mbuf.extend(bytes(csize - len(mbuf)))
    mbuf = mbuf[:csize]
    try:
        t = unpacker.unpack(mbuf)
    except struct.error as emsg:
        raise dialect.MAVError(f"Unable to unpack MAVLink payload type={msgtype} payloadLength={len(mbuf)}: {emsg}") from None
    if plan is None:
        order_map = msgtype.orders
        tlist = [t[order_map[i]] for i in range(len(t))]
    else:
        tlist = [t[p] if p.__class__ is int else list(t[p[0]:p[1]]) for p in plan]
    for i in chars:
        tlist[i] = tlist[i].rstrip(b"\x00")
    try:
        m = msgtype(*tlist)
    except Exception as emsg:
        raise dialect.MAVError(f"Unable to instantiate MAVLink message of type {msgtype} : {emsg}") from None
    m._signed = False
    m._msgbuf = frame
    m._payload = frame[6:end]
    m._crc = crc
    m._header = dialect.MAVLink_header(msg_id, incompat_flags, compat_flags, mlen, seq, src_system, src_component)
    return m


@dataclass
class LinkCounters:
    """What an endpoint accepted and refused. Names match summary.json's `security` block."""

    received: int = 0
    accepted_signed: int = 0
    accepted_unsigned: int = 0
    rejected_unsigned: int = 0
    rejected_bad_signature: int = 0
    rejected_replay: int = 0
    rejected_timestamp: int = 0  # signed, valid tag, but too far ahead of our clock
    rejected_malformed: int = 0
    sent: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass
class Rejection:
    reason: str  # "unsigned" | "bad_signature" | "replay" | "timestamp" | "malformed"
    msgid: int | None
    src: tuple[int, int] | None
    detail: str = ""


class SendClock:
    """Signing timestamps for one sender: its own clock, at least one tick above the last one, clamped to
    48 bits (at the top it repeats, and receivers refuse the repeats as replays, rather than wrapping to
    0). Nothing received ever moves it."""

    def __init__(self, clock: Callable[[], float]) -> None:
        self.clock = clock
        self.last = -1

    def next(self) -> int:
        self.last = min(MAX_TIMESTAMP, max(0, signing_timestamp(self.clock()), self.last + 1))
        return self.last


class SigningVerifier:
    """The receive side of MAVLink 2 signing, in the safe order (module doc): tag, timestamps, record.

    `clock` (Unix seconds) is our own notion of now; None skips the two checks against it (ahead of it,
    older than it minus `max_lag_s`) and keeps only "each stream's timestamp rises", for a relay that
    does not share the senders' time axis (companion.mesh_hub).
    """

    def __init__(self, key: bytes, clock: Callable[[], float] | None, *, max_ahead_s: float = MAX_AHEAD_S,
                 max_lag_s: float = MAX_LAG_S) -> None:
        if len(key) != 32:
            raise ValueError("MAVLink signing key must be 32 bytes")
        self.key = key
        self.clock = clock
        self.max_ahead = int(max_ahead_s * SIGNING_TICKS_PER_S)
        self.max_lag = int(max_lag_s * SIGNING_TICKS_PER_S)
        self.streams: dict[tuple[int, int, int], int] = {}  # (link id, sysid, compid) -> last timestamp

    def verify(self, buf: bytes, msgid: int | None, src: tuple[int, int]) -> Rejection | None:
        """None if the signed frame `buf` is genuine and fresh (and then its timestamp is recorded)."""
        tag = hashlib.sha256(self.key + buf[:-6]).digest()[:6]
        if not hmac.compare_digest(tag, buf[-6:]):
            return Rejection("bad_signature", msgid, src)
        link_id, timestamp = signature_fields(buf)
        now = signing_timestamp(self.clock()) if self.clock is not None else None
        if now is not None and timestamp > now + self.max_ahead:
            return Rejection("timestamp", msgid, src,
                             f"timestamp {(timestamp - now) / SIGNING_TICKS_PER_S:.1f} s ahead of our clock")
        stream = (link_id, src[0], src[1])
        last = self.streams.get(stream)
        if last is not None and timestamp <= last:
            return Rejection("replay", msgid, src, f"timestamp {timestamp} <= {last}")
        if now is not None and timestamp + self.max_lag < now:
            return Rejection("replay", msgid, src,
                             f"{(now - timestamp) / SIGNING_TICKS_PER_S:.0f} s older than our clock")
        self.streams[stream] = timestamp
        return None


class MavEndpoint:
    """Send and receive MAVLink 2 messages on a link.

    `key` set: outgoing frames are signed; incoming frames must carry a valid, fresh signature unless
    their message id is in `allow_unsigned` (or `require_signed=False`, used on links where MAVSDK,
    which cannot sign, is a client). `on_reject` is told about every refused frame. `clock` (Unix
    seconds, default `time.time` for signing) is what signing timestamps are taken from and checked
    against; `max_ahead_s` bounds how far ahead of it a received frame may be.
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
        max_ahead_s: float = MAX_AHEAD_S,
    ) -> None:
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
        sign_clock = clock if clock is not None else time.time
        self._send_clock = SendClock(sign_clock)
        self._verifier: SigningVerifier | None = None
        if key is not None:
            self._verifier = SigningVerifier(key, sign_clock, max_ahead_s=max_ahead_s)
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = link_id

    # ---------------------------------------------------------------- sending
    def send(self, msg: Any) -> bytes:
        if self._verifier is not None:
            self.mav.signing.timestamp = self._send_clock.next()
        # The message's own pack() (its fields, in its order) hands the payload to _pack_v2 instead
        # of pymavlink's MAVLink_message._pack: the same frame, made with a third of the Python calls.
        msg._pack = functools.partial(_pack_v2, msg, self.dialect)
        try:
            buf: bytes = msg.pack(self.mav)
        finally:
            del msg._pack
        self.mav.seq = (self.mav.seq + 1) % 256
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
        n = len(datagram)
        if n >= FRAME_MIN_V2 and datagram[0] == 0xFD and not self._parser.buf_len():
            flags = datagram[2]
            if not flags & ~mavlink2.MAVLINK_IFLAG_SIGNED and n == FRAME_MIN_V2 + datagram[1] + (
                    SIGNATURE_LEN if flags else 0):
                return self._parse_one(datagram)
        return self._parse_stream(datagram)

    def _parse_stream(self, datagram: bytes) -> list[Any]:
        """`parse` through pymavlink's parser (any datagram: several frames, junk, a part of a frame)."""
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
                if self.tlog is not None:
                    self._log(bytes(m.get_msgbuf()))
        if self._parser.buf_len() > 0 and not msgs:
            # A truncated frame with nothing after it; datagrams carry whole frames, so drop it.
            self._reset_parser()
            self._reject(Rejection("malformed", None, None, "truncated frame"))
        return accepted

    def _parse_one(self, datagram: bytes) -> list[Any]:
        """`parse` of a datagram that is exactly one MAVLink 2 frame (the usual case): what
        `parse_buffer` does with it (its state machine finds this one frame and hands it to `decode`;
        a MAVError there makes a BAD_DATA), without feeding the parser byte-wise."""
        p = self._parser
        p.total_bytes_received += len(datagram)
        frame = bytearray(datagram)
        try:
            m = _decode_v2(p, self.dialect, frame)
        except self.dialect.MAVError as reason:
            p.total_receive_errors += 1
            self._reject(Rejection("malformed", None, None, str(reason.message)[:120]))
            return []
        except Exception as exc:  # as parse(): pymavlink raises bare struct errors on odd input
            self._reject(Rejection("malformed", None, None, str(exc)[:120]))
            return []
        p.total_packets_received += 1
        self.counters.received += 1
        if not self._admit(m):
            return []
        if self.tlog is not None:
            self._log(bytes(m.get_msgbuf()))
        return [m]

    def _admit(self, m: Any) -> bool:
        buf = bytes(m.get_msgbuf())
        signed = is_signed(buf)
        src = (m.get_srcSystem(), m.get_srcComponent())
        if self._verifier is None:
            self.counters.accepted_signed += signed
            self.counters.accepted_unsigned += not signed
            return True
        if not signed:
            if not self.require_signed or m.get_msgId() in self.allow_unsigned:
                self.counters.accepted_unsigned += 1
                return True
            return self._reject(Rejection("unsigned", m.get_msgId(), src))
        rejection = self._verifier.verify(buf, m.get_msgId(), src)
        if rejection is not None:
            return self._reject(rejection)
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
