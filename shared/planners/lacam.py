"""``lacam``: LaCAM*, a complete search over configurations with PIBT as its generator.

Okumura, "LaCAM: Search-Based Algorithm for Quick Multi-Agent Pathfinding" (AAAI 2023) and
"Improving LaCAM for Scalable Eventually Optimal Multi-Agent Pathfinding" (IJCAI 2023).

Prioritized planners route robots one at a time and can box a robot in for good; this planner
searches the joint moves of all robots at once, step by step, so it finds a plan wherever one
exists.  A node of the search is a *configuration*: every robot's situation at one step
(:mod:`chronofleet.shared.planners.joint_steps`).  Its successors are found lazily:

* **Lazy constraints.**  Each configuration keeps a queue of *constraints*, partial choices
  "robot i takes step s, robot j takes step s', ..." for the first robots in its priority order,
  grown one robot deeper (every option of that robot) each time one is taken from the queue.
* **PIBT as the generator.**  The constraint taken from the queue is handed to PIBT
  (:mod:`chronofleet.shared.planners.pibt`), which places every other robot; if the result is new, it is
  the next configuration searched (depth first).  So the first successor tried is plain PIBT's
  step, which is usually good, and only where PIBT gets stuck does the search widen.
* **Completeness.**  Once a configuration's queue reaches constraints that fix every robot, it
  has produced every valid successor, so when nothing is left to search every reachable
  configuration has been tried: "no solution" then means none exists.  Otherwise the planner
  stops at its time limit and says so.
* **LaCAM*: anytime refinement.**  After the first solution the search goes on until the time
  limit (or ``refine_time``): configurations reached again are re-linked to the cheaper parent
  and the saving is passed on to everything after them; configurations whose cost plus the
  cost-to-go cannot beat the best solution are dropped.  If the search space is exhausted, the
  solution is optimal for the search's objective (below).

**The cost model.**  Steps are priced as in :mod:`chronofleet.shared.planners.joint_steps`: every move
``wd * d + wp * P(turn)`` with the robot's heading, every stand ``w_wait``, except that a robot
standing on its goal costs nothing to the search (LaCAM*'s "sum of loss"; the costs in the plan
are recomputed exactly from the paths, where waiting on the goal before leaving it again is
paid).  The bound on what is still to pay is the robots' steps to go times the cheapest step
(admissible; with ``order="cost"``, the sum of their heading-aware costs-to-go, which costs a
Dijkstra over every (node, heading) state per robot).

**What does not fit LaCAM cleanly, and how it is handled.**

* *Headings.*  LaCAM's configurations are positions.  When turning is instant
  (``rotation_steps = 0``) a robot's heading changes prices but never what it may do, so
  configurations are compared by positions only (as in LaCAM; many fewer nodes), and the
  heading a configuration carries is the one of the first path that reached it.  A cheaper
  parent found later re-prices its successors with that stored heading, so LaCAM*'s costs are
  then approximate (never the plan's validity: any path of valid steps is valid).  With
  rotation time, headings and standing steps are part of the configuration and costs are exact.
* *Long edges.*  A robot inside a lane cannot stop, so a configuration could have no valid
  successor (the robot arrives at a node nobody can clear in time), and LaCAM would have to try
  every combination of the others' moves to find that out.  So a robot on a long lane claims the
  node at its end from the step after it sets off (:mod:`chronofleet.shared.planners.joint_steps`): "all
  stand, those in lanes go on" is then always a valid step.  This is stricter than the
  reservation rules, so on maps with long edges "no solution" means none in which robots keep
  the ends of their lanes free; on maps without them (grids) it is exact.
* *gap=1.*  Searching with the no-following rule directly is weak: a queue in a corridor moves
  one robot a step, and two robots meeting head-on cannot back off together (the swap rule pulls
  one behind the other, which is following).  On warehouse-10-20-10-2-1 such a search found no
  plan for 200 robots in 60 s.  So the search uses the ``gap=0`` rules without closed rings of
  robots following each other, and the plan found is stretched in time so that nobody follows
  (:mod:`chronofleet.shared.planners.retiming`: same routes, same order on every node and lane, moves
  delayed).  Every ``gap=1`` plan is such a plan already, so nothing is lost: "no solution"
  still means none exists (with the lane-end claims above).
"""

from __future__ import annotations

import math
import random
import time
from collections import deque
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from chronofleet.shared.plan import Plan
from chronofleet.shared.planners.joint_steps import JointSteps, Step
from chronofleet.shared.planners.pibt import PIBT, RobotGuide, TieBreaker
from chronofleet.shared.planners.problem import Problem
from chronofleet.shared.planners.results import build_plan
from chronofleet.shared.planners.retiming import retime
from chronofleet.shared.reservations import ReservationConflict, ReservationTable, TimedPath
from chronofleet.shared.search_space import INF

if TYPE_CHECKING:
    from chronofleet.shared.planners.compiled_pibt import CompiledPIBT

NAME = "lacam"

DEFAULT_TIME_LIMIT = 60.0
DEFAULT_REFINE_TIME = 1.0
"""Seconds of LaCAM* improvement after the first solution by default (None: until the time limit)."""
RESTART_PROBABILITY = 0.1
"""How often reaching a known configuration sends the search back to the start instead (as in
LaCAM3): it keeps the depth-first search from spending all its time around one dead end."""
RANDOM_PICK_PROBABILITY = 0.01
"""While refining, how often a random configuration of the open list is searched next (LaCAM3)."""


class Constraint:
    """A node of a configuration's constraint tree: robot ``robot`` takes ``step``, after ``parent``'s."""

    __slots__ = ("parent", "robot", "step", "option", "depth")

    def __init__(self, parent: "Constraint | None", robot: int, step: Step | None, depth: int, option: int = -1):
        self.parent = parent
        self.robot = robot
        self.step = step
        self.option = option
        """The index of ``step`` among the robot's options (what the compiled PIBT takes)."""
        self.depth = depth

    def _chain(self) -> Iterator["Constraint"]:
        """This constraint and its ancestors that fix a step, newest first (the root fixes none)."""
        node: Constraint | None = self
        while node is not None and node.step is not None:
            yield node
            node = node.parent

    def fixed(self) -> list[tuple[int, Step]]:
        return [(node.robot, cast(Step, node.step)) for node in self._chain()]

    def fixed_options(self) -> list[tuple[int, int]]:
        """:meth:`fixed` as (robot, option index) pairs."""
        return [(node.robot, node.option) for node in self._chain()]


class Configuration:
    """A node of the high-level search: every robot's situation at one step, and what it led to."""

    __slots__ = ("codes", "positions", "parent", "successors", "g", "h", "priorities", "order", "tree", "done")

    def __init__(self, codes: Any, positions: Any, parent: "Configuration | None",
                 g: float, h: float, priorities: Any, order: Any):
        """``codes``, ``positions``, ``priorities`` and ``order`` are lists, or numpy arrays when
        the compiled PIBT runs (:attr:`LaCAM.compiled`)."""
        self.codes = codes
        self.positions = positions
        self.parent = parent
        self.successors: dict[Configuration, None] = {}
        """Configurations one joint step away (moves need not be reversible: lanes, one-way edges),
        in the order they were found: a set would be walked in the order of memory addresses,
        and LaCAM*'s re-linking, which keeps the first of equally cheap parents, would make a
        seeded search come out differently from run to run."""
        self.g = g
        self.h = h
        self.priorities = priorities
        self.order = order
        self.tree: deque[Constraint] = deque([Constraint(None, -1, None, 0)])
        self.done = False
        """Every robot on its goal."""

    @property
    def f(self) -> float:
        return self.g + self.h


def plan(
    problem: Problem,
    *,
    time_limit: float | None = DEFAULT_TIME_LIMIT,
    refine_time: float | None = DEFAULT_REFINE_TIME,
    gap: int = 0,
    seed: int = 0,
    swap: bool = True,
    order: str = "steps",
    routes: list[list[int] | None] | None = None,
    refine_share: float = 0.0,
    scatter: float = 0.0,
) -> Plan:
    """Plan every robot of ``problem`` together (see the module docstring).

    ``time_limit`` bounds the whole call (seconds; None: no limit, only for instances known to
    be small); ``refine_time`` bounds the improvement after the first solution (None: until
    the time limit, as LaCAM* does; 0: return the first solution).  ``gap=1`` forbids following.
    ``order`` is how PIBT ranks a robot's options (:data:`chronofleet.shared.planners.pibt.ORDERS`).
    ``refine_share`` makes the improvement last at least that many times as long as the first
    solution took (``refine_time`` then is the least it lasts; both within ``time_limit``): a
    budget that scales with the instance, as ``reservation-dijkstra``'s completion uses it.
    ``scatter`` (seconds, 0: none) first chooses every robot without a suggested route one that
    crosses as few others as possible (:mod:`chronofleet.shared.planners.scatter`, LaCAM3's
    "space utilization optimization"), within that time.
    ``routes`` suggests each robot a route (node indices, or None): from a node of its route, the
    move to the route's next node is tried first (LaCAM3's "scatter"; the search stays complete).
    """
    began = time.perf_counter()
    search = LaCAM(problem, gap=gap, seed=seed, swap=swap, order=order, routes=routes, scatter=scatter)
    outcome = search.run(began, time_limit, refine_time, refine_share)
    stats: dict[str, Any] = {
        "planning_time_s": round(time.perf_counter() - began, 6),
        "gap": gap,
        "configurations": len(search.explored),
        "iterations": search.iterations,
        "first_solution_s": None if search.first_solution_s is None else round(search.first_solution_s, 6),
        "outcome": outcome,
    }
    if search.scatter_stats:
        stats["scatter"] = search.scatter_stats
    if outcome == "timed out":
        stats["timed_out"] = True
    if search.goal is None:
        reason = search.failure_reason(outcome, time_limit)
        failed = {a.id: search.robot_reasons.get(i, reason) for i, a in enumerate(problem.agents)}
        return build_plan(problem, NAME, {}, failed, stats)
    found = search.paths()
    stats["search_cost"] = round(search.goal.g, 9)
    return build_plan(problem, NAME, {problem.agents[i].id: pc for i, pc in enumerate(found)}, {}, stats)


def make_pibt(model: JointSteps, guides: list[RobotGuide], swap: bool) -> "PIBT | CompiledPIBT":
    """The compiled PIBT where it covers the model (unit lanes, instant turns), else the readable one;
    both return the same joint steps (tests/test_compiled_pibt.py)."""
    from chronofleet.shared.planners import compiled_pibt  # numba: loaded by code that plans

    if compiled_pibt.fits(model, guides):
        return compiled_pibt.CompiledPIBT(model, guides, swap=swap)
    return PIBT(model, guides, swap=swap)


class LaCAM:
    """One LaCAM* search over one problem (the state of :func:`plan`)."""

    def __init__(self, problem: Problem, gap: int = 0, seed: int = 0, swap: bool = True, order: str = "steps",
                 routes: list[list[int] | None] | None = None, scatter: float = 0.0):
        self.problem = problem
        space = problem.space
        if gap not in (0, 1):
            raise ValueError("gap must be 0 (the paper's rules) or 1 (no following)")
        self.gap = gap
        self.model = model = JointSteps(space, rings=gap == 0)
        self.rng = random.Random(seed)
        self.goals = [problem.goal_index(a) for a in problem.agents]
        self.goal_positions = tuple(self.goals)
        routes = routes or [None] * len(self.goals)
        self.ties = TieBreaker(seed)
        self.guides = [RobotGuide(model, goal, model.steps_to_go(goal), self.ties, order, route)
                       for goal, route in zip(self.goals, routes)]
        self.scatter_stats: dict[str, Any] = {}
        if scatter > 0 and any(route is None for route in routes):
            self._scatter(problem, routes, seed, scatter)
        self.exact_bound = order == "cost"
        """Whether configurations are bounded by the heading-aware cost-to-go (else by the steps
        to go times the cheapest step, a weaker bound that costs no Dijkstra over the states)."""
        self.min_step_cost = space.min_step_cost
        self.pibt = make_pibt(model, self.guides, swap)
        self.compiled = not isinstance(self.pibt, PIBT)
        """Whether the compiled PIBT runs: then configurations hold numpy arrays, and a joint step
        is worked out on them (:meth:`_advance`) rather than robot by robot in Python."""
        if self.compiled:
            arrays = space.move_arrays()
            self._ptr, self._next_state, self._state_node = arrays.ptr, arrays.next_state, arrays.state_node
            self._move_cost = arrays.cost
            self._goal_array = np.array(self.goals, dtype=np.int64)
            self._rows = np.arange(len(self.goals))
        self.start_codes = [model.situation(space.heading_state(problem.start_index(a), a.heading))
                            for a in problem.agents]
        self.explored: dict[Any, Configuration] = {}
        """Configurations by their key: the positions (a tuple, or the bytes of an array on the
        compiled path), or the whole situations where headings and standing steps count."""
        self.goal: Configuration | None = None
        self.iterations = 0
        self.first_solution_s: float | None = None
        self.robot_reasons: dict[int, str] = {}
        self._n = len(problem.agents)

    def _scatter(self, problem: Problem, routes: list[list[int] | None], seed: int, budget: float) -> None:
        """Suggest every robot without a route one of few crossings (module scatter)."""
        from chronofleet.shared.planners.local_repair import node_neighbours
        from chronofleet.shared.planners.scatter import scatter_routes  # numba: loaded by code that plans

        found, self.scatter_stats = scatter_routes(
            node_neighbours(problem.space.graph), [g.steps_to_go for g in self.guides],
            [problem.start_index(a) for a in problem.agents], self.goals, seed=seed, budget_s=budget)
        for guide, given, route in zip(self.guides, routes, found):
            if given is None and route:
                guide.suggest(route)

    # -- the search ------------------------------------------------------------------------
    def run(self, began: float, time_limit: float | None, refine_time: float | None,
            refine_share: float = 0.0) -> str:
        """Search until solved (and refined), exhausted or out of time; say which."""
        deadline = math.inf if time_limit is None else began + time_limit
        for i, code in enumerate(self.start_codes):
            if self.guides[i].steps_left(code) == INF:
                node_ids = self.problem.graph.compile().node_ids
                self.robot_reasons[i] = f"its goal {node_ids[self.goals[i]]} cannot be reached from its start"
        if self.robot_reasons:
            return "unreachable"
        start = self._new_configuration(self.start_codes, None, 0.0)
        self.open = open_ = [start]
        rng = self.rng
        clock = time.perf_counter
        while open_:
            self.iterations += 1
            now = clock()
            if now > deadline:
                return "timed out" if self.goal is None else "solved, refinement stopped at the time limit"
            node = open_[-1]
            if self.goal is not None and rng.random() < RANDOM_PICK_PROBABILITY:
                node = open_[rng.randrange(len(open_))]
            if node.done:
                if self.goal is None or node.g < self.goal.g - 1e-9:
                    if self.goal is None:
                        self.first_solution_s = now - began
                        if refine_time is not None:
                            deadline = min(deadline, now + max(refine_time, refine_share * (now - began)))
                    self.goal = node
                    if refine_time == 0 and refine_share == 0:
                        return "solved"
                open_.pop()
                continue
            if self.goal is not None and node.f >= self.goal.f - 1e-9:
                open_.pop()
                continue
            constraint = self._next_constraint(node)
            if constraint is None:
                open_.pop()
                continue
            codes: Any
            positions: Any
            if self.compiled:
                chosen = cast("CompiledPIBT", self.pibt).next_options(node.codes, node.order,
                                                                      constraint.fixed_options())
                if chosen is None:
                    continue
                codes, positions, cost = self._advance(node, chosen)
                known = self.explored.get(positions.tobytes())
            else:
                steps = cast(PIBT, self.pibt).next_steps(node.codes, node.order, constraint.fixed())
                if steps is None:
                    continue
                codes = [s.situation for s in steps]
                positions = tuple(s.position for s in steps)
                known = self.explored.get(tuple(codes) if self.model.exact_keys else positions)
                cost = self._step_cost(node, steps)
            if known is not None:
                self._relink(node, known)
                open_.append(start if rng.random() < RESTART_PROBABILITY else known)
            else:
                open_.append(self._new_configuration(codes, node, node.g + cost, positions))
        return "exhausted" if self.goal is None else "solved, optimal for the search"

    def _advance(self, node: Configuration, chosen: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """The compiled path's joint step: the next codes and positions from each robot's chosen
        option (0: stand, 1 + m: the m-th move), and its price for the search, as
        :meth:`_step_cost` adds it (robot by robot, stands on the goal free)."""
        codes = node.codes
        moving = chosen > 0
        move = np.where(moving, self._ptr[codes] + chosen - 1, 0)
        after = np.where(moving, self._next_state[move], codes)
        positions = self._state_node[after]
        wait = self.model.wait_cost
        costs = np.where(moving, self._move_cost[move], np.where(node.positions == self._goal_array, 0.0, wait))
        cost = 0.0
        for c in costs.tolist():  # in robot order, as _step_cost adds them (the same float sum)
            cost += c
        return after, positions, cost

    def _new_configuration(self, codes: Any, parent: Configuration | None, g: float,
                           positions: Any = None) -> Configuration:
        if self.compiled:
            return self._new_compiled_configuration(np.asarray(codes, dtype=np.int64), parent, g, positions)
        model, guides = self.model, self.guides
        if positions is None:
            positions = tuple(model.position(c) for c in codes)
        if self.exact_bound:
            h = sum(guide.cost_to_go(code) for guide, code in zip(guides, codes))
        else:
            h = self.min_step_cost * sum(guide.steps_left(code) for guide, code in zip(guides, codes))
        if parent is None:
            steps = [guide.steps_left(code) for guide, code in zip(guides, codes)]
            top = max(steps, default=0.0) + 1.0
            priorities = [c / top for c in steps]
        else:  # PIBT's dynamic priorities: up by one each step away from the goal
            priorities = [p - math.floor(p) if at == goal else p + 1.0
                          for p, at, goal in zip(parent.priorities, positions, self.goals)]
        # robots inside a lane have no choice: place them first, then by priority
        order = sorted(range(len(codes)), key=lambda i: (not model.is_inside(codes[i]), -priorities[i]))
        node = Configuration(codes, positions, parent, g, h, priorities, order)
        node.done = positions == self.goal_positions
        if parent is not None:
            parent.successors[node] = None
        self.explored[tuple(codes) if model.exact_keys else positions] = node
        return node

    def _new_compiled_configuration(self, codes: np.ndarray, parent: Configuration | None, g: float,
                                    positions: np.ndarray | None) -> Configuration:
        """:meth:`_new_configuration` on numpy arrays: the same bound, priorities and order."""
        if positions is None:
            positions = self._state_node[codes]
        steps = self.pibt.dist[self._rows, positions]  # type: ignore[union-attr]
        h = self.min_step_cost * float(steps.sum())  # whole steps: exact in any order
        if parent is None:
            top = float(steps.max(initial=0.0)) + 1.0
            priorities = steps / top
        else:
            p = parent.priorities
            priorities = np.where(positions == self._goal_array, p - np.floor(p), p + 1.0)
        order = np.argsort(-priorities, kind="stable")  # nobody is inside a lane in this model
        node = Configuration(codes, positions, parent, g, h, priorities, order)
        node.done = bool(np.array_equal(positions, self._goal_array))
        if parent is not None:
            parent.successors[node] = None
        self.explored[positions.tobytes()] = node
        return node

    def _next_constraint(self, node: Configuration) -> Constraint | None:
        """The next constraint of ``node``'s tree, after queuing its children (every option of the
        next robot in order, shuffled)."""
        if not node.tree:
            return None
        constraint = node.tree.popleft()
        if constraint.depth < self._n:
            i = int(node.order[constraint.depth])
            options = list(enumerate(self.model.steps(int(node.codes[i]))))
            self.rng.shuffle(options)
            for k, step in options:
                node.tree.append(Constraint(constraint, i, step, constraint.depth + 1, k))
        return constraint

    def _step_cost(self, node: Configuration, steps: list[Step]) -> float:
        """Price of a joint step for the search: the robots' step costs, stands on the goal free."""
        cost = 0.0
        goals = self.goals
        positions = node.positions.tolist() if self.compiled else node.positions
        for i, step in enumerate(steps):
            if step.lane == -1 and positions[i] == goals[i]:
                continue
            cost += step.cost
        return cost

    def _transition_cost(self, a: Configuration, b: Configuration) -> float:
        if self.compiled:  # the same sum, compiled (LaCAM*'s re-linking prices every link it follows)
            from chronofleet.shared.planners.compiled_pibt import transition_cost

            return transition_cost(self._ptr, self.pibt.target, self._move_cost,  # type: ignore[union-attr]
                                   self.model.wait_cost, a.codes, a.positions, b.positions, self._goal_array)
        steps = []
        b_positions = b.positions.tolist() if self.compiled else b.positions
        for i, code in enumerate(a.codes.tolist() if self.compiled else a.codes):
            step = self.model.step_to(code, b_positions[i])
            if step is None:  # cannot happen between linked configurations
                return INF
            steps.append(step)
        return self._step_cost(a, steps)

    def _relink(self, node: Configuration, known: Configuration) -> None:
        """LaCAM*: ``node`` leads to ``known``; pass any saving on through the known links."""
        node.successors[known] = None
        queue = deque([node])
        while queue:
            here = queue.popleft()
            for there in here.successors:
                g = here.g + self._transition_cost(here, there)
                if g < there.g - 1e-9:
                    there.g = g
                    there.parent = here
                    queue.append(there)
                    if self.goal is not None and there.f < self.goal.f - 1e-9:
                        self.open.append(there)

    # -- the result ------------------------------------------------------------------------
    def configurations(self) -> list[Configuration]:
        out = []
        node = self.goal
        while node is not None:
            out.append(node)
            node = node.parent
        out.reverse()
        return out

    def paths(self) -> list[tuple[TimedPath, float]]:
        """Every robot's timed path to the goal configuration and its exact cost.

        With ``gap=1`` the ring-free ``gap=0`` plan found is stretched in time so that nobody
        follows anybody (:mod:`chronofleet.shared.planners.retiming`), then checked against a ``gap=1``
        reservation table, which refuses anything unsafe.
        """
        chain = self.configurations()
        model = self.model
        paths = []
        columns = np.array([node.positions for node in chain], dtype=np.int64).T.tolist() if chain else []
        for i in range(self._n):
            positions = columns[i]
            last = len(positions) - 1
            while last > 0 and positions[last - 1] == positions[last]:
                last -= 1  # parked on the goal from here on
            paths.append(TimedPath(0, [model.path_position(p) for p in positions[: last + 1]]))
        if self.gap:
            graph = self.problem.graph.compile()
            paths = retime(graph, paths)
            table = ReservationTable(graph, gap=1)
            for agent, path in zip(self.problem.agents, paths):
                try:
                    table.reserve(agent.id, path)
                except ReservationConflict as exc:  # a bug, never a plan to drive
                    raise RuntimeError(f"lacam's gap=1 plan failed its own check: {exc}") from None
        return [(path, self._cost_of(code, path)) for code, path in zip(self.start_codes, paths)]

    def _cost_of(self, code: int, path: TimedPath) -> float:
        """The composite cost of a path, replayed step by step from situation ``code``."""
        model = self.model
        if self.compiled:
            from chronofleet.shared.planners.compiled_pibt import path_cost

            found = path_cost(self._ptr, self.pibt.target, self._next_state, self._move_cost,  # type: ignore[union-attr]
                              model.wait_cost, code, np.asarray(path.positions, dtype=np.int64))
            assert found != INF, "plans are made of valid steps"
            return found
        V = model.node_count
        cost = 0.0
        for p in path.positions[1:]:
            if p < V:
                target = p
            elif model.is_inside(code):
                e, progress = model.inside_place(code)
                target = model.position(model.inside(e, progress + 1))
            else:
                target = model.position(model.inside(p - V, 1))
            step = model.step_to(code, target)
            assert step is not None, "plans are made of valid steps"
            cost += step.cost
            code = step.situation
        return cost

    def failure_reason(self, outcome: str, time_limit: float | None) -> str:
        if outcome == "timed out":
            return (f"time limit of {time_limit:g} s reached before LaCAM found a joint plan "
                    f"({len(self.explored)} configurations searched)")
        if outcome == "unreachable":
            return "no joint plan exists: another robot's goal cannot be reached from its start"
        return (f"no joint plan exists: LaCAM searched all {len(self.explored)} reachable "
                "configurations without reaching the goals")
