"""League of Robot Runners problems (shared/mapformats/lorr.py) and the lifelong bench on them.

The start-kit files in maps/lorr are checked against what their raw text says (counts, cells);
the error paths use copies of those real files with one thing broken, because a LoRR problem is
four files and the message must name the right one, and the line, in one line.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

from chronofleet.bench import lifelong  # noqa: E402
from chronofleet.bench.lifelong import LorrDelays, LorrTaskFeed, run_lifelong  # noqa: E402
from chronofleet.files.maps import load_lorr_problem  # noqa: E402
from chronofleet.shared.mapformats import MapFormatError  # noqa: E402
from chronofleet.shared.mapformats.lorr import (  # noqa: E402
    DelayConfig,
    location_node,
    parse_lorr_map,
    parse_lorr_problem,
    parse_lorr_tasks,
)
from chronofleet.shared.protocol import TaskStatus  # noqa: E402

LORR = ROOT / "maps" / "lorr"


def data_lines(path: Path) -> list[str]:
    return [line for line in path.read_text().splitlines() if line.strip() and not line.startswith("#")]


def test_warehouse_small_200_agrees_with_its_raw_text():
    instance = load_lorr_problem(LORR / "warehouse_small_200.json")
    rows = (LORR / "maps" / "warehouse_small.map").read_text().splitlines()[4:]
    free = sum(cell in ".ES" for row in rows for cell in row)
    assert (instance.width, instance.height) == (57, 33)
    assert len(instance.graph.nodes) == free
    agents = [int(line) for line in data_lines(LORR / "agents" / "warehouse_small_200.agents")[1:]]
    assert len(instance.starts) == 200 == instance.problem.team_size
    for location, node in zip(agents, instance.starts):
        x, y = (int(part) for part in node.split(","))
        assert y * 57 + x == location and rows[y][x] in ".ES"
    assert len(instance.tasks) == 20000 and all(len(t) == 1 for t in instance.tasks)
    assert instance.problem.tasks_revealed(200) == 200
    assert instance.problem.delay == DelayConfig(0, 1, 5, "bernoulli", 0.02, "gaussian", 0.5, 0.35)


def test_fulfill_example_tasks_are_sequences_of_errands():
    instance = load_lorr_problem(LORR / "fulfill-example_2500.json")
    first = data_lines(LORR / "tasks" / "fulfill-example_2500.tasks")[1]
    assert instance.tasks[0] == tuple(location_node(int(loc), 500) for loc in first.split(","))
    assert len(instance.tasks[0]) == 3 and len(instance.tasks) == 22500
    assert instance.problem.tasks_revealed(2500) == 3750
    assert instance.problem.tasks_revealed(5) == 8  # LoRR reveals while fewer than 7.5 are open
    assert instance.problem.delay.event_model == "poisson"


def test_lorr_cells_e_and_s_are_free_and_at_and_t_blocked():
    text = "type octile\nheight 2\nwidth 3\nmap\n.ES\n@T.\n"
    graph = parse_lorr_map(text, "tiny.map")
    assert sorted(graph.nodes) == ["0,0", "1,0", "2,0", "2,1"]
    with pytest.raises(MapFormatError, match=r"tiny.map line 5: column 2 .*unknown cell character 'G' "
                                             r"\(passable: \. E S; blocked: @ T\)"):
        parse_lorr_map("type octile\nheight 1\nwidth 3\nmap\n.G.\n", "tiny.map")


def copy_problem(tmp_path: Path, name: str = "warehouse_small_200") -> Path:
    """A copy of a real problem's four files, to break one of them."""
    problem = json.loads((LORR / f"{name}.json").read_text())
    for key in ("mapFile", "agentFile", "taskFile"):
        target = tmp_path / problem[key]
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(LORR / problem[key], target)
    shutil.copyfile(LORR / f"{name}.json", tmp_path / f"{name}.json")
    return tmp_path / f"{name}.json"


def edit_json(path: Path, **changes) -> None:
    data = json.loads(path.read_text())
    for key, value in changes.items():
        if value is None:
            del data[key]
        else:
            data[key] = value
    path.write_text(json.dumps(data))


def one_line_error(path: Path) -> str:
    with pytest.raises(MapFormatError) as caught:
        load_lorr_problem(path)
    message = str(caught.value)
    assert "\n" not in message
    return message


def test_a_missing_key_is_named(tmp_path):
    path = copy_problem(tmp_path)
    edit_json(path, taskFile=None)
    assert one_line_error(path) == ("warehouse_small_200.json: missing key 'taskFile' "
                                    "(required: mapFile, agentFile, teamSize, taskFile, delayConfig)")


def test_bad_values_in_the_json_are_named(tmp_path):
    path = copy_problem(tmp_path)
    edit_json(path, teamSize=0)
    assert one_line_error(path) == "warehouse_small_200.json: teamSize: expected a positive integer, got 0"
    edit_json(path, teamSize=200, delayConfig={"seed": 0, "minDelay": 1, "maxDelay": 5, "eventModel": "often",
                                               "pDelay": 0.02, "durationModel": "uniform",
                                               "gaussMeanRatio": 0.5, "gaussStdRatio": 0.3})
    assert "delayConfig.eventModel: expected one of bernoulli, poisson, got 'often'" in one_line_error(path)
    edit_json(path, delayConfig=None)
    assert "missing key 'delayConfig'" in one_line_error(path)
    with pytest.raises(MapFormatError, match=r"p.json line 1: JSON syntax error"):
        parse_lorr_problem("{\"mapFile\": ", "p.json")


def test_a_team_larger_than_the_agents_file_is_refused(tmp_path):
    path = copy_problem(tmp_path)
    edit_json(path, teamSize=201)
    assert one_line_error(path) == "warehouse_small_200.agents: teamSize is 201 but the file lists only 200 agents"


def replace_line(path: Path, number: int, text: str) -> None:
    lines = path.read_text().splitlines()
    lines[number - 1] = text
    path.write_text("\n".join(lines) + "\n")


def test_a_start_off_the_map_or_on_an_obstacle_names_the_line(tmp_path):
    path = copy_problem(tmp_path)
    agents = tmp_path / "agents" / "warehouse_small_200.agents"
    replace_line(agents, 3, str(57 * 33))
    assert one_line_error(path) == ("warehouse_small_200.agents line 3: start location 1881 is off the 57x33 "
                                    "map (locations go up to 1880)")
    replace_line(agents, 3, "0")  # the top-left cell is '@'
    assert one_line_error(path) == "warehouse_small_200.agents line 3: start location 0 (cell 0,0) is an obstacle"
    replace_line(agents, 3, data_lines(agents)[1])
    assert "start location 853 is also the start on line 2" in one_line_error(path)


def test_an_errand_on_an_obstacle_or_a_wrong_count_names_the_tasks_file(tmp_path):
    path = copy_problem(tmp_path)
    tasks = tmp_path / "tasks" / "warehouse_small.tasks"
    replace_line(tasks, 5, "2,1")
    assert one_line_error(path) == "warehouse_small.tasks line 5: errand location 2 (cell 2,0) is an obstacle"
    replace_line(tasks, 1, "19999")
    assert one_line_error(path) == "warehouse_small.tasks line 1: the file says 19999 tasks but lists 20000"
    with pytest.raises(MapFormatError, match=r"t.tasks line 2: expected a location .* got 'x'"):
        parse_lorr_tasks("1\n4,x\n", "t.tasks")


def test_a_missing_part_file_is_one_line(tmp_path):
    path = copy_problem(tmp_path)
    (tmp_path / "maps" / "warehouse_small.map").unlink()
    assert one_line_error(path).endswith("warehouse_small.map: no such file")


# -- the lifelong bench --------------------------------------------------------------------------

def test_a_lorr_task_is_one_fleet_task_of_several_goals_and_its_errands_are_counted():
    feed = LorrTaskFeed([("1,1", "2,2", "3,3"), ("4,4",)], open_tasks=2, lead_steps=2)
    first = feed.due(0)
    assert [(t.id, t.goal, t.goals) for t in first] == [("L0", "", ["1,1", "2,2", "3,3"]), ("L1", "4,4", None)]
    feed.report(TaskStatus(task_id="L0", state="planned", robot="r7", planned_arrival_step=9, errand=0, errands=3), 1)
    feed.report(TaskStatus(task_id="L1", state="planned", robot="r2", planned_arrival_step=3), 1)
    assert feed.errands_without_move == 1  # r2 stood on 4,4: planned to arrive after the lead steps only
    feed.report(TaskStatus(task_id="L0", state="active", robot="r7", errand=1, errands=3), 3)
    feed.report(TaskStatus(task_id="L1", state="done", robot="r2"), 3)
    assert (feed.errands_done, feed.tasks_done, feed.open) == (2, 1, 1)
    second = feed.due(4)
    assert [t.id for t in second] == ["L2"] and second[0].goals == ["1,1", "2,2", "3,3"]  # LoRR cycles
    feed.report(TaskStatus(task_id="L0", state="done", robot="r7", errand=2, errands=3), 9)
    assert (feed.errands_done, feed.tasks_done, feed.open) == (4, 2, 1)  # L0: 3 errands, L1: 1


def test_delays_hold_robots_for_their_drawn_duration():
    config = DelayConfig(3, 2, 4, "bernoulli", 0.2, "uniform", 0.5, 0.2)
    robots = [f"r{i}" for i in range(50)]
    delays = LorrDelays(config, robots)
    held = [set(delays.held(step)) for step in range(200)]
    assert delays.held(199) == held[199]  # asked again in the same step: the same answer
    assert delays.events > 0
    for robot in robots:
        runs, length = [], 0
        for step in range(200):
            if robot in held[step]:
                length += 1
            elif length:
                runs.append(length)
                length = 0
        # back-to-back delays merge; a finished run (not cut by the end) lasts at least minDelay
        assert all(run >= 2 for run in runs)


def test_the_bench_runs_a_small_instance_with_no_executed_conflict():
    instance = load_lorr_problem(LORR / "warehouse_small_200.json")
    row, findings = run_lifelong(instance, 12, 40, seed=1)
    assert findings == []
    assert (row.conflicts, row.other_findings, row.steps_run) == (0, 0, 40)
    assert row.errands_done == row.tasks_done > 0
    assert row.delay_events > 0


def test_the_bench_drives_multi_errand_tasks_and_writes_its_report(tmp_path, capsys):
    root = tmp_path / "tiny"
    (root / "maps").mkdir(parents=True)
    (root / "maps" / "tiny.map").write_text("type octile\nheight 3\nwidth 6\nmap\n......\n.@@@E.\n.S....\n")
    (root / "tiny.agents").write_text("# two robots\n2\n0\n17\n")
    # three two-errand tasks and one single-errand task, locations row * 6 + column
    (root / "tiny.tasks").write_text("4\n5,12\n13,2\n10,6\n3\n")
    (root / "tiny.json").write_text(json.dumps({
        "mapFile": "maps/tiny.map", "agentFile": "tiny.agents", "teamSize": 2, "taskFile": "tiny.tasks",
        "numTasksReveal": 1, "delayConfig": {"seed": 0, "minDelay": 1, "maxDelay": 2, "eventModel": "poisson",
                                              "pDelay": 0.1, "durationModel": "gaussian",
                                              "gaussMeanRatio": 0.5, "gaussStdRatio": 0.3}}))
    out = tmp_path / "results" / "lifelong.md"
    assert lifelong.main(["--instance", str(root / "tiny.json"), "--steps", "60", "--out", str(out)]) == 0
    rows = lifelong.read_rows(out.with_suffix(".csv"))
    assert len(rows) == 1 and rows[0].instance == "tiny" and rows[0].robots == 2
    assert rows[0].conflicts == 0 and rows[0].other_findings == 0
    assert rows[0].tasks_done >= 2 and rows[0].errands_done > rows[0].tasks_done
    assert "| tiny | 2 | exact; 0.75 | 60 of 60 |" in out.read_text()
    assert out.with_suffix(".png").stat().st_size > 0


def test_the_bench_reports_a_bad_problem_in_one_line(tmp_path, capsys):
    path = copy_problem(tmp_path)
    edit_json(path, mapFile=None)
    assert lifelong.main(["--instance", str(path), "--steps", "5", "--out", str(tmp_path / "x.md")]) == 2
    err = capsys.readouterr().err
    assert err == ("error: warehouse_small_200.json: missing key 'mapFile' "
                   "(required: mapFile, agentFile, teamSize, taskFile, delayConfig)\n")


def test_load_map_reads_a_lorr_map_as_the_same_graph():
    from chronofleet.files.maps import load_map

    path = LORR / "maps" / "warehouse_small.map"
    strict = parse_lorr_map(path.read_text(), path.name)
    loaded = load_map(path)
    assert sorted(loaded.nodes) == sorted(strict.nodes) and len(loaded.nodes) == 1277
    assert sorted((e.source, e.target) for e in loaded.edges()) == sorted((e.source, e.target) for e in strict.edges())
