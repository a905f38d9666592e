"""``python -m chronofleet.bench.fleet_throughput``: chronofleet.bench.execution's A/B run on the pure fleet model, and where
its throughput goes.

``chronofleet.bench.execution`` runs A (200 robots, 10 % stalls) and B (no stalls) through the daemon and a real
swarm on ``maps/warehouse-large.yaml``, with a dispatcher that keeps one unfinished random task per
robot.  This is the same run on the pure :class:`chronofleet.shared.fleet.Fleet`, driven by
:func:`chronofleet.bench.fleet_sim.simulate` (the robots' own plan follower; a release reaches a robot half a
step after it is made, as live) with the same feed: ``--open`` unfinished tasks at any time (by
default one per robot), random goals, no two unfinished tasks to one goal.  No wall clock: a step
lasts as long as the fleet needs, so what this measures is the fleet's *rules* (assignment, retries,
releases) and the time its tick takes, which the daemon has to fit into 0.1 s.

Where the time of a task goes (summed over the tasks done, in steps):

* **queued**: from its put to its plan (no idle robot, or its searches failed);
* **to the goal on the free map**: the robot's cheapest route from where it stood (the least a
  task can take once planned);
* **planned beyond that**: the plan's own waits and detours around the others; of which
  **for the goal**: the steps it had to wait at least because robots planned earlier drive
  through its goal after it could be there (it may park only after the last of them);
* **late**: arrival after the planned arrival step (waits at the release gate, stalls).

And per run: tasks per 100 steps, the tick's wall time (p50 / p99), searches run, failed and
skipped, the robots' held steps, and the audit of the executed tracks (0 conflicts).
"""

from __future__ import annotations

import argparse
import heapq
import itertools
import random
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from chronofleet.bench import MAPS_DIR, RESULTS_DIR, machine_markdown, markdown_table
from chronofleet.bench.fleet_sim import simulate
from chronofleet.files.maps import load_map
from chronofleet.shared.audit import CONFLICT_KINDS, audit_plan
from chronofleet.shared.fleet import Fleet
from chronofleet.shared.protocol import TaskRequest, TaskStatus


class OpenTasksFeed:
    """chronofleet.bench.execution's lifelong dispatcher as a :class:`chronofleet.bench.fleet_sim.TaskFeed`: ``target``
    unfinished tasks at any time, random goals (seeded), none to a goal an unfinished task has."""

    def __init__(self, nodes: list[str], target: int, seed: int):
        self.nodes = nodes
        self.target = target
        self.rng = random.Random(seed)
        self.put = 0
        self.open: dict[str, str] = {}  # task -> goal
        self.put_step: dict[str, int] = {}
        self.planned_step: dict[str, int] = {}
        self.planned_arrival: dict[str, int] = {}
        self.planned_robot: dict[str, str] = {}
        self.done: list[tuple[str, int]] = []  # (task, step done)
        self.failed: list[str] = []

    def due(self, step: int) -> list[TaskRequest]:
        busy = set(self.open.values())
        batch = []
        while len(self.open) < self.target:
            goal = self.rng.choice(self.nodes)
            if goal in busy:
                continue
            busy.add(goal)
            task = TaskRequest(id=f"T{self.put:06d}", goal=goal)
            self.open[task.id] = goal
            self.put_step[task.id] = step
            self.put += 1
            batch.append(task)
        return batch

    def report(self, status: TaskStatus, step: int) -> None:
        if status.task_id not in self.open:
            return
        if status.state == "planned":
            self.planned_step[status.task_id] = step
            self.planned_arrival[status.task_id] = status.planned_arrival_step or step
            self.planned_robot[status.task_id] = status.robot or ""
        elif status.state == "accepted" and status.task_id in self.planned_step:
            del self.planned_step[status.task_id]  # handed back: queued again
        elif status.state in ("done", "failed", "rejected"):
            del self.open[status.task_id]
            if status.state == "done":
                self.done.append((status.task_id, step))
            else:
                self.failed.append(f"{status.task_id}: {status.reason}")


@dataclass
class Run:
    name: str
    robots: int
    open_tasks: int
    steps: int
    delay_prob: float
    tasks_done: int
    per_100_steps: float
    queued_steps: float      # per task done, mean
    planned_at_once: float   # share of the tasks done that were planned in the step they were put
    free_route_steps: float
    planned_extra_steps: float
    goal_wait_steps: float
    late_steps: float
    tick_p50_ms: float
    tick_p99_ms: float
    tick_max_ms: float
    searches: int
    searches_failed: int
    searches_skipped: int
    retries_skipped: int
    deferred: str  # tries deferred for the goal / visits planned
    held_steps: int
    failed_tasks: int
    conflicts: int
    wall_s: float
    notes: list[str] = field(default_factory=list)


def free_steps(fleet: Fleet, start: str, goal: str) -> int:
    """Steps of the fewest-step route from ``start`` to ``goal`` on the empty map (BFS over lanes,
    each lane its duration)."""
    g = fleet.compiled
    s, t = g.node_index[start], g.node_index[goal]
    dist = {s: 0}
    heap = [(0, s)]
    while heap:
        d, n = heapq.heappop(heap)
        if n == t:
            return d
        if d > dist[n]:
            continue
        for e in g.out_edges[n]:
            v = int(g.edge_target[e])
            nd = d + int(g.edge_tau[e])
            if nd < dist.get(v, 1 << 60):
                dist[v] = nd
                heapq.heappush(heap, (nd, v))
    return 0


def mean_trip_steps(graph_path: Path) -> float:
    """The mean of the fewest steps between two distinct nodes of the map, over every ordered pair
    (the least a task takes once planned, if its robot stood anywhere at random: with each task
    given to the robot that just finished, a task's cycle is at least this plus the lead steps)."""
    from scipy.sparse import csr_matrix  # type: ignore[import-untyped]
    from scipy.sparse.csgraph import shortest_path  # type: ignore[import-untyped]

    g = load_map(graph_path).compile()
    heads = [n for n in range(g.node_count) for _ in g.out_edges[n]]
    tails = [int(g.edge_target[e]) for n in range(g.node_count) for e in g.out_edges[n]]
    taus = [int(g.edge_tau[e]) for n in range(g.node_count) for e in g.out_edges[n]]
    dist = shortest_path(csr_matrix((taus, (heads, tails)), shape=(g.node_count, g.node_count)), directed=True)
    finite = dist[np.isfinite(dist) & (dist > 0)]
    return float(finite.mean())


def run_once(name: str, graph_path: Path, robots: int, open_tasks: int, steps: int, delay_prob: float,
             seed: int, method: str = "min-cost", gating: bool = True, deferral: bool = True,
             shadow_late: bool = True, visits: bool = True, detours: bool = True) -> Run:
    graph = load_map(graph_path)
    # the daemon's settings: re-timing 8 steps late, a lost robot routed around after 100 steps
    fleet = Fleet(graph, strand_after_steps=100, replan_delay_steps=8)
    fleet.assignment.method = method
    fleet.assignment.gating = gating
    fleet.assignment.deferral = deferral
    fleet.assignment.shadow_late = shadow_late
    fleet.assignment.visits = visits
    if not detours:
        fleet.assignment.detour_factor = 0.0
    feed = OpenTasksFeed(list(graph.nodes), open_tasks, seed)
    where: dict[str, tuple[str, int]] = {}  # robot -> (node, step) when its last task was planned
    goal_held: dict[str, int] = {}  # task -> the last step another robot held its goal when it was planned

    class Recording:
        """The feed, plus where each planned task's robot stood (for the free-route lower bound)."""

        def due(self, step: int) -> list[TaskRequest]:
            return feed.due(step)

        def report(self, status: TaskStatus, step: int) -> None:
            if status.state == "planned" and status.robot is not None and status.task_id in feed.open:
                record = fleet.robots[status.robot]
                where[status.task_id] = (record.plan[0], step)
                goal = fleet.compiled.node_index[fleet.tasks[status.task_id].goal]
                goal_held[status.task_id] = fleet.table.last_step_held_by_others(goal, status.robot)
            feed.report(status, step)

    began = time.perf_counter()
    result = simulate(fleet, robots=robots, steps=steps, seed=seed, delay_prob=delay_prob, feed=Recording())
    wall = time.perf_counter() - began
    report = audit_plan(graph, result.trajectories())
    conflicts = sum(report.count(k) for k in CONFLICT_KINDS)
    queued, free, extra, goal_wait, late = [], [], [], [], []
    for task, done_step in feed.done:
        planned = feed.planned_step.get(task)
        if planned is None or task not in where:
            continue
        queued.append(planned - feed.put_step[task])
        f = free_steps(fleet, where[task][0], fleet.tasks[task].goal)
        free.append(f)
        arrival = feed.planned_arrival[task]
        extra.append(max(0, arrival - planned - fleet.lead_steps - f))
        goal_wait.append(max(0, goal_held[task] + fleet.table.gap + 1 - (planned + fleet.lead_steps + f)))
        late.append(max(0, done_step - arrival))
    at_once = round(sum(q == 0 for q in queued) / len(queued), 3) if queued else 0.0  # planned in the step put
    ticks = result.tick_seconds
    c = fleet.counters
    label = method + ("" if gating else ", no retry gate") + ("" if deferral else ", no goal-wait deferral") \
        + ("" if shadow_late else ", late robots not shadowed") + ("" if visits else ", no visits") \
        + ("" if detours else ", no detour limit")
    return Run(f"{name} ({label}, seed {seed})", robots, open_tasks, steps, delay_prob, len(feed.done), round(100 * len(feed.done) / steps, 1),
               _mean(queued), at_once, _mean(free), _mean(extra), _mean(goal_wait), _mean(late),
               round(1000 * float(np.percentile(ticks, 50)), 1), round(1000 * float(np.percentile(ticks, 99)), 1),
               round(1000 * max(ticks), 1), c.searches, c.searches_failed, c.searches_skipped, c.retries_skipped,
               f"{c.tasks_deferred} / {c.visits_planned}",
               sum(result.blocked.values()), len(feed.failed), conflicts, round(wall, 1), feed.failed[:5])


def _mean(values: list[int]) -> float:
    return round(statistics.fmean(values), 1) if values else 0.0


HEADERS = ["Run", "Robots", "Open tasks", "Steps", "Stalls", "Tasks done", "Tasks / 100 steps",
           "Per task: queued / free route / planned extra (for the goal) / late (steps)",
           "Planned in the step put", "Tick p50 / p99 / max ms",
           "Searches (failed, skipped walled-off, retries not run)", "Tries deferred for the goal / visits planned", "Held robot-steps", "Failed tasks",
           "Executed conflicts", "Wall s"]


def row(r: Run) -> list[object]:
    return [r.name, r.robots, r.open_tasks, r.steps, r.delay_prob, r.tasks_done, r.per_100_steps,
            f"{r.queued_steps} / {r.free_route_steps} / {r.planned_extra_steps} ({r.goal_wait_steps}) / {r.late_steps}",
            f"{100 * r.planned_at_once:.1f} %", f"{r.tick_p50_ms} / {r.tick_p99_ms} / {r.tick_max_ms}",
            f"{r.searches} ({r.searches_failed}, {r.searches_skipped}, {r.retries_skipped})", r.deferred,
            r.held_steps, r.failed_tasks, r.conflicts, r.wall_s]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m chronofleet.bench.fleet_throughput", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--map", type=Path, default=MAPS_DIR / "warehouse-large.yaml")
    parser.add_argument("--robots", type=int, default=200)
    parser.add_argument("--open", type=int, nargs="+", default=None,
                        help="unfinished tasks kept open (default: one per robot); several: one run each")
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--seed", type=int, nargs="+", default=[1])
    parser.add_argument("--gate", default="on", help="the retry gate: on, off, or on,off (one run each)")
    parser.add_argument("--deferral", default="on", help="the goal-wait deferral: on, off, or on,off (one run each)")
    parser.add_argument("--shadow", default="on",
                        help="late robots' shadows while planning: on, off, or on,off (one run each)")
    parser.add_argument("--visits", default="on",
                        help="passing through goals that robots drive through: on, off, or on,off (one run each)")
    parser.add_argument("--detours", default="on",
                        help="the detour limit on plans: on, off, or on,off (one run each)")
    parser.add_argument("--runs", default="A,B", help="A (10 %% stalls), B (none), or both")
    parser.add_argument("--methods", default="min-cost",
                        help="assignment methods to compare: min-cost, in-order (comma-separated)")
    parser.add_argument("--out", type=Path, default=RESULTS_DIR / "fleet_throughput.md", help="the markdown report")
    args = parser.parse_args(argv)
    runs = []
    for open_tasks in args.open or [args.robots]:
        for name in args.runs.split(","):
            for method in args.methods.split(","):
                for gate in args.gate.split(","):
                    for deferral in args.deferral.split(","):
                        for shadow in args.shadow.split(","):
                            for visits, detours in itertools.product(args.visits.split(","), args.detours.split(",")):
                                for seed in args.seed:
                                    delay = {"A": 0.1, "B": 0.0}[name]
                                    r = run_once(name, args.map, args.robots, open_tasks, args.steps, delay, seed,
                                                 method, gate == "on", deferral == "on", shadow == "on", visits == "on",
                                                 detours == "on")
                                    print(" | ".join(str(c) for c in row(r)), flush=True)
                                    for note in r.notes:
                                        print("  failed:", note)
                                    runs.append(r)
    if runs:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text("\n\n".join([
            "# chronofleet.bench.execution's A/B run on the pure fleet model (bench/fleet_throughput.py)",
            __doc__.split("\n\n", 1)[1].strip() if __doc__ else "",
            "## Machine", machine_markdown(),
            f"The map's mean trip between two random nodes (fewest steps, every ordered pair): "
            f"{mean_trip_steps(args.map):.1f} steps.",
            "## Results", markdown_table(HEADERS, [row(r) for r in runs]),
        ]) + "\n")
    return 0 if all(r.conflicts == 0 for r in runs) else 1


if __name__ == "__main__":
    raise SystemExit(main())
