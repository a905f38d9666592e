"""``chronofleet render``: real plans drawn to real PNG and GIF files, and the checks before drawing."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import msgpack
import pytest
from PIL import Image

from chronofleet.coordinator.cli import main
from chronofleet.coordinator.render import build_scene, frame_steps, path_points, render_run_png
from chronofleet.files.maps import load_map
from chronofleet.files.plans import write_plan
from chronofleet.shared.graph import Graph
from chronofleet.shared.instances import random_agents
from chronofleet.shared.plan import Plan, RobotPlan
from chronofleet.shared.planners.problem import Problem
from chronofleet.shared.planners.reservation_dijkstra import plan as reservation_plan

REPO = Path(__file__).resolve().parent.parent
MAPS = REPO / "maps"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def chronofleet(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "chronofleet.coordinator.cli", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=120)


def assert_png(path: Path) -> tuple[int, int]:
    assert path.read_bytes()[:8] == PNG_SIGNATURE
    with Image.open(path) as image:
        image.verify()
    with Image.open(path) as image:
        assert image.format == "PNG" and image.width > 0 and image.height > 0
        return image.size


@pytest.fixture(scope="module")
def warehouse_plan(tmp_path_factory) -> Path:
    graph = load_map(MAPS / "warehouse-small.yaml")
    plan = reservation_plan(Problem(graph, random_agents(graph, 5, seed=1)))
    assert len(plan.robots) == 5
    return write_plan(plan, tmp_path_factory.mktemp("render") / "plan.json")


@pytest.mark.slow
def test_png_still_of_a_grid_plan(warehouse_plan, tmp_path):
    out = tmp_path / "out.png"
    result = chronofleet("render", str(warehouse_plan), "--map", str(MAPS / "warehouse-small.yaml"), "-o", str(out))
    assert result.returncode == 0, result.stderr
    width, height = assert_png(out)
    assert 0.8 < width / height < 1.2  # a 20 x 20 grid is drawn square


@pytest.mark.slow
def test_gif_animation_is_subsampled_to_max_frames(warehouse_plan, tmp_path):
    out = tmp_path / "out.gif"
    result = chronofleet("render", str(warehouse_plan), "--map", str(MAPS / "warehouse-small.yaml"),
                         "-o", str(out), "--max-frames", "20")
    assert result.returncode == 0, result.stderr
    with Image.open(out) as image:
        assert image.format == "GIF"
        assert 1 < image.n_frames <= 20


@pytest.mark.slow
def test_waypoint_graph_renders(tmp_path):
    graph = load_map(MAPS / "figure1.yaml")
    plan_path = write_plan(reservation_plan(Problem(graph, random_agents(graph, 3, seed=4, min_distance=3))),
                           tmp_path / "fig1.msgpack")
    out = tmp_path / "fig1.png"
    result = chronofleet("render", str(plan_path), "--map", str(MAPS / "figure1.yaml"), "-o", str(out))
    assert result.returncode == 0, result.stderr
    width, height = assert_png(out)
    assert width > height  # figure1 is wider (x 0..6) than high (y 0..3)


@pytest.mark.slow
def test_unknown_node_is_exit_2_naming_the_node(warehouse_plan, tmp_path):
    doc = json.loads(warehouse_plan.read_text())
    doc["robots"][2]["path"][3] = "Z9"
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    out = tmp_path / "never.png"
    result = chronofleet("render", str(bad), "--map", str(MAPS / "warehouse-small.yaml"), "-o", str(out))
    assert result.returncode == 2
    assert "'Z9'" in result.stderr and "bad.json" in result.stderr and "robot 2" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.parametrize("content, expected", [
    (b'{"format": "chronofleet-plan"', "not a JSON plan"),
    (json.dumps({"format": "something-else", "version": 1}).encode(), "not a chronofleet plan"),
    (json.dumps({"format": "chronofleet-plan", "version": 1, "robots": [{"id": "0"}]}).encode(), "robots[0]"),
])
def test_malformed_documents_are_exit_2(tmp_path, capsys, content, expected):
    bad = tmp_path / "broken.json"
    bad.write_bytes(content)
    code = main(["render", str(bad), "--map", str(MAPS / "figure1.yaml"), "-o", str(tmp_path / "x.png")])
    err = capsys.readouterr().err
    assert code == 2
    assert "broken.json" in err and expected in err


def test_plan_on_the_wrong_map_says_which_map_it_was_made_on(warehouse_plan, tmp_path, capsys):
    code = main(["render", str(warehouse_plan), "--map", str(MAPS / "figure1.yaml"), "-o", str(tmp_path / "x.png")])
    assert code == 2
    assert "made on map 'warehouse-small'" in capsys.readouterr().err


def test_bad_output_suffix_and_step_out_of_range(warehouse_plan, tmp_path, capsys):
    common = [str(warehouse_plan), "--map", str(MAPS / "warehouse-small.yaml")]
    assert main(["render", *common, "-o", str(tmp_path / "x.jpg")]) == 2
    assert ".png" in capsys.readouterr().err
    assert main(["render", *common, "-o", str(tmp_path / "x.png"), "--step", "100000"]) == 2
    assert "outside" in capsys.readouterr().err


def lane_graph(one_way: bool = False) -> Graph:
    graph = Graph(name="lanes")
    graph.add_node("a", 0, 0)
    graph.add_node("b", 4, 0)
    graph.add_node("c", 4, 3)
    graph.add_edge("a", "b")  # 4 steps
    graph.add_edge("b", "c", two_way=not one_way)  # 3 steps
    return graph


def test_robot_on_a_long_lane_is_drawn_part_way_along_it():
    graph = lane_graph()
    path = ["a", "a->b", "a->b", "a->b", "b", "b->c", "b->c", "c"]
    points = path_points(graph, path)
    assert [p[0] for p in points[:5]] == [0, 1, 2, 3, 4]
    assert points[5] == pytest.approx((4, 1)) and points[6] == pytest.approx((4, 2))
    # a timeline cut in the middle of a lane: the lane's length says how far along the robot is
    assert path_points(graph, ["a->b", "b"])[0] == pytest.approx((3, 0))
    # a late robot (recorded run) spent longer on the lane: count the entries
    assert [p[0] for p in path_points(graph, ["a"] + ["a->b"] * 7 + ["b"])] == [0, 0.5, 1, 1.5, 2, 2.5, 3, 3.5, 4]


def test_lanes_and_nodes_must_be_on_the_map():
    graph = lane_graph(one_way=True)
    with pytest.raises(ValueError, match="'c->b' is not a lane"):
        path_points(graph, ["c", "c->b", "b"])
    with pytest.raises(ValueError, match="'x' is not a node"):
        path_points(graph, ["a", "a->x"])


def test_scene_parks_robots_and_colours_by_id():
    graph = lane_graph()
    plan = Plan(map="lanes", planner="test", start_step=10, robots=[
        RobotPlan("10", "a", "b", ["a", "a->b", "a->b", "a->b", "b"]),
        RobotPlan("2", "c", "c", ["c"]),
    ])
    scene = build_scene(graph, plan)
    assert (scene.start_step, scene.steps, scene.last_step) == (10, 5, 14)
    assert scene.robots[1].positions == [(4.0, 3.0)] * 5
    assert [r.colour_index for r in scene.robots] == [1, 0]  # "2" sorts before "10"


def test_frame_steps_keep_both_ends():
    assert frame_steps(0, 5, 300) == [0, 1, 2, 3, 4, 5]
    steps = frame_steps(100, 1099, 20)
    assert len(steps) == 20 and steps[0] == 100 and steps[-1] == 1099


def test_render_run_png_for_the_demo_and_one_way_lanes(tmp_path):
    graph = lane_graph(one_way=True)
    plan = Plan(map="lanes", planner="test", robots=[RobotPlan("0", "a", "c", ["a", "a->b", "a->b", "a->b", "b",
                                                                              "b->c", "b->c", "c"])])
    out = render_run_png(graph, plan, tmp_path / "demo" / "final.png")
    assert out == tmp_path / "demo" / "final.png"
    assert_png(out)


def test_msgpack_record_with_late_start_step_renders_gif(tmp_path, capsys):
    doc = {"format": "chronofleet-plan", "version": 1, "map": "figure1", "planner": "executed", "start_step": 40,
           "robots": [{"id": "r1", "start": "B", "goal": "D", "path": ["B", "A", "C", "C", "D"]},
                      {"id": "r2", "start": "L", "goal": "H", "path": ["L", "K", "I", "H"]}],
           "unplanned": [{"id": "r3", "start": "P", "goal": "R", "reason": "boxed in"}]}
    record = tmp_path / "run.msgpack"
    record.write_bytes(msgpack.packb(doc))
    out = tmp_path / "run.gif"
    assert main(["render", str(record), "--map", str(MAPS / "figure1.yaml"), "-o", str(out), "--fps", "4"]) == 0
    assert "5 frames" in capsys.readouterr().out
    with Image.open(out) as image:
        assert image.n_frames > 1
    still = tmp_path / "run.png"
    assert main(["render", str(record), "--map", str(MAPS / "figure1.yaml"), "-o", str(still), "--step", "42",
                 "--trail", "2"]) == 0
    assert_png(still)


# -- pictures a person reads at a glance: labels, goals, legend, size ----------------------------

def renamed(plan_path: Path, tmp_path: Path, name) -> Path:
    """The plan with every robot id ``i`` renamed to ``name(i)``."""
    doc = json.loads(plan_path.read_text())
    for r in doc["robots"]:
        r["id"] = name(int(r["id"]))
    out = tmp_path / "renamed.json"
    out.write_text(json.dumps(doc))
    return out


def visible_texts(fig) -> list[str]:
    return [t.get_text() for t in fig.axes[0].texts if t.get_visible()]


def test_robots_and_their_goals_carry_the_same_label_until_they_arrive(warehouse_plan):
    from chronofleet.coordinator.render import render_frames

    graph = load_map(MAPS / "warehouse-small.yaml")
    doc = json.loads(warehouse_plan.read_text())
    ids = sorted(r["id"] for r in doc["robots"])
    scene = build_scene(graph, doc)
    frames = render_frames(graph, scene, steps=[scene.start_step, scene.last_step], trail=None)
    _, first = next(frames)
    assert sorted(visible_texts(first)) == sorted(ids * 2)  # on each dot, and beside each goal
    _, last = next(frames)
    assert sorted(visible_texts(last)) == ids  # all home: the dot's label says whose goal it is


def test_long_ids_become_numbers_with_a_legend(warehouse_plan, tmp_path):
    from chronofleet.coordinator.render import LEGEND_COLUMN_IN, robot_labels

    graph = load_map(MAPS / "warehouse-small.yaml")
    long_ids = renamed(warehouse_plan, tmp_path, lambda i: f"amr-east-{i:03d}")
    scene = build_scene(graph, json.loads(long_ids.read_text()))
    labels, numbered = robot_labels(scene.robots)
    assert numbered and labels == {f"amr-east-{i:03d}": str(i + 1) for i in range(5)}
    short = build_scene(graph, json.loads(warehouse_plan.read_text()))
    assert robot_labels(short.robots) == ({str(i): str(i) for i in range(5)}, False)
    plain, legend = tmp_path / "plain.png", tmp_path / "legend.png"
    for doc, out in ((warehouse_plan, plain), (long_ids, legend)):
        result = chronofleet("render", str(doc), "--map", str(MAPS / "warehouse-small.yaml"), "-o", str(out),
                             "--size", "6", "--dpi", "50")
        assert result.returncode == 0, result.stderr
    plain_size, legend_size = assert_png(plain), assert_png(legend)
    assert abs(plain_size[0] - 6 * 50) <= 1  # --size: the map's long side, here its width
    assert abs(legend_size[0] - plain_size[0] - LEGEND_COLUMN_IN * 50) <= 1 and legend_size[1] == plain_size[1]


def test_size_and_dpi_set_the_picture_and_a_gif_reports_its_frames(warehouse_plan, tmp_path):
    small, big = tmp_path / "small.png", tmp_path / "big.png"
    for out, dpi in ((small, "40"), (big, "80")):
        assert chronofleet("render", str(warehouse_plan), "--map", str(MAPS / "warehouse-small.yaml"),
                           "-o", str(out), "--size", "5", "--dpi", dpi).returncode == 0
    (w1, h1), (w2, h2) = assert_png(small), assert_png(big)
    assert abs(w2 - 2 * w1) <= 1 and abs(h2 - 2 * h1) <= 1
    gif = tmp_path / "run.gif"
    result = chronofleet("render", str(warehouse_plan), "--map", str(MAPS / "warehouse-small.yaml"),
                         "-o", str(gif), "--max-frames", "12", "--dpi", "30")
    assert result.returncode == 0, result.stderr
    assert result.stderr.strip().splitlines()[-1].startswith("frames: 12/12 of run.gif ("), result.stderr
    bad = chronofleet("render", str(warehouse_plan), "--map", str(MAPS / "warehouse-small.yaml"),
                      "-o", str(gif), "--dpi", "0")
    assert bad.returncode == 2 and "--dpi: must be a positive number" in bad.stderr


def test_the_demo_lists_only_the_picture_it_wrote(tmp_path, capsys):
    from chronofleet.coordinator.demo import _picture

    graph = load_map(MAPS / "figure1.yaml")
    doc = {"map": "warehouse-small", "robots": [{"id": "0", "start": "3,3", "goal": "3,3", "path": ["3,3"]}]}
    assert _picture(graph, doc, tmp_path / "run.png") is None
    assert "(no picture:" in capsys.readouterr().out and not (tmp_path / "run.png").exists()
