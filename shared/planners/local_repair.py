"""Planning a robot that failed by moving only the robots in its way.

When a pass of prioritized planning leaves a few robots without a path, the ordered retries
(:mod:`chronofleet.shared.planners.reservation_dijkstra`) start a whole pass again with the failed
robots first: every robot after the first one whose path changes searches again.  A failed robot
is mostly stopped by a few others: robots parked on its way to the goal, robots that drive over
its start before it can leave.  So this repair, for each failed robot r:

1. takes a *group* of robots in r's way: those parked on the nodes of r's shortest route on the
   empty map or near its start or goal (:data:`NEAR` steps), then those that drive over r's start
   or goal, then those beside its start in the first steps, then others that use nodes of the
   route, up to ``size - 1`` of them;
2. releases their paths, plans r first and then the group in the pass's order, each with the exact
   single-robot search against everything else in the table;
3. keeps the result if everyone found a path, else puts the old paths back and tries again with a
   group twice the size (:data:`GROUP_SIZES`).

Everything happens in the pass's reservation table, which refuses any conflict; a robot that no
group size rescues stays failed, and the caller goes on with its other means (retries, lacam).
The costs of the group may rise: a robot planned is worth more than a cheaper plan without it.
"""

from __future__ import annotations

import time

import numpy as np

from chronofleet.shared.planners.joint_steps import JointSteps
from chronofleet.shared.planners.problem import Problem
from chronofleet.shared.planners.sequential import Pass, Search
from chronofleet.shared.reservations import TimedPath
from chronofleet.shared.search_space import SearchSpace

GROUP_SIZES = (8, 16, 32)
"""Group sizes tried in turn for one failed robot (the robot itself included)."""
SEARCH_BUDGET = 20_000
"""Expansions a search of the repair may spend: a failing one would otherwise run to its horizon
(40,000-90,000 expansions on the MovingAI warehouse), while the paths found there took 450 at the
median and 21,500 at the 99th percentile (400 robots, scen 1)."""
ROUNDS = 2
"""Tries at every failed robot, at most."""
NEAR = 3
"""Robots parked within this many steps of a failed robot's start or goal are in its way too."""


def repair_failed(problem: Problem, attempt: Pass, search: Search, budget: int,
                  deadline: float | None, all_or_nothing: bool = True,
                  space: SearchSpace | None = None) -> tuple[Pass, dict[str, int]]:
    """Plan the failed robots of ``attempt`` by re-planning the robots in their way (module
    docstring).  ``attempt`` is changed in place (its table, found and failed) and returned, with
    counts of what was done.  With ``all_or_nothing`` every change is undone unless every robot
    ends up planned, so that the caller's retries start from the pass as it was (its paths are
    least-cost in order, which the retries rely on to keep them).  ``space`` is the pass's
    search space (default ``problem.space``; another cost-to-go, :func:`reservation_dijkstra.search_space`)."""
    agents = problem.agents
    space = space or problem.space
    graph = space.graph
    model = JointSteps(space)
    neighbours = node_neighbours(graph)
    rank = {r: k for k, r in enumerate(attempt.order)}
    index_of = {a.id: i for i, a in enumerate(agents)}
    counts = {"repaired": 0, "groups_tried": 0, "searches": 0, "rounds": 0, "undone": 0}
    done: list[tuple[int, str, dict[int, tuple[TimedPath, float]], dict[int, tuple[TimedPath, float]]]] = []
    budget = min(budget, SEARCH_BUDGET)
    while attempt.failed and counts["rounds"] < ROUNDS:  # a robot planned in one round may make room for another
        before = len(attempt.failed)
        counts["rounds"] += 1
        _repair_round(problem, space, attempt, search, budget, deadline, model, neighbours, rank, index_of, counts,
                      done)
        if len(attempt.failed) == before or (deadline is not None and time.perf_counter() > deadline):
            break
    if all_or_nothing and attempt.failed and done:
        with attempt.table.quietly():
            for r, reason, old, new in reversed(done):
                for i in new:
                    attempt.table.release(agents[i].id)
                    del attempt.found[i]
                for i, kept in old.items():
                    attempt.table.reserve(agents[i].id, kept[0])
                    attempt.found[i] = kept
                attempt.failed[r] = reason
        counts["undone"] = len(done)
    return attempt, counts


def _repair_round(problem: Problem, space: SearchSpace, attempt: Pass, search: Search, budget: int,
                  deadline: float | None,
                  model: JointSteps, neighbours: list[list[int]], rank: dict[int, int], index_of: dict[str, int],
                  counts: dict[str, int], done: list) -> None:
    """One try at every failed robot of ``attempt`` (see :func:`repair_failed`)."""
    agents = problem.agents
    table = attempt.table
    for r in sorted(attempt.failed, key=lambda i: rank.get(i, len(rank))):
        if deadline is not None and time.perf_counter() > deadline:
            break
        start, goal = problem.start_index(agents[r]), problem.goal_index(agents[r])
        route = shortest_route(model.steps_to_go(goal), neighbours, start, goal)
        if not route:
            continue  # its goal cannot be reached at all
        for size in GROUP_SIZES:
            if deadline is not None and time.perf_counter() > deadline:
                break
            members = _in_the_way(r, route, neighbours, table, index_of, size)
            counts["groups_tried"] += 1
            old = {i: attempt.found[i] for i in members}
            for i in members:
                table.release(agents[i].id)
            new: dict[int, tuple[TimedPath, float]] = {}
            for i in [r, *sorted(members, key=lambda i: rank[i])]:
                a = agents[i]
                found = search(space, table, a.id, problem.start_index(a), problem.goal_index(a),
                               start_heading=a.heading, expansion_budget=budget)
                counts["searches"] += 1
                attempt.expansions += found.expansions
                if found.path is None:
                    break
                table.reserve(a.id, found.path)
                new[i] = (found.path, found.cost)
            if len(new) == len(members) + 1:
                attempt.found.update(new)
                done.append((r, attempt.failed.pop(r), old, new))
                counts["repaired"] += 1
                break
            with table.quietly():
                for i in new:
                    table.release(agents[i].id)
                for i in members:
                    table.reserve(agents[i].id, old[i][0])


def node_neighbours(graph) -> list[list[int]]:
    """Every node's successors on the map (sorted, each once)."""
    return [sorted({int(graph.edge_target[e]) for e in graph.out_edges[v]}) for v in range(graph.node_count)]


def shortest_route(steps_to_go: np.ndarray, neighbours: list[list[int]], start: int, goal: int) -> list[int]:
    """One shortest route from ``start`` to ``goal`` on the empty map (empty if there is none)."""
    if not np.isfinite(steps_to_go[start]):
        return []
    route = [start]
    v = start
    while v != goal:
        v = min(neighbours[v], key=lambda u: steps_to_go[u])
        route.append(v)
    return route


def _near(node: int, neighbours: list[list[int]], steps: int) -> list[int]:
    """Nodes within ``steps`` of ``node`` (breadth first, nearest first)."""
    seen = {node: None}
    frontier = [node]
    for _ in range(steps):
        frontier = [u for v in frontier for u in neighbours[v] if u not in seen and not seen.setdefault(u, None)]
    return list(seen)


def _in_the_way(r: int, route: list[int], neighbours: list[list[int]], table, index_of: dict[str, int],
                size: int) -> list[int]:
    """Up to ``size - 1`` planned robots in robot r's way: parked on its route or near its start
    or goal, then driving over its start or goal, then beside its start in the first steps, then
    using other nodes of the route (in route order)."""
    chosen: dict[int, None] = {}
    for v in [*route, *_near(route[0], neighbours, NEAR), *_near(route[-1], neighbours, NEAR)]:
        parked = table.parked.get(v)
        if parked is not None:
            chosen[index_of[parked[1]]] = None
    for v in (route[0], route[-1]):  # driving over its start or its goal
        for holder in table.node_steps.get(v, {}).values():
            chosen[index_of[holder]] = None
    for v in neighbours[route[0]]:  # standing beside it when it has to leave
        for t, holder in table.node_steps.get(v, {}).items():
            if t <= NEAR:
                chosen[index_of[holder]] = None
    for v in route:
        for holder in table.node_steps.get(v, {}).values():
            chosen[index_of[holder]] = None
    chosen.pop(r, None)
    return list(chosen)[: size - 1]
