"""FMU latency benchmark: detect and detect+enforce latency over injected faults, in lockstep.

    python bench/bench_fmu_latency.py [--faults 200] [--paths 5] [--nominal-s 600] [--seed 1] [--scheme local]

One agent — JSBSim Vehicle + SmiNode + SafetyMonitor + ScmPort on one in-process python-can bus —
stepped together at 250 Hz (the order the lockstep world uses). For each injected motor fault:
  detect          = detected_s - onset  (the FMU declared it)
  detect+enforce  = enforced_s - onset  (FCS_STATUS shows the commanded action in effect)
beside the paper's budgets (50 ms / 100 ms) and tau_max computed from the vehicle's own parameters.
Then every detection path (issue 13: rotor-torque residual + current step, CMD/MON of the flight
computer's output, stuck masked motor) with the faults it is for, latency per path against 50 ms.
Then nominal flight (repositions, wind, gusts, sensor noise) counting spurious enforcements, and the
SMI's CPU cost per simulated second for the local:// and virtual:// buses side by side.
Timings printed here are measurements on this machine, not assertions.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from companion.smi_port import ScmPort  # noqa: E402
from fmu_gateway.monitor import SafetyMonitor  # noqa: E402
from fmu_gateway.params import FmuParams  # noqa: E402
from sim_bridge.api import Allocation  # noqa: E402
from sim_bridge.fdm import ARM_M, IXX, MASS_KG  # noqa: E402
from sim_bridge.models import MotorParams  # noqa: E402
from sim_bridge.smi_node import SmiNode  # noqa: E402
from sim_bridge.vehicle import Vehicle  # noqa: E402
from sitl_core.secoc import SmiAuth  # noqa: E402
from sitl_core.smi_bus import open_smi_bus  # noqa: E402
from swarm_proto.faults import FaultKind  # noqa: E402

KEY = bytes(range(16))
DETECT_BUDGET_S, ENFORCE_BUDGET_S = 0.050, 0.100  # paper §V-D


def tau_max(delta_f_n: float, phi_max_deg: float = 30.0) -> float:
    """Paper §III-C: sqrt(2 Δφ_max / φ̈), φ̈ = ΔF·l_arm / Ixx."""
    phi_dd = delta_f_n * ARM_M / IXX
    return math.sqrt(2.0 * math.radians(phi_max_deg) / phi_dd)


class Agent:
    def __init__(self, url: str, seed: int, params: FmuParams, vparams: dict[str, float] | None = None) -> None:
        self.params = params
        self.v = Vehicle(sysid=1, seed=seed, params=vparams)
        self.node_auth, self.fmu_auth = SmiAuth(KEY, 0), SmiAuth(KEY, 0)
        self.node = SmiNode(self.v, open_smi_bus(url), self.node_auth, 0, params.FMU_HB_TIMEOUT)
        self.fmu_bus = open_smi_bus(url)
        self.fmu = SafetyMonitor(0, self.fmu_bus, self.fmu_auth, params)
        self.scm = ScmPort(open_smi_bus(url), SmiAuth(KEY, 0), 0)
        self.cpu_smi = 0.0
        self.cpu_vehicle = 0.0

    def tick(self) -> None:
        c0 = time.process_time()
        self.v.step()
        t = self.v.state.t
        c1 = time.process_time()
        self.node.step(t)
        self.fmu.step(t)
        self.scm.step(t, 1, None)
        c2 = time.process_time()
        self.cpu_vehicle += c1 - c0
        self.cpu_smi += c2 - c1

    def run(self, s: float) -> None:
        for _ in range(int(round(s / self.v.dt))):
            self.tick()

    def fly(self, alt: float = 15.0) -> None:
        self.run(0.5)
        self.v.arm()
        self.v.takeoff(alt)
        self.run(12.0)

    def fresh_fmu(self) -> None:
        """A new monitor (health and contracts from scratch) on the same bus and freshness counter."""
        self.fmu = SafetyMonitor(0, self.fmu_bus, self.fmu_auth, self.params, start_t=self.v.state.t)
        self.node.supervision = None

    def restore(self) -> None:
        # Drop the old monitor's frames still queued for the vehicle, or it would re-apply them.
        self.node.ep.poll(self.v.state.t)
        self.v.inject_fault(FaultKind.CLEAR, 0)
        self.v.set_allocation(Allocation.HEXA)
        self.v.set_velocity_limit(None)
        self.fresh_fmu()


@dataclass
class Sample:
    kind: str
    detect: float | None
    enforce: float | None
    tilt_deg: float  # largest |roll|, |pitch| in the 400 ms after onset
    tilt0_deg: float  # at onset (a manoeuvre already under way)


PARAMS = FmuParams()


def campaign(n: int, seed: int, scheme: str) -> tuple[list[Sample], Agent]:
    rng = np.random.default_rng(seed)
    params = PARAMS
    agent = Agent(f"{scheme}://bench-faults", seed, params, {"SIM_BAT_CAP": 50000.0})
    agent.fly()
    out: list[Sample] = []
    for k in range(n):
        if -agent.v.state.pos_ned[2] < 5.0 or agent.v.state.battery.soc < 0.35:  # re-launch if needed
            agent = Agent(f"{scheme}://bench-faults-{k}", seed + k, params, {"SIM_BAT_CAP": 50000.0})
            agent.fly()
        agent.run(float(rng.uniform(0.3, 0.7)))  # random phase against the FMU tick and the 10 Hz sensors
        motor = int(rng.integers(1, 7))
        off = k % 4 == 3
        loss = 1.0 if off else float(rng.uniform(0.3, 0.6))
        kind = "motor off" if off else "motor -30..60 %"
        onset = agent.v.state.t
        agent.v.inject_fault(FaultKind.MOTOR_OFF if off else FaultKind.MOTOR_EFFICIENCY, motor, loss)
        e0 = agent.v.state.euler
        tilt0 = max(abs(e0[0]), abs(e0[1]))
        tilt = 0.0
        for _ in range(int(0.4 / agent.v.dt)):
            agent.tick()
            e = agent.v.state.euler
            tilt = max(tilt, abs(e[0]), abs(e[1]))
        det = next((d for d in agent.fmu.detections if d.fault == "RPM_MISMATCH"), None)
        out.append(Sample(
            kind, None if det is None else det.detected_s - onset,
            None if det is None or det.enforced_s is None else det.enforced_s - onset, math.degrees(tilt), math.degrees(tilt0),
        ))  # fmt: skip
        agent.restore()
        agent.run(3.0)  # back to the hexa allocation and the hold point before the next fault
    return out, agent


# Detection paths (issue 13): fault kind, instance, magnitude range, the health row that must catch it.
# (label, kind, instance (0 = random motor), (lo, hi) magnitude, expected row, ESC telemetry frozen first)
PATHS: tuple[tuple[str, FaultKind, int, tuple[float, float], str, bool], ...] = (
    ("motor -30..60 %", FaultKind.MOTOR_EFFICIENCY, 0, (0.3, 0.6), "RPM_MISMATCH", False),
    ("prop damage 30..60 %", FaultKind.PROP_DAMAGE, 0, (0.3, 0.6), "ROTOR_DIVERGENCE", False),
    ("ESC frozen + motor off", FaultKind.MOTOR_EFFICIENCY, 0, (1.0, 1.0), "ROTOR_DIVERGENCE", True),
    ("FC output saturated", FaultKind.FC_OUTPUT_SATURATED, 0, (0.2, 1.0), "FC_OUTPUT", False),
    ("FC alloc x0..0.5", FaultKind.FC_ALLOC_WRONG, 0, (0.0, 0.5), "FC_OUTPUT", False),
    ("FC alloc x1.5..3", FaultKind.FC_ALLOC_WRONG, 0, (1.5, 3.0), "FC_OUTPUT", False),
    ("FC output inverted", FaultKind.FC_OUTPUT_INVERTED, 1, (0.0, 0.0), "FC_OUTPUT", False),
    ("FC output frozen", FaultKind.FC_OUTPUT_FROZEN, 1, (0.0, 0.0), "FC_OUTPUT", False),
    ("motor stuck 30..80 %", FaultKind.MOTOR_STUCK, 0, (0.3, 0.8), "MOTOR_STUCK_ON", False),
)


def paths(n: int, seed: int, scheme: str) -> list[tuple[str, str, float | None, float | None, bool]]:
    """n faults of every path, each on a fresh agent (their containments are one way: standby flight
    computer, cut ESC, landing). Returns (label, row, detect, detect+enforce, crashed within 20 s)."""
    rng = np.random.default_rng(seed + 7)
    out: list[tuple[str, str, float | None, float | None, bool]] = []
    for label, kind, inst, (lo, hi), row, freeze in PATHS:
        for k in range(n):
            a = Agent(f"{scheme}://bench-path-{label}-{k}", seed + 300 + k, PARAMS)
            a.fly()
            a.run(float(rng.uniform(0.3, 0.7)))
            motor = inst or int(rng.integers(1, 7))
            if freeze:
                a.v.inject_fault(FaultKind.ESC_STALE, motor, 0.0)
                a.run(0.02)
            onset = a.v.state.t
            a.v.inject_fault(kind, motor, float(rng.uniform(lo, hi)))
            a.run(1.0)
            det = next((d for d in a.fmu.detections if d.fault == row), None)
            a.run(19.0)
            out.append((label, row, None if det is None else det.detected_s - onset,
                        None if det is None or det.enforced_s is None else det.enforced_s - onset, a.v.state.crashed))
    return out


def fly_nominal(seconds: float, seed: int, scheme: str, name: str, on_tick: Callable[[Agent, int], None],
                on_leg: Callable[[Agent], None]) -> tuple[float, int]:
    """The nominal legs: a fresh agent and 50 Ah pack per 20 min (the FMU told so), repositions every 20 s
    within 150 m and 10-40 m, wind up to 8.5 m/s with 3 m/s gusts; `on_tick(agent, i)` after every step,
    `on_leg(agent)` at each leg's end. Returns the simulated seconds and the legs flown. The same draws for
    the same seed (bench_ocv_nominal flies these legs too)."""
    rng = np.random.default_rng(seed + 99)
    # The FMU counts the charge against the pack it is told of: the 50 Ah pack below, not the default 16 Ah
    # (told 16 Ah, its SOC_MISMATCH row saw a 10 % gap after ~2 min of every leg: 2 spurious enforcements each).
    params = PARAMS.with_updates(BAT_CAPACITY_AH=50.0)
    done, legs = 0.0, 0
    while done < seconds:
        legs += 1
        a = Agent(f"{scheme}://{name}-{legs}", seed + 1000 + legs, params, {"SIM_BAT_CAP": 50000.0})
        a.v.set_wind(float(rng.uniform(-6, 6)), float(rng.uniform(-6, 6)), 3.0)
        a.fly(20.0)
        a.fresh_fmu()
        leg, t_leg = min(1200.0, seconds - done), 0.0
        while t_leg < leg:
            a.v.reposition(float(rng.uniform(-150, 150)), float(rng.uniform(-150, 150)), float(rng.uniform(10, 40)))
            for i in range(int(20.0 / a.v.dt)):
                a.tick()
                on_tick(a, i)
            t_leg += 20.0
        on_leg(a)
        done += leg
    return done, legs


def nominal(seconds: float, seed: int, scheme: str) -> dict[str, float]:
    """fly_nominal's legs: spurious enforcements and the nominal residuals' extremes."""
    spurious = 0
    max_res, min_v, max_hdop, min_snr, max_mean = 0.0, math.inf, 0.0, math.inf, 0.0
    # What the persistence filter sees: the smallest of the last N_PERSIST_RPM residuals of a motor.
    n_p = PARAMS.N_PERSIST_RPM
    hist: list[list[float]] = [[0.0] * n_p for _ in range(6)]
    max_persistent = 0.0

    def tick(a: Agent, i: int) -> None:
        nonlocal max_persistent, min_v, max_hdop, min_snr
        res = a.fmu.health.residual_rpm
        for m in range(6):
            hist[m][i % n_p] = res[m]
            low = min(hist[m])
            if low > max_persistent:
                max_persistent = low
        st = a.v.state
        if st.t % 0.1 < a.v.dt:
            min_v = min(min_v, st.battery.voltage_v)
            max_hdop = max(max_hdop, st.gnss.hdop)
            min_snr = min(min_snr, st.radio.snr_db)

    def leg_end(a: Agent) -> None:
        nonlocal spurious, max_res, max_mean
        spurious += sum(1 for e in a.fmu.events if e["event"] == "enforcement" and e.get("phase") == "commanded")
        max_res = max(max_res, a.fmu.health.max_residual_rpm)
        max_mean = max(max_mean, getattr(a.fmu.health, "max_mean_rpm", math.nan))

    done, legs = fly_nominal(seconds, seed, scheme, "bench-nominal", tick, leg_end)
    return {"sim_s": done, "spurious": spurious, "max_residual": max_res, "min_v": min_v, "max_hdop": max_hdop,
            "min_snr": min_snr, "legs": legs, "max_persistent": max_persistent, "max_mean": max_mean}


def smi_cost(scheme: str, seconds: float = 20.0) -> tuple[float, float]:
    a = Agent(f"{scheme}://bench-cost", 5, PARAMS)
    a.fly()
    a.cpu_smi = a.cpu_vehicle = 0.0
    a.run(seconds)
    return a.cpu_smi / seconds * 1000.0, a.cpu_vehicle / seconds * 1000.0


def realtime(n: int, seed: int) -> list[tuple[float, float]]:
    """Real time, separate processes: `python -m sim_bridge` + `python -m fmu_gateway` on a udp_multicast
    SMI; the bench flies the vehicle over MAVLink, injects motor 5 -40 % (MAV_CMD_INJECT_FAILURE) and
    watches the SMI itself. Latency is measured in wall time from sending the command (so it includes
    the MAVLink hop, < 1 vehicle tick), detection at the first FMU_HEALTH with sigma_prop DEGRADED,
    enforcement at the first FCS_STATUS showing hex-to-quad. Fresh processes per fault (the FMU latches)."""
    import os
    import signal
    import subprocess
    import tempfile

    from pymavlink.dialects.v20 import common as M

    from sitl_core.links import UdpLink
    from sitl_core.mav import MavEndpoint
    from sitl_core.secoc import generate_key_file, load_key, wallclock_freshness
    from sitl_core.smi_bus import DEFAULT_GROUP
    from sitl_core.smi_endpoint import SmiEndpoint
    from swarm_proto import smi

    out: list[tuple[float, float]] = []
    tmp = Path(tempfile.mkdtemp(prefix="fmu-rt-"))
    key_file = generate_key_file(tmp / "smi.key")
    py = sys.executable
    root = str(Path(__file__).resolve().parents[1])
    for k in range(n):
        port = 46500 + (os.getpid() + 7 * k) % 400
        url = f"udpmc://[{DEFAULT_GROUP}]:{port}"
        api_port = 49000 + (os.getpid() + 7 * k) % 400
        api = MavEndpoint(UdpLink(f"udpin://127.0.0.1:{api_port}"), 255, 190)
        procs = [
            subprocess.Popen([py, "-m", "sim_bridge", "--smi", url, "--smi-key", str(key_file), "--gcs", "none",
                              "--api", f"udpout://127.0.0.1:{api_port}", "--duration", "40", "--seed", str(seed + k)],
                             cwd=root, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL),
            subprocess.Popen([py, "-m", "fmu_gateway", "--agent", "0", "--smi", url, "--key", str(key_file),
                              "--duration", "40"], cwd=root, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL),
        ]
        sniff = SmiEndpoint(open_smi_bus(url), SmiAuth(load_key(key_file), 0, freshness_start=wallclock_freshness()))
        try:
            res = _realtime_one(api, sniff, M, smi)
            if res is not None:
                out.append(res)
        finally:
            for p in procs:
                p.send_signal(signal.SIGTERM)
            for p in procs:
                try:
                    p.wait(5)
                except subprocess.TimeoutExpired:
                    p.kill()
            sniff.close()
            api.close()
    return out


def _realtime_one(api: object, sniff: object, M: object, smi: object) -> tuple[float, float] | None:  # noqa: N803
    from typing import Any

    a: Any = api
    m: Any = M
    s: Any = sniff
    sm: Any = smi
    t0 = time.monotonic()

    def wait_for(pred: object, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for msg in a.recv():
                if pred(msg):  # type: ignore[operator]
                    return True
            s.poll(0.0)  # keep the sniffer's queue short
            time.sleep(0.002)
        return False

    if not wait_for(lambda x: x.get_type() == "HEARTBEAT", 20.0):
        print("  realtime: no HEARTBEAT from the vehicle", file=sys.stderr)
        return None

    def cmd(c: int, *p: float) -> None:
        params = list(p) + [0.0] * (7 - len(p))
        a.send(a.mav.command_long_encode(1, 1, c, 0, *params))

    import struct

    one_int32 = struct.unpack("<f", struct.pack("<i", 1))[0]  # PX4 carries INT32 parameters bytewise
    a.send(a.mav.param_set_encode(1, 1, b"SYS_FAILURE_EN", one_int32, m.MAV_PARAM_TYPE_INT32))

    def accepted(c: int) -> bool:
        return wait_for(lambda x: x.get_type() == "COMMAND_ACK" and x.command == c and x.result == 0, 1.0)

    # The vehicle may refuse to arm for a moment after boot (prearm): retry, bounded.
    for _ in range(10):
        cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        if accepted(m.MAV_CMD_COMPONENT_ARM_DISARM):
            break
    for _ in range(5):
        cmd(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, 488.0 + 10.0)  # AMSL; default home
        if accepted(m.MAV_CMD_NAV_TAKEOFF):
            break
    if not wait_for(lambda x: x.get_type() == "GLOBAL_POSITION_INT" and x.relative_alt > 9000, 20.0):
        print("  realtime: the vehicle did not climb to 9 m", file=sys.stderr)
        return None
    time.sleep(1.0)
    for _ in s.poll(0.0):
        pass
    t_cmd = time.monotonic()
    cmd(m.MAV_CMD_INJECT_FAILURE, m.FAILURE_UNIT_SYSTEM_MOTOR, m.FAILURE_TYPE_SLOW, 5, 0.4)
    t_det = t_enf = None
    while time.monotonic() - t_cmd < 1.0 and t_enf is None:
        for name, v in s.poll(0.0):
            now = time.monotonic()
            if name == sm.FMU_HEALTH and v["SigmaProp"] >= 1 and t_det is None:
                t_det = now
            if name == sm.FCS_STATUS and v["Allocation"] == 1 and t_enf is None:
                t_enf = now
        time.sleep(0.0005)
    _ = t0
    if t_det is None or t_enf is None:
        print(f"  realtime: no detection/enforcement seen within 1 s ({t_det}, {t_enf})", file=sys.stderr)
        return None
    return t_det - t_cmd, t_enf - t_cmd


def pct(xs: list[float], q: float) -> float:
    return float(np.percentile(xs, q)) if xs else math.nan


def _print_nominal(nom: dict[str, float], p: FmuParams, wall: float) -> None:
    print(f"\nnominal flight: {nom['sim_s']:.0f} s simulated in {nom['legs']} legs ({wall:.0f} s wall), "
          f"wind up to 8.5 m/s + 3 m/s gusts, repositions every 20 s")
    print(f"  spurious enforcements: {nom['spurious']}")
    print(f"  max RPM residual {nom['max_residual']:.1f} rpm vs EPS_RPM {p.EPS_RPM:g} (margin x{p.EPS_RPM / max(nom['max_residual'], 1e-9):.1f})")
    print(f"  max over time of min(last {p.N_PERSIST_RPM} residuals) {nom['max_persistent']:.1f} rpm: what the persistence "
          f"filter compares with EPS_RPM (margin x{p.EPS_RPM / max(nom['max_persistent'], 1e-9):.1f})")
    if hasattr(p, "EPS_RPM_MEAN"):
        print(f"  max |mean RPM residual| (TAU_RPM_MEAN {p.TAU_RPM_MEAN:g} s) {nom['max_mean']:.1f} rpm vs EPS_RPM_MEAN "
              f"{p.EPS_RPM_MEAN:g} (margin x{p.EPS_RPM_MEAN / max(nom['max_mean'], 1e-9):.1f})")
    print(f"  min V_batt {nom['min_v']:.2f} V vs V_CRIT {p.V_CRIT}; max HDOP {nom['max_hdop']:.2f} vs {p.HDOP_MAX}; "
          f"min SNR {nom['min_snr']:.1f} dB vs {p.SNR_MIN}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--faults", type=int, default=200)
    ap.add_argument("--nominal-s", type=float, default=600.0, help="simulated seconds of nominal flight (3600 = 1 h)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--scheme", default="local", choices=["local", "virtual"])
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE", help="FMU parameter override")
    ap.add_argument("--paths", type=int, default=5, help="faults per detection path (issue 13), fresh agent each")
    ap.add_argument("--realtime", type=int, default=0, help="also N real-time faults (separate processes, ~12 s each)")
    a = ap.parse_args()
    global PARAMS
    PARAMS = FmuParams().with_updates(**{k: float(v) for k, v in (x.split("=", 1) for x in a.param)})
    p = PARAMS
    mp = MotorParams()
    k = mp.thrust_max_n / mp.rpm_max**2
    hover = MASS_KG * 9.80665 / 6
    print(f"vehicle: m={MASS_KG} kg, l_arm={ARM_M} m, Ixx={IXX} kg m^2, hover thrust/motor {hover:.1f} N, max {mp.thrust_max_n:.0f} N, k={k:.3g}")
    print("tau_max = sqrt(2*30deg / (dF*l/Ixx)):")
    for label, df in (("paper dF = 60 N", 60.0), ("motor off at hover", hover), ("40 % loss at hover", 0.4 * hover),
                      ("motor off at full thrust", mp.thrust_max_n)):
        print(f"  {label:<26} dF={df:5.1f} N  tau_max={tau_max(df) * 1000:6.1f} ms")
    print(f"FMU: {p.FMU_RATE_HZ:g} Hz, EPS_RPM={p.EPS_RPM:g}, N_PERSIST_RPM={p.N_PERSIST_RPM}, MOTOR_TAU={p.MOTOR_TAU}")

    w0 = time.perf_counter()
    samples, _ = campaign(a.faults, a.seed, a.scheme) if a.faults else ([], None)
    print(f"\n{a.faults} injected motor faults in lockstep ({a.scheme}://, {time.perf_counter() - w0:.0f} s wall)")
    hdr = f"{'fault':<17}{'n':>4}{'missed':>7}{'det p50':>9}{'det p99':>9}{'d+e p50':>9}{'d+e p99':>9}{'d+e max':>9}{'tilt max':>9}"
    print(hdr + "\n" + "-" * len(hdr))
    for kind in sorted({s.kind for s in samples}) + ["all"]:
        ss = [s for s in samples if kind in ("all", s.kind)]
        det = [s.detect * 1000 for s in ss if s.detect is not None]
        enf = [s.enforce * 1000 for s in ss if s.enforce is not None]
        print(f"{kind:<17}{len(ss):>4}{len(ss) - len(enf):>7}{pct(det, 50):>8.1f}m{pct(det, 99):>8.1f}m"
              f"{pct(enf, 50):>8.1f}m{pct(enf, 99):>8.1f}m{max(enf, default=math.nan):>8.1f}m{max((s.tilt_deg for s in ss), default=math.nan):>8.1f}d")
    print(f"{'paper budget':<17}{'':>4}{'':>7}{DETECT_BUDGET_S * 1000:>8.0f}m{DETECT_BUDGET_S * 1000:>8.0f}m"
          f"{ENFORCE_BUDGET_S * 1000:>8.0f}m{ENFORCE_BUDGET_S * 1000:>8.0f}m{'':>9}{30:>8.0f}d")
    enf_all = [s.enforce for s in samples if s.enforce is not None]
    if enf_all:
        print(f"detect+enforce p99 / TAU_MAX = {pct(enf_all, 99) / p.TAU_MAX:.2f};  "
              f"within 100 ms: {sum(e <= 0.1 for e in enf_all)}/{len(samples)}")

    if a.paths:
        w0 = time.perf_counter()
        rows = paths(a.paths, a.seed, a.scheme)
        print(f"\ndetection latency per path and fault, {a.paths} of each on a fresh agent "
              f"({a.scheme}://, {time.perf_counter() - w0:.0f} s wall); paper: detect <= 50 ms, detect+enforce <= 100 ms")
        hdr = f"{'fault':<24}{'caught by':<18}{'n':>3}{'missed':>7}{'det p50':>9}{'det max':>9}{'d+e max':>9}{'crash':>6}"
        print(hdr + "\n" + "-" * len(hdr))
        for label, *_rest in PATHS:
            rs = [r for r in rows if r[0] == label]
            det = [r[2] * 1000 for r in rs if r[2] is not None]
            enf = [r[3] * 1000 for r in rs if r[3] is not None]
            print(f"{label:<24}{rs[0][1]:<18}{len(rs):>3}{len(rs) - len(det):>7}{pct(det, 50):>8.1f}m"
                  f"{max(det, default=math.nan):>8.1f}m{max(enf, default=math.nan):>8.1f}m{sum(r[4] for r in rs):>6}")

    w0 = time.perf_counter()
    nom = nominal(a.nominal_s, a.seed, a.scheme) if a.nominal_s > 0 else None
    if nom is not None:
        _print_nominal(nom, p, time.perf_counter() - w0)

    if a.realtime:
        w0 = time.perf_counter()
        rt = realtime(a.realtime, a.seed)
        det = [d * 1000 for d, _ in rt]
        enf = [e * 1000 for _, e in rt]
        print(f"\nreal time, processes on udp_multicast: {len(rt)}/{a.realtime} motor 5 -40 % faults measured "
              f"({time.perf_counter() - w0:.0f} s wall; from the inject command)")
        print(f"  detect p50 {pct(det, 50):.1f} ms p99 {pct(det, 99):.1f} ms   detect+enforce p50 {pct(enf, 50):.1f} ms "
              f"p99 {pct(enf, 99):.1f} ms max {max(enf, default=math.nan):.1f} ms   (budgets 50 / 100 ms)")
        print(f"  detect+enforce sorted: {' '.join(f'{e:.0f}' for e in sorted(enf))} ms")

    print("\nSMI cost per simulated second of one agent (CPU, node + FMU + SCM port), beside the vehicle:")
    for scheme in ("local", "virtual"):
        smi_ms, veh_ms = smi_cost(scheme)
        print(f"  {scheme+'://':<11} SMI {smi_ms:6.1f} ms   vehicle {veh_ms:6.1f} ms   ratio SMI/vehicle {smi_ms / veh_ms:4.2f}"
              f"   = {smi_ms * 1000 / PARAMS.FMU_RATE_HZ:5.0f} us per 250 Hz tick")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
