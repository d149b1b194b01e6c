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

from fmu_gateway import smi
from fmu_gateway.bus import DEFAULT_GROUP, open_smi_bus
from fmu_gateway.contracts import Action
from fmu_gateway.endpoint import SmiEndpoint
from fmu_gateway.secoc import SmiAuth, generate_key_file, load_key, wallclock_freshness


def _vehicle_frames(ep: SmiEndpoint, t: float, k: int, hdop: float) -> None:
    ep.send(smi.MOTOR_RPM, {**{f"RpmCmd{i}": 3840 for i in range(1, 7)}, **{f"RpmMeas{i}": 3840 for i in range(1, 7)},
                            "SampleTime": (k * 200) % 65536, "VBus": 23.5}, t)  # 50 Hz here: 200 × 100 µs
    ep.send(smi.BATTERY, {"Voltage": 23.5, "Current": 70.0, "Soc": 90.0}, t)
    ep.send(smi.FCS_STATUS, {"FcsOk": 1, "Mode": 4, "Armed": 1, "Landed": 0, "VelLimit": float("nan")}, t)
    if k % 5 == 0:
        ep.send(smi.GNSS, {"Hdop": hdop, "Satellites": 14, "FixType": 3, "Eph": 0.5}, t)
        ep.send(smi.LINK, {"Snr": 30.0, "Loss": 0.0, "HbAgeMs": smi.NOT_AVAILABLE_U16}, t)


def test_fmu_process_detects_hdop_and_commands_land_over_udp_multicast(tmp_path: Path) -> None:
    key_file = generate_key_file(tmp_path / "agent0.smi.key")
    port = 44100 + os.getpid() % 200
    url = f"udpmc://[{DEFAULT_GROUP}]:{port}"
    events, capture = tmp_path / "fmu0.jsonl", tmp_path / "smi0.asc"
    proc = subprocess.Popen(
        [sys.executable, "-m", "fmu_gateway", "--agent", "0", "--smi", url, "--key", str(key_file),
         "--events", str(events), "--capture", str(capture), "--param", "N_PERSIST_GNSS=25", "--duration", "30"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    vehicle = SmiEndpoint(open_smi_bus(url), SmiAuth(load_key(key_file), 0, freshness_start=wallclock_freshness()))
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
                if name == smi.FMU_SUPERVISORY and v["ModeCmd"] == Action.LAND and now >= 2.0:
                    land_at = now
            k += 1
            time.sleep(0.02)
        assert land_at is not None and land_at - 2.0 < 1.5  # persistence 0.1 s + frame loss margin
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
    assert any(e["event"] == "detection" and e["fault"] == "HDOP" for e in lines)
    frames = list(can.LogReader(str(capture)))
    assert {f.arbitration_id for f in frames} >= {0x010, 0x018, 0x020, 0x100, 0x110, 0x120}
