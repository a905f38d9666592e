"""``chronofleet demo``: the whole system on one machine, in about a minute.

It starts, as real processes talking over Zenoh on a free loopback port:

1. the coordinator daemon (with its embedded router) on a paper map,
2. a swarm of simulated robots (some of which stall now and then),
3. a dispatcher that sends random tasks and follows them,

then audits both the coordinator's reservation timeline and what the robots actually did (their
recorded positions, step by step), prints a summary table and draws a picture of the run.
``--offline`` only plans and audits, without any network (the planning core alone).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from chronofleet.coordinator.errors import UsageError
from chronofleet.coordinator.dispatcher import Dispatcher, random_tasks, summarize
from chronofleet.coordinator.local_fleet import FleetProcessError, LocalFleet
from chronofleet.files.maps import load_map
from chronofleet.files.plans import read_plan_document, write_plan
from chronofleet.shared.audit import audit_plan, format_report
from chronofleet.shared.protocol import Keys

REPO_MAPS = Path(__file__).resolve().parent.parent / "maps"
COORDINATOR_START_S = 60.0
"""How long the coordinator may take to answer: a fresh checkout's first start compiles the search
(a few seconds, longer on a busy machine) before it serves."""


def add_arguments(parser) -> None:
    parser.add_argument("--map", default=str(REPO_MAPS / "warehouse-small.yaml"), help="map (default: warehouse-small)")
    parser.add_argument("--robots", type=int, default=12, help="simulated robots (default 12)")
    parser.add_argument("--tasks", type=int, default=36, help="random tasks to dispatch (default 36)")
    parser.add_argument("--rate", type=float, default=4.0, help="tasks per second (default 4)")
    parser.add_argument("--step-seconds", type=float, default=0.2, help="coordinator step (default 0.2 s)")
    parser.add_argument("--delay-prob", type=float, default=0.1,
                        help="chance a robot stalls for a step when it should move (default 0.1)")
    parser.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    parser.add_argument("--timeout", type=float, default=90.0, help="give up waiting for tasks after this (default 90 s)")
    parser.add_argument("--out", default="demo-out", help="folder for the recording, plan and picture (default demo-out)")
    parser.add_argument("--offline", action="store_true", help="only plan and audit (no daemon, no robots, no network)")


def run_from_args(args) -> int:
    return run_offline(args) if args.offline else run_live(args)


# -- offline: the planning core alone -------------------------------------------------------

def run_offline(args) -> int:
    from chronofleet.coordinator.cli import summary_line
    from chronofleet.shared.instances import random_agents
    from chronofleet.shared.planners import Problem, reservation_dijkstra

    graph = load_map(args.map)
    try:
        agents = random_agents(graph, args.robots, seed=args.seed, min_distance=15)
    except ValueError as exc:  # more robots than the map has room for
        raise UsageError(f"--robots {args.robots}: {exc}") from None
    plan = reservation_dijkstra.plan(Problem(graph, agents))
    print(f"chronofleet demo --offline: {args.robots} robots on {graph.name} ({len(graph)} nodes)")
    print(summary_line(plan))
    for r in plan.robots:
        waits = sum(1 for a, b in zip(r.path, r.path[1:]) if a == b)
        print(f"  robot {r.id:>3}: {r.start:>6} -> {r.goal:<6} arrives step {r.arrival_step:>3}, waits {waits:>2}, cost {r.cost:.2f}")
    for u in plan.unplanned:
        print(f"  unplanned robot {u.id}: {u.reason}")
    report = audit_plan(graph, plan.to_dict())
    print(format_report(report))
    out = Path(args.out)
    write_plan(plan, out / "plan.json")
    _picture(graph, plan.to_dict(), out / "plan.png")
    return 0 if report.ok and not plan.unplanned else 1


# -- live: daemon, swarm, dispatcher --------------------------------------------------------

def run_live(args) -> int:
    graph = load_map(args.map)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    keys = Keys("demo")
    record, swarm_report = out / "run.json", out / "swarm.json"
    for stale in (record, swarm_report):
        stale.unlink(missing_ok=True)
    with LocalFleet(args.map, out, fleet=keys.fleet, step_seconds=args.step_seconds) as fleet:
        print(f"chronofleet demo: coordinator on {fleet.endpoint}, {args.robots} robots and {args.tasks} tasks on "
              f"{graph.name} ({len(graph)} nodes), steps of {args.step_seconds} s, robots stall with p={args.delay_prob}")
        fleet.start_coordinator()
        swarm = fleet.start_swarm(args.robots, "--delay-prob", str(args.delay_prob), "--seed", str(args.seed),
                                  "--duration", str(args.timeout + 30), "--record", str(record),
                                  "--report", str(swarm_report), log="swarm.log")
        try:
            session = fleet.session(timeout=COORDINATOR_START_S)
        except FleetProcessError as exc:  # not the demo's bug: the machine's (a port, a slow start)
            raise UsageError(f"the demo's coordinator did not start: {exc}") from None
        with session:
            dispatcher = Dispatcher(session, keys)
            try:
                announced = dispatcher.wait_for_robots(args.robots, timeout=30.0)
                print(f"  {announced} robots announced")
                began = time.perf_counter()
                dispatcher.send(random_tasks(graph, args.tasks, args.seed, "demo-"), args.rate)
                finished = dispatcher.wait(args.timeout)
                elapsed = time.perf_counter() - began
                watches = list(dispatcher.watches.values())
                timeline = dispatcher.query(keys.timeline)
                status = dispatcher.query(keys.status)
            finally:
                dispatcher.close()
        fleet.stop_swarms()  # each writes its recording as it stops
        swarm_out = fleet.log(swarm)
    timeline_report = audit_plan(graph, timeline)
    (out / "timeline.json").write_text(json.dumps(timeline))
    executed = read_plan_document(record) if record.exists() else None
    run_report = audit_plan(graph, executed) if executed is not None else None
    numbers = json.loads(swarm_report.read_text()) if swarm_report.exists() else {}
    _print_summary(watches, elapsed, status, timeline_report, run_report, numbers)
    picture = _picture(graph, executed, out / "run.png") if executed is not None else None
    if run_report is None:
        print("the swarm wrote no recording; its output was:\n" + swarm_out[-2000:])
    ok = finished and timeline_report.ok and run_report is not None and run_report.ok
    files = ([f"{record} (what the robots did)"] if record.exists() else []) + [f"{out}/coordinator.log"]
    files += [str(picture)] if picture is not None else []
    print("files: " + ", ".join(files))
    return 0 if ok else 1


def _print_summary(watches, elapsed, status, timeline_report, run_report, numbers) -> None:
    done = sum(1 for w in watches if w.final == "done")
    counters = numbers.get("counters", {})
    rows = [
        ("tasks done", f"{done} of {len(watches)} in {elapsed:.1f} s"),
        ("robot stalls injected", str(counters.get("stalls", "-"))),
        ("steps robots waited for a release", str(counters.get("held_steps", "-"))),
        ("conflicts in the plans (timeline audit)", str(len(timeline_report.findings))),
        ("conflicts in what robots did (run audit)", "-" if run_report is None else str(len(run_report.findings))),
        ("rejected inputs", str(sum(status.get("rejected", {}).values()))),
    ]
    from rich.console import Console
    from rich.table import Table

    table = Table(title="chronofleet demo")
    table.add_column("what")
    table.add_column("result", justify="right")
    for what, value in rows:
        table.add_row(what, value)
    Console().print(table)
    print(summarize(watches))
    if not timeline_report.ok:
        print("timeline " + format_report(timeline_report))
    if run_report is not None and not run_report.ok:
        print("run " + format_report(run_report))


def _picture(graph, doc, path: Path) -> Path | None:
    """Draw ``doc`` to ``path``; the path if it was written (a picture is a bonus, the audit is the result)."""
    from chronofleet.coordinator.render import SceneError, render_run_png

    try:
        render_run_png(graph, doc, path)
    except (SceneError, OSError) as exc:
        print(f"(no picture: {exc})")
        return None
    print(f"picture: {path}")
    return path
