"""``chronofleet bench movingai``: every planner on a MovingAI map and scenario, against the lower bound.

The MovingAI MAPF benchmark (Stern et al. 2019) defines a k-agent instance as the first k rows of
a ``.scen`` file.  For each k and planner this reports success (every robot planned, audit
clean), planning time, and the sum of costs over its *lower bound*: the sum of every robot's own
unconstrained optimal cost on the empty map, which no plan can beat.  Costs are chronofleet's
composite objective with the weights given (default the paper's wd=0.2, wp=0.8; ``--wd 1 --wp 0``
gives the benchmark's usual unit-cost sum of costs).
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

from chronofleet.bench import (
    RESULTS_DIR,
    format_seconds,
    machine_markdown,
    markdown_table,
    parse_int_list,
    parse_planner_list,
    run_command,
    run_planner,
    write_csv,
)
from chronofleet.bench.metrics import audit, is_success, lower_bound
from chronofleet.shared.costs import CostModel
from chronofleet.shared.graph import Graph
from chronofleet.shared.planners import Agent, Problem

DEFAULT_TIME_LIMIT = 60.0


@dataclass
class MovingAIRow:
    """One planner on the first ``k`` rows of the scen."""

    map: str
    scen: str
    k: int
    planner: str
    wd: float
    wp: float
    time_limit_s: float
    success: bool
    timed_out: bool
    solved: int
    conflicts: int | None
    planning_time_s: float
    sum_of_costs: float | None
    lower_bound: float
    soc_over_lb: float | None
    makespan: int | None
    error: str = ""


def scen_problem(graph: Graph, scen: Path, k: int, cost_model: CostModel) -> Problem:
    """The k-agent instance of a scen file: its first k rows, checked against the map."""
    from chronofleet.files.maps import load_scen
    from chronofleet.shared.mapformats import check_scen_on_graph

    rows = load_scen(scen, k)
    if len(rows) < k:
        raise ValueError(f"{scen.name} has only {len(rows)} rows, fewer than k={k}")
    check_scen_on_graph(rows, graph, scen.name)
    return Problem(graph, [Agent(str(i), r.start, r.goal) for i, r in enumerate(rows)], cost_model)


def bench_one(problem: Problem, planner: str, scen: str, time_limit: float, bound: float) -> MovingAIRow:
    run = run_planner(planner, problem, time_limit=time_limit)
    cm = problem.cost_model
    base = dict(map=problem.graph.name, scen=scen, k=len(problem.agents), planner=planner, wd=cm.wd, wp=cm.wp,
                time_limit_s=time_limit, planning_time_s=run.planning_time_s, lower_bound=round(bound, 6),
                error=run.error)
    if run.plan is None:
        return MovingAIRow(**base, success=False, timed_out=False, solved=0, conflicts=None, sum_of_costs=None,
                           soc_over_lb=None, makespan=None)
    report = audit(problem, run.plan)
    conflicts = sum(report.count(kind) for kind in ("vertex", "edge", "swap"))
    success = is_success(problem, run.plan, report)
    soc = run.plan.sum_of_costs
    planned = bool(run.plan.robots)  # with nobody planned there is no cost or makespan to show
    return MovingAIRow(**base, success=success, timed_out=run.timed_out, solved=len(run.plan.robots),
                       conflicts=conflicts, sum_of_costs=round(soc, 6) if planned else None,
                       soc_over_lb=soc / bound if success and bound > 0 else None,
                       makespan=run.plan.makespan if planned else None)


def table(rows: list[MovingAIRow]) -> str:
    body = []
    for r in rows:
        status = "yes" if r.success else ("time-out" if r.timed_out else "error" if r.error else "no")
        body.append([r.k, r.planner, status, f"{r.solved}/{r.k}", "-" if r.conflicts is None else r.conflicts,
                     format_seconds(r.planning_time_s), format_seconds(r.planning_time_s / r.k),
                     "-" if r.sum_of_costs is None else f"{r.sum_of_costs:.2f}", f"{r.lower_bound:.2f}",
                     "-" if r.soc_over_lb is None else f"{r.soc_over_lb:.4f}",
                     "-" if r.makespan is None else r.makespan])
    return markdown_table(["k", "Planner", "Success", "Planned", "Conflicts", "Planning Time", "Per Robot",
                           "Sum of Costs", "Lower Bound", "SoC / LB", "Makespan"], body)


def report(rows: list[MovingAIRow], map_path: Path, scen: Path, time_limit: float, cm: CostModel,
           graph: Graph, csv_path: Path) -> str:
    summary = []
    for planner in dict.fromkeys(r.planner for r in rows):
        mine = [r for r in rows if r.planner == planner]
        ratios = [r.soc_over_lb for r in mine if r.soc_over_lb is not None]
        summary.append([planner, f"{sum(r.success for r in mine)}/{len(mine)}",
                        format_seconds(statistics.median(r.planning_time_s for r in mine)),
                        f"{statistics.fmean(ratios):.4f}" if ratios else "-"])
    return "\n\n".join([
        f"# chronofleet on MovingAI {map_path.name} / {scen.name}",
        f"Generated by `chronofleet bench movingai` (bench/movingai.py); rows in `{csv_path.name}`. "
        f"The map has {len(graph)} nodes and {graph.edge_count()} directed edges; a k-agent instance is the "
        f"first k rows of the scen. Costs: wd={cm.wd:g}, wp={cm.wp:g}, wait {cm.wait_cost:g} per step. "
        f"Time limit {time_limit:g} s per planner call (time_limit= for planners that accept it). "
        "Success: every robot planned and the audit found nothing. Lower bound: sum of the robots' own "
        "unconstrained optimal costs.",
        "## Machine", machine_markdown(),
        "## Results", table(rows),
        "## Per planner", markdown_table(["Planner", "Successes", "Planning Time (median)", "SoC / LB (mean, solved)"],
                                         summary),
    ]) + "\n"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--map", required=True, help="MovingAI .map file")
    parser.add_argument("--scen", required=True, help="MovingAI .scen file for that map")
    parser.add_argument("--agents", default="50,100,200", help="comma-separated k (default %(default)s)")
    parser.add_argument("--planners", help="comma-separated planners (default: every registered planner)")
    parser.add_argument("--time-limit", type=float, default=DEFAULT_TIME_LIMIT,
                        help="seconds per planner call, for planners that accept time_limit= (default %(default)g)")
    parser.add_argument("--wd", type=float, default=0.2, help="weight of distance (default %(default)g)")
    parser.add_argument("--wp", type=float, default=0.8, help="weight of the turn penalty (default %(default)g)")
    parser.add_argument("--eight-connected", action="store_true", help="add diagonal moves (octile grid)")
    parser.add_argument("--out", help=f"output directory (default {RESULTS_DIR})")


def run(args: argparse.Namespace) -> int:
    """Plan every k with every planner; write CSV and markdown, print the table."""
    from rich.console import Console

    from chronofleet.files.maps import load_map

    began = time.perf_counter()
    console = Console(stderr=True)
    map_path, scen = Path(args.map), Path(args.scen)
    ks = parse_int_list(args.agents, "--agents")
    planners = parse_planner_list(args.planners)
    cm = CostModel(wd=args.wd, wp=args.wp)
    graph = load_map(map_path, eight_connected=args.eight_connected)
    rows: list[MovingAIRow] = []
    for k in ks:
        problem = scen_problem(graph, scen, k, cm)
        bound = lower_bound(problem)
        for planner in planners:
            with console.status(f"{graph.name} k={k}: {planner}"):
                row = bench_one(problem, planner, scen.name, args.time_limit, bound)
            rows.append(row)
            console.print(f"k={k} {planner}: {'ok' if row.success else 'failed'} in {row.planning_time_s:.2f} s"
                          + (f", SoC/LB {row.soc_over_lb:.4f}" if row.soc_over_lb else "")
                          + (f" ({row.error})" if row.error else ""))
    out = Path(args.out) if args.out else RESULTS_DIR
    stem = f"movingai_{graph.name}_{scen.stem.removeprefix(graph.name + '-')}"
    csv_path = write_csv(out / f"{stem}.csv", rows, MovingAIRow)
    md_path = out / f"{stem}.md"
    md_path.write_text(report(rows, map_path, scen, args.time_limit, cm, graph, csv_path))
    print(table(rows))
    print(f"rows: {csv_path}\ntables: {md_path}\nbench movingai took {time.perf_counter() - began:.1f} s")
    return 0


def main(argv: list[str] | None = None, prog: str = "chronofleet bench movingai") -> int:
    return run_command(argv, prog, __doc__, add_arguments, run)


if __name__ == "__main__":
    raise SystemExit(main())
