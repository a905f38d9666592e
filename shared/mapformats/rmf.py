"""Open-RMF navigation graphs (the ``*_nav_graph_*.yaml`` files rmf_building_map_tools writes).

Reading them lets chronofleet coordinate robots on the same building maps that Open-RMF fleets
use.  The parts read are::

    levels:
      L1:
        vertices:            # [x, y, {name: ..., is_charger: ..., ...}]
          - [12.5, -3.0, {name: lobby}]
        lanes:               # [from_index, to_index, {door_name | speed_limit | ...}]
          - [0, 1, {}]

Lanes are directed; a two-way lane is listed once in each direction.  Everything else (doors,
lifts, lane and vertex attributes) is ignored: the planner needs only the geometry.

Node ids
--------
A vertex's id is its ``name`` when that name is non-empty, used by no other vertex of the level,
contains no ``"->"`` (which marks an edge in a path) and is not a number other than the vertex's
own index.  Otherwise the id is the vertex's index in the list, as a string (``"7"``).  So named
places such as ``"lobby"`` can be used in task files directly, and ids can never collide.
"""

from __future__ import annotations

import math
from pathlib import PurePath
from typing import Any

from chronofleet.shared.graph import Graph, GraphError
from chronofleet.shared.mapformats import MapFormatError, YamlDocument, load_yaml


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _choose_level(doc: YamlDocument, levels: dict, level: str | None) -> Any:
    """Return the key of the level to read; one level per graph keeps planning 2-D."""
    available = ", ".join(repr(str(key)) for key in levels)
    if level is None:
        if len(levels) != 1:
            raise doc.error(
                ("levels",),
                f"the nav graph has {len(levels)} levels ({available}); choose one with level=",
            )
        return next(iter(levels))
    for key in levels:
        if str(key) == str(level):
            return key
    raise doc.error(("levels",), f"no level {str(level)!r}; available levels: {available}")


def vertex_ids(names: list[str]) -> list[str]:
    """Node ids for vertices with these names, by the rule in the module docstring."""
    counts: dict[str, int] = {}
    for name in names:
        if name:
            counts[name] = counts.get(name, 0) + 1
    ids = []
    for index, name in enumerate(names):
        usable = (
            bool(name)
            and counts[name] == 1
            and "->" not in name
            and not (name.isdigit() and name != str(index))
        )
        ids.append(name if usable else str(index))
    return ids


def parse_rmf(text: str, source: str, level: str | None = None) -> Graph:
    """Parse one level of an Open-RMF nav graph into a graph with Euclidean lane lengths.

    ``level=None`` means the file's only level; a file with several levels must be given one,
    and the error lists them.  A lane whose reverse lane is also listed becomes one two-way edge
    pair (``Edge.two_way`` true in both directions); a lane listed only one way stays one-way.
    A lane listed twice in the same direction is counted once.
    """
    doc = load_yaml(text, source)
    data = doc.data
    if not isinstance(data, dict) or not isinstance(data.get("levels"), dict) or not data["levels"]:
        raise MapFormatError(
            source, "not an Open-RMF nav graph: expected a non-empty 'levels' mapping", doc.line(())
        )
    levels = data["levels"]
    key = _choose_level(doc, levels, level)
    base = ("levels", str(key))
    body = levels[key]
    if not isinstance(body, dict):
        raise doc.error(base, "a level must be a mapping with 'vertices' and 'lanes'")
    vertices = body.get("vertices")
    lanes = body.get("lanes", [])
    if lanes is None:
        lanes = []
    if not isinstance(vertices, list) or not vertices:
        raise doc.error(base + ("vertices",), "expected a non-empty list of [x, y, {name: ...}]")
    if not isinstance(lanes, list):
        raise doc.error(base + ("lanes",), "expected a list of [from, to, {attributes}]")

    coords: list[tuple[float, float]] = []
    names: list[str] = []
    for index, vertex in enumerate(vertices):
        where = base + ("vertices", index)
        if not isinstance(vertex, list) or len(vertex) not in (2, 3):
            raise doc.error(where, f"expected [x, y, {{name: ...}}], got {vertex!r}")
        x, y = vertex[0], vertex[1]
        if not (_is_number(x) and _is_number(y)):
            raise doc.error(where, f"x and y must be finite numbers, got {x!r}, {y!r}")
        attrs = vertex[2] if len(vertex) == 3 else {}
        if attrs is None:
            attrs = {}
        if not isinstance(attrs, dict):
            raise doc.error(where, f"the third item must be a mapping of attributes, got {attrs!r}")
        name = attrs.get("name", "")
        if name is None:
            name = ""
        if isinstance(name, bool) or not isinstance(name, (str, int)):
            raise doc.error(where + (2, "name"), f"a vertex name must be a string, got {name!r}")
        coords.append((float(x), float(y)))
        names.append(str(name))

    ids = vertex_ids(names)
    graph = Graph(name=str(data.get("building_name") or PurePath(source).stem))
    for node_id, (x, y) in zip(ids, coords):
        graph.add_node(node_id, x, y)

    directed: dict[tuple[int, int], int] = {}  # lane -> index of its first listing
    for index, lane in enumerate(lanes):
        where = base + ("lanes", index)
        if not isinstance(lane, list) or len(lane) not in (2, 3):
            raise doc.error(where, f"expected [from, to, {{attributes}}], got {lane!r}")
        ends = lane[0], lane[1]
        for end in ends:
            if isinstance(end, bool) or not isinstance(end, int) or not 0 <= end < len(ids):
                raise doc.error(
                    where,
                    f"unknown vertex {end!r}: lanes refer to vertices by index 0..{len(ids) - 1}",
                )
        if ends[0] == ends[1]:
            raise doc.error(where, f"lane from vertex {ends[0]} to itself")
        if len(lane) == 3 and lane[2] is not None and not isinstance(lane[2], dict):
            raise doc.error(where, f"the third item must be a mapping of attributes, got {lane[2]!r}")
        directed.setdefault(ends, index)

    for (u, v), index in directed.items():
        reverse = (v, u) in directed
        if reverse and directed[(v, u)] < index:
            continue  # already added as the two-way pair of the earlier listing
        try:
            graph.add_edge(ids[u], ids[v], two_way=reverse)
        except GraphError as exc:
            raise doc.error(base + ("lanes", index), str(exc)) from None
    return graph
