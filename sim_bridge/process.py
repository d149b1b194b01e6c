"""One vehicle as an OS process in real time: `python -m sim_bridge --id I` (or `swarm-sitl vehicle --id I`).

Physics steps at 250 Hz paced by the wall clock (`sitl_core.clock.Pacer`, `--speed` to run faster);
after every step the autopilot shim polls its MAVLink links and, when asked to, the SMI node publishes
on the CAN bus. PX4 SITL port conventions for agent I (FACTS.md):

- sysid I+1, component 1;
- GCS link: sends to udp 127.0.0.1:14550 (QGroundControl, MAVProxy listen there);
- API link: sends to udp 127.0.0.1:14540+I (MAVSDK: `udpin://127.0.0.1:14540+I`);
- optional FMU link (`--fmu-link`, low-rate stream profile) for the FMU gateway.

A link is signed (MAVLink 2, outgoing signed and incoming required signed) only when a key file is
given for it: MAVSDK cannot sign, so the API link stays unsigned unless `--api-key` says otherwise.
SIGINT/SIGTERM end the loop cleanly; `--duration` bounds the run in simulated seconds.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from contextlib import ExitStack
from typing import Any, BinaryIO

from sim_bridge.api import GeoPoint
from sim_bridge.autopilot import Autopilot
from sim_bridge.vehicle import DEFAULT_HOME, Vehicle
from sitl_core.cliargs import parse_name_values
from sitl_core.clock import Pacer
from sitl_core.links import LinkError, open_link
from sitl_core.mav import MavEndpoint, load_key
from swarm_proto.errors import SmiConfigError, UserError

GCS_PORT = 14550
API_PORT_BASE = 14540
RX_TICK_SHARE = 0.25  # of a wall tick, the most one autopilot poll spends receiving


class UsageError(UserError):
    """A command-line value that cannot be used; the message says what to give instead."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m sim_bridge",
        description="One simulated hexacopter with a PX4-style MAVLink autopilot, in real time.",
    )
    p.add_argument("--id", type=int, default=0, help="agent index I: sysid I+1, API port 14540+I (default 0)")
    p.add_argument("--speed", type=float, default=1.0, help="simulated seconds per wall second (default 1)")
    p.add_argument("--gcs", default=None, help=f"GCS link URL (default udpout://127.0.0.1:{GCS_PORT}; 'none' to disable)")
    p.add_argument("--api", default=None, help=f"API link URL (default udpout://127.0.0.1:{API_PORT_BASE}+I; 'none')")
    p.add_argument("--key", help="MAVLink signing key file for the GCS link (32 bytes or 64 hex digits)")
    p.add_argument("--api-key", help="signing key file for the API link (MAVSDK cannot sign: leave unset for it)")
    p.add_argument("--fmu-link", help="MAVLink link URL to the FMU gateway (low-rate streams), e.g. udpin://127.0.0.1:15540")
    p.add_argument("--fmu-key", help="signing key file for the FMU link (agent<i>.link-ap.key: the gateway's, "
                   "never the companion's)")
    p.add_argument("--smi", help="SMI bus URL (virtual://, udpmc://[ff11::…]:PORT, socketcan://IF)")
    p.add_argument("--smi-key", help="SMI key of the FMU <-> vehicle boundary (agent<i>.smi-core.key); required with --smi")
    p.add_argument("--radio", metavar="HOST:PORT", help="be the companion's mesh modem: listen here for it "
                   "(its --mesh hub://HOST:PORT) and relay to --radio-air; LINK.HbAgeMs then says when the radio "
                   "last heard the air (C_comm)")
    p.add_argument("--radio-air", metavar="HOST:PORT", help="where the radio transmits: the mesh hub")
    p.add_argument("--tlog", help="write a MAVLink telemetry log (.tlog) of every link here")
    p.add_argument("--duration", type=float, help="stop after this many simulated seconds")
    p.add_argument("--home", help="home as lat,lon,alt_amsl (default PX4's Zurich home)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the vehicle models (default 0)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE", help="set a vehicle parameter at start")
    p.add_argument("--fmu-hb-timeout", type=float, metavar="S",
                   help="the SMI node's FMU-silence failsafe: land when no FMU heartbeat came for S seconds "
                   "(the scenario's FMU_HB_TIMEOUT, as the fmu_gateway's; default the FMU's default)")
    p.add_argument("--wind", help="steady wind and gust as north,east,gust m/s (default calm)")
    p.add_argument("--events", help="append the SMI node's events (e.g. supervisory_applied) as JSON lines here")
    return p


def parse_wind(text: str) -> tuple[float, float, float]:
    try:
        n, e, gust = (float(x) for x in text.split(","))
    except ValueError:
        raise UsageError(f"--wind {text!r}: expected north,east,gust in m/s (e.g. 3,2,1)") from None
    if not all(abs(x) < 50 for x in (n, e, gust)) or gust < 0:
        raise UsageError(f"--wind {text!r}: |wind| must be < 50 m/s and gust >= 0")
    return n, e, gust


def parse_home(text: str | None) -> GeoPoint:
    if text is None:
        return DEFAULT_HOME
    try:
        lat, lon, alt = (float(x) for x in text.split(","))
    except ValueError:
        raise UsageError(f"--home {text!r}: expected lat,lon,alt (e.g. 47.397742,8.545594,488)") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180 and -500 <= alt <= 9000):
        raise UsageError(f"--home {text!r}: lat/lon/alt out of range")
    return GeoPoint(lat, lon, alt)


def parse_params(items: list[str]) -> dict[str, float]:
    try:
        return parse_name_values(items)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


class VehicleProcess:
    """The vehicle, its links and the loop. Built from parsed arguments; `run()` until stopped."""

    def __init__(self, a: argparse.Namespace, stack: ExitStack) -> None:
        if a.id < 0 or a.id > 254:
            raise UsageError(f"--id {a.id}: expected 0..254 (sysid is id+1)")
        if not 0.05 <= a.speed <= 100:
            raise UsageError(f"--speed {a.speed}: expected 0.05..100")
        self.args = a
        self.sysid = a.id + 1
        try:
            self.vehicle = Vehicle(sysid=self.sysid, home=parse_home(a.home), seed=a.seed, params=parse_params(a.param))
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        if a.wind:
            self.vehicle.set_wind(*parse_wind(a.wind))
        self.pacer = Pacer(1.0 / self.vehicle.dt, a.speed)  # made again at the end, once setup is done
        self.tlog: BinaryIO | None = stack.enter_context(open(a.tlog, "ab")) if a.tlog else None  # noqa: SIM115
        self.stack = stack
        self.urls: dict[str, str] = {}
        endpoints, profiles = [], []
        gcs = a.gcs or f"udpout://127.0.0.1:{GCS_PORT}"
        api = a.api or f"udpout://127.0.0.1:{API_PORT_BASE + a.id}"
        for name, url, key, profile in (("gcs", gcs, a.key, "gcs"), ("api", api, a.api_key, "api"),
                                        ("fmu", a.fmu_link, a.fmu_key, "fmu")):
            if url is None or url == "none":
                continue
            endpoints.append(self._endpoint(url, key))
            profiles.append(profile)
            self.urls[name] = url + (" (signed)" if key else "")
        # Receiving gets a quarter of a wall tick at most (and RX_FRAMES_PER_POLL frames per link): a flood on
        # a link is dropped and counted instead of slowing the physics below real time.
        self.autopilot = Autopilot(self.vehicle, self.sysid, endpoints, profiles=profiles, wall_speed=a.speed,
                                   epoch_unix=self.pacer.epoch_unix, rx_budget_s=RX_TICK_SHARE * self.vehicle.dt / a.speed)
        self.smi: Any = self._smi_node() if a.smi else None
        self.radio: Any = self._radio() if a.radio else None
        if self.smi is not None:
            smi_node = self.smi
            self.autopilot.telemetry.fmu_health = lambda: smi_node.fmu_health
        self.stop_requested = False
        # A fresh pacer, so that the loop does not start behind by the setup time (and then race).
        self.pacer = Pacer(1.0 / self.vehicle.dt, a.speed)
        self.autopilot.telemetry.epoch_unix = self.pacer.start()

    def _endpoint(self, url: str, key_file: str | None) -> MavEndpoint:
        try:
            link = open_link(url)
        except (LinkError, OSError) as exc:
            raise UsageError(f"link {url}: {exc}") from None
        self.stack.callback(link.close)
        key = None
        if key_file:
            try:
                key = load_key(key_file)
            except (OSError, ValueError) as exc:
                raise UsageError(f"key {key_file}: {exc}") from None
        return MavEndpoint(link, self.sysid, 1, key=key, clock=lambda: self.pacer.unix(), tlog=self.tlog)

    def _radio(self) -> Any:
        from sim_bridge.radio_port import RadioPort

        a = self.args
        if not a.radio_air:
            raise UsageError("--radio needs --radio-air HOST:PORT (the mesh hub)")
        try:
            radio = RadioPort(a.radio, a.radio_air)
        except (LinkError, OSError) as exc:
            raise UsageError(f"radio {a.radio} -> {a.radio_air}: {exc}") from None
        self.stack.callback(radio.close)
        self.urls["radio"] = f"{a.radio} -> {a.radio_air}"
        return radio

    def _smi_node(self) -> Any:
        # Imported here: the SMI (python-can, SecOC) is only needed when a bus is asked for.
        from sim_bridge.smi_node import FMU_HB_TIMEOUT, SmiNode
        from sitl_core.secoc import SmiAuth, receiver_floor, wallclock_freshness
        from sitl_core.secoc import load_key as load_smi_key
        from sitl_core.smi_bus import open_smi_bus

        a = self.args
        if not a.smi_key:
            raise UsageError("--smi needs --smi-key FILE (the SMI is always authenticated)")
        try:
            auth = SmiAuth({"smi-core": load_smi_key(a.smi_key)}, a.id, freshness_start=wallclock_freshness(),
                           min_first_freshness=receiver_floor)
            bus = open_smi_bus(a.smi, a.id)
        except Exception as exc:  # noqa: BLE001 - the bus layer has its own typed errors; all are usage here
            raise UsageError(f"SMI {a.smi}: {exc}") from None
        self.stack.callback(bus.close)
        self.urls["smi"] = a.smi
        timeout = FMU_HB_TIMEOUT if a.fmu_hb_timeout is None else a.fmu_hb_timeout
        try:
            return SmiNode(self.vehicle, bus, auth, a.id, timeout, on_event=self._events_sink())
        except SmiConfigError as exc:
            raise UsageError(f"--fmu-hb-timeout: {exc}") from None

    def _events_sink(self) -> Any:
        if not self.args.events:
            return None
        import json

        f = self.stack.enter_context(open(self.args.events, "a", encoding="utf-8"))  # noqa: SIM115

        def sink(ev: dict[str, Any]) -> None:
            # Stamped on the loop's pacer (self.pacer, looked up now: it is made again after setup), the clock
            # the other processes of a run share (a shared start epoch); the physics' own step time, which
            # lags it when ticks run late, is kept as t_vehicle.
            ev = {**ev, "t": round(self.pacer.now, 6), "t_vehicle": ev.get("t")}
            f.write(json.dumps(ev, default=str) + "\n")
            f.flush()

        return sink

    def run(self) -> dict[str, float]:
        v, ap, smi, pacer, radio = self.vehicle, self.autopilot, self.smi, self.pacer, self.radio
        dt, duration = v.dt, self.args.duration
        steps = 0
        wall0 = time.monotonic()
        while not self.stop_requested:
            v.step()
            steps += 1
            now = steps * dt
            ap.poll(now)
            if radio is not None and steps % 2 == 0:  # 125 Hz: the mesh's 10-50 Hz traffic waits <= 8 ms
                radio.poll(now)
                if smi is not None:
                    smi.set_link_heartbeat_age(radio.heartbeat_age(now))
            if smi is not None:
                smi.step(now)
            if duration is not None and now >= duration:
                break
            pacer.wait()
        wall = time.monotonic() - wall0
        return {"sim_s": steps * dt, "wall_s": wall, "real_time_factor": steps * dt / wall if wall > 0 else 0.0,
                "overruns": pacer.overruns, "steps": steps}


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    with ExitStack() as stack:
        try:
            proc = VehicleProcess(a, stack)
        except UsageError as exc:
            print(f"sim_bridge: error: {exc}", file=sys.stderr)
            return 2

        def stop(signum: int, frame: object) -> None:
            proc.stop_requested = True

        previous = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
        stack.callback(lambda: [signal.signal(s, h) for s, h in previous.items()])
        links = ", ".join(f"{k} {u}" for k, u in proc.urls.items())
        print(f"vehicle {a.id} sysid {proc.sysid} ready at speed {a.speed:g}: {links}", flush=True)
        r = proc.run()
        stats = proc.autopilot.stats
        print(
            f"vehicle {a.id} stopped: {r['sim_s']:.1f} s simulated in {r['wall_s']:.1f} s "
            f"(x{r['real_time_factor']:.2f}, {int(r['overruns'])} late ticks), "
            f"{stats['handled']} messages handled, {stats['ignored_other_target']} for others",
            flush=True,
        )
        import json  # the launcher's record of this process (processes.json, summary.json security)

        print(json.dumps({"sim_s": round(r["sim_s"], 3), "late_ticks": int(r["overruns"]),
                          "links": [link.ep.counters.as_dict() for link in proc.autopilot.links],
                          "smi_rejected": proc.smi.ep.rejected_total if proc.smi is not None else 0}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
