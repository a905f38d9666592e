"""chronofleet's own map format: YAML, in a graph form or an ASCII grid form.

The graph form carries everything the paper's multi-layer dictionary holds (distance, entry and
exit angles, direction) for hand-drawn waypoint graphs such as the paper's Figure 1; the grid
form is a compact way to write warehouse layouts.  docs/formats.md ("Maps") is the reference.

Graph form::

    name: figure1
    nodes:
      - {id: A, x: 0, y: 0}
      - {id: B, x: 1, y: 0}
    edges:
      - {from: A, to: B}                        # two-way, Euclidean distance, straight headings
      - {from: B, to: C, weight: 2, one_way: true, entry_angle: 0, exit_angle: 90}

Grid form::

    name: tiny
    connectivity: 4           # or 8; optional, default 4
    grid:
      - "..@."
      - "...."

Both forms may carry a free-text ``description``.  Unknown keys are errors, so a misspelt
``wieght`` cannot silently fall back to the default.
"""

from __future__ import annotations

import math
from pathlib import PurePath
from typing import Any

from chronofleet.shared.graph import Graph, GraphError, grid_from_passable
from chronofleet.shared.mapformats import MapFormatError, PathKey, YamlDocument, load_yaml

GRID_FREE = frozenset(".")
GRID_BLOCKED = frozenset("@#")

COMMON_KEYS = {"name", "description"}
GRAPH_KEYS = COMMON_KEYS | {"nodes", "edges"}
GRID_KEYS = COMMON_KEYS | {"grid", "connectivity"}
NODE_KEYS = {"id", "x", "y"}
EDGE_KEYS = {"from", "to", "weight", "entry_angle", "exit_angle", "one_way"}


def _number(doc: YamlDocument, path: tuple[PathKey, ...], value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise doc.error(path, f"expected a finite number, got {value!r}")
    return float(value)


def _node_ref(doc: YamlDocument, path: tuple[PathKey, ...], value: Any) -> str:
    """A node id as written in YAML: a string, or an integer taken as its decimal string."""
    if isinstance(value, bool):
        raise doc.error(
            path, f"got the boolean {value!r}; quote the id (YAML reads yes/no/on/off as booleans)"
        )
    if isinstance(value, int):
        return str(value)
    if not isinstance(value, str) or not value:
        raise doc.error(path, f"expected a non-empty string id, got {value!r}")
    return value


def _check_keys(
    doc: YamlDocument, path: tuple[PathKey, ...], entry: Any, allowed: set[str], what: str
) -> dict:
    if not isinstance(entry, dict):
        raise doc.error(path, f"expected a mapping ({what}), got {entry!r}")
    unknown = sorted(str(k) for k in entry if k not in allowed)
    if unknown:
        raise doc.error(
            path, f"unknown key {unknown[0]!r} (allowed: {', '.join(sorted(allowed))})"
        )
    return entry


def _parse_graph_form(doc: YamlDocument, data: dict, name: str) -> Graph:
    nodes = data.get("nodes")
    edges = data.get("edges", [])
    if edges is None:
        edges = []
    if not isinstance(nodes, list) or not nodes:
        raise doc.error(("nodes",), "expected a non-empty list of {id, x, y}")
    if not isinstance(edges, list):
        raise doc.error(("edges",), "expected a list of {from, to, ...}")

    graph = Graph(name=name)
    first_seen: dict[str, int] = {}
    for index, entry in enumerate(nodes):
        path: tuple[PathKey, ...] = ("nodes", index)
        _check_keys(doc, path, entry, NODE_KEYS, "id, x, y")
        for key in NODE_KEYS:
            if key not in entry:
                raise doc.error(path, f"missing {key!r}")
        node_id = _node_ref(doc, path + ("id",), entry["id"])
        if node_id in first_seen:
            raise doc.error(path, f"duplicate node id {node_id!r} (also nodes[{first_seen[node_id]}])")
        x = _number(doc, path + ("x",), entry["x"])
        y = _number(doc, path + ("y",), entry["y"])
        try:
            graph.add_node(node_id, x, y)
        except GraphError as exc:
            raise doc.error(path, str(exc)) from None
        first_seen[node_id] = index

    given: dict[tuple[str, str], int] = {}  # directed lane -> edges[] entry that made it
    for index, entry in enumerate(edges):
        path = ("edges", index)
        _check_keys(doc, path, entry, EDGE_KEYS, "from, to, weight?, entry_angle?, exit_angle?, one_way?")
        for key in ("from", "to"):
            if key not in entry:
                raise doc.error(path, f"missing {key!r}")
        ends = []
        for key in ("from", "to"):
            node_id = _node_ref(doc, path + (key,), entry[key])
            if node_id not in graph:
                raise doc.error(path, f"unknown node {node_id!r}")
            ends.append(node_id)
        source_id, target_id = ends
        if source_id == target_id:
            raise doc.error(path, f"edge from {source_id!r} to itself (waiting is built in)")
        one_way = entry.get("one_way", False)
        if not isinstance(one_way, bool):
            raise doc.error(path + ("one_way",), f"expected true or false, got {one_way!r}")
        weight = entry.get("weight")
        if weight is not None:
            weight = _number(doc, path + ("weight",), weight)
            if weight <= 0:
                raise doc.error(path + ("weight",), f"must be positive, got {weight:g}")
        angles = {}
        for key in ("entry_angle", "exit_angle"):
            if entry.get(key) is not None:
                angles[key] = _number(doc, path + (key,), entry[key])
        lanes = [(source_id, target_id)] + ([] if one_way else [(target_id, source_id)])
        for lane in lanes:
            if lane in given:
                raise doc.error(
                    path, f"duplicate edge {lane[0]}->{lane[1]} (already given by edges[{given[lane]}])"
                )
        for lane in lanes:
            given[lane] = index
        try:
            graph.add_edge(source_id, target_id, weight, angles.get("entry_angle"),
                           angles.get("exit_angle"), two_way=not one_way)
        except GraphError as exc:
            raise doc.error(path, str(exc)) from None
    return graph


def _parse_grid_form(doc: YamlDocument, data: dict, name: str, eight_connected: bool) -> Graph:
    grid = data["grid"]
    if isinstance(grid, str):  # a block scalar: one row a line
        rows = [line for line in grid.splitlines() if line.strip()]
        row_paths: list[tuple[PathKey, ...]] = [("grid",)] * len(rows)
    elif isinstance(grid, list):
        rows = grid
        row_paths = [("grid", i) for i in range(len(rows))]
    else:
        raise doc.error(("grid",), "expected a list of strings, one per row")
    if not rows:
        raise doc.error(("grid",), "the grid has no rows")

    connectivity = data.get("connectivity")
    if connectivity is not None:
        if isinstance(connectivity, bool) or connectivity not in (4, 8):
            raise doc.error(("connectivity",), f"expected 4 or 8, got {connectivity!r}")
        if eight_connected and connectivity == 4:
            raise doc.error(
                ("connectivity",), "the map says connectivity 4 but eight_connected was asked for"
            )
    else:
        connectivity = 8 if eight_connected else 4

    width = None
    passable: list[list[bool]] = []
    for y, (row, path) in enumerate(zip(rows, row_paths)):
        if not isinstance(row, str):
            raise doc.error(path, f"expected a string of '.', '@' or '#', got {row!r}")
        if width is None:
            width = len(row)
        elif len(row) != width:
            raise doc.error(path, f"row {y} has {len(row)} cells, expected {width} (the width of row 0)")
        flags = []
        for x, cell in enumerate(row):
            if cell in GRID_FREE:
                flags.append(True)
            elif cell in GRID_BLOCKED:
                flags.append(False)
            else:
                raise doc.error(
                    path, f"cell {x},{y}: unknown character {cell!r} (use '.' free, '@' or '#' blocked)"
                )
        passable.append(flags)
    if not any(any(row) for row in passable):
        raise doc.error(("grid",), "the grid has no free cell")
    return grid_from_passable(passable, name=name, eight_connected=connectivity == 8)


def parse_native(text: str, source: str, *, eight_connected: bool = False) -> Graph:
    """Parse a native chronofleet YAML map (graph form or grid form).

    ``eight_connected`` only matters for grids that do not state ``connectivity``; asking for it
    on a graph-form map, or on a grid that says 4, is an error because it cannot be honoured.
    """
    doc = load_yaml(text, source)
    data = doc.data
    if not isinstance(data, dict):
        raise MapFormatError(
            source, "expected a mapping with 'nodes' and 'edges', or with 'grid'", doc.line(())
        )
    has_graph = "nodes" in data or "edges" in data
    has_grid = "grid" in data
    if has_graph and has_grid:
        raise doc.error(("grid",), "a map has either 'nodes'/'edges' or 'grid', not both")
    if not has_graph and not has_grid:
        raise MapFormatError(
            source, "expected 'nodes' and 'edges' (graph form) or 'grid' (grid form)", doc.line(())
        )
    allowed = GRID_KEYS if has_grid else GRAPH_KEYS
    unknown = sorted(str(k) for k in data if k not in allowed)
    if unknown:
        raise doc.error(
            (unknown[0],), f"unknown key (allowed here: {', '.join(sorted(allowed))})"
        )
    name = data.get("name", PurePath(source).stem)
    if not isinstance(name, str) or not name:
        raise doc.error(("name",), f"expected a non-empty string, got {name!r}")
    description = data.get("description")
    if description is not None and not isinstance(description, str):
        raise doc.error(("description",), f"expected text, got {description!r}")

    if has_grid:
        return _parse_grid_form(doc, data, name, eight_connected)
    if eight_connected:
        raise MapFormatError(source, "eight_connected applies only to grid maps, not to a graph-form map")
    return _parse_graph_form(doc, data, name)
