"""How long a proximity scan waits in the companion's socket before its step reads it (companion.sensor_wire):
the wait SensorPort adds to a scan's age from the kernel's receive stamp (SO_TIMESTAMP), so τ_OD is not
shortened by it. The figure tests/companion/test_sensor_wire.py used to bound by 1 s of wall clock.

    python bench/bench_sensor_wire.py [--seconds 10] [--busy N]

A sender thread sends one scan every 1/20 s (the sensor's rate) to a SensorPort-like socket on loopback; the
reader wakes at the companion's 50 Hz step and drains it. Per scan it prints, in ms, p50 / p99 / max of
  - delivery: kernel stamp - the sender's clock just before sendto (loopback: the kernel's own path);
  - wait: the reader's clock when it read the scan - the kernel stamp (what `scan_t` counts, × speed).
`--busy N` runs N busy-loop processes beside it (the machine under load). Nothing is asserted.
"""

from __future__ import annotations

import argparse
import multiprocessing
import socket
import statistics
import struct
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from benchutil import load  # noqa: E402

from companion.odcas import Contact  # noqa: E402
from companion.sensor_wire import MAX_DATAGRAM, SO_TIMESTAMP, encode  # noqa: E402

SENSOR_HZ, STEP_HZ = 20.0, 50.0


def _busy(stop_at: float) -> None:
    while time.time() < stop_at:
        pass


def _ms(xs: list[float]) -> str:
    if not xs:
        return "none"
    s = sorted(xs)
    p99 = s[min(len(s) - 1, int(0.99 * len(s)))]
    return f"p50 {statistics.median(s) * 1e3:7.3f}  p99 {p99 * 1e3:7.3f}  max {s[-1] * 1e3:7.3f} ms  (n={len(s)})"


def measure(seconds: float) -> tuple[list[float], list[float]]:
    if SO_TIMESTAMP is None:
        raise SystemExit("no SO_TIMESTAMP on this platform: SensorPort counts no wait")
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    rx.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMP, 1)
    time.sleep(0.2)  # the kernel turns stamping on a moment after the first socket asks (a deferred static key)
    sent: dict[int, float] = {}
    stop = threading.Event()

    def send() -> None:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        c = [Contact(1, (10.0, 0.0, 0.0), (-5.0, 0.0, 0.0))]
        seq, t_next = 0, time.monotonic()
        while not stop.is_set():
            seq += 1
            sent[seq] = time.time()
            tx.sendto(encode(seq, 0.1, c), rx.getsockname())
            t_next += 1.0 / SENSOR_HZ
            time.sleep(max(0.0, t_next - time.monotonic()))
        tx.close()

    delivery: list[float] = []
    wait: list[float] = []
    th = threading.Thread(target=send, daemon=True)
    th.start()
    t_end, t_next = time.monotonic() + seconds, time.monotonic()
    while time.monotonic() < t_end:
        t_next += 1.0 / STEP_HZ
        time.sleep(max(0.0, t_next - time.monotonic()))
        while True:
            try:
                data, anc, _, _ = rx.recvmsg(MAX_DATAGRAM + 1, socket.CMSG_SPACE(16))
            except BlockingIOError:
                break
            read = time.time()
            for level, kind, raw in anc:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMP:
                    sec, usec = struct.unpack_from("@ll", raw)
                    stamp = sec + usec / 1e6
                    seq = struct.unpack_from("<I", data, 4)[0]
                    delivery.append(stamp - sent.get(seq, stamp))
                    wait.append(read - stamp)
    stop.set()
    th.join()
    rx.close()
    return delivery, wait


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--busy", type=int, default=0, help="busy-loop processes beside it")
    a = ap.parse_args()
    busy = [multiprocessing.Process(target=_busy, args=(time.time() + a.seconds + 1.0,)) for _ in range(a.busy)]
    for p in busy:
        p.start()
    try:
        delivery, wait = measure(a.seconds)
    finally:
        for p in busy:
            p.join()
    print(f"sensor wire on loopback, {a.seconds:g} s, scans at {SENSOR_HZ:g} Hz, steps at {STEP_HZ:g} Hz, "
          f"{a.busy} busy loops; {load()}")  # fmt: skip
    print(f"  delivery (send -> kernel stamp): {_ms(delivery)}")
    print(f"  wait in the socket (stamp -> read): {_ms(wait)}")


if __name__ == "__main__":
    main()
