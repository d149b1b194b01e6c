"""Optional authenticated encryption of the mesh (paper H-07: "authenticated encryption on SMI and COM").

MAVLink 2 signing authenticates but leaves every position, bid and health vector readable by anyone in
radio range. `AeadLink` wraps a mesh link and seals every datagram with ChaCha20-Poly1305:

    datagram = MAGIC (2 B) ‖ nonce (12 B) ‖ ciphertext ‖ tag (16 B)

under a key derived from the swarm key (HKDF-SHA256, info "swarm-sitl mesh aead v1"): only members can
read the air. The nonce is the sender's node id (2 B) ‖ a 10-byte counter that starts at `nonce_start`
(the wall clock in real time, 0 in lockstep for determinism) and only rises, so a (key, nonce) pair is
never used twice. A datagram that does not open is dropped and counted (`rejected_aead`); the MAVLink
signature and identity checks inside still apply (a replayed ciphertext opens and is then refused as a
replay). Enable with `[mesh] aead = true` in a scenario; its cost per frame is in bench/bench_trust.py.
"""

from __future__ import annotations

from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

from sitl_core.links import Link

MAGIC = b"\xa7\xe1"  # never a MAVLink start byte (0xFD / 0xFE)
NONCE_LEN = 12
TAG_LEN = 16
COUNTER_MAX = (1 << 80) - 1


def mesh_key(swarm_key: bytes) -> bytes:
    return HKDF(hashes.SHA256(), 32, salt=None, info=b"swarm-sitl mesh aead v1").derive(swarm_key)


class AeadLink:
    """A `Link` that seals what it sends and opens what it receives (see the module doc)."""

    def __init__(self, link: Link, swarm_key: bytes, node: int, nonce_start: int = 0) -> None:
        self.link = link
        self._aead = ChaCha20Poly1305(mesh_key(swarm_key))
        self._node = (node & 0xFFFF).to_bytes(2, "big")
        self._counter = nonce_start
        self.rejected_aead = 0
        self.sealed = 0

    def send(self, data: bytes) -> None:
        self._counter += 1
        if self._counter > COUNTER_MAX:
            raise ValueError("mesh AEAD nonce space exhausted; re-key the swarm")
        nonce = self._node + self._counter.to_bytes(10, "big")
        self.sealed += 1
        self.link.send(MAGIC + nonce + self._aead.encrypt(nonce, data, MAGIC))

    def recv(self) -> list[bytes]:
        out = []
        for d in self.link.recv():
            if len(d) < 2 + NONCE_LEN + TAG_LEN or d[:2] != MAGIC:
                self.rejected_aead += 1
                continue
            try:
                out.append(self._aead.decrypt(d[2 : 2 + NONCE_LEN], d[2 + NONCE_LEN :], MAGIC))
            except InvalidTag:
                self.rejected_aead += 1
        return out

    def close(self) -> None:
        self.link.close()
