"""``cbs``: Conflict-Based Search (Sharon, Stern, Felner & Sturtevant, AIJ 2015), the paper's optimal baseline.

CBS finds a set of conflict-free timed paths of least *sum of costs*, where a robot's cost is the
composite objective every chronofleet planner pays: its move costs (distance, turn penalty and
rotation time) plus ``w_wait`` for every step it stands still before its final arrival.  Parking
on the goal afterwards is free.  The semantics are those of :mod:`shared.reservations`, so a CBS
plan is exactly as strict as a reservation-table plan:

* a robot on node ``v`` at step ``t`` holds ``(v, t)``; a robot leaving along edge ``e`` at ``t``
  holds e's *lane* (the pair ``u->v`` / ``v->u``) at ``t .. t+tau-1``;
* an arrived robot holds its goal at every later step.

Costs are exact integers inside the search (units of ``1 / SCALE``, see :class:`IntegerCosts`), so
ties are real ties and no rounding decides anything.

Two levels (as in the paper that introduced it), with improvements from the ICBS literature on
top: conflict prioritization and bypass (Boyarski et al., IJCAI 2015), the CG heuristic (Felner
et al., ICAPS 2018) and corridor reasoning (Li et al., AIJ 2021).

* **High level**: a best-first search over a tree of constraint sets.  A node holds one path per
  robot, each optimal under that robot's constraints, and every conflict between them (each pair
  of robots holding one node or lane at one step).  Nodes are expanded in order of ``cost + h``,
  ties broken by fewer conflicts.  One conflict is split into two children, each forbidding the
  contested resource at that step to one of the two robots: a *vertex* constraint ``(robot,
  node, step)`` or a *lane* constraint ``(robot, lane, step)``.  Lane constraints cover robots
  following each other on one edge and head-on swaps, on unit edges and on long ones alike.  Any
  conflict-free solution obeys at least one of the two children, so (``h`` being admissible) the
  first conflict-free node popped is optimal.  The improvements change how fast that node is
  found, never its cost:

  - **Conflict prioritization**: a robot's *MDD* is the set of all its optimal paths under its
    constraints (:func:`optimal_paths`, from exact forward costs and a backward pass).  A
    conflict is *cardinal* for a robot if every one of those paths holds the contested resource
    at that step, so that forbidding it raises the robot's cost.  A node splits its earliest
    conflict cardinal for both robots, else one cardinal for one (semi-cardinal), else its
    earliest conflict.  Which conflict is split never matters for optimality.
  - **CG heuristic**: robots joined by a cardinal conflict cannot both keep their cost, so in
    any solution below the node the robots whose cost rises cover every cardinal conflict.  All
    costs are multiples of the integer ``quantum`` (the gcd of every move and wait cost), so a
    cost that rises, rises by ``quantum`` at least: ``h = quantum * (minimum vertex cover of
    the cardinal-conflict graph)`` never overestimates, and since constraints only grow down
    the tree it holds for every descendant.  (MDDs need every step to cost something; with
    free waits or free moves both of these are off and the earliest conflict is split.)
  - **Bypass**: if a child's new path costs what the old one did and leaves fewer conflicts, it
    replaces the old path *in the node itself*, which goes back into the open list unsplit.  The
    new path obeys the node's constraints (it obeys one more) and costs the optimum under them,
    so the node is still a valid constraint-tree node with the same cost.
  - **Corridor reasoning** (:func:`_corridor_split`): two robots meeting head-on in a corridor
    (a chain of nodes with two neighbours each) cannot pass each other inside, so one of them
    is through before the other enters.  Instead of one step, each child forbids a robot the
    far end of the corridor for a whole range of steps, chosen so that no solution is lost (the
    proof is in the function's docstring).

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
(plus one move) never cuts off an optimum; in fact no optimal path is longer, so the MDDs, built
within the same horizon, hold every optimal path.

``plan(problem, improvements=False)`` runs plain CBS (earliest conflict, single-step splits, no
bypass, ``h = 0``) on the same low level: the reference the tests compare the improved search
against.

A timeout is a failure, as in the paper (Table 4 counts CBS time-outs as failures): when
``time_limit`` seconds or ``max_nodes`` high-level expansions are used up, the plan lists *every*
robot as unplanned, with the reason.  CBS plans all robots jointly or none.
"""

from __future__ import annotations

import heapq
import math
import time
import weakref
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator, Sequence

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from shared.compiled import CompiledGraph
from shared.plan import Plan
from shared.planners.problem import Problem
from shared.planners.results import build_plan
from shared.planners.space_time_search import rebuild_steps
from shared.reservations import ReservationTable, TimedPath
from shared.search_space import INF, Move, SearchSpace

NAME = "cbs"
DEFAULT_TIME_LIMIT = 60.0
SCALE = 10**9
"""Costs are searched as integers in units of ``1 / SCALE``: exact sums, exact ties."""
_DEADLINE_CHECK_EVERY = 1024


class _OutOfTime(Exception):
    """Raised inside a low-level search when the CBS deadline has passed."""


# -- integer costs ----------------------------------------------------------------------------
Arc = tuple[int, int, int, int, int, int, Move]
"""A move as the hot loops read it: (next_state, target, lane, rotation, tau, cost, move)."""


class IntegerCosts:
    """A SearchSpace's move and wait costs as integers, and exact integer cost-to-go tables.

    Each cost is rounded once to a multiple of ``1 / SCALE``; from then on every sum and every
    comparison is exact, and the cost-to-go (a backward Dijkstra over integer weights, exact in
    floating point far beyond any real path cost) is consistent with the moves to the last unit.
    Built once per search space and kept with it, like the space's own reverse graph.
    """

    def __init__(self, space: SearchSpace):
        self.space = space
        self.wait = round(space.cost_model.wait_cost * SCALE)
        self.arcs: list[tuple[Arc, ...]] = [
            tuple((m.next_state, m.target, m.lane, m.rotation, m.tau, round(m.cost * SCALE), m) for m in moves)
            for moves in space.moves]
        every = [a for arcs in self.arcs for a in arcs]
        self.min_step = min([self.wait] + [a[5] // (a[3] + a[4]) for a in every])
        """The least any single step costs before arrival (waiting, turning or moving)."""
        self.longest_move = max((a[3] + a[4] for a in every), default=1)
        self.quantum = math.gcd(self.wait, *(a[5] for a in every))
        """Every path cost is a multiple of this, so two different costs differ by at least it."""
        self._reverse = self._reverse_matrix(lambda a: a[5])
        self._reverse_excess = self._reverse_matrix(lambda a: a[5] - self.min_step * (a[3] + a[4]))

    def _reverse_matrix(self, weight: Callable[[Arc], int]) -> csr_matrix:
        best: dict[tuple[int, int], int] = {}
        for s, arcs in enumerate(self.arcs):
            for a in arcs:
                key = (a[0], s)
                w = weight(a)
                if w < best.get(key, INF):
                    best[key] = w
        n = self.space.state_count
        rows = np.fromiter((r for r, _ in best), dtype=np.int64, count=len(best))
        cols = np.fromiter((c for _, c in best), dtype=np.int64, count=len(best))
        data = np.fromiter(best.values(), dtype=np.float64, count=len(best))
        # explicit zeros stay edges of a sparse csgraph, so zero-cost moves need no stand-in weight
        return csr_matrix((data, (rows, cols)), shape=(n, n))

    def cost_to_go(self, goal: int) -> list[float]:
        """Least integer cost from every state to node ``goal`` (``INF`` where unreachable)."""
        return self._backward(goal, self._reverse)

    def excess_to_go(self, goal: int) -> list[float]:
        """Least cost above ``min_step`` per step from every state to ``goal`` (as in SearchSpace)."""
        return self._backward(goal, self._reverse_excess)

    def _backward(self, goal: int, matrix: csr_matrix) -> list[float]:
        dist = dijkstra(matrix, directed=True, indices=self.space.states_at[goal], min_only=True)
        return [int(d) if d < INF else INF for d in dist.tolist()]

    def steps_bound(self, h: list[float]) -> int:
        """Most steps a free optimal path can take, from any state (see module docstring)."""
        finite = [x for x in h if x < INF]
        if self.min_step > 0 and finite:
            return -(-int(max(finite)) // self.min_step) + self.longest_move + 1
        return self.space.state_count * self.longest_move + 1


_INTEGER_COSTS: "weakref.WeakKeyDictionary[SearchSpace, IntegerCosts]" = weakref.WeakKeyDictionary()


def integer_costs(space: SearchSpace) -> IntegerCosts:
    costs = _INTEGER_COSTS.get(space)
    if costs is None:
        costs = _INTEGER_COSTS[space] = IntegerCosts(space)
    return costs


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


@dataclass(eq=False)
class Route:
    """A robot's timed path and integer cost, with everything it holds as integer keys.

    ``node_keys`` are ``step * V + node`` and ``lane_keys`` ``step * L + lane``, derived with
    :meth:`ReservationTable.occupancy`, the one definition of what a path holds.  Parking after
    the path's end is not included (it lasts for ever); see :func:`find_conflicts`.  ``mdd`` is
    filled in when first needed: it depends on the robot's constraints only, so a route that
    replaces another under the same constraints (a bypass) takes it over.
    """

    path: TimedPath
    cost: int
    node_keys: tuple[int, ...]
    lane_keys: tuple[int, ...]
    mdd: "OptimalPaths | None" = None

    @classmethod
    def of(cls, table: ReservationTable, path: TimedPath, cost: int) -> "Route":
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


def find_conflicts(routes: Sequence[Route], V: int, L: int) -> list[Conflict]:
    """Every conflict among ``routes`` (parked robots included), earliest first.

    Each pair of robots holding one node or lane at one step is one conflict (three robots on
    one resource are three).  A robot holds its final node at every step after its path ends;
    only steps up to the last path's end need checking, since after that every robot is parked
    on its own goal and goals are distinct.
    """
    horizon = max((r.path.last_step for r in routes), default=0)
    found: list[Conflict] = []
    for kind, size, keys_of in (("node", V, _node_keys_parked), ("lane", L, _lane_keys)):
        holders: dict[int, list[int]] = {}
        for robot, route in enumerate(routes):
            for key in keys_of(route, horizon, V):
                others = holders.get(key)
                if others is None:
                    holders[key] = [robot]
                    continue
                step, index = divmod(key, size)
                found.extend(Conflict(kind, index, step, other, robot) for other in others)
                others.append(robot)
    found.sort(key=lambda c: c.step)
    return found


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
class Robot:
    """One robot's fixed search data: start state, goal node, integer heuristics, step bound."""

    costs: IntegerCosts
    start: int
    goal: int
    h: list[float]
    free_steps: int
    _excess: list[float] | None = None

    @property
    def excess(self) -> list[float]:
        if self._excess is None:
            self._excess = self.costs.excess_to_go(self.goal)
        return self._excess

    def bound_fn(self, rc: RobotConstraints) -> Callable[[int, int], float]:
        """Lower bound on the cost still to pay from ``(state, step)`` (consistent; see below).

        While the goal is still forbidden, every step costs at least ``min_step``, plus the
        excess any route to the goal pays beyond that: a much tighter bound than ``h`` alone
        when the goal frees up late.
        """
        h, goal_from = self.h, rc.goal_from
        if goal_from <= 0:
            return lambda s, t: h[s]
        excess, step = self.excess, self.costs.min_step

        def bound(s: int, t: int) -> float:
            left = goal_from - t
            return max(h[s], left * step + excess[s]) if left > 0 else h[s]
        return bound


@dataclass
class LowLevelResult:
    path: TimedPath
    cost: int
    expansions: int


def low_level(robot: Robot, rc: RobotConstraints, cat: AvoidanceTable | None, deadline: float) -> LowLevelResult | None:
    """Least-cost timed path from the robot's start at step 0 to its goal under ``rc``; None if none.

    Among least-cost paths, the one with fewest conflicts against ``cat``.  Raises
    :class:`_OutOfTime` past ``deadline`` (a ``time.perf_counter()`` value).
    """
    costs = robot.costs
    space = costs.space
    V, L, S = space.graph.node_count, max(space.graph.lane_count, 1), space.state_count
    h_goal, goal, start = robot.h, robot.goal, robot.start
    if h_goal[start] == INF:
        return None
    horizon = rc.last_step + 1 + robot.free_steps
    vertex, lane_c, goal_from = rc.vertex, rc.lane, rc.goal_from
    wait_cost, state_node, arcs = costs.wait, space.state_node, costs.arcs
    bound = robot.bound_fn(rc)
    cat_nodes = cat.nodes if cat else {}
    cat_lanes = cat.lanes if cat else {}
    cat_parked = cat.parked if cat else {}

    def node_hits(n: int, t: int) -> int:
        p = cat_parked.get(n)
        return cat_nodes.get(t * V + n, 0) + (1 if p is not None and t >= p else 0)

    # heap entries: (f, conflicts, -g, key) with key = step * S + state
    heap = [(bound(start, 0), 0, 0, start)]
    best: dict[int, tuple[int, int]] = {start: (0, 0)}
    parent: dict[int, tuple[int, Move | None]] = {start: (-1, None)}
    closed: set[int] = set()
    expansions = 0
    while heap:
        _, c, neg_g, key = heapq.heappop(heap)
        if key in closed:
            continue
        closed.add(key)
        t, s = divmod(key, S)
        g = -neg_g
        u = state_node[s]
        if u == goal and t >= goal_from:
            return LowLevelResult(TimedPath(0, rebuild_steps(space, parent, key)[0]), g, expansions)
        expansions += 1
        if expansions % _DEADLINE_CHECK_EVERY == 0 and time.perf_counter() > deadline:
            raise _OutOfTime
        t1 = t + 1
        if t1 <= horizon and t1 * V + u not in vertex:
            nk = key + S
            ng, nc = g + wait_cost, c + node_hits(u, t1)
            old = best.get(nk)
            if (old is None or old > (ng, nc)) and nk not in closed:
                best[nk] = (ng, nc)
                parent[nk] = (key, None)
                heapq.heappush(heap, (ng + bound(s, t1), nc, -ng, nk))
        for ns, target, lane, rotation, tau, cost, move in arcs[s]:
            hn = h_goal[ns]
            if hn == INF:
                continue
            depart = t + rotation
            arrive = depart + tau
            if arrive > horizon or arrive * V + target in vertex:
                continue
            if rotation == 0 and tau == 1:  # the common case, without the loops below
                if t * L + lane in lane_c:
                    continue
                nc = c + node_hits(target, t1) + cat_lanes.get(t * L + lane, 0)
            else:
                if any(tr * V + u in vertex for tr in range(t1, depart + 1)):
                    continue
                if any(tl * L + lane in lane_c for tl in range(depart, arrive)):
                    continue
                nc = (c + node_hits(target, arrive) + sum(node_hits(u, tr) for tr in range(t1, depart + 1))
                      + sum(cat_lanes.get(tl * L + lane, 0) for tl in range(depart, arrive)))
            nk = arrive * S + ns
            ng = g + cost
            old = best.get(nk)
            if (old is None or old > (ng, nc)) and nk not in closed:
                best[nk] = (ng, nc)
                parent[nk] = (key, move)
                heapq.heappush(heap, (ng + (hn if arrive >= goal_from else bound(ns, arrive)), nc, -ng, nk))
    return None


# -- MDDs: every optimal path at once ----------------------------------------------------------
@dataclass
class OptimalPaths:
    """What *every* optimal path of a robot (under its constraints) holds, step by step.

    Resources are node indices ``n`` and lanes as ``V + lane``.  ``common[t]`` is the set of
    resources held at step ``t`` by all optimal paths; from ``all_parked`` on, every optimal path
    has ended and holds only the goal.
    """

    common: dict[int, set[int]]
    all_parked: int
    goal: int

    def always_holds(self, resource: int, step: int) -> bool:
        if step >= self.all_parked:
            return resource == self.goal
        held = self.common.get(step)
        return held is not None and resource in held


def optimal_paths(robot: Robot, rc: RobotConstraints, cost: int, deadline: float) -> OptimalPaths:
    """The robot's MDD under ``rc``, summarized as :class:`OptimalPaths`; ``cost`` is its optimum.

    Forward, the exact least cost ``g`` of every ``(state, step)`` with ``g + bound <= cost``, in
    order of steps (every move takes at least one, so this is a DAG); every state on an optimal
    path is among them, since the bound is admissible.  Backward, from the goal states where the
    robot may stop with ``g == cost``: a state is on an optimal path if some move from it reaches
    one with ``g`` exactly the move's cost higher.  Each optimal path is, at each step, inside one
    of those moves or parked, so intersecting what they hold gives :attr:`OptimalPaths.common`.
    """
    costs = robot.costs
    space = costs.space
    V, L = space.graph.node_count, max(space.graph.lane_count, 1)
    goal, horizon = robot.goal, rc.last_step + 1 + robot.free_steps
    vertex, lane_c, goal_from = rc.vertex, rc.lane, rc.goal_from
    wait_cost, state_node, arcs = costs.wait, space.state_node, costs.arcs
    bound = robot.bound_fn(rc)

    # forward: layers[t][state] = least g; into[(state, t)] = the moves reaching it, with their g
    layers: dict[int, dict[int, int]] = {0: {robot.start: 0}}
    into: dict[tuple[int, int], list[tuple[int, int, int, int, int]]] = {}
    terminals: list[tuple[int, int]] = []
    done: dict[int, dict[int, int]] = {}
    work = 0

    def reach(ns: int, arrive: int, ng: int, edge: tuple[int, int, int, int, int]) -> None:
        if ng + bound(ns, arrive) > cost:
            return
        nxt = layers.get(arrive)
        if nxt is None:
            nxt = layers[arrive] = {}
        if ng < nxt.get(ns, INF):
            nxt[ns] = ng
        into.setdefault((ns, arrive), []).append(edge)

    while layers:
        t = min(layers)
        layer = done[t] = layers.pop(t)
        t1 = t + 1
        for s, g in layer.items():
            u = state_node[s]
            if u == goal and t >= goal_from and g == cost:
                terminals.append((s, t))
            if t1 <= horizon and t1 * V + u not in vertex:
                reach(s, t1, g + wait_cost, (s, t, g + wait_cost, t1, -1))
            for ns, target, lane, rotation, tau, c, _ in arcs[s]:
                depart = t + rotation
                arrive = depart + tau
                if arrive > horizon or arrive * V + target in vertex:
                    continue
                if rotation or tau > 1:
                    if (any(tr * V + u in vertex for tr in range(t1, depart + 1))
                            or any(tl * L + lane in lane_c for tl in range(depart, arrive))):
                        continue
                elif t * L + lane in lane_c:
                    continue
                reach(ns, arrive, g + c, (s, t, g + c, depart, lane))
        work += len(layer)
        if work > _DEADLINE_CHECK_EVERY:
            work = 0
            if time.perf_counter() > deadline:
                raise _OutOfTime

    # backward: from the terminals along the moves that are tight (g exactly the move's cost higher)
    held: dict[int, set[int]] = {}

    def hold(step: int, resources: set[int]) -> None:
        here = held.get(step)
        held[step] = set(resources) if here is None else here & resources

    on_path = set(terminals)
    stack = list(terminals)
    while stack:
        ns, arrive = stack.pop()
        g_here = done[arrive][ns]
        for s, t, ng, depart, lane in into.get((ns, arrive), ()):
            if ng != g_here:
                continue
            u = state_node[s]
            if lane < 0:
                hold(t, {u})
            else:
                for tr in range(t, depart):
                    hold(tr, {u})
                hold(depart, {u, V + lane})
                for tl in range(depart + 1, arrive):
                    hold(tl, {V + lane})
            if (s, t) not in on_path:
                on_path.add((s, t))
                stack.append((s, t))
    all_parked = max(t for _, t in terminals)
    for step in range(min(t for _, t in terminals), all_parked):
        hold(step, {goal})  # some optimal path has ended by then and is parked on the goal
    return OptimalPaths({t: r for t, r in held.items() if t < all_parked}, all_parked, goal)


# -- high level ------------------------------------------------------------------------------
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
        found = []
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
    corridors: "Corridors"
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
    """Optimal (least sum of costs) conflict-free paths for every robot, or none (see module doc).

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
    except _OutOfTime:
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
    n = len(search.robots)
    routes: list[Route | None] = [None] * n
    for i in range(n):
        routes[i] = search.replan(i, [], routes)
        if routes[i] is None:
            name = search.table.graph.node_ids
            robot = search.robots[i]
            return (f"robot {i}: goal {name[robot.goal]} cannot be reached from "
                    f"{name[robot.costs.space.state_node[robot.start]]}; CBS plans all robots jointly or none")
    root = _Node(None, (), list(routes), find_conflicts(routes, search.V, search.L))
    _evaluate(search, root)
    open_list = [(root.cost + root.h, len(root.conflicts), 0, root)]
    tie = 0
    stats = search.stats
    while open_list:
        _, _, _, node = heapq.heappop(open_list)
        if not node.conflicts:
            return node
        if time.perf_counter() > search.deadline:
            raise _OutOfTime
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
    branches = _corridor_split(search, node, c) if search.improvements else None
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


# -- corridor reasoning --------------------------------------------------------------------------
@dataclass(frozen=True)
class Corridor:
    """A chain of nodes with exactly two neighbours each (``inside``) between two other ``ends``."""

    inside: frozenset[int]
    chain: tuple[int, ...]
    """end, inside nodes in order, other end."""

    def holds(self, position: int, graph: CompiledGraph) -> bool:
        """Is a robot at this path position (node, or ``V + edge``) inside the corridor?"""
        V = graph.node_count
        if position < V:
            return position in self.inside
        e = position - V
        return int(graph.edge_source[e]) in self.inside or int(graph.edge_target[e]) in self.inside

    def steps_through(self, entry: int, graph: CompiledGraph) -> int | None:
        """Least steps from ``entry`` (an end) to the other end along the chain; None if one-way."""
        chain = self.chain if entry == self.chain[0] else self.chain[::-1]
        total = 0
        for u, v in zip(chain, chain[1:]):
            e = graph.edge_index.get((u, v))
            if e is None:
                return None
            total += int(graph.edge_tau[e])
        return total


class Corridors:
    """The corridors of a graph, found on demand, and free step distances (lower bounds on time)."""

    def __init__(self, graph: CompiledGraph):
        self.graph = graph
        V = graph.node_count
        self.neighbours: list[set[int]] = [set() for _ in range(V)]
        self.lane_ends: dict[int, tuple[int, int]] = {}
        for e in range(graph.edge_count):
            u, v = int(graph.edge_source[e]), int(graph.edge_target[e])
            self.neighbours[u].add(v)
            self.neighbours[v].add(u)
            self.lane_ends[int(graph.edge_lane[e])] = (u, v)
        self._of: dict[int, Corridor | None] = {}
        self._steps: dict[tuple[int, frozenset[int]], list[float]] = {}

    def of_conflict(self, c: Conflict) -> Corridor | None:
        nodes = (c.index,) if c.kind == "node" else self.lane_ends[c.index]
        for n in nodes:
            corridor = self.of_node(n)
            if corridor is not None:
                return corridor
        return None

    def of_node(self, n: int) -> Corridor | None:
        if n not in self._of:
            self._of[n] = self._walk(n)
        return self._of[n]

    def _walk(self, n: int) -> Corridor | None:
        nb = self.neighbours
        if len(nb[n]) != 2:
            return None
        halves = []
        for first in sorted(nb[n]):
            prev, cur, half = n, first, []
            while len(nb[cur]) == 2 and cur != n:
                half.append(cur)
                prev, cur = cur, next(x for x in nb[cur] if x != prev)
            if cur == n:
                return None  # a cycle of corridor nodes: no ends
            halves.append((half, cur))
        (left, end_l), (right, end_r) = halves
        if end_l == end_r:
            return None
        chain = (end_l, *reversed(left), n, *right, end_r)
        return Corridor(frozenset(chain[1:-1]), chain)

    def steps_from(self, source: int, avoid: frozenset[int]) -> list[float]:
        """Least steps from node ``source`` to every node (edges take tau steps), avoiding ``avoid``."""
        key = (source, avoid)
        if key not in self._steps:
            g = self.graph
            dist = [INF] * g.node_count
            dist[source] = 0
            heap = [(0, source)]
            while heap:
                d, u = heapq.heappop(heap)
                if d > dist[u]:
                    continue
                for e in g.out_edges[u]:
                    v = int(g.edge_target[e])
                    nd = d + int(g.edge_tau[e])
                    if v not in avoid and nd < dist[v]:
                        dist[v] = nd
                        heapq.heappush(heap, (nd, v))
            self._steps[key] = dist
        return self._steps[key]


def _traversal(corridor: Corridor, path: TimedPath, step: int, graph: CompiledGraph) -> tuple[int, int] | None:
    """(entry end, exit end) of the robot's pass through the corridor at ``step`` (or ``step + 1``,
    for a robot about to enter); None unless it enters from one end and leaves by the other."""
    pos = path.positions
    probe = next((i for i in (step, step + 1) if i < len(pos) and corridor.holds(pos[i], graph)), None)
    if probe is None:
        return None
    first = last = probe
    while first > 0 and corridor.holds(pos[first - 1], graph):
        first -= 1
    while last + 1 < len(pos) and corridor.holds(pos[last + 1], graph):
        last += 1
    if first == 0 or last + 1 == len(pos) or pos[first - 1] == pos[last + 1]:
        return None  # starts or ends inside, or turns back
    return pos[first - 1], pos[last + 1]


def _corridor_split(search: _Search, node: _Node, c: Conflict) -> list[tuple[int, tuple[Constraint, ...]]] | None:
    """Corridor reasoning (Li et al., AIJ 2021): the two children for robots meeting head-on in a
    corridor, or None if the conflict is not such a meeting (then it is split one step at a time).

    Robot ``a`` passes from end ``x`` to end ``y``, robot ``b`` from ``y`` to ``x``, and neither
    starts inside.  With lower bounds from the free map (edges take ``tau`` steps): ``T_r(n)``
    on the first step robot ``r`` can be on ``n``, ``T'_r(n)`` the same avoiding the corridor,
    ``k_r`` on the steps through it, the children forbid ``y`` to ``a`` at steps ``0..X_a`` and
    ``x`` to ``b`` at ``0..X_b``, with ``X_a = min(T'_a(y) - 1, T_b(x) + k_a)`` and
    ``X_b = min(T'_b(x) - 1, T_a(y) + k_b)``.  No solution breaks both.  If one did, ``a`` would
    first reach ``y`` at some ``A <= X_a < T'_a(y)``, so through the corridor: on ``x`` at some
    step ``s_a``, inside until ``A``.  Likewise ``b``: on ``y`` at ``s_b``, inside until it first
    reaches ``x`` at ``B <= X_b``.  If ``A < s_b``, then ``B >= s_b + k_b > T_a(y) + k_b >= X_b``;
    if ``B < s_a``, then ``A > T_b(x) + k_a >= X_a``; otherwise both are inside at once, in
    opposite order at the start and at the end of that time, and robots on a chain can only
    change order by holding one node or one lane at one step: a conflict.  Used only when the
    current paths break their child's rule, so that both children change something.
    """
    corridors = search.corridors
    corridor = corridors.of_conflict(c)
    if corridor is None:
        return None
    graph = search.table.graph
    ra, rb = node.routes[c.a].path, node.routes[c.b].path
    pass_a = _traversal(corridor, ra, c.step, graph)
    pass_b = _traversal(corridor, rb, c.step, graph)
    if pass_a is None or pass_b is None or pass_a != pass_b[::-1]:
        return None
    x, y = pass_a
    k_a, k_b = corridor.steps_through(x, graph), corridor.steps_through(y, graph)
    if k_a is None or k_b is None:
        return None
    start_a, start_b = ra.positions[0], rb.positions[0]
    if start_a in corridor.inside or start_b in corridor.inside:
        return None
    free_a, free_b = corridors.steps_from(start_a, frozenset()), corridors.steps_from(start_b, frozenset())
    avoid_a, avoid_b = corridors.steps_from(start_a, corridor.inside), corridors.steps_from(start_b, corridor.inside)
    limit_a = min(avoid_a[y] - 1, free_b[x] + k_a)
    limit_b = min(avoid_b[x] - 1, free_a[y] + k_b)
    if not (limit_a < INF and limit_b < INF):
        return None
    limit_a, limit_b = int(limit_a), int(limit_b)
    if ra.positions.index(y) > limit_a or rb.positions.index(x) > limit_b:
        return None
    return [(c.a, tuple(Constraint(c.a, "node", y, t) for t in range(limit_a + 1))),
            (c.b, tuple(Constraint(c.b, "node", x, t) for t in range(limit_b + 1)))]
