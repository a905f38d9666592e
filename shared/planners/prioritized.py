"""``prioritized``: the paper's "Prioritized Dijkstra (A*)" baseline.

Static priorities by robot order (input order, which is id order for generated instances): each
robot in turn takes its least-cost timed path with the classic time-expanded space-time A*
(:func:`chronofleet.shared.planners.space_time_search.plan_robot`) against a reservation table holding the
paths of every higher-priority robot, then reserves it.  Lower-priority robots treat higher ones
as moving obstacles; nobody ever yields to a lower-priority robot.

A robot that finds no path is a failure (the paper's "starvation", counted as a failure in its
Table 3).  There are no retries and no reordering: that is the difference with
``reservation-dijkstra``, whose ordered retries rescue exactly those robots.

Why a final pass.  A failed robot does not vanish: it stands on its start.  The first pass did not
know that, so lower-priority robots may have planned through the start of a robot that failed
before them; emitting those paths would hide a collision the planner could see.  So, if anyone
failed, the plan is rebuilt in the same priority order on a fresh table in which every failed
robot is parked on its start from step 0; a robot that now fails (say its goal is a failed
robot's start) joins them, and the pass is repeated until nobody new fails.  This is the
"robots that are left stay put" step of ``reservation-dijkstra`` without its reordering
retries, and it makes every emitted plan conflict-free by construction.
"""

from __future__ import annotations

import time
from typing import Any

from chronofleet.shared.plan import Plan
from chronofleet.shared.planners.problem import Problem
from chronofleet.shared.planners.results import build_plan
from chronofleet.shared.planners.sequential import plan_in_order
from chronofleet.shared.planners.space_time_search import DEFAULT_EXPANSION_BUDGET, plan_robot

STARVED = "starved by higher-priority robots: "

NAME = "prioritized"


def plan(
    problem: Problem,
    *,
    expansion_budget: int = DEFAULT_EXPANSION_BUDGET,
    time_limit: float | None = None,
) -> Plan:
    """Plan the robots in input order; see the module docstring for what happens to failures.

    ``time_limit`` (seconds, optional) bounds the first pass: robots not yet planned when it
    passes are failures ("time limit reached").  The repair passes always run to the end, so the
    emitted plan stays conflict-free.
    """
    began = time.perf_counter()
    deadline = None if time_limit is None else began + time_limit
    space = problem.space
    order = list(range(len(problem.agents)))  # static priority: input order
    passes = 1
    result = plan_in_order(problem, space, order, set(), plan_robot, expansion_budget, deadline=deadline,
                           failure_prefix=STARVED)
    first_failures = len(result.failed)
    expansions = result.expansions
    stuck = dict(result.failed)
    while result.failed:  # someone failed: plan again around everyone who failed so far
        result = plan_in_order(problem, space, order, set(stuck), plan_robot, expansion_budget,
                               failure_prefix=STARVED)
        expansions += result.expansions
        passes += 1
        stuck.update(result.failed)
    stats: dict[str, Any] = {
        "planning_time_s": round(time.perf_counter() - began, 6),
        "passes": passes,
        "expansions": expansions,
        "first_pass_failures": first_failures,
    }
    found = {problem.agents[i].id: pc for i, pc in result.found.items()}
    failed = {problem.agents[i].id: reason for i, reason in stuck.items()}
    return build_plan(problem, NAME, found, failed, stats)
