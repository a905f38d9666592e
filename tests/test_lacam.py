"""The ``lacam`` planner: complete, never unsafe, on the project's whole model.

* An exhaustive joint search written here (Dijkstra over where every robot is, how far into a
  move, and, for ``gap=1``, what everyone held the step before) says whether a tiny instance is
  solvable; it shares nothing with the planner but the priced moves of the SearchSpace, and
  states the "no following" rule from the reservation semantics directly.  LaCAM must solve
  exactly the solvable ones and report "no joint plan" for the others, after exhausting its
  search.
* Every plan passes the independent audit, ``gap=1`` plans have no robot on a node the step
  after another, costs are recomputed from the paths, and every joint step of the search is
  valid by the readable rules of :mod:`chronofleet.shared.planners.joint_steps`.
* PIBT under random constraints only ever returns valid joint steps.
"""

from __future__ import annotations

import heapq
import itertools
import random
from typing import Iterator

import pytest
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st

from chronofleet.shared.audit import audit_plan, format_report
from chronofleet.shared.costs import CostModel
from chronofleet.shared.graph import Graph, grid_node_id
from chronofleet.shared.planners import PLANNERS, Agent, Problem, lacam, reservation_dijkstra
from chronofleet.shared.planners.lacam import LaCAM
from chronofleet.shared.planners.retiming import RetimingError, retime
from chronofleet.shared.reservations import ReservationTable, TimedPath
from tests.test_baselines import _largest_component, grid, joint_optimum, recomputed_cost
from tests.test_reservation_dijkstra import following_moves

TINY = settings(deadline=None, max_examples=60, suppress_health_check=[HealthCheck.too_slow])


# -- the oracle -----------------------------------------------------------------------------
def joint_search(prob: Problem, gap: int, claims: bool = True) -> float | None:
    """Least sum of costs of a conflict-free joint plan, or None if there is none.

    A robot's status is ``("at", state, parked)`` on a node or ``("mv", move, elapsed)`` during
    a move (standing to rotate, then on the lane), as in test_baselines.joint_optimum.  A joint
    state also records the lane each robot held during the previous step.  A joint step is
    allowed if no two robots hold one node at the next step or one lane during this step, and,
    with ``gap=1``, no robot is on a node at the next step that another is on now, nor holds a
    lane now that another held during the previous step.  With ``claims`` (lacam's stated restriction,
    docs/planning.md), a robot on a long lane also holds the lane's end node from the step after
    it sets off until it arrives.
    """
    space = prob.space
    goals = [prob.goal_index(a) for a in prob.agents]
    wait = space.cost_model.wait_cost
    source_of = space.graph.edge_source

    def real_node(move, elapsed: int) -> int | None:
        """The node a robot ``elapsed`` steps into ``move`` is on (rotating: its source)."""
        return int(source_of[move.edge]) if elapsed <= move.rotation else None

    def held_node(move, elapsed: int) -> int | None:
        """The node it holds: with claims, on the lane it holds the lane's end."""
        real = real_node(move, elapsed)
        return move.target if real is None and claims else real

    def node_now(status) -> int | None:
        if status[0] == "at":
            return space.state_node[status[1]]
        return real_node(status[1], status[2])

    def advance(move, elapsed: int, cost: float):
        """(status, cost, node held next, lane held now, node really on next)."""
        lane = move.lane if move.rotation <= elapsed < move.rotation + move.tau else None
        nxt = elapsed + 1
        if nxt == move.rotation + move.tau:
            return ("at", move.next_state, False), cost, move.target, lane, move.target
        return ("mv", move, nxt), cost, held_node(move, nxt), lane, real_node(move, nxt)

    def options(robot: int, status) -> Iterator[tuple]:
        if status[0] == "mv":
            yield advance(status[1], status[2], 0.0)
            return
        _, s, parked = status
        u = space.state_node[s]
        if parked:
            yield status, 0.0, u, None, u
            return
        yield status, wait, u, None, u
        if u == goals[robot]:
            yield ("at", s, True), 0.0, u, None, u
        for m in space.moves[s]:
            yield advance(m, 0, m.cost)

    n = len(prob.agents)
    start = (tuple(("at", space.heading_state(prob.start_index(a), a.heading), False) for a in prob.agents),
             (None,) * n)
    best = {start: 0.0}
    heap = [(0.0, 0, start)]
    tie = itertools.count(1)
    while heap:
        cost, _, joint = heapq.heappop(heap)
        if cost > best.get(joint, float("inf")) + 1e-12:
            continue
        statuses, lanes_before = joint
        if all(s[0] == "at" and s[2] for s in statuses):
            return cost
        now = [node_now(s) for s in statuses]
        for combo in itertools.product(*(list(options(i, s)) for i, s in enumerate(statuses))):
            nodes = [c[2] for c in combo if c[2] is not None]
            lanes = [c[3] for c in combo if c[3] is not None]
            if len(set(nodes)) < len(nodes) or len(set(lanes)) < len(lanes):
                continue
            if gap and any(c[4] is not None and c[4] == now[j] and j != i
                           for i, c in enumerate(combo) for j in range(n)):
                continue
            if gap and any(c[3] is not None and c[3] == lanes_before[j] and j != i
                           for i, c in enumerate(combo) for j in range(n)):
                continue
            nxt = (tuple(c[0] for c in combo), tuple(c[3] for c in combo))
            ncost = cost + sum(c[1] for c in combo)
            if ncost < best.get(nxt, float("inf")) - 1e-12:
                best[nxt] = ncost
                heapq.heappush(heap, (ncost, next(tie), nxt))
    return None


# -- instances ------------------------------------------------------------------------------
@st.composite
def tiny_instances(draw) -> tuple[Problem, int]:
    """2-3 robots on grids of at most 3x3 cells; some lanes of length 2, some one-way lanes,
    sometimes rotation time (then only two robots, to keep the exhaustive searches small)."""
    seed = draw(st.integers(0, 2**32 - 1))
    gap = draw(st.sampled_from([0, 1]))
    rng = random.Random(seed)
    w, h = rng.randint(2, 3), rng.randint(2, 3)
    rows = ["".join("@" if rng.random() < 0.15 else "." for _ in range(w)) for _ in range(h)]
    cells = _largest_component(rows)
    rotation = rng.random() < 0.25
    k = 2 if rotation else rng.randint(2, 3)
    if len(cells) < k + 1:
        rows, cells = ["..", ".."], [(0, 0), (1, 0), (0, 1), (1, 1)]
    base = grid(rows)
    g = Graph(name=f"tiny-{seed}")
    for node in base.nodes.values():
        g.add_node(node.id, node.x, node.y)
    for e in base.edges():
        if e.source < e.target:
            one_way = rng.random() < 0.1
            a, b = (e.target, e.source) if one_way and rng.random() < 0.5 else (e.source, e.target)
            g.add_edge(a, b, rng.choice([1.0, 1.0, 2.0]), two_way=not one_way)
    ids = [grid_node_id(x, y) for x, y in cells]
    starts, goals = rng.sample(ids, k), rng.sample(ids, k)
    heading = rng.choice([None, None, 0.0, 90.0])
    agents = [Agent(str(i), s, goal, heading if i == 0 else None) for i, (s, goal) in enumerate(zip(starts, goals))]
    cost = CostModel(rotation_steps=1) if rotation else CostModel(wp=rng.choice([0.0, 0.8]))
    return Problem(g, agents, cost), gap


def assert_plan_is_sound(prob: Problem, plan, gap: int) -> None:
    report = audit_plan(prob.graph, plan.to_dict())
    assert report.ok, format_report(report)
    if gap:
        assert not following_moves(plan.to_dict())
    for r, a in zip(plan.robots, prob.agents):
        assert r.cost == pytest.approx(recomputed_cost(prob.graph, prob.cost_model, r.path, known_heading(prob, a)),
                                       abs=1e-6)


def known_heading(prob: Problem, agent: Agent) -> float | None:
    """The start heading as every planner takes it: one no lane arrives with counts as unknown."""
    space = prob.space
    state = space.heading_state(prob.start_index(agent), agent.heading)
    h = space.state_heading[state]
    return None if h == space.graph.free_heading else space.graph.headings[h]


def assert_search_steps_are_valid(search: LaCAM) -> None:
    chain = search.configurations()
    model = search.model
    for before, after in zip(chain, chain[1:]):
        steps = [model.step_to(c, p) for c, p in zip(before.codes, after.positions)]
        assert None not in steps
        assert model.valid(before.codes, steps) == ""


# -- completeness and safety ----------------------------------------------------------------
def test_the_oracle_agrees_with_the_baselines_joint_search():
    g = grid(["...", ".@.", "..."], long_edges={("0,0", "1,0"): 2.0})
    prob = Problem(g, [Agent("0", "0,0", "2,0"), Agent("1", "2,0", "0,0")])
    assert joint_search(prob, 0, claims=False) == pytest.approx(joint_optimum(prob))


@given(tiny_instances())
@TINY
def test_lacam_solves_exactly_the_solvable_tiny_instances(instance):
    prob, gap = instance
    optimum = joint_search(prob, gap)
    if optimum is None and joint_search(prob, gap, claims=False) is not None:
        event("solvable only without claims on long lanes")
    plan = lacam.plan(prob, time_limit=60, refine_time=0, gap=gap)
    assert plan.stats["outcome"] != "timed out"
    if optimum is None:
        event("unsolvable")
        assert not plan.robots and len(plan.unplanned) == len(prob.agents)
        assert plan.stats["outcome"] in ("exhausted", "unreachable")
        assert all("no joint plan exists" in u.reason or "cannot be reached" in u.reason for u in plan.unplanned)
        return
    event("solvable")
    assert not plan.unplanned, plan.unplanned
    assert_plan_is_sound(prob, plan, gap)
    assert plan.sum_of_costs >= optimum - 1e-6


@given(tiny_instances())
@TINY
def test_every_joint_step_of_the_search_is_valid(instance):
    prob, gap = instance
    search = LaCAM(prob, gap=gap)
    import time

    outcome = search.run(time.perf_counter(), 60, 0.0)
    assume(search.goal is not None)
    event(outcome)
    assert_search_steps_are_valid(search)


@st.composite
def small_instances(draw, long_lanes: bool = True) -> tuple[Problem, int]:
    """2-12 robots on a random grid of 3-8 cells a side (~20 % blocked, a robot for every three
    cells at most), some long lanes, sometimes rotation time."""
    seed = draw(st.integers(0, 2**32 - 1))
    gap = draw(st.sampled_from([0, 1]))
    rng = random.Random(seed)
    w, h = rng.randint(3, 8), rng.randint(3, 8)
    rows = ["".join("@" if rng.random() < 0.2 else "." for _ in range(w)) for _ in range(h)]
    cells = _largest_component(rows)
    assume(len(cells) >= 6)
    k = rng.randint(2, min(12, len(cells) // 3))
    long_edges = {(grid_node_id(x, y), grid_node_id(x + 1, y)): 2.0
                  for x, y in cells if long_lanes and (x + 1, y) in cells and rng.random() < 0.15}
    g = grid(["".join("." if (x, y) in cells else "@" for x in range(w)) for y in range(h)], long_edges,
             name=f"small-{seed}")
    ids = [grid_node_id(x, y) for x, y in cells]
    starts, goals = rng.sample(ids, k), rng.sample(ids, k)
    cost = CostModel(rotation_steps=1) if rng.random() < 0.2 else CostModel()
    return Problem(g, [Agent(str(i), s, t) for i, (s, t) in enumerate(zip(starts, goals))], cost), gap


@given(small_instances())
@settings(deadline=None, max_examples=40, suppress_health_check=[HealthCheck.too_slow])
def test_plans_on_small_random_maps_pass_the_audit(instance):
    """Whatever the outcome, what is emitted is sound; these small maps are mostly solved."""
    prob, gap = instance
    plan = lacam.plan(prob, time_limit=2, refine_time=0, gap=gap)
    event(plan.stats["outcome"])
    assert_plan_is_sound(prob, plan, gap)
    assert len(plan.robots) in (0, len(prob.agents))
    assert sorted(r.id for r in plan.robots) + sorted(u.id for u in plan.unplanned) \
        == sorted(a.id for a in prob.agents) or not plan.robots


@st.composite
def constrained_joint_steps(draw):
    """A situation reached by a few PIBT steps on a small instance, and random constraints."""
    prob, gap = draw(small_instances())
    rng = random.Random(draw(st.integers(0, 2**32 - 1)))
    search = LaCAM(prob, gap=gap)
    node = search._new_configuration(search.start_codes, None, 0.0)
    for _ in range(rng.randint(0, 6)):
        steps = search.pibt.next_steps(node.codes, node.order)
        if steps is None:
            break
        node = search._new_configuration([s.situation for s in steps], node, 0.0)
    fixed = []
    for i in rng.sample(range(len(prob.agents)), rng.randint(0, len(prob.agents))):
        fixed.append((i, rng.choice(search.model.steps(node.codes[i]))))
    return search, node, fixed


@given(constrained_joint_steps())
@settings(deadline=None, max_examples=80, suppress_health_check=[HealthCheck.too_slow])
def test_pibt_under_constraints_returns_only_valid_joint_steps(case):
    search, node, fixed = case
    # with no constraints there is always a next configuration: "all stand, those in lanes go on"
    free = search.pibt.next_steps(node.codes, node.order)
    assert free is not None and search.model.valid(node.codes, free) == ""
    steps = search.pibt.next_steps(node.codes, node.order, fixed)
    assume(steps is not None)  # the constraints may contradict each other
    assert search.model.valid(node.codes, steps) == ""
    for i, step in fixed:
        assert steps[i] == step
    # the generator leaves its work arrays clean for the next call
    assert set(search.pibt.occupant_now) == {-1} and set(search.pibt.occupant_next) == {-1}
    assert set(search.pibt.lane_now) == {-1} and set(search.pibt.lane_next) == {-1}


@given(small_instances(long_lanes=False))
@settings(deadline=None, max_examples=30, suppress_health_check=[HealthCheck.too_slow])
def test_lacam_solves_whatever_the_papers_method_solves(instance):
    """A plan from reservation-dijkstra proves the instance solvable; lacam must find one too.

    (Grids without long lanes: with them lacam's lane-end claims may rule out such a plan.)"""
    prob, gap = instance
    sequential = reservation_dijkstra.plan(prob, gap=gap, completion=False)
    assume(not sequential.unplanned)
    plan = lacam.plan(prob, time_limit=20, refine_time=0, gap=gap)
    assert not plan.unplanned, plan.stats
    assert_plan_is_sound(prob, plan, gap)


# -- cases worth naming ---------------------------------------------------------------------
def test_head_on_in_a_corridor_with_a_side_pocket():
    """Two robots meet head-on in a corridor; the only way past is a one-cell pocket."""
    g = grid([".....", "@.@@@"])
    prob = Problem(g, [Agent("a", "0,0", "4,0"), Agent("b", "4,0", "0,0")])
    for gap in (0, 1):
        plan = lacam.plan(prob, time_limit=20, gap=gap, refine_time=0)
        assert not plan.unplanned, plan.unplanned
        assert_plan_is_sound(prob, plan, gap)


def test_a_swap_on_a_line_has_no_solution_and_says_so():
    g = grid(["..."])
    prob = Problem(g, [Agent("a", "0,0", "2,0"), Agent("b", "2,0", "0,0")])
    plan = lacam.plan(prob, time_limit=20)
    assert plan.stats["outcome"] == "exhausted"
    assert not plan.robots
    assert all("no joint plan exists: LaCAM searched all" in u.reason for u in plan.unplanned)


def test_an_unreachable_goal_is_named():
    g = Graph(name="one-way")
    for i in range(3):
        g.add_node(f"n{i}", i, 0)
    g.add_edge("n0", "n1", two_way=False)
    g.add_edge("n1", "n2", two_way=False)
    prob = Problem(g, [Agent("a", "n2", "n0"), Agent("b", "n0", "n1")])
    plan = lacam.plan(prob, time_limit=5)
    reasons = {u.id: u.reason for u in plan.unplanned}
    assert "cannot be reached from its start" in reasons["a"]
    assert "another robot's goal cannot be reached" in reasons["b"]


def test_a_time_out_is_not_taken_for_no_solution():
    g = grid(["." * 12, ".@@@@@@@@@@.", "." * 12])
    agents = [Agent(str(i), grid_node_id(i, 0), grid_node_id(11 - i, 2)) for i in range(10)]
    plan = lacam.plan(Problem(g, agents), time_limit=0.0)
    assert plan.stats["outcome"] == "timed out" and plan.stats["timed_out"]
    assert all("time limit of 0 s reached before LaCAM found a joint plan" in u.reason for u in plan.unplanned)


def test_refinement_never_makes_the_solution_worse():
    g = grid(["......", ".@..@.", "......", ".@..@."])
    rng = random.Random(3)
    cells = list(g.nodes)
    chosen = rng.sample(cells, 12)
    prob = Problem(g, [Agent(str(i), chosen[i], chosen[6 + i]) for i in range(6)])
    first = lacam.plan(prob, time_limit=20, refine_time=0)
    refined = lacam.plan(prob, time_limit=20, refine_time=1.0)
    assert not first.unplanned and not refined.unplanned
    assert refined.stats["search_cost"] <= first.stats["search_cost"] + 1e-9
    assert refined.stats["first_solution_s"] is not None
    assert_plan_is_sound(prob, refined, 0)


def test_a_refine_share_refines_after_the_first_solution():
    """``refine_share`` (the completion's budget) goes on after the first solution even with
    ``refine_time=0``, and never returns a worse plan."""
    g = grid(["......", ".@..@.", "......", ".@..@."])
    rng = random.Random(3)
    cells = list(g.nodes)
    chosen = rng.sample(cells, 12)
    prob = Problem(g, [Agent(str(i), chosen[i], chosen[6 + i]) for i in range(6)])
    first = lacam.plan(prob, time_limit=20, refine_time=0)
    shared = lacam.plan(prob, time_limit=20, refine_time=0, refine_share=1.0)
    assert first.stats["outcome"] == "solved"
    assert shared.stats["outcome"] != "solved"  # it refined: to its deadline, or to the optimum
    assert shared.stats["search_cost"] <= first.stats["search_cost"] + 1e-9
    assert_plan_is_sound(prob, shared, 0)


def test_lacam_is_registered():
    assert PLANNERS["lacam"] is lacam.plan


# -- stretching plans so that nobody follows -------------------------------------------------
def test_a_queue_that_follows_is_stretched_so_that_nobody_does():
    """Three robots drive down a corridor nose to tail (gap=0); stretched, each waits its turn."""
    g = grid(["......"])
    c = g.compile()
    n = c.node_index
    # robots on 4,0 3,0 2,0 each move one cell right at step 0: 4->5, 3->4, 2->3, following
    paths = [TimedPath(0, [n["4,0"], n["5,0"]]), TimedPath(0, [n["3,0"], n["4,0"]]), TimedPath(0, [n["2,0"], n["3,0"]])]
    stretched = retime(c, paths)
    assert [p.positions[-1] for p in stretched] == [p.positions[-1] for p in paths]
    assert [len(p.positions) for p in stretched] == [2, 3, 4]  # each a step after the one ahead
    table = ReservationTable(c, gap=1)
    for i, p in enumerate(stretched):
        table.reserve(str(i), p)


def test_a_ring_cannot_be_stretched():
    g = grid(["..", ".."])
    c = g.compile()
    n = c.node_index
    ring = ["0,0", "1,0", "1,1", "0,1"]
    paths = [TimedPath(0, [n[ring[k]], n[ring[(k + 1) % 4]]]) for k in range(4)]
    with pytest.raises(RetimingError, match="ring"):
        retime(c, paths)


@given(small_instances())
@settings(deadline=None, max_examples=30, suppress_health_check=[HealthCheck.too_slow])
def test_the_cost_order_and_gap_1_plans_are_sound(instance):
    prob, _ = instance
    plan = lacam.plan(prob, time_limit=2, refine_time=0.2, gap=1, order="cost")
    event(plan.stats["outcome"])
    assert_plan_is_sound(prob, plan, 1)


# -- suggested routes (LaCAM3's "scatter") ---------------------------------------------------
def random_routes(prob: Problem, rng: random.Random) -> list[list[int] | None]:
    """Random walks from each robot's start (or None): suggestions that may be arbitrarily bad."""
    graph = prob.graph.compile()
    routes: list[list[int] | None] = []
    for agent in prob.agents:
        if rng.random() < 0.2:
            routes.append(None)
            continue
        walk = [graph.node_index[agent.start]]
        for _ in range(rng.randint(0, 12)):
            out = graph.out_edges[walk[-1]]
            if not out:
                break
            walk.append(int(graph.edge_target[rng.choice(list(out))]))
        routes.append(walk)
    return routes


@given(small_instances(long_lanes=False), st.integers(0, 2**32 - 1))
@settings(deadline=None, max_examples=30, suppress_health_check=[HealthCheck.too_slow])
def test_suggested_routes_leave_lacam_sound_and_complete(instance, seed):
    """Routes only reorder what PIBT tries first: plans stay sound, and whatever lacam solves from
    scratch (a joint plan exists) it still solves with any suggestions."""
    prob, gap = instance
    plain = lacam.plan(prob, time_limit=5, refine_time=0, gap=gap)
    assume(plain.stats["outcome"] != "timed out")
    suggested = lacam.plan(prob, time_limit=20, refine_time=0, gap=gap,
                           routes=random_routes(prob, random.Random(seed)))
    assert_plan_is_sound(prob, suggested, gap)
    if not plain.unplanned:
        assert not suggested.unplanned, suggested.stats["outcome"]
    if plain.stats["outcome"] == "exhausted":
        assert suggested.stats["outcome"] == "exhausted"


def test_a_suggested_route_is_tried_first_except_on_the_goal():
    from chronofleet.shared.planners.joint_steps import JointSteps
    from chronofleet.shared.planners.pibt import RobotGuide, TieBreaker

    g = grid(["....", "...."])
    c = g.compile()
    idx = c.node_index
    model = JointSteps(c.search_space(CostModel()))
    goal = idx[grid_node_id(3, 0)]
    # from 0,0 the best options lead right; the route goes down first, and passes the goal
    route = [idx[grid_node_id(0, 0)], idx[grid_node_id(0, 1)], idx[grid_node_id(1, 1)],
             idx[grid_node_id(3, 0)], idx[grid_node_id(3, 1)]]
    guide = RobotGuide(model, goal, model.steps_to_go(goal), TieBreaker(0), route=route)
    at_start = model.situation(c.search_space(CostModel()).state(idx[grid_node_id(0, 0)]))
    for _ in range(5):
        first = guide.options(at_start)[0]
        assert first.moves and first.node == idx[grid_node_id(0, 1)]
    on_goal = model.situation(c.search_space(CostModel()).state(goal))
    assert not guide.options(on_goal)[0].moves  # parks on its goal: no suggestion from there
    plain = RobotGuide(model, goal, model.steps_to_go(goal), TieBreaker(0))
    assert plain.options(at_start)[0].node == idx[grid_node_id(1, 0)]


def test_a_suggested_route_loses_its_loops():
    """A route that comes back to a node goes on from there as it last left it: followed from any
    of its nodes, a suggestion ends instead of sending the robot round the loop for ever."""
    from chronofleet.shared.planners.joint_steps import JointSteps
    from chronofleet.shared.planners.pibt import RobotGuide, TieBreaker

    g = grid(["....", "...."])
    c = g.compile()
    idx = {name: c.node_index[grid_node_id(*name)] for name in [(0, 0), (1, 0), (2, 0), (1, 1), (3, 0), (3, 1)]}
    model = JointSteps(c.search_space(CostModel()))
    goal = idx[3, 1]
    guide = RobotGuide(model, goal, model.steps_to_go(goal), TieBreaker(0))
    a, b, c2, d, e = idx[0, 0], idx[1, 0], idx[2, 0], idx[1, 1], idx[3, 0]
    guide.suggest([a, b, c2, b, d])          # b -> c -> b is a loop: from b the route goes on to d
    assert guide.suggested == {a: b, b: d}
    guide.suggest([a, b, a, b, a, e])        # back and forth, then away: only the last leaving counts
    assert guide.suggested == {a: e}
    guide.suggest([a, a, b, b, goal, e])     # waits are no moves; nothing is suggested from the goal
    assert guide.suggested == {a: b, b: goal}
