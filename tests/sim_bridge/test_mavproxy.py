"""MAVProxy 1.8.75 drives the vehicle process: it fetches the full parameter list, forwards telemetry to
a pymavlink client on its --out port (which arms through it), and its own scripted commands (fed on
stdin, no terminal) take off and land. FACTS: `mode <PX4 name>` is broken, so modes go as
`long DO_SET_MODE 1 main sub`.

On a loaded box MAVProxy (a Python relay) starts slowly and may drop or delay a frame: every step waits on
its condition with a generous bound (WAIT_S, never an elapsed-time assert) and a command that is not seen
taken up is said again, as a user or GCS would, until it is."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from conftest import VehicleProcess, free_udp_port, wait_until
from pymavlink import mavutil

from sim_bridge.autopilot_params import ParamTable
from sim_bridge.vehicle import Vehicle

MAVPROXY = shutil.which("mavproxy.py") or str(Path(sys.executable).with_name("mavproxy.py"))
WAIT_S = 120.0  # a bound on each step, for a box loaded many times over; idle, each takes a second or a few
RESAY_S = 3.0  # a command not seen taken up after this long is said again


class Client:
    """A pymavlink GCS on MAVProxy's --out side that keeps the latest message of each type."""

    def __init__(self, port: int) -> None:
        self.conn: Any = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=250,
                                                    source_component=190)
        self.last: dict[str, Any] = {}
        self.acks: list[Any] = []  # every COMMAND_ACK: MAVProxy's own commands are answered too
        self.said: list[int] = []  # how many times each resay_until said its command (printed: the load seen)

    def pump(self) -> None:
        while (m := self.conn.recv_match(blocking=False)) is not None:
            if m.get_srcSystem() == 1:
                self.last[m.get_type()] = m
                if m.get_type() == "COMMAND_ACK":
                    self.acks.append(m)

    def until(self, pred: Any, timeout_s: float = WAIT_S) -> bool:
        def check() -> bool:
            self.pump()
            return bool(pred(self.last))
        return wait_until(check, timeout_s, 0.02)

    def resay_until(self, say: Any, pred: Any) -> bool:
        """`say()` (a command), again every RESAY_S until `pred(last)`, for at most WAIT_S."""
        end, n = time.monotonic() + WAIT_S, 0
        try:
            while time.monotonic() < end:
                say()
                n += 1
                if self.until(pred, RESAY_S):
                    return True
            return self.until(pred, 0.0)
        finally:
            self.said.append(n)


def _stop(proc: subprocess.Popen[str]) -> None:
    """`exit` on its stdin (quickest), then SIGTERM, then SIGKILL, all by pid."""
    try:
        if proc.stdin is not None:
            proc.stdin.write("exit\n")
            proc.stdin.close()
        proc.wait(3)
    except (OSError, subprocess.TimeoutExpired):
        pass
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()


@pytest.mark.slow  # ~15 s alone, a minute or more on a loaded box: MAVProxy is a Python relay
@pytest.mark.skipif(not Path(MAVPROXY).exists(), reason="MAVProxy not installed")
def test_mavproxy_fetches_params_forwards_and_flies(tmp_path: Path) -> None:
    master, out = free_udp_port(), free_udp_port()
    # COM_DISARM_PRFLT=0: no auto-disarm between arming and takeoff (10 s simulated is 3 s of wall time
    # at 3x, less than a loaded box may take between the two steps)
    args = ["--id", "0", "--gcs", f"udpout://127.0.0.1:{master}", "--api", "none", "--speed", "3",
            "--param", "COM_DISARM_PRFLT=0"]
    log = tmp_path / "mavproxy.txt"
    with VehicleProcess(args, ready_timeout_s=WAIT_S), open(log, "w") as logf:
        mp = subprocess.Popen([MAVPROXY, f"--master=udpin:127.0.0.1:{master}", f"--out=udpout:127.0.0.1:{out}"],
                              cwd=tmp_path, stdin=subprocess.PIPE, stdout=logf, stderr=subprocess.STDOUT, text=True)
        try:
            assert mp.stdin is not None

            def say(line: str) -> None:
                mp.stdin.write(line + "\n")  # type: ignore[union-attr]
                mp.stdin.flush()  # type: ignore[union-attr]

            c = Client(out)
            c.conn.mav.heartbeat_send(6, 8, 0, 0, 0)  # let MAVProxy learn where its --out peer is
            assert c.until(lambda last: "HEARTBEAT" in last), "no HEARTBEAT through MAVProxy"
            hb = c.last["HEARTBEAT"]
            assert hb.type == mavutil.mavlink.MAV_TYPE_HEXAROTOR and hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4

            expected = len(ParamTable(Vehicle(), 1))
            # "Saved", not "Received": MAVProxy writes mav.parm after it says it has them all
            assert wait_until(lambda: f"Saved {expected} parameters to mav.parm" in log.read_text(), WAIT_S), log.read_text()
            parm = (tmp_path / "mav.parm").read_text()
            assert re.search(r"^SYS_FAILURE_EN\s+0$", parm, re.M) and re.search(r"^MIS_TAKEOFF_ALT\s+10", parm, re.M)

            # the pymavlink client arms through MAVProxy's forwarding; like any GCS it resends a command
            # that got no ACK (MAVProxy, a Python relay, may drop or delay a frame when busy)
            sent = [0]

            def arm() -> None:
                c.conn.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, min(sent[0], 255),
                                             1, 0, 0, 0, 0, 0, 0)  # fmt: skip
                sent[0] += 1

            def acked(last: Any) -> bool:
                return any(a.command == 400 and a.target_system == 250 for a in c.acks)

            assert c.resay_until(arm, acked), log.read_text()
            ours = [a for a in c.acks if a.command == 400 and a.target_system == 250]
            assert ours[0].result == 0 and ours[0].target_component == 190, (ours, log.read_text())
            armed = mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            assert c.until(lambda last: last["HEARTBEAT"].base_mode & armed)

            # MAVProxy's own commands: takeoff by mode, then land by mode (said again if not taken up,
            # as a user would: MAVProxy's `long` does not retry a command that got no ACK). "Taken up": the
            # mode seen, or what only that mode does (climbing: a takeoff that may already be over; disarmed:
            # a landing that is). The takeoff also until MAVProxy has its answer: under load the one ACK
            # can be dropped on the way (a full receive buffer), and a takeoff said again in the air is harmless.
            def mode(main: int, sub: int) -> tuple[int, Any]:
                return (main << 16) | (sub << 24), lambda: say(f"long DO_SET_MODE 1 {main} {sub}")

            def alt_mm(last: Any) -> int:
                return int(last["GLOBAL_POSITION_INT"].relative_alt) if "GLOBAL_POSITION_INT" in last else 0

            takeoff, say_takeoff = mode(4, 2)
            assert c.resay_until(say_takeoff, lambda last: (last["HEARTBEAT"].custom_mode == takeoff or alt_mm(last) > 2_000)
                                 and "DO_SET_MODE: ACCEPTED" in log.read_text()), log.read_text()  # fmt: skip
            loiter = (4 << 16) | (3 << 24)
            assert c.until(lambda last: alt_mm(last) > 9_000 and last["HEARTBEAT"].custom_mode == loiter), (
                "takeoff did not reach hold at 10 m")  # fmt: skip
            land, say_land = mode(4, 6)
            assert c.resay_until(say_land, lambda last: last["HEARTBEAT"].custom_mode == land
                                 or not last["HEARTBEAT"].base_mode & armed)  # fmt: skip
            assert c.until(lambda last: not last["HEARTBEAT"].base_mode & armed), "did not land and disarm"
            assert "DO_SET_MODE: ACCEPTED" in log.read_text()  # MAVProxy saw its own commands answered
            print("arm, takeoff, land said", c.said, "times")
        finally:
            _stop(mp)
            time.sleep(0.1)
