"""The CBS high level: a best-first search over a tree of constraint sets, and ``plan``.

A node holds one path per robot, each optimal under that robot's constraints, and every conflict
between them (:mod:`chronofleet.shared.planners.cbs.conflicts`).  Nodes are expanded in order of ``cost +
h``, ties broken by fewer conflicts.  One conflict is split into two children, each forbidding
the contested resource at that step to one of the two robots: a *vertex* constraint ``(robot,
node, step)`` or a *lane* constraint ``(robot, lane, step)``.  Any conflict-free solution obeys
at least one of the two children, so (``h`` being admissible) the first conflict-free node
popped is optimal.  The improvements from the ICBS literature change how fast that node is
found, never its cost:

- **Conflict prioritization** (Boyarski et al., IJCAI 2015): a conflict is *cardinal* for a
  robot if every one of its optimal paths holds the contested resource at that step
  (:mod:`chronofleet.shared.planners.cbs.mdd`), so that forbidding it raises the robot's cost.  A node
  splits its earliest conflict cardinal for both robots, else one cardinal for one
  (semi-cardinal), else its earliest conflict.  Which conflict is split never matters for
  optimality.
- **CG heuristic** (Felner et al., ICAPS 2018): robots joined by a cardinal conflict cannot both
  keep their cost, so in any solution below the node the robots whose cost rises cover every
  cardinal conflict.  All costs are multiples of the integer ``quantum`` (the gcd of every move
  and wait cost), so a cost that rises, rises by ``quantum`` at least: ``h = quantum *
  (minimum vertex cover of the cardinal-conflict graph)`` never overestimates, and since
  constraints only grow down the tree it holds for every descendant.  (MDDs need every step to
  cost something; with free waits or free moves both of these are off and the earliest
  conflict is split.)
- **Bypass** (Boyarski et al., IJCAI 2015): if a child's new path costs what the old one did and
  leaves fewer conflicts, it replaces the old path *in the node itself*, which goes back into
  the open list unsplit.  The new path obeys the node's constraints (it obeys one more) and
  costs the optimum under them, so the node is still a valid constraint-tree node with the same
  cost.
- **Corridor reasoning** (:mod:`chronofleet.shared.planners.cbs.corridors`): robots meeting head-on in a
  corridor are split once, over ranges of steps, instead of once per step.

``plan(problem, improvements=False)`` runs plain CBS (earliest conflict, single-step splits, no
bypass, ``h = 0``) on the same low level: the reference the tests compare the improved search
against.  The counters in the plan's ``stats`` (``bypasses``, ``corridor_splits``, ``mdds``,
...) say which improvements a run used.
"""

from __future__ import annotations

import heapq
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Sequence

from chronofleet.shared.plan import Plan
from chronofleet.shared.planners.cbs.conflicts import Conflict, Constraint, Route, find_conflicts
from chronofleet.shared.planners.cbs.corridors import Corridors, corridor_split
from chronofleet.shared.planners.cbs.integer_costs import SCALE, integer_costs
from chronofleet.shared.planners.cbs.low_level import AvoidanceTable, OutOfTime, Robot, RobotConstraints, low_level
from chronofleet.shared.planners.cbs.mdd import OptimalPaths, optimal_paths
from chronofleet.shared.planners.problem import Problem
from chronofleet.shared.planners.results import build_plan
from chronofleet.shared.reservations import ReservationTable

NAME = "cbs"
DEFAULT_TIME_LIMIT = 60.0


@dataclass(eq=False)
class _Node:
    """A constraint-tree node: the constraints it adds to its parent, every robot's route, and
    every conflict between them, with the one to split and the heuristic (:func:`_evaluate`)."""

    parent: "_Node | None"
    added: tuple[Constraint, ...]
    routes: list[Route]
    conflicts: list[Conflict]
    chosen: Conflict | None = None
    h: int = 0

    @property
    def cost(self) -> int:
        return sum(r.cost for r in self.routes)

    def constraints_of(self, robot: int) -> list[Constraint]:
        found: list[Constraint] = []
        node: _Node | None = self
        while node is not None:
            found.extend(c for c in node.added if c.robot == robot)
            node = node.parent
        return found


@dataclass
class _Search:
    """Everything one CBS run shares: the robots' search data, the deadline and the counters."""

    robots: list[Robot]
    deadline: float
    table: ReservationTable
    improvements: bool
    """Corridor reasoning and bypasses on (see module docstring)."""
    use_mdds: bool
    """Conflict prioritization and the CG heuristic on (improvements, and every step costs > 0)."""
    corridors: Corridors
    stats: Counter[str] = field(default_factory=Counter)

    @property
    def V(self) -> int:
        return self.table.graph.node_count

    @property
    def L(self) -> int:
        return self.table.lane_count

    def constraints(self, robot: int, constraints: list[Constraint]) -> RobotConstraints:
        return RobotConstraints.collect(constraints, self.robots[robot].goal, self.V, self.L)

    def replan(self, robot: int, constraints: list[Constraint], routes: Sequence[Route | None]) -> Route | None:
        """The robot's best route under ``constraints``, ranked against the others' ``routes``."""
        cat = AvoidanceTable.build(routes, skip=robot)
        result = low_level(self.robots[robot], self.constraints(robot, constraints), cat, self.deadline)
        self.stats["low_level_searches"] += 1
        if result is None:
            return None
        self.stats["low_level_expansions"] += result.expansions
        return Route.of(self.table, result.path, result.cost)

    def mdd(self, node: _Node, robot: int) -> OptimalPaths:
        route = node.routes[robot]
        if route.mdd is None:
            rc = self.constraints(robot, node.constraints_of(robot))
            route.mdd = optimal_paths(self.robots[robot], rc, route.cost, self.deadline)
            self.stats["mdds"] += 1
        return route.mdd

    def cardinal(self, node: _Node, robot: int, c: Conflict) -> bool:
        """Does every optimal path of ``robot`` (under the node's constraints) hold c's resource?"""
        resource = c.index if c.kind == "node" else self.V + c.index
        return self.mdd(node, robot).always_holds(resource, c.step)


def plan(problem: Problem, *, time_limit: float = DEFAULT_TIME_LIMIT, max_nodes: int | None = None,
         improvements: bool = True) -> Plan:
    """Optimal (least sum of costs) conflict-free paths for every robot, or none (see the package doc).

    ``improvements=False`` is plain CBS (the reference for tests): same optimum, larger trees.
    """
    began = time.perf_counter()
    space = problem.space
    costs = integer_costs(space)
    robots = []
    for a in problem.agents:
        h = costs.cost_to_go(problem.goal_index(a))
        robots.append(Robot(costs, space.heading_state(problem.start_index(a), a.heading),
                            problem.goal_index(a), h, costs.steps_bound(h)))
    search = _Search(robots, began + time_limit, ReservationTable(space.graph), improvements,
                     improvements and costs.min_step > 0, Corridors(space.graph))
    stats = search.stats
    try:
        outcome = _run(search, max_nodes)
    except OutOfTime:
        outcome = f"CBS time limit of {time_limit:g} s reached after {stats['high_level_expanded']} nodes"
    report: dict[str, Any] = {key: stats[key] for key in (
        "high_level_expanded", "high_level_generated", "bypasses", "corridor_splits", "low_level_searches",
        "low_level_expansions", "mdds")}
    report["planning_time_s"] = round(time.perf_counter() - began, 6)
    if isinstance(outcome, str):
        return build_plan(problem, NAME, {}, {a.id: outcome for a in problem.agents}, report)
    found = {a.id: (r.path, r.cost / SCALE) for a, r in zip(problem.agents, outcome.routes)}
    return build_plan(problem, NAME, found, {}, report)


def _run(search: _Search, max_nodes: int | None) -> _Node | str:
    """The high-level best-first search; the solution node, or why there is none."""
    routes: list[Route] = []  # robot i's route is planned against those of robots 0 .. i-1
    for i, robot in enumerate(search.robots):
        route = search.replan(i, [], routes)
        if route is None:
            name = search.table.graph.node_ids
            return (f"robot {i}: goal {name[robot.goal]} cannot be reached from "
                    f"{name[robot.costs.space.state_node[robot.start]]}; CBS plans all robots jointly or none")
        routes.append(route)
    root = _Node(None, (), routes, find_conflicts(routes, search.V, search.L))
    _evaluate(search, root)
    open_list = [(root.cost + root.h, len(root.conflicts), 0, root)]
    tie = 0
    stats = search.stats
    while open_list:
        _, _, _, node = heapq.heappop(open_list)
        if not node.conflicts:
            return node
        if time.perf_counter() > search.deadline:
            raise OutOfTime
        if max_nodes is not None and stats["high_level_expanded"] >= max_nodes:
            return f"CBS node limit of {max_nodes} high-level nodes reached"
        stats["high_level_expanded"] += 1
        children = _split(search, node)
        if children is None:  # a bypass changed the node itself: it goes back, re-evaluated
            stats["bypasses"] += 1
            children = [node]
        for child in children:
            stats["high_level_generated"] += child is not node
            _evaluate(search, child)
            tie += 1
            heapq.heappush(open_list, (child.cost + child.h, len(child.conflicts), tie, child))
    return "CBS found no conflict-free joint plan: every branch of the constraint tree is infeasible"


def _evaluate(search: _Search, node: _Node) -> None:
    """Pick the conflict to split (cardinal first, earliest first) and the node's ``h``."""
    if not node.conflicts:
        node.chosen, node.h = None, 0
        return
    if not search.use_mdds:
        node.chosen, node.h = node.conflicts[0], 0
        return
    best, best_rank = node.conflicts[0], -1
    cardinal_pairs: set[tuple[int, int]] = set()
    for c in node.conflicts:
        rank = search.cardinal(node, c.a, c) + search.cardinal(node, c.b, c)
        if rank == 2:
            cardinal_pairs.add((min(c.a, c.b), max(c.a, c.b)))
        if rank > best_rank:
            best, best_rank = c, rank
    node.chosen = best
    node.h = search.robots[0].costs.quantum * min_vertex_cover(cardinal_pairs)


def min_vertex_cover(edges: set[tuple[int, int]]) -> int:
    """Size of a minimum vertex cover of the graph ``edges`` (exact; these graphs are small)."""
    if not edges:
        return 0
    degree: Counter[int] = Counter(v for e in edges for v in e)
    v = max(degree, key=degree.__getitem__)
    if degree[v] == 1:  # a matching: one cover vertex per edge
        return len(edges)
    without_v = {e for e in edges if v not in e}
    neighbours = {a if b == v else b for a, b in edges if v in (a, b)}
    without_neighbours = {e for e in edges if e[0] not in neighbours and e[1] not in neighbours}
    return min(1 + min_vertex_cover(without_v), len(neighbours) + min_vertex_cover(without_neighbours))


def _split(search: _Search, node: _Node) -> list[_Node] | None:
    """The two children of the node's chosen conflict, or None after a bypass (see module doc)."""
    c = node.chosen
    assert c is not None
    branches = (corridor_split(search.corridors, c, node.routes[c.a].path, node.routes[c.b].path)
                if search.improvements else None)
    if branches is None:
        branches = [(robot, (Constraint(robot, c.kind, c.index, c.step),)) for robot in (c.a, c.b)]
    else:
        search.stats["corridor_splits"] += 1
    children = []
    for robot, added in branches:
        route = search.replan(robot, node.constraints_of(robot) + list(added), node.routes)
        if route is None:
            continue
        routes = list(node.routes)
        routes[robot] = route
        conflicts = find_conflicts(routes, search.V, search.L)
        old = node.routes[robot]
        if search.improvements and route.cost == old.cost and len(conflicts) < len(node.conflicts):
            route.mdd = old.mdd  # same constraints as the route it replaces, so the same MDD
            node.routes[robot] = route
            node.conflicts = conflicts
            return None
        children.append(_Node(node, added, routes, conflicts))
    return children

