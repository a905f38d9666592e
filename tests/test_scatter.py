"""Routes of few crossings (shared/planners/scatter.py) and lacam following them.

* On random grids every route runs from the robot's start to its goal along edges of the map,
  visits no node twice, and is at most MARGIN steps longer than the robot's shortest route; a
  robot whose goal cannot be reached gets none.
* Two robots bound past each other round a block take opposite sides (no meeting); two robots
  on each other's goal do not swap along the edge between them while a detour is in the margin.
* lacam with scatter stays sound and complete: it solves what it solves without, every plan
  passes the audit.
"""

from __future__ import annotations

import random

import numpy as np
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from chronofleet.shared.costs import CostModel
from chronofleet.shared.graph import grid_from_passable, grid_node_id
from chronofleet.shared.planners import Agent, Problem, lacam
from chronofleet.shared.planners.joint_steps import JointSteps
from chronofleet.shared.planners.local_repair import node_neighbours
from chronofleet.shared.planners.scatter import MARGIN, scatter_routes
from tests.test_lacam import assert_plan_is_sound


@st.composite
def grid_robots(draw) -> Problem:
    rng = random.Random(draw(st.integers(0, 2**32 - 1)))
    w, h = rng.randint(3, 10), rng.randint(3, 10)
    passable = [[rng.random() > 0.25 for _ in range(w)] for _ in range(h)]
    graph = grid_from_passable(passable)
    nodes = sorted(graph.nodes)
    assume(len(nodes) >= 4)
    k = rng.randint(2, min(30, len(nodes) // 2))
    starts, goals = rng.sample(nodes, k), rng.sample(nodes, k)
    return Problem(graph, [Agent(str(i), s, g) for i, (s, g) in enumerate(zip(starts, goals))], CostModel())


def routes_of(problem: Problem, seed: int = 0):
    model = JointSteps(problem.space)
    neighbours = node_neighbours(problem.space.graph)
    starts = [problem.start_index(a) for a in problem.agents]
    goals = [problem.goal_index(a) for a in problem.agents]
    tables = [model.steps_to_go(g) for g in goals]
    routes, stats = scatter_routes(neighbours, tables, starts, goals, seed=seed, budget_s=5.0)
    return routes, stats, neighbours, tables, starts, goals


@given(grid_robots(), st.integers(0, 100))
@settings(deadline=None, max_examples=60, suppress_health_check=[HealthCheck.too_slow])
def test_routes_are_walks_to_the_goal_within_the_margin(problem, seed):
    routes, stats, neighbours, tables, starts, goals = routes_of(problem, seed)
    for route, s, g, d in zip(routes, starts, goals, tables):
        if not np.isfinite(d[s]):
            assert route == []
            continue
        assert route[0] == s and route[-1] == g
        assert len(set(route)) == len(route)
        assert all(b in neighbours[a] for a, b in zip(route, route[1:]))
        assert len(route) - 1 <= d[s] + MARGIN
    assert stats["sweeps"] >= 1 and stats["meetings"] >= 0


def test_two_robots_bound_past_each_other_take_different_ways():
    """A ring of 8 cells round a block: robots going to each other's side meet on the shortest
    way; with scatter they go round opposite sides."""
    passable = [[True, True, True], [True, False, True], [True, True, True]]
    graph = grid_from_passable(passable)
    agents = [Agent("a", grid_node_id(0, 0), grid_node_id(2, 2)), Agent("b", grid_node_id(2, 2), grid_node_id(0, 0))]
    problem = Problem(graph, agents)
    routes, stats, *_ = routes_of(problem)
    assert stats["meetings"] == 0
    assert set(routes[0][1:-1]).isdisjoint(routes[1][1:-1])


def test_two_robots_on_each_others_goal_do_not_swap_along_their_edge():
    """Side by side on a ring of 8 cells, each on the other's goal: their shortest routes meet on
    no node but swap along the edge between them, which counts as a meeting (as in LaCAM3); one
    of them goes round the ring (7 steps, within the margin) instead."""
    passable = [[True, True, True], [True, False, True], [True, True, True]]
    graph = grid_from_passable(passable)
    agents = [Agent("a", grid_node_id(0, 0), grid_node_id(1, 0)), Agent("b", grid_node_id(1, 0), grid_node_id(0, 0))]
    routes, stats, *_ = routes_of(Problem(graph, agents))
    a, b = routes
    assert stats["meetings"] == 0
    assert not any(a[t] == b[t + 1] and a[t + 1] == b[t] for t in range(min(len(a), len(b)) - 1))
    assert sorted([len(a) - 1, len(b) - 1]) == [1, 7]


@given(grid_robots())
@settings(deadline=None, max_examples=30, suppress_health_check=[HealthCheck.too_slow])
def test_lacam_with_scatter_is_sound_and_complete(problem):
    plain = lacam.plan(problem, time_limit=10, refine_time=0)
    assume(plain.stats["outcome"] != "timed out")
    scattered = lacam.plan(problem, time_limit=20, refine_time=0, scatter=1.0)
    assert_plan_is_sound(problem, scattered, 0)
    if not plain.unplanned:
        assert not scattered.unplanned, scattered.stats["outcome"]
        assert "scatter" in scattered.stats
    if plain.stats["outcome"] == "exhausted":
        assert scattered.stats["outcome"] == "exhausted"
