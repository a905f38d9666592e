"""The local repair of failed robots, the shortest-first order and the dense hand-over of reservation-dijkstra.

* On random small maps with many robots, a first pass with failures is repaired: every path in
  the repaired pass is still free in its table (the table refuses conflicts) and the audit finds
  nothing; with ``all_or_nothing`` the pass either plans every robot or is exactly as it was.
* ``shortest_first`` orders robots by their steps on the empty map, ties in input order.
* Dense instances go to lacam without a first pass, and the plan is sound.
"""

from __future__ import annotations

import random

from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st

from chronofleet.shared.audit import audit_plan, format_report
from chronofleet.shared.costs import CostModel
from chronofleet.shared.graph import grid_from_passable
from chronofleet.shared.planners import Agent, Problem, reservation_dijkstra
from chronofleet.shared.planners.local_repair import repair_failed
from chronofleet.shared.planners.results import build_plan
from chronofleet.shared.planners.safe_interval_search import default_search
from chronofleet.shared.planners.sequential import plan_in_order
from chronofleet.shared.reservations import ReservationTable


@st.composite
def crowded_grids(draw) -> Problem:
    """4-24 robots on a 4-9 cell grid with a quarter of the cells blocked: first passes fail often."""
    rng = random.Random(draw(st.integers(0, 2**32 - 1)))
    w, h = rng.randint(4, 9), rng.randint(4, 9)
    passable = [[rng.random() > 0.25 for _ in range(w)] for _ in range(h)]
    graph = grid_from_passable(passable)
    nodes = sorted(graph.nodes)
    assume(len(nodes) >= 8)
    k = rng.randint(4, min(24, len(nodes) // 2))
    starts, goals = rng.sample(nodes, k), rng.sample(nodes, k)
    return Problem(graph, [Agent(str(i), s, g) for i, (s, g) in enumerate(zip(starts, goals))],
                   CostModel(wp=rng.choice([0.0, 0.8])))


def reserved_again(problem: Problem, found) -> None:
    """Every path of ``found`` goes into a fresh table (which refuses any conflict)."""
    table = ReservationTable(problem.space.graph)
    for i, (path, _) in found.items():
        table.reserve(problem.agents[i].id, path)


@given(crowded_grids(), st.booleans())
@settings(deadline=None, max_examples=60, suppress_health_check=[HealthCheck.too_slow])
def test_the_repair_keeps_every_plan_sound(problem, all_or_nothing):
    search = default_search()
    order = reservation_dijkstra.shortest_first(problem)
    attempt = plan_in_order(problem, problem.space, order, set(), search, 20_000)
    assume(attempt.failed)
    before = {i: path for i, (path, _) in attempt.found.items()}
    failed_before = set(attempt.failed)
    attempt, counts = repair_failed(problem, attempt, search, 20_000, None, all_or_nothing=all_or_nothing)
    event(f"repaired {counts['repaired']} of {len(failed_before)}, undone {counts['undone']}")
    assert set(attempt.found) | set(attempt.failed) == set(range(len(problem.agents)))
    assert not set(attempt.found) & set(attempt.failed)
    assert set(attempt.failed) <= failed_before
    for i, (path, cost) in attempt.found.items():
        assert attempt.table.path_of(problem.agents[i].id) == path
    reserved_again(problem, attempt.found)
    if all_or_nothing and attempt.failed:
        assert {i: path for i, (path, _) in attempt.found.items()} == before
        assert set(attempt.failed) == failed_before
    if not attempt.failed:  # (robots left unplanned would stand on their starts in a plan document)
        plan = build_plan(problem, "repaired", {problem.agents[i].id: pc for i, pc in attempt.found.items()}, {}, {})
        report = audit_plan(problem.graph, plan.to_dict())
        assert report.ok, format_report(report)


def test_shortest_trips_go_first_ties_in_input_order():
    graph = grid_from_passable([[True] * 6])
    agents = [Agent("a", "0,0", "5,0"), Agent("b", "1,0", "2,0"), Agent("c", "4,0", "3,0"), Agent("d", "2,0", "4,0")]
    assert reservation_dijkstra.shortest_first(Problem(graph, agents)) == [1, 2, 3, 0]


def test_without_completion_the_papers_input_order_stays():
    graph = grid_from_passable([[True] * 6])
    agents = [Agent("a", "0,0", "5,0"), Agent("b", "1,0", "2,0")]
    assert reservation_dijkstra.plan(Problem(graph, agents), completion=False).stats["order"] == "input"
    assert reservation_dijkstra.plan(Problem(graph, agents)).stats["order"] == "shortest-first"


def test_a_dense_instance_goes_to_lacam_without_a_first_pass(monkeypatch):
    monkeypatch.setattr(reservation_dijkstra, "DENSE_FROM_ROBOTS", 4)
    rng = random.Random(5)
    graph = grid_from_passable([[True] * 6 for _ in range(5)])
    nodes = sorted(graph.nodes)
    starts, goals = rng.sample(nodes, 8), rng.sample(nodes, 8)  # 8 robots on 30 cells: 0.27 a node
    problem = Problem(graph, [Agent(str(i), s, g) for i, (s, g) in enumerate(zip(starts, goals))])
    plan = reservation_dijkstra.plan(problem)
    assert plan.stats["dense"] and plan.stats["completed_by"] == "lacam" and not plan.unplanned
    assert plan.stats["expansions"] == 0  # nobody was searched for alone
    assert plan.stats["completion"]["routes_from_pass"] == 0
    assert set(plan.stats["completion"]["tried"]) == {"shortest routes", "scatter"}
    assert plan.stats["completion"]["chosen_routes"] in plan.stats["completion"]["tried"]
    assert audit_plan(graph, plan.to_dict()).ok
    wide = grid_from_passable([[True] * 10 for _ in range(6)])  # 4 robots on 60 cells: 0.07 a node
    sparse = reservation_dijkstra.plan(Problem(wide, problem.agents[:4]))
    assert not sparse.stats["dense"]
