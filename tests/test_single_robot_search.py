"""The single-robot searches against reservations: optimal, conflict-free, and in agreement.

A brute-force dynamic programme over (state, step) is the ground truth; the time-expanded A*
(the readable model), the safe-interval search and its compiled twin must all match its cost.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from chronofleet.shared.costs import CostModel
from chronofleet.shared.graph import Graph, grid_from_passable
from chronofleet.shared.planners import compiled_search, safe_interval_search, space_time_search
from chronofleet.shared.reservations import ReservationConflict, ReservationTable, TimedPath
from tests.strategies import maps

SEARCHES = {"time-expanded": space_time_search.plan_robot, "safe-interval": safe_interval_search.plan_robot,
            "compiled safe-interval": compiled_search.plan_robot}
SAFE_INTERVAL_SEARCHES = (safe_interval_search.plan_robot, compiled_search.plan_robot)
"""The searches that take ``dwell``: the readable one and the compiled one."""


def brute_force_cost(space, table, robot, start, goal, horizon, dwell: int = 0):
    """Least cost to reach ``goal`` and park there by ``horizon``, by DP over every (state, step).

    With ``dwell`` the robot must stand that many steps on a node before each move, free of
    charge (the DP also tracks how long it has stood, up to ``dwell``).
    """
    S, INF = space.state_count, math.inf
    cost = [[[INF] * (dwell + 1) for _ in range(S)] for _ in range(horizon + 1)]
    cost[0][space.state(start)][0] = 0.0
    last = table.last_step_held_by_others(goal, robot)
    goal_from = last + 1 + table.gap if last >= 0 else 0
    if table.parked_by_other(goal, robot):
        return INF
    best = INF
    for t in range(horizon + 1):
        for s in range(S):
            for stood in range(dwell + 1):
                c = cost[t][s][stood]
                if c == INF:
                    continue
                u = space.state_node[s]
                if u == goal and t >= goal_from:
                    best = min(best, c)
                if t + 1 <= horizon and table.node_free(u, t + 1, robot):
                    waited = min(stood + 1, dwell)
                    charge = space.cost_model.wait_cost if stood >= dwell else 0.0
                    cost[t + 1][s][waited] = min(cost[t + 1][s][waited], c + charge)
                if stood < dwell:
                    continue
                for m in space.moves[s]:
                    depart, arrive = t + m.rotation, t + m.rotation + m.tau
                    if arrive > horizon:
                        continue
                    if not all(table.node_free(u, x, robot) for x in range(t + 1, depart + 1)):
                        continue
                    if not all(table.lane_free(m.lane, x, robot) for x in range(depart, arrive)):
                        continue
                    if not table.node_free(m.target, arrive, robot):
                        continue
                    cost[arrive][m.next_state][0] = min(cost[arrive][m.next_state][0], c + m.cost)
    return best


def random_walk(space, rng, start: int, steps: int) -> TimedPath:
    """A wandering robot (waits and moves) used to fill the table with obstacles."""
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
    return TimedPath(0, positions)


def fill_table(space, seed: int, others: int, avoid: set[int], gap: int = 0) -> ReservationTable:
    """Reserve a few random, mutually conflict-free wandering robots (skipping clashing walks)."""
    rng = np.random.default_rng(seed)
    table = ReservationTable(space.graph, gap=gap)
    V = space.graph.node_count
    candidates = [n for n in range(V) if n not in avoid]
    for i in range(others):
        if not candidates:
            break
        start = candidates[int(rng.integers(len(candidates)))]
        walk = random_walk(space, rng, start, int(rng.integers(2, 12)))
        try:
            table.reserve(f"other{i}", walk, park=bool(rng.random() < 0.3))
        except ReservationConflict:
            continue
    return table


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(graph=maps(), seed=st.integers(0, 10_000), others=st.integers(0, 4),
       wp=st.sampled_from([0.0, 0.8]), rotation=st.sampled_from([0, 0, 1]), gap=st.sampled_from([0, 1]))
def test_searches_match_brute_force(graph: Graph, seed: int, others: int, wp: float, rotation: int, gap: int):
    compiled = graph.compile()
    V = compiled.node_count
    rng = np.random.default_rng(seed)
    start, goal = int(rng.integers(V)), int(rng.integers(V))
    space = compiled.search_space(CostModel(wd=0.2, wp=wp, rotation_steps=rotation))
    table = fill_table(space, seed, others, avoid={start}, gap=gap)
    assume(table.node_free(start, 0, "me"))  # another robot already stands on the start
    horizon = 18
    expected = brute_force_cost(space, table, "me", start, goal, horizon)
    for name, search in SEARCHES.items():
        result = search(space, table, "me", start, goal, horizon=horizon, expansion_budget=10**6)
        if expected == math.inf:
            assert not result.ok, f"{name} found a path the brute force says does not exist"
            assert result.reason
            continue
        assert result.ok, f"{name} failed ({result.reason}) but brute force found cost {expected}"
        assert result.cost == pytest.approx(expected, abs=1e-9), name
        check_path_is_free(space, table, result.path, start, goal, result.cost)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(graph=maps(), seed=st.integers(0, 10_000), others=st.integers(0, 4), dwell=st.integers(1, 3),
       gap=st.sampled_from([0, 1]))
def test_a_paced_robot_stands_before_every_move_at_the_least_cost(graph: Graph, seed: int, others: int,
                                                                    dwell: int, gap: int):
    """``dwell`` (a slow robot planned at its pace): the safe-interval search still finds the
    brute-force optimum, and its path stands ``dwell`` steps on a node before every move."""
    compiled = graph.compile()
    V = compiled.node_count
    rng = np.random.default_rng(seed)
    start, goal = int(rng.integers(V)), int(rng.integers(V))
    space = compiled.search_space(CostModel(wd=0.2, wp=0.8))
    table = fill_table(space, seed, others, avoid={start}, gap=gap)
    assume(table.node_free(start, 0, "me"))  # another robot already stands on the start
    horizon = 24
    expected = brute_force_cost(space, table, "me", start, goal, horizon, dwell=dwell)
    for search in SAFE_INTERVAL_SEARCHES:
        result = search(space, table, "me", start, goal, horizon=horizon, expansion_budget=10**6, dwell=dwell)
        if expected == math.inf:
            assert not result.ok and result.reason
            continue
        assert result.ok, f"failed ({result.reason}) but brute force found cost {expected}"
        assert result.cost == pytest.approx(expected, abs=1e-9)
        check_path_is_free(space, table, result.path, start, goal, result.cost)
        positions, stood = result.path.positions, 0
        for here, there in zip(positions, positions[1:]):
            if here == there:
                stood += here < V  # standing on a node (not the steps along a long edge)
                continue
            if here < V:  # leaving a node
                assert stood >= dwell, f"moved on after standing {stood} < {dwell} steps: {positions}"
            stood = 0


def test_a_paced_robot_fills_a_late_goal_with_free_dwell_steps_rather_than_paid_waits():
    """Regression (hypothesis found it on a random graph): the goal is held until step 5, and a
    robot with ``dwell=1`` is cheaper driving there and back, two steps a move, than waiting.

    On the path b - a - g - h the robot starts on a; A stands on g for steps 0..5 and then parks
    on h.  Waiting on a and moving at step 5 costs 1 free step, 4 paid waits and 1 move: 1.0.
    Going a -> b -> a -> g costs 3 moves and no waiting (each move comes after its free dwell
    step): 0.6.  The search once priced every step before the goal frees at a full wait in its
    lower bound (6 x 0.2 = 1.2 from the start), so it never looked at the 0.6 path.
    """
    g = Graph()
    for i, name in enumerate(("b", "a", "g", "h")):
        g.add_node(name, i, 0)
    g.add_edge("b", "a")
    g.add_edge("a", "g")
    g.add_edge("g", "h")
    compiled = g.compile()
    idx = compiled.node_index
    space = compiled.search_space(CostModel(wd=0.2, wp=0.0))
    table = ReservationTable(compiled)
    table.reserve("A", TimedPath(0, [idx["g"]] * 6 + [idx["h"]]))
    horizon = 24
    expected = brute_force_cost(space, table, "me", idx["a"], idx["g"], horizon, dwell=1)
    assert expected == pytest.approx(0.6)
    for search in SAFE_INTERVAL_SEARCHES:
        result = search(space, table, "me", idx["a"], idx["g"], horizon=horizon, dwell=1)
        assert result.ok and result.cost == pytest.approx(expected)
        assert [compiled.node_ids[p] for p in result.path.positions] == ["a", "a", "b", "b", "a", "a", "g"]
        check_path_is_free(space, table, result.path, idx["a"], idx["g"], result.cost)


def test_dwell_is_at_least_zero():
    space = grid_from_passable(np.ones((1, 3), dtype=bool)).compile().search_space(CostModel())
    for search in SAFE_INTERVAL_SEARCHES:
        with pytest.raises(ValueError, match="dwell"):
            search(space, ReservationTable(space.graph), "me", 0, 2, dwell=-1)


def check_path_is_free(space, table, path: TimedPath, start: int, goal: int, cost: float):
    """The path starts and ends right, uses only free node- and lane-steps, and costs what it says."""
    assert path.positions[0] == start and path.positions[-1] == goal
    for kind, idx, t in table.occupancy(path):
        free = table.node_free(idx, t, "me") if kind == "node" else table.lane_free(idx, t, "me")
        assert free, f"{kind} {idx} at step {t} is held by someone else"
    last = table.last_step_held_by_others(goal, "me")
    assert last < 0 or last + table.gap < path.last_step
    table.reserve("me", path)  # the table's own check agrees
    table.release("me")
    assert cost >= 0


def test_waiting_for_a_crossing_robot():
    """Two robots cross on a plus-shaped junction: the later one waits one step, no more."""
    passable = [[False, True, False], [True, True, True], [False, True, False]]
    graph = grid_from_passable(passable)
    compiled = graph.compile()
    idx = compiled.node_index
    space = compiled.search_space(CostModel(wd=1.0, wp=0.0))
    table = ReservationTable(compiled)
    # robot A goes 1,0 -> 1,1 -> 1,2 (top to bottom)
    table.reserve("A", TimedPath(0, [idx["1,0"], idx["1,1"], idx["1,2"]]))
    for search in SEARCHES.values():
        result = search(space, table, "B", idx["0,1"], idx["2,1"])
        assert result.ok
        names = [compiled.node_ids[p] for p in result.path.positions]
        assert names == ["0,1", "0,1", "1,1", "2,1"]
        assert result.cost == pytest.approx(3.0)  # two moves and one wait


def test_goal_taken_by_a_parked_robot_fails_fast_with_reason():
    graph = grid_from_passable([[True, True, True]])
    compiled = graph.compile()
    idx = compiled.node_index
    table = ReservationTable(compiled)
    table.park("A", idx["2,0"], 0)
    space = compiled.search_space(CostModel())
    for search in SEARCHES.values():
        result = search(space, table, "B", idx["0,0"], idx["2,0"])
        assert not result.ok and "parked" in result.reason and result.expansions == 0


def test_unreachable_goal_on_one_way_lane():
    g = Graph()
    for i, x in enumerate((0, 1, 2)):
        g.add_node(f"n{i}", x, 0)
    g.add_edge("n0", "n1", two_way=False)
    g.add_edge("n1", "n2", two_way=False)
    compiled = g.compile()
    space = compiled.search_space(CostModel())
    table = ReservationTable(compiled)
    for search in SEARCHES.values():
        result = search(space, table, "r", compiled.node_index["n2"], compiled.node_index["n0"])
        assert not result.ok and "cannot be reached" in result.reason


def test_long_edge_is_held_for_every_step_of_its_traversal():
    """A lane of length 2.5 takes 3 steps: a robot going the other way waits until it is clear."""
    g = Graph()
    g.add_node("a", 0, 0)
    g.add_node("b", 2.5, 0)
    g.add_node("c", 3.5, 0)
    g.add_node("d", 2.5, 1)
    g.add_edge("a", "b", 2.5)
    g.add_edge("b", "c", 1.0)
    g.add_edge("b", "d", 1.0)
    compiled = g.compile()
    idx = compiled.node_index
    V = compiled.node_count
    ab = compiled.edge_index[(idx["a"], idx["b"])]
    table = ReservationTable(compiled)
    # A drives a -> b over steps 0..2, is on b at 3 and parks on c from 4
    table.reserve("A", TimedPath(0, [idx["a"], V + ab, V + ab, idx["b"], idx["c"]]))
    space = compiled.search_space(CostModel(wd=1.0, wp=0.0, w_wait=0.5))
    for search in SEARCHES.values():
        result = search(space, table, "B", idx["d"], idx["a"])
        assert result.ok
        check_path_is_free(space, table, result.path, idx["d"], idx["a"], result.cost)
        names = [compiled.node_ids[p] if p < V else compiled.edge_names[p - V] for p in result.path.positions]
        # the lane b-a is A's until step 2 and b is A's at step 3: B leaves b at step 4
        assert names == ["d", "d", "d", "d", "b", "b->a", "b->a", "a"]
        assert result.cost == pytest.approx(1.0 + 2.5 + 3 * 0.5)


def test_rotation_steps_make_a_turning_robot_stand_still():
    passable = [[True, True], [False, True]]
    graph = grid_from_passable(passable)
    compiled = graph.compile()
    idx = compiled.node_index
    space = compiled.search_space(CostModel(wd=1.0, wp=0.0, rotation_steps=2))
    table = ReservationTable(compiled)
    for search in SEARCHES.values():
        result = search(space, table, "r", idx["0,0"], idx["1,1"])
        names = [compiled.node_ids[p] for p in result.path.positions]
        # east, then a 90-degree turn (2 steps standing on 1,0), then south
        assert names == ["0,0", "1,0", "1,0", "1,0", "1,1"]
        assert result.cost == pytest.approx(4.0)


def test_reservation_table_refuses_conflicts_and_releases():
    graph = grid_from_passable([[True, True, True]])
    compiled = graph.compile()
    idx = compiled.node_index
    table = ReservationTable(compiled)
    table.reserve("A", TimedPath(0, [idx["0,0"], idx["1,0"]]))
    assert table.node_holder_at(idx["1,0"], 1) == "A"
    assert table.node_holder_at(idx["1,0"], 99) == "A"  # parked
    lane = int(compiled.edge_lane[compiled.edge_index[(idx["0,0"], idx["1,0"])]])
    assert table.lane_holder_at(lane, 0) == "A"
    with pytest.raises(ReservationConflict, match="swap|holds it"):
        table.reserve("B", TimedPath(0, [idx["1,0"], idx["0,0"]]))  # would swap
    assert "B" not in table.robots  # nothing half-reserved
    assert table.timeline() == {"A": (0, ["0,0", "1,0"])}
    table.release("A")
    assert table.node_holder_at(idx["1,0"], 1) is None and not table.parked
    table.reserve("B", TimedPath(0, [idx["1,0"], idx["0,0"]]))


def test_scipy_heuristic_equals_the_readable_backward_dijkstra():
    passable = [[True] * 6 for _ in range(5)]
    passable[2][1:5] = [False] * 4
    graph = grid_from_passable(passable)
    compiled = graph.compile()
    space = compiled.search_space(CostModel())
    for goal in (0, 7, compiled.node_count - 1):
        fast = space.cost_to_go(goal)
        slow = space.cost_to_go_reference(goal)
        assert np.allclose(fast, slow, atol=1e-6)


def test_no_following_keeps_a_step_between_robots():
    """With gap=1 a robot may not enter a node the step after another robot left it."""
    graph = grid_from_passable([[True, True, True, True]])
    compiled = graph.compile()
    idx = compiled.node_index
    table = ReservationTable(compiled, gap=1)
    # A drives 1,0 -> 2,0 -> 3,0 (leaving 1,0 at step 0, 2,0 at step 1)
    table.reserve("A", TimedPath(0, [idx["1,0"], idx["2,0"], idx["3,0"]]))
    space = compiled.search_space(CostModel(wd=1.0, wp=0.0))
    for search in SEARCHES.values():
        result = search(space, table, "B", idx["0,0"], idx["2,0"])
        names = [compiled.node_ids[p] for p in result.path.positions]
        # without the gap B could be on 1,0 at step 1; with it, one step later
        assert names == ["0,0", "0,0", "1,0", "2,0"], names
        assert table.node_free(idx["1,0"], 1, "B") is False
