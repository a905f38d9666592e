"""Tests for the paper's baselines: prioritized planning, CBS and WHCA* (shared/planners/).

* CBS is checked for optimality against an exhaustive joint search written here: Dijkstra over
  the joint state of all robots (where each robot is, its heading, how far into a move it is,
  whether it has parked), with the reservation rules applied step by step.  It shares nothing
  with the planners but the priced moves of the SearchSpace.
* Every registered planner, on random small grids (hypothesis), emits plans the independent
  audit passes with zero findings, whose costs match a cost recomputed here from the paths.
* WHCA*'s window and replanning period do what they say; prioritized planning starves where
  reservation-dijkstra's reordering does not; CBS's limits make it fail as a whole.
"""

from __future__ import annotations

import heapq
import inspect
import itertools
import random
from collections import deque
from typing import Iterator

import pytest
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st

from chronofleet.shared.audit import audit_plan, format_report
from chronofleet.shared.costs import CostModel
from chronofleet.shared.graph import Graph, grid_node_id
from chronofleet.shared.plan import Plan, is_edge_position, split_edge_position
from chronofleet.shared.planners import PLANNERS, Agent, Problem, cbs, prioritized, reservation_dijkstra, whca
from chronofleet.shared.reservations import ReservationTable, TimedPath

HYPOTHESIS = settings(deadline=None, max_examples=40, suppress_health_check=[HealthCheck.too_slow])
CBS_TEST_OPTIONS = {"time_limit": 0.3}
TEST_OPTIONS = {"cbs": CBS_TEST_OPTIONS, "lacam": {"time_limit": 1.0, "refine_time": 0.1}}
"""Limits for planners that would otherwise search long on the instances they cannot solve."""


# -- building instances ---------------------------------------------------------------------
def grid(rows: list[str], long_edges: dict[tuple[str, str], float] | None = None, name: str = "grid") -> Graph:
    """A 4-connected grid from ASCII rows ('.' free, '@' blocked); ``long_edges`` overrides distances."""
    long_edges = long_edges or {}
    g = Graph(name=name)
    free = {(x, y) for y, row in enumerate(rows) for x, c in enumerate(row) if c == "."}
    for x, y in sorted(free, key=lambda p: (p[1], p[0])):
        g.add_node(grid_node_id(x, y), x, y)
    for x, y in sorted(free, key=lambda p: (p[1], p[0])):
        for nx, ny in ((x + 1, y), (x, y + 1)):
            if (nx, ny) in free:
                a, b = grid_node_id(x, y), grid_node_id(nx, ny)
                g.add_edge(a, b, long_edges.get((a, b), long_edges.get((b, a), 1.0)))
    return g


def problem(graph: Graph, tasks: list[tuple[str, str]], cost_model: CostModel | None = None) -> Problem:
    agents = [Agent(str(i), s, goal) for i, (s, goal) in enumerate(tasks)]
    return Problem(graph, agents, cost_model or CostModel())


def assert_clean(graph: Graph, plan: Plan) -> None:
    report = audit_plan(graph, plan.to_dict())
    assert report.ok, format_report(report)


# -- independent re-computations ------------------------------------------------------------
def recomputed_cost(graph: Graph, cost_model: CostModel, path: list[str], heading: float | None = None) -> float:
    """The composite cost of a plan path, from its entries and the map alone.

    Every move costs wd * d + wp * P(turn); every step spent standing on a node before the last
    entry costs w_wait (rotation time is priced as waiting, so it needs no special case).
    """
    cost = 0.0
    t = 0
    while t < len(path) - 1:
        here, nxt = path[t], path[t + 1]
        if nxt == here:
            cost += cost_model.wait_cost
            t += 1
            continue
        target = split_edge_position(nxt)[1] if is_edge_position(nxt) else nxt
        edge = graph.edge(here, target)
        cost += cost_model.wd * edge.distance + cost_model.turn_cost(heading, edge.entry_angle)
        heading = edge.exit_angle
        t += edge.steps
    return cost


def joint_optimum(prob: Problem) -> float | None:
    """Least sum of costs over all conflict-free joint plans, by Dijkstra over joint states.

    A robot's status is ``("at", state, parked)`` on a node, or ``("mv", move, elapsed)`` after
    deciding to take ``move`` ``elapsed`` steps ago (standing to rotate, then on the lane).  Each
    joint step checks that no two robots are on one node at the next step nor on one lane at
    this step; a parked robot stays on its goal for ever and pays nothing more.
    """
    space = prob.space
    goals = [prob.goal_index(a) for a in prob.agents]
    wait = space.cost_model.wait_cost

    def advance(move, elapsed: int, cost: float):
        lane = move.lane if move.rotation <= elapsed < move.rotation + move.tau else None
        nxt = elapsed + 1
        if nxt == move.rotation + move.tau:
            return ("at", move.next_state, False), cost, move.target, lane
        source = int(space.graph.edge_source[move.edge])
        node = source if nxt <= move.rotation else None
        return ("mv", move, nxt), cost, node, lane

    def options(robot: int, status: tuple) -> Iterator[tuple]:
        if status[0] == "mv":
            yield advance(status[1], status[2], 0.0)
            return
        _, s, parked = status
        u = space.state_node[s]
        if parked:
            yield status, 0.0, u, None
            return
        yield status, wait, u, None
        if u == goals[robot]:
            yield ("at", s, True), 0.0, u, None
        for m in space.moves[s]:
            yield advance(m, 0, m.cost)

    start = tuple(("at", space.heading_state(prob.start_index(a), a.heading), False) for a in prob.agents)
    best = {start: 0.0}
    heap = [(0.0, 0, start)]
    tie = itertools.count(1)
    while heap:
        cost, _, joint = heapq.heappop(heap)
        if cost > best.get(joint, float("inf")) + 1e-12:
            continue
        if all(s[0] == "at" and s[2] for s in joint):
            return cost
        for combo in itertools.product(*(list(options(i, s)) for i, s in enumerate(joint))):
            nodes = [c[2] for c in combo if c[2] is not None]
            lanes = [c[3] for c in combo if c[3] is not None]
            if len(set(nodes)) < len(nodes) or len(set(lanes)) < len(lanes):
                continue
            nxt = tuple(c[0] for c in combo)
            ncost = cost + sum(c[1] for c in combo)
            if ncost < best.get(nxt, float("inf")) - 1e-12:
                best[nxt] = ncost
                heapq.heappush(heap, (ncost, next(tie), nxt))
    return None


# -- CBS: optimality ------------------------------------------------------------------------
OPTIMALITY_CASES = [
    pytest.param(grid(["...", "...", "..."]), [("0,0", "2,2"), ("2,2", "0,0")], None, id="3x3-swap-corners"),
    pytest.param(grid(["...", ".@.", "..."]), [("0,0", "2,0"), ("2,0", "0,0")], None, id="ring-head-on"),
    pytest.param(grid(["...", "..."], long_edges={("0,0", "1,0"): 2.0, ("1,1", "2,1"): 1.5}),
                 [("0,0", "2,1"), ("2,0", "0,1"), ("1,1", "1,0")], None, id="2x3-three-robots-long-edges"),
    pytest.param(grid(["....", ".@..", "...."], long_edges={("1,0", "2,0"): 2.0, ("0,1", "0,2"): 2.0}),
                 [("0,0", "3,2"), ("3,0", "0,2")], None, id="long-edges-swap-sides"),
    pytest.param(grid(["...", "..."]), [("0,0", "2,0"), ("2,0", "0,1"), ("1,1", "1,0")],
                 CostModel(rotation_steps=1), id="2x3-three-robots-rotation-time"),
    pytest.param(grid(["@.@", "...", "@.@"]), [("1,0", "1,2"), ("0,1", "2,1")], None, id="crossing"),
]


@pytest.mark.parametrize("graph, tasks, cost_model", OPTIMALITY_CASES)
def test_cbs_is_optimal_on_small_instances(graph, tasks, cost_model):
    prob = problem(graph, tasks, cost_model)
    plan = cbs.plan(prob, time_limit=20)
    assert not plan.unplanned, plan.unplanned
    assert_clean(graph, plan)
    expected = joint_optimum(prob)
    assert expected is not None
    assert plan.sum_of_costs == pytest.approx(expected, abs=1e-6)
    for r in plan.robots:
        assert r.cost == pytest.approx(recomputed_cost(graph, prob.cost_model, r.path), abs=1e-6)


@st.composite
def tiny_instances(draw) -> Problem:
    """2-3 robots on grids of at most 3x3 cells, some lanes of length 2 (tau = 2)."""
    seed = draw(st.integers(0, 2**32 - 1))
    rng = random.Random(seed)
    w, h = rng.randint(2, 3), rng.randint(2, 3)
    rows = ["".join("@" if rng.random() < 0.15 else "." for _ in range(w)) for _ in range(h)]
    cells = _largest_component(rows)
    k = rng.randint(2, 3)
    if len(cells) < k + 1:
        rows, cells = ["..", ".."], [(0, 0), (1, 0), (0, 1), (1, 1)]
    g = grid(rows)
    long = Graph(name="tiny")
    for n in g.nodes.values():
        long.add_node(n.id, n.x, n.y)
    for e in g.edges():
        if e.source < e.target:
            long.add_edge(e.source, e.target, rng.choice([1.0, 1.0, 2.0]))
    ids = [grid_node_id(x, y) for x, y in cells]
    starts = rng.sample(ids, k)
    goals = rng.sample(ids, k)
    agents = [Agent(str(i), s, goal) for i, (s, goal) in enumerate(zip(starts, goals))]
    return Problem(long, agents, CostModel())


@given(tiny_instances())
@settings(deadline=None, max_examples=30, suppress_health_check=[HealthCheck.too_slow])
def test_cbs_matches_exhaustive_joint_search(prob):
    expected = joint_optimum(prob)
    if expected is None:
        # no joint plan exists; CBS cannot tell (it is complete only for solvable instances),
        # so it must run into its limit and fail every robot
        plan = cbs.plan(prob, time_limit=0.05)
        assert not plan.robots and len(plan.unplanned) == len(prob.agents)
        return
    plan = cbs.plan(prob, time_limit=2.0)
    if plan.unplanned:  # basic CBS blows up on some tiny instances: a failure, never a wrong answer
        event("cbs timed out on a solvable tiny instance")
        assert all("CBS time limit" in u.reason for u in plan.unplanned)
    assume(not plan.unplanned)  # nothing left to compare; hypothesis fails the test if this is common
    assert_clean(prob.graph, plan)
    assert plan.sum_of_costs == pytest.approx(expected, abs=1e-6)


@st.composite
def corridor_instances(draw) -> Problem:
    """2-4 robots on a random map of one-cell corridors and junctions (where corridor reasoning,
    cardinal conflicts and bypasses all occur), some lanes of length 2, sometimes rotation time."""
    seed = draw(st.integers(0, 2**32 - 1))
    rng = random.Random(seed)
    w, h = rng.choice([(5, 3), (7, 3), (5, 5), (6, 4)])
    rows = ["".join("." if y % 2 == 0 or x in (0, w - 1) or rng.random() < 0.25 else "@" for x in range(w))
            for y in range(h)]
    cells = _largest_component(rows)
    rows = ["".join("." if (x, y) in cells else "@" for x in range(w)) for y in range(h)]
    k = rng.randint(2, min(4, len(cells) // 2))
    long_edges = {(grid_node_id(x, y), grid_node_id(x + 1, y)): 2.0
                  for x, y in cells if (x + 1, y) in cells and rng.random() < 0.15}
    g = grid(rows, long_edges, name=f"corridors-{seed}")
    chosen = rng.sample([grid_node_id(x, y) for x, y in cells], 2 * k)
    cost_model = CostModel(rotation_steps=1) if rng.random() < 0.3 else CostModel()
    return problem(g, list(zip(chosen[:k], chosen[k:])), cost_model)


@given(st.one_of(tiny_instances(), corridor_instances()))
@settings(deadline=None, max_examples=50, suppress_health_check=[HealthCheck.too_slow])
def test_improved_cbs_matches_plain_cbs(prob):
    """Prioritization, bypass, the CG heuristic and corridor reasoning never change the optimum."""
    # a quarter of the instances are too hard for plain CBS in any limit worth waiting for (a
    # 2 s limit spent 32 of the test's 35 s on them): a short limit rejects them cheaply
    plain = cbs.plan(prob, time_limit=0.3, improvements=False)
    assume(not plain.unplanned)  # plain CBS gave up: no reference to compare with
    improved = cbs.plan(prob, time_limit=10.0)
    assert not improved.unplanned, improved.unplanned
    assert_clean(prob.graph, improved)
    assert improved.sum_of_costs == pytest.approx(plain.sum_of_costs, abs=1e-6)
    for key in ("bypasses", "corridor_splits"):
        if improved.stats[key]:
            event(f"improved cbs used {key}")


ROOMS = ["..@@@@..", "........", "..@@@@.."]
"""Two rooms of 2 x 3 cells joined by a one-cell-wide corridor of four cells, 2,1 to 5,1."""
CORRIDOR_CASES = [
    pytest.param(grid([".......", ".@@@.@.", "......."]), [("5,0", "5,2"), ("4,2", "4,0")], None,
                 id="one-cell-corridor"),
    pytest.param(grid(ROOMS), [("1,0", "7,1"), ("6,2", "0,1")], None, id="rooms-swap"),
    pytest.param(grid(ROOMS, long_edges={("3,1", "4,1"): 2.0}), [("1,0", "7,1"), ("6,2", "0,1")],
                 CostModel(rotation_steps=1), id="rooms-swap-long-edge-rotation-time"),
    pytest.param(grid(["..@@@@@..", ".........", "..@@@@@.."]), [("1,0", "8,1"), ("7,2", "0,1")],
                 CostModel(rotation_steps=1), id="rooms-swap-five-cell-corridor-rotation-time"),
]


@pytest.mark.parametrize("graph, tasks, cost_model", CORRIDOR_CASES)
def test_cbs_corridor_reasoning_is_used_and_keeps_the_optimum(graph, tasks, cost_model):
    """Two robots must pass each other through a one-cell-wide corridor: the improved search
    splits that meeting with corridor reasoning (its counter says so), and finds the cost plain
    CBS and the exhaustive joint search find."""
    prob = problem(graph, tasks, cost_model)
    improved = cbs.plan(prob, time_limit=20)
    plain = cbs.plan(prob, time_limit=20, improvements=False)
    assert not improved.unplanned and not plain.unplanned
    assert improved.stats["corridor_splits"] > 0
    assert plain.stats["corridor_splits"] == 0
    assert improved.stats["high_level_expanded"] <= plain.stats["high_level_expanded"]
    assert_clean(graph, improved)
    assert improved.sum_of_costs == pytest.approx(plain.sum_of_costs, abs=1e-6)
    assert improved.sum_of_costs == pytest.approx(joint_optimum(prob), abs=1e-6)


def test_cbs_corridor_reasoning_leaves_robots_going_the_same_way_alone():
    """Robots entering the corridor the same way at once are not a head-on meeting: the conflict
    at its mouth is split one step at a time, and the optimum is found."""
    prob = problem(grid(ROOMS), [("1,0", "6,1"), ("1,2", "7,1")])
    improved = cbs.plan(prob, time_limit=20)
    assert not improved.unplanned
    assert improved.stats["high_level_expanded"] > 0 and improved.stats["corridor_splits"] == 0
    assert improved.sum_of_costs == pytest.approx(joint_optimum(prob), abs=1e-6)


def test_cbs_conflicts_follow_the_reservation_rules():
    """find_conflicts sees what ReservationTable sees: same node, same lane, swaps, parked robots."""
    g = grid(["...."], long_edges={("1,0", "2,0"): 2.0})
    c = g.compile()
    table = ReservationTable(c)
    n = c.node_index
    V = c.node_count

    def route(first_positions: list[int]) -> cbs.Route:
        return cbs.Route.of(table, TimedPath(0, first_positions), 0)

    lane_12 = V + c.edge_index[(n["1,0"], n["2,0"])]
    lane_21 = V + c.edge_index[(n["2,0"], n["1,0"])]
    # head-on on the long lane: one goes 1->2 from step 0, the other 2->1 from step 1
    a = route([n["1,0"], lane_12, n["2,0"]])
    b = route([n["3,0"], n["2,0"], lane_21, n["1,0"]])
    assert cbs.find_conflicts([a, b], V, table.lane_count)
    # a robot parked on its goal is hit by one passing later
    parked = route([n["1,0"]])
    passer = route([n["3,0"], n["2,0"], n["2,0"], lane_21, n["1,0"], n["0,0"]])
    assert cbs.find_conflicts([parked, passer], V, table.lane_count) == [cbs.Conflict("node", n["1,0"], 4, 0, 1)]


def test_cbs_time_limit_fails_every_robot():
    """Two robots that must swap in a corridor with no room: CBS never ends on its own."""
    g = grid(["...."])
    prob = problem(g, [("0,0", "3,0"), ("3,0", "0,0")])
    plan = cbs.plan(prob, time_limit=0.2)
    assert not plan.robots and len(plan.unplanned) == 2
    assert all("CBS time limit of 0.2 s reached after" in u.reason for u in plan.unplanned)
    assert plan.stats["high_level_expanded"] > 0
    assert plan.stats["planning_time_s"] < 2.0
    limited = cbs.plan(prob, time_limit=30, max_nodes=5)
    assert not limited.robots
    assert all("node limit of 5" in u.reason for u in limited.unplanned)
    assert_clean(g, plan)


# -- every planner: audit-clean on random instances -----------------------------------------
def _largest_component(rows: list[str]) -> list[tuple[int, int]]:
    free = {(x, y) for y, row in enumerate(rows) for x, ch in enumerate(row) if ch == "."}
    best: list[tuple[int, int]] = []
    seen: set[tuple[int, int]] = set()
    for cell in sorted(free):
        if cell in seen:
            continue
        comp, queue = [], deque([cell])
        seen.add(cell)
        while queue:
            x, y = queue.popleft()
            comp.append((x, y))
            for nb in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
                if nb in free and nb not in seen:
                    seen.add(nb)
                    queue.append(nb)
        if len(comp) > len(best):
            best = comp
    return best


@st.composite
def random_instances(draw) -> Problem:
    """2-6 robots on a random grid (3-7 cells a side, ~20 % obstacles), some lanes of length 2."""
    seed = draw(st.integers(0, 2**32 - 1))
    rng = random.Random(seed)
    w, h = rng.randint(3, 7), rng.randint(3, 7)
    k = rng.randint(2, 6)
    for _ in range(20):
        rows = ["".join("@" if rng.random() < 0.2 else "." for _ in range(w)) for _ in range(h)]
        cells = _largest_component(rows)
        if len(cells) >= 2 * k:
            break
    else:
        rows = ["." * w for _ in range(h)]
        cells = _largest_component(rows)
        k = min(k, len(cells) // 2)
    long_edges = {}
    if rng.random() < 0.5:
        for x, y in cells:
            if rng.random() < 0.2 and (x + 1, y) in cells:
                long_edges[(grid_node_id(x, y), grid_node_id(x + 1, y))] = 2.0
    g = grid(rows, long_edges, name=f"random-{seed}")
    ids = [grid_node_id(x, y) for x, y in cells]
    chosen = rng.sample(ids, 2 * k)
    tasks = list(zip(chosen[:k], chosen[k:]))
    return problem(g, tasks)


PLANNER_CONFIGS = [
    pytest.param(name, TEST_OPTIONS.get(name, {}), id=name) for name in PLANNERS
] + [pytest.param("whca", {"window": 3, "replan_every": 1}, id="whca-w3-k1"),
     pytest.param("whca", {"window": 4, "replan_every": 4}, id="whca-w4-k4")]


@pytest.mark.parametrize("name, options", PLANNER_CONFIGS)
@given(prob=random_instances())
@HYPOTHESIS
def test_every_planner_emits_audit_clean_plans(name, options, prob):
    plan = PLANNERS[name](prob, **options)
    assert_clean(prob.graph, plan)
    ids = [r.id for r in plan.robots] + [u.id for u in plan.unplanned]
    assert sorted(ids) == sorted(a.id for a in prob.agents)
    for r in plan.robots:
        assert r.cost == pytest.approx(recomputed_cost(prob.graph, prob.cost_model, r.path), abs=1e-6)
    if name == "cbs":
        assert not plan.robots or not plan.unplanned  # jointly or none
    if name == "whca":
        assert plan.stats["forced_waits"] == 0


def test_registry_holds_the_baselines():
    assert {"reservation-dijkstra", "prioritized", "cbs", "whca"} <= set(PLANNERS)


@pytest.mark.parametrize("name", sorted(PLANNERS))
def test_every_planner_has_the_planner_shape(name):
    """What mypy cannot check of the Planner protocol: the problem is the one positional parameter,
    every option is keyword-only with a default (so ``plan(problem)`` works and the command line
    can offer options by name), and a plan comes back."""
    planner = PLANNERS[name]
    parameters = list(inspect.signature(planner).parameters.values())
    assert parameters[0].name == "problem" and parameters[0].kind is inspect.Parameter.POSITIONAL_OR_KEYWORD
    for option in parameters[1:]:
        assert option.kind is inspect.Parameter.KEYWORD_ONLY, f"{name}: option {option.name} is not keyword-only"
        assert option.default is not inspect.Parameter.empty, f"{name}: option {option.name} has no default"
    plan = planner(problem(grid(["..."]), [("0,0", "2,0")]))
    assert isinstance(plan, Plan) and plan.planner == name and [r.id for r in plan.robots] == ["0"]


# -- prioritized: starvation ----------------------------------------------------------------
def starvation_instance() -> Problem:
    """L - a - M - b - R with X hanging off M.

    Robot 0 (top priority) goes X -> M and parks at step 1; robot 1 must cross M to go L -> R.
    In id order robot 1 finds M blocked for ever; the other order works (robot 0 waits on X).
    """
    g = Graph(name="starvation")
    for name, x, y in (("L", 0, 0), ("a", 1, 0), ("M", 2, 0), ("b", 3, 0), ("R", 4, 0), ("X", 2, 1)):
        g.add_node(name, x, y)
    for u, v in (("L", "a"), ("a", "M"), ("M", "b"), ("b", "R"), ("M", "X")):
        g.add_edge(u, v, 1.0)
    return problem(g, [("X", "M"), ("L", "R")])


def test_prioritized_starves_where_reordering_succeeds():
    prob = starvation_instance()
    starved = prioritized.plan(prob)
    assert [r.id for r in starved.robots] == ["0"]
    assert [u.id for u in starved.unplanned] == ["1"]
    assert "starved by higher-priority robots" in starved.unplanned[0].reason
    assert_clean(prob.graph, starved)
    rescued = reservation_dijkstra.plan(prob)
    assert not rescued.unplanned
    assert_clean(prob.graph, rescued)
    assert cbs.plan(prob, time_limit=10).sum_of_costs == pytest.approx(rescued.sum_of_costs)


def test_prioritized_parks_failed_robots_so_the_others_avoid_them():
    """Robot 1 starves; robot 2 would have driven through robot 1's start in the first pass."""
    g = Graph(name="park-failed")
    for name, x, y in (("L", 0, 0), ("a", 1, 0), ("M", 2, 0), ("b", 3, 0), ("R", 4, 0), ("X", 2, 1),
                       ("Y", 0, 1)):
        g.add_node(name, x, y)
    for u, v in (("L", "a"), ("a", "M"), ("M", "b"), ("b", "R"), ("M", "X"), ("L", "Y")):
        g.add_edge(u, v, 1.0)
    prob = problem(g, [("X", "M"), ("L", "R"), ("Y", "a")])
    plan = prioritized.plan(prob)
    assert plan.stats["first_pass_failures"] == 1  # in the first pass robot 2 drove over L
    assert [u.id for u in plan.unplanned] == ["1", "2"]  # robot 1 stands on L: robot 2 cannot pass
    assert plan.stats["passes"] == 3
    assert [r.id for r in plan.robots] == ["0"]
    assert_clean(g, plan)


# -- WHCA*: the window and the replanning period --------------------------------------------
CORRIDOR = ["@@@@.@@@@",
            "@@@@.@@@@",
            ".........",
            ".@@@@@@@.",
            ".@@@@@@@.",
            ".@@@@@@@.",
            "........."]
"""Row 2 is a one-cell corridor with a branch (4,0 - 4,1) joining it at 4,2; row 6 a bypass
that takes four steps more."""


def corridor_problem() -> Problem:
    # robot 0 comes down the branch and parks on 4,2, in the corridor; robot 1 wants 0,3 -> 8,3:
    # straight through the corridor is shortest, but robot 0 sits in it from step 2 on
    return problem(grid(CORRIDOR, name="corridor"), [("4,0", "4,2"), ("0,3", "8,3")])


def test_whca_window_search_ignores_reservations_beyond_the_window():
    prob = corridor_problem()
    space = prob.space
    c = space.graph
    table = ReservationTable(c)
    ahead = reservation_dijkstra.plan(problem(prob.graph, [("4,0", "4,2")]))
    n = c.node_index
    table.reserve("0", TimedPath(0, [n[p] for p in ahead.robots[0].path]))
    start = space.heading_state(n["0,3"], None)
    myopic = whca.window_search(space, table, "1", start, 0, n["8,3"], window_end=2)
    farsighted = whca.window_search(space, table, "1", start, 0, n["8,3"], window_end=16)
    assert myopic is not None and farsighted is not None
    assert c.node_ids[myopic.positions[1]] == "0,2"      # into the corridor: robot 0 is not seen
    assert c.node_ids[farsighted.positions[1]] == "0,4"  # the bypass from the start
    assert len(myopic.positions) == 3 and len(farsighted.positions) == 17


def test_whca_small_window_commits_to_a_route_it_must_replan():
    prob = corridor_problem()
    small = whca.plan(prob, window=4, replan_every=2)
    large = whca.plan(prob, window=16)
    for plan in (small, large):
        assert not plan.unplanned
        assert_clean(prob.graph, plan)
    path_small = next(r.path for r in small.robots if r.id == "1")
    path_large = next(r.path for r in large.robots if r.id == "1")
    assert "0,2" in path_small      # it drove into the corridor and had robot 0 step aside later
    assert "0,2" not in path_large  # it saw robot 0 parked there and took the bypass at once
    assert path_large[1] == "0,4"
    robot_0_small = next(r.path for r in small.robots if r.id == "0")
    assert robot_0_small.count("4,2") >= 2 and "4,1" in robot_0_small[3:]  # it backed out once


def test_whca_tiny_window_livelocks_and_reports_the_failures():
    """A genuine WHCA* limitation: with W = 2 the two robots push each other back and forth.

    Robot 0 flees along the corridor instead of up its branch; from then on whoever plans first
    in a round (the order rotates) pushes the other back.  Nobody arrives; both are failures,
    and the emitted plan (both parked on their starts) is still audit-clean.
    """
    prob = corridor_problem()
    plan = whca.plan(prob, window=2, replan_every=1)
    assert not plan.robots
    assert sorted(plan.stats["unfinished"]) == ["0", "1"]
    assert all("WHCA* window 2" in u.reason for u in plan.unplanned)
    assert_clean(prob.graph, plan)


@pytest.mark.parametrize("window, every", [(6, 3), (4, 1), (5, 5), (16, None)])
def test_whca_replans_every_k_steps(window, every):
    prob = corridor_problem()
    plan = whca.plan(prob, window=window, replan_every=every)
    k = every if every is not None else window // 2
    steps = plan.stats["replan_steps"]
    assert plan.stats["replan_every"] == k
    assert steps == [k * i for i in range(len(steps))]
    assert plan.stats["rounds"] == len(steps)
    assert k * len(steps) >= plan.makespan  # each round commits k steps
    assert_clean(prob.graph, plan)


def test_whca_rejects_bad_settings():
    prob = corridor_problem()
    with pytest.raises(ValueError):
        whca.plan(prob, window=4, replan_every=5)
    with pytest.raises(ValueError):
        whca.plan(prob, window=0)


def test_whca_unfinished_robots_are_failures_and_stay_on_their_starts():
    """With a step limit too short to arrive, robots fail and the rest plan around their starts."""
    prob = corridor_problem()
    plan = whca.plan(prob, window=16, max_steps=8)
    assert {u.id for u in plan.unplanned} == {"1"}
    assert "did not reach its goal within 8 steps (WHCA* window 16)" in plan.unplanned[0].reason
    assert plan.stats["unfinished"] == ["1"]
    assert_clean(prob.graph, plan)


def test_trajectory_cost_counts_waits_and_turns():
    g = grid(["...", "..."])
    prob = problem(g, [("0,0", "2,1")])
    space = prob.space
    n = space.graph.node_index
    path = ["0,0", "0,0", "1,0", "2,0", "2,1"]
    cost = whca.trajectory_cost(space, space.heading_state(n["0,0"], None), [n[p] for p in path])
    assert cost == pytest.approx(recomputed_cost(g, prob.cost_model, path))
    assert cost == pytest.approx(0.2 + 3 * 0.2 + 0.8)
