"""The fleet's cheap parts for thousands of robots, each against what it replaces.

* the grid bound (:mod:`chronofleet.shared.grid_bound`) against the exact cost-to-go and excess
  tables: never above them (admissible), never dropping by more than a move costs
  (consistent), and searches guided by it return the same optimum (weight 1) or a path within
  the weight of it;
* the compiled walk of ``RobotPlanner.walled_off`` against its readable breadth-first walk;
* the table's array of parking steps (``ParkedNodes.since``) against its dict, through the
  changes planners and the fleet make;
* the round's pool of idle robots (``IdlePool.nearest``) against the rule it implements;
* and a fleet on a grid with the bound, audited: zero executed conflicts.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from chronofleet.bench.fleet_sim import simulate
from chronofleet.shared.audit import audit_plan
from chronofleet.shared.costs import CostModel, TurnPenalty
from chronofleet.shared.fleet import Fleet
from chronofleet.shared.fleet import assignment
from chronofleet.shared.fleet.assignment import IdlePool
from chronofleet.shared.grid_bound import grid_bound
from chronofleet.shared.fleet.records import RobotRecord, TaskRecord
from chronofleet.shared.graph import Graph, grid_from_passable
from chronofleet.shared.mapformats.movingai import parse_movingai_map
from chronofleet.shared.planners import compiled_search, safe_interval_search
from chronofleet.shared.protocol import RobotPlan, TaskRequest
from chronofleet.shared.reservations import NOT_PARKED, ReservationTable
from tests.strategies import grids, weighted_graphs
from tests.test_compiled_search import assert_free_for, random_history

COST_MODELS = st.builds(
    CostModel, wd=st.sampled_from([0.2, 1.0]), wp=st.sampled_from([0.0, 0.8, 2.0]),
    w_wait=st.sampled_from([None, 0.1, 0.5]), rotation_steps=st.sampled_from([0, 0, 1]),
    penalty=st.sampled_from([TurnPenalty(), TurnPenalty(0.0, 1.0, 1.2), TurnPenalty(0.0, 1.0, 3.0)]))


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(graph=grids(max_side=8), cost_model=COST_MODELS, seed=st.integers(0, 10_000))
def test_the_grid_bound_is_admissible_and_consistent(graph: Graph, cost_model: CostModel, seed: int):
    space = graph.compile().search_space(cost_model)
    bound = grid_bound(graph, space)
    if space.graph.edge_count == 0:
        assert bound is None
        return
    assert bound is not None
    rng = np.random.default_rng(seed)
    for goal in rng.choice(space.graph.node_count, size=min(4, space.graph.node_count), replace=False):
        goal = int(goal)
        for exact, lower, price in (
                (space.cost_to_go(goal), bound.cost_to_go(goal), lambda m: m.cost),
                (space.excess_to_go(goal), bound.excess_to_go(goal),
                 lambda m: max(0.0, m.cost - space.min_step_cost * (m.rotation + m.tau)))):
            reachable = np.isfinite(exact)
            assert np.array_equal(np.isfinite(lower), reachable)  # a grid's nodes reach in every heading
            assert np.all(lower[reachable] <= exact[reachable] + 1e-9), "the bound is above the exact table"
            assert np.all(lower[space.states_at[goal]] == 0.0)
            for s, moves in enumerate(space.moves):
                for m in moves:
                    if np.isfinite(lower[s]):
                        assert lower[s] <= price(m) + lower[m.next_state] + 1e-9, "the bound is not consistent"


def test_the_grid_bound_is_only_for_grids_of_unit_moves():
    eight = parse_movingai_map("type octile\nheight 3\nwidth 3\nmap\n...\n...\n...\n", "eight", eight_connected=True)
    assert grid_bound(eight, eight.compile().search_space(CostModel())) is None
    long_edges = Graph(name="long")
    for i, (x, y) in enumerate([(0, 0), (2, 0), (2, 1)]):
        long_edges.add_node(f"n{i}", x, y)
    long_edges.add_edge("n0", "n1", 2.0)
    long_edges.add_edge("n1", "n2", 1.0)
    assert grid_bound(long_edges, long_edges.compile().search_space(CostModel())) is None
    with pytest.raises(ValueError, match="not a grid"):
        Fleet(long_edges, heuristic="grid-bound")
    assert Fleet(long_edges).state.heuristic == "exact"  # auto: small, and no grid anyway


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(graph=grids(max_side=8), seed=st.integers(0, 100_000), changes=st.integers(0, 25),
       gap=st.sampled_from([0, 1]), rotation=st.sampled_from([0, 0, 1]), weight=st.sampled_from([1.0, 1.0, 1.5]))
def test_searches_with_the_bound_find_the_optimum_or_within_its_weight(graph: Graph, seed: int, changes: int,
                                                                        gap: int, rotation: int, weight: float):
    compiled = graph.compile()
    space = compiled.search_space(CostModel(rotation_steps=rotation))
    found_bound = grid_bound(graph, space, weight=weight)
    if found_bound is None:
        return
    bounded = space.with_lower_bound(found_bound)
    rng = np.random.default_rng(seed)
    table = ReservationTable(compiled, gap=gap)
    random_history(space, table, rng, changes, me_holds=bool(rng.random() < 0.5))
    V = compiled.node_count
    for _ in range(3):
        start, goal, start_step = int(rng.integers(V)), int(rng.integers(V)), int(rng.integers(0, 3))
        options = dict(start_step=start_step, expansion_budget=50_000)
        best = compiled_search.plan_robot(space, table, "me", start, goal, **options)
        fast = compiled_search.plan_robot(bounded, table, "me", start, goal, **options)
        model = safe_interval_search.plan_robot(bounded, table, "me", start, goal, **options)
        assert fast.ok == best.ok == model.ok, (fast.reason, best.reason, model.reason)
        if fast.ok:
            assert fast.cost == pytest.approx(model.cost, abs=1e-9)  # the compiled search is the model's, still
            if weight == 1.0:
                assert fast.cost == pytest.approx(best.cost, abs=1e-9)
            else:
                assert best.cost - 1e-9 <= fast.cost <= weight * best.cost + 1e-9
            assert_free_for(space, table, fast.path, "me", start, goal, start_step, park=True)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(graph=st.one_of(grids(max_side=8), weighted_graphs()), seed=st.integers(0, 100_000),
       changes=st.integers(0, 30))
def test_walled_off_walks_as_its_readable_model(graph: Graph, seed: int, changes: int):
    fleet = Fleet(graph)
    space, table = fleet.state.space, fleet.state.table
    rng = np.random.default_rng(seed)
    random_history(space, table, rng, changes, me_holds=False)
    V = fleet.state.compiled.node_count
    for _ in range(6):
        robot = f"r{int(rng.integers(6))}"
        start, goal, depart = int(rng.integers(V)), int(rng.integers(V)), int(rng.integers(0, 12))
        assert fleet.planner.walled_off(robot, start, goal, depart) == \
            fleet.planner.walled_off_reference(robot, start, goal, depart)


def _park_from_by_loop(table: ReservationTable, robot: str) -> np.ndarray:
    """The compiled search's parking steps as it used to make them: a loop over the dict."""
    park_from = np.full(table.graph.node_count, NOT_PARKED, dtype=np.int64)
    for node, (from_step, holder) in table.parked.items():
        if holder != robot:
            park_from[node] = from_step - table.gap
    return park_from


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(graph=st.one_of(grids(max_side=8), weighted_graphs()), seed=st.integers(0, 100_000),
       changes=st.integers(0, 40), gap=st.sampled_from([0, 1]))
def test_the_tables_parking_steps_follow_its_dict(graph: Graph, seed: int, changes: int, gap: int):
    compiled = graph.compile()
    space = compiled.search_space(CostModel())
    table = ReservationTable(compiled, gap=gap)
    rng = np.random.default_rng(seed)
    random_history(space, table, rng, changes, me_holds=False)
    expected = np.full(compiled.node_count, NOT_PARKED, dtype=np.int64)
    for node, (since, _) in table.parked.items():
        expected[node] = since
    assert np.array_equal(table.parked.since, expected)
    for robot in ("r0", "r1", "me"):
        assert np.array_equal(compiled_search._park_from(table, robot, gap), _park_from_by_loop(table, robot))


def _nearest_by_rule(task: TaskRecord, idle: list[RobotRecord], costs: dict[str, float]) -> RobotRecord | None:
    """The rule as it was written before the pool: over the list of idle robots, per task."""
    idle[:] = [r for r in idle if r.idle]
    candidates = [r for r in idle if r.id not in task.tried] or idle
    if not candidates:
        return None
    if len(candidates) == len(idle) and task.tried:
        task.tried = []
    cheapest = min(costs[r.id] for r in candidates)
    return min((r for r in candidates if costs[r.id] == cheapest), key=lambda r: r.id)


@settings(max_examples=150, deadline=None)
@given(seed=st.integers(0, 100_000), robots=st.integers(0, 12), tasks=st.integers(1, 12))
def test_the_pool_of_idle_robots_picks_as_the_rule(seed: int, robots: int, tasks: int):
    rng = np.random.default_rng(seed)
    ids = [f"r{i}" for i in range(robots)]
    mine, theirs = ([RobotRecord(id=r, node="0,0") for r in ids] for _ in range(2))
    states = {r: i for i, r in enumerate(ids)}
    pool = IdlePool(list(mine), lambda r: states[r.id])
    idle = list(theirs)
    for t in range(tasks):
        # few distinct costs, so that ties (broken by id) and unreachable robots (inf) happen
        table = rng.choice([1.0, 2.0, np.inf], size=max(1, robots))
        tried = [r for r in ids if rng.random() < 0.4]
        a, b = TaskRecord(id=f"t{t}", goal="0,0", robot=None, priority=0, state="queued", tried=list(tried)), TaskRecord(id=f"t{t}", goal="0,0", robot=None, priority=0, state="queued", tried=list(tried))
        picked = pool.nearest(a, table)
        expected = _nearest_by_rule(b, idle, {r: float(table[states[r]]) for r in ids})
        assert (picked and picked.id) == (expected and expected.id)
        assert a.tried == b.tried
        if picked is not None and rng.random() < 0.6:  # it got an order: busy from now on, in both worlds
            for record in (picked, expected):
                record.task = "busy"


def test_a_fleet_planned_with_the_grid_bound_never_collides():
    rng = np.random.default_rng(7)
    passable = [[not (x % 4 == 2 and 1 <= y <= 7) and rng.random() > 0.05 for x in range(16)] for y in range(9)]
    for row in passable:
        row[0] = True
    graph = grid_from_passable(passable, name="aisles")
    fleet = Fleet(graph, heuristic="grid-bound", heuristic_weight=1.5)
    assert fleet.state.heuristic == "grid-bound"
    run = simulate(fleet, robots=12, steps=150, seed=3, delay_prob=0.15, tasks_per_step=1, every=2)
    report = audit_plan(graph, run.trajectories())
    assert [f for f in report.findings if f.kind in ("vertex", "edge", "swap")] == []
    assert run.tasks_done > 10


def four_robots_with_a_task_each() -> Fleet:
    """Four idle robots on an open 8 x 6 grid and four queued tasks, none planned yet."""
    fleet = Fleet(grid_from_passable([[True] * 8 for _ in range(6)], name="open"))
    for i in range(4):
        assert fleet.announce(f"r{i}", f"{i},0", None, 0).ok
    for i in range(4):
        fleet.submit(TaskRequest(id=f"t{i}", goal=f"{i},5"), 0)
    return fleet


def test_a_planning_budget_runs_the_first_try_and_keeps_the_rest_for_later():
    fleet = four_robots_with_a_task_each()
    first = fleet.assign(0, 1000.0, 1.0, budget_s=1e-9)  # spent before it starts: one try all the same
    assert sum(isinstance(m, RobotPlan) for m in first) == 1 and fleet.state.more_to_assign
    rest = fleet.assign(0, 1000.0, 1.0)
    assert sum(isinstance(m, RobotPlan) for m in rest) == 3 and not fleet.state.more_to_assign


class _CountingRobots(dict):
    """The fleet's robots, counting the passes over all of them (``values()``)."""

    passes = 0

    def values(self):  # type: ignore[override]
        self.passes += 1
        return super().values()


def test_a_round_cut_short_by_its_budget_goes_on_without_passing_over_every_robot_again():
    # with 5,000 robots the passes that begin a round took 30-60 ms: made again before every
    # 5 ms slice, they were most of the daemon's planning (bench/results/execution-lorr-5000.md)
    fleet = four_robots_with_a_task_each()
    fleet.state.robots = robots = _CountingRobots(fleet.state.robots)
    plans = []
    for _ in range(4):
        plans += [m.robot for m in fleet.assign(0, 1000.0, 1.0, budget_s=1e-9) if isinstance(m, RobotPlan)]
    assert sorted(plans) == ["r0", "r1", "r2", "r3"] and not fleet.state.more_to_assign
    assert robots.passes == 2  # one round over four slices, and the step's late-robot shadows (once a step)
    fleet.submit(TaskRequest(id="t4", goal="5,5"), 0)  # a task queued after the round ended: a new round
    assert fleet.assign(0, 1000.0, 1.0) == [] and robots.passes > 1  # (nobody idle for it)


def test_a_task_put_while_a_round_is_under_way_joins_it_ahead_of_the_rounds_other_pairs():
    # a task put mid-round waited for the next round, at the next step: at 5,000 robots and 1 s
    # steps that was most of its put -> planned (p99 0.73-0.92 s)
    fleet = Fleet(grid_from_passable([[True] * 8 for _ in range(6)], name="open"))
    for i in range(5):
        assert fleet.announce(f"r{i}", f"{i},0", None, 0).ok
    for i in range(3):
        fleet.submit(TaskRequest(id=f"t{i}", goal=f"{i},5"), 0)
    first = [m.order_id for m in fleet.assign(0, 1000.0, 1.0, budget_s=1e-9) if isinstance(m, RobotPlan)]
    assert first == ["t0"] and fleet.state.more_to_assign  # the round goes on in the next slice
    fleet.submit(TaskRequest(id="late", goal="4,5"), 0)
    second = [m.order_id for m in fleet.assign(0, 1000.0, 1.0, budget_s=1e-9) if isinstance(m, RobotPlan)]
    assert second == ["late"]  # in this round, before t1 and t2
    assert fleet.tasks["late"].assigned == "r4"  # the idle robot nearest to its goal
    rest = [m.order_id for m in fleet.assign(0, 1000.0, 1.0) if isinstance(m, RobotPlan)]
    assert rest == ["t1", "t2"]


def test_a_round_that_went_through_its_pairs_is_kept_for_joining_tasks_as_long_as_the_daemon_says():
    # at 90 tasks a second, a new round on every wake (28 ms of passes at 5,000 robots each) was a
    # sixth of the daemon's time
    fleet = four_robots_with_a_task_each()
    fleet.assignment.round_reuse_s = 60.0
    fleet.assignment.round_reuse_from_robots = 0  # kept whatever the fleet's size
    fleet.state.robots = robots = _CountingRobots(fleet.state.robots)
    assert assert_plans(fleet.assign(0, 1000.0, 1.0)) == ["t0", "t1", "t2", "t3"]
    assert fleet.announce("r9", "7,0", None, 0).ok  # a robot more, free
    fleet.submit(TaskRequest(id="joins", goal="7,5"), 0)
    assert fleet.assignment.round_due_in() > 0
    passes = robots.passes
    assert assert_plans(fleet.assign(0, 1000.0, 1.0)) == []  # r9 is not in the kept round's pool
    assert robots.passes == passes  # and no new round was made
    fleet.assignment.round_reuse_s = 0.0  # the round is due
    assert fleet.assignment.round_due_in() == 0.0
    assert assert_plans(fleet.assign(0, 1000.0, 1.0)) == ["joins"] and robots.passes > passes


def test_in_a_small_fleet_a_round_is_not_kept_and_a_joining_task_gets_the_robot_freed_since():
    fleet = four_robots_with_a_task_each()
    fleet.assignment.round_reuse_s = 60.0  # as the daemon sets it; this fleet is under ROUND_REUSE_FROM_ROBOTS
    assert len(fleet.state.robots) < assignment.ROUND_REUSE_FROM_ROBOTS
    assert assert_plans(fleet.assign(0, 1000.0, 1.0)) == ["t0", "t1", "t2", "t3"]
    assert fleet.announce("r9", "7,0", None, 0).ok  # a robot more, free
    fleet.submit(TaskRequest(id="joins", goal="7,5"), 0)
    assert fleet.assignment.round_due_in() == 0.0
    assert assert_plans(fleet.assign(0, 1000.0, 1.0)) == ["joins"] and fleet.tasks["joins"].assigned == "r9"


def assert_plans(messages) -> list[str]:
    return sorted(m.order_id for m in messages if isinstance(m, RobotPlan))


def test_a_task_put_mid_round_waits_for_the_next_round_if_the_round_has_higher_priority_work():
    fleet = Fleet(grid_from_passable([[True] * 8 for _ in range(6)], name="open"))
    for i in range(4):
        assert fleet.announce(f"r{i}", f"{i},0", None, 0).ok
    for i in range(2):
        fleet.submit(TaskRequest(id=f"urgent{i}", goal=f"{i},5", priority=5), 0)
    fleet.assign(0, 1000.0, 1.0, budget_s=1e-9)
    fleet.submit(TaskRequest(id="routine", goal="3,5"), 0)
    second = [m.order_id for m in fleet.assign(0, 1000.0, 1.0, budget_s=1e-9) if isinstance(m, RobotPlan)]
    assert second == ["urgent1"]


def test_a_robot_lost_between_two_slices_of_a_round_is_not_planned_in_it():
    graph = grid_from_passable([[True] * 8 for _ in range(6)], name="open")
    fleet = Fleet(graph)
    for i in range(4):
        assert fleet.announce(f"r{i}", f"{i},0", None, 0).ok
    for i in range(3):
        fleet.submit(TaskRequest(id=f"t{i}", goal=f"{i},5"), 0)
    first = [m.robot for m in fleet.assign(0, 1000.0, 1.0, budget_s=1e-9) if isinstance(m, RobotPlan)]
    assert first == ["r0"] and fleet.state.more_to_assign
    fleet.set_alive("r1", False, 0)  # the robot nearest to t1's goal: its token vanished meanwhile
    rest = {m.robot: m.order_id for m in fleet.assign(0, 1000.0, 1.0) if isinstance(m, RobotPlan)}
    assert "r1" not in rest and sorted(rest.values()) == ["t1", "t2"]
    assert fleet.robots["r1"].task is None


def test_auto_takes_the_bound_on_large_grids_only():
    from chronofleet.shared.grid_bound import GRID_BOUND_STATES

    large = grid_from_passable([[True] * 100 for _ in range(90)], name="large")
    fleet = Fleet(large)
    assert fleet.state.space.state_count >= GRID_BOUND_STATES and fleet.state.heuristic == "grid-bound"
    assert fleet.state.space.lower_bound is not None
    assert large.compile().search_space(CostModel()).lower_bound is None  # other users keep the exact tables
    small = grid_from_passable([[True] * 10 for _ in range(10)], name="small")
    assert Fleet(small).state.heuristic == "exact"
