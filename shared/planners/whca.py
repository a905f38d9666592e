"""``whca``: Windowed Hierarchical Cooperative A* (Silver, "Cooperative Pathfinding", AIIDE 2005).

The paper's third baseline, "a decentralized, window-based approach".  Robots plan one after
another against a shared reservation table, as in prioritized planning, but each robot looks at
the others' reservations only ``window`` (W) steps ahead:

* **Windowed search.**  At replanning step ``T`` a robot searches space-time (states
  ``(node, heading)`` of the :class:`~chronofleet.shared.search_space.SearchSpace`, plus the step) from where
  it is, honouring every reservation, until step ``T + W``.  A state at or beyond the window's
  end is terminal and is priced ``g + h``, with ``h`` the true single-robot cost-to-go on the
  empty map (:meth:`SearchSpace.cost_to_go`, Silver's "true distance heuristic" that his RRA*
  computes): beyond the window the robot assumes it is alone.  Reaching the goal inside the
  window is terminal too, if the goal stays free until the window's end.  The robot reserves
  what it found and the next robot plans.  Moves are atomic: a move that departs inside the
  window is checked and reserved whole, even the part of a long edge that ends after ``T + W``.
  So that such a move is also checked against robots planned later, a plan ends standing on a
  node that the robot holds a little past the window's end: as many steps as the longest move
  lasts, less one (none on a map of unit lanes without rotation time).
* **Rolling window.**  Every ``replan_every`` (K, default ``W // 2``) steps the robots move:
  each commits its plan up to step ``T + K`` (finishing a move under way, since nobody stops
  half-way down a lane), and then *all* robots plan again from where they will be.  Committed
  prefixes are reserved first, so every robot sees everyone's committed moves.  The planning
  order rotates by one each round, so no robot is always last; robots already parked on their
  goals plan after the others (still in rotated order), so that a robot parked in a one-cell
  aisle steps aside for one that must pass, instead of walling the aisle off until the rotation
  happens to put the other robot first (with 25 robots, up to 25 rounds).
* **Stopping.**  The run ends when every robot's committed trajectory ends on its goal and no
  other robot's trajectory passes that goal later (all parked), or when the step limit
  ``max_steps`` is reached.  The output is the executed trajectory: each robot's committed
  positions up to its final arrival.

Within a window the reservations make the executed moves safe.  Two things are WHCA*'s own
limitations:

* **Boxed in.**  A robot can find no move at all: robots earlier in this round's order
  reserved every way out of its node (typically a robot parked on its goal in a dead end that
  others drive into).  The round is then planned again with that robot earlier in the order
  (``stats['restarts']``).  If no order found that way works, the robots drive on along the
  plans of the last planned round, which are conflict-free with each other and with everything
  committed (``stats['fallback_rounds']``; possible while ``replan_every <= window / 2``, so
  that the old windows reach far enough).  Failing that, the boxed-in robots stand still for the
  window, reserved first, and the others plan around them (``stats['boxed_stays']``).  A robot
  standing still can collide only with a move already committed into its node; that is the one
  case WHCA* executes a move the table forbids (a "forced wait", ``stats['forced_waits']``): the
  audit then shows the collision, and the benchmark counts it.
* **Unfinished robots.**  A robot that has not parked on its goal when the step limit is reached
  (livelock, or a long detour beyond the window's horizon) is a failure, listed as unplanned with
  the reason "did not reach its goal within N steps (WHCA* window W)".  Its executed trajectory
  is left out of the plan.  But an unplanned robot means "stays on its start", and the others'
  trajectories may well pass through that start after it left, which the audit would report as
  collisions that never happened.  So, with ``park_unfinished`` (the default), the run is
  repeated with the unfinished robots parked on their starts from step 0 (the others plan around
  them), until no new robot is left unfinished: the emitted plan then means exactly what the
  audit reads.  ``stats['unfinished']`` lists the robots of the *first* run that did not finish,
  ``stats['reruns']`` how many repeats it took.  With ``park_unfinished=False`` the first run's
  trajectories are emitted as they are, and the unplanned robots' starts may show as conflicts.

``time_limit`` (seconds, optional) is a hard bound: if it passes, every robot is listed unplanned,
like a CBS time-out.
"""

from __future__ import annotations

import heapq
import math
import time
from dataclasses import dataclass, field
from typing import Any

from chronofleet.shared.plan import Plan
from chronofleet.shared.planners.problem import Problem
from chronofleet.shared.planners.results import build_plan
from chronofleet.shared.planners.space_time_search import rebuild_steps
from chronofleet.shared.reservations import ReservationConflict, ReservationTable, TimedPath
from chronofleet.shared.search_space import INF, SearchSpace

NAME = "whca"
DEFAULT_WINDOW = 16
WINDOW_EXPANSION_BUDGET = 200_000


# -- the windowed search ---------------------------------------------------------------------
@dataclass
class WindowPath:
    """What one windowed search found: positions and search states from ``start_step`` on.

    ``positions`` use the :class:`~chronofleet.shared.reservations.TimedPath` encoding; ``states[k]`` is the
    search state at ``positions[k]`` (:data:`chronofleet.shared.planners.space_time_search.ON_EDGE` on a long edge; while a robot stands to
    rotate, the state it had before the move).  ``estimate`` is the windowed objective: cost
    inside the window plus the true distance from where the window ends.
    """

    start_step: int
    positions: list[int]
    states: list[int]
    estimate: float
    reached_goal: bool
    expansions: int


def window_search(
    space: SearchSpace,
    table: ReservationTable,
    robot: str,
    start_state: int,
    start_step: int,
    goal: int,
    window_end: int,
    hold_until: int | None = None,
    expansion_budget: int = WINDOW_EXPANSION_BUDGET,
) -> WindowPath | None:
    """Best windowed plan for ``robot`` from ``start_state`` at ``start_step`` (None if boxed in).

    Honours every reservation in ``table`` for all moves that depart before ``window_end``; what
    lies beyond is priced by the true-distance heuristic only (see the module docstring).

    The plan ends standing on a node that is free until ``hold_until`` (default: the window's
    end), and its positions run to that step.  Holding the end node a little past the window
    (as long as the longest move lasts) lets robots planned later see a long move of this robot
    that ends after the window, and stops this robot from ending its window where a long move of
    an earlier robot will arrive; without it, a robot that has to stand still next round could
    be run into by a move nobody checked.
    """
    hold_until = window_end if hold_until is None else max(hold_until, window_end)
    graph = space.graph
    V, S, L = graph.node_count, space.state_count, table.lane_count
    h = space.cost_to_go(goal).tolist()  # Python floats: numpy scalars are slow in the loop
    if h[start_state] == INF:
        return None
    node_holder, lane_holder, parked = table.node_holder, table.lane_holder, table.parked
    state_node, moves = space.state_node, space.moves
    wait_cost = space.cost_model.wait_cost

    def node_free(n: int, t: int) -> bool:
        holder = node_holder.get(t * V + n)
        if holder is not None and holder != robot:
            return False
        p = parked.get(n)
        return p is None or p[1] == robot or t < p[0]

    def lane_free(lane: int, t: int) -> bool:
        holder = lane_holder.get(t * L + lane)
        return holder is None or holder == robot

    goal_free_from = hold_until + 1  # stopping on the goal at t needs it free for t .. hold_until
    while goal_free_from - 1 >= start_step and node_free(goal, goal_free_from - 1):
        goal_free_from -= 1

    def free_to_hold(n: int, t: int) -> bool:
        return all(node_free(n, x) for x in range(t + 1, hold_until + 1))

    heap = [(h[start_state], 0.0, 0, 0.0, start_state, start_step)]
    start_key = start_step * S + start_state
    best = {start_key: 0.0}
    parent: dict[int, tuple[int, object]] = {start_key: (-1, None)}
    closed: set[int] = set()
    expansions, tie = 0, 0
    while heap:
        f, _, _, g, s, t = heapq.heappop(heap)
        key = t * S + s
        if key in closed:
            continue
        closed.add(key)
        u = state_node[s]
        at_goal = u == goal and t >= goal_free_from
        if at_goal or t >= window_end:
            if not at_goal and not free_to_hold(u, t):
                continue  # the window ends here, but someone arrives here just after it
            positions, states = rebuild_steps(space, parent, key)
            pad = max(0, hold_until - t)
            positions.extend([u] * pad)
            states.extend([s] * pad)
            return WindowPath(start_step, positions, states, f, at_goal, expansions)
        expansions += 1
        if expansions > expansion_budget:
            return None
        t1 = t + 1
        if node_free(u, t1):
            _push(heap, best, parent, closed, t1 * S + s, g + wait_cost, h[s], s, t1, key, None, tie)
            tie += 1
        for m in moves[s]:
            depart = t + m.rotation
            arrive = depart + m.tau
            if h[m.next_state] == INF:
                continue
            if not all(node_free(u, tr) for tr in range(t1, depart + 1)):
                continue
            if not all(lane_free(m.lane, tl) for tl in range(depart, arrive)):
                continue
            if not node_free(m.target, arrive):
                continue
            _push(heap, best, parent, closed, arrive * S + m.next_state, g + m.cost, h[m.next_state],
                  m.next_state, arrive, key, m, tie)
            tie += 1
    return None


def _push(heap: list, best: dict, parent: dict, closed: set, key: int, g: float, h: float,
          state: int, step: int, from_key: int, move: object, tie: int) -> None:
    if key in closed or g >= best.get(key, INF):
        return
    best[key] = g
    parent[key] = (from_key, move)
    heapq.heappush(heap, (g + h, -g, tie, g, state, step))


# -- cost of an executed trajectory ----------------------------------------------------------
def trajectory_cost(space: SearchSpace, start_state: int, positions: list[int]) -> float:
    """The composite cost of driving ``positions`` from step 0 (moves, turns, rotation, waits).

    Replays the trajectory move by move; standing steps before a departure beyond the move's
    rotation time are waits.  The last entry is taken as the final arrival (parking is free).
    """
    graph = space.graph
    V = graph.node_count
    cost, waits = 0.0, 0
    state, i, n = start_state, 0, len(positions)
    while i < n - 1:
        u = positions[i]
        j = i
        while j + 1 < n and positions[j + 1] == u:
            j += 1
        if j == n - 1:
            waits += j - i
            break
        nxt = positions[j + 1]
        edge = nxt - V if nxt >= V else graph.edge_index[(u, nxt)]
        move = next(m for m in space.moves[state] if m.edge == edge)
        waits += (j - i) - move.rotation
        cost += move.cost
        state, i = move.next_state, j + move.tau
    return cost + waits * space.cost_model.wait_cost


# -- the rolling simulation ------------------------------------------------------------------
@dataclass
class _Robot:
    """A robot's committed trajectory (positions from step 0) and its search state at the end."""

    index: int
    id: str
    start: int
    goal: int
    positions: list[int]
    state: int
    plan: "_Planned | None" = None
    """The robot's plan from the last round that planned it (what it is driving)."""
    plan_round: int = -1

    @property
    def end_step(self) -> int:
        return len(self.positions) - 1


@dataclass
class _Run:
    """One simulation: the robots that finished, with their trajectories, and the rest."""

    robots: dict[int, _Robot] = field(default_factory=dict)
    finished: set[int] = field(default_factory=set)
    unfinished: set[int] = field(default_factory=set)
    timed_out: bool = False
    rounds: int = 0
    replan_steps: list[int] = field(default_factory=list)
    restarts: int = 0
    fallbacks: int = 0
    boxed_stays: int = 0
    last_planned_round: int = -1
    forced_waits: list[tuple[str, int]] = field(default_factory=list)
    expansions: int = 0
    last_step: int = 0


@dataclass
class _Settings:
    window: int
    every: int
    max_steps: int
    deadline: float | None
    overhang: int = 0
    """Steps past the window's end a plan's last node is held: the longest move, less one."""


def plan(
    problem: Problem,
    *,
    window: int = DEFAULT_WINDOW,
    replan_every: int | None = None,
    max_steps: int | None = None,
    park_unfinished: bool = True,
    time_limit: float | None = None,
) -> Plan:
    """Run WHCA* on ``problem`` (see the module docstring).

    ``window`` is W, ``replan_every`` is K (default ``W // 2``, at least 1, at most W);
    ``max_steps`` is the step limit (default: three times the longest free route, in steps, plus
    two windows, at least 64).
    """
    if window < 1:
        raise ValueError(f"window must be at least 1 step, got {window}")
    every = max(1, window // 2) if replan_every is None else replan_every
    if not 1 <= every <= window:
        raise ValueError(f"replan_every must be between 1 and the window ({window}), got {every}")
    began = time.perf_counter()
    space = problem.space
    limit = _default_max_steps(problem, space, window) if max_steps is None else max_steps
    longest_move = max((m.rotation + m.tau for moves in space.moves for m in moves), default=1)
    settings = _Settings(window, every, limit, None if time_limit is None else began + time_limit,
                         overhang=longest_move - 1)
    run = _simulate(problem, space, settings, stuck=set())
    first_unfinished = sorted(run.unfinished)
    stuck: set[int] = set()
    reruns = 0
    while park_unfinished and not run.timed_out and run.unfinished - stuck:
        stuck |= run.unfinished
        run = _simulate(problem, space, settings, stuck=stuck)
        reruns += 1
    stats: dict[str, Any] = {
        "window": window,
        "replan_every": every,
        "max_steps": limit,
        "rounds": run.rounds,
        "replan_steps": run.replan_steps,
        "restarts": run.restarts,
        "fallback_rounds": run.fallbacks,
        "boxed_stays": run.boxed_stays,
        "forced_waits": len(run.forced_waits),
        "expansions": run.expansions,
        "unfinished": [problem.agents[i].id for i in first_unfinished],
        "reruns": reruns,
    }
    if run.timed_out:
        stats["planning_time_s"] = round(time.perf_counter() - began, 6)
        reason = f"WHCA* time limit of {time_limit:g} s reached at step {run.last_step}"
        return build_plan(problem, NAME, {}, {a.id: reason for a in problem.agents}, stats)
    found: dict[str, tuple[TimedPath, float]] = {}
    failed: dict[str, str] = {}
    for i, agent in enumerate(problem.agents):
        if i in run.finished:
            positions = _until_final_arrival(run.robots[i].positions)
            start_state = space.heading_state(run.robots[i].start, agent.heading)
            found[agent.id] = (TimedPath(0, positions), trajectory_cost(space, start_state, positions))
        else:
            failed[agent.id] = f"did not reach its goal within {limit} steps (WHCA* window {window})"
    stats["planning_time_s"] = round(time.perf_counter() - began, 6)
    return build_plan(problem, NAME, found, failed, stats)


def _default_max_steps(problem: Problem, space: SearchSpace, window: int) -> int:
    longest = 0
    for agent in problem.agents:
        h = space.cost_to_go(problem.goal_index(agent))[space.heading_state(problem.start_index(agent), agent.heading)]
        if h < INF and space.min_step_cost > 0:
            longest = max(longest, int(math.ceil(h / space.min_step_cost)))
    return max(64, 3 * longest + 2 * window)


def _until_final_arrival(positions: list[int]) -> list[int]:
    """Drop the steps spent parked on the goal after the final arrival."""
    end = len(positions)
    while end > 1 and positions[end - 1] == positions[end - 2]:
        end -= 1
    return positions[:end]


def _simulate(problem: Problem, space: SearchSpace, settings: _Settings, stuck: set[int]) -> _Run:
    """Roll the window from step 0 until everyone is parked or the step limit is reached."""
    run = _Run()
    for i, agent in enumerate(problem.agents):
        if i in stuck:
            continue
        start = problem.start_index(agent)
        run.robots[i] = _Robot(i, agent.id, start, problem.goal_index(agent), [start],
                               space.heading_state(start, agent.heading))
    base_order = list(run.robots)
    step = 0
    while True:
        table = _round_table(problem, space, run.robots, stuck, step)
        run.finished = {i for i, r in run.robots.items() if _parked(table, r)}
        run.last_step = step
        if len(run.finished) == len(run.robots) or step >= settings.max_steps:
            break
        if settings.deadline is not None and time.perf_counter() > settings.deadline:
            run.timed_out = True
            break
        shift = run.rounds % max(1, len(base_order))
        rotated = base_order[shift:] + base_order[:shift]
        order = ([i for i in rotated if i not in run.finished]
                 + [i for i in rotated if i in run.finished])
        until = step + settings.every
        window = (step + settings.window, step + settings.window + settings.overhang)
        plans = _plan_round(problem, space, run, order, stuck, step, window)
        if plans is not None:
            run.last_planned_round = run.rounds
            for i, planned in plans.items():
                run.robots[i].plan, run.robots[i].plan_round = planned, run.rounds
        else:
            plans = _previous_plans(run, until)
            if plans is not None:
                run.fallbacks += 1
            else:
                plans = _plan_with_stays(problem, space, run, order, stuck, step, window)
        for i, planned in plans.items():
            _commit(run.robots[i], planned, until, space.graph.node_count)
        run.replan_steps.append(step)
        run.rounds += 1
        step += settings.every
    run.unfinished = set(run.robots) - run.finished | set(stuck)
    return run


def _round_table(problem: Problem, space: SearchSpace, robots: dict[int, _Robot], stuck: set[int],
                 step: int) -> ReservationTable:
    """A fresh table: stuck robots parked on their starts, everyone's committed prefix from ``step``."""
    table = ReservationTable(space.graph)
    for i in stuck:
        agent = problem.agents[i]
        table.park(agent.id, problem.start_index(agent), 0)
    for r in robots.values():
        _hold(table, r.id, TimedPath(step, r.positions[step:]))
    return table


def _hold(table: ReservationTable, robot: str, path: TimedPath) -> bool:
    """Reserve ``path`` for ``robot`` (not parked: WHCA* reserves windows, not for ever).

    Committed trajectories never conflict, except after a forced wait; then the robot holds
    whatever of its path is still free, and the audit reports the rest.
    """
    try:
        table.reserve(robot, path, park=False)
        return True
    except ReservationConflict:
        V, L = table.graph.node_count, table.lane_count
        for kind, idx, t in table.occupancy(path):
            if kind == "node" and table.node_free(idx, t, robot):
                table.node_holder[t * V + idx] = robot
                table.node_steps.setdefault(idx, {})[t] = robot
            elif kind == "lane" and table.lane_free(idx, t, robot):
                table.lane_holder[t * L + idx] = robot
        return False


def _parked(table: ReservationTable, robot: _Robot) -> bool:
    """True if the robot's committed trajectory ends on its goal and nobody passes there later."""
    return (robot.positions[-1] == robot.goal
            and table.last_step_held_by_others(robot.goal, robot.id) < robot.end_step)


@dataclass
class _Planned:
    """A robot's positions and states from its committed end on, for this round."""

    start_step: int
    positions: list[int]
    states: list[int]


def _plan_round(problem: Problem, space: SearchSpace, run: _Run, order: list[int], stuck: set[int],
                step: int, window: tuple[int, int]) -> dict[int, _Planned] | None:
    """Plan every robot for the window in ``order``; None if some robot stays boxed in.

    A robot that finds no path is boxed in by robots planned before it this round, so the round
    is planned again with it earlier: first, if it was not promoted yet (behind the robots
    promoted before it), else at the very front.  At most one restart per robot.
    """
    promoted: list[int] = []
    for _ in range(len(order) + 1):
        sequence = promoted + [i for i in order if i not in promoted]
        plans, boxed = _plan_sequence(problem, space, run, sequence, stuck, step, window)
        if boxed is None:
            return plans
        run.restarts += 1
        if boxed == sequence[0]:
            return None  # boxed in by committed moves alone: no order can help
        if boxed in promoted:
            promoted.remove(boxed)
            promoted.insert(0, boxed)
        else:
            promoted.append(boxed)
    return None


def _plan_sequence(problem: Problem, space: SearchSpace, run: _Run, sequence: list[int],
                   stuck: set[int], step: int, window: tuple[int, int],
                   stay: frozenset[int] = frozenset()) -> tuple[dict[int, _Planned], int | None]:
    """One planning pass in ``sequence``: the plans, and the first boxed-in robot (if any).

    ``window`` is (window end, step until which a plan's last node is held).  Robots in
    ``stay`` do not plan: they stand still for the window, reserved before anyone else plans,
    so the others go around them.
    """
    window_end, hold_until = window
    table = _round_table(problem, space, run.robots, stuck, step)
    plans: dict[int, _Planned] = {}
    for i in sorted(stay):
        plans[i] = _stay(table, run, run.robots[i], step, hold_until)
    for r in run.robots.values():
        if window_end <= r.end_step < hold_until:  # finishing a long move: it then stands there
            table.release(r.id)
            _hold(table, r.id, TimedPath(step, r.positions[step:] + [r.positions[-1]] * (hold_until - r.end_step)))
    for i in sequence:
        r = run.robots[i]
        if i in stay or r.end_step >= window_end:
            continue  # standing still, or still finishing a committed move beyond this window
        found = window_search(space, table, r.id, r.state, r.end_step, r.goal, window_end, hold_until)
        if found is None:
            return plans, i
        run.expansions += found.expansions
        table.release(r.id)
        _hold(table, r.id, TimedPath(step, r.positions[step:] + found.positions[1:]))
        plans[i] = _Planned(found.start_step, found.positions, found.states)
    return plans, None


def _plan_with_stays(problem: Problem, space: SearchSpace, run: _Run, order: list[int],
                     stuck: set[int], step: int, window: tuple[int, int]) -> dict[int, _Planned]:
    """The last resort: boxed-in robots stand still for the window and the others plan around them."""
    stay: set[int] = set()
    while True:
        plans, boxed = _plan_sequence(problem, space, run, order, stuck, step, window, frozenset(stay))
        if boxed is None:
            run.boxed_stays += len(stay)
            return plans
        stay.add(boxed)


def _previous_plans(run: _Run, until: int) -> dict[int, _Planned] | None:
    """The last planned round's plans, if they take every robot to step ``until``.

    Those plans were conflict-free with each other and with every committed move, so driving
    them on for one more period is safe when a new round cannot be planned (this needs
    ``replan_every <= window / 2``, so that the old windows reach far enough).
    """
    plans: dict[int, _Planned] = {}
    for i, r in run.robots.items():
        if r.end_step >= until:
            continue
        old = r.plan
        if old is None or r.plan_round != run.last_planned_round:
            return None
        if old.start_step + len(old.positions) - 1 < until:
            return None
        plans[i] = old
    return plans


def _stay(table: ReservationTable, run: _Run, robot: _Robot, step: int, hold_until: int) -> _Planned:
    """Hold the robot's node for the whole window, up to ``hold_until`` (after its committed moves).

    Only committed moves of other robots can already hold that node; if one does, this is the
    one place WHCA* executes a move the table forbids (a "forced wait", see the module
    docstring): the robot holds what is free and the audit shows the collision.
    """
    node = robot.positions[-1]
    length = hold_until - robot.end_step + 1
    table.release(robot.id)
    if not _hold(table, robot.id, TimedPath(step, robot.positions[step:] + [node] * (length - 1))):
        run.forced_waits.append((robot.id, robot.end_step))
    return _Planned(robot.end_step, [node] * length, [robot.state] * length)


def _commit(robot: _Robot, planned: _Planned, until: int, V: int) -> None:
    """Append the planned positions up to step ``until``, finishing a move under way.

    ``planned`` starts at or before the robot's committed end (an older plan, when a round falls
    back on the previous plans) and agrees with what is committed.
    """
    combined = robot.positions + planned.positions[robot.end_step - planned.start_step + 1:]
    end = until
    while end + 1 < len(combined) and combined[end] >= V:
        end += 1
    if end <= robot.end_step:
        return
    offset = planned.start_step
    robot.positions = combined[:end + 1]
    robot.state = planned.states[end - offset]
