"""`python -m fmu_gateway`: one agent's FMU (Safety Monitor + Lock and Filter gateway) in real time.

    python -m fmu_gateway --agent 0 --smi 'udpmc://[ff11:7079:7468:6f6e:6465:6d6f:6d63:6173]:43200' \
        --key keys/agent0.smi.key --scm-link udpin://127.0.0.1:15640 --ap-link udpout://127.0.0.1:15540 \
        --link-key keys/agent0.link.key --events run/fmu0.jsonl --capture run/smi0.blf

The loop runs at FMU_RATE_HZ paced by the wall clock (× --speed), steps the monitor, polls the
gateway, and stops on SIGTERM/SIGINT or after --duration simulated seconds. On exit it prints one
JSON line: counters, detections and the security numbers summary.json needs.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from contextlib import ExitStack
from pathlib import Path
from typing import Any, TextIO

from fmu_gateway.errors import FmuGatewayError
from fmu_gateway.geofence import Geofence
from fmu_gateway.monitor import SafetyMonitor
from fmu_gateway.params import FmuParams
from sitl_core import keys
from sitl_core.cliargs import parse_name_values
from sitl_core.clock import Pacer
from sitl_core.links import LinkError
from sitl_core.secoc import SmiAuth, load_key, receiver_floor, wallclock_freshness
from sitl_core.smi_bus import open_smi_bus


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m fmu_gateway", description=__doc__.split("\n\n")[0])
    p.add_argument("--agent", type=int, required=True, help="agent index I (MAVLink sysid I+1)")
    p.add_argument("--smi", required=True, help="SMI bus URL: udpmc://[ff11::…]:PORT, socketcan://IF, virtual://CH")
    p.add_argument("--key", required=True, help="SMI key of the FMU <-> vehicle boundary (agent<i>.smi-core.key, "
                   "16 bytes / 32 hex digits, mode 0600)")
    p.add_argument("--scm-key", required=True, help="SMI key of the FMU <-> SCM boundary (agent<i>.smi-scm.key)")
    p.add_argument("--attest-key", help="the FMU's own Ed25519 key (agent<i>.fmu-sign.key): sign the health vector "
                   "for the mesh (without it no attestation is sent and peers treat this agent conservatively)")
    p.add_argument("--allow-wider-scope", action="store_true", help="accept a multicast group beyond interface-local")
    p.add_argument("--scm-link", help="MAVLink link URL towards the companion, e.g. udpin://127.0.0.1:15640")
    p.add_argument("--ap-link", help="MAVLink link URL towards the autopilot, e.g. udpout://127.0.0.1:15540")
    p.add_argument("--scm-link-key", help="MAVLink signing key of the companion <-> gateway hop (agent<i>.link-scm.key)")
    p.add_argument("--ap-link-key", help="MAVLink signing key of the gateway <-> autopilot hop (agent<i>.link-ap.key)")
    p.add_argument("--fence-square", type=float, default=2000.0, help="geofence: square of this half side, m")
    p.add_argument("--fence-alt", default="0,120", help="geofence altitude band above home, 'min,max' m")
    p.add_argument("--fence-poly", help="geofence polygon in the vehicle's local frame, 'n,e;n,e;...' m "
                   "(replaces --fence-square)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE", help="FMU parameter override")
    p.add_argument("--speed", type=float, default=1.0, help="simulated seconds per wall second")
    p.add_argument("--duration", type=float, help="stop after this many simulated seconds")
    p.add_argument("--events", help="append events as JSON lines to this file")
    p.add_argument("--capture", help="SMI capture file (.blf, .asc or .log)")
    return p


def _params(items: list[str]) -> FmuParams:
    try:
        values = parse_name_values(items)
    except ValueError as exc:
        raise FmuGatewayError(str(exc)) from None
    return FmuParams().with_updates(**values)


def _fence(a: argparse.Namespace, lo: float, hi: float) -> Geofence:
    if not a.fence_poly:
        return Geofence.square(a.fence_square, lo, hi)
    try:
        poly = tuple((float(n), float(e)) for n, e in (v.split(",") for v in a.fence_poly.split(";")))
    except ValueError:
        raise FmuGatewayError(f"--fence-poly {a.fence_poly!r}: expected 'n,e;n,e;...' in metres") from None
    if len(poly) < 3:
        raise FmuGatewayError(f"--fence-poly: a polygon needs at least 3 vertices, got {len(poly)}")
    return Geofence(poly, lo, hi)


class FmuProcess:
    def __init__(self, a: argparse.Namespace, stack: ExitStack) -> None:
        self.args = a
        self.params = _params(a.param)
        self.stop_requested = False
        self.events_file: TextIO | None = None
        if a.events:
            Path(a.events).parent.mkdir(parents=True, exist_ok=True)
            self.events_file = stack.enter_context(open(a.events, "a", encoding="utf-8"))  # noqa: SIM115
        ring = {"smi-core": load_key(a.key), "smi-scm": load_key(a.scm_key)}
        auth = SmiAuth(ring, a.agent, freshness_start=wallclock_freshness(), min_first_freshness=receiver_floor)
        attest = keys.signer(keys.read_key_file(a.attest_key, 32)) if a.attest_key else None
        bus = open_smi_bus(a.smi, a.agent, allow_wider_scope=a.allow_wider_scope, capture=a.capture)
        stack.callback(bus.close)
        self.pacer = Pacer(self.params.FMU_RATE_HZ, a.speed)
        try:
            lo, hi = (float(x) for x in a.fence_alt.split(","))
        except ValueError:
            raise FmuGatewayError(f"--fence-alt {a.fence_alt!r}: expected 'min,max' in metres") from None
        # One fence for the monitor's run-time containment (C_fence on the NAV frames) and the gateway's filter.
        self.fence = _fence(a, lo, hi)
        self.monitor = SafetyMonitor(a.agent, bus, auth, self.params, on_event=self._event, attest_key=attest,
                                     epoch_unix=self.pacer.start(), fence=self.fence)
        self.gateway: Any = None
        if a.scm_link or a.ap_link:
            self.gateway = self._gateway(a, stack)

    def _gateway(self, a: argparse.Namespace, stack: ExitStack) -> Any:
        from fmu_gateway.gateway import LockFilterGateway
        from sitl_core.links import open_link
        from sitl_core.mav import load_key as load_link_key

        if not (a.scm_link and a.ap_link):
            raise FmuGatewayError("the gateway needs both --scm-link and --ap-link")
        if bool(a.scm_link_key) != bool(a.ap_link_key):
            raise FmuGatewayError("sign both hops or neither: give --scm-link-key and --ap-link-key")
        key = load_link_key(a.scm_link_key) if a.scm_link_key else None
        ap_key = load_link_key(a.ap_link_key) if a.ap_link_key else None
        scm, ap = open_link(a.scm_link), open_link(a.ap_link)
        stack.callback(scm.close)
        stack.callback(ap.close)
        return LockFilterGateway(
            a.agent, scm, ap, self.monitor, params=self.params, fence=self.fence,
            key=key, ap_key=ap_key, clock=self.pacer.unix, on_event=self._event,
        )

    def _event(self, ev: dict[str, Any]) -> None:
        if self.events_file is not None:
            self.events_file.write(json.dumps(ev) + "\n")
            self.events_file.flush()

    def run(self) -> dict[str, Any]:
        duration = self.args.duration
        now = self.pacer.now
        while not self.stop_requested and (duration is None or now < duration):
            self.monitor.step(now)
            if self.gateway is not None:
                self.gateway.poll(now)
            now = self.pacer.wait()
        m = self.monitor
        out: dict[str, Any] = {
            "agent": self.args.agent, "sim_s": round(now, 3), "ticks": m.counters.ticks,
            "overruns": self.pacer.overruns, "frames_accepted": m.counters.frames_accepted,
            "health_vector": m.vector.as_list(), "supervision": [a.name for a in m.supervision.actions()],
            "detections": [d.as_dict() for d in m.detections],
            "security": {**m.summary_security(), "rejected_by_reason": dict(m.counters.rejected)},
        }
        if self.gateway is not None:
            out["security"].update(self.gateway.security())
            out["gateway"] = dict(self.gateway.counters)
        return out


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    with ExitStack() as stack:
        try:
            proc = FmuProcess(a, stack)
        except (FmuGatewayError, LinkError, OSError, ValueError) as exc:
            print(f"fmu_gateway: error: {exc}", file=sys.stderr)
            return 2

        def stop(signum: int, frame: object) -> None:
            proc.stop_requested = True

        previous = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
        stack.callback(lambda: [signal.signal(s, h) for s, h in previous.items()])
        print(f"fmu {a.agent} monitoring {a.smi} at {proc.params.FMU_RATE_HZ:g} Hz", flush=True)
        print(json.dumps(proc.run()), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
