"""`swarm-sitl`: the user's interface. Each subcommand's --help says the rest.

Imports are lazy so `swarm-sitl --help` and light commands start at once. Errors a user can fix
(a broken scenario file, an option out of range, a missing key, a port in use, a run folder that cannot
be written) end with one line naming what was wrong and exit code 2; anything else is a bug and keeps
its traceback. Option values go through the scenario's own checks (swarm_sitl.scenario), so `--agents`,
`--seed` and `--duration` meet the same limits as the file's fields. What each bad input gets:
docs/operations.md.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence
from typing import NoReturn

from swarm_proto.errors import UserError


class _Parser(argparse.ArgumentParser):
    """argparse with its errors on one line (no usage block): `swarm-sitl sim: error: argument --agents: ...`."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())} (see {self.prog} --help)\n")


def _scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="conops-motor-fault", help="built-in name or path to a .toml file")
    p.add_argument("--agents", type=int, help="number of agents, 1..256 (overrides the scenario; the RTB corridors "
                   "must fit under the geofence)")
    p.add_argument("--seed", type=int, help="random seed, 0..2^32-1 (overrides the scenario)")
    p.add_argument("--duration", type=float, help="simulated seconds to run, 1..86400 (overrides the scenario)")
    p.add_argument("--out", help="run folder (default runs/<scenario>-<timestamp>/); one that exists and is not "
                   "empty is never reused: DIR-2, DIR-3, ... instead")
    p.add_argument("--keys", default="keys", help="key directory; missing keys are generated there")


def _parser() -> argparse.ArgumentParser:
    ap = _Parser(
        prog="swarm-sitl",
        description="Software-in-the-loop stack for fail-operational drone swarms (JSBSim hexacopters, "
        "a CAN safety monitor per drone, a market-based swarm coordinator over a signed MAVLink mesh).",
    )
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("run", help="the swarm in real time, one OS process per component per agent")
    _scenario_args(p)
    p.add_argument("--speed", type=float, default=1.0, help="simulated seconds per wall second")
    p.add_argument("--no-dashboard", action="store_true", help="plain log lines instead of the live dashboard")
    p.add_argument("--vehicles-only", action="store_true", help="start only the vehicles (no FMU, no SCM)")
    p.add_argument("--no-isolate", action="store_true", help="as root, run every process under the launcher's uid "
                   "(each still gets only its own keys' directory); for debugging, docs/realtime.md")

    p = sub.add_parser("sim", help="the same scenario in lockstep in one process, faster than real time")
    _scenario_args(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-report", action="store_true", help="skip report.html (faster)")
    p.add_argument("--workers", type=int, help="processes the agents step in, 1..256 (default: every core); the "
                   "events and summary are the same for any number")

    p = sub.add_parser("campaign", help="fault-injection campaign: the monitor's coverage with exact bounds",
                       description="Fault-injection campaign (docs/campaign.md). --world harness (default): one agent "
                       "per run, faults drawn from the fault model; all cores, or a Dask cluster; resumable: its --out "
                       "folder (default runs/campaign-harness-seed<S>) is continued, not renamed, when the same command "
                       "runs again. --world swarm: the whole scenario per run (--scenario, --agents, --kinds).")
    _scenario_args(p)
    p.add_argument("--world", choices=("harness", "swarm"), default="harness",
                   help="harness: one agent, a short window around each fault (default); swarm: the whole mission")
    p.add_argument("--runs", type=int, default=20, help="number of runs (1..100000)")
    p.add_argument("--faults", metavar="FILE", help="fault model (default scenarios/faults/default.toml)")
    p.add_argument("--classes", metavar="A,B", help="harness: draw only these fault classes (by their rates)")
    p.add_argument("--kinds", default="motor_efficiency,gnss_degrade,battery_sag,radio_loss",
                   help="swarm: comma-separated fault kinds to draw from")
    p.add_argument("--workers", type=int, help="local worker processes (default: every core; 1 = in this process)")
    p.add_argument("--cluster", metavar="ADDRESS", help="run on a Dask cluster: tcp://HOST:8786, or local[:N]")
    p.add_argument("--replay", type=int, metavar="SEED", help="run the one harness run of this run seed and print it")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")

    p = sub.add_parser("analyze", help="CTMC reliability model and the coverage sensitivity table (paper §V-B)",
                       add_help=False)
    p.add_argument("args", nargs=argparse.REMAINDER, help="options of analyze (see swarm-sitl analyze --help)")

    p = sub.add_parser(
        "compose", help="write a docker-compose file for N agents (or a swarm-mode stack, Kubernetes manifests)",
        description="Write a docker-compose file: three containers per agent (sim, fmu, scm) and the world "
        "service gcs-relay (GCS relay, the scenario's faults, the run folder in ./runs; docs/operations.md). A "
        "built-in scenario flown as is goes by name; any other (a file, or a built-in adapted to --agents) is "
        "embedded in the file.",
    )  # fmt: skip
    p.add_argument("--agents", type=int, metavar="N",
                   help="number of agents (default: the scenario's agents.count, 4 for the default scenario); "
                   "without --scenario the default scenario is adapted to N (faults on missing agents dropped, "
                   "with a note); with --scenario it must equal the scenario's agents.count")  # fmt: skip
    p.add_argument("--scenario", metavar="NAME|PATH",
                   help="built-in scenario name or path to a .toml file (default: conops-motor-fault)")
    p.add_argument("--output", "-o", default="-", metavar="FILE", help="file to write (default: - for stdout; "
                   "with --k8s a directory, default k8s)")  # fmt: skip
    kind = p.add_mutually_exclusive_group()
    kind.add_argument("--stack", action="store_true",
                      help="a docker swarm-mode stack instead (docker stack deploy): one container per agent")
    kind.add_argument("--k8s", action="store_true", help="Kubernetes manifests instead (kubectl apply -k DIR): a "
                      "StatefulSet per agent, a headless Service, a Secret per trust boundary")  # fmt: skip

    p = sub.add_parser("separation", help="the strategic / reactive / both separation study over N seeded "
                       "encounter runs (issue 13): table, plot, report.html")
    p.add_argument("--seeds", type=int, default=5, help="seeds per scenario and mode (the lead's study: 100)")
    p.add_argument("--seeds-none", type=int, help="seeds for the `none` baseline (default: --seeds; at most that)")
    p.add_argument("--first-seed", type=int, default=1)
    p.add_argument("--scenario", action="append", help="encounter scenario (repeatable; default odcas-head-on, "
                   "odcas-crossing)")
    p.add_argument("--modes", nargs="+", default=["none", "strategic", "reactive", "both"],
                   help="layers: none, strategic, reactive, both")
    p.add_argument("--workers", type=int, help="runs in parallel (default: every core)")
    p.add_argument("--out", default="runs/separation", help="study folder: runs/, separation.csv/png, report.html")

    p = sub.add_parser("vehicle", help="one bare vehicle in real time on the PX4 ports of agent I (no FMU/SCM)")
    p.add_argument("args", nargs=argparse.REMAINDER, help="options of the vehicle process (see --help)")

    p = sub.add_parser("node", help="one component of one agent, as a docker-compose container runs it",
                       add_help=False)
    p.add_argument("args", nargs=argparse.REMAINDER, help="see swarm-sitl node --help")

    p = sub.add_parser("keys", help="generate the swarm, link and SMI keys for N agents")
    p.add_argument("--agents", type=int, default=4)
    p.add_argument("--dir", default="keys")
    p.add_argument("--overwrite", action="store_true")
    return ap


def _cmd_keys(a: argparse.Namespace) -> int:
    from sitl_core.keys import generate_keys

    written = generate_keys(a.dir, a.agents, overwrite=a.overwrite)
    print(f"{len(written)} key file(s) written to {a.dir}/ (mode 0600); existing ones kept")
    return 0


def _cmd_vehicle(a: argparse.Namespace) -> int:
    from sim_bridge.process import main as vehicle_main

    return vehicle_main(list(a.args))


def _cmd_node(a: argparse.Namespace) -> int:
    from swarm_sitl.node import node_main

    return node_main(a.args)


def _cmd_sim(a: argparse.Namespace) -> int:
    from swarm_sitl.runner import sim_main

    return sim_main(a)


def _cmd_run(a: argparse.Namespace) -> int:
    from swarm_sitl.realtime import run_main

    return run_main(a)


def _cmd_campaign(a: argparse.Namespace) -> int:
    from swarm_sitl.campaign import campaign_main

    return campaign_main(a)


def _cmd_analyze(a: argparse.Namespace) -> int:
    # analyze has its own parser (swarm_sitl.analyze.add_analyze_args); it needs scipy, which the other
    # commands should not pay for at start-up.
    from swarm_sitl.analyze import analyze_main

    return analyze_main(list(a.args))


def _cmd_separation(a: argparse.Namespace) -> int:
    from swarm_sitl.separation_study import main as separation_main

    return separation_main(a)


def _cmd_compose(a: argparse.Namespace) -> int:
    if a.stack or a.k8s:
        from swarm_sitl.deploy import deploy_main

        return deploy_main(a)
    from swarm_sitl.compose import compose_main

    return compose_main(a)


COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {
    "run": _cmd_run,
    "sim": _cmd_sim,
    "campaign": _cmd_campaign,
    "analyze": _cmd_analyze,
    "compose": _cmd_compose,
    "separation": _cmd_separation,
    "vehicle": _cmd_vehicle,
    "keys": _cmd_keys,
    "node": _cmd_node,
}


# Commands whose options belong to another part's own parser: everything after the name is theirs.
PASSTHROUGH = ("analyze", "vehicle", "node")


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in PASSTHROUGH:
        args = argparse.Namespace(command=argv[0], args=argv[1:])
    else:
        args = _parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `swarm-sitl analyze | head`: the reader left, nothing is wrong
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - keep the interpreter's final flush quiet
        return 0
    except UserError as exc:  # ScenarioError, CampaignError, RunFolderError, RunAborted, ... (swarm_proto.errors)
        text = "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii") for c in str(exc))
        print(f"swarm-sitl {args.command}: {type(exc).__name__}: {text}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
