"""The metrics of the paper's Tables 3-5, computed from a problem and the plan a planner gave.

Pure functions: no clocks, no files.  Times and memory are measured by the caller and passed in.
Definitions (the paper states most of them in one line; the exact reading is ours):

* **success** -- every robot was planned *and* the independent audit (:mod:`chronofleet.shared.audit`)
  found nothing wrong.  A plan with unplanned robots, a time-out, or any finding is a failure.
* **collision** -- the audit found vertex, edge or swap conflicts.  They are counted and
  reported, never hidden; a colliding plan is never a success.
* **makespan**, **sum of costs** -- of the planned robots (:attr:`Plan.makespan`,
  :attr:`Plan.sum_of_costs`, the planner's composite cost ``wd*d + wp*P + w_wait*waits``).
* **waiting time** of a robot -- the steps before its arrival at which it stays on the node it
  was on (two equal consecutive *node* entries; repeated ``"u->v"`` entries are travel on a long
  lane, not waiting).  The run's value is the maximum over robots.
* **additional delay** of a robot -- its arrival step minus the arrival step of its own
  unconstrained optimum: the same single-robot search core the planners use
  (:func:`chronofleet.shared.planners.safe_interval_search.plan_robot`) on an empty reservation table.
  It can be negative: the optimum minimises cost, not time, and a constrained robot may take a
  path that arrives sooner but costs more.
* **starved** -- a robot whose cost exceeds ``1.5 x`` its unconstrained optimal cost
  (:meth:`SearchSpace.free_path_cost`), i.e. "increased by more than 50 % due to conflicts".
* **path optimality ratio** -- sum of costs over the sum of costs of the optimal baseline (CBS)
  on the same instance, only when both solved it completely.
* **turn efficiency** -- the share of paths with at most three turns; a turn is a change of
  direction between consecutive moves, directions taken from the node coordinates, waits and
  long-lane entries ignored.

Waiting, delay, starvation and turns are over the planned robots (unplanned robots have no
path); how many were unplanned is reported next to them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from chronofleet.shared.audit import AuditReport, audit_plan
from chronofleet.shared.graph import Graph, heading_between
from chronofleet.shared.costs import unsigned_turn
from chronofleet.shared.plan import Plan, RobotPlan, is_edge_position
from chronofleet.shared.planners import Agent, Problem
from chronofleet.shared.planners.safe_interval_search import plan_robot
from chronofleet.shared.reservations import ReservationTable

STARVATION_FACTOR = 1.5
SMOOTH_TURNS = 3
"""A path with at most this many turns counts as smooth (turn efficiency)."""
_EPS = 1e-9


# -- per path -------------------------------------------------------------------------------

def wait_steps(path: list[str]) -> int:
    """Steps a robot stands on a node before its last entry (waiting or turning on the spot)."""
    return sum(1 for a, b in zip(path, path[1:]) if a == b and not is_edge_position(a))


def node_sequence(path: list[str], graph: Graph | None = None) -> list[str]:
    """The nodes a path visits in order, without waits and without the on-lane entries.

    With ``graph``, entries that are not nodes of it are dropped too: a malformed plan is the
    audit's to report, and the metrics should still say what they can about it.
    """
    nodes: list[str] = []
    for entry in path:
        if is_edge_position(entry) or (graph is not None and entry not in graph):
            continue
        if not nodes or nodes[-1] != entry:
            nodes.append(entry)
    return nodes


def move_directions(graph: Graph, path: list[str]) -> list[float]:
    """Direction of every move, in degrees, from the coordinates of its two nodes."""
    nodes = node_sequence(path, graph)
    out = []
    for u, v in zip(nodes, nodes[1:]):
        a, b = graph.nodes[u], graph.nodes[v]
        out.append(heading_between(a.x, a.y, b.x, b.y))
    return out


def turn_count(graph: Graph, path: list[str]) -> int:
    """Changes of direction between consecutive moves (a U-turn is one turn)."""
    directions = move_directions(graph, path)
    return sum(1 for a, b in zip(directions, directions[1:]) if unsigned_turn(b - a) > 1e-6)


def path_distance(graph: Graph, path: list[str]) -> float:
    """Distance driven: the lengths of the lanes taken (straight lines where there is no lane)."""
    nodes = node_sequence(path, graph)
    total = 0.0
    for u, v in zip(nodes, nodes[1:]):
        if graph.has_edge(u, v):
            total += graph.edge(u, v).distance
        else:
            a, b = graph.nodes[u], graph.nodes[v]
            total += math.hypot(b.x - a.x, b.y - a.y)
    return total


# -- per robot ------------------------------------------------------------------------------

@dataclass(frozen=True)
class FreeOptimum:
    """A robot's own unconstrained optimum: its cost and the step at which it would arrive."""

    cost: float
    arrival_step: int | None  # None if its goal cannot be reached at all


def free_optimum(problem: Problem, agent: Agent) -> FreeOptimum:
    """What the robot would pay, and when it would arrive, alone on the map."""
    space = problem.space
    start, goal = problem.start_index(agent), problem.goal_index(agent)
    cost = space.free_path_cost(space.heading_state(start, agent.heading), goal)
    if not math.isfinite(cost):
        return FreeOptimum(cost, None)
    alone = plan_robot(space, ReservationTable(space.graph), agent.id, start, goal, start_heading=agent.heading)
    return FreeOptimum(cost, alone.path.last_step if alone.ok else None)


@dataclass(frozen=True)
class RobotMetrics:
    """One planned robot's path measured against its unconstrained optimum."""

    id: str
    cost: float
    free_cost: float
    arrival_step: int
    free_arrival_step: int | None
    wait_steps: int
    turns: int
    distance: float

    @property
    def delay(self) -> int | None:
        """Arrival step minus the unconstrained arrival step."""
        return None if self.free_arrival_step is None else self.arrival_step - self.free_arrival_step

    @property
    def starved(self) -> bool:
        return self.cost > STARVATION_FACTOR * self.free_cost + _EPS

    @property
    def smooth(self) -> bool:
        return self.turns <= SMOOTH_TURNS


def robot_metrics(graph: Graph, robot: RobotPlan, free: FreeOptimum) -> RobotMetrics:
    return RobotMetrics(
        id=robot.id,
        cost=robot.cost,
        free_cost=free.cost,
        arrival_step=robot.arrival_step,
        free_arrival_step=free.arrival_step,
        wait_steps=wait_steps(robot.path),
        turns=turn_count(graph, robot.path),
        distance=path_distance(graph, robot.path),
    )


# -- per run --------------------------------------------------------------------------------

@dataclass(frozen=True)
class RunMetrics:
    """Everything the paper's tables report about one planner on one instance.

    Fields that have no value for this run (no robot planned, no reference plan, memory not
    measured) are None, so that aggregates skip them rather than count them as zero.
    """

    robots: int
    solved: int
    success: bool
    vertex_conflicts: int
    edge_conflicts: int
    swap_conflicts: int
    audit_findings: int
    makespan: int
    sum_of_costs: float
    lower_bound: float
    planning_time_s: float
    peak_memory_mb: float | None
    max_wait_steps: int | None
    mean_delay: float | None
    starved_pct: float | None
    optimality_ratio: float | None
    turn_efficiency: float | None
    mean_turns: float | None
    mean_distance: float | None

    @property
    def conflicts(self) -> int:
        return self.vertex_conflicts + self.edge_conflicts + self.swap_conflicts

    @property
    def collision(self) -> bool:
        return self.conflicts > 0

    @property
    def unplanned(self) -> int:
        return self.robots - self.solved


def audit(problem: Problem, plan: Plan) -> AuditReport:
    return audit_plan(problem.graph, plan.to_dict())


def is_success(problem: Problem, plan: Plan, report: AuditReport | None = None) -> bool:
    """All robots planned and an audit without findings."""
    complete = not plan.unplanned and len(plan.robots) == len(problem.agents)
    return complete and (report if report is not None else audit(problem, plan)).ok


def reference_cost(problem: Problem, plan: Plan | None) -> float | None:
    """The sum of costs of a reference (CBS) plan, if it is a success; else None."""
    if plan is None or not is_success(problem, plan):
        return None
    return plan.sum_of_costs


def optimality_ratio(sum_of_costs: float, reference: float | None) -> float | None:
    """``sum_of_costs / reference``; None without a reference.  Equal zero costs give 1."""
    if reference is None:
        return None
    if reference <= _EPS:
        return 1.0 if sum_of_costs <= _EPS else math.inf
    return sum_of_costs / reference


def _mean(values: list[float]) -> float | None:
    return sum(values) / len(values) if values else None


def compute_metrics(
    problem: Problem,
    plan: Plan,
    cbs_plan: Plan | None = None,
    *,
    reference_sum_of_costs: float | None = None,
    planning_time_s: float | None = None,
    peak_memory_mb: float | None = None,
) -> RunMetrics:
    """The Tables 3-5 metrics of ``plan`` for ``problem``.

    The optimality ratio divides by ``cbs_plan``'s sum of costs (if it is a success) or by
    ``reference_sum_of_costs`` (for callers that only kept the number); it is None unless this
    plan is a success too.  ``planning_time_s`` defaults to the plan's own stats.
    """
    report = audit(problem, plan)
    success = is_success(problem, plan, report)
    free = {a.id: free_optimum(problem, a) for a in problem.agents}
    robots = [robot_metrics(problem.graph, r, free[r.id]) for r in plan.robots]
    delays = [r.delay for r in robots if r.delay is not None]
    reference = reference_cost(problem, cbs_plan) if cbs_plan is not None else reference_sum_of_costs
    if planning_time_s is None:
        planning_time_s = float(plan.stats.get("planning_time_s", 0.0))
    return RunMetrics(
        robots=len(problem.agents),
        solved=len(plan.robots),
        success=success,
        vertex_conflicts=report.count("vertex"),
        edge_conflicts=report.count("edge"),
        swap_conflicts=report.count("swap"),
        audit_findings=len(report.findings),
        makespan=plan.makespan,
        sum_of_costs=plan.sum_of_costs,
        lower_bound=sum(f.cost for f in free.values()),
        planning_time_s=planning_time_s,
        peak_memory_mb=peak_memory_mb,
        max_wait_steps=max((r.wait_steps for r in robots), default=None),
        mean_delay=_mean([float(d) for d in delays]),
        starved_pct=_mean([100.0 * r.starved for r in robots]),
        optimality_ratio=optimality_ratio(plan.sum_of_costs, reference) if success else None,
        turn_efficiency=_mean([1.0 * r.smooth for r in robots]),
        mean_turns=_mean([float(r.turns) for r in robots]),
        mean_distance=_mean([r.distance for r in robots]),
    )


def lower_bound(problem: Problem) -> float:
    """Sum of the robots' unconstrained optimal costs: no plan can cost less."""
    space = problem.space
    return sum(space.free_path_cost(space.heading_state(problem.start_index(a), a.heading), problem.goal_index(a))
               for a in problem.agents)


__all__ = [
    "FreeOptimum", "RobotMetrics", "RunMetrics", "SMOOTH_TURNS", "STARVATION_FACTOR", "audit",
    "compute_metrics", "free_optimum", "is_success", "lower_bound", "move_directions", "node_sequence",
    "optimality_ratio", "path_distance", "reference_cost", "robot_metrics", "turn_count", "wait_steps",
]
