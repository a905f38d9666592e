"""One pass of sequential planning: robots in a given order against one reservation table.

Both ``reservation-dijkstra`` and ``prioritized`` are built from such passes; they differ in the
single-robot search they use and in what they do when a robot fails (reorder and retry, or
count it as starved).  Robots listed as *stuck* are parked on their starts from step 0 before
anyone is planned, so the others plan around them and the pass's result is conflict-free even
if they never move.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

from chronofleet.shared.planners.problem import Problem
from chronofleet.shared.planners.space_time_search import SearchResult
from chronofleet.shared.reservations import ReservationConflict, ReservationTable, TimedPath
from chronofleet.shared.search_space import SearchSpace

GAVE_UP_REASON = "not searched for: the pass gave up after too many robots had failed"

Search = Callable[..., SearchResult]
"""A single-robot search with the contract of ``space_time_search.plan_robot``."""


@dataclass
class Pass:
    """What one pass found: paths and costs, or failure reasons, by robot index."""

    order: list[int]
    table: ReservationTable
    found: dict[int, tuple[TimedPath, float]] = field(default_factory=dict)
    failed: dict[int, str] = field(default_factory=dict)
    expansions: int = 0
    reused: int = 0
    """Robots that kept their path from the pass before (see :func:`plan_in_order`)."""
    untried: int = 0
    """Robots never searched for because the pass gave up (``give_up_after``); among ``failed``."""
    repaired: bool = False
    """Robots were planned again after the pass (:mod:`chronofleet.shared.planners.local_repair`): its
    paths are then no longer each least-cost after those before it, so a retry keeps none of them."""

    @property
    def tried(self) -> int:
        return len(self.found) + len(self.failed) - self.untried

    def better_than(self, other: "Pass") -> bool:
        """More robots planned, then a lower sum of costs."""
        mine = (len(self.found), -sum(c for _, c in self.found.values()))
        theirs = (len(other.found), -sum(c for _, c in other.found.values()))
        return mine > theirs


def plan_in_order(problem: Problem, space: SearchSpace, order: list[int], stuck: set[int], search: Search,
                  budget: int, gap: int = 0, deadline: float | None = None,
                  failure_prefix: str = "", previous: Pass | None = None,
                  give_up_after: int | None = None) -> Pass:
    """Plan every robot of ``order`` not in ``stuck``, in turn, around the stuck ones.

    ``deadline`` (a ``time.perf_counter()`` value) ends the pass early: the robots not planned
    by then fail with that reason.  So does ``give_up_after``: once more robots than that have
    failed, the others are not searched for (a caller that hands the instance to a complete
    planner then need not pay for the rest of a pass it will not use).

    ``previous`` is the pass before, when this one only moves robots that failed there to the
    front (the other robots in their previous order): then a robot keeps its previous path
    instead of searching again while that is still sure to be a least-cost one.  It is as long
    as every robot planned before it in this pass either failed in ``previous`` (its path only
    adds reservations) or kept its previous path: the table then holds everything it held for
    this robot last time and more, so the robot's optimum cannot be cheaper than its previous
    path, and if that path is still free it is an optimum.  From the first robot whose path
    changes on, everyone searches again.
    """
    table = ReservationTable(space.graph, gap=gap)
    result = Pass(order, table)
    for i in order:
        if i in stuck:
            table.park(problem.agents[i].id, problem.start_index(problem.agents[i]), 0)
    superset = previous is not None and not stuck and not previous.repaired
    previous_rank = {r: k for k, r in enumerate(previous.order)} if previous is not None else {}
    last_rank = -1
    for i in order:
        if i in stuck:
            continue
        if deadline is not None and time.perf_counter() > deadline:
            result.failed[i] = "time limit reached before this robot was planned"
            continue
        if give_up_after is not None and len(result.failed) - result.untried > give_up_after:
            result.failed[i] = GAVE_UP_REASON
            result.untried += 1
            continue
        agent = problem.agents[i]
        if superset and previous is not None and i in previous.found:
            if previous_rank[i] < last_rank:  # robots that planned before it last time are not all here
                superset = False
        if superset and previous is not None and i in previous.found:
            last_rank = previous_rank[i]
            path, cost = previous.found[i]
            try:
                table.reserve(agent.id, path)
                result.found[i] = (path, cost)
                result.reused += 1
                continue
            except ReservationConflict:
                superset = False  # this robot's path changes, so the table after it is no superset
        found = search(space, table, agent.id, problem.start_index(agent), problem.goal_index(agent),
                       start_heading=agent.heading, expansion_budget=budget)
        result.expansions += found.expansions
        if found.path is not None:
            table.reserve(agent.id, found.path)
            result.found[i] = (found.path, found.cost)
        else:
            result.failed[i] = failure_prefix + found.reason
    return result
