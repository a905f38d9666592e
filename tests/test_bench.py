"""Tests for bench/: the Tables 3-5 metrics on hand-made plans, and the benchmark commands end to end.

The metrics are checked on paths drawn by hand on a small open grid, where every expected
number can be counted on paper; the commands run on the smallest configuration that still
produces every output file, and the resume test checks that finished rows are not run again.
"""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent

from chronofleet.bench import PlannerRun, planner_options, run_planner  # noqa: E402
from chronofleet.bench import metrics as M  # noqa: E402
from chronofleet.shared.costs import CostModel  # noqa: E402
from chronofleet.shared.graph import Graph, grid_from_passable  # noqa: E402
from chronofleet.shared.plan import Plan, RobotPlan, Unplanned  # noqa: E402
from chronofleet.shared.planners import PLANNERS, Agent, Problem  # noqa: E402

DATA = REPO / "tests" / "data"


# -- fixtures -------------------------------------------------------------------------------
@pytest.fixture
def grid() -> Graph:
    """An open 5x5 grid: nodes "x,y", unit two-way lanes."""
    return grid_from_passable([[True] * 5 for _ in range(5)], name="open5")


def plan_of(problem: Problem, paths: dict[str, list[str]], costs: dict[str, float] | None = None,
            unplanned: tuple[str, ...] = ()) -> Plan:
    """A hand-made plan; costs default to the composite cost a robot without heading would pay."""
    robots = []
    for a in problem.agents:
        if a.id in unplanned:
            continue
        path = paths[a.id]
        robots.append(RobotPlan(a.id, a.start, a.goal, path, (costs or {}).get(a.id, hand_cost(problem, path))))
    missing = [Unplanned(a.id, a.start, a.goal, "by hand") for a in problem.agents if a.id in unplanned]
    return Plan(map=problem.graph.name, planner="by-hand", robots=robots, unplanned=missing,
                stats={"planning_time_s": 0.5})


def hand_cost(problem: Problem, path: list[str]) -> float:
    """wd per unit moved, wp per quarter turn after the first move, w_wait per wait."""
    cm = problem.cost_model
    turns = M.turn_count(problem.graph, path)
    return cm.wd * M.path_distance(problem.graph, path) + cm.wp * turns + cm.wait_cost * M.wait_steps(path)


# -- per path -------------------------------------------------------------------------------
def test_wait_steps_counts_equal_node_entries_but_not_travel_on_a_long_lane():
    assert M.wait_steps(["a", "a", "b", "b", "b", "c"]) == 3
    assert M.wait_steps(["a", "b", "c"]) == 0
    # a lane of tau 3 shows as two "b->c" entries: travel, not waiting
    assert M.wait_steps(["a", "b", "b->c", "b->c", "c"]) == 0
    assert M.wait_steps(["a", "a", "a->b", "a->b", "b"]) == 1


def test_turns_follow_the_node_coordinates_and_ignore_waits(grid):
    straight = ["0,0", "1,0", "1,0", "2,0", "3,0"]
    assert M.turn_count(grid, straight) == 0
    one = ["0,0", "1,0", "2,0", "2,1", "2,2"]
    assert M.turn_count(grid, one) == 1
    stairs = ["0,0", "1,0", "1,1", "2,1", "2,2", "3,2"]  # R D R D R: four turns
    assert M.turn_count(grid, stairs) == 4
    u_turn = ["0,0", "1,0", "2,0", "1,0"]
    assert M.turn_count(grid, u_turn) == 1
    assert M.turn_count(grid, ["0,0", "0,0"]) == 0
    assert M.path_distance(grid, stairs) == pytest.approx(5.0)


def test_turn_direction_on_a_long_lane_comes_from_its_end_nodes():
    g = Graph("lanes")
    for name, x, y in (("a", 0, 0), ("b", 1, 0), ("c", 3.5, 0), ("d", 3.5, 1)):
        g.add_node(name, x, y)
    g.add_edge("a", "b")
    g.add_edge("b", "c")  # 2.5 long: tau 3
    g.add_edge("c", "d")
    assert M.turn_count(g, ["a", "b", "b->c", "b->c", "c", "d"]) == 1
    assert M.path_distance(g, ["a", "b", "b->c", "b->c", "c", "d"]) == pytest.approx(4.5)


# -- per run --------------------------------------------------------------------------------
def test_free_optimum_is_the_robot_alone_on_the_map(grid):
    problem = Problem(grid, [Agent("r", "0,0", "3,0")], CostModel(0.2, 0.8))
    free = M.free_optimum(problem, problem.agents[0])
    assert free.cost == pytest.approx(0.6)
    assert free.arrival_step == 3


def test_waiting_delay_and_starvation_on_a_hand_made_plan(grid):
    problem = Problem(grid, [Agent("a", "0,0", "3,0"), Agent("b", "0,4", "4,4")], CostModel(0.2, 0.8))
    paths = {
        "a": ["0,0", "0,0", "0,0", "1,0", "2,0", "2,0", "3,0"],  # 3 waits, arrives 6 instead of 3
        "b": ["0,4", "1,4", "2,4", "3,4", "4,4"],                # its own optimum
    }
    plan = plan_of(problem, paths)
    m = M.compute_metrics(problem, plan)
    assert m.success and not m.collision
    assert m.max_wait_steps == 3
    assert m.mean_delay == pytest.approx((3 + 0) / 2)
    # a pays 0.6 + 3 * 0.2 = 1.2 = 2x its free 0.6: starved; b pays exactly its optimum
    assert m.starved_pct == pytest.approx(50.0)
    assert m.makespan == 6
    assert m.sum_of_costs == pytest.approx(1.2 + 0.8)
    assert m.lower_bound == pytest.approx(0.6 + 0.8)
    assert m.planning_time_s == 0.5
    assert m.optimality_ratio is None  # no CBS plan given


def test_starvation_threshold_is_strictly_more_than_one_and_a_half(grid):
    problem = Problem(grid, [Agent("a", "0,0", "4,0")], CostModel(0.2, 0.8))  # free cost 0.8
    path = ["0,0", "1,0", "2,0", "3,0", "4,0"]
    at_limit = M.compute_metrics(problem, plan_of(problem, {"a": path}, {"a": 1.2}))
    above = M.compute_metrics(problem, plan_of(problem, {"a": path}, {"a": 1.21}))
    assert at_limit.starved_pct == 0.0
    assert above.starved_pct == 100.0


def test_turn_efficiency_is_the_share_of_paths_with_at_most_three_turns(grid):
    problem = Problem(grid, [Agent("a", "0,0", "3,2"), Agent("b", "0,4", "4,4")], CostModel(0.2, 0.8))
    paths = {"a": ["0,0", "1,0", "1,1", "2,1", "2,2", "3,2"],  # four turns: not smooth
             "b": ["0,4", "1,4", "2,4", "3,4", "4,4"]}
    m = M.compute_metrics(problem, plan_of(problem, paths))
    assert m.turn_efficiency == pytest.approx(0.5)
    assert m.mean_turns == pytest.approx(2.0)


def test_optimality_ratio_divides_by_the_cbs_plan_of_the_same_instance(grid):
    problem = Problem(grid, [Agent("a", "0,0", "3,0")], CostModel(0.2, 0.8))
    direct = ["0,0", "1,0", "2,0", "3,0"]
    cbs = plan_of(problem, {"a": direct})                       # 0.6
    ours = plan_of(problem, {"a": ["0,0", "0,0"] + direct[1:]})  # 0.8
    assert M.compute_metrics(problem, ours, cbs).optimality_ratio == pytest.approx(0.8 / 0.6)
    assert M.compute_metrics(problem, ours, reference_sum_of_costs=0.4).optimality_ratio == pytest.approx(2.0)
    # a CBS plan that did not solve the instance is no reference
    failed_cbs = plan_of(problem, {"a": direct}, unplanned=("a",))
    assert M.compute_metrics(problem, ours, failed_cbs).optimality_ratio is None
    assert M.optimality_ratio(3.0, None) is None


def test_collisions_are_counted_and_make_the_run_a_failure(grid):
    problem = Problem(grid, [Agent("a", "0,0", "2,0"), Agent("b", "2,0", "0,0")], CostModel(0.2, 0.8))
    head_on = {"a": ["0,0", "1,0", "2,0"], "b": ["2,0", "1,0", "0,0"]}  # both on 1,0 at step 1
    m = M.compute_metrics(problem, plan_of(problem, head_on))
    assert m.collision and not m.success
    assert m.vertex_conflicts == 1
    swap = {"a": ["0,0", "1,0", "2,0"], "b": ["2,0", "2,0", "1,0", "0,0"]}  # swap on lane 1,0-2,0
    m = M.compute_metrics(problem, plan_of(problem, swap))
    assert m.swap_conflicts >= 1 and not m.success
    assert m.optimality_ratio is None


def test_an_unplanned_robot_makes_the_run_a_failure_without_collision(grid):
    problem = Problem(grid, [Agent("a", "0,0", "3,0"), Agent("b", "0,4", "4,4")], CostModel(0.2, 0.8))
    m = M.compute_metrics(problem, plan_of(problem, {"a": ["0,0", "1,0", "2,0", "3,0"]}, unplanned=("b",)))
    assert not m.success and not m.collision
    assert m.solved == 1 and m.unplanned == 1
    assert m.mean_delay == 0.0  # over the planned robot only


# -- running planners -----------------------------------------------------------------------
def test_options_go_only_to_planners_that_accept_them(monkeypatch, grid):
    seen: dict[str, dict] = {}

    def strict(problem):
        seen["strict"] = {}
        return PLANNERS["reservation-dijkstra"](problem)

    def limited(problem, *, time_limit=1.0):
        seen["limited"] = {"time_limit": time_limit}
        return PLANNERS["reservation-dijkstra"](problem)

    def broken(problem, **options):
        raise RuntimeError("boom")

    monkeypatch.setitem(PLANNERS, "strict", strict)
    monkeypatch.setitem(PLANNERS, "limited", limited)
    monkeypatch.setitem(PLANNERS, "broken", broken)
    assert planner_options("strict", time_limit=5.0) == {}
    assert planner_options("limited", time_limit=5.0) == {"time_limit": 5.0}
    assert planner_options("limited", time_limit=None) == {}
    assert planner_options("broken", time_limit=5.0) == {"time_limit": 5.0}
    problem = Problem(grid, [Agent("a", "0,0", "3,0")], CostModel())
    assert run_planner("strict", problem, time_limit=5.0).plan is not None
    run_planner("limited", problem, time_limit=5.0)
    assert seen == {"strict": {}, "limited": {"time_limit": 5.0}}
    crashed = run_planner("broken", problem, time_limit=5.0)
    assert crashed.plan is None and "boom" in crashed.error


# -- bench paper end to end -----------------------------------------------------------------
def paper_args(out: Path) -> list[str]:
    return ["--maps", "warehouse-small", "--robots", "5", "--seeds", "1", "--planners", "reservation-dijkstra",
            "--ablation-weights", "1,0;0.2,0.8", "--memory-seeds", "1", "--out", str(out), "--no-progress"]


def csv_rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_bench_paper_end_to_end_and_resume(tmp_path, monkeypatch, capsys):
    from chronofleet.coordinator.cli import main as cli_main

    assert cli_main(["bench", "paper", *paper_args(tmp_path)]) == 0
    runs = tmp_path / "paper_runs.csv"
    rows = csv_rows(runs)
    assert [(r["wd"], r["wp"]) for r in rows] == [("0.2", "0.8"), ("1.0", "0.0")]  # primary, then ablation
    assert all(r["planner"] == "reservation-dijkstra" and r["success"] == "True" for r in rows)
    assert rows[0]["peak_memory_mb"] != "" and rows[1]["peak_memory_mb"] == ""  # traced: primary only
    tables = (tmp_path / "paper_tables.md").read_text()
    for title in ("Table 3", "Table 4", "Table 5", "Weight ablation", "Success Rate", "Turn Efficiency Ratio"):
        assert title in tables
    for plot in ("paper_success_vs_k.png", "paper_planning_time_vs_k.png"):
        assert (tmp_path / plot).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # resume: nothing is run again when every row is there ...
    import chronofleet.bench.paper as paper

    calls: list[str] = []
    real_run_planner = paper.run_planner

    def counting(name, problem, **kw) -> PlannerRun:
        calls.append(f"{name}@{problem.cost_model.wd}")
        return real_run_planner(name, problem, **kw)

    monkeypatch.setattr(paper, "run_planner", counting)
    before = runs.read_text()
    assert paper.main(paper_args(tmp_path)) == 0
    assert calls == [] and runs.read_text() == before

    # ... and only the missing row after an interruption (here: the last row cut half-way)
    text = before.rstrip("\n").splitlines()
    runs.write_text("\n".join(text[:-1]) + "\n" + text[-1][: len(text[-1]) // 2])
    assert paper.main(paper_args(tmp_path)) == 0
    assert calls == ["reservation-dijkstra@1.0"]
    again = csv_rows(runs)
    assert len(again) == 2 and {(r["wd"], r["success"]) for r in again} == {("0.2", "True"), ("1.0", "True")}
    capsys.readouterr()


def test_bench_paper_refuses_a_csv_with_other_columns(tmp_path):
    import chronofleet.bench.paper as paper

    (tmp_path / "paper_runs.csv").write_text("map,k\nx,1\n")
    with pytest.raises(ValueError, match="--fresh"):
        paper.main(paper_args(tmp_path))


@pytest.mark.slow
def test_bench_paper_gives_up_on_a_planner_after_its_time_outs(tmp_path, monkeypatch, capsys):
    """--give-up 2: two time-outs at k=5 skip the third seed and all of k=10, also on resume."""
    import chronofleet.bench.paper as paper

    calls: list[tuple[str, int]] = []
    real_run_planner = paper.run_planner

    def cbs_always_times_out(name, problem, **kw) -> PlannerRun:
        calls.append((name, len(problem.agents)))
        if name != "cbs":
            return real_run_planner(name, problem, **kw)
        plan = Plan(map=problem.graph.name, planner=name, robots=[],
                    unplanned=[Unplanned(a.id, a.start, a.goal, "time limit reached") for a in problem.agents],
                    stats={"timed_out": True, "planning_time_s": 0.5})
        return PlannerRun(name, plan, 0.5)

    monkeypatch.setattr(paper, "run_planner", cbs_always_times_out)
    args = ["--maps", "warehouse-small", "--robots", "5,10", "--seeds", "3",
            "--planners", "reservation-dijkstra,cbs", "--ablation-planners", "", "--give-up", "2",
            "--memory-seeds", "0", "--out", str(tmp_path), "--no-progress"]
    assert paper.main(args) == 0
    assert calls.count(("cbs", 5)) == 2 and ("cbs", 10) not in calls
    assert calls.count(("reservation-dijkstra", 5)) == 3 and calls.count(("reservation-dijkstra", 10)) == 3
    cbs = {(int(r["k"]), int(r["seed"])): r for r in csv_rows(tmp_path / "paper_runs.csv") if r["planner"] == "cbs"}
    assert len(cbs) == 6 and not any(r["success"] == "True" for r in cbs.values())
    assert [cbs[5, s]["skipped"] for s in range(3)] == ["False", "False", "True"]
    assert all(cbs[10, s]["skipped"] == "True" and "at k=5" in cbs[10, s]["error"] for s in range(3))
    tables = (tmp_path / "paper_tables.md").read_text()
    assert "| Skipped after time-outs (failures) | 0 | 4 |" in tables
    assert "| Success Rate | 100.0% | 0.0% |" in tables

    calls.clear()
    assert paper.main(args) == 0  # resumed: the skipped rows are rows, nothing is run again
    assert calls == []
    capsys.readouterr()


# -- bench movingai and make bench ----------------------------------------------------------
@pytest.mark.slow
def test_bench_movingai_writes_csv_and_markdown(tmp_path, capsys):
    import chronofleet.bench.movingai as movingai

    assert movingai.main(["--map", str(DATA / "empty-16-16.map"), "--scen", str(DATA / "empty-16-16-random-1.scen"),
                          "--agents", "4,8", "--planners", "reservation-dijkstra", "--out", str(tmp_path)]) == 0
    rows = csv_rows(tmp_path / "movingai_empty-16-16_random-1.csv")
    assert [r["k"] for r in rows] == ["4", "8"]
    for r in rows:
        assert r["success"] == "True"
        assert float(r["soc_over_lb"]) >= 1.0 - 1e-9
    assert "SoC / LB" in (tmp_path / "movingai_empty-16-16_random-1.md").read_text()
    capsys.readouterr()


@pytest.mark.slow
def test_make_bench_reports_machine_and_skips_what_it_says(tmp_path, capsys):
    import chronofleet.bench.planning as planning

    assert planning.main(["--maps", "warehouse-small", "--robots", "5,10", "--seeds", "2", "--movingai-agents", "",
                          "--planners", "reservation-dijkstra", "--max-k", "reservation-dijkstra=5",
                          "--out", str(tmp_path)]) == 0
    report = (tmp_path / "planning.md").read_text()
    assert "**cpu**" in report and "**python**" in report and "**date**" in report
    assert "skipped (k > 5 (--max-k))" in report
    rows = csv_rows(tmp_path / "planning.csv")
    assert [(r["k"], r["status"]) for r in rows] == [("5", "ok"), ("5", "ok"), ("10", "skipped"), ("10", "skipped")]
    capsys.readouterr()


@pytest.mark.slow
def test_bench_paper_divides_by_the_reference_planner_of_the_same_instance(tmp_path, monkeypatch, capsys):
    """With a stand-in "cbs" that plans like the paper's method, every ratio is exactly 1."""
    import chronofleet.bench.paper as paper

    monkeypatch.setitem(PLANNERS, "cbs", PLANNERS["reservation-dijkstra"])
    args = paper_args(tmp_path)
    args[args.index("--planners") + 1] = "reservation-dijkstra,cbs"
    assert paper.main(args + ["--ablation-planners", ""]) == 0
    rows = csv_rows(tmp_path / "paper_runs.csv")
    assert [r["planner"] for r in rows] == ["cbs", "reservation-dijkstra"]  # the reference runs first
    assert [float(r["optimality_ratio"]) for r in rows] == [1.0, 1.0]
    assert "1.000 (n=1)" in (tmp_path / "paper_tables.md").read_text()
    capsys.readouterr()


@pytest.mark.slow
def test_bench_slow_robots_writes_its_table(tmp_path, capsys):
    import chronofleet.bench.slow_robots as slow_robots

    out = tmp_path / "slow.md"
    assert slow_robots.main(["--seeds", "1", "--robots", "8", "--steps", "40", "--out", str(out)]) == 0
    table = [line for line in out.read_text().splitlines() if line.startswith("| ") and "Scenario" not in line]
    assert [row.split(" | ")[0].strip("| ") for row in table] == list(slow_robots.SCENARIOS)
    assert all(row.rstrip(" |").endswith("| 0") for row in table)  # zero executed conflicts
    capsys.readouterr()


def test_single_robot_bench_compares_the_searches_on_a_small_instance(tmp_path):
    """chronofleet.bench.single_robot on 20 robots: both searches plan them all with the same costs."""
    from chronofleet.bench import single_robot

    code = single_robot.main(["--agents", "20", "--repeats", "1", "--no-compile-time", "--out", str(tmp_path)])
    text = (tmp_path / "single_robot.md").read_text()
    assert code == 0
    assert "| readable | 20/20 |" in text and "| compiled | 20/20 |" in text
    assert "same cost for every robot: yes" in text
