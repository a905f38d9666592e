"""One robot, against the reservations of all others: best-first search over (node, heading, time).

This is the paper's Algorithm 1 made exact.  The paper runs Dijkstra over (node, heading) and then
checks the found path against the reservation table, falling back to the least-conflicting path.
Here time is part of the state instead, so the search *only* generates moves that are free in the
table, and waiting is an action of its own:

* wait:  (s, t) -> (s, t+1), price ``w_wait``; the node must be free at t+1;
* move along edge e:  stand ``rotation`` steps on the node (free at each), hold e's lane for the
  ``tau`` steps of traversal (free at each), arrive at the target at the end (free then);
* goal: the robot may stop at its goal at step t only if no other robot holds the goal at any
  later step and nobody is parked there, because an arrived robot parks.

States are expanded in order of ``g + h``, where ``h`` is the exact single-robot cost-to-go on the
empty map (:meth:`SearchSpace.cost_to_go`), raised where needed to the cost of the steps the goal
is still reserved for.  Both are lower bounds, so the first goal popped is a least-cost path given
the reservations: the same answer as plain Dijkstra (h = 0), found with far fewer expansions.

The search is bounded by a horizon (last step it may use) and an expansion budget, so it always
ends; a failure says which bound stopped it, or that the goal cannot be reached at all.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np

from chronofleet.shared.reservations import ReservationTable, TimedPath
from chronofleet.shared.search_space import INF, SearchSpace

DEFAULT_EXPANSION_BUDGET = 200_000


@dataclass
class SearchResult:
    """A found path (``path`` set) or a failure (``reason`` set), with search statistics."""

    path: TimedPath | None
    cost: float
    reason: str
    expansions: int

    @property
    def ok(self) -> bool:
        return self.path is not None


def default_horizon(space: SearchSpace, table: ReservationTable, start_state: int, goal: int,
                    start_step: int) -> int:
    """A last step generous enough for any sensible plan, so that failing searches end.

    The robot may have to wait until every reservation ends and then still drive its route with
    detours: the table's end, plus three times its free route's length, plus the node count's
    square root as slack for detours around parked robots.
    """
    free_cost = space.cost_to_go(goal)[start_state]
    steps = 0 if free_cost == INF or space.min_step_cost <= 0 else int(free_cost / space.min_step_cost) + 1
    slack = int(space.graph.node_count ** 0.5) + 16
    return max(table.last_step, start_step) + 3 * steps + slack


@dataclass
class SearchSetup:
    """What both single-robot searches work out before their loop: the same checks, the same bound."""

    start_state: int
    h_goal: np.ndarray
    goal_from: int
    horizon: int
    excess: np.ndarray | None
    """Set whenever the goal frees up after the start (``goal_from`` later than the start step)."""

    def bound(self, state: int, t: int, step_cost: float) -> float:
        """Lower bound on the cost still to pay from ``state`` at step ``t`` (see module doc)."""
        h = self.h_goal[state]
        wait_left = self.goal_from - t
        if wait_left > 0 and self.excess is not None:
            return max(h, wait_left * step_cost + self.excess[state])
        return h


def prepare(space: SearchSpace, table: ReservationTable, robot: str, start: int, goal: int, start_step: int,
            start_heading: float | None, horizon: int | None, park_at_goal: bool) -> SearchSetup | SearchResult:
    """Check that a search can succeed at all, or say at once why not (no expansion spent)."""
    node_ids = space.graph.node_ids
    start_state = space.heading_state(start, start_heading)
    h_goal = space.cost_to_go(goal)
    if h_goal[start_state] == INF:
        return SearchResult(None, INF, f"goal {node_ids[goal]} cannot be reached from {node_ids[start]} on this map", 0)
    goal_free_after = -1
    if park_at_goal:
        park = table.parked_by_other(goal, robot)
        if park is not None:
            return SearchResult(None, INF, f"goal {node_ids[goal]} is occupied: robot {park[1]} is parked there", 0)
        goal_free_after = table.last_step_held_by_others(goal, robot)
    if not table.node_free(start, start_step, robot):
        return SearchResult(None, INF, f"start {node_ids[start]} is held by robot "
                            f"{table.node_holder_at(start, start_step)} at step {start_step}", 0)
    if horizon is None:
        horizon = default_horizon(space, table, start_state, goal, start_step)
    # the earliest step at which stopping on the goal is allowed
    after = goal_free_after + 1 + table.gap if goal_free_after >= 0 else 0
    goal_from = max(after, start_step)
    excess = space.excess_to_go(goal) if goal_from > start_step else None
    return SearchSetup(start_state, h_goal, goal_from, horizon, excess)


def plan_robot(
    space: SearchSpace,
    table: ReservationTable,
    robot: str,
    start: int,
    goal: int,
    *,
    start_step: int = 0,
    start_heading: float | None = None,
    horizon: int | None = None,
    expansion_budget: int = DEFAULT_EXPANSION_BUDGET,
    park_at_goal: bool = True,
) -> SearchResult:
    """Least-cost timed path for ``robot`` from node ``start`` (at ``start_step``) to ``goal``.

    ``start`` and ``goal`` are node indices of ``space.graph``.  The path never uses a node-step
    or lane-step another robot holds in ``table``; ``table`` itself is not changed.  With
    ``park_at_goal`` the robot must be able to stay on its goal for ever after arriving.
    """
    setup = prepare(space, table, robot, start, goal, start_step, start_heading, horizon, park_at_goal)
    if isinstance(setup, SearchResult):
        return setup
    start_state, goal_from, horizon = setup.start_state, setup.goal_from, setup.horizon
    V = space.graph.node_count
    node_ids = space.graph.node_ids

    # local names for the hot loop
    node_holder, lane_holder, parked = table.node_holder, table.lane_holder, table.parked
    L = table.lane_count
    state_node, moves = space.state_node, space.moves
    wait_cost, step_cost = space.cost_model.wait_cost, space.min_step_cost
    S = space.state_count

    gap = table.gap

    def node_free(n: int, t: int) -> bool:
        for x in range(t - gap, t + gap + 1):
            holder = node_holder.get(x * V + n)
            if holder is not None and holder != robot:
                return False
        p = parked.get(n)
        return p is None or p[1] == robot or t < p[0] - gap

    def lane_free(lane: int, t: int) -> bool:
        for x in range(t - gap, t + gap + 1):
            holder = lane_holder.get(x * L + lane)
            if holder is not None and holder != robot:
                return False
        return True

    def bound(state: int, t: int) -> float:
        return setup.bound(state, t, step_cost)

    # entries: (f, -g, tie, g, state, t); parents: key -> (parent key, move or None)
    start_key = start_step * S + start_state
    heap = [(bound(start_state, start_step), 0.0, 0, 0.0, start_state, start_step)]
    best_g = {start_key: 0.0}
    parent: dict[int, tuple[int, object]] = {start_key: (-1, None)}
    closed: set[int] = set()
    expansions = 0
    tie = 0
    while heap:
        _, _, _, g, s, t = heapq.heappop(heap)
        key = t * S + s
        if key in closed:
            continue
        closed.add(key)
        u = state_node[s]
        if u == goal and t >= goal_from:
            return SearchResult(_rebuild(parent, key, space, start_step), g, "", expansions)
        expansions += 1
        if expansions > expansion_budget:
            return SearchResult(None, INF, f"search budget of {expansion_budget} expansions exhausted "
                                f"before reaching {node_ids[goal]} (horizon step {horizon})", expansions)
        # wait in place
        t1 = t + 1
        if t1 <= horizon and node_free(u, t1):
            nk = t1 * S + s
            ng = g + wait_cost
            if ng < best_g.get(nk, INF) and nk not in closed:
                best_g[nk] = ng
                parent[nk] = (key, None)
                tie += 1
                heapq.heappush(heap, (ng + bound(s, t1), -ng, tie, ng, s, t1))
        # move along each out-edge
        for m in moves[s]:
            depart = t + m.rotation
            arrive = depart + m.tau
            if arrive > horizon:
                continue
            ok = True
            for tr in range(t + 1, depart + 1):
                if not node_free(u, tr):
                    ok = False
                    break
            if not ok:
                continue
            for tl in range(depart, arrive):
                if not lane_free(m.lane, tl):
                    ok = False
                    break
            if not ok or not node_free(m.target, arrive):
                continue
            ns = m.next_state
            if setup.h_goal[ns] == INF:
                continue
            nk = arrive * S + ns
            ng = g + m.cost
            if ng < best_g.get(nk, INF) and nk not in closed:
                best_g[nk] = ng
                parent[nk] = (key, m)
                tie += 1
                heapq.heappush(heap, (ng + bound(ns, arrive), -ng, tie, ng, ns, arrive))
    return SearchResult(None, INF, f"no conflict-free path to {node_ids[goal]} within the horizon "
                        f"(step {horizon}); every way is held by other robots", expansions)


ON_EDGE = -1
"""The state recorded for steps spent on a long edge, where a robot is in no (node, heading) state."""


def rebuild_steps(space: SearchSpace, parent: dict, key: int) -> tuple[list[int], list[int]]:
    """Positions and states per step along a time-expanded search's parent chain ending at ``key``.

    ``parent[key]`` is ``(previous key, move or None for a wait)`` with ``key = step * S + state``;
    every time-expanded search here (this one, CBS's low level, WHCA*'s window) records that.
    Positions are node indices, or ``V + edge`` while on a long edge (state :data:`ON_EDGE`).
    """
    S, V = space.state_count, space.graph.node_count
    chain = []
    while key != -1:
        prev, move = parent[key]
        chain.append((key, move))
        key = prev
    chain.reverse()
    state = chain[0][0] % S
    positions, states = [space.state_node[state]], [state]
    for key, move in chain[1:]:
        here = positions[-1]
        if move is None:  # a wait
            positions.append(here)
            states.append(state)
            continue
        positions.extend([here] * move.rotation)
        states.extend([state] * move.rotation)
        positions.extend([V + move.edge] * (move.tau - 1))
        states.extend([ON_EDGE] * (move.tau - 1))
        state = key % S
        positions.append(move.target)
        states.append(state)
    return positions, states


def _rebuild(parent: dict, key: int, space: SearchSpace, start_step: int) -> TimedPath:
    return TimedPath(start_step, rebuild_steps(space, parent, key)[0])
