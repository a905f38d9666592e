"""The fast single-robot search: the same optimum as the time-expanded search, over safe intervals.

:mod:`chronofleet.shared.planners.space_time_search` is the readable model: one state per (node, heading,
step).  When other robots force a detour, it expands the same state at step after step, once for
every way of waiting somewhere on the way.  This module finds the same least-cost path (tests
check it against the model) while collapsing those steps, after Phillips & Likhachev's SIPP
("Safe Interval Path Planning", ICRA 2011):

* A node's **safe intervals** are the maximal runs of steps at which no other robot holds it (a
  parked robot blocks it from its arrival on).  While inside one, a robot can wait as long as it
  likes, so a search state is (node, heading, safe interval), reached at some step ``t``.
* A **move** along edge e from state (u, h, [a, b]) reached at ``t`` tries every safe interval of
  the target: it departs at the earliest step ``d >= t + rotation`` (``d <= b``) such that e's lane
  is free for the ``tau`` steps ``d .. d+tau-1`` and the arrival ``d + tau`` falls in that interval.
  Departing later than the earliest such step only adds waiting cost, so one successor per target
  interval suffices.
* **Dominance.**  The cost of a path is its moves plus ``w_wait`` per step of waiting.  Arrival
  (t0, g0) at a (state, interval) makes a later arrival (t, g) useless when
  ``g0 + w_wait * (t - t0) <= g``: wait from t0 to t and do the same.  Arrivals that are not
  dominated are all kept (an earlier, pricier arrival may catch a gap a later one misses).
* The **goal** test is "on the goal node, in its last safe interval" (no end: the robot can
  park), which is exactly the time-expanded rule "nobody holds the goal after this step".

Ordering, heuristic, horizon and budget are those of the time-expanded search.

One option only this search has, for the coordinator: ``dwell`` steps of standing still before
every move, so a robot that is known to drive slower than one edge per step is *planned at its
pace* and the others are planned around where it will really be.  Those steps are part of its
pace, not waiting, so they cost nothing; dominance still holds (an earlier arrival can always
stand still until a later one's departure), the horizon grows with the pace, and the lower bound
for a goal that frees up late prices a step at what it costs at that pace
(:func:`least_step_cost_at_pace`), or the bound would pass over paths that fill the time with
free dwell steps and extra moves instead of paid waits.
"""

from __future__ import annotations

import heapq
import os
from bisect import bisect_left

from chronofleet.shared.planners.problem import ProblemError
from chronofleet.shared.planners.space_time_search import DEFAULT_EXPANSION_BUDGET, SearchResult, prepare
from chronofleet.shared.reservations import ReservationTable, TimedPath
from chronofleet.shared.search_space import INF, SearchSpace

FOREVER = 1 << 60
"""End step of a safe interval that never closes."""

SEARCH_ENV = "CHRONOFLEET_SEARCH"
"""Environment variable that picks the planners' safe-interval search: ``compiled`` or ``readable``."""


class SearchChoiceError(ProblemError):
    """``CHRONOFLEET_SEARCH`` names no search (a ProblemError, so the CLI reports it in one line)."""


def default_search():
    """The safe-interval search the planners use: this one compiled
    (:mod:`chronofleet.shared.planners.compiled_search`), unless ``CHRONOFLEET_SEARCH=readable`` asks for
    this readable one.  Both return the same paths; the compiled one is imported only here, so
    that numba is loaded only by code that plans.
    """
    choice = os.environ.get(SEARCH_ENV, "compiled").strip().lower()
    if choice == "readable":
        return plan_robot
    if choice in ("", "compiled"):
        from chronofleet.shared.planners import compiled_search

        return compiled_search.plan_robot
    raise SearchChoiceError(f"{SEARCH_ENV} must be 'compiled' or 'readable', got {choice!r}")


def warm_up() -> float:
    """Run the default search once on a map of two nodes; the seconds it took.

    The compiled search is compiled on its first call (seconds), or loaded from numba's on-disk
    cache (a fraction of a second).  A coordinator does that before it serves, so that its first
    plan does not hold up every message behind a compiler.
    """
    import time

    from chronofleet.shared.costs import CostModel
    from chronofleet.shared.graph import grid_from_passable

    compiled = grid_from_passable([[True, True]], name="warm-up").compile()
    began = time.perf_counter()
    table = ReservationTable(compiled)
    found = default_search()(compiled.search_space(CostModel()), table, "warm-up", 0, 1)
    if found.path is not None:  # and the table's compiled index: reserving and releasing a path
        table.reserve("warm-up", found.path)
        table.release("warm-up")
    return time.perf_counter() - began


class SafeIntervals:
    """Safe intervals of every node for one robot, computed when first asked for."""

    def __init__(self, table: ReservationTable, robot: str):
        self.table = table
        self.robot = robot
        self.cache: dict[int, tuple[list[int], list[int]]] = {}

    def of(self, node: int) -> tuple[list[int], list[int]]:
        """``(starts, ends)`` of the node's safe intervals, sorted; ends are inclusive."""
        found = self.cache.get(node)
        if found is not None:
            return found
        robot, gap = self.robot, self.table.gap
        steps = self.table.node_steps.get(node)
        blocked = sorted(t for t, r in steps.items() if r != robot) if steps else []
        park = self.table.parked.get(node)
        park_from = park[0] - gap if park is not None and park[1] != robot else FOREVER
        starts, ends = [], []
        lo = 0
        for t in blocked:
            if t - gap >= park_from:
                break
            if t - gap > lo:
                starts.append(lo)
                ends.append(t - gap - 1)
            lo = max(lo, t + gap + 1)
        if park_from > lo:
            starts.append(lo)
            ends.append(park_from - 1 if park_from < FOREVER else FOREVER)
        found = self.cache[node] = (starts, ends)
        return found

    def index_at(self, node: int, step: int) -> int | None:
        """Which safe interval of ``node`` contains ``step`` (None if the node is held then)."""
        starts, ends = self.of(node)
        i = bisect_left(ends, step)
        if i < len(starts) and starts[i] <= step:
            return i
        return None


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
    dwell: int = 0,
) -> SearchResult:
    """Least-cost timed path for ``robot``; same contract as ``space_time_search.plan_robot``.

    With ``dwell > 0`` the robot stands at least ``dwell`` steps on every node before it moves on
    (see the module doc); ``dwell=0`` is the plain search.
    """
    if dwell < 0:
        raise ValueError(f"dwell must be >= 0 steps, got {dwell}")
    setup = prepare(space, table, robot, start, goal, start_step, start_heading, horizon, park_at_goal)
    if isinstance(setup, SearchResult):
        return setup
    start_state, h_goal = setup.start_state, setup.h_goal
    if dwell and horizon is None:  # the default horizon's route length, at this robot's pace
        base = max(table.last_step, start_step)
        horizon = base + (1 + dwell) * (setup.horizon - base)
    else:
        horizon = setup.horizon
    node_ids = space.graph.node_ids
    intervals = SafeIntervals(table, robot)
    interval_cache = intervals.cache
    start_iv = intervals.index_at(start, start_step)
    assert start_iv is not None  # prepare() checked that the start is free at start_step

    lane_holder, L, gap = table.lane_holder, table.lane_count, table.gap
    state_node, moves = space.state_node, space.moves
    wait_cost = space.cost_model.wait_cost
    step_cost = least_step_cost_at_pace(space, dwell)

    def bound(state: int, t: int) -> float:
        return setup.bound(state, t, step_cost)

    def first_free_departure(lane: int, depart: int, latest: int, tau: int) -> int | None:
        """Earliest d in [depart, latest] with the lane free for steps d .. d+tau-1."""
        d = depart
        while d <= latest:
            for x in range(d + tau - 1 + gap, d - 1 - gap, -1):
                holder = lane_holder.get(x * L + lane)
                if holder is not None and holder != robot:
                    d = x + 1 + gap
                    break
            else:
                return d
        return None

    # search entries: id -> (state, step, parent id, move, departure step)
    entries: list[tuple[int, int, int, object, int]] = [(start_state, start_step, -1, None, start_step)]
    heap = [(bound(start_state, start_step), 0.0, 0, 0.0)]
    iv_of = [start_iv]
    closed: dict[tuple[int, int], list[tuple[int, float]]] = {}
    expansions = 0
    while heap:
        _, _, eid, g = heapq.heappop(heap)
        s, t, _, _, _ = entries[eid]
        iv = iv_of[eid]
        seen = closed.get((s, iv))
        if seen is None:
            closed[(s, iv)] = [(t, g)]
        elif _dominated(seen, t, g, wait_cost):
            continue
        else:
            seen.append((t, g))
        u = state_node[s]
        u_end = (interval_cache.get(u) or intervals.of(u))[1][iv]
        if u == goal and (u_end == FOREVER or not park_at_goal):
            return SearchResult(_rebuild(entries, eid, space), g, "", expansions)
        expansions += 1
        if expansions > expansion_budget:
            return SearchResult(None, INF, f"search budget of {expansion_budget} expansions exhausted "
                                f"before reaching {node_ids[goal]} (horizon step {horizon})", expansions)
        for m in moves[s]:
            ns = m.next_state
            if h_goal[ns] == INF:
                continue
            earliest = t + m.rotation + dwell
            latest_depart = min(u_end, horizon - m.tau)
            if earliest > latest_depart:
                continue
            tau = m.tau
            v_starts, v_ends = interval_cache.get(m.target) or intervals.of(m.target)
            j = bisect_left(v_ends, earliest + tau)
            while j < len(v_starts) and v_starts[j] <= latest_depart + tau:
                lo = max(earliest, v_starts[j] - tau)
                hi = min(latest_depart, v_ends[j] - tau)
                if lo > hi:
                    d = None
                elif tau == 1 and gap == 0:  # the common case, inlined: first step in lo..hi with the lane free
                    d = lo
                    while d <= hi:
                        holder = lane_holder.get(d * L + m.lane)
                        if holder is None or holder == robot:
                            break
                        d += 1
                    else:
                        d = None
                else:
                    d = first_free_departure(m.lane, lo, hi, tau)
                if d is not None:
                    arrive = d + tau
                    ng = g + m.cost + wait_cost * (d - earliest)
                    done = closed.get((ns, j))
                    if done is None or not _dominated(done, arrive, ng, wait_cost):
                        entries.append((ns, arrive, eid, m, d))
                        iv_of.append(j)
                        heapq.heappush(heap, (ng + bound(ns, arrive), -ng, len(entries) - 1, ng))
                j += 1
    return SearchResult(None, INF, f"no conflict-free path to {node_ids[goal]} within the horizon "
                        f"(step {horizon}); every way is held by other robots", expansions)


def least_step_cost_at_pace(space: SearchSpace, dwell: int) -> float:
    """The least a step can cost on average for a robot that stands ``dwell`` free steps per move.

    The bound "the goal is held for k more steps, so at least k steps still have to be paid for"
    (:meth:`space_time_search.SearchSetup.bound`) prices every step at ``space.min_step_cost``.
    A paced robot's ``dwell`` steps cost nothing, so at that price the bound overestimates and
    the search can return a dearer path: it never looks at the one that fills the time with free
    dwell steps and extra moves instead of paid waiting.  Each move of ``rotation + tau >= 1``
    steps pays at least ``min_step_cost`` for each of them (plus its excess, which
    :meth:`SearchSpace.excess_to_go` counts) and brings ``dwell`` free ones, so spreading its
    price over ``rotation + tau + dwell`` steps gives at least ``min_step_cost / (1 + dwell)`` per
    step; a paid wait costs no less.
    """
    return space.min_step_cost / (1 + dwell)


def _dominated(arrivals: list[tuple[int, float]], t: int, g: float, wait_cost: float) -> bool:
    """True if some earlier-or-equal arrival, plus waiting until ``t``, costs no more than ``g``."""
    for t0, g0 in arrivals:
        if t0 <= t and g0 + wait_cost * (t - t0) <= g + 1e-12:
            return True
    return False


def _rebuild(entries: list, eid: int, space: SearchSpace) -> TimedPath:
    """Positions per step from the chain of search entries ending at ``eid``."""
    V = space.graph.node_count
    chain = []
    while eid != -1:
        chain.append(entries[eid])
        eid = entries[eid][2]
    chain.reverse()
    first_state, first_step = chain[0][0], chain[0][1]
    positions = [space.state_node[first_state]]
    t = first_step
    for _, arrive, _, move, depart in chain[1:]:
        here = positions[-1]
        positions.extend([here] * (depart - t))
        positions.extend([V + move.edge] * (move.tau - 1))
        positions.append(move.target)
        t = arrive
    return TimedPath(first_step, positions)
