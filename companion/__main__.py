"""The companion (SCM) as a real-time process: `python -m companion --agent I ...` (or `swarm-sitl node
companion`, which calls `main`).

    python -m companion --agent 0 --scenario conops-motor-fault \\
        --mesh 'udp://127.0.0.1:14600?peers=14601,14602,14603' \\
        --fmu-link udpout://127.0.0.1:14580 --keys keys/ --smi udpmc:// [--duration 300] [--speed 1]

Mesh: `udp://HOST:PORT?peers=...` (peer to peer), `hub://127.0.0.1:PORT` (through `python -m
companion.mesh_hub`, which applies the radio model), or --mesh-bind HOST:PORT with --mesh-peers
(or $SWARM_SITL_MESH_PEERS) as docker-compose passes them. Keys: --keys DIR (swarm.key,
agent<i>.link.key, agent<i>.smi.key; $SWARM_SITL_KEY_* override) or the single files --swarm-key,
--key (link) and --smi-key. Without --smi the health vector is taken as NOMINAL (a bench set-up
without an FMU; said on start). Stops after --duration seconds or on SIGTERM/SIGINT, closing its
sockets, and prints its summary as one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import sys
from typing import Any

import numpy as np

from companion.config import SwarmConfig
from companion.dialect import load_dialect
from companion.mesh import UdpMeshLink, open_mesh_link, parse_peers
from companion.scm import SwarmCoordinator
from sitl_core.clock import Pacer
from sitl_core.keys import KeyMaterialError
from sitl_core.links import LinkError, _is_loopback, host_port_arg, open_link
from sitl_core.mav import MavEndpoint, load_key

PRINTED_EVENTS = {"auction", "award", "fsm", "health_change", "agent_lost", "agent_rejoined", "target_found",
                  "mode_change"}


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m companion", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agent", required=True, help="agent index (0-based) or letter (A = 0)")
    ap.add_argument("--scenario", required=True, help="built-in scenario name or TOML path")
    ap.add_argument("--mesh", help="udp://HOST:PORT?peers=... or hub://HOST:PORT")
    ap.add_argument("--mesh-bind", help="HOST:PORT to bind (with --mesh-peers)")
    ap.add_argument("--mesh-peers", default=os.environ.get("SWARM_SITL_MESH_PEERS", ""), help="PORT,... or HOST:PORT,...")
    ap.add_argument("--fmu-link", default=os.environ.get("SWARM_SITL_FMU_LINK"),
                    help="MAVLink URL of the FMU gateway's companion port (udpout://127.0.0.1:PORT)")
    ap.add_argument("--keys", help="key directory (swarm-sitl keys)")
    ap.add_argument("--swarm-key", help="swarm mesh signing key file (32 bytes or 64 hex)")
    ap.add_argument("--key", help="this agent's companion <-> gateway signing key file (agent<i>.link-scm.key)")
    ap.add_argument("--smi", default=os.environ.get("SWARM_SITL_SMI"), help="SMI bus URL (udpmc://, socketcan://vcan0)")
    ap.add_argument("--smi-key", help="this agent's FMU <-> SCM SMI key file (agent<i>.smi-scm.key, 16 bytes)")
    ap.add_argument("--sensor-port", type=int, help="UDP port its proximity sensor's scans arrive on "
                                                    "(companion.sensor_wire; the reactive OD&CAS layer's only input)")
    ap.add_argument("--sensor-host", default="127.0.0.1",
                    help="where --sensor-port binds (default 127.0.0.1; off loopback only with SWARM_SITL_ALLOW_REMOTE=1 "
                         "and --sensor-from, as under compose: 0.0.0.0)")
    ap.add_argument("--sensor-from", type=host_port_arg, metavar="HOST:PORT",
                    help="the sensor's own address (a name is resolved once, at start; one that does not resolve "
                         "leaves the layer without a sensor, said): scans from any other address are refused (foreign)")
    ap.add_argument("--duration", type=float, default=3600.0, help="stop after this many seconds")
    ap.add_argument("--speed", type=float, default=1.0, help="simulated seconds per wall second")
    ap.add_argument("--events", help="append events as JSON lines to this file")
    ap.add_argument("--lie-control", help="control file that switches this companion to a scenario's lie "
                                          "(lying_companion, lying_position: swarm_sitl.companion_lie)")
    ap.add_argument("--quiet", action="store_true")
    return ap


def _agent_index(text: str) -> int:
    return int(text) if text.strip().isdigit() else sum((ord(c) - 64) * 26**k for k, c in enumerate(reversed(text.upper()))) - 1


def _key(args: argparse.Namespace, kind: str, agent: int, explicit: str | None) -> bytes | None:
    if explicit:
        if kind == "smi-scm":
            from sitl_core.secoc import load_key as load_smi_key

            return load_smi_key(explicit)
        return load_key(explicit)
    if args.keys:
        from sitl_core import keys

        return keys.load(args.keys, kind, None if kind == "swarm" else agent)
    return None


def _identity_keys(args: argparse.Namespace, agent: int, agents: int) -> tuple[Any, Any, Any]:
    """This agent's identity key and every agent's identity and FMU public keys (from --keys); without
    --keys the claims go unsigned and health unattested, and peers treat this agent conservatively."""
    if not args.keys:
        print(f"companion {agent}: no --keys, mesh claims unsigned and health unattested", file=sys.stderr)
        return None, None, None
    from sitl_core import keys

    pub = {k: {j: keys.verifier(keys.load(args.keys, k, j)) for j in range(agents)} for k in ("id-pub", "fmu-pub")}
    return keys.signer(keys.load(args.keys, "id-sign", agent)), pub["id-pub"], pub["fmu-pub"]


def _mesh_link(args: argparse.Namespace) -> Any:
    if args.mesh:
        return open_mesh_link(args.mesh)
    if args.mesh_bind:
        host, _, port = args.mesh_bind.rpartition(":")
        return UdpMeshLink(int(port), parse_peers(args.mesh_peers), host or "127.0.0.1")
    raise LinkError("no mesh: give --mesh URL or --mesh-bind HOST:PORT with --mesh-peers")


def _sensor(args: argparse.Namespace, agent: int, cfg: SwarmConfig, scm: SwarmCoordinator, on_event: Any) -> Any:
    """--sensor-port: the proximity sensor's wire (companion.sensor_wire), into scm.sense. Without it, or when
    --sensor-from names a host that does not resolve (compose: the world service is not there), a reactive
    layer has no sensor: said on start and as the event odcas_no_sensor. A port off loopback (--sensor-host)
    needs SWARM_SITL_ALLOW_REMOTE=1 and --sensor-from, else refused: no port open to a network unpinned."""
    def no_sensor(reason: str) -> None:
        if cfg.odcas.reactive:
            print(f"companion {agent}: {reason}; the reactive layer has no proximity sensor", file=sys.stderr)
            on_event({"t": 0.0, "agent": agent, "event": "odcas_no_sensor", "reason": reason})

    if args.sensor_port is None:
        no_sensor("no --sensor-port: nothing feeds this companion's proximity sensor")
        return None
    if not _is_loopback(args.sensor_host):
        if os.environ.get("SWARM_SITL_ALLOW_REMOTE", "") != "1":
            raise LinkError(f"--sensor-host {args.sensor_host}: not loopback; set SWARM_SITL_ALLOW_REMOTE=1 to use a network")
        if args.sensor_from is None:
            raise LinkError(f"--sensor-host {args.sensor_host}: a sensor port off loopback needs --sensor-from")
    only_from = None
    if args.sensor_from is not None:
        host, port = args.sensor_from
        try:
            only_from = (socket.gethostbyname(host), port)
        except OSError as exc:  # fail closed: no address to pin to, so no scan is taken from anyone
            no_sensor(f"--sensor-from {host}:{port} does not resolve ({exc})")
            return None
    from companion.sensor_wire import SensorInput, SensorPort

    return SensorInput(SensorPort(args.sensor_port, args.sensor_host, only_from=only_from), scm.sense,
                       lambda t, event, fields: on_event({"t": round(t, 4), "agent": agent, "event": event, **fields}),
                       args.speed)


def _odcas_report(scm: SwarmCoordinator, sensor: Any) -> dict[str, Any]:
    """The reactive layer's end figures (the keys of lockstep's world.odcas_report the layer owns; the
    launcher adds its sensor's scans and detections) and the sensor wire's counters."""
    return {**scm.odcas.figures(), "feed": None if sensor is None else sensor.report()}


def _smi_port(args: argparse.Namespace, agent: int) -> Any:
    if not args.smi:
        return None
    from companion.smi_port import ScmPort
    from sitl_core.secoc import SmiAuth, receiver_floor, wallclock_freshness
    from sitl_core.smi_bus import open_smi_bus

    key = _key(args, "smi-scm", agent, args.smi_key)
    if key is None:
        raise LinkError("--smi needs --smi-key or --keys")
    url = args.smi if args.smi != "auto" else "udpmc://"
    auth = SmiAuth({"smi-scm": key}, agent, freshness_start=wallclock_freshness(), min_first_freshness=receiver_floor)
    return ScmPort(open_smi_bus(url, agent), auth, agent)


def _lie_control(args: argparse.Namespace, agent: int, cfg: SwarmConfig, scm: SwarmCoordinator, air: Any,
                 swarm_key: bytes, identity: Any, pacer: Pacer, on_event: Any) -> Any:
    """The scenario's lies this companion tells when its --lie-control file says so (swarm_sitl.companion_lie:
    the class lockstep's Attacker runs on its in-process companion), with what a hostile companion holds: its
    own keys and its radio. Frames in another agent's name go out on this companion's own mesh link (`air`, the
    companion_lie.LieAir its SCM's endpoint runs on: through its vehicle's radio to the hub in real time, to its
    peers under compose)."""
    if air is None:
        return None
    from pathlib import Path

    from companion.claims import ClaimSigner
    from swarm_sitl.companion_lie import CompanionLie, LieControl

    insiders: dict[int, MavEndpoint] = {}

    def insider(victim: int) -> MavEndpoint:
        ep = insiders.get(victim)
        if ep is None:
            ep = insiders[victim] = MavEndpoint(air.speak(), SwarmConfig.mesh_sysid(victim), cfg.mesh_compid,
                                                dialect=load_dialect(), key=swarm_key, link_id=100 + agent,
                                                clock=pacer.unix)
        return ep

    signer = None if identity is None else ClaimSigner(load_dialect(), identity)
    lie = CompanionLie(scm, len(cfg.agents), insider, lambda: signer, lambda v: scm.epoch, scm._position)
    return LieControl(Path(args.lie_control), agent, lie, on_event, warn=lambda line: print(line, file=sys.stderr))


def _lie_air(args: argparse.Namespace, link: Any) -> Any:
    """With --lie-control, the mesh link wrapped in a companion_lie.LieAir (it carries the lies in another's name
    too); else None."""
    if not args.lie_control:
        return None
    from swarm_sitl.companion_lie import LieAir

    return LieAir(link)


def run(args: argparse.Namespace) -> int:
    from swarm_sitl.scenario import load_scenario  # the launcher's scenario format, loaded only here

    agent = _agent_index(args.agent)
    sc = load_scenario(args.scenario)
    cfg = SwarmConfig.from_scenario(sc)
    if agent not in cfg.agents:
        raise LinkError(f"agent {args.agent} not in scenario {sc.name} ({len(cfg.agents)} agents)")
    swarm_key = _key(args, "swarm", agent, args.swarm_key)
    if swarm_key is None:
        raise LinkError("the mesh is signed: give --swarm-key FILE or --keys DIR")
    pacer = Pacer(cfg.rate_hz, speed=args.speed)
    link = _mesh_link(args)
    air = _lie_air(args, link)
    mesh = MavEndpoint(air if air is not None else link, SwarmConfig.mesh_sysid(agent), cfg.mesh_compid, dialect=load_dialect(),
                       key=swarm_key, clock=pacer.unix)
    fmu = None
    if args.fmu_link:
        fmu = MavEndpoint(open_link(args.fmu_link), cfg.ap_sysid(agent), cfg.mesh_compid,
                          key=_key(args, "link-scm", agent, args.key), clock=pacer.unix)
    smi = _smi_port(args, agent)
    events = open(args.events, "a") if args.events else None  # noqa: SIM115 - closed in finally

    def on_event(ev: dict[str, Any]) -> None:
        if events is not None:
            events.write(json.dumps(ev) + "\n")
            events.flush()  # a launcher tails this file live (dashboard) and a crash loses at most one event
        if not args.quiet and ev["event"] in PRINTED_EVENTS:
            print(json.dumps(ev), flush=True)

    identity, peer_ids, fmu_keys = _identity_keys(args, agent, len(cfg.agents))
    scm = SwarmCoordinator(agent, cfg, mesh, fmu, smi, on_event=on_event, rng=np.random.default_rng(sc.seed * 1000 + agent),
                           identity=identity, peer_ids=peer_ids, fmu_keys=fmu_keys, epoch_unix=pacer.start())
    if smi is None:
        print(f"companion {agent}: no --smi, health vector taken as NOMINAL", file=sys.stderr)
    if fmu is None:
        print(f"companion {agent}: no --fmu-link, coordination only (nothing is flown)", file=sys.stderr)
    sensor = _sensor(args, agent, cfg, scm, on_event)
    stop = {"flag": False}

    def on_signal(signum: int, frame: Any) -> None:
        stop["flag"] = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    lie = _lie_control(args, agent, cfg, scm, air, swarm_key, identity, pacer, on_event)
    try:
        view: tuple[int, int] | None = None
        while not stop["flag"] and pacer.now < args.duration:
            if lie is not None:
                lie.step(pacer.now)
            if sensor is not None:
                sensor.step(pacer.now)
            scm.step(pacer.now)
            if (scm.cleared_epoch, scm.digest) != view:
                # The lockstep world tracks this from outside; a process says it itself (summarize reads it).
                view = (scm.cleared_epoch, scm.digest)
                on_event({"t": round(pacer.now, 4), "agent": agent, "event": "assignment", "epoch": view[0],
                          "digest": f"{view[1]:x}"})
            pacer.wait()
    finally:
        if lie is not None:
            lie.close(pacer.now)  # a lie still running ends here: its attack_end says how many ticks it sent
        # The SMI frames this companion refused (a forged FMU_HEALTH: wrong CMAC) for summary.json.
        smi_sec = {} if smi is None else {"rejected_smi_auth": smi.ep.rejected_total,
                                          "rejected_by_reason": dict(smi.ep.rejected)}
        links = {"mesh": mesh.counters.as_dict(), "fmu": fmu.counters.as_dict() if fmu is not None else {}}
        print(json.dumps({"summary": scm.summary(), "overruns": pacer.overruns, "smi_security": smi_sec, "links": links,
                          "rejected_aead": getattr(mesh.link, "rejected_aead", 0),
                          "odcas": _odcas_report(scm, sensor)}), flush=True)
        if sensor is not None:
            sensor.close()
        mesh.close()
        if fmu is not None:
            fmu.close()
        if smi is not None:
            smi.close()
        if events is not None:
            events.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        return run(args)
    except (LinkError, ValueError, OSError, KeyMaterialError) as exc:
        print(f"companion: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
