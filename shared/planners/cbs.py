"""``cbs``: Conflict-Based Search (Sharon, Stern, Felner & Sturtevant, AIJ 2015), the paper's optimal baseline.

CBS finds a set of conflict-free timed paths of least *sum of costs*, where a robot's cost is the
composite objective every chronofleet planner pays: its move costs (distance, turn penalty and
rotation time) plus ``w_wait`` for every step it stands still before its final arrival.  Parking
on the goal afterwards is free.  The semantics are those of :mod:`shared.reservations`, so a CBS
plan is exactly as strict as a reservation-table plan:

* a robot on node ``v`` at step ``t`` holds ``(v, t)``; a robot leaving along edge ``e`` at ``t``
  holds e's *lane* (the pair ``u->v`` / ``v->u``) at ``t .. t+tau-1``;
* an arrived robot holds its goal at every later step.

Two levels (as in the paper that introduced it):

* **High level**: a best-first search over a tree of constraint sets.  A node holds one path per
  robot, each optimal under that robot's constraints; it is expanded in order of its sum of costs,
  ties broken by fewer conflicts (the number of pairs of robots holding one node or lane at one
  step).  Its earliest conflict is split into two children, each forbidding the contested
  resource at that step to one of the two robots: a *vertex* constraint ``(robot, node, step)`` or
  a *lane* constraint ``(robot, lane, step)``.  Lane constraints cover robots following each
  other on one edge and head-on swaps, on unit edges and on long ones alike.  Any conflict-free
  solution obeys at least one of the two children, so the first conflict-free node popped is
  optimal.
* **Low level**: a time-expanded A* over ``(state, step)`` (states are the SearchSpace's
  ``(node, heading)``), with the exact single-robot cost-to-go as heuristic.  It honours the
  constraints and the parking rule: the robot may finish at its goal at step ``t`` only if it has
  no vertex constraint on the goal at any step ``>= t`` (a parked robot that another robot has to
  pass later gets such a constraint from the conflict between them).  Equal-cost paths are
  ranked by how few conflicts they have with the other robots' current paths (a conflict
  avoidance table), which keeps the high-level tree small.

The low-level horizon is exact, not a guess: after the robot's last constrained step ``T`` the
rest of an optimal path can be replaced by a free optimal path, whose length in steps is at most
its cost divided by the cheapest cost of one step.  So ``T + 1 + max cost-to-go / min step cost``
(plus one move) never cuts off an optimum.

A timeout is a failure, as in the paper (Table 4 counts CBS time-outs as failures): when
``time_limit`` seconds or ``max_nodes`` high-level expansions are used up, the plan lists *every*
robot as unplanned, with the reason.  CBS plans all robots jointly or none.
"""

from __future__ import annotations

import heapq
import math
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Iterator, Sequence

from shared.plan import Plan
from shared.planners.problem import Problem
from shared.planners.results import build_plan
from shared.planners.space_time_search import rebuild_steps
from shared.reservations import ReservationTable, TimedPath
from shared.search_space import INF, SearchSpace

NAME = "cbs"
DEFAULT_TIME_LIMIT = 60.0
_DEADLINE_CHECK_EVERY = 1024
_DIGITS = 9
"""Costs are compared rounded to this many decimals, so float noise does not decide ties."""


class _OutOfTime(Exception):
    """Raised inside a low-level search when the CBS deadline has passed."""


# -- conflicts -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Conflict:
    """Robots ``a`` and ``b`` (indices) both hold ``kind`` resource ``index`` at ``step``."""

    kind: str  # "node" or "lane", as in ReservationTable.occupancy
    index: int
    step: int
    a: int
    b: int


@dataclass(frozen=True)
class Constraint:
    """Robot ``robot`` must not hold ``kind`` resource ``index`` at ``step``."""

    robot: int
    kind: str
    index: int
    step: int


@dataclass(frozen=True)
class Route:
    """A robot's timed path and cost, with everything it holds as integer keys (computed once).

    ``node_keys`` are ``step * V + node`` and ``lane_keys`` ``step * L + lane``, derived with
    :meth:`ReservationTable.occupancy`, the one definition of what a path holds.  Parking after
    the path's end is not included (it lasts for ever); see :func:`find_conflicts`.
    """

    path: TimedPath
    cost: float
    node_keys: tuple[int, ...]
    lane_keys: tuple[int, ...]

    @classmethod
    def of(cls, table: ReservationTable, path: TimedPath, cost: float) -> "Route":
        V, L = table.graph.node_count, table.lane_count
        nodes, lanes = [], []
        for kind, idx, t in table.occupancy(path):
            if kind == "node":
                nodes.append(t * V + idx)
            else:
                lanes.append(t * L + idx)
        return cls(path, cost, tuple(nodes), tuple(lanes))

    @property
    def final(self) -> int:
        return self.path.positions[-1]


def find_conflicts(routes: Sequence[Route], V: int, L: int) -> tuple[Conflict | None, int]:
    """The earliest conflict among ``routes`` (parked robots included) and how many there are.

    The count (the high level's tie-breaker) adds one for every robot that finds a node or lane
    already held at a step by an earlier robot of the list.  A robot holds its final node at
    every step after its path ends; only steps up to the last path's end need checking, since
    after that every robot is parked on its own goal and goals are distinct.
    """
    horizon = max((r.path.last_step for r in routes), default=0)
    first: Conflict | None = None
    count = 0
    for kind, size, keys_of in (("node", V, _node_keys_parked), ("lane", L, _lane_keys)):
        holders: dict[int, int] = {}
        for robot, route in enumerate(routes):
            for key in keys_of(route, horizon, V):
                other = holders.get(key)
                if other is None:
                    holders[key] = robot
                    continue
                count += 1  # a third robot on one resource is counted against the first only
                step = key // size
                if first is None or step < first.step:
                    first = Conflict(kind, key % size, step, other, robot)
    return first, count


def _node_keys_parked(route: Route, horizon: int, V: int) -> Iterator[int]:
    yield from route.node_keys
    final = route.final
    for t in range(route.path.last_step + 1, horizon + 1):
        yield t * V + final


def _lane_keys(route: Route, horizon: int, V: int) -> Iterator[int]:
    return iter(route.lane_keys)


# -- low level -------------------------------------------------------------------------------
@dataclass
class RobotConstraints:
    """One robot's constraints, keyed as ``step * V + node`` and ``step * L + lane``."""

    vertex: set[int] = field(default_factory=set)
    lane: set[int] = field(default_factory=set)
    goal_from: int = 0
    """Earliest step the robot may finish at its goal (after its last vertex constraint there)."""
    last_step: int = -1
    """The latest constrained step (-1 if none)."""

    @classmethod
    def collect(cls, constraints: Sequence[Constraint], goal: int, V: int, L: int) -> "RobotConstraints":
        rc = cls()
        for c in constraints:
            if c.kind == "node":
                rc.vertex.add(c.step * V + c.index)
                if c.index == goal:
                    rc.goal_from = max(rc.goal_from, c.step + 1)
            else:
                rc.lane.add(c.step * L + c.index)
            rc.last_step = max(rc.last_step, c.step)
        return rc


@dataclass
class AvoidanceTable:
    """Where the *other* robots currently are: used only to rank equal-cost low-level paths."""

    nodes: dict[int, int] = field(default_factory=dict)
    lanes: dict[int, int] = field(default_factory=dict)
    parked: dict[int, int] = field(default_factory=dict)
    """node -> first step another robot is parked on it (after its path ends)."""

    @classmethod
    def build(cls, routes: Sequence[Route | None], skip: int) -> "AvoidanceTable":
        nodes: Counter[int] = Counter()
        lanes: Counter[int] = Counter()
        parked: dict[int, int] = {}
        for r, route in enumerate(routes):
            if r == skip or route is None:
                continue
            nodes.update(route.node_keys)
            lanes.update(route.lane_keys)
            parked[route.final] = route.path.last_step + 1
        return cls(nodes, lanes, parked)


@dataclass
class LowLevelResult:
    path: TimedPath
    cost: float
    expansions: int


def steps_bound(space: SearchSpace, goal: int) -> int:
    """Most steps a free optimal path to ``goal`` can take, from any state (see module docstring)."""
    h = space.cost_to_go(goal)
    finite = h[h < INF]
    g = space.graph
    longest_move = int(g.edge_tau.max(initial=1)) + max(
        (m.rotation for moves in space.moves for m in moves), default=0)
    if space.min_step_cost > 0 and finite.size:
        return int(math.ceil(float(finite.max()) / space.min_step_cost)) + longest_move + 1
    return space.state_count * longest_move + 1


def low_level(
    space: SearchSpace,
    start_state: int,
    goal: int,
    rc: RobotConstraints,
    cat: AvoidanceTable | None,
    deadline: float,
    free_steps: int,
) -> LowLevelResult | None:
    """Least-cost timed path from ``start_state`` at step 0 to ``goal`` under ``rc``; None if none.

    Among least-cost paths, the one with fewest conflicts against ``cat``.  Raises
    :class:`_OutOfTime` past ``deadline`` (a ``time.perf_counter()`` value).
    """
    graph = space.graph
    V, L = graph.node_count, max(graph.lane_count, 1)
    S = space.state_count
    h_goal = space.cost_to_go(goal).tolist()  # Python floats: numpy scalars are slow here
    if h_goal[start_state] == INF:
        return None
    horizon = rc.last_step + 1 + free_steps
    vertex, lane_c = rc.vertex, rc.lane
    goal_from, step_cost = rc.goal_from, space.min_step_cost
    wait_cost = space.cost_model.wait_cost
    state_node, moves = space.state_node, space.moves
    cat_nodes = cat.nodes if cat else {}
    cat_lanes = cat.lanes if cat else {}
    cat_parked = cat.parked if cat else {}

    # while the goal is still forbidden, every step costs at least step_cost, plus the excess
    # any route to the goal pays beyond that (SearchSpace.excess_to_go): a tighter lower bound
    excess = space.excess_to_go(goal).tolist() if goal_from > 0 else None

    def bound(state: int, t: int) -> float:
        h = h_goal[state]
        wait_left = goal_from - t
        return max(h, wait_left * step_cost + excess[state]) if wait_left > 0 else h

    def node_hits(n: int, t: int) -> int:
        p = cat_parked.get(n)
        return cat_nodes.get(t * V + n, 0) + (1 if p is not None and t >= p else 0)

    # heap entries: (f, conflicts, -g, tie, g, state, step)
    heap = [(round(bound(start_state, 0), _DIGITS), 0, 0.0, 0, 0.0, start_state, 0)]
    best: dict[int, tuple[float, int]] = {start_state: (0.0, 0)}
    parent: dict[int, tuple[int, object]] = {start_state: (-1, None)}
    closed: set[int] = set()
    expansions, tie = 0, 0

    def push(key: int, g: float, c: int, s: int, t: int, from_key: int, move: object) -> None:
        nonlocal tie
        old = best.get(key)
        if key in closed or (old is not None and old <= (g, c)):
            return
        best[key] = (g, c)
        parent[key] = (from_key, move)
        tie += 1
        heapq.heappush(heap, (round(g + bound(s, t), _DIGITS), c, -g, tie, g, s, t))

    while heap:
        _, c, _, _, g, s, t = heapq.heappop(heap)
        key = t * S + s
        if key in closed:
            continue
        closed.add(key)
        u = state_node[s]
        if u == goal and t >= goal_from:
            return LowLevelResult(TimedPath(0, rebuild_steps(space, parent, key)[0]), g, expansions)
        expansions += 1
        if expansions % _DEADLINE_CHECK_EVERY == 0 and time.perf_counter() > deadline:
            raise _OutOfTime
        t1 = t + 1
        if t1 <= horizon and t1 * V + u not in vertex:
            push(t1 * S + s, round(g + wait_cost, _DIGITS), c + node_hits(u, t1), s, t1, key, None)
        for m in moves[s]:
            depart = t + m.rotation
            arrive = depart + m.tau
            if arrive > horizon or h_goal[m.next_state] == INF:
                continue
            if any(tr * V + u in vertex for tr in range(t1, depart + 1)):
                continue
            if any(tl * L + m.lane in lane_c for tl in range(depart, arrive)):
                continue
            if arrive * V + m.target in vertex:
                continue
            hits = c + node_hits(m.target, arrive)
            hits += sum(node_hits(u, tr) for tr in range(t1, depart + 1))
            hits += sum(cat_lanes.get(tl * L + m.lane, 0) for tl in range(depart, arrive))
            push(arrive * S + m.next_state, round(g + m.cost, _DIGITS), hits, m.next_state, arrive, key, m)
    return None




# -- high level ------------------------------------------------------------------------------
@dataclass
class _Node:
    """A constraint-tree node: the constraint it adds to its parent, and every robot's route."""

    parent: "_Node | None"
    constraint: Constraint | None
    routes: list[Route]
    conflict: Conflict | None
    conflicts: int
    cost: float = field(init=False)

    def __post_init__(self) -> None:
        self.cost = round(sum(r.cost for r in self.routes), _DIGITS)

    def constraints_of(self, robot: int) -> list[Constraint]:
        found = []
        node: _Node | None = self
        while node is not None:
            if node.constraint is not None and node.constraint.robot == robot:
                found.append(node.constraint)
            node = node.parent
        return found


@dataclass
class _Search:
    """Everything one CBS run shares: the problem in integers, the deadline and the counters."""

    space: SearchSpace
    starts: list[int]
    goals: list[int]
    free_steps: list[int]
    deadline: float
    table: ReservationTable
    low_level_searches: int = 0
    low_level_expansions: int = 0

    @property
    def V(self) -> int:
        return self.space.graph.node_count

    @property
    def L(self) -> int:
        return self.table.lane_count

    def replan(self, robot: int, constraints: list[Constraint],
               routes: Sequence[Route | None]) -> Route | None:
        """The robot's best route under ``constraints``, ranked against the others' ``routes``."""
        rc = RobotConstraints.collect(constraints, self.goals[robot], self.V, self.L)
        cat = AvoidanceTable.build(routes, skip=robot)
        result = low_level(self.space, self.starts[robot], self.goals[robot], rc, cat,
                           self.deadline, self.free_steps[robot])
        self.low_level_searches += 1
        if result is None:
            return None
        self.low_level_expansions += result.expansions
        return Route.of(self.table, result.path, result.cost)


def plan(problem: Problem, *, time_limit: float = DEFAULT_TIME_LIMIT, max_nodes: int | None = None) -> Plan:
    """Optimal (least sum of costs) conflict-free paths for every robot, or none (see module doc)."""
    began = time.perf_counter()
    space = problem.space
    agents = problem.agents
    search = _Search(
        space=space,
        starts=[space.heading_state(problem.start_index(a), a.heading) for a in agents],
        goals=[problem.goal_index(a) for a in agents],
        free_steps=[steps_bound(space, problem.goal_index(a)) for a in agents],
        deadline=began + time_limit,
        table=ReservationTable(space.graph),
    )
    stats: dict[str, Any] = {"high_level_expanded": 0, "high_level_generated": 0}
    try:
        outcome = _run(search, len(agents), max_nodes, stats)
    except _OutOfTime:
        outcome = f"CBS time limit of {time_limit:g} s reached after {stats['high_level_expanded']} nodes"
    stats.update(low_level_searches=search.low_level_searches,
                 low_level_expansions=search.low_level_expansions,
                 planning_time_s=round(time.perf_counter() - began, 6))
    if isinstance(outcome, str):
        return build_plan(problem, NAME, {}, {a.id: outcome for a in agents}, stats)
    found = {a.id: (r.path, r.cost) for a, r in zip(agents, outcome.routes)}
    return build_plan(problem, NAME, found, {}, stats)


def _run(search: _Search, n: int, max_nodes: int | None, stats: dict[str, Any]) -> _Node | str:
    """The high-level best-first search; the solution node, or why there is none."""
    routes: list[Route | None] = [None] * n
    for i in range(n):
        routes[i] = search.replan(i, [], routes)
        if routes[i] is None:
            name = search.space.graph.node_ids
            return (f"robot {i}: goal {name[search.goals[i]]} cannot be reached from "
                    f"{name[search.space.state_node[search.starts[i]]]}; CBS plans all robots jointly or none")
    conflict, count = find_conflicts(routes, search.V, search.L)
    root = _Node(None, None, list(routes), conflict, count)
    open_list = [(root.cost, root.conflicts, 0, root)]
    tie = 0
    while open_list:
        _, _, _, node = heapq.heappop(open_list)
        if node.conflict is None:
            return node
        if time.perf_counter() > search.deadline:
            raise _OutOfTime
        if max_nodes is not None and stats["high_level_expanded"] >= max_nodes:
            return f"CBS node limit of {max_nodes} high-level nodes reached"
        stats["high_level_expanded"] += 1
        for child in _children(search, node):
            stats["high_level_generated"] += 1
            tie += 1
            heapq.heappush(open_list, (child.cost, child.conflicts, tie, child))
    return "CBS found no conflict-free joint plan: every branch of the constraint tree is infeasible"


def _children(search: _Search, node: _Node) -> Iterator[_Node]:
    """Split the node's first conflict: one child per robot, forbidding it the contested resource."""
    c = node.conflict
    assert c is not None
    for robot in (c.a, c.b):
        constraint = Constraint(robot, c.kind, c.index, c.step)
        route = search.replan(robot, node.constraints_of(robot) + [constraint], node.routes)
        if route is None:
            continue
        routes = list(node.routes)
        routes[robot] = route
        conflict, count = find_conflicts(routes, search.V, search.L)
        yield _Node(node, constraint, routes, conflict, count)
