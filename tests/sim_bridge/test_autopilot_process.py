"""The vehicle process (`python -m sim_bridge`) over real loopback UDP: PX4 port roles, signing on a
link given a key, the FMU link's low-rate profile, a readable tlog, bad input on the wire, clean exits."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path
from typing import Any

import pytest
from conftest import VehicleProcess, free_udp_port, wait_until
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from sim_bridge.process import main
from sitl_core.links import UdpLink
from sitl_core.mav import MavEndpoint

M = mavlink2


def listen(port: int, key: bytes | None = None) -> MavEndpoint:
    """A GCS-side endpoint bound where the vehicle sends (udpin), answering whoever wrote."""
    clock = time.time if key else None
    # The vehicles here run at --speed 2+ and sign with their simulated clock, which runs ahead of this
    # wall-clock GCS by a second per second: allow it (the signature and the per-stream rise still hold).
    return MavEndpoint(UdpLink(f"udpin://127.0.0.1:{port}"), 255, 190, key=key, clock=clock, max_ahead_s=3600.0)


def collect(ep: MavEndpoint, seconds: float) -> list[Any]:
    out: list[Any] = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        out.extend(ep.recv())
        time.sleep(0.01)
    return out


def ack_for(ep: MavEndpoint, command: int, timeout_s: float = 3.0, seen: list[Any] | None = None) -> Any:
    """The COMMAND_ACK for `command`, or None; everything else received goes into `seen`."""
    found: list[Any] = []

    def got() -> bool:
        for m in ep.recv():
            if m.get_type() == "COMMAND_ACK" and m.command == command:
                found.append(m)
            elif seen is not None:
                seen.append(m)
        return bool(found)

    wait_until(got, timeout_s, 0.01)
    return found[0] if found else None


def attitude_hz(msgs: list[Any]) -> float:
    """How often ATTITUDE came, per second of the vehicle's time_boot_ms (not of the wall clock)."""
    t = [m.time_boot_ms for m in msgs if m.get_type() == "ATTITUDE"]
    return (len(t) - 1) / max((t[-1] - t[0]) / 1000.0, 1e-9)


def command_answered(ep: MavEndpoint, command: int, param1: float = 0.0, tries: int = 5, target: int = 1,
                     seen: list[Any] | None = None) -> Any:
    """Send COMMAND_LONG `command` as a GCS does, re-sending (confirmation 1, 2, ...) until its ACK comes back:
    on a loaded machine a socket not drained for a second overflows and drops the ACK, and a GCS retries.
    Returns the first ACK, or None after `tries` sends; what else arrives meanwhile goes into `seen`."""
    for confirmation in range(tries):
        backlog = ep.recv()  # drained, so the ACK is not queued behind (or dropped after) a full buffer
        if seen is not None:
            seen.extend(backlog)
        ep.send(ep.mav.command_long_encode(target, 1, command, confirmation, param1, 0, 0, 0, 0, 0, 0))
        if (ack := ack_for(ep, command, 2.0, seen)) is not None:
            return ack
    return None


def test_signed_gcs_link_unsigned_api_link_and_fmu_profile(tmp_path: Path) -> None:
    key = os.urandom(32)
    keyfile = tmp_path / "gcs.key"
    keyfile.write_text(key.hex())
    keyfile.chmod(0o600)  # a key file must not be group/world-readable
    gcs_port, api_port, fmu_port = free_udp_port(), free_udp_port(), free_udp_port()
    gcs, api = listen(gcs_port, key), listen(api_port)
    fmu_peer = MavEndpoint(UdpLink(f"udpout://127.0.0.1:{fmu_port}"), 1, 200)
    tlog = tmp_path / "agent0.tlog"
    args = ["--id", "0", "--gcs", f"udpout://127.0.0.1:{gcs_port}", "--key", str(keyfile),
            "--api", f"udpout://127.0.0.1:{api_port}", "--fmu-link", f"udpin://127.0.0.1:{fmu_port}",
            "--tlog", str(tlog), "--speed", "2"]
    with VehicleProcess(args) as vp:
        assert "(signed)" in vp.ready_line
        fmu_msgs: list[Any] = []

        def fmu_heard(n: int) -> bool:  # as an FMU does, it keeps sending heartbeats: the vehicle learns it from them
            fmu_peer.send(fmu_peer.mav.heartbeat_encode(18, 8, 0, 0, 0, 3))
            fmu_msgs.extend(fmu_peer.recv())
            return sum(m.get_type() == "ATTITUDE" for m in fmu_msgs) >= n

        gcs_msgs: list[Any] = []
        assert wait_until(lambda: (gcs_msgs.extend(gcs.recv()), gcs.counters.received)[1] > 50, 20.0)
        assert wait_until(lambda: (api.recv(), api.counters.accepted_unsigned)[1] > 50, 20.0)
        # GCS link: every frame signed, and they pass our signature check
        assert gcs_msgs and gcs.counters.rejected_bad_signature == 0
        assert gcs.counters.accepted_signed == gcs.counters.received > 50
        # API link: unsigned (MAVSDK cannot sign)
        assert api.counters.accepted_unsigned > 50 and api.counters.accepted_signed == 0
        # the GCS link refuses an unsigned command (no ACK); a signed one is answered
        raw = MavEndpoint(gcs.link, 255, 190)
        raw.send(raw.mav.command_long_encode(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0))
        assert ack_for(gcs, M.MAV_CMD_REQUEST_MESSAGE, 1.0) is None
        assert command_answered(gcs, M.MAV_CMD_REQUEST_MESSAGE, 148).result == M.MAV_RESULT_ACCEPTED
        # the API link takes unsigned commands
        assert command_answered(api, 31999).result == M.MAV_RESULT_UNSUPPORTED
        # FMU link: low rate (ATTITUDE 10 Hz vs 50 Hz on the GCS link), in the vehicle's own (simulated) time
        assert wait_until(lambda: fmu_heard(10), 20.0, 0.2)
        assert 0 < attitude_hz(fmu_msgs) < attitude_hz(gcs_msgs) / 2
    assert vp.proc.returncode == 0 and "stopped" in vp.stdout
    log: Any = mavutil.mavlink_connection(str(tlog))
    types = set()
    while (m := log.recv_match()) is not None:
        types.add(m.get_type())
    assert {"HEARTBEAT", "GLOBAL_POSITION_INT", "COMMAND_LONG", "COMMAND_ACK"} <= types


def test_garbage_on_the_wire_is_survived(tmp_path: Path) -> None:
    api_port = free_udp_port()
    api = listen(api_port)
    with VehicleProcess(["--id", "2", "--gcs", "none", "--api", f"udpout://127.0.0.1:{api_port}", "--speed", "2"]):
        first = collect(api, 0.5)
        hb = next(m for m in first if m.get_type() == "HEARTBEAT")
        assert hb.get_srcSystem() == 3  # sysid = id + 1
        for i in range(200):
            api.link.send(os.urandom(i % 40 + 1))
        api.send(api.mav.command_long_encode(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        seen: list[Any] = []
        assert ack_for(api, M.MAV_CMD_COMPONENT_ARM_DISARM, seen=seen) is None  # for sysid 1, not us: silence
        # A flood may use up a poll's receive budget (frames over it are dropped and counted), so the command
        # is retried as a GCS does; the vehicle must answer once the flood is over.
        ack = command_answered(api, M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=3, seen=seen)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
        later = seen + collect(api, 0.5)
        assert any(m.get_type() == "HEARTBEAT" for m in later)
        assert any(m.get_type() == "STATUSTEXT" and "dropped frames" in m.text for m in first + later)


def test_sigint_stops_cleanly_and_duration_bounds_the_run(capsys: pytest.CaptureFixture[str]) -> None:
    vp = VehicleProcess(["--id", "1", "--gcs", "none", "--api", "none"])
    os.kill(vp.pid, signal.SIGINT)
    assert vp.proc.wait(10) == 0
    vp.stop()
    assert "stopped" in vp.stdout
    capsys.readouterr()
    assert main(["--id", "1", "--gcs", "none", "--api", "none", "--duration", "1.0", "--speed", "4"]) == 0
    assert "vehicle 1 stopped: 1.0 s simulated in " in capsys.readouterr().out  # simulated time, not wall


@pytest.mark.parametrize("argv, needle", [
    (["--home", "1,2"], "--home"),
    (["--param", "NO_SUCH=1"], "unknown parameter"),
    (["--gcs", "udpout://10.1.2.3:14550"], "not loopback"),
    (["--key", "/nonexistent/key"], "key"),
    (["--speed", "0"], "--speed"),
    (["--smi", "virtual://x"], "--smi-key"),
])
def test_bad_arguments_say_what_is_wrong(argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--api", "none", *argv]) == 2
    assert needle in capsys.readouterr().err


def test_runs_with_an_smi_bus(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from sitl_core.secoc import generate_key_file

    key = generate_key_file(tmp_path / "smi.key")
    argv = ["--gcs", "none", "--api", "none", "--smi", "virtual://shim-test", "--smi-key", str(key),
            "--duration", "0.5", "--speed", "4"]
    assert main(argv) == 0
    assert "smi virtual://shim-test" in capsys.readouterr().out


@pytest.mark.parametrize("value", ["0", "-1", "nan"])
def test_an_unusable_fmu_silence_limit_is_a_usage_error(value: str, tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    """The SMI node runs on the scenario's FMU_HB_TIMEOUT (--fmu-hb-timeout), and refuses one it cannot use."""
    from sitl_core.secoc import generate_key_file

    key = generate_key_file(tmp_path / "smi.key")
    argv = ["--gcs", "none", "--api", "none", "--smi", f"virtual://hb-{value}", "--smi-key", str(key),
            "--fmu-hb-timeout", value, "--duration", "0.1"]
    assert main(argv) == 2
    assert "--fmu-hb-timeout" in capsys.readouterr().err
