"""`swarm-sitl sim`: one lockstep run of a scenario, start to run folder.

`run_lockstep(scenario, out=None, keys_dir="keys")` is the programmatic form used by tests,
benchmarks and campaigns; `sim_main(args)` is the CLI around it.

Every run that made a folder leaves a valid summary.json there: `"complete": true` when it reached its
end; `"complete": false` with the reason when it was stopped (`stop()` said so: SIGINT/SIGTERM through
`StopSignals`), could not write (`RunAborted`, one line: a full disk, `ulimit -f`) or crashed (the
exception goes on, with its traceback). A stop is taken between ticks, at a simulated-second boundary,
so every file is closed whole (tlogs end on a frame); a second signal stops at once. Streaming files
(tlogs, SMI captures, trajectory, coverage) are flushed every simulated second.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import TracebackType
from typing import Any

from sitl_core import keys as keyfiles
from swarm_proto.errors import SwarmError, UserError
from swarm_sitl.executor import AgentEnd, assemble_summary
from swarm_sitl.runfolder import RunFolder, incomplete_summary, write_summary
from swarm_sitl.scenario import Scenario, load_scenario, with_agents, with_overrides


class RunAborted(UserError):
    """A run that could not go on (a write error); one line. Its folder keeps an incomplete summary."""


class _Stopped(SwarmError):
    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class StopSignals:
    """SIGINT and SIGTERM as a stop request (`stop()` returns the reason, else None) while in a `with`.
    A second signal raises KeyboardInterrupt at once. Outside the main thread it installs nothing."""

    def __init__(self) -> None:
        self.reason: str | None = None
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    def __call__(self) -> str | None:
        return self.reason

    def _on_signal(self, signum: int, frame: object) -> None:
        if self.reason is not None:
            raise KeyboardInterrupt
        self.signum = signum
        self.reason = f"interrupted by {signal.Signals(signum).name}"

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                self._previous[s] = signal.signal(s, self._on_signal)
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        for s, h in self._previous.items():
            signal.signal(s, h)
        self._previous.clear()

    @property
    def exit_code(self) -> int:
        """128 + the signal number, as a shell reports a process a signal ended (130 for SIGINT)."""
        return 128 + (self.signum or signal.SIGINT)


def scenario_from_args(a: argparse.Namespace) -> Scenario:
    """The scenario and the CLI's overrides, through the scenario's own checks (the file's limits)."""
    sc = load_scenario(a.scenario)
    if getattr(a, "agents", None) is not None:
        sc = with_agents(sc, a.agents)
    sc = with_overrides(sc, seed=getattr(a, "seed", None), duration_s=getattr(a, "duration", None))
    for note in sc.notes:
        print(f"note: {note}", file=sys.stderr)
    return sc


def key_loader(keys_dir: str | Path, agents: int) -> Callable[[str, int | None], bytes]:
    """Keys from `keys_dir`, generating missing ones there first (0600, never in the repo). Every key of
    the run is read now, so a bad key file is refused (KeyMaterialError) before a run folder exists."""
    keyfiles.generate_keys(keys_dir, agents)
    loaded: dict[tuple[str, int | None], bytes] = {}
    for name, kind in keyfiles.KINDS.items():
        for agent in (range(agents) if kind.per_agent else (None,)):
            loaded[(name, agent)] = keyfiles.load(keys_dir, name, agent)

    def get(kind: str, agent: int | None) -> bytes:
        key = loaded.get((kind, agent))
        return key if key is not None else keyfiles.load(keys_dir, kind, agent)

    return get


def run_lockstep(scenario: Scenario, out: str | Path | None = None, keys_dir: str | Path = "keys",
                 progress: Callable[[float], None] | None = None, report: bool = True,
                 capture: bool = True, stop: Callable[[], str | None] | None = None,
                 workers: int = 1, until: Callable[[float, Any], bool] | None = None) -> dict[str, Any]:
    """Fly `scenario` in lockstep; write the run folder; return summary.json's content (+ "_folder").

    `workers`: processes the agents step in (1: this one; the result is the same for any number).

    `stop()` is asked every simulated second: a reason ends the run there, with `"complete": false`;
    `until(now, snaps)` too (`World.run`): True ends it there, complete (an end condition on simulated state).
    A write error raises RunAborted after the incomplete summary is written; any other exception is
    raised as it is, after the same."""
    from swarm_sitl.world import World

    keys = key_loader(keys_dir, scenario.agents.count)  # before the folder: a bad key leaves nothing behind
    folder = RunFolder.create(out, scenario.name)
    world: Any = None
    wall0 = time.perf_counter()
    wall = 0.0
    reason: str | None = None
    pending: BaseException | None = None

    def check_stop() -> None:
        why = stop() if stop is not None else None
        if why:
            raise _Stopped(why)

    def each_second(t: float) -> None:
        if progress is not None:
            progress(t)
        _flush(world)
        check_stop()

    try:
        world = World(scenario, folder, keys, capture=capture, workers=workers)
        check_stop()
        wall = world.run(progress=each_second, until=until)
    except _Stopped as e:
        reason = e.reason
    except KeyboardInterrupt as e:
        reason, pending = "interrupted (a second signal)", e
    except OSError as e:
        reason = f"write error: {_oserror(e)}"
        pending = RunAborted(f"{folder.path}: {reason}")
    except Exception as e:
        reason, pending = f"stopped by {type(e).__name__}: {e}", e
    if reason is not None:
        wall = time.perf_counter() - wall0
    summary: dict[str, Any] | None = None
    if world is not None:
        try:
            summary = build_summary(world, wall, complete=reason is None, reason=reason)
        except Exception as e:  # noqa: BLE001 - a summary there must be; an empty one if this one fails
            reason = reason or f"summary failed: {type(e).__name__}: {e}"
            pending = pending or e
        close_error = close_world(world)
        if close_error is not None and reason is None:
            reason = f"write error: {_oserror(close_error)}"
            pending = RunAborted(f"{folder.path}: {reason}")
    if summary is not None and reason is not None:
        summary.update(complete=False, reason=reason)
    if summary is None:
        summary = incomplete_summary(scenario.name, "lockstep", scenario.seed, scenario.agents.count,
                                     reason or "unknown", world.clock.now if world is not None else 0.0, wall)
    try:
        write_summary(folder, summary)
        if report and pending is None:  # complete, or stopped by a signal: the report shows what there was
            from swarm_sitl.report import write_report

            write_report(folder.path)
    except OSError as e:
        pending = pending or RunAborted(f"{folder.path}: write error: {_oserror(e)}")
    if pending is not None:
        raise pending
    summary["_folder"] = str(folder.path)
    return summary


def _oserror(e: OSError) -> str:
    where = f": {e.filename}" if e.filename else ""
    return f"{e.strerror or e}{where}"


def _flush(world: Any) -> None:
    """Push every streaming file of the run to the OS, so a killed run leaves what it had written."""
    if world is not None:
        world.flush()


def close_world(world: Any) -> OSError | None:
    """world.close(); when that fails (a full disk), close every part again in case it did not reach them:
    the agents' buses and tlogs (in whichever process they run), event log, recorder. Returns the first
    error, never raises one."""
    from swarm_sitl.world import Closer

    attempt = Closer()
    attempt(world.close)
    if attempt.first is None:
        return None
    for g in getattr(world, "_groups", []):
        attempt(g.close)
    attempt(lambda: world.events.close())
    attempt(lambda: world.recorder.close())
    return attempt.first


def build_summary(world: Any, wall_s: float, complete: bool = True, reason: str | None = None) -> dict[str, Any]:
    """summary.json from the events, the world's observers and every agent's end-of-run report (the same
    figures whether the agents ran in this process or in workers), through the one assembly every mode
    shares (swarm_sitl.executor.assemble_summary)."""
    from swarm_sitl.runfolder import read_events

    ends = {r["index"]: AgentEnd.from_report(r) for r in world.reports()}
    sim_t = world.clock.now
    return assemble_summary(world.sc, "lockstep", read_events(world.folder.events), world.watch, world.mission, ends,
                            sim_t, wall_s, sim_t / wall_s if wall_s > 0 else 0.0,
                            reason=None if complete else (reason or "unknown"))


def sim_main(a: argparse.Namespace) -> int:
    sc = scenario_from_args(a)
    bar: Callable[[float], None] | None = None
    if not a.no_progress and sys.stderr.isatty():
        from rich.progress import Progress

        prog = Progress(transient=True)
        task = prog.add_task(f"{sc.name} (lockstep)", total=sc.duration_s)
        prog.start()
        bar = lambda t: prog.update(task, completed=t)  # noqa: E731
    with StopSignals() as stop:
        try:
            s = run_lockstep(sc, a.out, a.keys, progress=bar, report=not a.no_report, stop=stop,
                             workers=_workers(a))
        finally:
            if bar is not None:
                prog.stop()
    _print_result(s)
    if not s["complete"]:
        print(f"incomplete: {s['reason']} at {s['sim_time_s']:.1f} s (summary.json says complete = false)",
              file=sys.stderr)
        return stop.exit_code if stop.signum else 1
    return 0


def _workers(a: argparse.Namespace) -> int:
    from swarm_sitl.world import default_workers

    n = getattr(a, "workers", None)
    if n is None:
        return default_workers()
    if not 1 <= n <= 256:
        raise UserError(f"--workers {n}: must be 1..256")
    return int(n)


def _print_result(s: dict[str, Any]) -> None:
    cov = s["coverage"]
    print(f"{s['scenario']}: {s['agents']} agents, {s['sim_time_s']:.0f} s simulated in {s['wall_time_s']:.1f} s "
          f"({s['real_time_factor']:.1f}x real time)")
    print(f"coverage {cov['fraction'] * 100:.0f}% ({cov['cells_searched']}/{cov['cells_total']} cells), "
          f"targets {s['targets']['found']}/{s['targets']['total']}, crashes {s['safety']['crashes']}, "
          f"min separation {s['safety']['min_separation_m']} m")
    for f in s["faults"]:
        def ms(k: str, f: dict[str, Any] = f) -> str:
            return "-" if f[k] is None else f"{(f[k] - f['onset_s']) * 1000:.0f} ms"
        print(f"fault {f['kind']} on agent {f['agent']} at {f['onset_s']:.1f} s: detect {ms('detected_s')}, "
              f"enforce {ms('enforced_s')}, propagate {ms('propagated_s')}, reallocate {ms('reallocated_s')}, "
              f"H={'/'.join(f['health_vector'])}, contained={f['contained']}")
    print(f"run folder: {s['_folder']}")
