"""``python -m chronofleet.bench.lifelong``: lifelong operation on the League of Robot Runners' instances.

The pure fleet model (:class:`chronofleet.shared.fleet.Fleet`) runs step by step in :func:`chronofleet.bench.fleet_sim.simulate`,
the loop the fleet tests trust, on a LoRR problem (``maps/lorr/*.json``,
:mod:`chronofleet.shared.mapformats.lorr`):

* robots ``r0 .. r{k-1}`` start on the first k locations of the agents file (``--robots k``);
* tasks are revealed as LoRR does: ``numTasksReveal * k`` unfinished tasks are open at any time,
  taken in file order (cycling), and each finished (or failed) task reveals the next one;
* LoRR's delay model (``delayConfig``) holds robots up: a held robot makes no move (see
  :class:`LorrDelays` for how its execution ticks are read as steps);
* each step's planning time is the wall time of ``Fleet.tick`` (assignment, searches, order
  updates, releases); the coordinator's time adds the submits and every progress report;
* the executed tracks are audited independently (:func:`chronofleet.shared.audit.audit_plan`): executed
  conflicts must be 0.

**Tasks of several errands** are the fleet's own (``TaskRequest.goals``): a LoRR task is
submitted whole, the Fleet gives it to the idle robot with the cheapest route to its first
errand and plans that robot through its errands one after the other; the task is done at its
last errand.

Results are kept in ``bench/results/lifelong.csv`` (one row per instance, robots, steps and
seed; a new run replaces its row) and ``lifelong.md`` and ``lifelong.png`` are written from all
rows, so small and large instances can be measured by separate commands.
"""

from __future__ import annotations

import argparse
import csv
import gc
import shlex
import sys
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from chronofleet.bench import MAPS_DIR, RESULTS_DIR, machine_markdown, markdown_table
from chronofleet.bench.fleet_sim import simulate
from chronofleet.files.maps import load_lorr_problem
from chronofleet.shared.audit import audit_plan
from chronofleet.shared.fleet import Fleet
from chronofleet.shared.mapformats import MapFormatError
from chronofleet.shared.mapformats.lorr import DelayConfig, LorrInstance
from chronofleet.shared.protocol import TaskRequest, TaskStatus

LORR_DIR = MAPS_DIR / "lorr"
CONFLICT_KINDS = ("vertex", "edge", "swap")
SLOW_STEP_SECONDS = 1.0
"""LoRR's planning time per step: the bar each step's planning is held against."""
PLAN_BUDGET_S = 0.75
"""Planning per step before the rest waits for the next step (``Fleet.tick(budget_s=...)``): of
LoRR's 1 s, what the other phases of a tick and the robots' reports leave.  The assignment
starts no task's try that its longest try so far would carry past the budget."""
HEURISTIC_WEIGHT = 1.5
"""The weight of the grid bound here (weighted A*: paths within 1.5 times the least cost).
Measured on warehouse_large_5000 with 5,000 robots, 40 steps: 621 errands against 473 with
weight 1 (optimal paths), the searches a third cheaper."""


class LorrDelays:
    """LoRR's execution delays (``delayConfig``), as robots held up step by step.

    As in the start kit's DelayGenerator, each step first counts down every running delay, then
    picks among the robots not delayed: each independently with probability ``pDelay``
    (``bernoulli``), or a Poisson number of them with mean ``robots * pDelay`` (``poisson``);
    each picked robot is held for a duration drawn between ``minDelay`` and ``maxDelay``
    (``uniform`` integers, or ``gaussian`` with mean ``min + ratio * span`` and deviation
    ``std_ratio * span``, rounded and clipped).  A robot is held while its delay runs.

    LoRR counts delays in execution ticks (``agentCounter`` ticks make one action); here one
    tick is read as one step.  Robots are then held about ``agentCounter`` times less often but
    for ``agentCounter`` times longer than in LoRR, so the share of time lost to delays (pDelay
    times the mean duration) is the same.  The random numbers are numpy's, seeded with
    ``seed``: the same model, not LoRR's exact draws.
    """

    def __init__(self, config: DelayConfig, robots: list[str]) -> None:
        self.config = config
        self.robots = robots
        self.remaining = np.zeros(len(robots), dtype=np.int64)
        self.rng = np.random.default_rng(config.seed)
        self.step = -1
        self.current: set[str] = set()
        self.robot_steps_held = 0
        self.events = 0

    def _duration(self, count: int) -> np.ndarray:
        c = self.config
        if c.min_delay == c.max_delay:
            return np.full(count, c.min_delay)
        if c.duration_model == "uniform":
            return self.rng.integers(c.min_delay, c.max_delay + 1, size=count)
        span = c.max_delay - c.min_delay
        drawn = self.rng.normal(c.min_delay + span * c.gauss_mean_ratio, span * c.gauss_std_ratio, size=count)
        return np.clip(np.rint(drawn), c.min_delay, c.max_delay).astype(np.int64)

    def held(self, step: int) -> set[str]:
        """The robots held up at ``step`` (asked once per step, in order)."""
        if step == self.step:
            return self.current
        self.step = step
        np.subtract(self.remaining, 1, out=self.remaining, where=self.remaining > 0)
        free = np.flatnonzero(self.remaining == 0)
        if self.config.event_model == "bernoulli":
            picked = free[self.rng.random(len(free)) < self.config.p_delay]
        else:
            count = min(int(self.rng.poisson(len(self.robots) * self.config.p_delay)), len(free))
            picked = self.rng.choice(free, size=count, replace=False) if count else free[:0]
        self.remaining[picked] = self._duration(len(picked))
        self.events += len(picked)
        self.current = {self.robots[i] for i in np.flatnonzero(self.remaining > 0)}
        self.robot_steps_held += len(self.current)
        return self.current


class LorrTaskFeed:
    """LoRR's task pool for the fleet (a :class:`chronofleet.bench.fleet_sim.TaskFeed`).

    Task ``n`` of the run is line ``n mod m`` of the tasks file, submitted as fleet task ``L<n>``
    with its errands as ``goals`` (a single errand as ``goal``).  The statuses say which errand
    each task is on, which is how errands are counted.
    """

    def __init__(self, tasks: list[tuple[str, ...]], open_tasks: int, lead_steps: int) -> None:
        self.tasks = tasks
        self.open_tasks = open_tasks
        self.lead_steps = lead_steps
        self.revealed = 0
        self.open = 0
        self.errands_done = 0
        self.tasks_done = 0
        self.errands_without_move = 0
        """Errands planned for a robot that already stood on the errand's cell."""
        self.failed: list[str] = []
        self._errand: dict[str, int] = {}  # task -> the errand its statuses last named

    def due(self, step: int) -> list[TaskRequest]:
        due = []
        while self.open < self.open_tasks:
            errands = self.tasks[self.revealed % len(self.tasks)]
            task_id = f"L{self.revealed}"
            due.append(TaskRequest(id=task_id, goals=list(errands)) if len(errands) > 1
                       else TaskRequest(id=task_id, goal=errands[0]))
            self._errand[task_id] = 0
            self.revealed += 1
            self.open += 1
        return due

    def report(self, status: TaskStatus, step: int) -> None:
        task_id = status.task_id
        if task_id not in self._errand:
            return
        if status.state == "planned" and status.planned_arrival_step is not None \
                and status.planned_arrival_step - step <= self.lead_steps:
            self.errands_without_move += 1  # its plan only stands for the lead time: no move
        errand = status.errand or 0
        if errand > self._errand[task_id]:  # the robot reached the errands before this one
            self.errands_done += errand - self._errand[task_id]
            self._errand[task_id] = errand
        if status.state not in ("done", "failed", "rejected"):
            return
        del self._errand[task_id]
        self.open -= 1
        if status.state != "done":
            self.failed.append(f"{task_id}: {status.reason}")
            return  # LoRR tasks never fail; a failed one is dropped and the next revealed
        self.errands_done += 1
        self.tasks_done += 1


@dataclass
class LifelongRow:
    """One run, as a row of ``lifelong.csv``."""

    instance: str
    robots: int
    steps_asked: int
    steps_run: int
    seed: int
    wall_s: float
    errands_done: int
    errands_without_move: int
    tasks_done: int
    errands_per_step: float
    tasks_per_step: float
    plan_first_ms: float
    plan_p50_ms: float
    plan_p99_ms: float
    plan_max_ms: float
    steps_over_1s: int
    coordinator_p50_ms: float
    coordinator_p99_ms: float
    failed_tasks: int
    searches: int
    failed_searches: int
    walled_off_skipped: int
    retries_skipped: int
    delay_events: int
    held_robot_steps: int
    conflicts: int
    other_findings: int
    command: str
    heuristic: str = "exact"
    """The searches' cost-to-go: ``exact`` tables, or ``grid-bound xW`` (weight W)."""
    plan_budget_s: float = 0.0
    """Seconds of planning per tick before what is left waits for the next step (0: none)."""


def percentile_ms(values: list[float], q: float) -> float:
    return round(1000.0 * float(np.percentile(values, q)), 1) if values else 0.0


def run_lifelong(instance: LorrInstance, robots: int, steps: int, *, seed: int = 0,
                 time_limit: float | None = None, command: str = "", heuristic: str = "auto",
                 heuristic_weight: float = 1.0, step_budget: float | None = None) -> tuple[LifelongRow, list[str]]:
    """Run ``robots`` robots of ``instance`` for ``steps`` steps (or until ``time_limit`` s);
    return the row and the audit's findings (as lines, for a report or a failing test)."""
    if not 1 <= robots <= len(instance.starts):
        raise MapFormatError(instance.name, f"asked for {robots} robots; the instance has "
                                            f"{len(instance.starts)} (teamSize)")
    began = time.perf_counter()
    fleet = Fleet(instance.graph, strand_after_steps=10 ** 6, heuristic=heuristic, heuristic_weight=heuristic_weight)
    # a coordinator's heap is large and long-lived (the map's search space: 141,000 states and their
    # moves on the large warehouses; the table, the robots): every full collection of the cyclic
    # collector walks all of it, 12 of up to 1.1 s each in 40 steps of 5,000 robots.  So the heap
    # built at start-up is frozen out of its way (``simulate(freeze_heap=True)``, after the robots
    # announced) and full collections are ten times rarer than by default
    gc.collect()
    gc.freeze()
    gc.set_threshold(700, 10, 100)
    starts = {f"r{i}": instance.starts[i] for i in range(robots)}
    feed = LorrTaskFeed(instance.tasks, instance.problem.tasks_revealed(robots), fleet.lead_steps)
    delays = LorrDelays(instance.problem.delay, list(starts))
    run = simulate(fleet, robots=robots, steps=steps, seed=seed, starts=starts, feed=feed,
                   held=delays.held, time_limit=time_limit, budget_s=step_budget, freeze_heap=True)
    wall = time.perf_counter() - began
    report = audit_plan(instance.graph, run.trajectories())
    conflicts = sum(report.count(kind) for kind in CONFLICT_KINDS)
    ran = len(run.tick_seconds)
    row = LifelongRow(
        instance.name, robots, steps, ran, seed, round(wall, 1), feed.errands_done, feed.errands_without_move,
        feed.tasks_done,
        round(feed.errands_done / ran, 3), round(feed.tasks_done / ran, 3),
        round(1000.0 * run.tick_seconds[0], 1),
        percentile_ms(run.tick_seconds, 50), percentile_ms(run.tick_seconds, 99),
        percentile_ms(run.tick_seconds, 100), sum(t > SLOW_STEP_SECONDS for t in run.tick_seconds),
        percentile_ms(run.coordinator_seconds, 50), percentile_ms(run.coordinator_seconds, 99),
        len(feed.failed), fleet.counters.searches, fleet.counters.searches_failed, fleet.counters.searches_skipped,
        fleet.counters.retries_skipped, delays.events, delays.robot_steps_held, conflicts,
        len(report.findings) - conflicts, command,
        fleet.state.heuristic + (f" x{heuristic_weight:g}" if fleet.state.heuristic != "exact" else ""),
        step_budget or 0.0)
    return row, [f"{f.kind}: {f.message}" for f in report.findings] + feed.failed


# -- results ------------------------------------------------------------------------------------

COLUMNS = [f.name for f in fields(LifelongRow)]


CASTS = {"int": int, "float": float, "str": str}
"""The CSV's columns back to the row's field types (spelled as strings: annotations are lazy)."""


def read_rows(path: Path) -> list[LifelongRow]:
    if not path.exists():
        return []
    with path.open(newline="") as handle:
        return [LifelongRow(**{f.name: CASTS[str(f.type)](raw[f.name]) for f in fields(LifelongRow)
                               if raw.get(f.name) not in (None, "")})  # rows of older runs lack the last columns
                for raw in csv.DictReader(handle)]


def merge_rows(old: list[LifelongRow], new: list[LifelongRow]) -> list[LifelongRow]:
    """``old`` with the rows of the same run (instance, robots, steps asked, seed) replaced."""
    def key(r: LifelongRow) -> tuple:
        return r.instance, r.robots, r.steps_asked, r.seed
    replaced = {key(r) for r in new}
    rows = [r for r in old if key(r) not in replaced] + new
    return sorted(rows, key=lambda r: (r.instance, r.robots, r.steps_asked, r.seed))


def write_csv(rows: list[LifelongRow], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(asdict(r) for r in rows)


def plot(rows: list[LifelongRow], path: Path) -> Path:
    """Throughput and planning time per step against the number of robots, one colour per instance.

    Throughput is drawn only for runs that ran every step asked: a run cut short by its time
    limit ran a handful of steps, and its per-step counts are those of the start-up.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
    for index, name in enumerate(sorted({r.instance for r in rows})):
        colour = f"C{index}"
        mine = sorted((r for r in rows if r.instance == name), key=lambda r: r.robots)
        whole = [r for r in mine if r.steps_run == r.steps_asked]
        if whole:
            left.plot([r.robots for r in whole], [r.errands_per_step for r in whole], marker="o", color=colour,
                      label=f"{name}: errands")
            left.plot([r.robots for r in whole], [r.tasks_per_step for r in whole], marker="x", linestyle="--",
                      color=colour, label=f"{name}: tasks")
        ks = [r.robots for r in mine]
        right.plot(ks, [r.plan_p50_ms / 1000 for r in mine], marker="o", color=colour, label=f"{name}: p50")
        right.plot(ks, [r.plan_p99_ms / 1000 for r in mine], marker="^", linestyle="--", color=colour,
                   label=f"{name}: p99")
    right.axhline(SLOW_STEP_SECONDS, color="red", linewidth=0.8, label="LoRR's 1 s per step")
    left.set(xlabel="robots", ylabel="done per step", title="Throughput (runs of all the steps asked)",
             xscale="log")
    right.set(xlabel="robots", ylabel="planning time per step (s)", title="Planning per step (Fleet.tick)",
              xscale="log", yscale="log")
    from matplotlib.ticker import NullFormatter, ScalarFormatter

    counts = sorted({r.robots for r in rows})
    for ax in (left, right):
        ax.set_xticks(counts)
        ax.xaxis.set_major_formatter(ScalarFormatter())
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.tick_params(axis="x", labelrotation=45, labelsize=7)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


HEADERS = ["Instance", "Robots", "Cost-to-go; planning budget s", "Steps (run of asked)", "Wall s", "Errands done (of them without a move)",
           "Tasks done",
           "Errands / step", "Tasks / step", "Planning step 0 ms", "Planning p50 / p99 / max ms",
           "Steps planned over 1 s",
           "Coordinator p50 / p99 ms", "Failed tasks",
           "Searches (failed; walled off, not run; retries not run)", "Delays (events, robot-steps held)",
           "Executed conflicts", "Other audit findings"]


METHOD = (
    "The pure fleet model (`chronofleet.shared.fleet.Fleet`) driven step by step by `chronofleet.bench.fleet_sim.simulate` on "
    "LoRR start-kit problems (`maps/lorr/`): robots start on the agents file's first k locations, "
    "`numTasksReveal * k` tasks are open at any time (revealed in file order as others finish), "
    "LoRR's `delayConfig` holds robots up (one LoRR tick read as one step: same share of time lost, "
    "fewer and longer delays), and the executed tracks are audited by `chronofleet.shared.audit` (executed "
    "conflicts must be 0). One step is one move; there are no rotation actions (LoRR has them)."
)
INTERIM = (
    "**Tasks of several errands** are the fleet's own (`TaskRequest.goals`): a LoRR task is "
    "submitted whole, given to the idle robot with the cheapest route to its first errand, and "
    "planned one errand after the other for that robot; a *task* is done with its last errand. "
    "Tasks have 1 errand in warehouse_small_200, 2 in warehouse_large_5000, 3 in "
    "fulfill-example_2500."
)
TIMES = (
    "*Planning* is the wall time of `Fleet.tick` per step (assignment, searches, order updates, "
    "releases): step 0 alone, then p50 / p99 / max over all the steps run, step 0 included; *steps "
    "planned over 1 s* held against LoRR's 1 s per step. With a *planning budget* (`--plan-budget`, "
    "0.75 s by default since revision ee0b639; older rows: none) a step's assignment stops there "
    "and what it has not planned waits for the next step, as in the daemon; before, step 0 planned "
    "every robot at once. *Cost-to-go*: exact tables, or the grid bound with its weight "
    "(`--heuristic`, `--heuristic-weight`; docs/planning.md). *Coordinator* "
    "adds the submits and every robot's progress report of the step. Coordinator CPU share does not "
    "apply (no daemon here). A run stopped by `--time-limit` shows fewer steps run than asked; its "
    "per-step counts are those of its first few steps (start-up), so the plot leaves them out."
)
COUNTS = (
    "*Without a move*: errands planned for a robot that already stood on the errand's cell (the "
    "Fleet gives each task, in queue order, the idle robot with the cheapest route, and robots park on their last "
    "errand's cell, which later tasks of the file often name again); LoRR would count them too. "
    "*Searches*: single-robot searches run to plan a task's robot, *failed* those that found no "
    "conflict-free path; *walled off*: tries answered without a search because parked robots wall "
    "the goal off; *retries not run*: steps a task whose search had failed was passed over by the "
    "retry gate because nothing it ran into had been let go (`FleetCounters.retries_skipped`). "
    "*Failed tasks* gave up after 100 attempts (the next task is then revealed)."
)


FINDINGS = (
    "## What the figures say\n\n"
    "**0 executed conflicts in every run.** On the 500x140 maps every step is now planned within "
    "LoRR's 1 s: `warehouse_large_5000` with all 5,000 robots ran its 100 steps at "
    "a p50 / p99 / max of 694 / 830 / 850 ms (no step over 1 s) for 26.1 errands per step (re-measured with the goal-wait deferral and late robots' shadows, 2026-12-22 07:00 UTC, load 0.7-0.9; with the deferral alone 715 / 914 / 1,085 ms and 20.4 errands; 741 / 908 / 1,009 ms and 14.0 errands before both; before this work: 19 steps in 12 minutes, step 0 231 s, median 30 s); `fulfill-example_2500` with its 2,500 robots at a p50 / p99 / max of 581 / 872 / 915 ms and 11.6 errands per step (with the deferral and the shadows, 07:02 UTC, load 0.4-0.8; with the deferral alone 282 / 753 / 753 ms and 11.5: the shadows of its many late robots take much of the budget; before the deferral 567 / 789 / "
    "867 ms and 11.1 errands per step; before this work: step 0 38 s, then p50 1.6 s, p99 7.9 s, 83 of 100 steps over 1 s, "
    "11.7 errands per step); with 1,000 robots p50 / p99 133 / 748 ms on warehouse_large (before 404 / 3,730 ms) and 98 / 741 ms on fulfill (before 289 / 1,839 ms), 6.0 and 5.9 errands per step (before 6.3 and 6.1). "
    "What a step cost before (cProfile, 1,000 robots on warehouse_large, 12 steps): exact "
    "cost-to-go tables were 43 of 60 s of planning (1,602 Dijkstras over 141,000 (cell, heading) "
    "states, 26 ms each), the searches themselves 2.6 s. What changed: (1) on these grids the "
    "searches' cost-to-go is a bound made in about 1 ms (a breadth-first walk over the cells "
    "plus the turns the goal's direction forces, admissible and consistent: "
    "`shared/grid_bound.py`), weighted by 1.5 here (weighted A*: paths within 1.5 times the "
    "least cost; with 5,000 robots 621 errands in 40 steps against 473 with weight 1, the "
    "searches a third cheaper); (2) each step plans for 0.75 s at most (`--plan-budget`, "
    "`Fleet.tick(budget_s=...)`), and no task's try is started that the step's longest try "
    "would carry past it: what is not planned waits for the next step, as in the daemon, so "
    "step 0 no longer plans 5,000 robots at once but some 50-100 a step; (3) what grew with the "
    "fleet: the nearest idle robot is one vectorised look-up over the round's pool, the "
    "walled-off check before a retry is a compiled walk (it was 100-130 ms in Python), the "
    "table keeps parking steps as an array for the search (a loop over 5,000 parked robots per "
    "search before), moving a robot aside reads the queue's goals once per round (13 ms a time "
    "with 7,500 queued tasks), and the run's start-up heap is frozen out of the cyclic "
    "collector's way (12 full collections of up to 1.1 s each in 40 steps of 5,000 robots). "
    "What limits these runs now: at 2,500-5,000 robots the planning budget, 38-60 searches a "
    "step, of which one in six or seven fails at the expansion budget (30,000) on routes of "
    "300 steps and more through a dense table and costs 25-45 ms (profiled: about half of all "
    "planning time); with 5,000 robots and 7,500 open tasks, 100 steps of 60 searches are the "
    "start-up, and the throughput per step is that of the start-up, not of a steady state. "
    "On `warehouse_small_200` (exact tables: below 40,000 states) the runs did the same errands "
    "as before step for step, with p99 12 / 9 / 22 / 30 / 72 ms at 25-200 robots (before 22 / 33 / "
    "45 / 73 / 140 ms). Windowed planning (conflicts resolved within a window, replanned every few steps) "
    "would cut both and is not done here. At 1,000 robots, where planning is not the limit, "
    "weight 1.5 costs a little throughput: on fulfill-example_2500 with 1,000 robots weight 1 did 1,195 errands in 199 steps against 1,172 in 200 with weight 1.5 (a 55-second run outside the table), and the exact tables did 1,226 before. The machine is shared (load averages "
    "between 2.2 and 6.3 at the start and end of these runs, `/proc/loadavg`): times are high by up to a "
    "factor of two. (These runs: revisions ee0b639 and after, 2026-12-22 02:52-03:22 UTC, one command after another under the benchmark lock; warehouse_small_200 did the same errands as before, step for step, in less planning time; the machine section above is that of the report's rendering.)"
)


def render(rows: list[LifelongRow], plot_name: str) -> str:
    table = [[r.instance, r.robots, f"{r.heuristic}; {r.plan_budget_s or 'none'}", f"{r.steps_run} of {r.steps_asked}", r.wall_s,
              f"{r.errands_done} ({r.errands_without_move})", r.tasks_done,
              r.errands_per_step, r.tasks_per_step, r.plan_first_ms,
              f"{r.plan_p50_ms} / {r.plan_p99_ms} / {r.plan_max_ms}", r.steps_over_1s,
              f"{r.coordinator_p50_ms} / {r.coordinator_p99_ms}", r.failed_tasks,
              f"{r.searches} ({r.failed_searches}; {r.walled_off_skipped}; {r.retries_skipped})",
              f"{r.delay_events}, {r.held_robot_steps}", r.conflicts, r.other_findings] for r in rows]
    commands = sorted({r.command for r in rows if r.command})
    return "\n\n".join([
        "# Lifelong operation on the League of Robot Runners' instances (bench/lifelong.py)",
        METHOD, INTERIM, TIMES, COUNTS,
        "## Commands", "\n".join(f"    {c}" for c in commands) or "(none recorded)",
        "## Machine", machine_markdown(),
        "## Results", markdown_table(HEADERS, table),
        f"![throughput and planning time against robots]({plot_name})",
        FINDINGS,
    ]) + "\n"


def load_instance(name: str) -> LorrInstance:
    """An instance by name (``warehouse_small_200``) from ``maps/lorr``, or by path to its .json."""
    path = Path(name) if name.endswith(".json") else LORR_DIR / f"{name}.json"
    return load_lorr_problem(path)


def parse_counts(text: str) -> list[int]:
    try:
        counts = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected robot counts like 50,100,200, got {text!r}") from None
    if not counts or min(counts) < 1:
        raise argparse.ArgumentTypeError(f"robot counts must be positive integers, got {text!r}")
    return counts


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m chronofleet.bench.lifelong", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--instance", default="warehouse_small_200",
                        help="a problem in maps/lorr (warehouse_small_200, warehouse_large_5000, "
                             "fulfill-example_2500) or a path to a LoRR .json")
    parser.add_argument("--robots", type=parse_counts, default=None,
                        help="robot counts to run, e.g. 50,100,200 (default: the problem's teamSize)")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0, help="seed of the run's own random draws")
    parser.add_argument("--time-limit", type=float, default=None,
                        help="stop a run after this many seconds of wall time (steps run are reported)")
    parser.add_argument("--plan-budget", type=float, default=PLAN_BUDGET_S,
                        help="seconds of planning per step; tasks not planned by then wait for the next "
                             f"step, as in the daemon (default {PLAN_BUDGET_S}; 0: no limit)")
    parser.add_argument("--heuristic", choices=["auto", "exact", "grid-bound"], default="auto",
                        help="the searches' cost-to-go (Fleet(heuristic=...); auto: the grid bound on large grids)")
    parser.add_argument("--heuristic-weight", type=float, default=HEURISTIC_WEIGHT,
                        help=f"weight of the grid bound (weighted A*; default {HEURISTIC_WEIGHT}, 1: optimal paths)")
    parser.add_argument("--out", type=Path, default=RESULTS_DIR / "lifelong.md",
                        help="the report; the .csv and .png go beside it")
    parser.add_argument("--render", action="store_true",
                        help="run nothing: write the report and the plot again from the .csv")
    args = parser.parse_args(argv)
    csv_path = args.out.with_suffix(".csv")
    if args.render:
        return write_report(read_rows(csv_path), args.out)
    if args.steps < 1:
        parser.error(f"--steps must be positive, got {args.steps}")
    given = argv if argv is not None else sys.argv[1:]
    command = "python -m chronofleet.bench.lifelong " + " ".join(shlex.quote(a) for a in given)
    try:
        instance = load_instance(args.instance)
        counts = args.robots or [instance.problem.team_size]
        rows = []
        for robots in counts:
            row, findings = run_lifelong(instance, robots, args.steps, seed=args.seed,
                                         time_limit=args.time_limit, command=command, heuristic=args.heuristic,
                                         heuristic_weight=args.heuristic_weight,
                                         step_budget=args.plan_budget if args.plan_budget > 0 else None)
            rows.append(row)
            print(" | ".join(f"{k}={v}" for k, v in asdict(row).items() if k != "command"), flush=True)
            for line in findings[:10]:
                print(f"  {line}")
    except MapFormatError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    rows = merge_rows(read_rows(csv_path), rows)
    write_csv(rows, csv_path)
    return write_report(rows, args.out)


def write_report(rows: list[LifelongRow], out: Path) -> int:
    """Write the report and the plot from ``rows``; exit status 1 if any run had an executed conflict."""
    if not rows:
        print(f"error: no results in {out.with_suffix('.csv')}", file=sys.stderr)
        return 2
    png = plot(rows, out.with_suffix(".png"))
    out.write_text(render(rows, png.name))
    print(f"written: {out}, {out.with_suffix('.csv')}, {png}")
    return 0 if all(r.conflicts == 0 for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
