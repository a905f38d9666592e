"""``reservation-dijkstra``: the paper's method, a central coordinator over one reservation table.

Algorithm 3 of the paper plans the robots one after another; each robot takes the least-cost
timed path that is free in the table (:func:`~shared.planners.space_time_search.plan_robot`) and
reserves it.  The paper leaves open what happens when a robot finds no free path; its
"least-conflict fallback" would execute a colliding path.  chronofleet never does.  Instead:

1. **Retries that change the order.**  If some robots failed, start again with the failed
   robots first (they are usually boxed in by someone who passed their start), up to
   ``max_retries`` times, keeping the best attempt.
2. **Robots that are left stay put, and the rest plan around them.**  The robots that still fail
   are parked on their starts from step 0, and every other robot is planned again around them.
   Anyone who now fails joins them, until nobody new fails.  The result is conflict-free by
   construction: unplanned robots stand still on reserved nodes.

Each unplanned robot is reported with the reason its last search gave, and, as the paper's
fallback would have done, how many reservations its free-map optimal path would violate: a
diagnostic for people, never a path to drive.
"""

from __future__ import annotations

import time
from typing import Any

from shared.plan import Plan
from shared.planners.problem import Agent, Problem
from shared.planners.results import build_plan
from shared.planners.safe_interval_search import plan_robot
from shared.planners.sequential import Pass, plan_in_order
from shared.planners.space_time_search import DEFAULT_EXPANSION_BUDGET
from shared.reservations import ReservationTable
from shared.search_space import SearchSpace

NAME = "reservation-dijkstra"


def plan(
    problem: Problem,
    *,
    max_retries: int = 10,
    expansion_budget: int = DEFAULT_EXPANSION_BUDGET,
    time_limit: float | None = None,
    gap: int = 0,
) -> Plan:
    """Plan every robot of ``problem``; see the module docstring for the recovery rules.

    ``gap=1`` forbids following (see :class:`~shared.reservations.ReservationTable`), which the
    coordinator uses so that plans stay safe when robots run late.
    """
    began = time.perf_counter()
    space = problem.space
    order = list(range(len(problem.agents)))
    best: Pass | None = None
    attempts = 0
    expansions = 0
    while True:
        attempts += 1
        attempt = plan_in_order(problem, space, order, set(), plan_robot, expansion_budget, gap)
        expansions += attempt.expansions
        if best is None or attempt.better_than(best):
            best = attempt
        if not attempt.failed or attempts > max_retries:
            break
        if time_limit is not None and time.perf_counter() - began > time_limit:
            break
        failed_first = [i for i in order if i in attempt.failed]
        order = failed_first + [i for i in order if i not in attempt.failed]
    final = best
    if final.failed:
        # keep the robots that cannot be planned on their starts and plan the rest around them
        stuck = set(final.failed)
        while True:
            attempt = plan_in_order(problem, space, final.order, stuck, plan_robot, expansion_budget, gap)
            expansions += attempt.expansions
            attempts += 1
            newly = set(attempt.failed) - stuck
            attempt.failed = {**{i: final.failed.get(i, "") for i in stuck}, **attempt.failed}
            if not newly:
                final = attempt
                break
            stuck |= newly
            final = attempt
        for i in final.failed:
            final.failed[i] += _fallback_diagnostic(problem, space, final.table, problem.agents[i])
    stats: dict[str, Any] = {
        "planning_time_s": round(time.perf_counter() - began, 6),
        "gap": gap,
        "attempts": attempts,
        "expansions": expansions,
    }
    found = {problem.agents[i].id: pc for i, pc in final.found.items()}
    failed = {problem.agents[i].id: reason for i, reason in final.failed.items()}
    return build_plan(problem, NAME, found, failed, stats)


def _fallback_diagnostic(problem: Problem, space: SearchSpace, table: ReservationTable, agent: Agent) -> str:
    """How many reservations the robot's free-map optimal path would break (the paper's fallback)."""
    start, goal = problem.start_index(agent), problem.goal_index(agent)
    h = space.cost_to_go(goal)
    state = space.heading_state(start, agent.heading)
    if h[state] == float("inf"):
        return ""
    node, t, clashes, first = start, 0, 0, None
    for _ in range(space.state_count):
        if node == goal:
            break
        move = min(space.moves[state], key=lambda m: m.cost + h[m.next_state])
        t += move.rotation + move.tau
        node, state = move.target, move.next_state
        holder = table.node_holder_at(node, t)
        if holder is not None and holder != agent.id:
            clashes += 1
            first = first or (holder, space.graph.node_ids[node], t)
    if not clashes:
        return ""
    return (f"; its free-map optimal path would break {clashes} reservation(s), first with robot "
            f"{first[0]} at {first[1]} step {first[2]} (diagnostic only, not executed)")
