"""``python -m chronofleet.bench.peers``: chronofleet's planners side by side with LaCAM3 and pypibt.

The peers are public planners kept outside the project (``../shared/peers``, see its README):
LaCAM3 (Okumura 2024, C++, the state of the art for one-shot MAPF on grids) and pypibt (PIBT
in Python).  They are yardsticks: when they are not there (a user's checkout), their rows are
skipped with a note and chronofleet's planners run alone.

Instances are MovingAI maps and random scens (a k-agent instance is the first k rows), taken
from ``../shared/benchmarks/movingai`` when present, else from the copies in ``maps/``.
``--preset issue`` runs the instances of issue 11's table; ``--preset sweep`` every map at
k = 100, 200, 400 where the map holds them, scens 1-5; ``--maps/--agents/--scens`` pick others.

Every plan is audited by :mod:`chronofleet.shared.audit` on chronofleet's 4-connected grid of the map,
whoever made it (the peers' MAPF rules are the audit's on unit grids: no two robots on a cell,
no swaps).  Reported per run: solved (every robot at its goal and no finding), planning time
(each planner's own measurement: LaCAM3's ``comp_time``, chronofleet's ``planning_time_s``,
which leaves out building the map's search space once, as a running coordinator has it; pypibt
the wall time of its call), SOC in steps (each robot's arrival step, summed) over the sum of
the robots' 4-connected BFS distances, and the makespan.  chronofleet plans with its own
objective (turn penalties, ``--wd``/``--wp``), the peers with unit steps; SOC is counted in
steps for all.  One planner runs at a time, one thread each (LaCAM3 ``--no-multi-thread``).

Runs are appended to ``bench/results/peers.csv`` as they finish, so an interrupted run resumes
where it stopped (``--fresh`` starts over); ``bench/results/peers.md`` is rewritten from all
rows at the end (``--report-only`` rewrites it alone), with the notes of every run so far
(``peers-notes.txt``: peers skipped, instances a map cannot hold).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

from chronofleet.bench import (
    MAPS_DIR,
    REPO_ROOT,
    RESULTS_DIR,
    csv_cells,
    csv_columns,
    format_seconds,
    from_csv_cells,
    machine_markdown,
    markdown_table,
    parse_int_list,
    run_command,
    run_planner,
)
from chronofleet.shared.audit import audit_plan
from chronofleet.shared.costs import CostModel
from chronofleet.shared.graph import Graph
from chronofleet.shared.planners import Problem, get_planner

DEFAULT_TIME_LIMIT = 30.0
CHRONOFLEET_PLANNERS = ("reservation-dijkstra", "lacam")
PEERS = ("lacam3", "pypibt")

ISSUE_INSTANCES: list[tuple[str, tuple[int, ...], tuple[int, ...]]] = [
    ("warehouse-10-20-10-2-1", (200, 400, 600, 1000), (1, 2, 3, 4, 5)),
    ("room-32-32-4", (200,), (1, 2, 3)),
    ("room-32-32-4", (300,), (1,)),
    ("random-32-32-20", (400,), (1,)),
    ("maze-32-32-2", (200, 300), (1,)),
    ("den520d", (600,), (1,)),
]
"""The instances of issue 11's table: (map, k values, scens)."""
SWEEP_AGENTS = (100, 200, 400)
SWEEP_SCENS = (1, 2, 3, 4, 5)


@dataclass
class PeerRow:
    """One planner on one instance."""

    map: str
    scen: int
    k: int
    planner: str
    time_limit_s: float
    solved: bool
    planned: int
    findings: int | None
    time_s: float | None
    soc: int | None
    lower_bound: int
    soc_over_lb: float | None
    makespan: int | None
    note: str = ""

    @property
    def key(self) -> tuple:
        return (self.map, self.scen, self.k, self.planner, self.time_limit_s)


# -- where things are -----------------------------------------------------------------------

def find_shared(explicit: str | None) -> Path | None:
    """The shared folder next to the checkout (``../shared``; a worktree's ``../../shared``)."""
    if explicit:
        return Path(explicit)
    for candidate in (REPO_ROOT.parent / "shared", REPO_ROOT.parent.parent / "shared"):
        if (candidate / "peers").is_dir() or (candidate / "benchmarks").is_dir():
            return candidate
    return None


def benchmark_files(shared: Path | None, map_name: str, scen: int) -> tuple[Path, Path] | None:
    """The map and scen files of an instance: the shared benchmark set, else the copies in maps/."""
    places = []
    if shared is not None:
        root = shared / "benchmarks" / "movingai"
        places.append((root / "maps", root / "scen-random"))
    places.append((MAPS_DIR, MAPS_DIR))
    for maps, scens in places:
        m, s = maps / f"{map_name}.map", scens / f"{map_name}-random-{scen}.scen"
        if m.exists() and s.exists():
            return m, s
    return None


def lacam3_binary(shared: Path | None, build_dir: str | None) -> tuple[Path | None, str]:
    """Build LaCAM3 once with the peers' script (it keeps the build) and return the binary."""
    if shared is None or not (shared / "peers" / "build-lacam3.sh").exists():
        return None, "LaCAM3 skipped: no ../shared/peers/build-lacam3.sh next to this checkout"
    script = shared / "peers" / "build-lacam3.sh"
    out = build_dir or str(Path(tempfile.gettempdir()) / "lacam3-build")
    try:
        done = subprocess.run(["bash", str(script), out], capture_output=True, text=True, timeout=900)
    except (OSError, subprocess.SubprocessError) as exc:
        return None, f"LaCAM3 skipped: building it failed ({exc})"
    binary = Path(done.stdout.strip().splitlines()[-1]) if done.stdout.strip() else None
    if done.returncode != 0 or binary is None or not binary.exists():
        return None, f"LaCAM3 skipped: building it failed (see {out}/build.log)"
    return binary, ""


# -- instances ------------------------------------------------------------------------------

@dataclass
class Instance:
    map_name: str
    map_path: Path
    scen_path: Path
    scen: int
    k: int


def scen_rows(path: Path) -> int:
    return sum(1 for line in path.read_text().splitlines()[1:] if line.strip())


def chosen_instances(args: argparse.Namespace, shared: Path | None) -> tuple[list[Instance], list[str]]:
    """The instances to run and notes on those left out (missing files, too few scen rows)."""
    if args.maps:
        scens = tuple(parse_int_list(args.scens, "--scens"))
        plan = [(m.strip(), tuple(parse_int_list(args.agents, "--agents")), scens)
                for m in args.maps.split(",") if m.strip()]
    elif args.preset == "issue":
        plan = ISSUE_INSTANCES
    else:
        names = sorted({p.stem for p in ((shared / "benchmarks" / "movingai" / "maps").glob("*.map")
                                         if shared else MAPS_DIR.glob("*.map"))})
        plan = [(name, SWEEP_AGENTS, SWEEP_SCENS) for name in names]
    found, notes = [], []
    for name, ks, scens in plan:
        missing, too_few = [], {}
        for scen in scens:
            files = benchmark_files(shared, name, scen)
            if files is None:
                missing.append(scen)
                continue
            rows = scen_rows(files[1])
            for k in ks:
                if k > rows:
                    too_few.setdefault(rows, set()).add(k)
                    continue
                found.append(Instance(name, files[0], files[1], scen, k))
        if missing:
            notes.append(f"{name}: no map or scen file for scen {', '.join(map(str, missing))}, skipped")
        for rows, big in sorted(too_few.items()):
            notes.append(f"{name}: its scens have {rows} rows, too few for k = {', '.join(map(str, sorted(big)))}")
    return found, notes


def bfs_lower_bound(graph: Graph, problem: Problem) -> tuple[int, int]:
    """Sum and largest of the robots' 4-connected BFS distances (steps) to their goals."""
    c = graph.compile()
    V = c.node_count
    reverse = csr_matrix((np.ones(c.edge_count), (c.edge_target, c.edge_source)), shape=(V, V))
    goals = [c.node_index[a.goal] for a in problem.agents]
    distance = shortest_path(reverse, unweighted=True, directed=True, indices=goals)
    own = [int(distance[i][c.node_index[a.start]]) for i, a in enumerate(problem.agents)]
    return sum(own), max(own, default=0)


# -- running one planner --------------------------------------------------------------------

def plan_document(problem: Problem, planner: str, paths: list[list[str]]) -> dict:
    """A chronofleet plan document of a peer's paths, each cut after its last arrival."""
    robots = []
    for agent, path in zip(problem.agents, paths):
        last = len(path) - 1
        while last > 0 and path[last - 1] == path[last]:
            last -= 1
        robots.append({"id": agent.id, "start": agent.start, "goal": agent.goal, "path": path[: last + 1],
                       "cost": 0.0})
    return {"format": "chronofleet-plan", "version": 1, "map": problem.graph.name, "planner": planner,
            "start_step": 0, "cost_model": {}, "stats": {}, "robots": robots, "unplanned": []}


def run_chronofleet(name: str, problem: Problem, limit: float, refine: float) -> tuple[dict | None, float | None, str]:
    run = run_planner(name, problem, time_limit=limit, refine_time=refine)
    if run.plan is None:
        return None, None, run.error
    stats = run.plan.stats
    note = ""
    if stats.get("completed_by"):
        note = f"completed by {stats['completed_by']} (the paper's method planned {stats['best_attempt_planned']})"
    elif run.plan.unplanned:
        note = run.plan.unplanned[0].reason[:120]
    return run.plan.to_dict(), run.planning_time_s, note


def run_lacam3(binary: Path, inst: Instance, problem: Problem, limit: float) -> tuple[dict | None, float | None, str]:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "result.txt"
        try:
            subprocess.run([str(binary), "-m", str(inst.map_path), "-i", str(inst.scen_path), "-N", str(inst.k),
                            "-t", f"{limit:g}", "-o", str(out), "-v", "0", "--no-multi-thread", "--no-star"],
                           capture_output=True, text=True, timeout=limit + 60, check=False)
        except subprocess.TimeoutExpired:
            return None, None, "did not stop at its time limit"
        if not out.exists():
            return None, None, "wrote no result"
        seconds, paths = parse_lacam3_result(out.read_text(), inst.k)
    if paths is None:
        return None, seconds, "no solution within the time limit"
    return plan_document(problem, "lacam3", paths), seconds, ""


def parse_lacam3_result(text: str, k: int) -> tuple[float, list[list[str]] | None]:
    """LaCAM3's result file: the first solution's time (s) and each agent's cells as "x,y" ids."""
    fields: dict[str, str] = {}
    steps: list[list[str]] = []
    in_solution = False
    for line in text.splitlines():
        if in_solution:
            _, _, cells = line.partition(":")
            steps.append([f"{x},{y}" for x, y in (c.strip("()").split(",")
                                                  for c in cells.strip().rstrip(",").split("),(") if c)])
        elif line.startswith("solution="):
            in_solution = True
        else:
            key, _, value = line.partition("=")
            fields[key] = value
    seconds = float(fields.get("comp_time_initial_solution", fields.get("comp_time", "0"))) / 1000
    if fields.get("solved") != "1" or not steps:
        return seconds, None
    return seconds, [[step[i] for step in steps] for i in range(k)]


PYPIBT_CALL = """
import json, sys, time
sys.path.insert(0, sys.argv[1])
from pypibt import PIBT, get_grid, get_scenario
grid = get_grid(sys.argv[2]); starts, goals = get_scenario(sys.argv[3], int(sys.argv[4]))
began = time.perf_counter()
configs = PIBT(grid, starts, goals, seed=0).run(max_timestep=int(sys.argv[5]))
print(json.dumps({"seconds": time.perf_counter() - began, "configs": configs}))
"""


def run_pypibt(peers: Path, inst: Instance, problem: Problem, limit: float, max_steps: int) -> tuple[dict | None, float | None, str]:
    try:
        done = subprocess.run([sys.executable, "-c", PYPIBT_CALL, str(peers / "pypibt"), str(inst.map_path),
                               str(inst.scen_path), str(inst.k), str(max_steps)],
                              capture_output=True, text=True, timeout=limit, check=False)
    except subprocess.TimeoutExpired:
        return None, None, f"not done within {limit:g} s"
    if done.returncode != 0:
        return None, None, f"failed: {done.stderr.strip().splitlines()[-1] if done.stderr.strip() else done.returncode}"
    result = json.loads(done.stdout)
    configs = result["configs"]
    paths = [[f"{c[i][1]},{c[i][0]}" for c in configs] for i in range(inst.k)]
    if any(path[-1] != agent.goal for path, agent in zip(paths, problem.agents)):
        return None, result["seconds"], f"not every robot on its goal after {max_steps} steps (PIBT is incomplete)"
    return plan_document(problem, "pypibt", paths), result["seconds"], ""


def measured(inst: Instance, planner: str, limit: float, graph: Graph, lower: int,
             doc: dict | None, seconds: float | None, note: str) -> PeerRow:
    base = dict(map=inst.map_name, scen=inst.scen, k=inst.k, planner=planner, time_limit_s=limit,
                time_s=None if seconds is None else round(seconds, 4), lower_bound=lower, note=note)
    if doc is None:
        return PeerRow(**base, solved=False, planned=0, findings=None, soc=None, soc_over_lb=None, makespan=None)
    report = audit_plan(graph, doc)
    planned = len(doc["robots"])
    solved = report.ok and planned == inst.k and not doc.get("unplanned")
    arrivals = [len(r["path"]) - 1 for r in doc["robots"]]
    soc = sum(arrivals) if solved else None
    return PeerRow(**base, solved=solved, planned=planned, findings=len(report.findings), soc=soc,
                   soc_over_lb=None if soc is None or lower == 0 else round(soc / lower, 4),
                   makespan=max(arrivals, default=0) if solved else None)


# -- the results file -----------------------------------------------------------------------

def read_rows(path: Path) -> list[PeerRow]:
    if not path.exists():
        return []
    with path.open(newline="") as f:
        return [from_csv_cells(PeerRow, cells) for cells in csv.DictReader(f)]


def append_row(path: Path, row: PeerRow) -> None:
    new = not path.exists()
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=csv_columns(PeerRow), lineterminator="\n")
        if new:
            writer.writeheader()
        writer.writerow(csv_cells(row))
        f.flush()
        os.fsync(f.fileno())


def summary(rows: list[PeerRow]) -> str:
    """One line per (map, k, planner): solved, median time and SOC/LB and makespan of the solved."""
    groups: dict[tuple, list[PeerRow]] = {}
    for r in rows:
        groups.setdefault((r.map, r.k, r.planner), []).append(r)
    order = {p: i for i, p in enumerate(CHRONOFLEET_PLANNERS + PEERS)}
    body = []
    for (name, k, planner) in sorted(groups, key=lambda g: (g[0], g[1], order.get(g[2], 99), g[2])):
        runs = groups[(name, k, planner)]
        ok = [r for r in runs if r.solved]
        times = [r.time_s for r in ok if r.time_s is not None]
        findings = sum(r.findings or 0 for r in runs)
        body.append([name, k, planner, f"{len(ok)}/{len(runs)}",
                     format_seconds(statistics.median(times)) if times else "-",
                     f"{statistics.median(r.soc_over_lb for r in ok):.2f}" if ok else "-",
                     f"{statistics.median(r.makespan for r in ok):.0f}" if ok else "-",
                     findings, "; ".join(sorted({r.note for r in runs if r.note and not r.solved}))[:160]])
    return markdown_table(["map", "k", "planner", "solved", "time (median)", "SOC / LB (median)",
                           "makespan (median)", "audit findings", "why not solved"], body)


def overall(rows: list[PeerRow]) -> str:
    """Per planner over every instance run: solved, and against LaCAM3 where both solved."""
    reference = {(r.map, r.scen, r.k): r for r in rows if r.planner == "lacam3" and r.solved}
    planners = [p for p in CHRONOFLEET_PLANNERS + PEERS if any(r.planner == p for r in rows)]
    planners += sorted({r.planner for r in rows} - set(planners))
    body = []
    for planner in planners:
        runs = [r for r in rows if r.planner == planner]
        ok = [r for r in runs if r.solved]
        both = [(r, reference[(r.map, r.scen, r.k)]) for r in ok if (r.map, r.scen, r.k) in reference]
        time_ratio = [r.time_s / max(ref.time_s, 1e-3) for r, ref in both if r.time_s is not None and ref.time_s]
        soc_ratio = [r.soc / ref.soc for r, ref in both if ref.soc]
        body.append([planner, len(runs), f"{len(ok)} ({100 * len(ok) / len(runs):.1f} %)",
                     format_seconds(statistics.median(r.time_s for r in ok if r.time_s is not None)) if ok else "-",
                     len(both), f"{statistics.median(time_ratio):.2f}" if time_ratio else "-",
                     f"{statistics.median(soc_ratio):.3f}" if soc_ratio else "-"])
    return markdown_table(["planner", "instances", "solved", "time (median)", "solved by LaCAM3 too",
                           "time / LaCAM3's (median)", "SOC / LaCAM3's (median)"], body)


def report(rows: list[PeerRow], notes: list[str], cm: CostModel, refine: float) -> str:
    return "\n\n".join([
        "# chronofleet against LaCAM3 and pypibt",
        "Generated by `python -m chronofleet.bench.peers` (bench/peers.py) from every run in `peers.csv` (the runs are "
        "listed in the notes at the end). A k-agent instance is the "
        "first k rows of a MovingAI random scen on the 4-connected grid. Solved: every robot on its goal and "
        "the independent audit found nothing. Time: each planner's own measurement of its first solution "
        "(chronofleet leaves out building the map's search space, done once per map; LaCAM3 "
        "`comp_time_initial_solution`, `--no-star --no-multi-thread`; pypibt the wall time of its call). "
        "SOC: arrival steps summed, over the sum of 4-connected BFS distances. "
        f"chronofleet plans with its own objective (wd={cm.wd:g}, wp={cm.wp:g}, wait {cm.wait_cost:g} per "
        f"step); `lacam` returns its first solution (refine {refine:g} s). Medians are over the solved runs.",
        "## Machine", machine_markdown(),
        "## Over all instances", overall(rows),
        "## Per map and k", summary(rows),
        *(["## Notes", "\n".join(f"* {n}" for n in notes)] if notes else []),
    ]) + "\n"


# -- the command ----------------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", choices=("issue", "sweep"), default="issue",
                        help="issue: the instances of issue 11's table; sweep: every map at k = 100, 200, 400, "
                             "scens 1-5 (default %(default)s)")
    parser.add_argument("--maps", help="comma-separated map names instead of a preset (with --agents, --scens)")
    parser.add_argument("--agents", default="100,200,400", help="with --maps: comma-separated k (default %(default)s)")
    parser.add_argument("--scens", default="1", help="with --maps: comma-separated scen numbers (default %(default)s)")
    parser.add_argument("--planners", default=",".join(CHRONOFLEET_PLANNERS + PEERS),
                        help="comma-separated chronofleet planners and peers (default %(default)s)")
    parser.add_argument("--time-limit", type=float, default=DEFAULT_TIME_LIMIT,
                        help="seconds per planner call (default %(default)g)")
    parser.add_argument("--refine", type=float, default=0.0,
                        help="lacam: seconds of improvement after its first solution (default %(default)g)")
    parser.add_argument("--wd", type=float, default=0.2, help="chronofleet's weight of distance (default %(default)g)")
    parser.add_argument("--wp", type=float, default=0.8, help="chronofleet's turn penalty weight (default %(default)g)")
    parser.add_argument("--shared", help="the shared folder with peers/ and benchmarks/ (default: ../shared)")
    parser.add_argument("--lacam3-build", help="where LaCAM3 is built, once (default: <tmp>/lacam3-build)")
    parser.add_argument("--out", help=f"output directory (default {RESULTS_DIR})")
    parser.add_argument("--fresh", action="store_true", help="start over instead of resuming from peers.csv")
    parser.add_argument("--report-only", action="store_true", help="only rewrite peers.md from peers.csv")


def run(args: argparse.Namespace) -> int:
    began = time.perf_counter()
    from chronofleet.bench.movingai import scen_problem
    from chronofleet.files.maps import load_map

    shared = find_shared(args.shared)
    names = [n.strip() for n in args.planners.split(",") if n.strip()]
    for n in names:
        if n not in PEERS:
            get_planner(n)  # an unknown name is a ValueError with the choices
    out = Path(args.out) if args.out else RESULTS_DIR
    csv_path, md_path = out / "peers.csv", out / "peers.md"
    if args.fresh:
        for old in (csv_path, out / "peers-notes.txt"):
            if old.exists():
                old.unlink()
    rows = read_rows(csv_path)
    done = {r.key for r in rows}
    instances, notes = chosen_instances(args, shared)
    notes_path = out / "peers-notes.txt"
    if args.report_only:
        instances, notes = [], []
    binary, why = (lacam3_binary(shared, args.lacam3_build) if "lacam3" in names and instances else (None, ""))
    if why:
        notes.append(why)
    has_pypibt = shared is not None and (shared / "peers" / "pypibt" / "pypibt").is_dir()
    if "pypibt" in names and not has_pypibt and instances:
        notes.append("pypibt skipped: no ../shared/peers/pypibt next to this checkout")
    cm = CostModel(wd=args.wd, wp=args.wp)
    graphs: dict[str, Graph] = {}
    for inst in instances:
        graph = graphs.get(inst.map_name)
        if graph is None:
            graph = graphs[inst.map_name] = load_map(inst.map_path)
        problem = scen_problem(graph, inst.scen_path, inst.k, cm)
        lower, longest = bfs_lower_bound(graph, problem)
        for name in names:
            if (inst.map_name, inst.scen, inst.k, name, args.time_limit) in done:
                continue
            if name == "lacam3":
                if binary is None:
                    continue
                doc, seconds, note = run_lacam3(binary, inst, problem, args.time_limit)
            elif name == "pypibt":
                if not has_pypibt:
                    continue
                doc, seconds, note = run_pypibt(shared / "peers", inst, problem, args.time_limit,
                                                max(1000, 4 * longest))
            else:
                doc, seconds, note = run_chronofleet(name, problem, args.time_limit, args.refine)
            row = measured(inst, name, args.time_limit, graph, lower, doc, seconds, note)
            append_row(csv_path, row)
            rows.append(row)
            print(f"{inst.map_name} k={inst.k} scen {inst.scen} {name}: "
                  f"{'solved' if row.solved else 'not solved'}"
                  + (f" in {row.time_s:.2f} s" if row.time_s is not None else "")
                  + (f", SOC/LB {row.soc_over_lb:.2f}, makespan {row.makespan}" if row.solved else "")
                  + (f" ({row.note})" if row.note else ""), flush=True)
    command = "python -m chronofleet.bench.peers " + " ".join(sys.argv[1:]) if sys.argv[1:] else "python -m chronofleet.bench.peers"
    if not args.report_only:
        notes.insert(0, f"run: `{command}`")
    known = notes_path.read_text().splitlines() if notes_path.exists() else []
    notes = list(dict.fromkeys(known + notes))
    notes_path.parent.mkdir(parents=True, exist_ok=True)
    notes_path.write_text("".join(n + "\n" for n in notes))
    md_path.parent.mkdir(parents=True, exist_ok=True)
    md_path.write_text(report(rows, notes, cm, args.refine))
    print(summary(rows))
    for n in notes:
        print(f"note: {n}")
    print(f"rows: {csv_path}\ntables: {md_path}\nbench peers took {time.perf_counter() - began:.0f} s")
    return 0


def main(argv: list[str] | None = None, prog: str = "python -m chronofleet.bench.peers") -> int:
    return run_command(argv, prog, __doc__, add_arguments, run)


if __name__ == "__main__":
    raise SystemExit(main())
