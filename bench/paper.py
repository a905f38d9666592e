"""``chronofleet bench paper``: the experimental protocol of the paper's Table 2, Tables 3-5 as output.

Protocol (defaults reproduce Table 2):

* the five paper maps (``maps/*.yaml``); random start/goal pairs, distinct starts and goals,
  each goal at least 15 hops from its start (:func:`chronofleet.shared.instances.random_agents`);
* ``k`` in {5, 10, 25, 50} robots, 20 seeds per (map, k) -- seed ``s`` gives the same instance
  to every planner and every weight setting;
* every registered planner on every instance with the primary weights ``wd=0.2, wp=0.8``;
* the weight ablation (1.0, 0.0), (0.5, 0.5), (0.1, 0.9) on the same instances for the paper's
  method only (``--ablation-planners`` adds others), as the paper ablates its own method; it is
  cheap, and the primary runs serve as its (0.2, 0.8) row.  With CBS among the ablation
  planners the optimality ratio is reported there too;
* a time limit per planner call of 300 s, as the paper gives CBS (``--cbs-time-limit``), passed
  as ``time_limit=`` to every planner whose signature accepts one;
* the paper's method as the paper describes it, without its completion by ``lacam``
  (``completion=False``);
* a give-up rule (``--give-up N``, default 3) that keeps the full protocol finite: once a planner
  has timed out on N seeds of one (map, weights, k), it is not run on the remaining seeds of that k
  nor on any larger k of that map and weights.  Those runs are written as *skipped* rows and count
  as failures in every success rate (as a time-out would, and as the paper counts CBS time-outs);
  the tables say how many there are.  Without it, CBS alone would spend 300 s on most of the 200
  instances with k >= 25, about 17 hours.

Each run is one CSV row (map, k, seed, weights, planner, time limit + the metrics of
:mod:`chronofleet.bench.metrics`), appended and flushed as soon as it is measured, so an interrupted run
resumes where it stopped: rows already in the CSV are skipped.  From all rows of the
configuration the command then writes markdown tables shaped like the paper's Tables 3, 4 and 5
(plus the ablation and a per-map table) and two PNG plots.

Peak memory is measured in a second, traced call (tracemalloc slows these searches about
twentyfold) for the first ``--memory-seeds`` seeds of the primary weights, and only when the timed
call took at most ``--memory-max-time`` seconds.
"""

from __future__ import annotations

import argparse
import csv
import statistics
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

from chronofleet.bench import (
    MAPS_DIR,
    MIN_DISTANCE,
    PAPER_MAPS,
    PAPER_METHOD,
    REFERENCE_PLANNER,
    RESULTS_DIR,
    ROBOT_COUNTS,
    PlannerRun,
    csv_cells,
    csv_columns,
    format_seconds,
    from_csv_cells,
    machine_markdown,
    markdown_table,
    order_planners,
    parse_int_list,
    parse_planner_list,
    peak_memory_mb,
    run_command,
    run_planner,
)
from chronofleet.bench.metrics import compute_metrics
from chronofleet.shared.costs import CostModel
from chronofleet.shared.graph import Graph
from chronofleet.shared.instances import random_agents
from chronofleet.shared.planners import Problem

SEEDS = 20
PRIMARY_WEIGHTS = (0.2, 0.8)
ABLATION_WEIGHTS = ((1.0, 0.0), (0.5, 0.5), (0.2, 0.8), (0.1, 0.9))
TIME_LIMIT_S = 300.0
FAIRNESS_K = 25

GIVE_UP = 3
"""Time-outs of one planner at one (map, weights, k) after which it is not run there or at larger k."""

PROTOCOL_OPTIONS = {"completion": False}
"""The paper's method as the paper describes it: no completion of what it cannot plan by lacam."""

QUICK = {"seeds": 2, "robot_counts": (5, 10, 25), "time_limit": 10.0, "memory_seeds": 1, "memory_max_time": 0.1,
         "give_up": 2}
"""``--quick``: all five maps, k up to 25, 2 seeds, 10 s limit, memory on 1 seed: < 10 min on 2 cores."""
FULL = {"seeds": SEEDS, "robot_counts": ROBOT_COUNTS, "time_limit": TIME_LIMIT_S, "memory_seeds": 3,
        "memory_max_time": 5.0, "give_up": GIVE_UP}


# -- configuration --------------------------------------------------------------------------

@dataclass(frozen=True)
class Config:
    """One benchmark configuration, resolved from the command line."""

    maps: tuple[str, ...]
    robot_counts: tuple[int, ...]
    seeds: int
    planners: tuple[str, ...]
    ablation_planners: tuple[str, ...]
    ablation_weights: tuple[tuple[float, float], ...]
    time_limit: float
    memory_seeds: int
    memory_max_time: float
    out: Path
    give_up: int = GIVE_UP
    prefix: str = "paper"
    fairness_k: int = FAIRNESS_K
    fresh: bool = False

    @property
    def csv_path(self) -> Path:
        return self.out / f"{self.prefix}_runs.csv"

    @property
    def markdown_path(self) -> Path:
        return self.out / f"{self.prefix}_tables.md"

    def plot_path(self, what: str) -> Path:
        return self.out / f"{self.prefix}_{what}.png"

    def weights(self) -> list[tuple[float, float]]:
        """Primary weights first, then the other ablation settings."""
        rest = [w for w in self.ablation_weights if w != PRIMARY_WEIGHTS] if self.ablation_planners else []
        return [PRIMARY_WEIGHTS] + rest

    def planners_for(self, weights: tuple[float, float]) -> list[str]:
        """Reference planner first, so its sum of costs is known when the others are measured."""
        names = self.planners if weights == PRIMARY_WEIGHTS else self.ablation_planners
        return sorted(names, key=lambda n: n != REFERENCE_PLANNER)

    def table5_k(self) -> int:
        """The paper reports fairness at k=25; without it, the largest k below, else the smallest."""
        below = [k for k in self.robot_counts if k <= self.fairness_k]
        return max(below) if below else min(self.robot_counts)


def resolve_map(name: str) -> Path:
    """A paper map by name (``open-grid``) or any map file by path."""
    candidate = MAPS_DIR / f"{name}.yaml"
    if candidate.exists():
        return candidate
    path = Path(name)
    if not path.exists():
        raise ValueError(f"no map {name!r}: neither {candidate} nor a file of that name")
    return path


def parse_weights(text: str) -> tuple[tuple[float, float], ...]:
    """``"1,0;0.5,0.5"`` -> ((1.0, 0.0), (0.5, 0.5))."""
    try:
        pairs = tuple((float(a), float(b)) for a, b in (p.split(",") for p in text.split(";") if p.strip()))
    except ValueError:
        raise ValueError(f"--ablation-weights: expected 'wd,wp;wd,wp;...', got {text!r}") from None
    for wd, wp in pairs:
        CostModel(wd, wp)  # validates
    return pairs


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``chronofleet bench paper``."""
    parser.add_argument("--quick", action="store_true",
                        help="smoke-size protocol, under 10 minutes on 2 cores: all five maps, k = 5,10,25, "
                             "2 seeds, planner time limit 10 s, memory traced on 1 seed for calls under "
                             "0.1 s; files are named paper-quick_* (explicit options below still win)")
    parser.add_argument("--maps", help=f"comma-separated map names or files (default: {','.join(PAPER_MAPS)})")
    parser.add_argument("--robots", help="comma-separated robot counts k (default: 5,10,25,50)")
    parser.add_argument("--seeds", type=int, help=f"seeds per (map, k), 0..N-1 (default {SEEDS})")
    parser.add_argument("--planners", help="comma-separated planners (default: every registered planner)")
    parser.add_argument("--ablation-planners", default=PAPER_METHOD,
                        help="planners run with the ablation weights too; '' for none (default: %(default)s)")
    parser.add_argument("--ablation-weights", default=";".join(f"{a},{b}" for a, b in ABLATION_WEIGHTS),
                        help="wd,wp pairs separated by ';' (default: %(default)s)")
    parser.add_argument("--cbs-time-limit", type=float,
                        help=f"seconds per planner call, passed as time_limit= to every planner that accepts "
                             f"one (default {TIME_LIMIT_S:g} s, the paper's CBS limit)")
    parser.add_argument("--memory-seeds", type=int,
                        help="trace peak memory on the first N seeds of the primary weights (default 3; 0: off)")
    parser.add_argument("--memory-max-time", type=float,
                        help="only trace memory when the timed call took at most this many seconds (default 5)")
    parser.add_argument("--give-up", type=int,
                        help=f"after N time-outs of a planner at one (map, weights, k), skip its remaining seeds "
                             f"there and every larger k on that map (counted as failures; default {GIVE_UP}, "
                             f"--quick 2; 0: never skip)")
    parser.add_argument("--fairness-k", type=int, default=FAIRNESS_K,
                        help="robot count of the Table 5 fairness metrics (default %(default)s, as the paper)")
    parser.add_argument("--out", help=f"output directory (default {RESULTS_DIR})")
    parser.add_argument("--fresh", action="store_true", help="discard the CSV of an earlier run instead of resuming it")
    parser.add_argument("--no-progress", action="store_true", help="do not show the progress bar")


def config_from(args: argparse.Namespace) -> Config:
    preset = QUICK if args.quick else FULL

    def pick(value: Any, key: str) -> Any:
        return preset[key] if value is None else value

    maps = tuple(m.strip() for m in args.maps.split(",") if m.strip()) if args.maps else PAPER_MAPS
    for name in maps:
        resolve_map(name)
    robots = tuple(parse_int_list(args.robots, "--robots")) if args.robots else tuple(preset["robot_counts"])
    seeds = pick(args.seeds, "seeds")
    if seeds <= 0:
        raise ValueError("--seeds must be at least 1")
    planners = tuple(parse_planner_list(args.planners))
    ablation = tuple(parse_planner_list(args.ablation_planners)) if args.ablation_planners.strip() else ()
    give_up = pick(args.give_up, "give_up")
    if give_up < 0:
        raise ValueError("--give-up must be 0 (off) or a positive number of time-outs")
    return Config(
        maps=maps,
        robot_counts=robots,
        seeds=seeds,
        planners=planners,
        ablation_planners=ablation,
        ablation_weights=parse_weights(args.ablation_weights),
        time_limit=float(pick(args.cbs_time_limit, "time_limit")),
        memory_seeds=pick(args.memory_seeds, "memory_seeds"),
        memory_max_time=float(pick(args.memory_max_time, "memory_max_time")),
        out=Path(args.out) if args.out else RESULTS_DIR,
        give_up=give_up,
        prefix="paper-quick" if args.quick else "paper",
        fairness_k=args.fairness_k,
        fresh=args.fresh,
    )


# -- one row per run ------------------------------------------------------------------------

@dataclass(frozen=True)
class RunKey:
    """What identifies a run; a row with the same key is not run again on resume."""

    map: str
    k: int
    seed: int
    wd: float
    wp: float
    planner: str
    time_limit_s: float

    @property
    def instance(self) -> tuple[str, int, int, float, float, float]:
        return (self.map, self.k, self.seed, self.wd, self.wp, self.time_limit_s)


@dataclass
class RunRow:
    """One CSV row: the run's key, the metrics of :mod:`chronofleet.bench.metrics`, and how it ended."""

    map: str
    k: int
    seed: int
    wd: float
    wp: float
    planner: str
    time_limit_s: float
    success: bool
    collision: bool
    timed_out: bool
    robots: int
    solved: int
    vertex_conflicts: int | None
    edge_conflicts: int | None
    swap_conflicts: int | None
    audit_findings: int | None
    makespan: int | None
    sum_of_costs: float | None
    lower_bound: float | None
    planning_time_s: float
    wall_time_s: float
    peak_memory_mb: float | None
    max_wait_steps: int | None
    mean_delay: float | None
    starved_pct: float | None
    optimality_ratio: float | None
    turn_efficiency: float | None
    mean_turns: float | None
    mean_distance: float | None
    error: str = ""
    skipped: bool = False
    """Not run, by the give-up rule (``error`` says why); a failure in every success rate."""

    @property
    def key(self) -> RunKey:
        return RunKey(self.map, self.k, self.seed, self.wd, self.wp, self.planner, self.time_limit_s)


def _unmeasured_row(key: RunKey, robots: int, error: str, planning_time_s: float = 0.0,
                    wall_time_s: float = 0.0, skipped: bool = False) -> RunRow:
    """A failed row with no plan to measure: the planner raised, or the instance was not made."""
    return RunRow(map=key.map, k=key.k, seed=key.seed, wd=key.wd, wp=key.wp, planner=key.planner,
                  time_limit_s=key.time_limit_s, success=False, collision=False, timed_out=False, robots=robots,
                  solved=0, vertex_conflicts=None, edge_conflicts=None, swap_conflicts=None, audit_findings=None,
                  makespan=None, sum_of_costs=None, lower_bound=None, planning_time_s=planning_time_s,
                  wall_time_s=wall_time_s, peak_memory_mb=None, max_wait_steps=None, mean_delay=None,
                  starved_pct=None, optimality_ratio=None, turn_efficiency=None, mean_turns=None,
                  mean_distance=None, error=error, skipped=skipped)


def measure(key: RunKey, problem: Problem, run: PlannerRun, reference_soc: float | None,
            memory_mb: float | None) -> RunRow:
    """Turn one planner call into its row (an exception becomes a failed row with the error)."""
    if run.plan is None:
        return _unmeasured_row(key, len(problem.agents), run.error, run.planning_time_s, round(run.wall_time_s, 6))
    own = run.plan if key.planner == REFERENCE_PLANNER else None  # the reference's ratio is 1 when it solves
    m = compute_metrics(problem, run.plan, own, reference_sum_of_costs=reference_soc,
                        planning_time_s=run.planning_time_s, peak_memory_mb=memory_mb)
    return RunRow(map=key.map, k=key.k, seed=key.seed, wd=key.wd, wp=key.wp, planner=key.planner,
                  time_limit_s=key.time_limit_s, success=m.success, collision=m.collision,
                  timed_out=run.timed_out, robots=m.robots, solved=m.solved,
                  vertex_conflicts=m.vertex_conflicts, edge_conflicts=m.edge_conflicts,
                  swap_conflicts=m.swap_conflicts, audit_findings=m.audit_findings, makespan=m.makespan,
                  sum_of_costs=m.sum_of_costs, lower_bound=m.lower_bound, planning_time_s=m.planning_time_s,
                  wall_time_s=round(run.wall_time_s, 6), peak_memory_mb=m.peak_memory_mb,
                  max_wait_steps=m.max_wait_steps, mean_delay=m.mean_delay, starved_pct=m.starved_pct,
                  optimality_ratio=m.optimality_ratio, turn_efficiency=m.turn_efficiency,
                  mean_turns=m.mean_turns, mean_distance=m.mean_distance, error=run.error)


# -- the CSV store: append, flush, resume ---------------------------------------------------

class RunStore:
    """The CSV of every run: read on start (resume), appended and flushed row by row."""

    def __init__(self, path: Path, fresh: bool = False):
        self.path = path
        self.columns = csv_columns(RunRow)
        if fresh and path.exists():
            path.unlink()
        self._drop_partial_tail()
        self.rows: dict[RunKey, RunRow] = {r.key: r for r in self._read()}

    def _drop_partial_tail(self) -> None:
        """Cut a last line that an interruption left without its newline: that run is redone."""
        if not self.path.exists():
            return
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):
            self.path.write_bytes(data[: data.rfind(b"\n") + 1])

    def _read(self) -> Iterator[RunRow]:
        if not self.path.exists() or self.path.stat().st_size == 0:
            return
        with self.path.open(newline="") as f:
            reader = csv.reader(f)
            header = next(reader, None)
            if header != self.columns:
                raise ValueError(f"{self.path} has other columns than this version writes; pass --fresh "
                                 f"to start over or --out to write elsewhere")
            for cells in reader:
                if len(cells) != len(self.columns):
                    continue  # a row cut short by an interruption: it will be run again
                try:
                    yield from_csv_cells(RunRow, dict(zip(self.columns, cells)))
                except (TypeError, ValueError):
                    continue

    def __contains__(self, key: RunKey) -> bool:
        return key in self.rows

    def append(self, row: RunRow) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        new = not self.path.exists() or self.path.stat().st_size == 0
        with self.path.open("a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self.columns, lineterminator="\n")
            if new:
                writer.writeheader()
            writer.writerow(csv_cells(row))
            f.flush()
        self.rows[row.key] = row

    def reference_soc(self, key: RunKey) -> float | None:
        """Sum of costs of the reference planner on the same instance, if it solved it."""
        ref = self.rows.get(RunKey(key.map, key.k, key.seed, key.wd, key.wp, REFERENCE_PLANNER, key.time_limit_s))
        return ref.sum_of_costs if ref is not None and ref.success else None


# -- running the protocol -------------------------------------------------------------------

@dataclass(frozen=True)
class Instance:
    map_path: Path
    map: str
    k: int
    seed: int
    weights: tuple[float, float]
    planners: tuple[str, ...]


def instances(config: Config, names: dict[Path, str]) -> Iterator[Instance]:
    for path, name in names.items():
        for weights in config.weights():
            for k in config.robot_counts:
                for seed in range(config.seeds):
                    yield Instance(path, name, k, seed, weights, tuple(config.planners_for(weights)))


def run_key(config: Config, inst: Instance, planner: str) -> RunKey:
    return RunKey(inst.map, inst.k, inst.seed, inst.weights[0], inst.weights[1], planner, config.time_limit)


def given_up(config: Config, store: RunStore, inst: Instance, planner: str) -> str | None:
    """Why ``planner`` is not run on ``inst`` under the give-up rule, or None if it is run.

    It is given up at (map, weights, k) once it timed out on ``config.give_up`` earlier seeds of
    that k, or on that many seeds of any smaller k.  Decided from the stored rows alone, so a
    resumed run skips exactly what an uninterrupted one would.
    """
    if config.give_up <= 0:
        return None
    for k in sorted(kk for kk in config.robot_counts if kk <= inst.k):
        seeds = range(config.seeds) if k < inst.k else range(inst.seed)
        time_outs = 0
        for seed in seeds:
            key = RunKey(inst.map, k, seed, inst.weights[0], inst.weights[1], planner, config.time_limit)
            row = store.rows.get(key)
            time_outs += row is not None and row.timed_out
        if time_outs >= config.give_up:
            return f"skipped: {planner} timed out on {time_outs} seeds at k={k} (--give-up {config.give_up})"
    return None


def run_instance(config: Config, store: RunStore, graph: Graph, inst: Instance,
                 on_start: Callable[[str], None], on_row: Callable[[RunRow], None]) -> None:
    """Every pending planner on one instance; each row is stored before the next planner starts."""
    pending = [p for p in inst.planners if run_key(config, inst, p) not in store]
    if not pending:
        return
    try:
        agents = random_agents(graph, inst.k, seed=inst.seed, min_distance=MIN_DISTANCE)
    except ValueError as exc:
        for p in pending:
            row = _unmeasured_row(run_key(config, inst, p), inst.k, f"instance: {exc}")
            store.append(row)
            on_row(row)
        return
    problem = Problem(graph, agents, CostModel(*inst.weights))
    trace = inst.weights == PRIMARY_WEIGHTS and inst.seed < config.memory_seeds
    for planner in pending:
        key = run_key(config, inst, planner)
        reason = given_up(config, store, inst, planner)
        if reason is not None:
            row = _unmeasured_row(key, inst.k, reason, skipped=True)
            store.append(row)
            on_row(row)
            continue
        on_start(planner)
        run = run_planner(planner, problem, time_limit=config.time_limit, **PROTOCOL_OPTIONS)
        memory = None
        if trace and run.plan is not None and run.wall_time_s <= config.memory_max_time:
            memory = peak_memory_mb(planner, problem, time_limit=config.time_limit, **PROTOCOL_OPTIONS)
        row = measure(key, problem, run, store.reference_soc(key), memory)
        store.append(row)
        on_row(row)


def run_protocol(config: Config, *, show_progress: bool = True) -> list[RunRow]:
    """Run (or resume) the configuration; return every row of it, old and new."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, \
        TimeRemainingColumn

    from chronofleet.files.maps import load_map

    store = RunStore(config.csv_path, fresh=config.fresh)
    paths = [resolve_map(m) for m in config.maps]
    graphs = {p: load_map(p) for p in paths}
    names = {p: g.name for p, g in graphs.items()}
    todo = list(instances(config, names))
    total = sum(len(i.planners) for i in todo)
    already = sum(1 for i in todo for p in i.planners if run_key(config, i, p) in store)
    console = Console(stderr=True, quiet=not show_progress)
    if already:
        console.print(f"resuming {config.csv_path}: {already} of {total} runs already done")
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
               TextColumn("eta"), TimeRemainingColumn())
    with Progress(*columns, console=console, disable=not show_progress) as progress:
        task = progress.add_task("bench paper", total=total, completed=already)
        for inst in todo:
            def on_start(planner: str, inst: Instance = inst) -> None:
                progress.update(task, description=f"{inst.map} k={inst.k} seed={inst.seed} "
                                                  f"w={inst.weights[0]:g}/{inst.weights[1]:g} {planner}")

            def on_row(row: RunRow) -> None:
                progress.advance(task)
                if (row.error or row.collision) and not row.skipped:
                    progress.console.print(f"  {row.planner} on {row.map} k={row.k} seed={row.seed}: "
                                           f"{row.error or 'collisions in the plan'}")

            run_instance(config, store, graphs[inst.map_path], inst, on_start, on_row)
    keys = {run_key(config, i, p) for i in todo for p in i.planners}
    return [row for key, row in store.rows.items() if key in keys]


# -- aggregates -----------------------------------------------------------------------------

def _values(rows: Iterable[RunRow], attr: str) -> list[float]:
    return [float(v) for v in (getattr(r, attr) for r in rows) if v is not None]


def _times(rows: Iterable[RunRow]) -> list[float]:
    """Planning times of the runs that were made (a skipped run has none)."""
    return _values((r for r in rows if not r.skipped), "planning_time_s")


def skipped_count(rows: Iterable[RunRow]) -> str:
    return str(sum(r.skipped for r in rows))


def mean(values: Sequence[float]) -> float | None:
    return statistics.fmean(values) if values else None


def pct(rows: Sequence[RunRow], test: Callable[[RunRow], bool]) -> str:
    if not rows:
        return "-"
    return f"{100.0 * sum(1 for r in rows if test(r)) / len(rows):.1f}%"


def num(value: float | None, digits: int = 1) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def mean_sd_seconds(values: Sequence[float]) -> str:
    if not values:
        return "-"
    sd = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{format_seconds(statistics.fmean(values))} ± {format_seconds(sd)}"


def median_seconds(values: Sequence[float]) -> str:
    return format_seconds(statistics.median(values)) if values else "-"


def by_planner(rows: Iterable[RunRow]) -> dict[str, list[RunRow]]:
    groups: dict[str, list[RunRow]] = defaultdict(list)
    for r in rows:
        groups[r.planner].append(r)
    return groups


def solved_by_all(rows: Sequence[RunRow], planners: Sequence[str]) -> set[tuple]:
    """Instances every planner solved: the fair ground to compare costs on."""
    ok: dict[tuple, set[str]] = defaultdict(set)
    for r in rows:
        if r.success:
            ok[r.key.instance].add(r.planner)
    return {inst for inst, names in ok.items() if set(planners) <= names}


def primary(rows: Iterable[RunRow]) -> list[RunRow]:
    return [r for r in rows if (r.wd, r.wp) == PRIMARY_WEIGHTS]


def table3(rows: Sequence[RunRow], planners: Sequence[str]) -> str:
    """Head-to-head results over all maps and robot counts (primary weights)."""
    groups = by_planner(rows)
    common = solved_by_all(rows, planners)
    k_max = max((r.k for r in rows), default=0)

    def line(label: str, f: Callable[[list[RunRow]], str]) -> list[str]:
        return [label] + [f(groups.get(p, [])) for p in planners]

    def ok(rs: list[RunRow]) -> list[RunRow]:
        return [r for r in rs if r.success]

    def memory(rs: list[RunRow]) -> str:
        values = _values(rs, "peak_memory_mb")
        return f"{mean(values):.1f} MB (max {max(values):.1f}, n={len(values)})" if values else "-"

    body = [
        line("Runs", lambda rs: str(len(rs))),
        line("Success Rate", lambda rs: pct(rs, lambda r: r.success)),
        line("Collision Rate", lambda rs: pct(rs, lambda r: r.collision)),
        line("Time-outs", lambda rs: str(sum(r.timed_out for r in rs))),
        line("Skipped after time-outs (failures)", skipped_count),
        line("Robots left unplanned", lambda rs: f"{sum(r.robots - r.solved for r in rs)} of {sum(r.robots for r in rs)}"),
        line("Makespan (avg., solved runs)", lambda rs: num(mean(_values(ok(rs), "makespan")))),
        line("Sum of Costs (avg., solved runs)", lambda rs: num(mean(_values(ok(rs), "sum_of_costs")), 2)),
        line(f"Sum of Costs (avg., {len(common)} instances all solved)",
             lambda rs: num(mean(_values([r for r in rs if r.key.instance in common], "sum_of_costs")), 2)),
        line("Planning Time (avg. ± sd)", lambda rs: mean_sd_seconds(_times(rs))),
        line("Planning Time (median)", lambda rs: median_seconds(_times(rs))),
        line(f"Planning Time (max @ k={k_max})",
             lambda rs: format_seconds(max(_times([r for r in rs if r.k == k_max]), default=None))),
        line("Memory Usage (peak MB, traced runs)", memory),
    ]
    return markdown_table(["Parameter", *planners], body)


def table4(rows: Sequence[RunRow], planners: Sequence[str]) -> str:
    """Scalability by robot count (primary weights, averaged over maps and seeds)."""
    body = []
    for k in sorted({r.k for r in rows}):
        groups = by_planner(r for r in rows if r.k == k)
        cells = {p: groups.get(p, []) for p in planners}
        body.append([f"k = {k}", "Success Rate"] + [pct(cells[p], lambda r: r.success) for p in planners])
        body.append(["", "Time-outs + skipped"] + [f"{sum(r.timed_out for r in cells[p])} + {skipped_count(cells[p])}"
                                                   for p in planners])
        body.append(["", "Planning Time (avg.)"] + [format_seconds(mean(_times(cells[p])))
                                                    for p in planners])
        body.append(["", "Planning Time (median)"] + [median_seconds(_times(cells[p]))
                                                      for p in planners])
        body.append(["", "Makespan (avg., solved)"] + [num(mean(_values([r for r in cells[p] if r.success], "makespan")))
                                                       for p in planners])
    return markdown_table(["Robot Count", "Parameter", *planners], body)


def table5(rows: Sequence[RunRow], planners: Sequence[str], k: int) -> str:
    """Fairness and path quality at one robot count, over the runs each planner solved."""
    groups = by_planner(r for r in rows if r.k == k and r.success)

    def line(label: str, f: Callable[[list[RunRow]], str]) -> list[str]:
        return [label] + [f(groups.get(p, [])) for p in planners]

    def waits(rs: list[RunRow]) -> str:
        values = _values(rs, "max_wait_steps")
        return f"{mean(values):.1f} (max {max(values):.0f})" if values else "-"

    def ratio(rs: list[RunRow]) -> str:
        values = _values(rs, "optimality_ratio")
        return f"{mean(values):.3f} (n={len(values)})" if values else "-"

    body = [
        line("Solved runs", lambda rs: str(len(rs))),
        line("Max Waiting Time (time-steps)", waits),
        line("Mean Additional Delay (steps)", lambda rs: num(mean(_values(rs, "mean_delay")), 2)),
        line("% of Starved Robots", lambda rs: num(mean(_values(rs, "starved_pct")), 1) + ("%" if rs else "")),
        line("Path Optimality Ratio (vs CBS)", ratio),
        line("Turn Efficiency Ratio (<= 3 turns)", lambda rs: num(mean(_values(rs, "turn_efficiency")), 3)),
        line("Turns per path (avg.)", lambda rs: num(mean(_values(rs, "mean_turns")), 2)),
    ]
    return markdown_table(["Parameter", *planners], body)


def ablation_table(rows: Sequence[RunRow]) -> str:
    """The weight ablation: what the turn weight buys in turns and costs in distance and time."""
    body = []
    for weights in sorted({(r.wd, r.wp) for r in rows}, key=lambda w: (-w[0], w[1])):
        groups = by_planner(r for r in rows if (r.wd, r.wp) == weights)
        for planner in order_planners(groups):
            rs = groups[planner]
            ok = [r for r in rs if r.success]
            ratios = _values(ok, "optimality_ratio")
            body.append([f"({weights[0]:g}, {weights[1]:g})", planner, len(rs), pct(rs, lambda r: r.success),
                         num(mean(_values(ok, "mean_distance")), 2), num(mean(_values(ok, "mean_turns")), 2),
                         num(mean(_values(ok, "turn_efficiency")), 3), num(mean(_values(ok, "mean_delay")), 2),
                         num(mean(_values(ok, "sum_of_costs")), 2), num(mean(ratios), 3) if ratios else "-",
                         median_seconds(_times(rs))])
    headers = ["(wd, wp)", "Planner", "Runs", "Success", "Distance / robot", "Turns / robot", "Turn Efficiency",
               "Mean Delay", "Sum of Costs (own weights)", "Optimality Ratio", "Planning Time (median)"]
    return markdown_table(headers, body)


def per_map_table(rows: Sequence[RunRow], planners: Sequence[str]) -> str:
    body = []
    for name in sorted({r.map for r in rows}):
        groups = by_planner(r for r in rows if r.map == name)
        for planner in planners:
            rs = groups.get(planner, [])
            ok = [r for r in rs if r.success]
            body.append([name, planner, len(rs), pct(rs, lambda r: r.success), skipped_count(rs),
                         pct(rs, lambda r: r.collision),
                         num(mean(_values(ok, "makespan"))), num(mean(_values(ok, "sum_of_costs")), 2),
                         median_seconds(_times(rs)),
                         format_seconds(max(_times(rs), default=None))])
    headers = ["Map", "Planner", "Runs", "Success", "Skipped", "Collision", "Makespan (avg.)", "Sum of Costs (avg.)",
               "Planning Time (median)", "Planning Time (max)"]
    return markdown_table(headers, body)


DEFINITIONS = """\
Definitions (bench/metrics.py): a run **succeeds** when every robot was planned and the independent
audit (shared/audit.py) found nothing; a **collision** is any vertex, edge or swap conflict the audit
found (counted, never hidden; a colliding run is a failure). Makespan, sum of costs and the Table 5
metrics are averaged over successful runs; planning time over all runs, including failures and
time-outs, but not over **skipped** runs: after `--give-up` time-outs of a planner at one (map,
weights, k) its remaining seeds there and its larger k on that map are not run; a skipped run is a
failure in every success rate and is counted in its own row. **Waiting time**: steps a robot stands on a node before it arrives (the run's value is the
maximum over its robots). **Additional delay**: arrival step minus the robot's arrival alone on the
map (same search core, empty reservation table). **Starved**: cost > 1.5 x the robot's unconstrained
optimal cost. **Path optimality ratio**: sum of costs / CBS's sum of costs on the same instance, where
both solved it. **Turn efficiency**: share of paths with at most 3 changes of direction (from node
coordinates, waits ignored). Planning time is the planner's own `planning_time_s`, with the map's
search space built beforehand and the heuristic cache emptied before every call. Peak memory is the
tracemalloc peak of a second, traced call, above what was allocated before it (so the prebuilt
search space is not counted, unlike a process's whole footprint); it is taken only on the first
seeds and for calls under the memory time cap, so n differs between planners."""


def markdown_report(config: Config, rows: Sequence[RunRow]) -> str:
    main = primary(rows)
    planners = order_planners(r.planner for r in main) or list(config.planners)
    k5 = config.table5_k()
    ablation = [r for r in rows if r.planner in config.ablation_planners]
    settings = markdown_table(["Setting", "Value"], [
        ["Maps", ", ".join(config.maps)],
        ["Robot counts k", ", ".join(map(str, config.robot_counts))],
        ["Seeds per (map, k)", f"{config.seeds} (0..{config.seeds - 1})"],
        ["Start/goal pairs", f"random, distinct, goal >= {MIN_DISTANCE} hops from start"],
        ["Primary weights (wd, wp)", f"{PRIMARY_WEIGHTS}"],
        ["Ablation", f"{', '.join(config.ablation_planners) or 'none'} with "
                     f"{'; '.join(f'({a:g}, {b:g})' for a, b in config.weights())}"],
        ["Planner time limit", f"{config.time_limit:g} s (time_limit= for planners that accept it)"],
        ["Give-up rule", f"after {config.give_up} time-outs at one (map, weights, k): skip the rest of that k "
                         f"and larger k (failures)" if config.give_up else "off"],
        ["Planners", ", ".join(config.planners)],
        ["Memory traced", f"first {config.memory_seeds} seed(s), calls <= {config.memory_max_time:g} s"],
        ["Runs in this report", str(len(rows))],
    ])
    parts = [
        f"# chronofleet: the paper's protocol ({config.prefix})",
        "Generated by `chronofleet bench paper` (bench/paper.py); every run is a row of "
        f"`{config.csv_path.name}`.",
        "## Machine", machine_markdown(),
        "## Configuration", settings,
        "## Table 3: head-to-head results (all maps and robot counts, wd=0.2, wp=0.8)", table3(main, planners),
        "## Table 4: scalability by robot count (average over maps)", table4(main, planners),
        f"## Table 5: fairness and path quality (k={k5})", table5(main, planners, k5),
        "## Weight ablation", ablation_table(ablation) if ablation else "No ablation planners.",
        "## Per map (wd=0.2, wp=0.8)", per_map_table(main, planners),
        "## Notes", DEFINITIONS,
        f"Plots: `{config.plot_path('success_vs_k').name}`, `{config.plot_path('planning_time_vs_k').name}`.",
    ]
    return "\n\n".join(parts) + "\n"


# -- plots ----------------------------------------------------------------------------------

def plot_by_k(rows: Sequence[RunRow], planners: Sequence[str], path: Path, *, ylabel: str,
              value: Callable[[list[RunRow]], float | None], log: bool = False, title: str = "",
              ylim: tuple[float, float] | None = None) -> Path:
    """One line per planner over the robot counts."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ks = sorted({r.k for r in rows})
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for planner in planners:
        xs, ys = [], []
        for k in ks:
            y = value([r for r in rows if r.planner == planner and r.k == k])
            if y is not None:
                xs.append(k)
                ys.append(y)
        if xs:
            ax.plot(xs, ys, marker="o", label=planner)
    ax.set_xlabel("robots k")
    ax.set_ylabel(ylabel)
    ax.set_xticks(ks)
    if log:
        ax.set_yscale("log")
    if ylim is not None:
        ax.set_ylim(*ylim)
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_plots(config: Config, rows: Sequence[RunRow]) -> list[Path]:
    main = primary(rows)
    planners = order_planners(r.planner for r in main)

    def success(rs: list[RunRow]) -> float | None:
        return 100.0 * sum(r.success for r in rs) / len(rs) if rs else None

    def median_time(rs: list[RunRow]) -> float | None:
        values = _times(rs)
        return statistics.median(values) if values else None

    return [
        plot_by_k(main, planners, config.plot_path("success_vs_k"), ylabel="success rate (%)", value=success,
                  title="Success rate vs robots (all maps)", ylim=(0, 105)),
        plot_by_k(main, planners, config.plot_path("planning_time_vs_k"), ylabel="median planning time (s)",
                  value=median_time, log=True, title="Planning time vs robots (all maps)"),
    ]


# -- entry points ---------------------------------------------------------------------------

def run(args: argparse.Namespace) -> int:
    """Run or resume the protocol, then write the tables and plots from every row of it."""
    import time

    config = config_from(args)
    began = time.perf_counter()
    rows = run_protocol(config, show_progress=not args.no_progress)
    report = markdown_report(config, rows)
    config.markdown_path.parent.mkdir(parents=True, exist_ok=True)
    config.markdown_path.write_text(report)
    plots = write_plots(config, rows) if rows else []
    print(report)
    print(f"rows: {config.csv_path}\ntables: {config.markdown_path}")
    for p in plots:
        print(f"plot: {p}")
    print(f"bench paper took {time.perf_counter() - began:.1f} s")
    return 0


def main(argv: list[str] | None = None, prog: str = "chronofleet bench paper") -> int:
    return run_command(argv, prog, __doc__, add_arguments, run,
                       epilog="Defaults reproduce the paper's Table 2 protocol in full, which takes hours "
                              "(CBS's 300 s time-outs, bounded by --give-up; the README's run used "
                              "--cbs-time-limit 60); --quick is the smoke-size version.")


if __name__ == "__main__":
    raise SystemExit(main())
