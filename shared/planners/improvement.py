"""Anytime improvement of a complete plan: small groups of robots planned again against the others.

The plans the fleet planners emit first are far from the best sum of costs where robots are
dense: the paper's method plans robots one at a time, so a robot parked on its goal early can
send every later robot round it; lacam's first solution is PIBT's step-by-step shuffle.  This is
Large Neighbourhood Search for MAPF (Li, Chen, Harabor, Stuckey, Koenig: "Anytime Multi-Agent Path
Finding via Large Neighborhood Search", IJCAI 2021) on this project's model:

1. every robot's path is in one reservation table (:class:`~chronofleet.shared.reservations.ReservationTable`,
   the same rules as the audit's, ``gap`` included);
2. a *group* is chosen: a robot drawn with a weight of how many steps it arrives later than on
   the empty map, and up to ``group - 1`` others that use the nodes of its shortest route on the
   empty map (at any step, or by parking there): the robots it is likely to be waiting for or
   going round;
3. the group's paths are released and its robots planned again one by one, in a random order,
   each with the exact single-robot search (the compiled safe-interval search) against everything
   else in the table;
4. the new paths are kept only if every robot of the group found one and their sum of costs (the
   composite objective of docs/planning.md) is lower; otherwise the old paths go back.

So the sum of costs never rises, and every plan in between is conflict-free in the table (which
refuses anything else); the planners' output goes through the independent audit as always.  It
runs until its deadline, which the planners set from the time they have already spent
(``improve`` options), so the time reported is the time of the plan that is emitted.
"""

from __future__ import annotations

import random
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from chronofleet.shared.planners.joint_steps import JointSteps
from chronofleet.shared.planners.problem import Problem
from chronofleet.shared.planners.sequential import Search
from chronofleet.shared.planners.space_time_search import DEFAULT_EXPANSION_BUDGET
from chronofleet.shared.reservations import ReservationTable, TimedPath

GROUP = 8
"""Robots planned again together (MAPF-LNS's neighbourhood size)."""
GAIN = 1e-9
"""A new group's sum of costs must be lower by more than this to be kept."""
IMPROVE_SHARE = 0.5
"""By default the planners improve for this share of the time they took for the first plan."""


@dataclass
class Improvement:
    """What :func:`improve` did (for the plan's stats)."""

    iterations: int = 0
    accepted: int = 0
    cost_before: float = 0.0
    cost_after: float = 0.0
    seconds: float = 0.0
    failed_searches: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    def stats(self) -> dict[str, Any]:
        return {"iterations": self.iterations, "accepted": self.accepted, "failed_searches": self.failed_searches,
                "cost_before": round(self.cost_before, 6), "cost_after": round(self.cost_after, 6),
                "seconds": round(self.seconds, 6)}


class _Routes:
    """Each robot's steps to go on the empty map and shortest route there (node-level BFS, on demand)."""

    def __init__(self, problem: Problem):
        self.problem = problem
        self.model = JointSteps(problem.space)
        graph = problem.space.graph
        self.neighbours = [sorted({int(graph.edge_target[e]) for e in graph.out_edges[v]})
                           for v in range(graph.node_count)]
        self._tables: dict[int, np.ndarray] = {}

    def steps_to_go(self, goal: int) -> np.ndarray:
        found = self._tables.get(goal)
        if found is None:
            found = self._tables[goal] = self.model.steps_to_go(goal)
        return found

    def route(self, start: int, goal: int) -> list[int]:
        """Nodes of one shortest route from ``start`` to ``goal`` (empty if unreachable)."""
        d = self.steps_to_go(goal)
        if not np.isfinite(d[start]):
            return []
        route = [start]
        v = start
        while v != goal:
            v = min(self.neighbours[v], key=lambda u: d[u])
            route.append(v)
        return route


def improve(problem: Problem, found: dict[int, tuple[TimedPath, float]], *, gap: int, deadline: float,
            search: Search, seed: int = 0, group: int = GROUP,
            expansion_budget: int = DEFAULT_EXPANSION_BUDGET) -> tuple[dict[int, tuple[TimedPath, float]], Improvement]:
    """Improve the complete plan ``found`` (robot index -> path and cost) until ``deadline``
    (a ``time.perf_counter()`` value); see the module docstring.  Returns the new plan and what
    was done; ``found`` itself is left as it was."""
    began = time.perf_counter()
    agents = problem.agents
    result = Improvement(cost_before=sum(c for _, c in found.values()))
    plan = dict(found)
    n = len(agents)
    if n < 2 or len(plan) < n or began >= deadline:
        result.cost_after = result.cost_before
        return plan, result
    space = problem.space
    table = ReservationTable(space.graph, gap=gap)
    for i in range(n):
        table.reserve(agents[i].id, plan[i][0])
    routes = _Routes(problem)
    starts = [problem.start_index(a) for a in agents]
    goals = [problem.goal_index(a) for a in agents]
    index_of = {a.id: i for i, a in enumerate(agents)}
    lower = np.array([routes.steps_to_go(g)[s] for s, g in zip(starts, goals)], dtype=np.float64)
    rng = random.Random(seed)
    tried: set[int] = set()
    """Robots drawn since the last gain: not drawn again until something changes."""
    V = space.graph.node_count
    with table.quietly():
        while time.perf_counter() < deadline:
            delays = np.array([plan[i][0].last_step for i in range(n)], dtype=np.float64) - lower
            delays[list(tried)] = 0.0
            delays[~np.isfinite(delays)] = 0.0
            total = float(delays.sum())
            if total <= 0.0:
                break  # every robot (not yet tried) arrives as on the empty map
            r = int(np.searchsorted(np.cumsum(delays), rng.random() * total, side="right"))
            r = min(r, n - 1)
            tried.add(r)
            members = _group_of(r, routes.route(starts[r], goals[r]), table, index_of, rng, group, V)
            result.iterations += 1
            old = {i: plan[i] for i in members}
            for i in members:
                table.release(agents[i].id)
            rng.shuffle(members)
            new: dict[int, tuple[TimedPath, float]] = {}
            for i in members:
                a = agents[i]
                found_now = search(space, table, a.id, starts[i], goals[i], start_heading=a.heading,
                                   expansion_budget=expansion_budget)
                if found_now.path is None:
                    result.failed_searches += 1
                    break
                table.reserve(a.id, found_now.path)
                new[i] = (found_now.path, found_now.cost)
            if len(new) == len(members) and sum(c for _, c in new.values()) < sum(c for _, c in old.values()) - GAIN:
                plan.update(new)
                result.accepted += 1
                tried.clear()
                continue
            for i in new:
                table.release(agents[i].id)
            for i in members:
                table.reserve(agents[i].id, old[i][0])
    result.cost_after = sum(c for _, c in plan.values())
    result.seconds = time.perf_counter() - began
    return plan, result


def _group_of(r: int, route: list[int], table: ReservationTable, index_of: dict[str, int], rng: random.Random,
              size: int, V: int) -> list[int]:
    """Robot ``r`` and up to ``size - 1`` robots that use the nodes of ``route`` (at any step or
    parked there), drawn at random."""
    others: set[int] = set()
    for v in route:
        for holder in table.node_steps.get(v, {}).values():
            others.add(index_of[holder])
        parked = table.parked.get(v)
        if parked is not None:
            others.add(index_of[parked[1]])
    others.discard(r)
    chosen = rng.sample(sorted(others), min(size - 1, len(others)))
    return [r, *chosen]
