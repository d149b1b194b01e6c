"""The `world` of a run whose components are not this process's children: containers (docker-compose,
swarm mode) or processes in other network namespaces. `swarm-sitl node world` (the `gcs-relay` service).

It is `swarm-sitl run`'s launcher (swarm_sitl.realtime.RealtimeRun) without the supervisor and without
the faults: the same GCS relay (swarm_sitl.gcs_relay, here bound on every interface, a port per vehicle,
listening for the ground stations on 14550), the same ground truth, trajectory, coverage, event merge,
summary.json and report.html. The scenario's faults are not fired from here: each agent's own nodes
play its faults through the same executor on the run's clock (swarm_sitl.node_faults: the vehicle node
all but the companion's own attacks, the companion node those) and write their world events to
`<run>/events/<A>.world.jsonl` and `<A>-scm.world.jsonl`, which this world reads (a silenced companion is
not waited for) and merges. What differs is how it meets the components, through the runs root they share
(compose: `./runs` bind-mounted at /runs):

    <runs>/.swarm-sitl-session.json   the live world's run folder name; its mtime is refreshed every
                                      second, so a node never joins the session a killed world left
    <run>/logs/start.<A.vehicle>      the start barrier of each process (sitl_core.clock.Pacer touches
                                      `<file>.ready.<pid>`; the world writes one epoch into every file
                                      once all are ready), so all clocks share simulated time 0
    <run>/control/<A.companion>       a signal the process is to suffer (scm_crash, agent_loss: SIGKILL;
                                      scm_freeze: SIGSTOP, written by A's vehicle node; SIGTERM: the world
                                      ends the run), which the node reads and sends itself
    <run>/control/<A.companion.lie>.<ns>  a lie the companion process is to tell (lying_companion,
                                      lying_position, written by A's companion node; swarm_sitl.companion_lie)
    <run>/control/stop                a node stopped from outside (down) asks the world to stop the rest
    <run>/logs/<A.vehicle>.log|.exit.json   each node's output and how it ended

When the scenario flies the reactive OD&CAS layer, the world also plays every agent's proximity sensor
(swarm_sitl.sensor_feed, as the launcher of `swarm-sitl run`) on the vehicles' telemetry it relays, and
sends each scan to `--sensor-to`'s HOST:PORT of that agent (compose: its sim service, whose namespace the
companion shares, swarm_sitl.compose.sensor_targets), from its fixed feed port (Ports.feed) on
`--bind-host`, the one source the companions take scans from. Each name is resolved once, after the start
barrier; one that does not resolve leaves that agent without scans (said).

The world ends at the scenario's duration (the nodes end there too, on the shared clock), when a node
was stopped from outside (`docker-compose down` stops the containers one after another, the world
last: it then stops all the other nodes at once), or on its own SIGTERM; it waits for the nodes' exit
lines, writes the folder and hands every file to the owner of the runs root, so the host user who
made `./runs` can read and delete what root in the containers wrote.

Not under compose: the mesh attacks of swarm_sitl.rt_attacks (they need the mesh hub's tap) and
mesh_loss (no hub): the node logs each as a fault_injection with via "none" and the reason;
radio_loss is injected into the vehicle but not into a mesh. The companion's own lies (lying_companion,
lying_position) are told by the agent's companion process itself, switched by its companion node through
<run>/control/<A.companion.lie>.<ns> (one file per lie: swarm_sitl.companion_lie), the claims in another agent's name sent to its
mesh peers.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import socket
import stat
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sitl_core.links import host_port_arg
from swarm_proto.errors import UserError
from swarm_sitl.executor import ScenarioExecutor
from swarm_sitl.gcs_relay import GcsRelay
from swarm_sitl.realtime import (
    EventTail,
    RealtimeRun,
    finish,
    launcher_record,
    log_figures,
    part_folder,
    ports_from_env,
    read_part_file,
)
from swarm_sitl.runfolder import RunFolder
from swarm_sitl.scenario import Scenario, agent_id, load_scenario
from swarm_sitl.sensor_feed import SensorFeed

SESSION = ".swarm-sitl-session.json"
SESSION_FRESH_S = 5.0  # a session file not refreshed for this long belongs to a world that is gone
SESSION_REFRESH_S = 1.0
SESSION_WAIT_S = 180.0  # how long a node waits for a world (the image may still be starting on a busy host)
READY_TIMEOUT_S = 150.0  # how long the world waits at the start barrier for every process
EXIT_WAIT_S = 30.0  # how long the world waits for the nodes' exit lines after the end
PROCESSES = ("vehicle", "fmu", "companion")
GCS_LISTEN = "0.0.0.0:14550"


class WorldError(UserError):
    """The world and a node could not meet; the message says where each looked."""


def _addr(s: str) -> tuple[str, int]:
    host, _, port = s.rpartition(":")
    return host.strip("[]") or "0.0.0.0", int(port)


def _targets(text: str) -> list[tuple[str, int]]:
    return [host_port_arg(x) for x in text.split(",") if x.strip()]


def _atomic_write(path: Path, text: str) -> None:
    """Whole or not at all, 0644; the temporary file made new (O_EXCL), never opened through a link a part
    put in its own folder (the stack: logs/<name>/, swarm_sitl.realtime.part_folder)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            os.fchmod(f.fileno(), 0o644)
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


# ---------------------------------------------------------------------------- the node's side
def join_run(runs: Path, name: str, timeout_s: float = SESSION_WAIT_S) -> Path:
    """The run folder of the live world under `runs` (waits for it at most `timeout_s`)."""
    session = runs / SESSION
    deadline = time.monotonic() + timeout_s
    said = False
    while time.monotonic() < deadline:
        try:
            fresh = time.time() - session.stat().st_mtime <= SESSION_FRESH_S
            run = runs / str(json.loads(session.read_text(encoding="utf-8"))["run"])
        except (OSError, ValueError, KeyError, TypeError):
            fresh, run = False, runs
        if fresh and run.is_dir():
            print(f"node {name}: joined run {run}", flush=True)
            return run
        if not said:
            print(f"node {name}: waiting for the world's session {session}", flush=True)
            said = True
        time.sleep(0.2)
    raise WorldError(f"no live world under {runs} after {timeout_s:g} s ({session} missing or not refreshed "
                     f"within {SESSION_FRESH_S:g} s): start the world (compose service gcs-relay) with --runs on "
                     "the same directory")


# ---------------------------------------------------------------------------- the world
class ComposeWorld(RealtimeRun):
    """RealtimeRun whose processes run elsewhere and meet it through the runs root (module docstring)."""

    def __init__(self, sc: Scenario, folder: RunFolder, runs: Path, listen: tuple[str, int],
                 bind_host: str = "0.0.0.0", speed: float = 1.0, sensor_to: Sequence[tuple[str, int]] = ()) -> None:
        self.listen, self.bind_host = listen, bind_host  # read by _make_relay, inside RealtimeRun.__init__
        self.sensor_to = list(sensor_to)  # agent i's companion's sensor port, by index (--sensor-to)
        # $SWARM_SITL_PORT_OFFSET as for `swarm-sitl run` (tests beside a live swarm); compose sets none.
        super().__init__(sc, folder, keys=Path("/nonexistent-keys"), ports=ports_from_env(), speed=speed)
        # The nodes play their own agents' faults (swarm_sitl.node_faults) and enable failure injection.
        self.executor = ScenarioExecutor((), self)
        self.failure_enable_tries = 0
        self.tails += [EventTail(folder.path / "events" / f"{agent_id(i)}.world.jsonl", "world") for i in range(self.n)]
        self.session = runs / SESSION
        self.names = [f"{agent_id(i)}.{p}" for i in range(self.n) for p in PROCESSES]
        (folder.path / "control").mkdir(exist_ok=True)
        self._refreshed = 0.0
        self.end_reason = "running"

    def _make_relay(self) -> GcsRelay:
        return GcsRelay([self.ports.relay(i) for i in range(self.n)], None, on_attitude=self._attitude,
                        bind_host=self.bind_host, listen=self.listen)

    # ------------------------------------------------------------------ session and barrier
    def publish(self) -> None:
        _atomic_write(self.session, json.dumps({"run": self.folder.path.name, "scenario": self.sc.name,
                                                "world_pid": os.getpid(), "started_unix": round(time.time(), 3)}))
        self._refreshed = time.monotonic()

    def refresh(self) -> None:
        if time.monotonic() - self._refreshed >= SESSION_REFRESH_S:
            try:
                os.utime(self.session)
            except OSError:
                self.publish()  # someone removed it: say again where the run is
            self._refreshed = time.monotonic()

    def end_session(self) -> None:
        try:
            if json.loads(self.session.read_text(encoding="utf-8")).get("world_pid") == os.getpid():
                self.session.unlink()
        except (OSError, ValueError):
            pass

    def _logs(self, name: str) -> Path:
        return part_folder(self.folder.path, "logs", name)

    def _arrived(self, name: str) -> bool:
        """Ready at the barrier, or already ended (it will not come)."""
        logs = self._logs(name)
        return any(logs.glob(f"start.{name}.ready.*")) or (logs / f"{name}.exit.json").exists()

    def start(self) -> None:
        """Publish the session, wait until every process is at the barrier, then give them one epoch."""
        self.publish()
        t0 = time.monotonic()
        deadline = t0 + READY_TIMEOUT_S
        waiting = list(self.names)
        while waiting and time.monotonic() < deadline and not self.stop_requested:
            self.relay.poll(0.05)
            self.refresh()
            waiting = [n for n in waiting if not self._arrived(n)]
        if waiting:
            self.log(f"start barrier: {', '.join(waiting)} not ready after {time.monotonic() - t0:.0f} s; starting without")
        self.epoch_unix = time.time() + 0.2
        for n in self.names:
            _atomic_write(self._logs(n) / f"start.{n}", f"{self.epoch_unix:.6f}")
        self.started = True
        self.log(f"{len(self.names) - len(waiting)} of {len(self.names)} processes ready in "
                 f"{time.monotonic() - t0:.1f} s; simulated time 0 now (run folder {self.folder.path})")
        if self.sc.odcas.reactive:
            self.feed = self._sensor_feed()

    def _sensor_feed(self) -> SensorFeed | None:
        """The proximity sensors of every agent whose companion's address resolves (by address: no lookup
        per scan); an agent without one gets no scan, and says so (its companion: odcas_sensor events)."""
        targets: dict[int, tuple[str, int]] = {}
        for i in range(self.n):
            if i >= len(self.sensor_to):
                self.log(f"proximity sensor of {agent_id(i)}: no --sensor-to, its companion gets no scans")
                continue
            host, port = self.sensor_to[i]
            try:
                targets[i] = (socket.gethostbyname(host), port)
            except OSError as exc:
                self.log(f"proximity sensor of {agent_id(i)}: {host} does not resolve ({exc}), its companion gets no scans")
        if not targets:
            return None
        feed = SensorFeed(self.sc, targets, self.ports.feed, self.bind_host)
        self.log("proximity sensors: " + ", ".join(f"{agent_id(i)} -> {h}:{p}" for i, (h, p) in targets.items())
                 + f" from port {self.ports.feed}")
        return feed

    def _housekeeping(self, now: float) -> None:
        super()._housekeeping(now)
        self.refresh()
        self._stop_all_if_asked()

    def _stop_all_if_asked(self) -> None:
        """A node stopped from outside (down stops containers one after another): stop every other node
        now, through its control file, rather than let the FMUs outlive their companions (an SCM-lost
        HOLD) and the vehicles their FMUs (a LAND) while compose works through the list."""
        control = self.folder.path / "control"
        if self.stop_requested:
            return
        asked = [n for n in self.names if (control / n).is_dir() and (control / n / "stop").exists()]
        if asked:  # in its own folder (the stack, part_folder): who asked is the folder's, not what it says
            who = ", ".join(asked)
        elif (control / "stop").exists():
            who = (control / "stop").read_text(encoding="utf-8", errors="replace").strip()
        else:
            return
        for n in self.names:
            if n not in self.killed and not (self._logs(n) / f"{n}.exit.json").exists():
                _atomic_write(part_folder(self.folder.path, "control", n) / n, "SIGTERM")
        self.end_reason = f"SIGTERM to {who} (docker-compose down or stop)"
        self.stop_requested = True

    def wait_for_exits(self, timeout_s: float = EXIT_WAIT_S) -> list[str]:
        """Until every process not stopped by a fault has written its exit line; those still missing."""
        deadline = time.monotonic() + timeout_s
        missing = [n for n in self.names if n not in self.killed]
        while missing and time.monotonic() < deadline:
            self.relay.poll(0.1)
            self.refresh()
            missing = [n for n in missing if not (self._logs(n) / f"{n}.exit.json").exists()]
        return missing

    def _remember(self, e: dict[str, Any]) -> None:
        if e["event"] == "fault_injection" and isinstance(e.get("process"), str):
            self.killed.add(e["process"])  # a node silenced its agent's companion: not an unexpected exit
        super()._remember(e)

    # ------------------------------------------------------------------ outputs
    def process_logs(self) -> dict[str, Path]:
        return {n: self._logs(n) / f"{n}.log" for n in self.names}

    def process_report(self, wall_s: float) -> list[dict[str, Any]]:
        out = []
        for n in self.names:
            try:
                ended = json.loads(read_part_file(self._logs(n) / f"{n}.exit.json"))
            except (OSError, ValueError):
                ended = {"exit_code": None}
            cpu = float(ended.get("cpu_s") or 0.0)
            out.append({"process": n, "pid": ended.get("pid"), "host": ended.get("host"), "exit_code": ended.get("exit_code"),
                        "killed_by_fault": n in self.killed, "cpu_s": round(cpu, 2),
                        "cpu_pct": round(100 * cpu / max(wall_s, 1e-9), 1), **log_figures(self._logs(n) / f"{n}.log")})  # fmt: skip
        return [*out, launcher_record(wall_s, "world")]


def hand_over(path: Path, uid: int, gid: int) -> int:
    """Give every file under `path` to uid:gid and make it readable by all (root in a container writes the
    host's bind mount); returns how many entries changed owner. Does nothing unless running as root.

    The folders under `path` include parts' own (logs/<name>/, control/<name>/), where a hostile part can
    plant a symbolic link, or swap a file or folder for one while this runs, to have root chown its target:
    so the walk holds each folder open (os.fwalk, which never follows a link) and every entry is changed
    through a descriptor opened relative to it with O_NOFOLLOW. A link is never followed, never changed."""
    if os.geteuid() != 0:
        return 0
    changed = 0
    flags = os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_NOCTTY | getattr(os, "O_CLOEXEC", 0)
    for _root, dirs, files, dir_fd in os.fwalk(path, follow_symlinks=False):
        for name in [".", *dirs, *files]:
            try:
                fd = os.open(name, flags, dir_fd=dir_fd)
            except OSError:  # ELOOP: a link; or gone since the listing
                continue
            try:
                st = os.fstat(fd)
                if not (stat.S_ISREG(st.st_mode) or stat.S_ISDIR(st.st_mode)):
                    continue  # a fifo or a socket a part left: not the record's
                os.fchmod(fd, stat.S_IMODE(st.st_mode) | (0o755 if stat.S_ISDIR(st.st_mode) else 0o644))
                if (st.st_uid, st.st_gid) != (uid, gid):
                    os.fchown(fd, uid, gid)
                    changed += 1
            finally:
                os.close(fd)
    return changed


# ---------------------------------------------------------------------------- the command
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="swarm-sitl node world", description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="conops-motor-fault", help="built-in name or path (the same as the nodes')")
    p.add_argument("--runs", required=True, help="runs root shared with the nodes; the run folder is made here")
    p.add_argument("--gcs-listen", default=GCS_LISTEN, help=f"HOST:PORT the ground stations send to (default {GCS_LISTEN})")
    p.add_argument("--bind-host", default="0.0.0.0", help="where the vehicles' GCS links land (ports 15500+10i)")
    p.add_argument("--sensor-to", type=_targets, default=[], metavar="HOST:PORT,...",
                   help="agent i's companion's proximity-sensor port, by index (the reactive OD&CAS layer)")
    p.add_argument("--speed", type=float, default=1.0)
    p.add_argument("--no-report", action="store_true", help="skip report.html")
    return p


def world_main(argv: list[str]) -> int:
    a = _parser().parse_args(argv)
    sc = load_scenario(a.scenario)
    try:
        ports_from_env()  # a refused $SWARM_SITL_PORT_OFFSET: one line, before any run folder is made
    except ValueError as exc:
        raise WorldError(str(exc)) from None
    runs = Path(a.runs)
    runs.mkdir(parents=True, exist_ok=True)
    owner = runs.stat()
    folder = RunFolder.create(None, sc.name, root=runs)
    folder.save_scenario(sc)
    world = ComposeWorld(sc, folder, runs, _addr(a.gcs_listen), a.bind_host, a.speed, a.sensor_to)
    world.echo = True

    def on_signal(signum: int, frame: Any) -> None:
        if not world.stop_requested:  # else a node's stop came first and is the reason
            world.end_reason = f"{signal.Signals(signum).name} (docker-compose down or stop)"
        world.stop_requested = True

    # Kept to the very end: down's SIGTERM may come while the world is still drawing the report.
    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    wall = 0.0
    try:
        try:
            world.start()
            print(f"world: {sc.name}, {world.n} agents, {sc.duration_s:g} s; GCS on UDP {a.gcs_listen}; "
                  f"run folder {folder.path}", flush=True)
            wall = world.run(sc.duration_s)
            if not world.stop_requested:
                world.end_reason = "duration reached"
            missing = world.wait_for_exits() if world.started else []
            if missing:
                world.log(f"no exit line from {', '.join(missing)} after {EXIT_WAIT_S:g} s")
            world._emit(None, "run_end", reason=world.end_reason)
        finally:
            world.end_session()
            world.stop()
        reason = world.end_reason if world.stop_requested else None  # summary.json "complete": false, why
        summary = finish(world, wall if world.started else 0.0, report=False, reason=reason)
        hand_over(folder.path, owner.st_uid, owner.st_gid)  # before the slow part, in case it is cut short
        if not a.no_report:
            _report(folder)
    finally:
        n = hand_over(folder.path, owner.st_uid, owner.st_gid)
        print(f"world: run folder {folder.path} handed to uid {owner.st_uid} ({n} entries)", flush=True)
        for s, h in previous.items():
            signal.signal(s, h)
    for f in summary["faults"]:
        print(f"world: fault {f['kind']} on {agent_id(f['agent'])} at {f['onset_s']:.2f} s: detected "
              f"{f['detected_s']}, enforced {f['enforced_s']}, reallocated {f['reallocated_s']}, "
              f"contained {f['contained']}", flush=True)
    print(f"world: {world.end_reason}; summary {folder.summary}", flush=True)
    return 0


def _report(folder: RunFolder) -> None:
    try:
        from swarm_sitl.report import write_report
    except ImportError as exc:  # an image built without matplotlib (SKIP_PACKAGES)
        print(f"world: no report.html ({exc}); `python -m swarm_sitl.report DIR` makes it on the host", flush=True)
        return
    write_report(folder.path)


if __name__ == "__main__":
    sys.exit(world_main(sys.argv[1:]))
