"""`python -m fmu_gateway` as a real process on a udp_multicast SMI (interface-local group)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can

from sitl_core.secoc import SmiAuth, generate_key_file, load_key, wallclock_freshness
from sitl_core.smi_bus import DEFAULT_GROUP, open_smi_bus
from sitl_core.smi_endpoint import SmiEndpoint
from swarm_proto import smi
from swarm_proto.supervision import Action


def _vehicle_frames(ep: SmiEndpoint, t: float, k: int, hdop: float) -> None:
    ep.send(smi.MOTOR_RPM, {**{f"RpmCmd{i}": 3840 for i in range(1, 7)}, **{f"RpmMeas{i}": 3840 for i in range(1, 7)},
                            "SampleTime": (k * 200) % 65536, "VBus": 23.5}, t)  # 50 Hz here: 200 × 100 µs
    ep.send(smi.BATTERY, {"Voltage": 23.5, "Current": 70.0, "Soc": 90.0}, t)
    ep.send(smi.FCS_STATUS, {"FcsOk": 1, "Mode": 4, "Armed": 1, "Landed": 0, "VelLimit": float("nan")}, t)
    if k % 5 == 0:
        ep.send(smi.GNSS, {"Hdop": hdop, "Satellites": 14, "FixType": 3, "Eph": 0.5}, t)
        ep.send(smi.LINK, {"Snr": 30.0, "Loss": 0.0, "HbAgeMs": smi.NOT_AVAILABLE_U16}, t)


def test_fmu_process_detects_hdop_and_commands_land_over_udp_multicast(tmp_path: Path) -> None:
    key_file = generate_key_file(tmp_path / "agent0.smi-core.key")
    scm_key = generate_key_file(tmp_path / "agent0.smi-scm.key")
    port = 44100 + os.getpid() % 200
    url = f"udpmc://[{DEFAULT_GROUP}]:{port}"
    events, capture = tmp_path / "fmu0.jsonl", tmp_path / "smi0.asc"
    proc = subprocess.Popen(
        [sys.executable, "-m", "fmu_gateway", "--agent", "0", "--smi", url, "--key", str(key_file),
         "--scm-key", str(scm_key), "--events", str(events), "--capture", str(capture), "--param", "N_PERSIST_GNSS=25", "--duration", "30"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    vehicle = SmiEndpoint(open_smi_bus(url), SmiAuth({"smi-core": load_key(key_file)}, 0,
                                                     freshness_start=wallclock_freshness()))
    forger = SmiEndpoint(open_smi_bus(url), SmiAuth(bytes(16), 0, freshness_start=wallclock_freshness()))
    try:
        assert proc.stdout is not None
        assert "monitoring" in proc.stdout.readline()
        land_at = None
        t0 = time.monotonic()
        k = 0
        while time.monotonic() - t0 < 8.0 and land_at is None:  # bounded: 8 s, 50 Hz
            now = time.monotonic() - t0
            _vehicle_frames(vehicle, now, k, hdop=0.8 if now < 2.0 else 9.0)
            if k == 10:
                forger.send(smi.FMU_SUPERVISORY, {"ModeCmd": int(Action.LAND)}, now)  # aimed at the vehicle
                forger.send(smi.BATTERY, {"Voltage": 5.0}, now)  # aimed at the FMU
            for name, v in vehicle.poll(now):
                if name == smi.FMU_SUPERVISORY and v["ModeCmd"] == Action.LAND:
                    land_at = now
            k += 1
            time.sleep(0.02)
        # Event order, not latency (how soon depends on how busy the host is): no LAND before the fix degraded.
        assert land_at is not None and land_at >= 2.0
        assert vehicle.rejected["bad_mac"] >= 1  # the forged LAND was refused on our side
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        vehicle.close()
        forger.close()
    assert proc.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["health_vector"][0] == "FAILED"
    assert "LAND" in summary["supervision"]
    assert any(d["fault"] == "HDOP" for d in summary["detections"])
    assert summary["security"]["rejected_smi_auth"] >= 1  # the forged battery frame, refused
    assert "V_CRIT" not in {d["fault"] for d in summary["detections"]}
    lines = [json.loads(x) for x in events.read_text().splitlines()]
    detected = next(i for i, e in enumerate(lines) if e["event"] == "detection" and e["fault"] == "HDOP")
    enforced = next(i for i, e in enumerate(lines) if e["event"] == "enforcement" and e["action"] == "LAND")
    assert detected < enforced and lines[detected]["t"] <= lines[enforced]["t"]  # detected, then enforced
    frames = list(can.LogReader(str(capture)))
    assert {f.arbitration_id for f in frames} >= {0x010, 0x018, 0x020, 0x100, 0x110, 0x120}


SCM = r"""
import sys, time
from sitl_core.smi_bus import open_smi_bus
from companion.smi_port import ScmPort
from sitl_core.secoc import SmiAuth, load_key, wallclock_freshness
url, key = sys.argv[1], sys.argv[2]
port = ScmPort(open_smi_bus(url), SmiAuth({"smi-scm": load_key(key)}, 0, freshness_start=wallclock_freshness()), 0)
print("scm up", flush=True)
t0 = time.monotonic()
n = 0
while time.monotonic() - t0 < 60.0:  # bounded; the test stops or kills us long before
    port.step(time.monotonic() - t0, state=1)
    n += 1
    if n == 25:
        print("scm beating", flush=True)  # 25 heartbeats out: the FMU has heard it (its watchdog is armed)
    time.sleep(0.02)
"""


def _start_fmu(tmp_path: Path, url: str, key_file: Path, *extra: str) -> subprocess.Popen[str]:
    scm_key = tmp_path / "agent0.smi-scm.key"
    if not scm_key.exists():
        generate_key_file(scm_key)
    return subprocess.Popen(
        [sys.executable, "-m", "fmu_gateway", "--agent", "0", "--smi", url, "--key", str(key_file),
         "--scm-key", str(scm_key),
         "--param", "TAU_TIMEOUT=1.0", "--param", "SCM_GRACE_S=2.0", "--param", "STARTUP_GRACE_S=30",
         "--duration", "40", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def _await_mode(ep: SmiEndpoint, want: Action, bound_s: float = 30.0) -> None:
    """Poll FMU_SUPERVISORY until its ModeCmd is `want`; fail after `bound_s` (a bound for a loaded
    machine, not a timing: the contract's timing is checked on the FMU's own clock, in its events)."""
    last = None
    t0 = time.monotonic()
    while time.monotonic() - t0 < bound_s:
        for name, v in ep.poll(0.0):
            if name == smi.FMU_SUPERVISORY:
                last = int(v["ModeCmd"])
        if last == want:
            return
        time.sleep(0.01)
    raise AssertionError(f"ModeCmd never {want.name} in {bound_s:g} s (last {last})")


def test_scm_frozen_then_killed_hold_release_and_return(tmp_path: Path) -> None:
    key_file = generate_key_file(tmp_path / "agent0.smi-core.key")
    url = f"udpmc://[{DEFAULT_GROUP}]:{44400 + os.getpid() % 200}"
    events = tmp_path / "fmu.jsonl"
    fmu = _start_fmu(tmp_path, url, key_file, "--events", str(events))
    scm = subprocess.Popen([sys.executable, "-c", SCM, url, str(tmp_path / "agent0.smi-scm.key")],
                           stdout=subprocess.PIPE, text=True)
    vehicle = SmiEndpoint(open_smi_bus(url), SmiAuth({"smi-core": load_key(key_file)}, 0,
                                                     freshness_start=wallclock_freshness()))
    try:
        assert fmu.stdout is not None and scm.stdout is not None
        assert "monitoring" in fmu.stdout.readline() and "scm up" in scm.stdout.readline()
        assert "scm beating" in scm.stdout.readline()
        _await_mode(vehicle, Action.NONE)  # SCM alive
        scm.send_signal(signal.SIGSTOP)  # frozen
        _await_mode(vehicle, Action.HOLD)
        scm.send_signal(signal.SIGCONT)  # back within the grace (SCM_GRACE_S = 2 s)
        _await_mode(vehicle, Action.NONE)
        scm.kill()  # SIGKILL: gone for good
        scm.wait(5)
        _await_mode(vehicle, Action.HOLD)
        _await_mode(vehicle, Action.RTB)
        fmu.send_signal(signal.SIGTERM)
        out, err = fmu.communicate(timeout=10)
        assert fmu.returncode == 0, err
        assert "RTB" in json.loads(out.strip().splitlines()[-1])["supervision"]
    finally:
        for p in (fmu, scm):
            if p.poll() is None:
                p.send_signal(signal.SIGCONT)
                p.kill()
                p.wait(5)
        vehicle.close()
    # The contract's order in the FMU's own events: HOLD (freeze), released (NONE) when it came back
    # within the grace, HOLD (kill), then RTB, on the FMU's clock in that order. (Its timing, RTB at
    # SCM_GRACE_S after the heartbeat went silent, is the pure contract's: tests/fmu_gateway/test_contracts.py.)
    enf = [(e["t"], e["action"]) for e in map(json.loads, events.read_text().splitlines())
           if e["event"] == "enforcement" and e.get("phase") == "commanded"]
    assert [a for _, a in enf] == ["HOLD", "NONE", "HOLD", "RTB"]
    assert [t for t, _ in enf] == sorted(t for t, _ in enf)


def test_gateway_process_clamps_and_fences_over_udp(tmp_path: Path) -> None:
    from sitl_core.links import UdpLink
    from sitl_core.mav import MavEndpoint

    key_file = generate_key_file(tmp_path / "agent0.smi-core.key")
    scm_link_key, ap_link_key = tmp_path / "agent0.link-scm.key", tmp_path / "agent0.link-ap.key"
    for path, k in ((scm_link_key, bytes(range(32))), (ap_link_key, bytes(range(32, 64)))):
        path.write_text(k.hex())
        path.chmod(0o600)
    base = 45000 + os.getpid() % 300
    url = f"udpmc://[{DEFAULT_GROUP}]:{base}"
    ap_link = UdpLink(f"udpin://127.0.0.1:{base + 1}")
    fmu = _start_fmu(tmp_path, url, key_file, "--scm-link", f"udpin://127.0.0.1:{base + 2}",
                     "--ap-link", f"udpout://127.0.0.1:{base + 1}", "--scm-link-key", str(scm_link_key),
                     "--ap-link-key", str(ap_link_key), "--fence-square", "500")
    clock = time.time
    ap = MavEndpoint(ap_link, 1, 1, key=bytes(range(32, 64)), clock=clock)  # the autopilot holds only link-ap
    scm = MavEndpoint(UdpLink(f"udpout://127.0.0.1:{base + 2}"), 1, 191, key=bytes(range(32)), clock=clock)
    try:
        assert fmu.stdout is not None and "monitoring" in fmu.stdout.readline()
        vel_mask, pos_mask = 0b110111000111, 0b110111111000
        got: list[object] = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < 5.0 and len(got) < 1:  # bounded
            # The autopilot's telemetry: the gateway judges setpoints only where it knows the vehicle is
            # (fail closed), so it needs a recent position and home.
            ap.send(ap.mav.local_position_ned_encode(0, 0.0, 0.0, -20.0, 0, 0, 0))
            ap.send(ap.mav.home_position_encode(473977420, 85455940, 488000, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0))
            scm.send(scm.mav.set_position_target_local_ned_encode(0, 1, 1, 1, vel_mask, 0, 0, 0, 30.0, 0, 0, 0, 0, 0, 0, 0))
            scm.send(scm.mav.set_position_target_local_ned_encode(0, 1, 1, 1, pos_mask, 900.0, 0, -20, 0, 0, 0, 0, 0, 0, 0, 0))
            time.sleep(0.1)
            got += [m for m in ap.recv() if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
        assert got, "no setpoint reached the autopilot"
        assert all(abs(m.vx - 12.0) < 1e-3 and m.type_mask == vel_mask for m in got)  # clamped; the fenced one never
        texts = [m.text for m in scm.recv() if m.get_type() == "STATUSTEXT"]
        assert any("geofence" in t for t in texts)
        fmu.send_signal(signal.SIGTERM)
        out, err = fmu.communicate(timeout=10)
        summary = json.loads(out.strip().splitlines()[-1])
        assert summary["gateway"]["clamped"] >= 1 and summary["gateway"]["rejected_geofence"] >= 1
    finally:
        if fmu.poll() is None:
            fmu.kill()
            fmu.wait(5)
        ap.close()
        scm.close()
