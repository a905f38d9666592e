"""``reservation-dijkstra``: the paper's method, a central coordinator over one reservation table.

Algorithm 3 of the paper plans the robots one after another; each robot takes the least-cost
timed path that is free in the table (:func:`~chronofleet.shared.planners.space_time_search.plan_robot`) and
reserves it.  The search that finds it is the safe-interval search, compiled
(:mod:`chronofleet.shared.planners.compiled_search`; ``CHRONOFLEET_SEARCH=readable`` runs the readable one,
with the same result).  The paper leaves open what happens when a robot finds no free path; its
"least-conflict fallback" would execute a colliding path.  chronofleet never does.  Instead:

1. **Retries that change the order.**  If some robots failed, start again with the failed
   robots first (they are usually boxed in by someone who passed their start), up to
   ``max_retries`` times, keeping the best attempt.  A retry re-plans only what changed: the
   other robots keep their paths from the attempt before, in order, for as long as those are
   still free and so still least-cost (:func:`~chronofleet.shared.planners.sequential.plan_in_order`).  With completion, the retries stop as soon as
   one plans no more robots than the best attempt before it: at densities where robots remain,
   further retries measured noisy (room-32-32-4 with 150 robots: 136, 142, 138, 148, 148, 145,
   149, ... robots in 7 s), while lacam plans them all in 0.1 s.
2. **Robots that are left stay put, and only the robots they are in the way of plan again**
   (without completion, or when the completion fails).
   The robots that still fail are parked on their starts from step 0.  Every path of the best
   attempt that runs into one of those starts is dropped and that robot alone is planned again
   around the others; anyone who now fails joins the parked robots, until nobody new fails.  The
   result is conflict-free by construction: unplanned robots stand still on reserved nodes.  Only
   the robots in the way are re-planned, so the rest of the best attempt is kept.
3. **Completion** (``completion=True``, the default).  Prioritized planning is incomplete: at high
   density a robot held on its start blocks others, and no order plans them all.  If robots are
   still unplanned, the whole instance goes to ``lacam`` (:mod:`chronofleet.shared.planners.lacam`), which
   plans all robots jointly and is complete; its plan is taken if it plans everyone in the time
   left.  ``completion=False`` keeps the paper's method alone (``bench paper``).

Each unplanned robot is reported with the reason its last search gave, and, as the paper's
fallback would have done, how many reservations its free-map optimal path would violate: a
diagnostic for people, never a path to drive.
"""

from __future__ import annotations

import time
from typing import Any

from chronofleet.shared.plan import Plan
from chronofleet.shared.planners import lacam
from chronofleet.shared.planners.problem import Agent, Problem
from chronofleet.shared.planners.results import build_plan
from chronofleet.shared.planners.safe_interval_search import default_search
from chronofleet.shared.planners.sequential import Pass, Search, plan_in_order
from chronofleet.shared.planners.space_time_search import DEFAULT_EXPANSION_BUDGET
from chronofleet.shared.reservations import ReservationConflict, ReservationTable
from chronofleet.shared.search_space import SearchSpace

NAME = "reservation-dijkstra"

DEFAULT_TIME_LIMIT = 60.0
SEQUENTIAL_SHARE = 0.5
REPAIR_RESERVE = 0.25
"""The most of the time limit kept back from lacam for the repair, should lacam fail."""
"""With completion, the share of the time limit the paper's method may use before handing over:
at high density its retries would otherwise use it all and leave lacam nothing."""
TIME_LIMIT_REASON = "time limit reached before this robot was planned"


def plan(
    problem: Problem,
    *,
    max_retries: int = 10,
    expansion_budget: int = DEFAULT_EXPANSION_BUDGET,
    time_limit: float | None = DEFAULT_TIME_LIMIT,
    gap: int = 0,
    completion: bool = True,
) -> Plan:
    """Plan every robot of ``problem``; see the module docstring for the recovery rules.

    ``gap=1`` forbids following (see :class:`~chronofleet.shared.reservations.ReservationTable`), which the
    coordinator uses so that plans stay safe when robots run late.  ``time_limit`` (seconds, or
    None) bounds the whole call: robots not planned by then are unplanned.  With completion the
    paper's method stops at half of it (:data:`SEQUENTIAL_SHARE`) and lacam gets what is left.
    """
    began = time.perf_counter()
    deadline = None if time_limit is None else began + time_limit
    own_deadline = deadline if time_limit is None or not completion else began + SEQUENTIAL_SHARE * time_limit
    space = problem.space
    plan_robot = default_search()
    order = list(range(len(problem.agents)))
    best: Pass | None = None
    attempt: Pass | None = None
    attempts = 0
    expansions = reused = 0
    while True:
        attempts += 1
        attempt = plan_in_order(problem, space, order, set(), plan_robot, expansion_budget, gap,
                                deadline=own_deadline, failure_prefix="", previous=attempt)
        expansions += attempt.expansions
        reused += attempt.reused
        improved = best is None or len(attempt.found) > len(best.found)
        if best is None or attempt.better_than(best):
            best = attempt
        if not attempt.failed or attempts > max_retries:
            break
        if completion and not improved:
            break  # the retries have stopped paying: lacam will do better than more of them
        if own_deadline is not None and time.perf_counter() > own_deadline:
            break
        failed_first = [i for i in order if i in attempt.failed]
        order = failed_first + [i for i in order if i not in attempt.failed]
    best_count = len(best.found)
    stats: dict[str, Any] = {"gap": gap, "attempts": attempts, "best_attempt_planned": best_count,
                             "retries_kept_paths": reused}
    note = ""
    if best.failed and completion:
        # lacam first: if it plans everyone the repair is not needed; keep some time for it
        now = time.perf_counter()
        left = None if time_limit is None else max(0.0, began + time_limit - now - min(
            REPAIR_RESERVE * time_limit, 2.0 * (now - began) / attempts))
        completed = lacam.plan(problem, time_limit=left, refine_time=0, gap=gap)
        stats["completion"] = {k: completed.stats[k] for k in ("outcome", "planning_time_s", "configurations")}
        if not completed.unplanned:
            completed.planner = NAME
            completed.stats = {**completed.stats, **stats, "expansions": expansions, "completed_by": lacam.NAME,
                               "planning_time_s": round(time.perf_counter() - began, 6)}
            return completed
        note = f"; lacam could not complete the plan either ({completed.stats['outcome']})"
    final = best
    repaired = 0
    if best.failed:
        final, repaired, more = _repair(problem, space, best, plan_robot, expansion_budget, gap, deadline)
        expansions += more
        for i in final.failed:
            final.failed[i] += note
    stats.update(expansions=expansions, repaired=repaired)
    for i in final.failed:
        final.failed[i] += _fallback_diagnostic(problem, space, final.table, problem.agents[i])
    stats["planning_time_s"] = round(time.perf_counter() - began, 6)
    if any(reason.startswith(TIME_LIMIT_REASON) for reason in final.failed.values()):
        stats["timed_out"] = True
    found = {problem.agents[i].id: pc for i, pc in final.found.items()}
    failed = {problem.agents[i].id: reason for i, reason in final.failed.items()}
    return build_plan(problem, NAME, found, failed, stats)


def _repair(problem: Problem, space: SearchSpace, best: Pass, plan_robot: Search, budget: int, gap: int,
            deadline: float | None) -> tuple[Pass, int, int]:
    """Step 2 of the module docstring: park the failed robots, re-plan only those in their way.

    Returns the emittable pass, how many robots were re-planned, and the expansions spent.
    """
    found = dict(best.found)
    failed = dict(best.failed)
    replanned = expansions = 0
    while True:
        table = ReservationTable(space.graph, gap=gap)
        for i in failed:
            table.park(problem.agents[i].id, problem.start_index(problem.agents[i]), 0)
        in_the_way = []
        for i in best.order:
            if i in found:
                try:
                    table.reserve(problem.agents[i].id, found[i][0])
                except ReservationConflict:
                    in_the_way.append(i)
                    del found[i]
        newly: dict[int, str] = {}
        for i in in_the_way:
            agent = problem.agents[i]
            if deadline is not None and time.perf_counter() > deadline:
                newly[i] = TIME_LIMIT_REASON
                continue
            result = plan_robot(space, table, agent.id, problem.start_index(agent), problem.goal_index(agent),
                                start_heading=agent.heading, expansion_budget=budget)
            expansions += result.expansions
            replanned += 1
            if result.path is not None:
                table.reserve(agent.id, result.path)
                found[i] = (result.path, result.cost)
            else:
                newly[i] = "blocked by robots that could not be planned and stay on their starts: " + result.reason
        if not newly:
            final = Pass(best.order, table, found, failed)
            return final, replanned, expansions
        for i in newly:
            found.pop(i, None)
        failed.update(newly)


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
    if not clashes or first is None:
        return ""
    return (f"; its free-map optimal path would break {clashes} reservation(s), first with robot "
            f"{first[0]} at {first[1]} step {first[2]} (diagnostic only, not executed)")
