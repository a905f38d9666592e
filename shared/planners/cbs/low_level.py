"""The CBS low level: one robot's least-cost timed path under its constraints.

A time-expanded A* over ``(state, step)`` (states are the SearchSpace's ``(node, heading)``),
with the exact single-robot cost-to-go as heuristic.  It honours the constraints and the
parking rule: the robot may finish at its goal at step ``t`` only if it has no vertex constraint
on the goal at any step ``>= t`` (a parked robot that another robot has to pass later gets such
a constraint from the conflict between them).  Equal-cost paths are ranked by how few conflicts
they have with the other robots' current paths (:class:`AvoidanceTable`), which keeps the
high-level tree small.

The horizon is exact, not a guess: after the robot's last constrained step ``T`` the rest of an
optimal path can be replaced by a free optimal path, whose length in steps is at most its cost
divided by the cheapest cost of one step.  So ``T + 1 + max cost-to-go / min step cost`` (plus
one move, :meth:`IntegerCosts.steps_bound`) never cuts off an optimum; in fact no optimal path
is longer, so the MDDs (:mod:`chronofleet.shared.planners.cbs.mdd`), built within the same horizon, hold
every optimal path.

This module also defines the robot's fixed search data (:class:`Robot`) and its constraints as
integer keys (:class:`RobotConstraints`), which the MDDs read the same way.
"""

from __future__ import annotations

import heapq
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable, Sequence

from chronofleet.shared.planners.cbs.conflicts import Constraint, Route
from chronofleet.shared.planners.cbs.integer_costs import IntegerCosts
from chronofleet.shared.planners.space_time_search import rebuild_steps
from chronofleet.shared.reservations import TimedPath
from chronofleet.shared.search_space import INF, Move

DEADLINE_CHECK_EVERY = 1024
"""Searches look at the clock once per this many expansions (the clock is not free)."""


class OutOfTime(Exception):
    """Raised inside a low-level search (or an MDD) when the CBS deadline has passed."""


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
    :class:`OutOfTime` past ``deadline`` (a ``time.perf_counter()`` value).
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
        if expansions % DEADLINE_CHECK_EVERY == 0 and time.perf_counter() > deadline:
            raise OutOfTime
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

