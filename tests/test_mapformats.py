"""Tests for shared/mapformats and files/maps.py: reading maps, scenarios and tasks.

Real benchmark files (tests/data, maps/) check that the parsers agree with counts derived
independently from the raw text; small inline documents check every error path, which must name
the source and the line or entry so that a person can fix the file.
"""

from __future__ import annotations

import collections
import math
import random
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]

from chronofleet.files.maps import TaskSpec, load_map, load_scen, load_tasks, parse_tasks  # noqa: E402
from chronofleet.shared.graph import Graph  # noqa: E402
from chronofleet.shared.mapformats import (  # noqa: E402
    MapFormatError,
    check_scen_on_graph,
    parse_map,
    parse_movingai_map,
    parse_native,
    parse_rmf,
    parse_scen,
)

DATA = ROOT / "tests" / "data"
MAPS = ROOT / "maps"


def read(path: Path) -> str:
    return path.read_text(encoding="utf-8")


def expect_error(call, *fragments: str) -> MapFormatError:
    """Run ``call`` and check it raises MapFormatError mentioning every fragment."""
    with pytest.raises(MapFormatError) as info:
        call()
    message = str(info.value)
    for fragment in fragments:
        assert fragment in message, f"{fragment!r} not in {message!r}"
    return info.value


# -- independent reference computations on raw MovingAI text ----------------------------------


def passable_cells(map_text: str) -> set[tuple[int, int]]:
    rows = map_text.splitlines()[4:]
    return {(x, y) for y, row in enumerate(rows) for x, c in enumerate(row) if c in ".GS"}


def expected_edge_count(cells: set[tuple[int, int]], eight: bool) -> int:
    """Directed lanes: every free side pair twice, plus (8-connected) diagonals not cutting corners."""
    count = 0
    for x, y in cells:
        for dx, dy in ((1, 0), (0, 1)):
            if (x + dx, y + dy) in cells:
                count += 2
        if eight:
            for dx in (1, -1):
                if {(x + dx, y + 1), (x + dx, y), (x, y + 1)} <= cells:
                    count += 2
    return count


def bfs(graph: Graph, start: str) -> dict[str, int]:
    dist = {start: 0}
    queue = collections.deque([start])
    while queue:
        node = queue.popleft()
        for nxt in graph[node]:
            if nxt not in dist:
                dist[nxt] = dist[node] + 1
                queue.append(nxt)
    return dist


# -- MovingAI .map ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "path",
    [DATA / "empty-16-16.map", DATA / "random-32-32-10.map", MAPS / "warehouse-10-20-10-2-1.map"],
    ids=lambda p: p.name,
)
def test_movingai_counts_match_the_raw_grid(path: Path) -> None:
    text = read(path)
    cells = passable_cells(text)
    four = parse_movingai_map(text, path.name)
    eight = parse_movingai_map(text, path.name, eight_connected=True)
    assert set(four.nodes) == {f"{x},{y}" for x, y in cells}
    assert len(eight) == len(cells)
    assert four.edge_count() == expected_edge_count(cells, eight=False)
    assert eight.edge_count() == expected_edge_count(cells, eight=True)
    assert eight.edge_count() > four.edge_count()
    assert four.name == path.stem
    height, width = (int(line.split()[1]) for line in text.splitlines()[1:3])
    assert (four.grid.width, four.grid.height) == (width, height)
    assert len(four.grid.blocked) == width * height - len(cells)


def test_empty_map_edge_counts() -> None:
    four = parse_movingai_map(read(DATA / "empty-16-16.map"), "empty-16-16.map")
    eight = parse_movingai_map(read(DATA / "empty-16-16.map"), "empty-16-16.map", eight_connected=True)
    assert len(four) == 256
    assert four.edge_count() == 2 * 2 * 15 * 16
    assert eight.edge_count() == 2 * 2 * 15 * 16 + 2 * 2 * 15 * 15


def test_movingai_coordinates_and_weights() -> None:
    graph = parse_movingai_map(read(DATA / "empty-16-16.map"), "empty-16-16.map", eight_connected=True)
    node = graph.nodes["3,7"]
    assert (node.x, node.y) == (3.0, 7.0)
    assert graph.edge("3,7", "4,7").distance == 1.0
    assert graph.edge("3,7", "4,8").distance == pytest.approx(math.sqrt(2))
    assert graph.edge("3,7", "4,8").steps == 2
    assert all(edge.two_way for edge in graph.edges())


def test_no_corner_cutting_on_random_map() -> None:
    text = read(DATA / "random-32-32-10.map")
    graph = parse_movingai_map(text, "random-32-32-10.map", eight_connected=True)
    diagonals = 0
    for edge in graph.edges():
        a, b = graph.nodes[edge.source], graph.nodes[edge.target]
        if a.x != b.x and a.y != b.y:
            diagonals += 1
            assert f"{int(b.x)},{int(a.y)}" in graph and f"{int(a.x)},{int(b.y)}" in graph
    assert diagonals > 0


def test_movingai_cell_characters_and_corner() -> None:
    text = "type octile\nheight 3\nwidth 4\nmap\n.GS@\nTO.W\n....\n"
    graph = parse_movingai_map(text, "chars.map", eight_connected=True)
    assert set(graph.nodes) == {"0,0", "1,0", "2,0", "2,1", "0,2", "1,2", "2,2", "3,2"}
    # (1,0)-(2,1) would pass the blocked corner (1,1): no diagonal there
    assert not graph.has_edge("1,0", "2,1")
    assert graph.has_edge("2,1", "3,2") is False  # (3,1) is W
    assert graph.has_edge("2,0", "2,1")


@pytest.mark.parametrize(
    "text, fragments",
    [
        ("", ["bad.map line 1", "expected 'type octile'"]),
        ("type grid\nheight 1\nwidth 1\nmap\n.\n", ["bad.map line 1", "'type grid'"]),
        ("type octile\nhieght 1\nwidth 1\nmap\n.\n", ["bad.map line 2", "expected 'height N'", "'hieght 1'"]),
        ("type octile\nheight 0\nwidth 1\nmap\n.\n", ["bad.map line 2", "positive integer"]),
        ("type octile\nheight 1\nwidht 1\nmap\n.\n", ["bad.map line 3", "expected 'width N'", "'widht 1'"]),
        ("type octile\nheight 1\nwidth x\nmap\n.\n", ["bad.map line 3", "'width x'"]),
        ("type octile\nheight 1\nwidth 1\nmpa\n.\n", ["bad.map line 4", "expected 'map'"]),
        ("type octile\nheight 1\n", ["bad.map line 3", "ends before"]),
        ("type octile\nheight 3\nwidth 2\nmap\n..\n..\n", ["bad.map line 7", "expected 3 map rows", "only 2"]),
        ("type octile\nheight 1\nwidth 2\nmap\n..\n..\n", ["bad.map line 6", "more rows than", "height 1"]),
        ("type octile\nheight 2\nwidth 3\nmap\n...\n..\n", ["bad.map line 6", "row 1 has 2 cells", "width 3"]),
        ("type octile\nheight 1\nwidth 3\nmap\n.x.\n", ["bad.map line 5", "column 2", "cell 1,0", "'x'"]),
    ],
)
def test_movingai_map_errors(text: str, fragments: list[str]) -> None:
    expect_error(lambda: parse_movingai_map(text, "bad.map"), *fragments)


def test_movingai_trailing_blank_lines_are_fine() -> None:
    graph = parse_movingai_map("type octile\nheight 1\nwidth 2\nmap\n..\n\n\n", "ok.map")
    assert len(graph) == 2


# -- MovingAI .scen -----------------------------------------------------------------------------


def test_scen_first_k_rows() -> None:
    text = read(DATA / "empty-16-16-random-1.scen")
    rows = [line.split("\t") for line in text.splitlines()[1:] if line.strip()]
    agents = parse_scen(text, "empty-16-16-random-1.scen", agents=5)
    assert len(agents) == 5
    for agent, row in zip(agents, rows):
        assert agent.start == f"{row[4]},{row[5]}"
        assert agent.goal == f"{row[6]},{row[7]}"
        assert agent.bucket == int(row[0])
        assert agent.optimal_length == pytest.approx(float(row[8]))
        assert agent.map_name == "empty-16-16.map"
        assert (agent.map_width, agent.map_height) == (16, 16)
    assert agents[0].line == 2
    everything = parse_scen(text, "empty-16-16-random-1.scen")
    assert len(everything) == len(rows)
    assert everything[:5] == agents


def test_scen_more_agents_than_rows() -> None:
    text = read(DATA / "empty-16-16-random-1.scen")
    rows = len([line for line in text.splitlines()[1:] if line.strip()])
    expect_error(lambda: parse_scen(text, "e.scen", agents=rows + 1),
                 "e.scen", f"asked for {rows + 1} agents", f"only {rows} rows")
    expect_error(lambda: parse_scen(text, "e.scen", agents=0), "e.scen", "must be at least 1, got 0")


@pytest.mark.parametrize("name", ["empty-16-16", "random-32-32-10"])
def test_scen_fits_its_map(name: str) -> None:
    graph = parse_movingai_map(read(DATA / f"{name}.map"), f"{name}.map")
    agents = parse_scen(read(DATA / f"{name}-random-1.scen"), f"{name}-random-1.scen")
    check_scen_on_graph(agents, graph, f"{name}-random-1.scen")


def test_scen_start_on_blocked_cell() -> None:
    text = read(DATA / "random-32-32-10.map")
    graph = parse_movingai_map(text, "random-32-32-10.map")
    bx, by = sorted(graph.grid.blocked)[0]
    fx, fy = map(int, next(iter(graph.nodes)).split(","))
    scen = (f"version 1\n0\trandom-32-32-10.map\t32\t32\t{fx}\t{fy}\t{fx}\t{fy}\t0\n"
            f"0\trandom-32-32-10.map\t32\t32\t{bx}\t{by}\t{fx}\t{fy}\t1\n")
    agents = parse_scen(scen, "blocked.scen")
    expect_error(lambda: check_scen_on_graph(agents, graph, "blocked.scen"),
                 "blocked.scen line 3", f"start '{bx},{by}' is a wall (a blocked cell)")


def test_scen_wrong_map_size_and_shared_goal() -> None:
    graph = parse_movingai_map(read(DATA / "empty-16-16.map"), "empty-16-16.map")
    wrong = parse_scen("version 1\n0\tx.map\t32\t32\t1\t1\t2\t2\t1.4\n", "wrong.scen")
    expect_error(lambda: check_scen_on_graph(wrong, graph, "wrong.scen"),
                 "wrong.scen line 2", "32x32", "16x16")
    shared = parse_scen("version 1\n0\tx.map\t16\t16\t1\t1\t2\t2\t1\n0\tx.map\t16\t16\t3\t3\t2\t2\t1\n",
                        "shared.scen")
    expect_error(lambda: check_scen_on_graph(shared, graph, "shared.scen"),
                 "shared.scen line 3", "goal 2,2", "line 2")


@pytest.mark.parametrize(
    "text, fragments",
    [
        ("", ["s.scen line 1", "expected 'version 1'"]),
        ("version 2\n", ["s.scen line 1", "'version 2'"]),
        ("version 1\n0\tm.map\t16\t16\t1\t1\t2\n", ["s.scen line 2", "expected 9", "got 7"]),
        ("version 1\n0\tm.map\t16\t16\ta\t1\t2\t2\t1\n", ["s.scen line 2", "start_x", "'a'"]),
        ("version 1\n0\tm.map\t16\t16\t1\t1\t2\t2\tfar\n", ["s.scen line 2", "optimal_length"]),
        ("version 1\n\n0\tm.map\t16\t16\t1\t16\t2\t2\t1\n", ["s.scen line 3", "start (1, 16)", "outside"]),
        ("version 1\n0\tm.map\t16\t16\t1\t1\t2\t-2\t1\n", ["s.scen line 2", "goal_y", "negative"]),
    ],
)
def test_scen_errors(text: str, fragments: list[str]) -> None:
    expect_error(lambda: parse_scen(text, "s.scen"), *fragments)


# -- Open-RMF nav graphs ------------------------------------------------------------------------


def rmf_lanes(path: Path, level: str) -> tuple[list, set[tuple[int, int]]]:
    data = yaml.safe_load(read(path))["levels"][level]
    return data["vertices"], {(lane[0], lane[1]) for lane in data["lanes"]}


@pytest.mark.parametrize(
    "path, level",
    [
        (DATA / "airport_terminal_nav_graph_0.yaml", None),
        (DATA / "far_nav_graph_0.yaml", None),
        (DATA / "hotel_nav_graph_0.yaml", "L1"),
        (DATA / "hotel_nav_graph_0.yaml", "L2"),
        (DATA / "hotel_nav_graph_0.yaml", "L3"),
        (MAPS / "office_nav_graph_0.yaml", None),
    ],
    ids=lambda v: v.name if isinstance(v, Path) else str(v),
)
def test_rmf_lanes_become_edges(path: Path, level: str | None) -> None:
    graph = parse_rmf(read(path), path.name, level=level)
    level_key = level or next(iter(yaml.safe_load(read(path))["levels"]))
    vertices, lanes = rmf_lanes(path, level_key)
    ids = list(graph.nodes)
    assert len(ids) == len(vertices)
    assert graph.edge_count() == len(lanes)
    for u, v in lanes:
        edge = graph.edge(ids[u], ids[v])
        assert edge.two_way == ((v, u) in lanes)
        (x0, y0), (x1, y1) = vertices[u][:2], vertices[v][:2]
        assert edge.distance == pytest.approx(math.hypot(x1 - x0, y1 - y0))
    for index, (vertex, node_id) in enumerate(zip(vertices, ids)):
        name = vertex[2].get("name", "")
        assert node_id == (name if name else str(index))
        assert (graph.nodes[node_id].x, graph.nodes[node_id].y) == (vertex[0], vertex[1])


def test_rmf_pairs_and_one_way_lanes() -> None:
    graph = parse_rmf(read(DATA / "far_nav_graph_0.yaml"), "far_nav_graph_0.yaml")
    one_way = sorted((e.source, e.target) for e in graph.edges() if not e.two_way)
    assert one_way == [("1", "3"), ("4", "0")]
    assert not graph.has_edge("3", "1") and not graph.has_edge("0", "4")
    assert graph.edge("dock1", "0").two_way and graph.edge("0", "dock1").two_way
    airport = parse_rmf(read(DATA / "airport_terminal_nav_graph_0.yaml"), "airport.yaml")
    assert all(edge.two_way for edge in airport.edges())
    assert "zone_1" in airport and "charger_cleanerBotA_0" in airport and "0" in airport


def test_rmf_levels() -> None:
    text = read(DATA / "hotel_nav_graph_0.yaml")
    expect_error(lambda: parse_rmf(text, "hotel_nav_graph_0.yaml"),
                 "hotel_nav_graph_0.yaml line", "3 levels", "'L1', 'L2', 'L3'", "level=")
    expect_error(lambda: parse_rmf(text, "hotel_nav_graph_0.yaml", level="L9"),
                 "no level 'L9'", "'L1', 'L2', 'L3'")
    assert "lobby" in parse_rmf(text, "hotel_nav_graph_0.yaml", level="L1")


def test_rmf_id_rule() -> None:
    text = """
levels:
  L1:
    vertices:
      - [0, 0, {name: dock}]
      - [1, 0, {name: twin}]
      - [2, 0, {name: twin}]
      - [3, 0, {name: '0'}]
      - [4, 0, {name: '4'}]
      - [5, 0, {name: 'a->b'}]
      - [6, 0]
    lanes:
      - [0, 1, {}]
"""
    graph = parse_rmf(text, "ids.yaml")
    assert list(graph.nodes) == ["dock", "1", "2", "3", "4", "5", "6"]
    assert graph.edge_count() == 1 and not graph.edge("dock", "1").two_way


RMF_HEAD = "levels:\n  L1:\n    vertices:\n      - [0, 0, {name: a}]\n      - [1, 0, {name: b}]\n"


@pytest.mark.parametrize(
    "text, fragments",
    [
        ("building_name: x\n", ["r.yaml", "levels"]),
        ("levels: {}\n", ["r.yaml", "levels"]),
        ("levels:\n  L1: [1, 2]\n", ["r.yaml line 2", "levels.L1", "mapping"]),
        ("levels:\n  L1:\n    lanes: []\n", ["r.yaml", "levels.L1.vertices", "non-empty"]),
        (RMF_HEAD + "      - [2]\n", ["r.yaml line 6", "levels.L1.vertices[2]", "expected [x, y"]),
        (RMF_HEAD + "      - [x, 0]\n", ["r.yaml line 6", "vertices[2]", "finite numbers"]),
        (RMF_HEAD + "      - [2, 0, {name: [1]}]\n", ["r.yaml line 6", "vertices[2][2].name", "string"]),
        (RMF_HEAD + "    lanes:\n      - [0, 1, {}]\n      - [0, 7, {}]\n",
         ["r.yaml line 8", "levels.L1.lanes[1]", "unknown vertex 7", "0..1"]),
        (RMF_HEAD + "    lanes:\n      - [1, 1]\n", ["r.yaml line 7", "lanes[0]", "to itself"]),
        (RMF_HEAD + "    lanes:\n      - [0, 1, 5]\n", ["r.yaml line 7", "lanes[0]", "mapping"]),
        (RMF_HEAD.replace("[1, 0,", "[0, 0,") + "    lanes:\n      - [0, 1]\n",
         ["r.yaml line 7", "lanes[0]", "distance"]),
        ("levels:\n  L1:\n    vertices: [[0, 0]\n", ["r.yaml line", "YAML syntax error"]),
    ],
)
def test_rmf_errors(text: str, fragments: list[str]) -> None:
    expect_error(lambda: parse_rmf(text, "r.yaml"), *fragments)


# -- native YAML --------------------------------------------------------------------------------

NATIVE_GRAPH = """\
name: tiny
description: three nodes
nodes:
  - {id: A, x: 0, y: 0}
  - {id: B, x: 3, y: 4}
  - {id: 7, x: 3, y: 0}
edges:
  - {from: A, to: B}
  - {from: B, to: 7, weight: 2.5, one_way: true, entry_angle: 10, exit_angle: 370}
"""


def test_native_graph_form() -> None:
    graph = parse_native(NATIVE_GRAPH, "tiny.yaml")
    assert graph.name == "tiny" and graph.grid is None
    assert set(graph.nodes) == {"A", "B", "7"}
    forward, back = graph.edge("A", "B"), graph.edge("B", "A")
    assert forward.distance == pytest.approx(5.0) and forward.steps == 5 and forward.two_way
    assert forward.entry_angle == pytest.approx(math.degrees(math.atan2(4, 3)))
    assert back.entry_angle == pytest.approx((forward.exit_angle + 180) % 360) and back.two_way
    lane = graph.edge("B", "7")
    assert (lane.distance, lane.steps, lane.two_way) == (2.5, 3, False)
    assert (lane.entry_angle, lane.exit_angle) == (10.0, 10.0)
    assert not graph.has_edge("7", "B")
    assert graph.edge_count() == 3


def test_native_grid_form() -> None:
    text = 'name: g\nconnectivity: 8\ngrid:\n  - "..#"\n  - ".@."\n  - "..."\n'
    graph = parse_native(text, "g.yaml")
    assert len(graph) == 7 and graph.grid.blocked == frozenset({(2, 0), (1, 1)})
    cells = {tuple(map(int, n.split(","))) for n in graph.nodes}
    assert graph.edge_count() == expected_edge_count(cells, eight=True)
    four = parse_native(text.replace("connectivity: 8\n", ""), "g.yaml")
    assert four.edge_count() == expected_edge_count(cells, eight=False)
    assert parse_native(text.replace("connectivity: 8\n", ""), "g.yaml",
                        eight_connected=True).edge_count() == graph.edge_count()
    block = parse_native("grid: |\n  ..#\n  .@.\n  ...\n", "block.yaml", eight_connected=True)
    assert set(block.nodes) == set(graph.nodes) and block.name == "block"


def native_error_cases() -> list[tuple[str, list[str]]]:
    head = "nodes:\n  - {id: A, x: 0, y: 0}\n  - {id: B, x: 1, y: 0}\n"
    return [
        ("", ["n.yaml", "expected a mapping"]),
        ("[1, 2]\n", ["n.yaml line 1", "expected a mapping"]),
        ("name: x\n", ["n.yaml", "'nodes'", "'grid'"]),
        (head + 'grid: ["."]\n', ["n.yaml line 4", "grid", "not both"]),
        (head + "colour: red\n", ["n.yaml line 4", "colour", "unknown key"]),
        ("name: 3\n" + head, ["n.yaml line 1", "name", "non-empty string"]),
        ("nodes: []\n", ["n.yaml line 1", "nodes", "non-empty"]),
        ("nodes:\n  - {id: A, x: 0}\n", ["n.yaml line 2", "nodes[0]", "missing 'y'"]),
        ("nodes:\n  - {id: A, x: 0, y: 0, z: 1}\n", ["n.yaml line 2", "nodes[0]", "unknown key 'z'"]),
        ("nodes:\n  - {id: A, x: zero, y: 0}\n", ["n.yaml line 2", "nodes[0].x", "number"]),
        ("nodes:\n  - {id: yes, x: 0, y: 0}\n", ["n.yaml line 2", "nodes[0].id", "boolean", "quote"]),
        ("nodes:\n  - {id: 'a->b', x: 0, y: 0}\n", ["n.yaml line 2", "nodes[0]", "'->'"]),
        (head + "  - {id: A, x: 2, y: 0}\n", ["n.yaml line 4", "nodes[2]", "duplicate node id 'A'", "nodes[0]"]),
        (head + "edges:\n  - {from: A, to: B}\n  - {from: B, to: Z}\n",
         ["n.yaml line 6", "edges[1]", "unknown node 'Z'"]),
        (head + "edges:\n  - {from: A}\n", ["n.yaml line 5", "edges[0]", "missing 'to'"]),
        (head + "edges:\n  - {from: A, to: A}\n", ["n.yaml line 5", "edges[0]", "itself"]),
        (head + "edges:\n  - {from: A, to: B, wieght: 2}\n", ["n.yaml line 5", "edges[0]", "'wieght'"]),
        (head + "edges:\n  - {from: A, to: B, weight: 0}\n", ["n.yaml line 5", "edges[0].weight", "positive"]),
        (head + "edges:\n  - {from: A, to: B, one_way: 1}\n", ["n.yaml line 5", "edges[0].one_way", "true or false"]),
        (head + "edges:\n  - {from: A, to: B, entry_angle: north}\n", ["n.yaml line 5", "edges[0].entry_angle"]),
        (head + "edges:\n  - {from: A, to: B}\n  - {from: B, to: A, one_way: true}\n",
         ["n.yaml line 6", "edges[1]", "duplicate edge B->A", "edges[0]"]),
        (head + "edges: {A: B}\n", ["n.yaml line 4", "edges", "list"]),
        (head + "nodes: []\n", ["n.yaml line 4", "'nodes' appears twice", "line 1"]),
        (head + "edges:\n  - {from: A, to: B\n", ["n.yaml line 6", "YAML syntax error", "starts on line 5"]),
        ('grid: |\n  ..\n  .?\n', ["n.yaml line 1", "grid", "cell 1,1", "'?'"]),
        ('grid: []\n', ["n.yaml line 1", "grid", "no rows"]),
        ('grid: 5\n', ["n.yaml line 1", "grid", "list of strings"]),
        ('grid:\n  - "..."\n  - ".."\n', ["n.yaml line 3", "grid[1]", "row 1 has 2 cells", "expected 3"]),
        ('grid:\n  - "..."\n  - ".x."\n', ["n.yaml line 3", "grid[1]", "cell 1,1", "'x'"]),
        ('grid:\n  - "@@"\n', ["n.yaml line 1", "no free cell"]),
        ('grid:\n  - 12\n', ["n.yaml line 2", "grid[0]", "string"]),
        ('connectivity: 6\ngrid: ["."]\n', ["n.yaml line 1", "connectivity", "4 or 8"]),
        ('grid: ["."]\nedges: []\n', ["n.yaml", "not both"]),
    ]


@pytest.mark.parametrize("text, fragments", native_error_cases())
def test_native_errors(text: str, fragments: list[str]) -> None:
    expect_error(lambda: parse_native(text, "n.yaml"), *fragments)


def test_native_option_conflicts() -> None:
    expect_error(lambda: parse_native(NATIVE_GRAPH, "tiny.yaml", eight_connected=True),
                 "tiny.yaml", "eight_connected", "graph-form")
    expect_error(lambda: parse_native('connectivity: 4\ngrid: ["."]\n', "g.yaml", eight_connected=True),
                 "g.yaml line 1", "connectivity 4")


# -- dispatch -----------------------------------------------------------------------------------


def test_parse_map_dispatch() -> None:
    assert len(parse_map(read(DATA / "empty-16-16.map"), "empty-16-16.map")) == 256
    rmf = parse_map(read(DATA / "hotel_nav_graph_0.yaml"), "hotel_nav_graph_0.yaml", level="L2")
    assert len(rmf) == 17
    native = parse_map(NATIVE_GRAPH, "maps/tiny.yml")
    assert set(native.nodes) == {"A", "B", "7"}
    expect_error(lambda: parse_map("version 1\n", "x.scen"), "x.scen", "scenario")
    expect_error(lambda: parse_map("", "x.txt"), "x.txt", "'.txt'", ".map")
    expect_error(lambda: parse_map(NATIVE_GRAPH, "tiny.yaml", level="L1"), "tiny.yaml", "level")
    expect_error(lambda: parse_map(read(DATA / "empty-16-16.map"), "e.map", level="L1"), "e.map", "level")
    expect_error(lambda: parse_map(read(DATA / "far_nav_graph_0.yaml"), "far.yaml", eight_connected=True),
                 "far.yaml", "eight_connected")
    expect_error(lambda: parse_map("a: [\n", "broken.yaml"), "broken.yaml line", "YAML syntax error")


# -- the paper's maps ---------------------------------------------------------------------------

PAPER_MAPS = {
    "warehouse-small": (20, 20),
    "warehouse-large": (50, 50),
    "office-narrow": (30, 30),
    "open-grid": (40, 40),
    "crossed-corridors": (35, 35),
}


def fit_robots(graph: Graph, robots: int, min_distance: int, seed: int = 0) -> bool:
    """Greedily pick distinct starts and goals at least ``min_distance`` steps apart."""
    rng = random.Random(seed)
    nodes = sorted(graph.nodes)
    used_starts: set[str] = set()
    used_goals: set[str] = set()
    for _ in range(robots):
        for _attempt in range(200):
            start = rng.choice(nodes)
            if start in used_starts:
                continue
            far = [n for n, d in bfs(graph, start).items() if d >= min_distance and n not in used_goals]
            if far:
                used_starts.add(start)
                used_goals.add(rng.choice(far))
                break
        else:
            return False
    return True


@pytest.mark.parametrize("name", sorted(PAPER_MAPS))
def test_paper_maps(name: str) -> None:
    graph = load_map(MAPS / f"{name}.yaml")
    width, height = PAPER_MAPS[name]
    assert graph.name == name
    assert (graph.grid.width, graph.grid.height) == (width, height)
    assert len(graph) + len(graph.grid.blocked) == width * height
    assert len(graph) >= 200
    assert len(bfs(graph, next(iter(graph.nodes)))) == len(graph), "free cells must be connected"
    assert all(edge.distance == 1.0 for edge in graph.edges()), "the maps are 4-connected"
    assert fit_robots(graph, robots=50, min_distance=15)


def test_warehouse_small_size() -> None:
    assert 230 <= len(load_map(MAPS / "warehouse-small.yaml")) <= 280


FIGURE1_ROUTES = ["BACDHIN", "LKIHDCQ", "EDHINOP", "MKINOQR"]


def test_figure1() -> None:
    graph = load_map(MAPS / "figure1.yaml")
    assert sorted(graph.nodes) == [chr(c) for c in range(ord("A"), ord("R") + 1)]
    for route in FIGURE1_ROUTES:
        for a, b in zip(route, route[1:]):
            assert graph.has_edge(a, b), f"{a}->{b} missing for route {route}"
    assert all(edge.two_way and edge.steps == 1 and edge.distance == 1.0 for edge in graph.edges())
    assert len(bfs(graph, "A")) == len(graph)


@pytest.mark.parametrize(
    "name, nodes",
    [("warehouse-10-20-10-2-1.map", 5699), ("office_nav_graph_0.yaml", 29)],
)
def test_copied_maps_load(name: str, nodes: int) -> None:
    assert len(load_map(MAPS / name)) == nodes


def test_copied_scen_fits_copied_map() -> None:
    graph = load_map(MAPS / "warehouse-10-20-10-2-1.map")
    agents = load_scen(MAPS / "warehouse-10-20-10-2-1-random-1.scen", agents=100)
    assert len(agents) == 100
    check_scen_on_graph(agents, graph, "warehouse-10-20-10-2-1-random-1.scen")


# -- files/maps.py ----------------------------------------------------------------------


def test_load_map_names_graph_after_file(tmp_path: Path) -> None:
    path = tmp_path / "my-floor.yaml"
    path.write_text(NATIVE_GRAPH, encoding="utf-8")
    assert load_map(path).name == "my-floor"
    grid = tmp_path / "room.map"
    grid.write_text(read(DATA / "empty-16-16.map"), encoding="utf-8")
    assert load_map(grid, eight_connected=True).edge_count() == 1860
    rmf = tmp_path / "hotel.yaml"
    rmf.write_text(read(DATA / "hotel_nav_graph_0.yaml"), encoding="utf-8")
    assert load_map(rmf, level="L3").name == "hotel"


def test_load_map_errors(tmp_path: Path) -> None:
    broken = tmp_path / "broken.yaml"
    broken.write_text(NATIVE_GRAPH.replace("to: 7", "to: Z"), encoding="utf-8")
    expect_error(lambda: load_map(broken), "broken.yaml line 9", "edges[1]", "unknown node 'Z'")
    binary = tmp_path / "blob.map"
    binary.write_bytes(b"\xff\xfe\x00")
    expect_error(lambda: load_map(binary), "blob.map", "UTF-8")
    expect_error(lambda: load_map(tmp_path / "missing.map"), "missing.map", "no such file")
    expect_error(lambda: load_map(tmp_path), str(tmp_path), "is a folder")


def test_load_scen(tmp_path: Path) -> None:
    path = tmp_path / "s.scen"
    path.write_text(read(DATA / "empty-16-16-random-1.scen"), encoding="utf-8")
    assert len(load_scen(path, agents=3)) == 3
    expect_error(lambda: load_scen(path, agents=10_000), "s.scen", "asked for 10000 agents")


def test_load_tasks_forms(tmp_path: Path) -> None:
    listed = tmp_path / "tasks.yaml"
    listed.write_text("- {id: r1, start: A, goal: B}\n- {id: 2, start: '3,4', goal: 7}\n", encoding="utf-8")
    expected = [TaskSpec("r1", "A", "B"), TaskSpec("2", "3,4", "7")]
    assert load_tasks(listed) == expected
    wrapped = tmp_path / "tasks.yml"
    wrapped.write_text("tasks:\n  - {id: r1, start: A, goal: B}\n  - {id: 2, start: '3,4', goal: 7}\n",
                       encoding="utf-8")
    assert load_tasks(wrapped) == expected
    as_json = tmp_path / "tasks.json"
    as_json.write_text('{"tasks": [{"id": "r1", "start": "A", "goal": "B"},'
                       ' {"id": 2, "start": "3,4", "goal": 7}]}', encoding="utf-8")
    assert load_tasks(as_json) == expected


@pytest.mark.parametrize(
    "text, source, fragments",
    [
        ("- {id: r1, start: A}\n", "t.yaml", ["t.yaml line 1", "[0]", "missing 'goal'"]),
        ("tasks:\n  - {id: r1, start: A, goal: B}\n  - {id: r1, start: C, goal: D}\n", "t.yaml",
         ["t.yaml line 3", "tasks[1]", "duplicate task id 'r1'"]),
        ("- {id: r1, start: A, goal: B, priority: 3}\n", "t.yaml", ["t.yaml line 1", "'priority'"]),
        ("- {id: r1, start: [A], goal: B}\n", "t.yaml", ["t.yaml line 1", "'start'"]),
        ("- {id: true, start: A, goal: B}\n", "t.yaml", ["t.yaml line 1", "'id'"]),
        ("- r1\n", "t.yaml", ["t.yaml line 1", "[0]", "mapping"]),
        ("[]\n", "t.yaml", ["t.yaml", "no tasks"]),
        ("robots: []\n", "t.yaml", ["t.yaml line 1", "'tasks'"]),
        ("tasks: 5\n", "t.yaml", ["t.yaml line 1", "list"]),
        ("- {id: r1, start: A, goal: B\n", "t.yaml", ["t.yaml line", "YAML syntax error"]),
        ('[{"id": "r1", "start": "A"}]', "t.json", ["t.json", "[0]", "missing 'goal'"]),
        ('[{"id": "r1", "start": "A", "goal": "B"},\n {"id": "r1"', "t.json",
         ["t.json line 2", "JSON syntax error"]),
    ],
)
def test_task_errors(text: str, source: str, fragments: list[str]) -> None:
    expect_error(lambda: parse_tasks(text, source), *fragments)
