"""`swarm-sitl node COMPONENT`: one component of one agent, as a container runs it (docker-compose.yml).

    swarm-sitl node sim_bridge  --agent I --scenario NAME --keys /run/secrets --api-url URL --gcs-url URL --smi URL
    swarm-sitl node fmu_gateway --agent I --scenario NAME --keys /run/secrets --smi URL
    swarm-sitl node companion   --agent I --scenario NAME --keys /run/secrets --mesh-bind HOST:PORT --smi URL
                                [--sensor-port P --sensor-host 0.0.0.0 --sensor-from gcs-relay:15491]
    swarm-sitl node world       --scenario NAME --runs /runs --gcs-listen 0.0.0.0:14550   (swarm_sitl.compose_world)
    swarm-sitl node agent       --agent I ... (all of the above)   the three as children (swarm mode, swarm_sitl.deploy)
                                [--no-isolate]    each child only its part's keys from --keys (sitl_core.custody), as
                                                  compose gives each container its own; as root each its own uid

The three containers of an agent share one network namespace (compose `network_mode: service:…`),
so the links inside an agent are loopback ports, the same layout as `swarm-sitl run` uses for agent I
(swarm_sitl.realtime.Ports); the mesh goes to the other agents' namespaces by service name
($SWARM_SITL_MESH_PEERS, set by compose). Everything else (home, wind, geofence, parameters) comes
from the scenario, so every container of a swarm flies the same mission. A container is where a user
opts in to traffic beyond loopback, so this command allows non-loopback link hosts.

With `--runs DIR` (the bind-mounted `./runs`) the node joins the run of the `world` node there
(swarm_sitl.compose_world): it waits for the world's session, writes its events, tlog (vehicle) and SMI
capture (FMU) into the run folder under the same names as `swarm-sitl run`, tees its output into
`logs/<A>.<vehicle|fmu|companion>.log` (a child of the stack's agent as root: into its own folders
`logs/<A.part>/`, with its barrier and exit record, and `control/<A.part>/`: realtime.part_folder),
starts its clock at the world's start barrier, ends at the
scenario's duration, and obeys the control file for the faults a process suffers (scm_crash,
scm_freeze, agent_loss). Agent X's nodes also play X's own `[[faults]]` through the one scenario
executor, on the run's clock (swarm_sitl.node_faults): the vehicle node every kind but the companion's
own attacks and lies (vehicle faults over its API link, the companion's signals through that control file),
the companion node scm_rogue_setpoint and companion_breakout (to the gateway's SCM port, with its own key)
and lying_companion / lying_position (the companion process tells them, switched by
<run>/control/<A.companion.lie>.<ns>: swarm_sitl.companion_lie).
Without `--runs` the component runs until stopped and nothing is kept.

Either way the vehicle's and the FMU's notable events (detections, enforcements and their causes, health
changes, supervisory actions applied or refused, FMU silence) are printed on stdout as JSON lines, so
`docker-compose logs` says why an agent changed mode; the companion prints its own.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import signal
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TextIO

from sitl_core.clock import START_FILE_ENV
from sitl_core.custody import Custody, Holder, part_files, seal
from sitl_core.keys import key_name
from swarm_proto.errors import UserError
from swarm_sitl.companion_lie import COMPANION_LIES
from swarm_sitl.realtime import PROBE, EventTail, Ports, _fence_arg, lie_control, part_folder
from swarm_sitl.scenario import Scenario, agent_id, load_scenario, vehicle_params

COMPONENTS = ("sim_bridge", "fmu_gateway", "companion")
# Component -> the name `swarm-sitl run` gives its process and event source (events/<A>.<source>.jsonl).
PROCESS = {"sim_bridge": "vehicle", "fmu_gateway": "fmu", "companion": "companion"}
SOURCE = {"sim_bridge": "vehicle", "fmu_gateway": "fmu", "companion": "scm"}
# What the vehicle and the FMU say on stdout (the companion prints its own events).
ECHOED = {"detection", "enforcement", "health_change", "supervisory_applied", "command_refused", "fmu_lost",
          "rejection", "filter"}
ECHO_PERIOD_S = 0.25
CONTROL_PERIOD_S = 0.05
FAULT_PERIOD_S = 0.02  # the vehicle node's executor of its agent's faults (swarm_sitl.node_faults)
CONTROL_FROM_ENV = "SWARM_SITL_CONTROL_FROM"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="swarm-sitl node", description=__doc__.splitlines()[0])
    p.add_argument("component", choices=COMPONENTS)
    p.add_argument("--agent", type=int, required=True, help="agent index I (0-based; MAVLink sysid I+1)")
    p.add_argument("--scenario", default="conops-motor-fault", help="built-in name or path")
    p.add_argument("--keys", default="/run/secrets", help="directory holding this agent's key files")
    p.add_argument("--smi", required=True, help="SMI bus URL (the entrypoint picks socketcan://vcan0 or udpmc://)")
    p.add_argument("--api-url", help="sim_bridge: MAVSDK/API link URL")
    p.add_argument("--gcs-url", help="sim_bridge: GCS link URL")
    p.add_argument("--mesh-bind", help="companion: HOST:PORT the mesh socket binds")
    p.add_argument("--sensor-port", type=int, help="companion: the port its proximity sensor's scans arrive on")
    p.add_argument("--sensor-host", help="companion: where --sensor-port binds (compose: 0.0.0.0)")
    p.add_argument("--sensor-from", help="companion: HOST:PORT of the sensor feed (compose: the world service's)")
    p.add_argument("--speed", type=float, default=1.0)
    p.add_argument("--runs", help="runs root shared with the world node (compose: the bind-mounted ./runs)")
    return p


def component_argv(component: str, sc: Scenario, i: int, keys: str, smi: str, a: argparse.Namespace) -> list[str]:
    """The argv of `python -m <component>` for agent i of scenario `sc` inside its container."""
    ports = Ports()
    k = {kind: os.path.join(keys, key_name(kind, i)) for kind in ("smi-core", "smi-scm", "link-scm", "link-ap", "fmu-sign")}
    speed = f"{a.speed:g}"
    if component == "sim_bridge":
        lat, lon, alt = sc.home_geo(i)
        w = sc.wind
        argv = ["--id", str(i), "--speed", speed, f"--home={lat:.7f},{lon:.7f},{alt:.2f}",
                "--seed", str(sc.seed * 1000 + i), f"--wind={w.n:g},{w.e:g},{w.gust:g}",
                "--fmu-link", f"udpin://127.0.0.1:{ports.fmu_ap(i)}", "--fmu-key", k["link-ap"],
                "--smi", smi, "--smi-key", k["smi-core"]]
        argv += [f"--fmu-hb-timeout={v:g}" for k, v in sc.params.fmu.items() if k == "FMU_HB_TIMEOUT"]  # as lockstep's
        argv += ["--api", a.api_url] if a.api_url else []
        argv += ["--gcs", a.gcs_url] if a.gcs_url else []
        return argv + [f"--param={k}={v:g}" for k, v in vehicle_params(sc, i).items()]
    if component == "fmu_gateway":
        g = sc.geofence
        argv = ["--agent", str(i), "--smi", smi, "--key", k["smi-core"], "--scm-key", k["smi-scm"],
                "--attest-key", k["fmu-sign"], "--scm-link", f"udpin://127.0.0.1:{ports.gw_scm(i)}",
                "--ap-link", f"udpout://127.0.0.1:{ports.fmu_ap(i)}", "--scm-link-key", k["link-scm"],
                "--ap-link-key", k["link-ap"],
                f"--fence-poly={_fence_arg(sc, i)}", f"--fence-alt={g.alt_min_m:g},{g.alt_max_m:g}", "--speed", speed]
        return argv + [f"--param={k}={v:g}" for k, v in sc.params.fmu.items()]
    argv = ["--agent", str(i), "--scenario", a.scenario, "--keys", keys, "--smi", smi,
            "--fmu-link", f"udpout://127.0.0.1:{ports.gw_scm(i)}", "--speed", speed]
    return argv + (["--mesh-bind", a.mesh_bind] if a.mesh_bind else []) + sensor_args(a)


def sensor_args(a: argparse.Namespace) -> list[str]:
    """The companion's proximity-sensor wire as given to its node (compose: from the world's feed)."""
    pairs = [(f"--sensor-{k}", getattr(a, f"sensor_{k}", None)) for k in ("port", "host", "from")]
    return [x for o, v in pairs if v is not None for x in (o, str(v))]


def run_files(component: str, run: Path, ident: str) -> list[str]:
    """The options that put a component's files into run folder `run` (the names `swarm-sitl run` uses)."""
    out = []
    if component == "sim_bridge":
        out += ["--tlog", str(run / f"agent_{ident}.tlog")]
    elif component == "fmu_gateway":
        out += ["--capture", str(run / f"smi_{ident}.log")]
    return out


def companion_lie_args(sc: Scenario, i: int, run: Path) -> list[str]:
    """--lie-control for agent i's companion when the scenario has it lie (its node switches it: node_faults).
    Its claims in another's name go out on its own mesh link, to its mesh peers (compose has no hub)."""
    if any(f.agent == i and f.kind in COMPANION_LIES for f in sc.faults):
        return ["--lie-control", str(lie_control(run, i))]
    return []


# ---------------------------------------------------------------------------- the node's own helpers
class Tee:
    """A text stream that writes to the container's stdout (docker logs) and to the run folder's log."""

    def __init__(self, *streams: TextIO) -> None:
        self.streams = streams

    def write(self, s: str) -> int:
        for st in self.streams:
            with contextlib.suppress(OSError, ValueError):
                st.write(s)
        return len(s)

    def flush(self) -> None:
        for st in self.streams:
            with contextlib.suppress(OSError, ValueError):
                st.flush()

    def isatty(self) -> bool:
        return False


def _every(period_s: float, stop: threading.Event, fn: Callable[[], None]) -> threading.Thread:
    def loop() -> None:
        while not stop.wait(period_s):
            fn()

    t = threading.Thread(target=loop, daemon=True)
    t.start()
    return t


def echo_events(path: Path, source: str, out: Callable[[str], None]) -> Callable[[], None]:
    """A reader of `path` that prints the ECHOED events appended since its last call."""
    tail = EventTail(path, source)

    def read() -> None:
        for e in tail.read():
            if e["event"] in ECHOED:
                out(json.dumps(e, separators=(",", ":"), default=str))

    return read


def end_at_scenario_end(start_file: Path, wall_s: float, ordered: set[int] | None = None) -> Callable[[], None]:
    """A check that sends this process SIGTERM when the shared clock reaches the scenario's end, as the
    launcher of `swarm-sitl run` stops its children then: a vehicle whose physics lags under load ends
    with the others, and its last line says how far it got. Signals it sends go into `ordered`."""
    end: dict[str, float] = {}

    def check() -> None:
        if "unix" not in end:
            try:
                end["unix"] = float(start_file.read_text(encoding="ascii")) + wall_s
            except (OSError, ValueError):
                return  # the world has not given the epoch yet
        if time.time() >= end["unix"] and not end.get("sent"):
            end["sent"] = 1.0
            if ordered is not None:
                ordered.add(signal.SIGTERM)
            os.kill(os.getpid(), signal.SIGTERM)

    return check


def control_from() -> set[int] | None:
    """$SWARM_SITL_CONTROL_FROM: the uids whose control files this node obeys (set by `node agent` for a child
    under its own uid); None: any (compose: every container is root)."""
    raw = os.environ.get(CONTROL_FROM_ENV)
    if raw is None:
        return None
    try:
        return {int(x) for x in raw.split(",") if x.strip()}
    except ValueError:
        return set()  # fail closed: a malformed list obeys nobody


def obey_control(path: Path, ordered: set[int] | None = None, owners: set[int] | None = None) -> Callable[[], None]:
    """A check of the world's control file: it names the signal this process is to suffer, SIGKILL or
    SIGSTOP for a fault, SIGTERM when the world ends the run (docker-compose down reached another node).
    `owners`: obey only a file one of these uids wrote (`node agent`'s children: the launcher's, and the
    companion also its vehicle node's), so another part's uid cannot stop this one. A file it cannot consume
    (a sticky directory: someone else's) is obeyed once."""
    done: set[tuple[int, int]] = set()

    def check() -> None:
        try:
            with path.open("rb") as f:
                st = os.fstat(f.fileno())
                name = f.read(64).decode("ascii").strip()
        except (OSError, UnicodeDecodeError):
            return
        if (st.st_ino, st.st_mtime_ns) in done or (owners is not None and st.st_uid not in owners):
            return
        sig = getattr(signal, name, None)
        if isinstance(sig, signal.Signals) and sig in (signal.SIGKILL, signal.SIGSTOP, signal.SIGTERM):
            done.add((st.st_ino, st.st_mtime_ns))
            with contextlib.suppress(OSError):
                path.unlink(missing_ok=True)
            why = "the world ends the run" if sig is signal.SIGTERM else "the scenario's fault"
            print(f"node: {name} by {why} (world control file)", flush=True)
            if ordered is not None:
                ordered.add(sig)
            os.kill(os.getpid(), sig)

    return check


class SignalWatch:
    """Which signals reached this process while a component ran (its own handlers hide them from us):
    Python writes each one's number to the wakeup fd whatever handler the component installed."""

    def __init__(self) -> None:
        self._r, w = os.pipe()
        os.set_blocking(self._r, False)
        os.set_blocking(w, False)
        self._w = w
        self._previous = signal.set_wakeup_fd(w)

    def received(self) -> set[int]:
        try:
            data = os.read(self._r, 4096)
        except BlockingIOError:
            data = b""
        return set(data)

    def close(self) -> None:
        signal.set_wakeup_fd(self._previous)
        os.close(self._r)
        os.close(self._w)


def request_stop(run_dir: Path, name: str) -> None:
    """control/stop: this node was stopped from outside (docker-compose down stops containers one after
    the other); the world then stops every other node at once, as `swarm-sitl run` stops its children."""
    folder = part_folder(run_dir, "control", name)
    tmp = folder / f".stop.{os.getpid()}.tmp"
    with contextlib.suppress(OSError):
        tmp.write_text(name, encoding="utf-8")
        os.replace(tmp, folder / "stop")


def _load(component: str) -> Callable[[list[str]], int | None]:
    if component == "sim_bridge":
        from sim_bridge.process import main as run
    elif component == "fmu_gateway":
        from fmu_gateway.__main__ import main as run
    else:
        from companion.__main__ import main as run
    return run


def agent_children(a: argparse.Namespace, keys: dict[str, str] | None = None) -> list[list[str]]:
    """`swarm-sitl node agent`: the argv of its three component nodes (each then is a `node COMPONENT`);
    `keys`: each one's own key directory by component (sitl_core.custody), else --keys for all."""
    base = ["--agent", str(a.agent), "--scenario", a.scenario, "--smi", a.smi, "--speed", f"{a.speed:g}"]
    base += ["--runs", a.runs] if a.runs else []
    extra = {"sim_bridge": [x for o, v in (("--api-url", a.api_url), ("--gcs-url", a.gcs_url)) if v for x in (o, v)],
             "fmu_gateway": [], "companion": (["--mesh-bind", a.mesh_bind] if a.mesh_bind else []) + sensor_args(a)}  # fmt: skip
    return [[sys.executable, "-m", "swarm_sitl", "node", c, *base, "--keys", (keys or {}).get(c, a.keys), *extra[c]]
            for c in COMPONENTS]


def agent_custody(a: argparse.Namespace, sc: Scenario, isolate: bool) -> Custody:
    """Each child's own key directory from the container's secrets (--keys), as compose gives each container
    its own; as root, each child's own uid (sitl_core.custody), else one uid, said on stdout."""
    n, ident = sc.agents.count, agent_id(a.agent)
    holders = [Holder(f"{ident}.{PROCESS[c]}", PROCESS[c], a.agent, part_files(PROCESS[c], a.agent, n)) for c in COMPONENTS]
    custody = Custody.open(a.keys, holders, isolate, avoid=Path(a.runs) if a.runs else None)
    if custody.mode == "uid":
        from companion.dialect import load_dialect

        load_dialect()  # generated by this root process if it must be: no child may write the sources
        why = custody.probe(Path("/"), [sys.executable, "-c", PROBE.format("/dev/null")])
        if why is not None:
            custody.demote(why)
    if custody.mode == "uid":
        uids = {n: d.uid for n, d in custody.dirs.items()}
        print(f"node agent: key custody: a uid per component {uids}, each with only its part's keys", flush=True)
    else:
        print(f"node agent: key custody: a directory per component, one uid ({custody.reason})", flush=True)
    return custody


def open_run_for_children(a: argparse.Namespace, custody: Custody) -> None:
    """uid mode with --runs: the children write the world's run folder under their own uids, each only its
    own files: their event files, tlog and capture pre-created for them, and each its own folders
    logs/<name>/ and control/<name>/ (part_folder: its log, start barrier and exit record; its stop
    request, the vehicle its companion's signals, the companion its lies); the rest of the folder no part
    may write (sealed); the key_custody event in the agent's world events."""
    from swarm_sitl.compose_world import join_run
    from swarm_sitl.runfolder import EventLog

    ident = agent_id(a.agent)
    run = join_run(Path(a.runs), f"{ident}.agent")
    for sub in ("logs", "control"):
        (run / sub).mkdir(exist_ok=True)
    seal(run)
    for name, d in custody.dirs.items():
        for sub in ("logs", "control"):
            (run / sub / name).mkdir(mode=0o755, exist_ok=True)
            os.chown(run / sub / name, d.uid if d.uid is not None else -1, d.gid if d.gid is not None else -1,
                     follow_symlinks=False)
    files = {"vehicle": [f"events/{ident}.vehicle.jsonl", f"events/{ident}.world.jsonl", f"agent_{ident}.tlog"],
             "fmu": [f"events/{ident}.fmu.jsonl", f"smi_{ident}.log"],
             "companion": [f"events/{ident}.scm.jsonl", f"events/{ident}-scm.world.jsonl"]}
    for part, names in files.items():
        for rel in names:
            custody.give(run / rel, f"{ident}.{part}")
    log = EventLog(run / "events" / f"{ident}.world.jsonl")
    log.emit(0.0, a.agent, "key_custody", source="world", **custody.record())
    log.close()


def child_env(custody: Custody, name: str, ident: str) -> dict[str, str]:
    d = custody.dirs[name]
    env = {"HOME": str(d.path), "PYTHONSAFEPATH": "1"}
    if d.uid is not None:  # the launcher's control files; the companion's also its vehicle node's (node_faults)
        owners = [os.getuid()] + ([custody.dirs[f"{ident}.vehicle"].uid or 0] if name.endswith(".companion") else [])
        env[CONTROL_FROM_ENV] = ",".join(str(u) for u in owners)
    return env


def agent_main(argv: list[str]) -> int:
    """One container per agent (docker swarm mode, swarm_sitl.deploy): the three components as children,
    each with only its own keys (and as root its own uid), their output on this process's stdout, stopped
    together by their pids on SIGTERM."""
    from swarm_sitl.supervisor import ProcSpec, Supervisor

    p = _parser()
    p.prog = "swarm-sitl node agent"
    p.add_argument("--no-isolate", action="store_true", help="as root, every child under this process's uid")
    a = p.parse_args(["sim_bridge", *argv])
    sc = load_scenario(a.scenario)
    if not 0 <= a.agent < sc.agents.count:
        raise UserError(f"--agent {a.agent}: scenario {sc.name} has agents 0..{sc.agents.count - 1}")
    sup = Supervisor()
    stop = {"flag": False}

    def on_signal(signum: int, frame: Any) -> None:
        stop["flag"] = True

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, on_signal)
    ident = agent_id(a.agent)
    with agent_custody(a, sc, not a.no_isolate) as custody:
        if custody.mode == "uid" and a.runs:
            open_run_for_children(a, custody)
        keys = {c: str(custody.dirs[f"{ident}.{PROCESS[c]}"].keys) for c in COMPONENTS}
        for c, child in zip(COMPONENTS, agent_children(a, keys), strict=True):
            name = f"{ident}.{PROCESS[c]}"
            d = custody.dirs[name]
            sup.start(ProcSpec(name, child, Path("/dev/stdout"), env=child_env(custody, name, ident), user=d.uid,
                               group=d.gid))
        try:
            while not stop["flag"] and any(proc.exit_code is None for proc in sup.procs.values()):
                sup.poll()
                time.sleep(0.5)
        finally:
            sup.stop_all(timeout_s=10.0)
    codes = [proc.exit_code or 0 for proc in sup.procs.values()]
    return max(codes, default=0) if not stop["flag"] else 0


def node_main(argv: Sequence[str]) -> int:
    argv = list(argv)
    if argv[:1] == ["world"]:
        from swarm_sitl.compose_world import world_main

        return world_main(argv[1:])
    if argv[:1] == ["agent"]:
        return agent_main(argv[1:])
    a = _parser().parse_args(argv)
    sc = load_scenario(a.scenario)
    if not 0 <= a.agent < sc.agents.count:
        raise UserError(f"--agent {a.agent}: scenario {sc.name} has agents 0..{sc.agents.count - 1}")
    os.environ.setdefault("SWARM_SITL_ALLOW_REMOTE", "1")
    args = component_argv(a.component, sc, a.agent, a.keys, a.smi, a)
    ident = agent_id(a.agent)
    name = f"{ident}.{PROCESS[a.component]}"
    run_dir: Path | None = None
    if a.runs:
        from swarm_sitl.compose_world import join_run

        run_dir = join_run(Path(a.runs), name)
        events = run_dir / "events" / f"{ident}.{SOURCE[a.component]}.jsonl"
        # The end comes from the shared clock (end_at_scenario_end); --duration only bounds a node whose
        # world is gone, as `swarm-sitl run` bounds its children.
        args += run_files(a.component, run_dir, ident) + ["--duration", f"{sc.duration_s + 30.0:g}"]
    else:
        fd, tmp = tempfile.mkstemp(prefix=f"{name}.", suffix=".jsonl")
        os.close(fd)
        events = Path(tmp)
    args += ["--events", str(events)]
    if run_dir is not None and a.component == "companion":
        args += companion_lie_args(sc, a.agent, run_dir)
    faults: Any = None  # this agent's [[faults]] this node plays, on the run's clock (swarm_sitl.node_faults)
    if run_dir is not None and a.component in ("sim_bridge", "companion"):
        from swarm_sitl.node_faults import CompanionNodeFaults, VehicleNodeFaults

        start = part_folder(run_dir, "logs", name) / f"start.{name}"
        if a.component == "sim_bridge" and VehicleNodeFaults.wanted(sc, a.agent):
            faults = VehicleNodeFaults(sc, a.agent, run_dir, start, a.speed, a.api_url)
        elif a.component == "companion" and CompanionNodeFaults.wanted(sc, a.agent):
            faults = CompanionNodeFaults(sc, a.agent, run_dir, start, a.speed, a.keys)
    return _run_component(a.component, args, name, events, run_dir, sc.duration_s / a.speed, faults)


def _run_component(component: str, args: list[str], name: str, events: Path, run_dir: Path | None,
                   wall_s: float, faults: Any = None) -> int:  # fmt: skip
    stop = threading.Event()
    real_out, real_err = sys.stdout, sys.stderr
    log: TextIO | None = None
    ordered: set[int] = set()  # signals this node sent itself (the end, the world's control file)
    watch = SignalWatch() if run_dir is not None else None
    if run_dir is not None:
        logs = part_folder(run_dir, "logs", name)
        log = open(logs / f"{name}.log", "a", encoding="utf-8", buffering=1)  # noqa: SIM115
        sys.stdout, sys.stderr = Tee(real_out, log), Tee(real_err, log)
        start_file = logs / f"start.{name}"
        os.environ[START_FILE_ENV] = str(start_file)
        controls = [obey_control(path, ordered, control_from()) for path in control_files(run_dir, name)]
        end = end_at_scenario_end(start_file, wall_s, ordered)

        def checks() -> None:
            for control in controls:
                control()
            end()

        _every(CONTROL_PERIOD_S, stop, checks)
        if faults is not None:
            _every(FAULT_PERIOD_S, stop, faults.step)
    echo = echo_events(events, SOURCE[component], lambda line: print(line, flush=True))
    if component != "companion":
        _every(ECHO_PERIOD_S, stop, echo)
    code: int | None = None
    try:
        code = int(_load(component)(args) or 0)
        return code
    finally:
        stop.set()
        if faults is not None:
            faults.close()
        if watch is not None and run_dir is not None:
            if signal.SIGTERM in watch.received() - ordered:
                request_stop(run_dir, name)  # first, before anything slower: the others stop now too
            watch.close()
        if component != "companion":
            echo()  # what the last period did not print
        if run_dir is not None:
            _write_exit(run_dir, name, code)
        sys.stdout, sys.stderr = real_out, real_err
        if log is not None:
            log.close()
        if run_dir is None:
            events.unlink(missing_ok=True)


def control_files(run_dir: Path, name: str) -> list[Path]:
    """The control files process `name` obeys: the world's (in its own control folder, or control/ itself),
    and a companion also the one its vehicle node writes for its agent's faults (in the vehicle's folder)."""
    out = [part_folder(run_dir, "control", name) / name]
    if name.endswith(".companion"):
        vehicle = name.removesuffix(".companion") + ".vehicle"
        out.append(part_folder(run_dir, "control", vehicle) / name)
    return list(dict.fromkeys(out))


def _write_exit(run_dir: Path, name: str, code: int | None) -> None:
    """logs/<name>.exit.json (or logs/<name>/ in the stack, part_folder): how the process ended, for the
    world's processes.json."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    rec: dict[str, Any] = {"process": name, "pid": os.getpid(), "host": socket.gethostname(), "exit_code": code,
                           "cpu_s": round(me.ru_utime + me.ru_stime, 2)}
    logs = part_folder(run_dir, "logs", name)
    tmp = logs / f".{name}.exit.json.tmp"
    with contextlib.suppress(OSError):
        tmp.write_text(json.dumps(rec), encoding="utf-8")
        os.replace(tmp, logs / f"{name}.exit.json")
