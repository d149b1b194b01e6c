"""Mesh Hub: a ground relay that plays the radio medium for real-time runs.

Every companion sends its mesh frames to the hub (`--mesh hub://127.0.0.1:PORT`); the hub forwards
each datagram to every other agent it has heard from, dropping it with the same loss model as the
lockstep mesh (`link_model(distance)` from the senders' and receivers' positions in their last
SWARM_AGENT_STATE, plus an extra scenario loss) and delaying it by the model's delay. Like a radio it
carries every frame unchanged, the receivers' MavEndpoints judge them; but it learns an agent's address
and position only from frames whose MAVLink 2 signature verifies under the swarm key (`--swarm-key
FILE`), checked by `sitl_core.mav.SigningVerifier` (tag, then each stream's timestamp must rise). A frame
that does not verify is relayed but changes no route and no position (`unverified` in the stats); a
sysid already bound to one address moves to another only with a verified frame newer than the last seen
from that sysid, so a replayed genuine frame from a new address cannot steal a route. An address speaks
for one sysid, the first it sent verified frames of: a frame it sends in another agent's name (a
companion holding the swarm key lying as agent Y) is that address's transmission, relayed from its
radio (its position, its node loss) to every other agent, Y included, and teaches nothing (`foreign` in
the stats; Y's route and position stay Y's). Every frame goes to every agent but the address that sent
it. A hub without a swarm key learns from every frame (no protection: tests and hand-run experiments only).

Route binding (trust boundary: every companion holds the swarm key, so a signature cannot tell agent Y's
frames from a forger's that signs in Y's name with newer timestamps from a second socket on the host):
the launcher, which starts every agent's vehicle, tells the hub over the control channel which
addresses are agent S's radio (control "bind" below; swarm_sitl.realtime binds each vehicle's sockets
before the companions speak, and again when a vehicle restarts or exits). Once any binding exists, or
from the start with `--bound-routes` (as the launcher starts it: fail closed), the hub learns sysid S
only from S's bound addresses; a frame in S's name from another agent's radio is `foreign` (above); a
datagram from an address bound to nobody is no agent's radio and is dropped (`unbound` in the stats);
an unbound sysid has no route. Without any binding and without `--bound-routes` the rules above alone
hold (tests and hand-run hubs), and a restarted companion's newer signed frames take its route back.

    python -m companion.mesh_hub --port 14650 --swarm-key keys/swarm.key [--control-key keys/hub-control.key]
        [--bound-routes] [--loss 0.1] [--range 1000]

Bounded: at most `MAX_QUEUE` frames wait for delivery (older ones are dropped and counted) and the
loop ends after --duration seconds or on SIGTERM/SIGINT.

Control (only with `--control-key FILE`: the launcher's own hub-control key, sitl_core.keys LAUNCHER_KINDS,
which no companion holds; never the swarm key, which every companion holds): a datagram `CONTROL_MAGIC ‖
HMAC-SHA256(key, body) ‖ body` (JSON, built by `control_datagram`; `n` must rise, so a recorded one cannot
be replayed) is a command to the hub itself, never relayed. The real-time launcher plays the scenario's
world with it:
- `{"op": "tap", "on": true, "n": N}`: the sender becomes a tap. It gets a copy of every datagram the
  agents send (an eavesdropper in radio range), and what it sends is put on the air to every agent
  without the hub learning an address or a position from it (an intruder's transmitter: a frame in
  agent X's name does not divert X's traffic), X included, lossless and at once (as lockstep's
  `LockstepMesh.inject`, so both modes count the same refusals);
- `{"op": "loss", "sysid": S, "p": P, "n": N}`: frames from and to mesh sysid S are also dropped with
  probability P (a radio_loss fault on that agent; P = 0 clears it);
- `{"op": "bind", "sysid": S, "addrs": [[HOST, PORT], ...], "n": N}`: agent S's radio is at these
  addresses (at most MAX_BIND_ADDRS; none: S has no radio), replacing S's last binding; an address
  bound to S speaks for S only. The hub answers the sender `{"op": "bound", "sysid": S, "n": N}` under
  the control key, so the launcher knows the binding holds before the companion speaks.
Control datagrams without a key, with a bad tag or an old `n` are dropped and counted (`control_refused`);
authentic ones whose body is not one of these objects (an unknown op or field, a wrong type, `p`
not a finite number in [0, 1], `sysid` not an integer 1..255, `n` not an integer, an address not
[IPv4, 1..65535]) are dropped and counted as `control_rejected` in the stats. Nothing a datagram holds
makes `poll` raise.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import heapq
import hmac
import ipaddress
import json
import math
import signal
import socket
import time
from collections.abc import Callable
from typing import Any, TypeGuard

import numpy as np

from companion.dialect import load_dialect
from companion.mesh import LinkModel, radio_link_model
from sitl_core.mav import SigningVerifier, is_signed, load_key, signature_fields

MAX_QUEUE = 20_000
MAX_TAPS = 4
CONTROL_MAGIC = b"SWHC1"  # a MAVLink frame starts with 0xFD or 0xFE, so this never is one
TAG_LEN = 32
CONTROL_FIELDS = {"tap": {"op", "n", "on"}, "loss": {"op", "n", "sysid", "p"},
                  "bind": {"op", "n", "sysid", "addrs"}}  # allowed keys per op
MAX_BIND_ADDRS = 16  # one agent's radio: its vehicle process's few sockets
Addr = tuple[str, int]


def control_datagram(key: bytes, body: dict[str, Any]) -> bytes:
    """A hub command authenticated with the hub's control key (see the module doc)."""
    payload = json.dumps(body, separators=(",", ":"), sort_keys=True).encode()
    return CONTROL_MAGIC + hmac.new(key, payload, hashlib.sha256).digest() + payload


def valid_control_tag(key: bytes, data: bytes) -> bool:
    """Is `data` (CONTROL_MAGIC ‖ tag ‖ body) authenticated with `key`?"""
    tag, payload = data[len(CONTROL_MAGIC):len(CONTROL_MAGIC) + TAG_LEN], data[len(CONTROL_MAGIC) + TAG_LEN:]
    return hmac.compare_digest(tag, hmac.new(key, payload, hashlib.sha256).digest())


def control_body(data: bytes) -> Any:
    """The JSON body of a control datagram whose tag was checked (None if it is not JSON: a ValueError
    for bad JSON or UTF-8, a RecursionError for an absurdly nested one)."""
    try:
        return json.loads(data[len(CONTROL_MAGIC) + TAG_LEN:])
    except (ValueError, RecursionError):
        return None


def _is_int(v: Any) -> TypeGuard[int]:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_addr(v: Any) -> bool:
    """[host, port]: an IPv4 address in dotted form and a port 1..65535."""
    if not isinstance(v, list) or len(v) != 2 or not isinstance(v[0], str) or not _is_int(v[1]):
        return False
    try:
        return isinstance(ipaddress.ip_address(v[0]), ipaddress.IPv4Address) and 1 <= v[1] <= 65535
    except ValueError:
        return False


def valid_control_body(body: Any) -> bool:
    """An authenticated control body is one of the three commands of the module doc, with sane values."""
    if not isinstance(body, dict) or not isinstance(body.get("op"), str) or body["op"] not in CONTROL_FIELDS:
        return False
    if not set(body) <= CONTROL_FIELDS[body["op"]] or not _is_int(body.get("n")) or body["n"] < 0:
        return False
    if body["op"] == "tap":
        return isinstance(body.get("on", True), bool)
    sysid = body.get("sysid")
    if not _is_int(sysid) or not 1 <= sysid <= 255:
        return False
    if body["op"] == "bind":
        addrs = body.get("addrs")
        return isinstance(addrs, list) and len(addrs) <= MAX_BIND_ADDRS and all(map(_is_addr, addrs))
    p = body.get("p", 0.0)
    if isinstance(p, bool) or not isinstance(p, int | float):
        return False
    return math.isfinite(p) and 0.0 <= p <= 1.0


class MeshHub:
    def __init__(self, port: int, link_model: LinkModel, extra_loss: float = 0.0, seed: int = 1,
                 host: str = "127.0.0.1", clock: Callable[[], float] = time.monotonic,
                 control_key: bytes | None = None, swarm_key: bytes | None = None,
                 signing_clock: Callable[[], float] | None = None, bound_routes: bool = False) -> None:
        """`swarm_key`: learn routes and positions only from frames signed with it (module doc).
        `signing_clock`: the agents' signing time (Unix seconds) if the caller has it; the hub then also
        refuses to learn from frames too far ahead of it or a minute behind (MavEndpoint's checks).
        `bound_routes`: routes come from the launcher's bindings only, from the start (fail closed)."""
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        # No SO_REUSEADDR: with it, any local process could bind this port too and take every frame sent here.
        self.sock.bind((host, port))
        self.sock.setblocking(False)
        self.link_model = link_model
        self.extra_loss = extra_loss
        self.rng = np.random.default_rng(seed)
        self.clock = clock
        self.dialect = load_dialect()
        self._parser: Any = self.dialect.MAVLink(None)
        self._parser.robust_parsing = True
        self.addr_of: dict[int, Addr] = {}  # mesh sysid -> address
        self.sysid_at: dict[Addr, int] = {}  # address -> the one sysid it speaks for (its radio's)
        self.bound: dict[int, frozenset[Addr]] = {}  # mesh sysid -> its radio's addresses (control "bind")
        self.bound_routes = bound_routes
        self.pos: dict[int, tuple[float, float, float]] = {}
        self._queue: list[tuple[float, int, tuple[str, int], bytes]] = []
        self._last_due: dict[tuple[int | None, int], float] = {}  # (src, dst) -> last delivery time
        self._seq = 0
        self.stats = {"received": 0, "forwarded": 0, "dropped": 0, "overflow": 0, "unverified": 0, "foreign": 0,
                      "unbound": 0, "control_rejected": 0, "node_loss_dropped": 0}  # node_loss_dropped: part of dropped
        self.verifier = SigningVerifier(swarm_key, signing_clock) if swarm_key is not None else None
        self._newest: dict[int, int] = {}  # mesh sysid -> newest verified signing timestamp
        self.control_key = control_key
        self.taps: list[tuple[str, int]] = []
        self.node_loss: dict[int, float] = {}  # mesh sysid -> extra loss both ways (control "loss")
        self._control_n = -1
        self.control_stats = {"control": 0, "control_refused": 0, "injected": 0, "tapped": 0, "bind": 0}

    @property
    def port(self) -> int:
        return int(self.sock.getsockname()[1])

    @property
    def binding(self) -> bool:
        """Routes only from the launcher's bindings: asked for at start, or once any binding exists."""
        return self.bound_routes or bool(self.bound)

    def _learn(self, data: bytes, addr: tuple[str, int], learn: bool = True) -> int | None:
        try:
            msgs = self._parser.parse_buffer(data) or []
        except Exception:  # a radio carries garbage too; the receivers count it as malformed
            self._parser.buf = bytearray()
            return None
        sysid = None
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                continue
            sysid = m.get_srcSystem()
            if not learn or not self._trusted(m, addr):
                continue
            old = self.addr_of.get(sysid)
            if not self.binding:  # no launcher bindings: the address a sysid last spoke from is its radio
                if old is not None and old != addr:
                    self.sysid_at.pop(old, None)  # the agent moved (a restart): its old address speaks for nobody
                self.sysid_at[addr] = sysid
            self.addr_of[sysid] = addr
            xyz = (float(m.x), float(m.y), float(m.z)) if m.get_type() == "SWARM_AGENT_STATE" else None
            if xyz is not None and all(map(math.isfinite, xyz)):
                self.pos[sysid] = xyz
        return sysid

    def _trusted(self, m: Any, addr: tuple[str, int]) -> bool:
        """May frame `m`, heard from `addr`, teach the hub its sender's address and position?"""
        sysid = m.get_srcSystem()
        if self.sysid_at.get(addr, sysid) != sysid or (self.binding and addr not in self.bound.get(sysid, ())):
            self.stats["foreign"] += 1  # an agent's radio in another's name: relayed, teaches nothing
            return False
        if self.verifier is None:
            return True
        buf = bytes(m.get_msgbuf())
        if not is_signed(buf) or self.verifier.verify(buf, m.get_msgId(), (sysid, m.get_srcComponent())):
            self.stats["unverified"] += 1
            return False
        timestamp = signature_fields(buf)[1]
        newest = self._newest.get(sysid, -1)
        if self.addr_of.get(sysid, addr) != addr and timestamp <= newest:
            self.stats["unverified"] += 1  # genuine but older than what the bound address sent: a replay
            return False
        self._newest[sysid] = max(newest, timestamp)
        return True

    def _control(self, data: bytes, addr: tuple[str, int]) -> None:
        if self.control_key is None or not valid_control_tag(self.control_key, data):
            self.control_stats["control_refused"] += 1
            return
        body = control_body(data)
        if not valid_control_body(body):
            self.stats["control_rejected"] += 1
            return
        if body["n"] <= self._control_n:
            self.control_stats["control_refused"] += 1
            return
        self._control_n = body["n"]
        self.control_stats["control"] += 1
        if body["op"] == "bind":
            self._bind(int(body["sysid"]), frozenset((str(h), int(p)) for h, p in body["addrs"]))
            with contextlib.suppress(OSError):  # the launcher waits for this before its companion speaks
                self.sock.sendto(control_datagram(self.control_key, {"op": "bound", "sysid": body["sysid"],
                                                                     "n": body["n"]}), addr)
        elif body["op"] == "tap":
            if addr in self.taps:
                self.taps.remove(addr)
            if body.get("on", True):
                self.taps = (self.taps + [addr])[-MAX_TAPS:]
        else:
            p = float(body.get("p", 0.0))
            if p > 0.0:
                self.node_loss[int(body["sysid"])] = p
            else:
                self.node_loss.pop(int(body["sysid"]), None)

    def _bind(self, sysid: int, addrs: frozenset[Addr]) -> None:
        """Agent `sysid`'s radio is at `addrs` from now on (none: it has no radio, e.g. its vehicle exited):
        the hub learns `sysid` from nothing else, and those addresses speak for `sysid` only."""
        self.control_stats["bind"] += 1
        for a in self.bound.pop(sysid, frozenset()):
            self.sysid_at.pop(a, None)
        if self.addr_of.get(sysid) not in addrs:  # the route waits for the first verified frame from the new radio
            self.addr_of.pop(sysid, None)
        for a in addrs:
            other = self.sysid_at.get(a)
            if other is not None and other != sysid:  # the address was another agent's (a port reused): no longer
                self.bound[other] = self.bound.get(other, frozenset()) - {a}
                if self.addr_of.get(other) == a:
                    self.addr_of.pop(other)
            self.sysid_at[a] = sysid
        self.bound[sysid] = addrs

    def poll(self) -> None:
        now = self.clock()
        for _ in range(1024):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                continue
            addr = (addr[0], addr[1])
            if data.startswith(CONTROL_MAGIC):
                self._control(data, addr)
                continue
            self.stats["received"] += 1
            injected = addr in self.taps
            if not injected and self.binding and addr not in self.sysid_at:
                self.stats["unbound"] += 1  # no agent's radio is there (a second socket on the host): dropped
                continue
            claimed = self._learn(data, addr, learn=not injected)
            src = self.sysid_at.get(addr, claimed)  # the radio that sent it (an unknown one: whom it names)
            if injected:
                self.control_stats["injected"] += 1
            else:
                self._copy_to_taps(data)
            for dst, daddr in sorted(self.addr_of.items()):
                if daddr == addr:  # every agent hears it but the one transmitting
                    continue
                if len(self._queue) >= MAX_QUEUE:
                    self.stats["overflow"] += 1
                    continue
                # An intruder's frame reaches every agent, the one it names too, lossless and at once: the
                # same air as lockstep's LockstepMesh.inject, so both count the same refusals.
                due = now if injected else self._due(now, src, dst)
                if due is None:
                    self.stats["dropped"] += 1
                    continue
                heapq.heappush(self._queue, (due, self._seq, daddr, data))
                self._seq += 1
        while self._queue and self._queue[0][0] <= now:
            _, _, daddr, data = heapq.heappop(self._queue)
            try:
                self.sock.sendto(data, daddr)
                self.stats["forwarded"] += 1
            except OSError:
                self.stats["dropped"] += 1

    def _due(self, now: float, src: int | None, dst: int) -> float | None:
        """When a frame sent by `src`'s radio reaches `dst` (None: the radio lost it)."""
        d = math.dist(self.pos.get(src or -1, (0, 0, 0)), self.pos.get(dst, (0, 0, 0)))
        p_link, delay = self.link_model(d)
        radio = (1 - p_link) * (1 - self.extra_loss)
        keep = radio
        if self.node_loss:
            keep *= (1 - self.node_loss.get(src or -1, 0.0)) * (1 - self.node_loss.get(dst, 0.0))
        r = self.rng.random()
        if r >= keep:
            if r < radio:  # the radio alone would have carried it: the scenario's node loss took it
                self.stats["node_loss_dropped"] += 1
            return None
        # A radio link is FIFO: the delay follows the distance, which changes between frames, but a frame
        # never overtakes an earlier one of the same sender to the same receiver (MAVLink signing would
        # refuse the overtaken one as a replay).
        due = max(now + delay, self._last_due.get((src, dst), -math.inf))
        self._last_due[(src, dst)] = due
        return due

    def _copy_to_taps(self, data: bytes) -> None:
        for tap in self.taps:
            try:
                self.sock.sendto(data, tap)
                self.control_stats["tapped"] += 1
            except OSError:
                continue  # the tap went away; it stays until replaced (at most MAX_TAPS)

    def run(self, duration_s: float, rate_hz: float = 1000.0) -> None:
        stop = {"flag": False}

        def on_signal(signum: int, frame: Any) -> None:
            stop["flag"] = True

        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)
        end = time.monotonic() + duration_s
        while not stop["flag"] and time.monotonic() < end:
            self.poll()
            time.sleep(1.0 / rate_hz)

    def close(self) -> None:
        self.sock.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m companion.mesh_hub", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--port", type=int, default=14650)
    ap.add_argument("--loss", type=float, default=0.0, help="extra loss probability on every link")
    ap.add_argument("--range", type=float, default=1000.0, help="radio range, m")
    ap.add_argument("--delay", type=float, default=0.002, help="base delay, s")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--control-key", help="the launcher's hub-control key file (keys/hub-control.key): accept "
                    "control datagrams authenticated with it; without it every control datagram is refused")
    ap.add_argument("--swarm-key", help="swarm key file: learn routes only from frames signed with it")
    ap.add_argument("--bound-routes", action="store_true", help="learn each sysid only from the addresses the "
                    "launcher binds it to (control \"bind\"); before its binding a sysid has no route (fail closed)")
    a = ap.parse_args(argv)
    key = load_key(a.control_key) if a.control_key else None
    swarm_key = load_key(a.swarm_key) if a.swarm_key else None
    if key is not None and key == swarm_key:  # fail closed: every companion holds the swarm key
        raise SystemExit("mesh hub: --control-key is the swarm key; every companion holds it (use keys/hub-control.key)")
    if a.bound_routes and key is None:  # nobody could ever bind a route: a hub that relays nothing
        raise SystemExit("mesh hub: --bound-routes needs --control-key (the launcher binds the routes over it)")
    hub = MeshHub(a.port, radio_link_model(a.delay, a.range), a.loss, a.seed, control_key=key, swarm_key=swarm_key,
                  bound_routes=a.bound_routes)
    print(f"mesh hub on 127.0.0.1:{hub.port}, loss {a.loss:.0%}, range {a.range:g} m, "
          + ("learning only from signed frames" if swarm_key else "no swarm key: learning from every frame")
          + (", routes only as the launcher binds them" if a.bound_routes else ""), flush=True)
    try:
        hub.run(a.duration)
    finally:
        hub.close()
        print(f"mesh hub stopped: {hub.stats}" + (f" control {hub.control_stats}" if key else ""), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
