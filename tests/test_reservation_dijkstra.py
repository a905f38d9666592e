"""The paper's method end to end: plans pass the independent audit, failures never collide."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from chronofleet.files.maps import load_map, load_scen
from chronofleet.shared.audit import audit_plan
from chronofleet.shared.costs import CostModel
from chronofleet.shared.graph import Graph, grid_from_passable
from chronofleet.shared.planners import Agent, Problem, ProblemError, reservation_dijkstra
from tests.strategies import maps

MAPS = Path(__file__).resolve().parent.parent / "maps"


def random_problem(graph: Graph, seed: int, k: int, cost: CostModel) -> Problem | None:
    nodes = list(graph.nodes)
    if len(nodes) < 2 * k:
        return None
    rng = np.random.default_rng(seed)
    picks = rng.permutation(len(nodes))[: 2 * k]
    agents = [Agent(str(i), nodes[picks[2 * i]], nodes[picks[2 * i + 1]]) for i in range(k)]
    return Problem(graph, agents, cost)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(graph=maps(), seed=st.integers(0, 10_000), k=st.integers(1, 6),
       wp=st.sampled_from([0.0, 0.8]), rotation=st.sampled_from([0, 0, 1]), gap=st.sampled_from([0, 1]))
def test_every_plan_passes_the_audit(graph: Graph, seed: int, k: int, wp: float, rotation: int, gap: int):
    problem = random_problem(graph, seed, k, CostModel(wd=0.2, wp=wp, rotation_steps=rotation))
    assume(problem is not None)  # too few free cells for k robots
    plan = reservation_dijkstra.plan(problem, expansion_budget=20_000, gap=gap)
    report = audit_plan(graph, plan.to_dict())
    assert report.ok, report.findings
    if gap:
        assert not following_moves(plan.to_dict())
    assert len(plan.robots) + len(plan.unplanned) == k
    assert [r.id for r in plan.robots] == [a.id for a in problem.agents if a.id in {r.id for r in plan.robots}]
    for u in plan.unplanned:
        assert u.reason


def following_moves(doc) -> list[tuple[str, str, int]]:
    """(follower, leader, step) wherever a robot is on a node the step after another robot was.

    Written here from the plan text alone, like the audit, to check the planner's gap=1 rule.
    """
    paths = [(r["id"], r["path"]) for r in doc["robots"]] + [(u["id"], [u["start"]]) for u in doc["unplanned"]]
    horizon = max(len(p) for _, p in paths)
    at = {}
    for rid, path in paths:
        for t in range(horizon):
            position = path[min(t, len(path) - 1)]
            if "->" not in position:
                at.setdefault((position, t), set()).add(rid)
    found = []
    for (position, t), robots in at.items():
        for other in at.get((position, t - 1), ()):
            for rid in robots - {other}:
                found.append((rid, other, t))
    return found


def test_single_robot_cost_is_its_free_optimum():
    graph = load_map(MAPS / "warehouse-small.yaml")
    nodes = list(graph.nodes)
    problem = Problem(graph, [Agent("solo", nodes[0], nodes[-1])])
    plan = reservation_dijkstra.plan(problem)
    space = problem.space
    free = space.free_path_cost(space.state(problem.start_index(problem.agents[0])), problem.goal_index(problem.agents[0]))
    assert plan.robots[0].cost == pytest.approx(free)


def test_figure1_routes_are_conflict_free():
    """The paper's Figure 1 example: four robots, B->N, L->Q, E->P, M->R."""
    graph = load_map(MAPS / "figure1.yaml")
    agents = [Agent("Robot1", "B", "N"), Agent("Robot2", "L", "Q"), Agent("Robot3", "E", "P"), Agent("Robot4", "M", "R")]
    plan = reservation_dijkstra.plan(Problem(graph, agents))
    assert len(plan.robots) == 4 and not plan.unplanned
    report = audit_plan(graph, plan.to_dict())
    assert report.ok, report.findings


def test_first_50_scen_agents_on_the_movingai_warehouse():
    """The issue's acceptance case: 50 robots of a random scen, all planned, audit clean."""
    graph = load_map(MAPS / "warehouse-10-20-10-2-1.map")
    rows = load_scen(MAPS / "warehouse-10-20-10-2-1-random-1.scen", 50)
    plan = reservation_dijkstra.plan(Problem(graph, [Agent(str(i), r.start, r.goal) for i, r in enumerate(rows)]))
    assert len(plan.robots) == 50
    assert audit_plan(graph, plan.to_dict()).ok


def test_reordering_rescues_a_robot_boxed_in_by_an_earlier_one():
    """Robot 0's shortest route runs through robot 1's dead end; planning 1 first solves both.

    Corridor 0,0 .. 4,0 with a dead-end pocket 2,1 below the middle cell.  Robot 1 sits in the
    pocket and must get to 4,0; robot 0, planned first, would park on the pocket's exit at step 1
    and shut robot 1 in for ever.
    """
    passable = [[True, True, True, True, True], [False, False, True, False, False]]
    graph = grid_from_passable(passable)
    agents = [Agent("0", "1,0", "2,0"), Agent("1", "2,1", "4,0")]
    plan = reservation_dijkstra.plan(Problem(graph, agents, CostModel(wd=1.0, wp=0.0)), completion=False)
    assert {r.id for r in plan.robots} == {"0", "1"}
    assert plan.stats["attempts"] == 2
    assert audit_plan(graph, plan.to_dict()).ok


def test_with_completion_a_few_failed_robots_are_rescued_by_the_local_repair():
    """At most RETRY_FAILED_SHARE of the robots failed (here one of two): the local repair plans
    it by planning the robot in its way again, before any retry or hand-over."""
    passable = [[True, True, True, True, True], [False, False, True, False, False]]
    graph = grid_from_passable(passable)
    agents = [Agent("0", "1,0", "2,0"), Agent("1", "2,1", "4,0")]
    plan = reservation_dijkstra.plan(Problem(graph, agents, CostModel(wd=1.0, wp=0.0)))
    assert {r.id for r in plan.robots} == {"0", "1"} and not plan.unplanned
    assert plan.stats["local_repair"]["repaired"] == 1 and plan.stats["local_repair"]["undone"] == 0
    assert plan.stats["attempts"] == 1 and "completed_by" not in plan.stats
    assert audit_plan(graph, plan.to_dict()).ok


def test_with_completion_what_the_repair_leaves_goes_to_the_ordered_retry(monkeypatch):
    """Without a group that helps (no group sizes), the repair changes nothing and the ordered
    retry runs before any hand-over, and plans them all."""
    from chronofleet.shared.planners import local_repair

    monkeypatch.setattr(local_repair, "GROUP_SIZES", ())
    passable = [[True, True, True, True, True], [False, False, True, False, False]]
    graph = grid_from_passable(passable)
    agents = [Agent("0", "1,0", "2,0"), Agent("1", "2,1", "4,0")]
    plan = reservation_dijkstra.plan(Problem(graph, agents, CostModel(wd=1.0, wp=0.0)))
    assert {r.id for r in plan.robots} == {"0", "1"} and not plan.unplanned
    assert plan.stats["local_repair"]["repaired"] == 0
    assert plan.stats["attempts"] == 2 and "completed_by" not in plan.stats
    assert audit_plan(graph, plan.to_dict()).ok


def two_pockets_and_a_far_robot() -> Problem:
    """Two copies of :func:`pocket_problem` side by side and one robot far away: the first
    attempt fails one robot in each pocket (two failures: more than 1 % of 5 robots)."""
    rows = [[True, True, True, True, False, True, True, True, True, False, True, True, True],
            [True, False, True, False, False, True, False, True, False, False, True, True, True]]
    graph = grid_from_passable(rows)
    return Problem(graph, [Agent("0", "2,1", "0,0"), Agent("1", "1,0", "2,0"),
                           Agent("2", "7,1", "5,0"), Agent("3", "6,0", "7,0"), Agent("far", "10,0", "12,1")])


def test_with_completion_too_many_failures_hand_over_to_lacam_at_once():
    """The hand-over rule: once more than RETRY_FAILED_SHARE of the robots failed, the first
    attempt gives up on the rest (the far robot is never searched for) and lacam plans everyone,
    with no ordered retry."""
    problem = two_pockets_and_a_far_robot()
    plan = reservation_dijkstra.plan(problem)
    assert not plan.unplanned and plan.stats["completed_by"] == "lacam"
    assert plan.stats["attempts"] == 1
    assert plan.stats["first_attempt_gave_up_on"] == 1
    assert plan.stats["completion"]["routes_from_pass"] == 0  # 2 routes of 5 robots: not suggested
    assert audit_plan(problem.graph, plan.to_dict()).ok


def test_lacam_is_suggested_the_routes_found_when_few_robots_failed(monkeypatch):
    problem = two_pockets_and_a_far_robot()
    monkeypatch.setattr(reservation_dijkstra, "SUGGEST_ROUTES_FROM", 0.4)
    plan = reservation_dijkstra.plan(problem)
    assert not plan.unplanned and plan.stats["completed_by"] == "lacam"
    assert plan.stats["completion"]["routes_from_pass"] == 2
    assert audit_plan(problem.graph, plan.to_dict()).ok


def test_when_lacam_fails_the_ordered_retries_still_keep_every_robot_they_can():
    """A reorder-rescue corridor (robots 0 and 1) beside an impossible swap (a and b): lacam proves
    there is no joint plan, then the retries rescue robot 1 and the repair parks only a and b."""
    passable = [[True, True, True, True, True, False, True, True, True],
                [False, False, True, False, False, False, False, False, False]]
    graph = grid_from_passable(passable)
    agents = [Agent("0", "1,0", "2,0"), Agent("1", "2,1", "4,0"), Agent("a", "6,0", "8,0"), Agent("b", "8,0", "6,0")]
    plan = reservation_dijkstra.plan(Problem(graph, agents, CostModel(wd=1.0, wp=0.0)))
    assert plan.stats["completion"]["outcome"] == "exhausted"
    assert plan.stats["attempts"] > 1
    assert {r.id for r in plan.robots} == {"0", "1"}
    assert {u.id for u in plan.unplanned} == {"a", "b"}
    assert audit_plan(graph, plan.to_dict()).ok


def test_an_impossible_robot_is_reported_and_stays_put_without_conflicts():
    """Two robots must swap ends of a one-cell-wide corridor: impossible; no collision emitted."""
    graph = grid_from_passable([[True, True, True]])
    agents = [Agent("a", "0,0", "2,0"), Agent("b", "2,0", "0,0")]
    plan = reservation_dijkstra.plan(Problem(graph, agents), max_retries=2, expansion_budget=2_000)
    assert len(plan.unplanned) >= 1
    assert all(u.reason for u in plan.unplanned)
    assert audit_plan(graph, plan.to_dict()).ok


@pytest.mark.parametrize("agents, message", [
    ([Agent("a", "0,0", "1,0"), Agent("a", "2,0", "0,0")], "duplicate robot id"),
    ([Agent("a", "0,0", "9,9")], "is off map"),
    ([Agent("a", "0,0", "1,0"), Agent("b", "0,0", "2,0")], "both start"),
    ([Agent("a", "0,0", "2,0"), Agent("b", "1,0", "2,0")], "both have goal"),
])
def test_bad_problems_are_refused_with_a_clear_reason(agents, message):
    graph = grid_from_passable([[True, True, True]])
    with pytest.raises(ProblemError, match=message):
        Problem(graph, agents)


# -- keeping every robot it can, then completing -------------------------------------------
def pocket_problem() -> Problem:
    """No order of prioritized planning solves it; a joint plan does.

    Robot 0 waits in the pocket 2,1 below the corridor and must get to 0,0; robot 1 stands at 1,0
    and must get to 2,0, the pocket's exit.  Planned first, robot 1 parks on the exit and shuts
    robot 0 in; planned second, it has nowhere to let robot 0 by in time.  Jointly, robot 1 steps
    out to 3,0, robot 0 leaves the pocket, and robot 1 comes back.
    """
    graph = grid_from_passable([[True, True, True, True], [True, False, True, False]])
    return Problem(graph, [Agent("0", "2,1", "0,0"), Agent("1", "1,0", "2,0")])


def test_the_papers_method_alone_leaves_a_robot_unplanned():
    plan = reservation_dijkstra.plan(pocket_problem(), completion=False)
    assert len(plan.unplanned) == 1 and "completed_by" not in plan.stats
    assert audit_plan(pocket_problem().graph, plan.to_dict()).ok


@pytest.mark.parametrize("gap", [0, 1])
def test_the_completion_plans_every_robot_with_lacam(gap):
    problem = pocket_problem()
    plan = reservation_dijkstra.plan(problem, gap=gap)
    assert not plan.unplanned
    assert plan.planner == "reservation-dijkstra" and plan.stats["completed_by"] == "lacam"
    assert plan.stats["best_attempt_planned"] == 1
    assert audit_plan(problem.graph, plan.to_dict()).ok
    if gap:
        assert not following_moves(plan.to_dict())


def test_a_completion_that_finds_nothing_leaves_the_repaired_plan():
    """Swapping the ends of a corridor is impossible: lacam proves it and says so."""
    graph = grid_from_passable([[True, True, True]])
    problem = Problem(graph, [Agent("a", "0,0", "2,0"), Agent("b", "2,0", "0,0")])
    plan = reservation_dijkstra.plan(problem)
    assert not plan.robots  # with one robot on its start, the other cannot reach its goal either
    assert all("lacam could not complete the plan either (exhausted)" in u.reason for u in plan.unplanned)
    assert plan.stats["completion"]["outcome"] == "exhausted"
    # lacam is complete: once it has exhausted the search, a second run with other routes is not made
    assert plan.stats["completion"]["tried"] == {"shortest routes": "exhausted"}
    assert audit_plan(graph, plan.to_dict()).ok


def test_the_repair_replans_only_the_robots_in_the_way():
    """Robots far from the robot that stays on its start keep the paths of the best attempt."""
    rows = [[True] * 4 + [False] + [True] * 6, [True, False, True, False, False] + [True] * 6]
    graph = grid_from_passable(rows)
    far = [Agent("far1", "6,0", "10,1"), Agent("far2", "10,0", "6,1")]
    problem = Problem(graph, [*pocket_problem().agents, *far])
    plan = reservation_dijkstra.plan(problem, completion=False)
    assert {u.id for u in plan.unplanned} == {"0"} or {u.id for u in plan.unplanned} == {"1"}
    assert plan.stats["repaired"] <= 1  # only the robot whose path ran into the parked start
    assert {r.id for r in plan.robots} >= {"far1", "far2"}
    assert audit_plan(graph, plan.to_dict()).ok


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), k=st.integers(4, 10), gap=st.sampled_from([0, 1]))
def test_a_retry_that_keeps_paths_still_gives_every_robot_a_least_cost_path(seed: int, k: int, gap: int):
    """Retries re-plan only what changed: a robot that keeps its path from the attempt before
    still holds a least-cost path against the robots planned before it (as a fresh search
    finds), and robots that keep their paths are counted."""
    from chronofleet.shared.planners.safe_interval_search import plan_robot
    from chronofleet.shared.planners.sequential import plan_in_order
    from chronofleet.shared.reservations import ReservationTable

    rng = np.random.default_rng(seed)
    graph = grid_from_passable((rng.random((5, 7)) > 0.25).tolist())
    problem = random_problem(graph, seed, k, CostModel())
    if problem is None:
        return
    space = problem.space
    first = plan_in_order(problem, space, list(range(k)), set(), plan_robot, 20_000, gap)
    if not first.failed:
        return
    order = [i for i in first.order if i in first.failed] + [i for i in first.order if i not in first.failed]
    retry = plan_in_order(problem, space, order, set(), plan_robot, 20_000, gap, previous=first)
    kept = [i for i in retry.found if i in first.found and retry.found[i][0] is first.found[i][0]]
    assert retry.reused == len(kept)
    table = ReservationTable(space.graph, gap=gap)
    for i in order:
        agent = problem.agents[i]
        fresh = plan_robot(space, table, agent.id, problem.start_index(agent), problem.goal_index(agent),
                           start_heading=agent.heading, expansion_budget=20_000)
        if i in retry.found:
            assert fresh.ok and retry.found[i][1] == pytest.approx(fresh.cost, abs=1e-9)
            table.reserve(agent.id, retry.found[i][0])
        else:
            assert not fresh.ok


def test_retries_keep_the_paths_that_did_not_change():
    """A 5 x 7 grid with 9 robots where the first order fails some: the retries keep paths."""
    rng = np.random.default_rng(11)
    graph = grid_from_passable((rng.random((5, 7)) > 0.25).tolist())
    nodes = list(graph.nodes)
    picks = rng.permutation(len(nodes))[:18]
    agents = [Agent(str(i), nodes[picks[2 * i]], nodes[picks[2 * i + 1]]) for i in range(9)]
    plan = reservation_dijkstra.plan(Problem(graph, agents, CostModel()), completion=False, max_retries=3)
    assert plan.stats["attempts"] > 1 and plan.stats["retries_kept_paths"] > 0
    assert audit_plan(graph, plan.to_dict()).ok


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), k=st.integers(2, 8), gap=st.sampled_from([0, 1]))
def test_with_the_grid_bound_every_robot_still_gets_a_least_cost_path(seed: int, k: int, gap: int):
    """heuristic="grid-bound": the searches run on the grid bound instead of the exact tables;
    in a pass each robot's path still costs what the exact search finds against the robots
    before it, and the planner's plans pass the audit."""
    from chronofleet.shared.planners.safe_interval_search import default_search
    from chronofleet.shared.planners.sequential import plan_in_order
    from chronofleet.shared.reservations import ReservationTable

    rng = np.random.default_rng(seed)
    graph = grid_from_passable((rng.random((6, 7)) > 0.25).tolist())
    problem = random_problem(graph, seed, k, CostModel())
    if problem is None:
        return
    plan = reservation_dijkstra.plan(problem, heuristic="grid-bound", gap=gap)
    assert plan.stats["heuristic"] == "grid-bound"
    assert audit_plan(graph, plan.to_dict()).ok
    bounded, used = reservation_dijkstra.search_space(problem, "grid-bound")
    assert used == "grid-bound" and bounded.lower_bound is not None
    search = default_search()
    attempt = plan_in_order(problem, bounded, list(range(k)), set(), search, 20_000, gap)
    exact = problem.space
    table = ReservationTable(exact.graph, gap=gap)
    for i, agent in enumerate(problem.agents):
        fresh = search(exact, table, agent.id, problem.start_index(agent), problem.goal_index(agent),
                       start_heading=agent.heading, expansion_budget=20_000)
        if i not in attempt.found:
            assert not fresh.ok
            continue
        assert fresh.ok and attempt.found[i][1] == pytest.approx(fresh.cost, abs=1e-9)
        table.reserve(agent.id, attempt.found[i][0])


def test_the_heuristic_is_the_grid_bound_on_large_grids_only_with_completion(monkeypatch):
    """By default the completion uses the grid bound from BOUND_FROM_STATES states on, and the
    paper's method alone (completion=False, as bench paper runs it) keeps the exact tables."""
    graph = grid_from_passable([[True] * 6 for _ in range(4)])
    problem = Problem(graph, [Agent("a", "0,0", "5,3"), Agent("b", "5,0", "0,3")])
    assert reservation_dijkstra.plan(problem).stats["heuristic"] == "exact"  # 24 cells: below
    monkeypatch.setattr(reservation_dijkstra, "BOUND_FROM_STATES", 10)
    assert reservation_dijkstra.plan(problem).stats["heuristic"] == "grid-bound"
    assert reservation_dijkstra.plan(problem, completion=False).stats["heuristic"] == "exact"
    with pytest.raises(ValueError, match="heuristic must be one of"):
        reservation_dijkstra.plan(problem, heuristic="nearest")
