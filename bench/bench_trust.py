"""What the trust boundaries cost (issue 8): µs per frame of each check, and the lockstep real-time factor
before/after side by side.

    python bench/bench_trust.py [--frames 2000] [--baseline GIT_REV] [--rounds 3] [--duration 20]

Part 1 times, in this process (CPU time, median of 5 batches of --frames):
  - SMI SecOC with a per-boundary keyring: protect + check of one 24-byte frame;
  - the FMU's attestation: Ed25519 sign (FMU side), verify (every receiver);
  - a mesh claim (SWARM_BID): identity signature (sender), verification uncached and cached (receivers);
  - the gateway's re-signing of one forwarded setpoint (MAVLink 2 signing under the next hop's key);
  - the receivers' check of a bid against the bidder's attested charge (companion.auction.over_charge) and
    against its attested position (companion.auction.position_off, then over_charge from that position).
Part 0 prints the SMI's cyclic load from the DBC (each frame's CAN FD length at its GenMsgCycleTime; the
attestation's two frames, 4 Hz each, with FMU_ATTEST_B at 48 bytes as before the position and at its DBC
length now), in bytes/s and as the bus time of CAN FD at 1 Mbit/s arbitration, 5 Mbit/s data (a frame's
time: 30 bits of arbitration phase + (8 x length + 28 CRC/ACK/stuff) bits of data phase, an estimate).
Part 2 (with --baseline REV): `swarm-sitl sim` of the ConOps for --duration simulated seconds on this tree
and on REV (checked out in a temporary git worktree with its own throw-away keys), alternating, --rounds
each, CPU time of the child; prints both real-time factors and their ratio. Nothing is asserted.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def _per_call_us(fn: Callable[[], object], n: int) -> float:
    runs = []
    for _ in range(5):
        t0 = time.process_time()
        for _ in range(n):
            fn()
        runs.append((time.process_time() - t0) / n * 1e6)
    return statistics.median(runs)


ARB_BPS, DATA_BPS = 1_000_000, 5_000_000  # CAN FD nominal and data bit rates of the estimate (part 0)


def _frame_s(length: int) -> float:
    return 30 / ARB_BPS + (8 * length + 28) / DATA_BPS


def part0() -> None:
    from swarm_proto import smi

    lays = [lay for lay in smi.SmiCodec().layouts.values() if lay.cycle_s > 0]
    before = {smi.FMU_ATTEST_B: 48}

    def load(old: bool) -> tuple[float, float, float, float]:
        total_b = total_s = att_b = att_s = 0.0
        for lay in lays:
            n = before.get(lay.name, lay.length) if old else lay.length
            b, t = n / lay.cycle_s, _frame_s(n) / lay.cycle_s
            total_b, total_s = total_b + b, total_s + t
            if lay.name in (smi.FMU_ATTEST_A, smi.FMU_ATTEST_B):
                att_b, att_s = att_b + b, att_s + t
        return total_b, total_s, att_b, att_s

    print(f"{'SMI cyclic load per agent (DBC)':44s} {'bytes/s':>9s} {'bus %':>7s} {'attest B/s':>10s} {'attest %':>8s}")
    for name, old in (("before: FMU_ATTEST_B 48 bytes", True), (f"after: FMU_ATTEST_B {smi.SmiCodec().layout(smi.FMU_ATTEST_B).length} bytes (PosN, PosE)", False)):
        tb, ts, ab, at = load(old)
        print(f"{name:44s} {tb:9.0f} {100 * ts:7.2f} {ab:10.0f} {100 * at:8.3f}")
    print()


def part1(n: int) -> None:
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from companion.claims import ClaimSigner, ClaimVerifier
    from companion.dialect import load_dialect
    from sitl_core.links import memory_pair
    from sitl_core.mav import MavEndpoint
    from sitl_core.secoc import SmiAuth
    from swarm_proto import attestation

    tx, rx = SmiAuth({"smi-core": bytes(16)}, 0), SmiAuth({"smi-core": bytes(16)}, 0)
    tx.bind({0x10: "smi-core"})
    rx.bind({0x10: "smi-core"})
    payload = bytes(10)
    smi_us = _per_call_us(lambda: rx.check(0x10, tx.protect(0x10, payload), 10), n)

    sk = Ed25519PrivateKey.generate()
    seq = iter(range(10**9))
    sign_us = _per_call_us(lambda: attestation.make(sk, 0, (0, 1, 0), 0, 5, 80.0, next(seq), 1.8e9), n // 4)
    fresh_atts = iter([attestation.make(sk, 0, (0, 1, 0), 0, 5, 80.0, 10**6 + k, 1.8e9) for k in range(5 * (n // 4))])
    verify_us = _per_call_us(lambda: attestation.verify(next(fresh_atts), sk.public_key()), n // 4)  # never cached

    d = load_dialect()
    mav = d.MAVLink(None, 1, 191)
    signer, verifier = ClaimSigner(d, sk), ClaimVerifier({0: sk.public_key()})

    def bid(k: int) -> object:
        return mav.swarm_bid_encode(k, 1, 0.0, 0.0, [float(k)] * 16, list(range(16)), 0, 0, 0, 0, 0, 1, 16)

    def wire(m: object) -> object:
        m.pack(mav)  # type: ignore[attr-defined]  # as received: the verifier reads the frame's own bytes
        return m

    counter = iter(range(10**9))
    claim_sign_us = _per_call_us(lambda: wire(signer.sign(bid(next(counter)))), n // 4)
    fresh = iter(range(10**9))
    claim_verify_us = _per_call_us(lambda: verifier.check(wire(signer.sign(bid(next(fresh))))), n // 4) - claim_sign_us
    same = wire(signer.sign(bid(7)))
    cached_us = _per_call_us(lambda: verifier.check(same), n)

    a, _b = memory_pair()
    ep = MavEndpoint(a, 1, 25, key=bytes(32), clock=lambda: 1.8e9)
    sp = ep.mav.set_position_target_local_ned_encode(0, 1, 1, 1, 0xDF8, 10.0, 0, -20, 0, 0, 0, 0, 0, 0, 0, 0)
    resign_us = _per_call_us(lambda: ep.send(sp), n)

    from companion.aead import AeadLink

    air_a, air_b = memory_pair()
    tx_aead, rx_aead = AeadLink(air_a, bytes(32), 0), AeadLink(air_b, bytes(32), 1)
    frame = bytes(same.get_msgbuf())  # type: ignore[attr-defined]

    def seal_open() -> None:
        tx_aead.send(frame)
        rx_aead.recv()

    aead_us = _per_call_us(seal_open, n)

    from companion.auction import AuctionParams, BidChunk, over_charge
    from companion.claims import AttestedCharges
    from companion.health import Health
    from companion.mission import MissionSpec, build_mission

    mission = build_mission(MissionSpec(((20.0, -40.0), (20.0, 40.0), (140.0, 40.0), (140.0, -40.0)), 16,
                                        footprint_m=10.0))
    charges = AttestedCharges({0: sk.public_key()})
    held_att = attestation.make(sk, 0, (0, 0, 0), 0, 0, 40.0, 3, 1.8e9)
    charges.offer(held_att)
    chunk = BidChunk(1, 0, 0, 1, tuple((t, 50.0) for t in sorted(mission.tasks)[:16]), (0.0, 0.0), Health(), 0, 3, 40)
    params = AuctionParams()

    def charge_check() -> None:
        soc, _ = charges.judge(0, chunk.att_seq, chunk.att_soc, 1.8e9 + 0.5)
        over_charge(params, mission.tasks, chunk, soc, 25.0, None)

    charge_us = _per_call_us(charge_check, n)

    from companion.auction import position_off
    from companion.claims import attested_position

    placed_att = attestation.make(sk, 0, (0, 0, 0), 0, 0, 40.0, 4, 1.8e9, (1.0, 2.0))
    charges.offer(placed_att)
    placed = dataclasses.replace(chunk, att_seq=4, pos=(1.0, 5.0))

    def position_check() -> None:
        soc, _ = charges.judge(0, placed.att_seq, placed.att_soc, 1.8e9 + 0.5)
        att = charges.named(0, placed.att_seq)
        where = attested_position(att, (0.0, 3.0)) if att is not None else None
        if not position_off(placed.pos, where, 0.5):
            over_charge(params, mission.tasks, placed, soc, 25.0, None, where)

    position_us = _per_call_us(position_check, n)
    offer_us = _per_call_us(lambda: charges.offer(held_att), n)

    rows = [
        ("SMI SecOC, per-boundary keyring: protect + check (24-byte frame)", smi_us),
        ("FMU attestation: Ed25519 sign (FMU, on change and every 250 ms)", sign_us),
        ("FMU attestation: verify (each receiver, each new attestation)", verify_us),
        ("mesh claim (SWARM_BID): identity signature (sender)", claim_sign_us),
        ("mesh claim: verification, new frame (each receiver)", claim_verify_us),
        ("mesh claim: verification, repeated frame (cache hit)", cached_us),
        ("gateway: re-sign one forwarded frame (MAVLink 2 signing)", resign_us),
        (f"mesh AEAD (optional): seal + open one {len(frame)}-byte frame, ChaCha20-Poly1305", aead_us),
        ("bid charge: judge + over_charge, a new 16-cost chunk (each receiver)", charge_us),
        ("bid charge: attestation relayed again, kept (each receiver, each state)", offer_us),
        ("bid charge + position: judge, position_off, over_charge from the FMU's", position_us),
    ]
    print(f"{'check':70s} {'µs/frame':>9s}")
    for name, us in rows:
        print(f"{name:70s} {us:9.1f}")


def _sim_cpu_s(tree: Path, keys: Path, duration: float, scenario: str = "conops-motor-fault") -> tuple[float, float]:
    """(simulated s, CPU s of the child) of one lockstep run of `scenario` on `tree`."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    with tempfile.TemporaryDirectory() as out:
        env = {**os.environ, "PYTHONPATH": str(tree)}
        subprocess.run([sys.executable, "-m", "swarm_sitl", "sim", "--scenario", scenario, "--duration", f"{duration:g}",
                        "--keys", str(keys), "--out", out + "/run", "--no-report", "--no-progress"], cwd=tree, env=env,
                       check=True, stdout=subprocess.DEVNULL)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return duration, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def part2(baseline: str, rounds: int, duration: float) -> None:
    with tempfile.TemporaryDirectory(prefix="bench_trust_") as tmp:
        base = Path(tmp) / "base"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(base), baseline], check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            from swarm_sitl.scenario import load_scenario, scenario_to_toml

            conops = load_scenario("conops-motor-fault")
            sealed = Path(tmp) / "conops-aead.toml"
            sealed.write_text(scenario_to_toml(dataclasses.replace(conops, mesh=dataclasses.replace(conops.mesh, aead=True))))
            runs = (("before", base, "conops-motor-fault"), ("after", ROOT, "conops-motor-fault"),
                    ("after+AEAD", ROOT, str(sealed)))
            rtf: dict[str, list[float]] = {name: [] for name, _, _ in runs}
            for k in range(rounds):
                for name, tree, scenario in runs:
                    sim, cpu = _sim_cpu_s(tree, Path(tmp) / f"keys-{name}", duration, scenario)
                    rtf[name].append(sim / cpu)
                    print(f"round {k + 1} {name:10s}: {sim:g} s simulated in {cpu:.1f} s CPU = {sim / cpu:.2f}x", flush=True)
            b, a, e = (statistics.median(rtf[n]) for n, _, _ in runs)
            print(f"lockstep ConOps, CPU real-time factor, median of {rounds}: before ({baseline}) {b:.2f}x, "
                  f"after {a:.2f}x (x{a / b:.2f}), after with mesh AEAD {e:.2f}x (x{e / b:.2f})")
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)], check=False)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=2000)
    p.add_argument("--baseline", help="git revision to compare the lockstep speed with (e.g. the commit before)")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--duration", type=float, default=20.0)
    a = p.parse_args()
    part0()
    part1(a.frames)
    if a.baseline:
        part2(a.baseline, a.rounds, a.duration)


if __name__ == "__main__":
    main()
