"""MAVProxy 1.8.75 drives the vehicle process: it fetches the full parameter list, forwards telemetry to
a pymavlink client on its --out port (which arms through it), and its own scripted commands (fed on
stdin, no terminal) take off and land. FACTS: `mode <PX4 name>` is broken, so modes go as
`long DO_SET_MODE 1 main sub`."""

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


class Client:
    """A pymavlink GCS on MAVProxy's --out side that keeps the latest message of each type."""

    def __init__(self, port: int) -> None:
        self.conn: Any = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=250,
                                                    source_component=190)
        self.last: dict[str, Any] = {}
        self.acks: list[Any] = []  # every COMMAND_ACK: MAVProxy's own commands are answered too

    def pump(self) -> None:
        while (m := self.conn.recv_match(blocking=False)) is not None:
            if m.get_srcSystem() == 1:
                self.last[m.get_type()] = m
                if m.get_type() == "COMMAND_ACK":
                    self.acks.append(m)

    def until(self, pred: Any, timeout_s: float) -> bool:
        def check() -> bool:
            self.pump()
            return bool(pred(self.last))
        return wait_until(check, timeout_s, 0.02)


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


@pytest.mark.slow  # ~15 s alone, 30 s on a loaded box: MAVProxy is a Python relay
@pytest.mark.skipif(not Path(MAVPROXY).exists(), reason="MAVProxy not installed")
def test_mavproxy_fetches_params_forwards_and_flies(tmp_path: Path) -> None:
    master, out = free_udp_port(), free_udp_port()
    # COM_DISARM_PRFLT=0: no auto-disarm between arming and takeoff (10 s simulated is 3 s of wall time
    # at 3x, less than a loaded box may take between the two steps)
    args = ["--id", "0", "--gcs", f"udpout://127.0.0.1:{master}", "--api", "none", "--speed", "3",
            "--param", "COM_DISARM_PRFLT=0"]
    log = tmp_path / "mavproxy.txt"
    with VehicleProcess(args), open(log, "w") as logf:
        mp = subprocess.Popen([MAVPROXY, f"--master=udpin:127.0.0.1:{master}", f"--out=udpout:127.0.0.1:{out}"],
                              cwd=tmp_path, stdin=subprocess.PIPE, stdout=logf, stderr=subprocess.STDOUT, text=True)
        try:
            assert mp.stdin is not None

            def say(line: str) -> None:
                mp.stdin.write(line + "\n")  # type: ignore[union-attr]
                mp.stdin.flush()  # type: ignore[union-attr]

            c = Client(out)
            c.conn.mav.heartbeat_send(6, 8, 0, 0, 0)  # let MAVProxy learn where its --out peer is
            assert c.until(lambda last: "HEARTBEAT" in last, 15.0), "no HEARTBEAT through MAVProxy"
            hb = c.last["HEARTBEAT"]
            assert hb.type == mavutil.mavlink.MAV_TYPE_HEXAROTOR and hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4

            expected = len(ParamTable(Vehicle(), 1))
            assert wait_until(lambda: f"Received {expected} parameters" in log.read_text(), 20.0), log.read_text()
            parm = (tmp_path / "mav.parm").read_text()
            assert re.search(r"^SYS_FAILURE_EN\s+0$", parm, re.M) and re.search(r"^MIS_TAKEOFF_ALT\s+10", parm, re.M)

            # the pymavlink client arms through MAVProxy's forwarding; like any GCS it resends a command
            # that got no ACK (MAVProxy, a Python relay, may drop a frame when busy)
            for confirmation in range(4):
                c.conn.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, confirmation,
                                             1, 0, 0, 0, 0, 0, 0)
                if c.until(lambda last: any(a.command == 400 and a.target_system == 250 for a in c.acks), 1.5):
                    break
            ours = [a for a in c.acks if a.command == 400 and a.target_system == 250]
            assert ours and ours[0].result == 0, log.read_text()
            assert ours[0].target_component == 190
            armed = mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            assert c.until(lambda last: last["HEARTBEAT"].base_mode & armed, 5.0)

            # MAVProxy's own commands: takeoff by mode, then land by mode (said again if not taken up,
            # as a user would: MAVProxy's `long` does not retry a command that got no ACK)
            def mode_by_mavproxy(main: int, sub: int) -> None:
                want = (main << 16) | (sub << 24)
                for _ in range(3):
                    say(f"long DO_SET_MODE 1 {main} {sub}")
                    if c.until(lambda last: last["HEARTBEAT"].custom_mode == want, 3.0):
                        return

            mode_by_mavproxy(4, 2)
            loiter = (4 << 16) | (3 << 24)
            assert c.until(lambda last: last.get("GLOBAL_POSITION_INT") is not None
                           and last["GLOBAL_POSITION_INT"].relative_alt > 9_000
                           and last["HEARTBEAT"].custom_mode == loiter, 20.0), "takeoff did not reach hold at 10 m"
            mode_by_mavproxy(4, 6)
            assert c.until(lambda last: not last["HEARTBEAT"].base_mode & armed, 40.0), "did not land and disarm"
            text = log.read_text()
            assert "DO_SET_MODE: ACCEPTED" in text  # MAVProxy saw its own commands answered
        finally:
            _stop(mp)
            time.sleep(0.1)
