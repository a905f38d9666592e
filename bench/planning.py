"""``make bench`` (``python -m chronofleet.bench.planning``): planning time per robot and in total, every planner.

What it measures (the issue's spec): planning time for k = 5, 10, 25, 50 robots on the five paper
maps (random start/goal pairs >= 15 hops apart, seeds 0..N-1, medians over the seeds), and on the
MovingAI warehouse-10-20-10-2-1 map with the first 100 and 200 rows of its random-1 scen, for
every registered planner with the paper's weights (wd=0.2, wp=0.8).

Rules that keep a full run near a quarter of an hour on two cores:

* every planner call gets ``time_limit=`` (default 30 s) if its signature accepts it;
* CBS runs only up to k = 25 (``--max-k cbs=25``): beyond that it is skipped and the table says so;
* once more than half of a (map, k) cell's seeds timed out, its median is a time-out whatever
  the other seeds give, so the remaining seeds are skipped, and so are the larger k on that
  map for that planner (more robots on the same map are not easier);
* the MovingAI instance is fixed by the scen (no seeds), so it is planned once per planner
  (``--movingai-repeats``).

The median is over every run of a cell, failures and time-outs included (a time-out counts as
the time it used); how many runs succeeded is shown next to it.  The map's search space is
built before the clock starts and the heuristic cache is emptied before every call (see
:mod:`bench`).  Ratios compare the paper's method with each baseline on the same instances:
``reservation-dijkstra / X`` is the median time of the paper's method over the median time of X
(below 1: the paper's method is faster).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

from chronofleet.bench import (
    MAPS_DIR,
    MIN_DISTANCE,
    PAPER_MAPS,
    PAPER_METHOD,
    RESULTS_DIR,
    ROBOT_COUNTS,
    PlannerRun,
    format_seconds,
    machine_markdown,
    markdown_table,
    parse_int_list,
    parse_planner_list,
    run_command,
    run_planner,
    write_csv,
)
from chronofleet.bench.metrics import is_success
from chronofleet.shared.costs import CostModel
from chronofleet.shared.graph import Graph
from chronofleet.shared.instances import random_agents
from chronofleet.shared.planners import Problem

MOVINGAI_MAP = MAPS_DIR / "warehouse-10-20-10-2-1.map"
MOVINGAI_SCEN = MAPS_DIR / "warehouse-10-20-10-2-1-random-1.scen"
MOVINGAI_AGENTS = (100, 200)


@dataclass
class TimingRow:
    """One planner call (or one skipped call, with the reason in ``note``)."""

    map: str
    k: int
    seed: int
    planner: str
    status: str  # ok | failed | timeout | error | skipped
    solved: int
    planning_time_s: float | None
    per_robot_ms: float | None
    wall_time_s: float | None
    time_limit_s: float
    note: str = ""


@dataclass(frozen=True)
class Cell:
    """One (map, k) instance set: the seeds' problems, built lazily in the same order for all planners."""

    label: str
    graph: Graph
    k: int
    seeds: tuple[int, ...]
    scen: Path | None = None

    def problem(self, seed: int, cost_model: CostModel) -> Problem:
        if self.scen is not None:
            from chronofleet.bench.movingai import scen_problem

            return scen_problem(self.graph, self.scen, self.k, cost_model)
        return Problem(self.graph, random_agents(self.graph, self.k, seed=seed, min_distance=MIN_DISTANCE), cost_model)


def parse_max_k(text: str) -> dict[str, int]:
    """``"cbs=25,whca=50"`` -> {"cbs": 25, "whca": 50}."""
    limits = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        name, _, value = part.partition("=")
        try:
            limits[name.strip()] = int(value)
        except ValueError:
            raise ValueError(f"--max-k: expected NAME=K, got {part!r}") from None
    return limits


def status_of(problem: Problem, run: PlannerRun) -> str:
    """ok, failed (unplanned robots or audit findings), timeout, or error (the planner raised)."""
    if run.plan is None:
        return "error"
    if run.timed_out:
        return "timeout"
    return "ok" if is_success(problem, run.plan) else "failed"


def bench_cell(cell: Cell, planner: str, cost_model: CostModel, time_limit: float,
               progress: "Progress") -> list[TimingRow]:
    """The planner on every seed of the cell, stopping once the median is sure to be a time-out."""
    rows: list[TimingRow] = []
    timeouts = 0
    for seed in cell.seeds:
        if timeouts > len(cell.seeds) / 2:
            rows.append(TimingRow(cell.label, cell.k, seed, planner, "skipped", 0, None, None, None, time_limit,
                                  "more than half of the seeds timed out"))
            continue
        progress.show(f"{cell.label} k={cell.k} seed={seed} {planner}")
        problem = cell.problem(seed, cost_model)
        run = run_planner(planner, problem, time_limit=time_limit)
        status = status_of(problem, run)
        timeouts += status == "timeout"
        solved = len(run.plan.robots) if run.plan is not None else 0
        rows.append(TimingRow(cell.label, cell.k, seed, planner, status, solved, round(run.planning_time_s, 6),
                              round(1000 * run.planning_time_s / cell.k, 4), round(run.wall_time_s, 6), time_limit,
                              run.error))
        progress.done(rows[-1])
    return rows


def skipped(cell: Cell, planner: str, time_limit: float, why: str) -> list[TimingRow]:
    return [TimingRow(cell.label, cell.k, s, planner, "skipped", 0, None, None, None, time_limit, why) for s in cell.seeds]


def bench_all(cells: Sequence[Cell], planners: Sequence[str], max_k: dict[str, int], cost_model: CostModel,
              time_limit: float, progress: "Progress") -> list[TimingRow]:
    rows: list[TimingRow] = []
    given_up: dict[tuple[str, str], int] = {}  # (planner, map) -> k at which it timed out
    for cell in cells:
        for planner in planners:
            limit = max_k.get(planner)
            if limit is not None and cell.k > limit:
                rows += skipped(cell, planner, time_limit, f"k > {limit} (--max-k)")
                continue
            if (planner, cell.label) in given_up:
                rows += skipped(cell, planner, time_limit, f"timed out at k={given_up[(planner, cell.label)]}")
                continue
            mine = bench_cell(cell, planner, cost_model, time_limit, progress)
            rows += mine
            ran = [r for r in mine if r.status != "skipped"]
            if sum(r.status == "timeout" for r in ran) > len(cell.seeds) / 2:
                given_up[(planner, cell.label)] = cell.k
    return rows


class Progress:
    """One status line on stderr while it runs (rich when available and on a terminal)."""

    def __init__(self, total: int):
        from rich.console import Console

        self.console = Console(stderr=True)
        self.total = total
        self.count = 0
        self.status = self.console.status("")
        self.status.start()

    def show(self, what: str) -> None:
        self.status.update(f"[{self.count}/{self.total}] {what}")

    def done(self, row: TimingRow) -> None:
        self.count += 1
        if row.status in ("timeout", "error"):
            self.console.print(f"  {row.planner} on {row.map} k={row.k} seed={row.seed}: {row.status} "
                               f"{row.note}".rstrip())

    def close(self) -> None:
        self.status.stop()


# -- the report -----------------------------------------------------------------------------

@dataclass(frozen=True)
class Summary:
    """A planner's runs in one cell: the medians, and how many ran and succeeded."""

    runs: int
    ok: int
    timeouts: int
    median_s: float | None
    median_per_robot_ms: float | None
    skipped_note: str

    @property
    def timed_out(self) -> bool:
        """The median is a time-out: the true time is longer than the one measured."""
        return self.timeouts > self.runs / 2

    def cell(self) -> str:
        if self.runs == 0:
            return f"skipped ({self.skipped_note})"
        per_robot = format_seconds(self.median_per_robot_ms / 1000 if self.median_per_robot_ms is not None else None)
        text = f"{format_seconds(self.median_s)} · {per_robot}/robot · {self.ok}/{self.runs} ok"
        if self.timeouts:
            text += f", {self.timeouts} time-out(s)"
        if self.skipped_note:
            text += f"; rest skipped ({self.skipped_note})"
        return text


def summarize(rows: Iterable[TimingRow]) -> Summary:
    rows = list(rows)
    ran = [r for r in rows if r.status != "skipped"]
    notes = sorted({r.note for r in rows if r.status == "skipped"})
    times = [r.planning_time_s for r in ran if r.planning_time_s is not None]
    per_robot = [r.per_robot_ms for r in ran if r.per_robot_ms is not None]
    return Summary(len(ran), sum(r.status == "ok" for r in ran), sum(r.status == "timeout" for r in ran),
                   statistics.median(times) if times else None,
                   statistics.median(per_robot) if per_robot else None, "; ".join(notes))


def time_ratio(ours: Summary | None, theirs: Summary) -> str:
    """Median time ratio; '<' when only the baseline's median is a time-out (it would be longer)."""
    if ours is None or not ours.median_s or not theirs.median_s or (ours.timed_out and theirs.timed_out):
        return "-"
    mark = "< " if theirs.timed_out else "> " if ours.timed_out else ""
    return f"{mark}{ours.median_s / theirs.median_s:.2g}"


def results_table(rows: Sequence[TimingRow], planners: Sequence[str]) -> str:
    """One line per (map, k): each planner's median total time, per robot, and successes; ratios."""
    cells: dict[tuple[str, int], dict[str, list[TimingRow]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        cells[(r.map, r.k)][r.planner].append(r)
    baselines = [p for p in planners if p != PAPER_METHOD] if PAPER_METHOD in planners else []
    body = []
    for (name, k), by_planner in cells.items():
        summaries = {p: summarize(by_planner.get(p, [])) for p in planners}
        line = [name, k] + [summaries[p].cell() for p in planners]
        ours = summaries.get(PAPER_METHOD)
        for b in baselines:
            theirs = summaries[b]
            line.append(time_ratio(ours, theirs))
        body.append(line)
    headers = ["Map", "k", *planners] + [f"{PAPER_METHOD} / {b}" for b in baselines]
    return markdown_table(headers, body)


def overall_table(rows: Sequence[TimingRow], planners: Sequence[str]) -> str:
    """Per planner over all cells it ran: median time per robot, total time spent, successes."""
    body = []
    for p in planners:
        ran = [r for r in rows if r.planner == p and r.status != "skipped"]
        per_robot = [r.per_robot_ms for r in ran if r.per_robot_ms is not None]
        body.append([p, len(ran), sum(r.status == "ok" for r in ran), sum(r.status == "timeout" for r in ran),
                     sum(r.status == "skipped" for r in rows if r.planner == p),
                     f"{statistics.median(per_robot):.3g} ms" if per_robot else "-",
                     format_seconds(sum(r.planning_time_s or 0.0 for r in ran))])
    return markdown_table(["Planner", "Runs", "Succeeded", "Time-outs", "Skipped", "Median time per robot",
                           "Total planning time"], body)


def markdown_report(rows: Sequence[TimingRow], planners: Sequence[str], settings: list[list[str]],
                    elapsed_s: float) -> str:
    return "\n\n".join([
        "# chronofleet planning time (`make bench`)",
        "Generated by `python -m chronofleet.bench.planning`; one row per planner call in `planning.csv`. Each cell: "
        "median planning time over the seeds, the same per robot, and how many runs succeeded (every robot "
        "planned, audit clean).",
        "## Machine", machine_markdown(),
        "## Configuration", markdown_table(["Setting", "Value"], settings),
        "## Planning time", results_table(rows, planners),
        "## Per planner", overall_table(rows, planners),
        "## Notes", __doc__.split("\n\n", 2)[2].strip(),
        f"Whole run: {elapsed_s:.0f} s.",
    ]) + "\n"


# -- entry point ----------------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seeds", type=int, default=5, help="seeds per (map, k) on the paper maps (default %(default)s)")
    parser.add_argument("--robots", default=",".join(map(str, ROBOT_COUNTS)), help="robot counts k (default %(default)s)")
    parser.add_argument("--maps", default=",".join(PAPER_MAPS), help="paper map names (default: all five)")
    parser.add_argument("--planners", help="comma-separated planners (default: every registered planner)")
    parser.add_argument("--time-limit", type=float, default=30.0,
                        help="seconds per call, for planners that accept time_limit= (default %(default)g)")
    parser.add_argument("--max-k", default="cbs=25", help="NAME=K: skip a planner above K robots (default %(default)s)")
    parser.add_argument("--movingai-agents", default=",".join(map(str, MOVINGAI_AGENTS)),
                        help="k on warehouse-10-20-10-2-1 (first k scen rows); '' to skip (default %(default)s)")
    parser.add_argument("--movingai-repeats", type=int, default=1,
                        help="times to plan the fixed MovingAI instance (median; default %(default)s)")
    parser.add_argument("--out", help=f"output directory (default {RESULTS_DIR})")


def run(args: argparse.Namespace) -> int:
    from chronofleet.files.maps import load_map

    began = time.perf_counter()
    planners = parse_planner_list(args.planners)
    ks = parse_int_list(args.robots, "--robots")
    max_k = parse_max_k(args.max_k)
    cost_model = CostModel(0.2, 0.8)
    seeds = tuple(range(args.seeds))
    cells: list[Cell] = []
    for name in filter(None, (m.strip() for m in args.maps.split(","))):
        graph = load_map(MAPS_DIR / f"{name}.yaml")
        cells += [Cell(graph.name, graph, k, seeds) for k in ks]
    movingai_ks = parse_int_list(args.movingai_agents, "--movingai-agents") if args.movingai_agents.strip() else []
    if movingai_ks:
        graph = load_map(MOVINGAI_MAP)
        cells += [Cell(graph.name, graph, k, tuple(range(args.movingai_repeats)), MOVINGAI_SCEN) for k in movingai_ks]
    total = sum(len(c.seeds) for c in cells) * len(planners)
    progress = Progress(total)
    try:
        rows = bench_all(cells, planners, max_k, cost_model, args.time_limit, progress)
    finally:
        progress.close()
    elapsed = time.perf_counter() - began
    settings = [
        ["Paper maps", args.maps.replace(",", ", ")],
        ["Robot counts k", ", ".join(map(str, ks))],
        ["Seeds per (map, k)", f"{args.seeds} (random pairs, goal >= {MIN_DISTANCE} hops from start)"],
        ["MovingAI", f"{MOVINGAI_MAP.name}, first k rows of {MOVINGAI_SCEN.name}, k = "
                     f"{', '.join(map(str, movingai_ks)) or 'skipped'}, {args.movingai_repeats} run(s)"],
        ["Weights", "wd=0.2, wp=0.8, wait = wd per step"],
        ["Time limit", f"{args.time_limit:g} s per call (planners that accept time_limit=)"],
        ["Skipped", ", ".join(f"{p} above k={k}" for p, k in max_k.items()) or "nothing"],
        ["Planners", ", ".join(planners)],
    ]
    out = Path(args.out) if args.out else RESULTS_DIR
    write_csv(out / "planning.csv", rows, TimingRow)
    report = markdown_report(rows, planners, settings, elapsed)
    (out / "planning.md").write_text(report)
    print(report)
    print(f"written: {out / 'planning.md'}, {out / 'planning.csv'}", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None, prog: str = "python -m chronofleet.bench.planning") -> int:
    return run_command(argv, prog, __doc__, add_arguments, run)


if __name__ == "__main__":
    raise SystemExit(main())
