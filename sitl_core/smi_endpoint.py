"""An authenticated SMI endpoint: DBC codec + SecOC + bus, the one object every SMI node talks through.

`send(name, values, now)` encodes with the DBC layout, appends the SecOC trailer and sends.
`poll(now)` drains the bus and returns only authentic, fresh, well-formed frames, decoded; everything
else is counted in `rejected` by reason (and reported to `on_reject`) and changes nothing.
"""

from __future__ import annotations

import struct
from collections import Counter
from collections.abc import Callable
from functools import lru_cache

from sitl_core.secoc import SmiAuth
from sitl_core.smi_bus import MAX_DRAIN, SmiBus
from swarm_proto.errors import SmiCodecError
from swarm_proto.smi import SmiCodec

RejectCallback = Callable[[str, int], None]  # (reason, can id)


@lru_cache(maxsize=1)
def default_codec() -> SmiCodec:
    """One compiled codec per process: loading the DBC costs ~50 ms, compiled layouts are immutable."""
    return SmiCodec()


class SmiEndpoint:
    def __init__(
        self,
        bus: SmiBus,
        auth: SmiAuth,
        codec: SmiCodec | None = None,
        on_reject: RejectCallback | None = None,
        accept: set[str] | None = None,
    ) -> None:
        self.bus = bus
        self.auth = auth
        self.codec = codec or default_codec()
        auth.bind(self.codec.boundary_of)
        self.on_reject = on_reject
        self.rejected: Counter[str] = Counter()
        # Frames of the DBC meant for other nodes are skipped before any crypto (a CAN controller's
        # acceptance filter: on a local:// bus not even queued here); ids outside the DBC are still
        # refused and counted.
        self._accept = None if accept is None else {self.codec.layout(n).frame_id for n in accept}
        if self._accept is not None:
            bus.accept_only(frozenset(self.codec.by_id) - self._accept)
        self._ignored = 0
        self._layouts = self.codec.layouts

    @property
    def ignored(self) -> int:
        """Frames of the DBC meant for other nodes, skipped here or by the bus's acceptance filter."""
        return self._ignored + self.bus.filtered

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def send(self, name: str, values: dict[str, float], now: float) -> bool:
        lay = self._layouts.get(name) or self.codec.layout(name)
        frame_id = lay.frame_id
        return self.bus.send(frame_id, self.auth.protect(frame_id, self.codec.encode(name, values)), now)

    def send_seq(self, name: str, seq: list[float], now: float) -> bool:
        """Hot-path send: physical values in the DBC layout's signal order (see SmiCodec.encode_seq)."""
        lay = self._layouts.get(name) or self.codec.layout(name)
        frame_id = lay.frame_id
        return self.bus.send(frame_id, self.auth.protect(frame_id, self.codec.encode_seq(lay, seq)), now)

    def poll(self, now: float, max_frames: int = MAX_DRAIN) -> list[tuple[str, dict[str, float]]]:
        frames = self.bus.drain(max_frames)
        if not frames:
            return []
        out: list[tuple[str, dict[str, float]]] = []
        by_id, accept, check = self.codec.by_id.get, self._accept, self.auth.check
        for msg in frames:
            frame_id = msg.arbitration_id
            lay = by_id(frame_id)
            if lay is None or msg.is_extended_id:
                self._reject("unknown_id", frame_id)
                continue
            if accept is not None and frame_id not in accept:
                self._ignored += 1
                continue
            auth, reason = check(frame_id, bytes(msg.data), lay.auth_len)
            if auth is None:
                self._reject(reason, frame_id)
                continue
            try:  # SmiCodec.decode without its two checks, both done above (known id, auth_len bytes)
                out.append((lay.name, lay._dec(auth)))  # type: ignore[attr-defined]
            except (SmiCodecError, struct.error):  # cannot happen for a verified frame of a known id, but never crash
                self._reject("malformed", frame_id)
        return out

    def _reject(self, reason: str, frame_id: int) -> None:
        self.rejected[reason] += 1
        if self.on_reject is not None:
            self.on_reject(reason, frame_id)

    def close(self) -> None:
        self.bus.close()
