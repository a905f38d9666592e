"""``python -m chronofleet.bench.single_robot``: the single-robot search, readable against compiled.

The instance is issue 11's: MovingAI warehouse-10-20-10-2-1 with the first 200 robots of random
scen 1 (the copies in ``maps/``).  Each search plans one pass of ``reservation-dijkstra``: the
robots in scen order, each against the reservations of the ones before it, each path reserved
before the next robot is planned.  Both searches run the same pass on their own table, so the sums
of costs must come out equal (the compiled search is the readable one on arrays), and they are
checked to be.

Measured per pass: the time spent inside the search calls, the time spent reserving (for the
compiled search this includes keeping the table's sorted arrays up to date, which it needs), and
per robot the ratio readable / compiled.  The heuristic tables (one backward Dijkstra per goal,
cached) are computed before timing, for both alike, and reported on their own: they are the
same for both searches and, once the search is compiled, most of a first pass's time.  ``--repeats`` passes per search; medians are
reported.  The first-call compile time of the compiled search, and its load time from numba's
on-disk cache, are measured in fresh subprocesses with an empty cache directory.

Results go to ``bench/results/single_robot.md`` with the machine and the command.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from chronofleet.bench import MAPS_DIR, REPO_ROOT, RESULTS_DIR, machine_markdown, markdown_table, run_command
from chronofleet.shared.costs import CostModel
from chronofleet.shared.planners import compiled_search, safe_interval_search
from chronofleet.shared.planners.problem import Problem
from chronofleet.shared.planners.space_time_search import DEFAULT_EXPANSION_BUDGET
from chronofleet.shared.reservations import ReservationTable

SEARCHES = {"readable": safe_interval_search.plan_robot, "compiled": compiled_search.plan_robot}


@dataclass
class PassTimes:
    """One pass of one search: seconds per robot in the search and in reserving, and the costs."""

    search_s: list[float]
    reserve_s: list[float]
    costs: list[float | None]
    expansions: int

    @property
    def planned(self) -> int:
        return sum(c is not None for c in self.costs)

    @property
    def sum_of_costs(self) -> float:
        return sum(c for c in self.costs if c is not None)


def one_pass(problem: Problem, search, gap: int, budget: int) -> PassTimes:
    """Plan every robot in order against one table with ``search``, timing each call."""
    space = problem.space
    table = ReservationTable(space.graph, gap=gap)
    times = PassTimes([], [], [], 0)
    for agent in problem.agents:
        start, goal = problem.start_index(agent), problem.goal_index(agent)
        began = time.perf_counter()
        found = search(space, table, agent.id, start, goal, start_heading=agent.heading, expansion_budget=budget)
        times.search_s.append(time.perf_counter() - began)
        times.expansions += found.expansions
        began = time.perf_counter()
        if found.ok:
            table.reserve(agent.id, found.path)
        times.reserve_s.append(time.perf_counter() - began)
        times.costs.append(found.cost if found.ok else None)
    return times


FIRST_CALL_SCRIPT = """
import time
began = time.perf_counter()
from chronofleet.shared.costs import CostModel
from chronofleet.shared.graph import grid_from_passable
from chronofleet.shared.planners.compiled_search import plan_robot
from chronofleet.shared.reservations import ReservationTable
graph = grid_from_passable([[True] * 4 for _ in range(4)]).compile()
space = graph.search_space(CostModel())
imported = time.perf_counter()
plan_robot(space, ReservationTable(graph), "r", 0, graph.node_count - 1)
print(imported - began, time.perf_counter() - imported)
"""


def first_call_seconds() -> tuple[tuple[float, float], tuple[float, float]]:
    """(import, first call) seconds with an empty numba cache, then again with the cache it left."""
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        runs = []
        for _ in range(2):
            out = subprocess.run([sys.executable, "-c", FIRST_CALL_SCRIPT], cwd=REPO_ROOT, env=env,
                                 capture_output=True, text=True, check=True).stdout.split()
            runs.append((float(out[0]), float(out[1])))
    return runs[0], runs[1]


def report(args: argparse.Namespace, passes: dict[str, list[PassTimes]], compile_s, cached_s, heuristics_s: float,
           command: str) -> str:
    def median_total(name: str, attr: str) -> float:
        return statistics.median(sum(getattr(p, attr)) for p in passes[name])

    slow, fast = passes["readable"], passes["compiled"]
    per_robot = [statistics.median(r.search_s[i] for r in slow) / statistics.median(c.search_s[i] for c in fast)
                 for i in range(len(slow[0].search_s))]
    rows = []
    for name in SEARCHES:
        p = passes[name][0]
        rows.append([name, f"{p.planned}/{len(p.costs)}", f"{p.sum_of_costs:.4f}", p.expansions,
                     f"{median_total(name, 'search_s'):.3f}", f"{median_total(name, 'reserve_s'):.3f}",
                     f"{1000 * statistics.median(statistics.median(x.search_s[i] for x in passes[name]) for i in range(len(p.search_s))):.2f}"])
    speedup_total = median_total("readable", "search_s") / median_total("compiled", "search_s")
    with_upkeep = ((median_total("readable", "search_s") + median_total("readable", "reserve_s"))
                   / (median_total("compiled", "search_s") + median_total("compiled", "reserve_s")))
    with_tables = ((median_total("readable", "search_s") + heuristics_s)
                   / (median_total("compiled", "search_s") + heuristics_s))
    same = all(abs(a - b) < 1e-9 if a is not None and b is not None else a is b
               for a, b in zip(slow[0].costs, fast[0].costs))
    return "\n".join([
        "# The single-robot search: readable against compiled",
        "",
        f"Command: `{command}`",
        "",
        machine_markdown(),
        f"- **numba**: {compiled_search.numba_version()}",
        f"- **load average** (1, 5, 15 min) at the end: {', '.join(f'{x:.1f}' for x in os.getloadavg())} "
        "(the machine is shared: the ratio moves with the load, the readable search suffering more)",
        "",
        f"Instance: MovingAI {args.map} with the first {args.agents} robots of random scen {args.scen}; "
        f"cost model wd={args.wd:g}, wp={args.wp:g}, gap={args.gap}.  One pass of reservation-dijkstra "
        f"(robots in scen order, each path reserved before the next robot plans), {args.repeats} passes "
        "per search, medians.  Heuristic tables computed before timing.",
        "",
        markdown_table(["search", "planned", "sum of costs", "expansions", "search s (pass)",
                        "reserve s (pass)", "median ms per robot"], rows),
        "",
        f"- **speed-up of the search, whole pass: {speedup_total:.1f}x**; "
        f"with reserving (the compiled search's table upkeep included): {with_upkeep:.1f}x",
        f"- the heuristic tables of the {args.agents} goals (cost-to-go and excess, Dial's buckets, the same for "
        f"both searches, computed once per goal and cached): {heuristics_s:.3f} s; search and tables together: "
        f"{with_tables:.1f}x",
        f"- per robot (readable / compiled): median {statistics.median(per_robot):.1f}x, "
        f"min {min(per_robot):.1f}x, max {max(per_robot):.1f}x",
        f"- same cost for every robot: {'yes' if same else 'NO'}",
        (f"- first call of the compiled search with an empty numba cache: import {compile_s[0]:.2f} s, "
         f"first search {compile_s[1]:.2f} s (compiling); with the on-disk cache it left: import "
         f"{cached_s[0]:.2f} s, first search {cached_s[1]:.2f} s" if compile_s and cached_s
         else "- first call with an empty numba cache: not measured (--no-compile-time)"),
        "",
    ])


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--map", default="warehouse-10-20-10-2-1", help="MovingAI map in maps/ (default %(default)s)")
    parser.add_argument("--scen", type=int, default=1, help="random scen number (default %(default)s)")
    parser.add_argument("--agents", type=int, default=200, help="robots, the scen's first rows (default %(default)s)")
    parser.add_argument("--repeats", type=int, default=3, help="passes per search (default %(default)s)")
    parser.add_argument("--gap", type=int, default=0, choices=(0, 1), help="the table's gap (default %(default)s)")
    parser.add_argument("--wd", type=float, default=0.2, help="weight of distance (default %(default)g)")
    parser.add_argument("--wp", type=float, default=0.8, help="turn penalty weight (default %(default)g)")
    parser.add_argument("--out", help="results directory (default bench/results)")
    parser.add_argument("--no-compile-time", action="store_true",
                        help="leave out measuring the first call with an empty cache (two fresh processes)")


def run(args: argparse.Namespace) -> int:
    from chronofleet.bench.movingai import scen_problem
    from chronofleet.files.maps import load_map

    if args.repeats < 1 or args.agents < 1:
        raise SystemExit("--repeats and --agents must be at least 1")
    map_path, scen_path = MAPS_DIR / f"{args.map}.map", MAPS_DIR / f"{args.map}-random-{args.scen}.scen"
    for path in (map_path, scen_path):
        if not path.exists():
            raise SystemExit(f"no such file: {path}")
    problem = scen_problem(load_map(map_path), scen_path, args.agents, CostModel(wd=args.wd, wp=args.wp))
    space = problem.space
    began = time.perf_counter()
    for agent in problem.agents:  # the map's heuristic tables, for both searches alike
        space.cost_to_go(problem.goal_index(agent))
        space.excess_to_go(problem.goal_index(agent))
    heuristics_s = time.perf_counter() - began
    compile_s, cached_s = (None, None) if args.no_compile_time else first_call_seconds()
    compiled_search.plan_robot(space, ReservationTable(space.graph), "warm-up", 0, 0)  # load from the cache
    passes: dict[str, list[PassTimes]] = {name: [] for name in SEARCHES}
    for r in range(args.repeats):
        for name, search in SEARCHES.items():
            p = one_pass(problem, search, args.gap, DEFAULT_EXPANSION_BUDGET)
            passes[name].append(p)
            print(f"pass {r + 1} {name}: {p.planned}/{len(p.costs)} planned, SOC {p.sum_of_costs:.4f}, "
                  f"search {sum(p.search_s):.3f} s, reserve {sum(p.reserve_s):.3f} s", flush=True)
    command = "python -m chronofleet.bench.single_robot " + " ".join(sys.argv[1:])
    text = report(args, passes, compile_s, cached_s, heuristics_s, command.strip())
    out = Path(args.out) if args.out else RESULTS_DIR
    out.mkdir(parents=True, exist_ok=True)
    (out / "single_robot.md").write_text(text)
    print(text)
    socs = {name: passes[name][0].sum_of_costs for name in SEARCHES}
    if abs(socs["readable"] - socs["compiled"]) > 1e-6:
        print(f"sums of costs differ: {socs}", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None, prog: str = "python -m chronofleet.bench.single_robot") -> int:
    return run_command(argv, prog, __doc__, add_arguments, run)


if __name__ == "__main__":
    sys.exit(main())
