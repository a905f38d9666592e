"""``reservation-dijkstra``: the paper's method, a central coordinator over one reservation table.

Algorithm 3 of the paper plans the robots one after another; each robot takes the least-cost
timed path that is free in the table (:func:`~chronofleet.shared.planners.space_time_search.plan_robot`) and
reserves it.  The search that finds it is the safe-interval search, compiled
(:mod:`chronofleet.shared.planners.compiled_search`; ``CHRONOFLEET_SEARCH=readable`` runs the readable one,
with the same result).  The paper leaves open what happens when a robot finds no free path; its
"least-conflict fallback" would execute a colliding path.  chronofleet never does.  Instead:

0. **With completion, shortest trips first and dense maps to lacam.**  The paper plans robots in
   input order (kept with ``completion=False``, the paper's tables).  With completion the first
   attempt plans them by their steps to go on the empty map, shortest first
   (:func:`shortest_first`): a robot parked early on its goal then sends fewer later robots
   round it.  Measured on MovingAI warehouse-10-20-10-2-1, one first pass, SOC in steps over the
   BFS lower bound, input order against shortest first: 200 robots, scen 1: 1.21 against 1.02;
   scen 3: 1.17 against 1.04; 400 robots, scen 1: 1.27 against 1.05 (LaCAM3's first solution:
   1.06 and 1.17), with more robots failed (400, scen 1: 8 against 3), which the local repair
   and the retries then plan.  Instances with at least :data:`DENSE_FROM` robots a node (and
   :data:`DENSE_FROM_ROBOTS`) go to lacam at once, without a first pass.  On large grids the
   searches take their cost-to-go from the grid bound rather than an exact table per goal
   (:func:`search_space`: the same least-cost paths, the tables were most of a call there).
1. **The local repair of the few that failed** (with completion, while at most
   :data:`REPAIR_FAILED_SHARE` failed): each failed robot is planned by planning again only the
   robots in its way (:mod:`chronofleet.shared.planners.local_repair`), all or nothing; then
   **retries that change the order.**  If some robots failed, start again with the failed
   robots first (they are usually boxed in by someone who passed their start), up to
   ``max_retries`` times, keeping the best attempt.  A retry re-plans only what changed: the
   other robots keep their paths from the attempt before, in order, for as long as those are
   still free and so still least-cost (:func:`~chronofleet.shared.planners.sequential.plan_in_order`).
2. **Completion** (``completion=True``, the default).  Prioritized planning is incomplete: at high
   density a robot held on its start blocks others, and no order plans them all.  So with
   completion the instance is handed to ``lacam`` (:mod:`chronofleet.shared.planners.lacam`), which plans all
   robots jointly and is complete; its plan is taken if it plans everyone in the time left.
   The hand-over rule: the ordered retries run only while few robots fail (at most
   :data:`RETRY_FAILED_SHARE` of them, at least one) and each retry plans more robots than the
   best before it; a pass that has failed more robots than that gives up on the rest (they would
   cost a whole pass, and lacam plans them anyway).  Measured, one retry rescues the one to three
   robots that fail among 200-400 on the MovingAI warehouse in a fraction of lacam's time, while
   where more fail a retry is nearly a whole pass again (the failed robots go first, so most
   robots after them search again) and converges slower than lacam plans everyone, or not at all.
   lacam is suggested the routes found (LaCAM3's "scatter") when they are at least
   :data:`SUGGEST_ROUTES_FROM` of the robots; for the others lacam runs twice, with shortest
   routes on the empty map and with routes of few crossings (scatter), and the cheaper plan is
   kept (:data:`SCATTER_BUDGET`); it refines its first solution (:data:`COMPLETION_REFINE_SHARE`).  After a failed completion the retries run without
   the rule, in half of the time left.  ``completion=False`` keeps the paper's method alone
   (``bench paper``): retries, then step 3.
3. **Robots that are left stay put, and only the robots they are in the way of plan again**
   (without completion, or when the completion fails).
   The robots that still fail are parked on their starts from step 0.  Every path of the best
   attempt that runs into one of those starts is dropped and that robot alone is planned again
   around the others; anyone who now fails joins the parked robots, until nobody new fails.  The
   result is conflict-free by construction: unplanned robots stand still on reserved nodes.  Only
   the robots in the way are re-planned, so the rest of the best attempt is kept.

Each unplanned robot is reported with the reason its last search gave, and, as the paper's
fallback would have done, how many reservations its free-map optimal path would violate: a
diagnostic for people, never a path to drive.
"""

from __future__ import annotations

import time
from typing import Any

from chronofleet.shared.grid_bound import grid_bound
from chronofleet.shared.plan import Plan
from chronofleet.shared.planners import lacam
from chronofleet.shared.planners.joint_steps import JointSteps
from chronofleet.shared.planners.local_repair import node_neighbours, repair_failed, shortest_route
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
"""With completion, the share of the time limit the first attempt may use before handing over:
at high density a pass of the fleet is slow and would otherwise leave lacam nothing."""
REPAIR_RESERVE = 0.1
"""The most of the time limit kept back from lacam for the retries and the repair, should lacam
fail (half of what lacam leaves goes to the retries, the rest to the repair)."""
RETRY_FAILED_SHARE = 0.03
"""With completion, the ordered retries run only while at most this share of the robots (at least
one) failed, and a pass gives up once more have failed: lacam then plans everyone.  Measured
(MovingAI warehouse-10-20-10-2-1, random scens): where 1-3 of 200-400 robots fail, one retry
plans them all in a fraction of what lacam takes for the whole fleet, and keeps the paper's
costs; where more fail (600 robots: 13; 1,000: 60) the retries converge slower than lacam plans
everyone, or not at all, and the rest of a first pass costs as much as lacam (failed searches
spend their whole expansion budget)."""
SUGGEST_ROUTES_FROM = 0.5
"""lacam is suggested the routes found if they are at least this share of the robots.  Measured
(SOC/LB with the routes -> from scratch; robots with routes): warehouse-10-20-10-2-1, 600 robots,
scen 1: 1.81 -> 2.22 (587 of 600, a whole first pass); scen 2: 1.93 -> 2.36, in fewer
configurations (278 -> 368); 1,000 robots, scen 1: 2.54 -> 3.19 (940 of 1,000).  Where the first
pass gave up early, the routes are those of the first robots, planned around robots that then
never moved: room-32-32-4, 200 robots, scen 1: 2.70 -> 2.51 (83 of 200); scen 2: 2.81 -> 2.71;
random-32-32-20, 400 robots: 3.68 -> 3.32; maze-32-32-2, 200 robots: 2.64 -> 2.65 (40 of 200)."""
DENSE_FROM = 0.1
"""With completion, at this many robots per node of the map or more lacam plans first, without a
first pass: there the paper's method fails more than :data:`RETRY_FAILED_SHARE` of the robots
anyway, and its pass up to the hand-over costs several times what lacam does.  Measured on
MovingAI warehouse-10-20-10-2-1 (5,699 nodes), scen 1, at a load average of 5 on 2 cores, with
the compiled PIBT: 1,000 robots (0.175 a node), the first pass planned 590-623 robots in 7-15 s
before it handed over, lacam then 1.3 s; lacam alone 2.8 s (SOC/LB 3.19 against 2.79 with the
pass's routes).  At 600 robots (0.105 a node), scen 1: the shortest-first pass planned 445
robots in 4-8 s before it handed over, and lacam's plan with its routes had SOC/LB 2.11; lacam
alone with scatter's routes 1.75 in 1.5-3 s (with the input order's 587 routes: 1.8, after
9-16 s).  The small dense maps of issue 11 (room-32-32-4, maze-32-32-2, random-32-32-20 at
0.29-0.49 a node) gave up after a few robots anyway."""
REPAIR_FAILED_SHARE = 0.01
"""The local repair is tried on the first attempt only when at most this share of the robots
failed (at least one).  Measured (warehouse, all or nothing): it planned every robot where one
had failed (200 robots, scen 1: 8 searches; 400 robots, scen 3), not where 4, 8 or 10 of 400 had
(it planned all but one, then undid it all: 1-2 s for nothing before the retries)."""
SCATTER_BUDGET = 1.0
SCATTER_SHARE = 0.1
"""The completion runs lacam twice and keeps the cheaper plan (sum of costs): the robots without
a path found are suggested a shortest route on the empty map, then routes of few crossings
(scatter, :mod:`chronofleet.shared.planners.scatter`), which may take this long, at most this share
of what is left.  Measured before scatter counted swaps (SOC/LB, lacam's plan, shortest routes
-> scatter): warehouse, 600
robots, scen 1: 2.11 -> 1.75; room-32-32-4, 200 robots, scens 1-3: 2.46 -> 2.34, 2.52 -> 2.46,
2.49 -> 2.44; but maze-32-32-2, 200 / 300 robots: 2.38 -> 2.72, 3.90 -> 4.63; random-32-32-20,
400: 3.10 -> 3.29 (corridors, where routes of few crossings are detours)."""
COMPLETION_REFINE = 0.03
COMPLETION_REFINE_SHARE = 1.0
"""lacam's improvement of its first solution (LaCAM*, re-linking to cheaper parents) in the
completion: as long as the first solution took, and at least COMPLETION_REFINE seconds (within
the time limit).  Measured, SOC/LB of the first solution -> after: room-32-32-4, 200 robots, scen
1: 2.61 -> 2.46 in 0.2 s (LaCAM3's first: 2.41); random-32-32-20, 400 robots: 3.10 -> 3.02 in
0.5 s (2.85).  At least 0.1 s before scatter counted swaps; since then, on 11 small instances of
the sweep and the issue (room-32-32-4, random-32-32-10 and -20, maze, empty at 100-400 robots) at
least 0.03 s gave the same SOC on 9 and the calls at 100 robots took 0.12-0.16 s instead of
0.24-0.36 s (LaCAM3: 0.02-0.1 s)."""
DENSE_FROM_ROBOTS = 100
"""... and at least this many robots: a first pass of a few robots costs next to nothing."""
DENSE_REASON = "not searched for: the map is dense, lacam plans first"
TIME_LIMIT_REASON = "time limit reached before this robot was planned"
BOUND_FROM_STATES = 20_000
"""With ``heuristic="auto"`` the searches use the grid bound from this many (node, heading) states
on (the fleet's :data:`~chronofleet.shared.grid_bound.GRID_BOUND_STATES` is twice that: it plans
one robot at a time, where a table is cheap beside the search).  Measured on MovingAI
warehouse-10-20-10-2-1 (23,255 states), scen 1, one call each: 200 robots 1.21 -> 0.67 s (SOC/LB
1.0285 -> 1.0325; LaCAM3's 1.0367), 400 robots 8.95 -> 5.0 s (1.0864 -> 1.0874)."""
HEURISTICS = ("auto", "exact", "grid-bound")
"""Where the searches' cost-to-go comes from (:func:`search_space`)."""
ORDERS = ("shortest-first", "input")
"""The orders of the first attempt: robots with the shortest trips on the empty map first, or the
input order (the paper's Algorithm 3)."""


def plan(
    problem: Problem,
    *,
    max_retries: int = 10,
    expansion_budget: int = DEFAULT_EXPANSION_BUDGET,
    time_limit: float | None = DEFAULT_TIME_LIMIT,
    gap: int = 0,
    completion: bool = True,
    order: str | None = None,
    heuristic: str | None = None,
) -> Plan:
    """Plan every robot of ``problem``; see the module docstring for the recovery rules.

    ``gap=1`` forbids following (see :class:`~chronofleet.shared.reservations.ReservationTable`), which the
    coordinator uses so that plans stay safe when robots run late.  ``time_limit`` (seconds, or
    None) bounds the whole call: robots not planned by then are unplanned.  With completion the
    first attempt stops at half of it (:data:`SEQUENTIAL_SHARE`) and lacam gets what is left.
    ``order`` is the order of the first attempt (:data:`ORDERS`; None: ``"shortest-first"`` with
    completion, the paper's ``"input"`` order without).  ``heuristic`` is where the searches'
    cost-to-go comes from (:data:`HEURISTICS`; None: ``"auto"`` with completion, the paper's
    ``"exact"`` tables without; see :func:`search_space`).
    """
    began = time.perf_counter()
    deadline = None if time_limit is None else began + time_limit
    own_deadline = deadline if time_limit is None or not completion else began + SEQUENTIAL_SHARE * time_limit
    space, used = search_space(problem, heuristic or ("auto" if completion else "exact"))
    plan_robot = default_search()
    n = len(problem.agents)
    rule = order or ("shortest-first" if completion else "input")
    if rule not in ORDERS:
        raise ValueError(f"order must be one of {', '.join(ORDERS)}, got {order!r}")
    few = max(1, int(RETRY_FAILED_SHARE * n)) if completion else None
    dense = completion and n >= max(DENSE_FROM_ROBOTS, DENSE_FROM * space.graph.node_count)
    initial = list(range(n)) if rule == "input" or dense else shortest_first(problem)
    if dense:
        first = Pass(initial, ReservationTable(space.graph, gap=gap), failed={i: DENSE_REASON for i in range(n)},
                     untried=n)
    else:
        first = plan_in_order(problem, space, initial, set(), plan_robot, expansion_budget,
                              gap, deadline=own_deadline, failure_prefix="", give_up_after=few)
    tried = _Attempts(first)
    note = ""
    stats: dict[str, Any] = {"gap": gap, "order": rule, "first_attempt_gave_up_on": first.untried, "dense": dense,
                             "heuristic": used}
    if completion and first.failed and few is not None and len(first.failed) <= few:
        # few robots failed: plan each by moving the robots in its way (local_repair), then, for
        # any left, the ordered retries while each one gains
        repairs: dict[str, int] = {}

        def repair(attempt: Pass) -> None:
            _, counts = repair_failed(problem, attempt, plan_robot, expansion_budget, own_deadline, space=space)
            attempt.repaired = not attempt.failed  # else every change was undone
            for key, value in counts.items():
                repairs[key] = repairs.get(key, 0) + value

        if len(first.failed) <= max(1, int(REPAIR_FAILED_SHARE * n)):
            repair(first)
        if first.failed:
            tried.retry(problem, space, plan_robot, expansion_budget, gap, max_retries, own_deadline,
                        give_up_after=few, while_gaining=True)
            if tried.best.failed and len(tried.best.failed) <= few and not tried.best.untried:
                repair(tried.best)
        stats["local_repair"] = repairs
    if tried.best.failed and completion:
        # hand over: lacam plans every robot, suggested the routes found (see above); keep some
        # time back for more retries and the repair, should lacam fail
        now = time.perf_counter()
        left = None if time_limit is None else max(0.0, began + time_limit - now - min(
            REPAIR_RESERVE * time_limit, 2.0 * (now - began) / tried.count))
        completed, stats["completion"] = _complete(problem, tried.best, left, gap)
        if not completed.unplanned:
            completed.planner = NAME
            completed.stats = {**completed.stats, **stats, **tried.stats(), "expansions": tried.expansions,
                               "completed_by": lacam.NAME, "planning_time_s": round(time.perf_counter() - began, 6)}
            return completed
        note = f"; lacam could not complete the plan either ({completed.stats['outcome']})"
        if deadline is not None:  # what lacam left: half for more retries, half for the repair
            now = time.perf_counter()
            tried.retry(problem, space, plan_robot, expansion_budget, gap, max_retries,
                        now + 0.5 * max(0.0, deadline - now))
        else:
            tried.retry(problem, space, plan_robot, expansion_budget, gap, max_retries, None)
    elif tried.best.failed:
        tried.retry(problem, space, plan_robot, expansion_budget, gap, max_retries, deadline)
    best = tried.best
    expansions = tried.expansions
    stats.update(tried.stats())
    final = best
    repaired = 0
    if best.failed:
        final, repaired, more = _repair(problem, space, best, plan_robot, expansion_budget, gap, deadline)
        expansions += more
        for i in final.failed:
            final.failed[i] += note
    stats.update(expansions=expansions, repaired=repaired)
    for i in final.failed:
        final.failed[i] += _fallback_diagnostic(problem, problem.space, final.table, problem.agents[i])
    stats["planning_time_s"] = round(time.perf_counter() - began, 6)
    if any(reason.startswith(TIME_LIMIT_REASON) for reason in final.failed.values()):
        stats["timed_out"] = True
    found = {problem.agents[i].id: pc for i, pc in final.found.items()}
    failed = {problem.agents[i].id: reason for i, reason in final.failed.items()}
    return build_plan(problem, NAME, found, failed, stats)


def search_space(problem: Problem, heuristic: str) -> tuple[SearchSpace, str]:
    """The search space the robots' searches run in, and which cost-to-go it has.

    ``"exact"``: the exact single-robot cost-to-go, a Dijkstra over every (node, heading) state
    per goal (the paper's tables).  ``"grid-bound"``: the grid bound of
    :mod:`chronofleet.shared.grid_bound` (a breadth-first walk over the nodes plus the turns the
    goal's direction forces; admissible and consistent, so every search still returns a
    least-cost path, only with more expansions).  ``"auto"``: the bound from
    :data:`BOUND_FROM_STATES` states on, where the map is such a grid.  Measured (MovingAI random scens, the first pass of the paper's method with its
    completion): on den520d (137,134 states), 100 robots, the tables were 3.1 of 4.0 s of a
    call (17 ms each, two per robot where its goal frees up late); with the bound 1.2-1.5 s,
    the searches 0.16 -> 0.41 s; Berlin_1_256, 100 robots: 7.7 -> 4.0 s; warehouse-20-40-10-2-1
    (92,915 states), 100 robots: 4.3 -> 2.0 s, at the same SOC (1.0015 -> 1.0014).
    """
    if heuristic not in HEURISTICS:
        raise ValueError(f"heuristic must be one of {', '.join(HEURISTICS)}, got {heuristic!r}")
    space = problem.space
    if heuristic == "exact" or heuristic == "auto" and space.state_count < BOUND_FROM_STATES:
        return space, "exact"
    bound = grid_bound(problem.graph, space)
    if bound is None:
        if heuristic == "grid-bound":
            raise ValueError(f"map {problem.graph.name!r} is not a grid of unit moves in four directions: "
                             "no grid bound (use the exact heuristic)")
        return space, "exact"
    return space.with_lower_bound(bound), "grid-bound"


def shortest_first(problem: Problem) -> list[int]:
    """Robot indices by their steps to go on the empty map, shortest first (ties in input order)."""
    model = JointSteps(problem.space)
    steps = [float(model.steps_to_go(problem.goal_index(a))[problem.start_index(a)]) for a in problem.agents]
    return sorted(range(len(steps)), key=lambda i: steps[i])


def _complete(problem: Problem, best: Pass, left: float | None, gap: int) -> tuple[Plan, dict[str, Any]]:
    """lacam's plan of every robot, the cheaper of two (see :data:`SCATTER_BUDGET`): suggested
    the paths found (if at least :data:`SUGGEST_ROUTES_FROM` of the robots) and, for everyone
    else, a shortest route on the empty map, or routes of few crossings (scatter)."""
    began = time.perf_counter()
    routes, from_pass = _suggested_routes(problem, best)
    model = JointSteps(problem.space)
    neighbours = node_neighbours(problem.space.graph)
    shortest = [route if route is not None else
                shortest_route(model.steps_to_go(problem.goal_index(a)), neighbours, problem.start_index(a),
                               problem.goal_index(a)) or None
                for route, a in zip(routes, problem.agents)]
    tries = []
    plain = lacam.plan(problem, time_limit=left, refine_time=COMPLETION_REFINE, gap=gap, routes=shortest,
                       refine_share=COMPLETION_REFINE_SHARE)
    tries.append(("shortest routes", plain))
    spent = time.perf_counter() - began
    rest = None if left is None else left - spent
    # lacam is complete: a search it exhausted (or a goal it found unreachable) has no solution,
    # whatever routes order its moves, so a second run could only exhaust it again
    proven_unsolvable = plain.stats["outcome"] in ("exhausted", "unreachable")
    if not proven_unsolvable and (rest is None or rest > spent):
        scattered = lacam.plan(problem, time_limit=rest, refine_time=COMPLETION_REFINE, gap=gap, routes=routes,
                               refine_share=COMPLETION_REFINE_SHARE,
                               scatter=min(SCATTER_BUDGET, SCATTER_SHARE * (rest if rest is not None else 60.0)))
        tries.append(("scatter", scattered))
    solved = [(sum(r.cost for r in plan.robots), k, name, plan) for k, (name, plan) in enumerate(tries)
              if not plan.unplanned]
    name, chosen = min(solved)[2:] if solved else tries[-1]
    info: dict[str, Any] = {k: chosen.stats[k] for k in ("outcome", "planning_time_s", "configurations")}
    info.update(chosen_routes=name, routes_from_pass=from_pass,
                tried={n: (round(sum(r.cost for r in p.robots), 6) if not p.unplanned else p.stats["outcome"])
                       for n, p in tries})
    return chosen, info


def _suggested_routes(problem: Problem, best: Pass) -> tuple[list[list[int] | None], int]:
    """Routes for lacam to try first (LaCAM3's "scatter" data): the paths found, if they are at
    least :data:`SUGGEST_ROUTES_FROM` of the robots, else none (lacam then chooses routes of few
    crossings, :mod:`~chronofleet.shared.planners.scatter`, for every robot without one); and how
    many of them are paths found."""
    use_found = bool(best.found) and len(best.found) >= SUGGEST_ROUTES_FROM * len(problem.agents)
    V = problem.space.graph.node_count
    routes: list[list[int] | None] = [[v for v in best.found[i][0].positions if v < V]
                                      if use_found and i in best.found else None
                                      for i in range(len(problem.agents))]
    return routes, len(best.found) if use_found else 0


class _Attempts:
    """Step 1 of the module docstring: the ordered retries after a first attempt, and the best so far."""

    def __init__(self, first: Pass):
        self.best = first
        self.last = first
        self.count = 1
        self.expansions = first.expansions
        self.reused = 0

    def retry(self, problem: Problem, space: SearchSpace, plan_robot: Search, budget: int, gap: int,
              max_retries: int, deadline: float | None, give_up_after: int | None = None,
              while_gaining: bool = False) -> None:
        """Failed robots first, then the others in their order, until nobody fails, ``max_retries``
        retries were made or ``deadline`` passed; the best attempt is kept.  ``while_gaining``
        also stops at the first retry that plans no more robots than the best attempt before it,
        and ``give_up_after`` ends a retry once more robots than that failed in it."""
        order = self.last.order
        while self.last.failed and self.count <= max_retries:
            if deadline is not None and time.perf_counter() > deadline:
                break
            failed = self.last.failed
            order = [i for i in order if i in failed] + [i for i in order if i not in failed]
            attempt = plan_in_order(problem, space, order, set(), plan_robot, budget, gap, deadline=deadline,
                                    failure_prefix="", previous=self.last, give_up_after=give_up_after)
            self.count += 1
            self.expansions += attempt.expansions
            self.reused += attempt.reused
            gained = attempt.better_than(self.best) and len(attempt.found) > len(self.best.found)
            if attempt.better_than(self.best):
                self.best = attempt
            self.last = attempt
            if while_gaining and (not gained or attempt.untried):
                break

    def stats(self) -> dict[str, Any]:
        return {"attempts": self.count, "best_attempt_planned": len(self.best.found),
                "retries_kept_paths": self.reused}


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
