"""The ``chronofleet`` command line: plan, audit, compile, coordinator, swarm, dispatch, watch, render, deploy, router, demo, bench.

Each subcommand is a small function that reads files, calls the pure core in ``shared`` and prints
what a person needs.  Input problems (a malformed map, an unknown node, a bad plan file, a data
folder that cannot be used, a port already in use, no coordinator at the endpoint) end with exit
code 2 and one clear line that says what to do; an audit that finds conflicts ends with exit code
1.  Only named errors are taken for input problems (:data:`INPUT_ERRORS`), besides what the
operating system or Zenoh refuses (:func:`main`); anything else is a bug and shows its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import math
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from chronofleet.connection import Role, add_connection_options
from chronofleet.coordinator.errors import UsageError
from chronofleet.files.maps import load_map, load_scen, load_tasks
from chronofleet.files.plans import read_plan_document, write_plan
from chronofleet.shared.audit import audit_plan, format_report
from chronofleet.shared.costs import CostModel, TurnPenalty
from chronofleet.shared.graph import Graph
from chronofleet.shared.mapformats import check_scen_on_graph
from chronofleet.shared.plan import Plan
from chronofleet.shared.planners import PLANNER_MODULES

if TYPE_CHECKING:
    from chronofleet.shared.planners import Agent

DEFAULT_PLANNER = "reservation-dijkstra"

INPUT_ERRORS: tuple[tuple[str, str], ...] = (
    ("chronofleet.shared.errors", "UsageError"),
    ("chronofleet.shared.mapformats", "MapFormatError"),
    ("chronofleet.shared.planners.problem", "ProblemError"),
    ("chronofleet.connection", "SessionError"),
    ("chronofleet.connection.fleet_description", "FleetDescriptionError"),
    ("chronofleet.connection.deployment", "DeploymentError"),
    ("chronofleet.files.plans", "PlanFileError"),
    ("chronofleet.shared.protocol", "ProtocolError"),
    ("chronofleet.shared.graph", "GraphError"),
)
"""What a command raises for input the user can fix, as (module, class): ``chronofleet.coordinator.store.StoreError``
is a UsageError, and so are the swarm's ``SwarmOptionError`` and ``StateError``; a SessionError is a
Zenoh session that could not be configured or opened; a ProtocolError here is an id given on the
command line that cannot be a key, such as ``--fleet a/b``.  Named, not imported: a command imports
only what it uses (:func:`build_parser`), and an error can only be of a class whose module is loaded."""


def is_input_error(exc: BaseException) -> bool:
    """Whether ``exc`` is one of :data:`INPUT_ERRORS`, looking only at the modules already loaded."""
    loaded = tuple(getattr(sys.modules[module], name) for module, name in INPUT_ERRORS if module in sys.modules)
    return isinstance(exc, loaded)

PLAIN_ERROR_COMMANDS = frozenset({"bench"})
"""Commands whose modules still report some bad input as a plain ValueError, FileNotFoundError or
TimeoutError rather than a named error: for them those are still taken as input problems.  For
every other command they are bugs, and keep their traceback."""


# -- shared option groups -------------------------------------------------------------------

def add_map_options(parser: argparse.ArgumentParser, required: bool = True) -> None:
    parser.add_argument("--map", required=required, help="map file: .map (MovingAI), .yaml (native or Open-RMF)")
    parser.add_argument("--eight-connected", action="store_true",
                        help="grid maps: add diagonal moves (octile weights, no corner cutting)")
    parser.add_argument("--level", help="Open-RMF nav graphs: the level to load (default: the only one)")


def add_cost_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("cost model (docs/planning.md)")
    group.add_argument("--wd", type=float, default=0.2, help="weight of distance (default 0.2)")
    group.add_argument("--wp", type=float, default=0.8, help="weight of the turn penalty (default 0.8)")
    group.add_argument("--wait", type=float, default=None, help="cost of one step of waiting (default: wd)")
    group.add_argument("--rotation-steps", type=int, default=0,
                       help="steps a robot stands still per 90 degrees of turning (default 0)")
    group.add_argument("--penalty", type=float, nargs=3, metavar=("STRAIGHT", "QUARTER", "UTURN"),
                       default=(0.0, 1.0, 2.0), help="turn penalty P for 0, 90 and 180 degrees (default 0 1 2)")


def cost_model_from(args: argparse.Namespace) -> CostModel:
    try:
        return CostModel(wd=args.wd, wp=args.wp, w_wait=args.wait, rotation_steps=args.rotation_steps,
                         penalty=TurnPenalty(*args.penalty))
    except ValueError as exc:
        raise UsageError(f"cost model: {exc}") from None


def load_map_from(args: argparse.Namespace) -> Graph:
    return load_map(args.map, eight_connected=args.eight_connected, level=args.level)


# -- plan -----------------------------------------------------------------------------------

def agents_from(args: argparse.Namespace, graph: Graph) -> list[Agent]:
    from chronofleet.shared.instances import random_agents
    from chronofleet.shared.planners import Agent

    if args.scen:
        if args.agents is None:
            raise UsageError("--scen needs --agents K (the first K rows are the robots)")
        if args.agents < 1:
            raise UsageError(f"--agents must be at least 1 (the first K rows of the scen are the robots), "
                             f"got {args.agents}")
        rows = load_scen(args.scen, args.agents)
        check_scen_on_graph(rows, graph, Path(args.scen).name)
        return [Agent(str(i), r.start, r.goal) for i, r in enumerate(rows)]
    if args.tasks:
        return [Agent(t.id, t.start, t.goal) for t in load_tasks(args.tasks)]
    if args.random is not None:
        try:
            return random_agents(graph, args.random, seed=args.seed, min_distance=args.min_distance)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    raise UsageError("say which robots to plan: --scen FILE --agents K, --tasks FILE or --random K")


def summary_line(plan: Plan) -> str:
    stats = plan.stats
    return (f"planner {plan.planner} on {plan.map}: solved {len(plan.robots)}/{len(plan.robots) + len(plan.unplanned)} robots, "
            f"sum of costs {plan.sum_of_costs:.2f}, makespan {plan.makespan} steps, "
            f"planning time {stats.get('planning_time_s', 0.0):.3f} s")


DEFAULT_TIME_LIMIT = 60.0
"""Seconds any planner may take (``plan --time-limit``), the same default for all of them."""


def planner_options_from(args: argparse.Namespace) -> dict:
    """The planner's keyword options from ``plan``'s command line, refusing those it does not take."""
    import inspect

    from chronofleet.shared.planners import PLANNERS, get_planner

    accepted = set(inspect.signature(get_planner(args.planner)).parameters)
    if args.time_limit <= 0:
        raise UsageError(f"--time-limit must be a positive number of seconds, got {args.time_limit:g}")
    options: dict = {"time_limit": args.time_limit}
    wanted = [("--no-completion", "completion", False if args.no_completion else None),
              ("--refine", "refine_time", args.refine),
              ("--gap", "gap", args.gap)]
    for flag, name, value in wanted:
        if value is None:
            continue
        if name not in accepted:
            takers = sorted(n for n, f in PLANNERS.items() if name in inspect.signature(f).parameters)
            raise UsageError(f"{flag} does not apply to planner {args.planner} (only to {', '.join(takers)})")
        options[name] = value
    if args.refine is not None and args.refine < 0:
        raise UsageError(f"--refine must be >= 0 seconds, got {args.refine:g}")
    return options


NAMED_PER_REASON = 10
"""Robots named on a line of :func:`unplanned_lines` before "and N more"."""


def unplanned_lines(plan: Plan) -> list[str]:
    """One line per reason a robot was left unplanned, naming the first robots it applies to.

    A planner that fails as a whole (a time limit) gives every robot the same reason: a line per
    robot would bury the one fact under a thousand copies of it.
    """
    by_reason: dict[str, list] = {}
    for u in plan.unplanned:
        by_reason.setdefault(u.reason, []).append(u)
    lines = []
    for reason, robots in by_reason.items():
        if len(robots) == 1:
            u = robots[0]
            lines.append(f"  unplanned robot {u.id} ({u.start} -> {u.goal}): {reason}")
            continue
        named = ", ".join(u.id for u in robots[:NAMED_PER_REASON])
        more = f" and {len(robots) - NAMED_PER_REASON} more" if len(robots) > NAMED_PER_REASON else ""
        lines.append(f"  {len(robots)} unplanned robots ({named}{more}): {reason}")
    return lines


PLAN_PROGRESS_AFTER_S = 2.0
"""A plan that takes longer than this shows how long it has been running, of its time limit."""


def plan_progress(robots: int, planner: str, time_limit: float):
    """A minute of silence looks like a hang: once planning has taken a while, show the seconds
    spent of ``--time-limit`` (on stderr; a bar on a terminal, a line every few seconds elsewhere).

    The planners are pure functions that return once, so what can be shown is time against the
    limit, not robots planned; the limit is the point where the planner gives up and says why.
    """
    from chronofleet.coordinator.progress import ProgressReport, Snapshot

    began = time.monotonic()
    limit = max(1, math.ceil(time_limit))

    def snapshot() -> Snapshot:
        spent = min(limit, int(time.monotonic() - began))
        return Snapshot(spent, limit, f"s of --time-limit: {robots} robot(s), {planner}")

    return ProgressReport("planning", snapshot, show_after_s=PLAN_PROGRESS_AFTER_S)


def cmd_plan(args: argparse.Namespace) -> int:
    from chronofleet.shared.planners import Problem, get_planner

    graph = load_map_from(args)
    agents = agents_from(args, graph)
    problem = Problem(graph, agents, cost_model_from(args))
    planner = get_planner(args.planner)
    options = planner_options_from(args)
    with plan_progress(len(agents), args.planner, args.time_limit):
        plan = planner(problem, **options)
    print(summary_line(plan))
    for line in unplanned_lines(plan):
        print(line)
    if args.out:
        try:
            written = write_plan(plan, args.out)
        except OSError as exc:
            raise UsageError(f"--out {args.out}: cannot write it ({exc.strerror or exc})") from None
        print(f"plan written to {written}")
    return 0 if not plan.unplanned else 3


# -- audit ----------------------------------------------------------------------------------

def cmd_audit(args: argparse.Namespace) -> int:
    """A plan, timeline or recorded run file; or, with --live, a running fleet."""
    from chronofleet.coordinator import live_audit

    live_only = [opt for opt, value in (("--connect", args.connect), ("--config", args.config),
                                        ("--zenoh-log", args.zenoh_log), ("--duration", args.duration),
                                        ("--record", args.record)) if value is not None]
    if args.live:
        if args.plan:
            raise UsageError("give either a file to audit or --live, not both")
        if args.map:
            raise UsageError("--live audits against the coordinator's own map: leave out --map")
        return live_audit.run_from_args(args)
    if not args.plan:
        raise UsageError("say what to audit: a plan, timeline or run file (with --map MAP), "
                         "or --live --duration SECONDS for a running fleet")
    if live_only:
        raise UsageError(f"{', '.join(live_only)} only apply with --live")
    try:
        doc = read_plan_document(args.plan)
    except FileNotFoundError:
        raise UsageError(f"no plan file {args.plan}") from None
    if live_audit.is_run_document(doc):
        graph = load_map_from(args) if args.map else live_audit.run_graph(doc)
        reports = live_audit.audit_run_document(graph, doc)
        check_made_on(args.plan, doc.get("executed"), graph, [report for _, report in reports])
        return 0 if live_audit.print_reports(reports) else 1
    if not args.map:
        raise UsageError("auditing a plan file needs --map MAP")
    graph = load_map_from(args)
    report = audit_plan(graph, doc)
    check_made_on(args.plan, doc, graph, [report])
    print(format_report(report))
    return 0 if report.ok else 1


OFF_MAP_FINDINGS = frozenset({"unknown-node", "not-an-edge"})


def check_made_on(path: str, doc: object, graph: Graph, reports: list) -> None:
    """Refuse, in one line, a document audited against another map than the one it names.

    Against the wrong map every position is a finding: thousands of lines that all say one thing.
    A document that names its map (every plan, timeline and run does) and has positions off this
    map was made on another one; that is a usage error, not a finding about the plan.
    """
    made_on = doc.get("map") if isinstance(doc, dict) else None
    if not made_on or made_on == graph.name:
        return
    off_map = sum(1 for report in reports for f in report.findings if f.kind in OFF_MAP_FINDINGS)
    if off_map:
        raise UsageError(f"{path} was made on map {made_on!r}, not on {graph.name!r} ({off_map} of its positions "
                         f"are not on {graph.name!r}); give --map the map it was made on")


# -- bench ----------------------------------------------------------------------------------

def cmd_compile(args: argparse.Namespace) -> int:
    """Fill numba's on-disk cache (:mod:`chronofleet.shared.warm_up`): once per install, so that no
    later plan waits for the compiler."""
    from chronofleet.shared import warm_up  # numba: loaded only by the command that needs it

    print("compiling the planners' machine code into numba's cache (once per install, up to a minute)...",
          flush=True)
    began = time.perf_counter()
    warm_up.warm_up(lambda done: print(f"  {done.what}: {done.seconds:.1f} s", flush=True))
    print(f"done in {time.perf_counter() - began:.1f} s")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    """Hand the rest of the command line to bench/<name>.py, imported only now.

    The bench modules own their options (and load matplotlib and rich), so neither importing the
    CLI nor any other subcommand pays for them.
    """
    module = importlib.import_module(f"chronofleet.bench.{args.bench_command}")
    return module.main(args.bench_args, prog=f"chronofleet bench {args.bench_command}")


# -- parser ---------------------------------------------------------------------------------

SHELL_COMMANDS = [
    ("coordinator", "chronofleet.coordinator.daemon", "run the coordinator daemon (Zenoh router, tasks in, plans out)",
     "Run the coordinator: it owns the map and the reservation table, takes tasks on "
     "chronofleet/<fleet>/tasks and sends each robot its timed path. Keys and messages: docs/protocol.md."),
    ("swarm", "chronofleet.robot_client.swarm", "run N simulated robots against a coordinator (load and fault tests)",
     "Spawn simulated robots in worker processes (one Zenoh session each): they announce, follow their "
     "plans on the coordinator's clock and report progress."),
    ("dispatch", "chronofleet.coordinator.dispatcher", "put tasks to a running coordinator, follow them, audit the timeline",
     "Send tasks on chronofleet/<fleet>/tasks, print each task's latencies and a summary, then audit the "
     "coordinator's reservation timeline. Exit 0: all done and clean; 1: conflicts; 3: some task did not finish."),
    ("watch", "chronofleet.coordinator.watch", "a live terminal view of a running fleet",
     "Redraw the coordinator's status a few times a second: tasks by state, planning latency, rejected "
     "inputs and a row per robot. --once prints one snapshot."),
    ("render", "chronofleet.coordinator.render", "draw a plan, timeline or recorded run: a PNG still or a GIF",
     "Draw the map, the robots, their trails and goals: -o OUT.png for one step (default: the last, with "
     "whole routes), -o OUT.gif for an animation."),
    ("deploy", "chronofleet.connection.deployment", "write Zenoh configs, certificates and access-control lists for a fleet",
     "From a fleet description (YAML: fleet, auth mtls|password, coordinator endpoints, robots, dispatchers, "
     "observers, routers) write one folder per host: its Zenoh config, its certificate or password, and each "
     "router's default-deny access-control list. deploy/README.md walks through it."),
    ("router", "chronofleet.connection.router", "run a plain Zenoh router (e.g. for the robots of another site)",
     "A Zenoh router with nothing else: its robots connect to it and it connects to the coordinator's router, "
     "with its own identity and access-control list (chronofleet deploy writes routers/<name>/router.json5)."),
    ("demo", "chronofleet.coordinator.demo", "run coordinator, robots and dispatcher together and audit the run",
     "Start the coordinator, a swarm of simulated robots and a dispatcher on a free loopback port, audit "
     "the plans and what the robots did, and draw the run. --offline only plans and audits."),
]

EVERY_COMMAND = "*"


def build_parser(command: str = EVERY_COMMAND) -> argparse.ArgumentParser:
    """The whole command line, ready to parse a run of ``command``.

    The shell commands define their options in their own modules, and importing a module is most
    of a command's start-up (the daemon's search, the deployment's cryptography, render's
    matplotlib).  So only ``command``'s module is imported and given its options; the others are
    listed with their help line alone, which is all ``chronofleet --help`` shows of them.  The
    default, every command, is for tests and documentation that look at all the options.
    """
    parser = argparse.ArgumentParser(prog="chronofleet", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("plan", help="plan collision-free timed paths for a set of robots",
                       description="Plan timed paths for robots given by a scen file, a tasks file or at random.")
    add_map_options(p)
    who = p.add_mutually_exclusive_group()
    who.add_argument("--scen", help="MovingAI .scen file (use with --agents)")
    who.add_argument("--tasks", help="tasks file (YAML or JSON list of {id, start, goal})")
    who.add_argument("--random", type=int, metavar="K", help="K robots at random (see --seed, --min-distance)")
    p.add_argument("--agents", type=int, metavar="K", help="with --scen: plan the first K rows")
    p.add_argument("--seed", type=int, default=0, help="random seed for --random (default 0)")
    p.add_argument("--min-distance", type=int, default=15, help="--random: minimum start-goal hops (default 15)")
    p.add_argument("--planner", default=DEFAULT_PLANNER, choices=sorted(PLANNER_MODULES),
                   help="planner (default %(default)s)")
    p.add_argument("--time-limit", type=float, default=DEFAULT_TIME_LIMIT, metavar="SECONDS",
                   help="the longest any planner may take (default %(default)g s); robots it has not planned "
                        "by then are reported as unplanned")
    p.add_argument("--no-completion", action="store_true",
                   help="reservation-dijkstra: the paper's method alone, without handing the robots it cannot "
                        "plan to lacam (docs/planning.md)")
    p.add_argument("--refine", type=float, metavar="SECONDS",
                   help="lacam: keep improving the first solution this long (default 1 s; it stops earlier at "
                        "--time-limit)")
    p.add_argument("--gap", type=int, choices=(0, 1),
                   help="reservation-dijkstra, lacam: 1 forbids following (no robot enters a node or lane "
                        "another held the step before), for execution with releases (default 0)")
    add_cost_options(p)
    p.add_argument("--out", help="write the plan here (.json, or .msgpack)")
    p.set_defaults(func=cmd_plan)

    a = sub.add_parser("audit", help="check a plan for conflicts, independently of the planners",
                       description="Re-derive every robot's occupancy from the map and the plan and report "
                                   "vertex, edge and swap conflicts and invalid moves. A recorded run file: its "
                                   "timeline and executed trajectories. --live: watch a running fleet for "
                                   "--duration seconds and audit both. Exit 1 on any finding, 2 on errors.")
    a.add_argument("plan", nargs="?", help="plan, timeline or recorded run file (.json or .msgpack)")
    add_map_options(a, required=False)
    live = a.add_argument_group("live audit (coordinator/live_audit.py)")
    live.add_argument("--live", action="store_true",
                      help="watch a running fleet, then audit its timeline and what the robots did")
    live.add_argument("--fleet", default="default", help="fleet name (default: default)")
    live.add_argument("--duration", type=float, metavar="SECONDS", help="how long to watch (required with --live)")
    live.add_argument("--record", metavar="FILE", help="write the run here (.json, or .msgpack)")
    add_connection_options(a, Role.CLIENT)
    a.set_defaults(func=cmd_audit)

    c = sub.add_parser("compile", help="compile the planners' machine code once, so that no plan waits for it",
                       description="Run every compiled planning function once on small maps, which stores its "
                                   "machine code in numba's on-disk cache; later processes load it in well under "
                                   "a second. `make` runs it after installing (a fresh install's first plan would "
                                   "otherwise spend 30-60 s compiling).")
    c.set_defaults(func=cmd_compile)

    # the commands whose options live in their own module: (name, module, help, description)
    for name, module_name, short, long in SHELL_COMMANDS:
        shell = sub.add_parser(name, help=short, description=long)
        if command in (name, EVERY_COMMAND):
            module = importlib.import_module(module_name)
            module.add_arguments(shell)
            shell.set_defaults(func=module.run_from_args)

    b = sub.add_parser("bench", help="run the paper's benchmark protocol or a MovingAI scenario",
                       description="Benchmarks (bench/). Options: chronofleet bench paper --help, "
                                   "chronofleet bench movingai --help.")
    bench_sub = b.add_subparsers(dest="bench_command", required=True)
    for name, text in (("paper", "the paper's Table 2 protocol; writes Tables 3-5, a CSV and plots"),
                       ("movingai", "every planner on a MovingAI map and scen, against the lower bound")):
        # the bench module parses these itself (cmd_bench); an unused prefix char keeps argparse
        # from reading "--quick" and friends as options of this parser
        s = bench_sub.add_parser(name, help=text, add_help=False, prefix_chars="\0")
        s.add_argument("bench_args", nargs="*")
    b.set_defaults(func=cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one command; what the user can fix ends in one line on stderr and exit code 2.

    Besides the named input errors, two kinds of failure come from the world rather than from a
    bug, and each gets its own line instead of a traceback: an operating-system error (a file or
    folder that is missing, not readable or not writable) and an error from Zenoh that
    :mod:`connection` did not already explain.  Ctrl-C ends a command quietly with code 130.
    """
    words = sys.argv[1:] if argv is None else argv
    command = next((word for word in words if not word.startswith("-")), "")
    args = build_parser(command).parse_args(argv)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print(f"chronofleet {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        line = input_error_line(args.command, exc)
        if line is None:
            raise  # a bug: keep its traceback
        return report_input_error(args.command, line)


def input_error_line(command: str, exc: Exception) -> str | None:
    """The one line for a failure the user can fix or the world caused, None for a bug."""
    import zenoh

    if is_input_error(exc):
        return str(exc)
    if isinstance(exc, OSError):
        return os_error_line(exc)
    if isinstance(exc, zenoh.ZError):
        from chronofleet.connection.opening import zenoh_reason

        return (f"Zenoh: {zenoh_reason(exc)}; check the connection options "
                "(--connect, --listen, --config) and that the coordinator runs")
    if isinstance(exc, (ValueError, TimeoutError)) and command in PLAIN_ERROR_COMMANDS:
        return str(exc)
    return None


def os_error_line(exc: OSError) -> str:
    """``PATH: permission denied``: the file and the reason, without Python's ``[Errno 13]``."""
    reason = exc.strerror or str(exc)
    what = {PermissionError: "; give this user access to it, or choose another path",
            FileNotFoundError: "", IsADirectoryError: "; give a file, not a folder",
            NotADirectoryError: "; a part of the path is a file, not a folder"}.get(type(exc), "")
    if exc.filename is None:
        return f"{reason}{what}"
    return f"{exc.filename}: {reason}{what}"


def report_input_error(command: str, exc: Exception | str) -> int:
    """One line on stderr, exit code 2."""
    print(f"chronofleet {command}: error: {exc}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
