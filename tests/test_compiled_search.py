"""The compiled safe-interval search against its model, the readable one, on tables that change.

The readable search (:mod:`chronofleet.shared.planners.safe_interval_search`) is the judge: on random maps and
random histories of a reservation table (robots reserving, releasing, parking, being truncated
and forgotten, the planned robot itself holding steps) the compiled search must return a path of
the same cost, or fail as the readable one does, and every path it returns must be free in the
table.  The table's sorted arrays (:mod:`chronofleet.shared.reservation_index`), which the compiled search
reads, are kept up to date by those changes and must say what the table's dicts say.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from chronofleet.shared.costs import CostModel
from chronofleet.shared.graph import Graph, grid_from_passable
from chronofleet.shared.planners import compiled_search, reservation_dijkstra, safe_interval_search
from chronofleet.shared.planners.problem import Agent, Problem
from chronofleet.shared.reservations import ReservationConflict, ReservationTable, TimedPath
from tests.strategies import maps


def wander(space, rng, start: int, first_step: int, steps: int) -> TimedPath:
    """A robot that waits and moves at random from ``start`` (obstacles for the searches)."""
    V = space.graph.node_count
    positions, state = [start], space.state(start)
    while len(positions) < steps:
        moves = space.moves[state]
        if not moves or rng.random() < 0.3:
            positions.append(positions[-1])
            continue
        m = moves[int(rng.integers(len(moves)))]
        positions.extend([V + m.edge] * (m.tau - 1) + [m.target])
        state = m.next_state
    return TimedPath(first_step, positions)


def random_history(space, table: ReservationTable, rng, changes: int, me_holds: bool) -> None:
    """Apply random changes to ``table`` the way the planners and the fleet make them."""
    V = space.graph.node_count
    robots = [f"r{i}" for i in range(5)]
    for _ in range(changes):
        robot = robots[int(rng.integers(len(robots)))]
        action = rng.random()
        try:
            if action < 0.5:
                table.release(robot)
                path = wander(space, rng, int(rng.integers(V)), int(rng.integers(0, 4)), int(rng.integers(1, 14)))
                table.reserve(robot, path, park=bool(rng.random() < 0.4))
            elif action < 0.65:
                table.release(robot)
            elif action < 0.75:
                table.truncate(robot, int(rng.integers(0, 8)))
            elif action < 0.85:
                table.forget_before(int(rng.integers(0, 4)), robot if rng.random() < 0.5 else None)
            elif action < 0.92:
                table.park(robot, int(rng.integers(V)), int(rng.integers(0, 10)))
            else:
                saved = table.snapshot(robot)
                table.release(robot)
                table.put_back(robot, *saved)
        except ReservationConflict:
            continue
    if me_holds:  # the planned robot's own steps never block it
        try:
            table.reserve("me", wander(space, rng, int(rng.integers(V)), 0, int(rng.integers(1, 8))), park=False)
        except ReservationConflict:
            pass


def assert_index_matches_table(table: ReservationTable) -> None:
    """The sorted arrays hold exactly the dicts' node-steps and lane-steps, with their holders."""
    index = table.index()
    for pool, holder_of, size in ((index.nodes, table.node_holder, table.graph.node_count),
                                  (index.lanes, table.lane_holder, table.lane_count)):
        held = {}
        for key in range(size):
            o, c = int(pool.offset[key]), int(pool.count[key])
            steps = pool.steps[o:o + c]
            assert list(steps) == sorted(steps), "a slot's steps are not sorted"
            for t, h in zip(steps, pool.holders[o:o + c]):
                held[int(t) * size + key] = int(h)
        assert held == {k: index.robot_number(r) for k, r in holder_of.items()}


def assert_free_for(space, table: ReservationTable, path: TimedPath, robot: str, start: int, goal: int,
                    start_step: int, park: bool) -> None:
    """``path`` starts and ends right and uses no node-step or lane-step another robot holds."""
    assert path.first_step == start_step and path.positions[0] == start and path.positions[-1] == goal
    for kind, idx, t in table.occupancy(path):
        free = table.node_free(idx, t, robot) if kind == "node" else table.lane_free(idx, t, robot)
        assert free, f"{kind} {idx} at step {t} is held by another robot"
    if park:
        last = table.last_step_held_by_others(goal, robot)
        assert last < 0 or last + table.gap < path.last_step
        assert table.parked_by_other(goal, robot) is None


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(graph=maps(), seed=st.integers(0, 100_000), changes=st.integers(0, 25), gap=st.sampled_from([0, 1]),
       wp=st.sampled_from([0.0, 0.8]), rotation=st.sampled_from([0, 0, 1]), dwell=st.sampled_from([0, 0, 1, 2]),
       me_holds=st.booleans(), park=st.sampled_from([True, True, False]))
def test_compiled_search_costs_what_the_readable_one_costs(graph: Graph, seed: int, changes: int, gap: int,
                                                            wp: float, rotation: int, dwell: int,
                                                            me_holds: bool, park: bool):
    compiled = graph.compile()
    space = compiled.search_space(CostModel(wd=0.2, wp=wp, rotation_steps=rotation))
    rng = np.random.default_rng(seed)
    table = ReservationTable(compiled, gap=gap)
    if rng.random() < 0.5:
        table.index()  # built now and kept up to date by the changes (else built from the dicts later)
    random_history(space, table, rng, changes, me_holds)
    V = compiled.node_count
    for _ in range(3):
        start, goal, start_step = int(rng.integers(V)), int(rng.integers(V)), int(rng.integers(0, 3))
        options = dict(start_step=start_step, expansion_budget=20_000, park_at_goal=park, dwell=dwell)
        if rng.random() < 0.5:
            options["horizon"] = int(rng.integers(start_step, 30))
        expected = safe_interval_search.plan_robot(space, table, "me", start, goal, **options)
        found = compiled_search.plan_robot(space, table, "me", start, goal, **options)
        assert found.ok == expected.ok, (found.reason, expected.reason)
        assert found.reason == expected.reason
        if found.ok:
            assert found.cost == pytest.approx(expected.cost, abs=1e-9)
            assert_free_for(space, table, found.path, "me", start, goal, start_step, park)
    assert_index_matches_table(table)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 100_000), robots=st.integers(2, 12), gap=st.sampled_from([0, 1]))
def test_one_pass_of_robots_has_the_same_sum_of_costs_either_way(seed: int, robots: int, gap: int):
    """Robots planned one after another, each reserving its path: the same costs robot by robot."""
    rng = np.random.default_rng(seed)
    passable = rng.random((6, 8)) > 0.2
    graph = grid_from_passable(passable.tolist())
    compiled = graph.compile()
    space = compiled.search_space(CostModel(wd=0.2, wp=0.8))
    nodes = rng.permutation(compiled.node_count)
    robots = min(robots, compiled.node_count // 2)
    tables = {name: ReservationTable(compiled, gap=gap) for name in ("readable", "compiled")}
    searches = {"readable": safe_interval_search.plan_robot, "compiled": compiled_search.plan_robot}
    for i in range(robots):
        start, goal = int(nodes[2 * i]), int(nodes[2 * i + 1])
        results = {name: searches[name](space, tables[name], f"r{i}", start, goal) for name in searches}
        assert results["readable"].ok == results["compiled"].ok
        if results["readable"].ok:
            assert results["compiled"].cost == pytest.approx(results["readable"].cost, abs=1e-9)
            for name, table in tables.items():
                table.reserve(f"r{i}", results[name].path)
    assert_index_matches_table(tables["compiled"])


def test_the_planners_search_is_chosen_by_the_environment(monkeypatch):
    monkeypatch.delenv(safe_interval_search.SEARCH_ENV, raising=False)
    assert safe_interval_search.default_search() is compiled_search.plan_robot
    monkeypatch.setenv(safe_interval_search.SEARCH_ENV, "readable")
    assert safe_interval_search.default_search() is safe_interval_search.plan_robot
    monkeypatch.setenv(safe_interval_search.SEARCH_ENV, "fast")
    with pytest.raises(ValueError, match="CHRONOFLEET_SEARCH must be 'compiled' or 'readable', got 'fast'"):
        safe_interval_search.default_search()


def test_reservation_dijkstra_plans_the_same_either_way(monkeypatch):
    """The planner's result does not depend on which search it runs (same paths, same costs)."""
    graph = grid_from_passable(np.ones((5, 6), dtype=bool).tolist())
    ids = list(graph.nodes)
    agents = [Agent(f"a{i}", ids[i], ids[-1 - 2 * i]) for i in range(6)]
    plans = {}
    for choice in ("readable", "compiled"):
        monkeypatch.setenv(safe_interval_search.SEARCH_ENV, choice)
        plans[choice] = reservation_dijkstra.plan(Problem(graph, agents, CostModel()), completion=False)
    assert not plans["compiled"].unplanned
    def paths(plan):
        return {r.id: (r.path, r.cost) for r in plan.robots}

    assert paths(plans["compiled"]) == paths(plans["readable"])
