"""The map as the paper keeps it: a directed, weighted graph in a multi-layer dictionary.

``graph[u][v]`` is the :class:`Edge` from node ``u`` to node ``v``: its distance, the heading a
robot must have to enter it, the heading it has when it leaves it, and whether the lane is
two-way.  This dictionary is the readable model that loaders build, the audit checks against and
people inspect.  Planners do not search it directly: :meth:`Graph.compile` turns it once into the
integer-indexed :class:`~chronofleet.shared.compiled.CompiledGraph` that hot loops use.

Conventions
-----------
* Node ids are strings.  Grid maps use ``"x,y"`` (x the column, y the row, origin top-left).
* Angles are degrees in [0, 360), measured as ``atan2(y_v - y_u, x_v - x_u)`` in the map's own
  coordinates.  Turn penalties depend only on the *difference* of two angles and are symmetric
  left/right, so whether y points up or down does not matter.
* Traversal time is ``tau(e) = ceil(distance)`` steps, at least 1: one step is the time a robot
  needs for one unit of distance.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Iterator

if TYPE_CHECKING:
    from chronofleet.shared.compiled import CompiledGraph

ANGLE_DIGITS = 6
"""Angles are rounded to this many decimals so that float noise does not create new headings."""


def normalize_angle(degrees: float) -> float:
    """Return ``degrees`` folded into [0, 360) and rounded to :data:`ANGLE_DIGITS`."""
    folded = round(degrees % 360.0, ANGLE_DIGITS)
    return 0.0 if folded >= 360.0 else folded


def heading_between(x0: float, y0: float, x1: float, y1: float) -> float:
    """Direction of travel from (x0, y0) to (x1, y1), in degrees."""
    return normalize_angle(math.degrees(math.atan2(y1 - y0, x1 - x0)))


class GraphError(ValueError):
    """A graph that cannot be built as asked (unknown node, bad weight, duplicate id...)."""


@dataclass(frozen=True)
class Node:
    """A waypoint: a place a robot can stop on, with planar coordinates."""

    id: str
    x: float
    y: float


@dataclass(frozen=True)
class Edge:
    """A directed lane from ``source`` to ``target``.

    ``entry_angle`` is the heading a robot has as it sets off along the lane and ``exit_angle``
    the heading it has as it arrives; for a straight lane both equal the direction from source to
    target.  ``two_way`` records whether the reverse lane exists too (the paper's "direction").
    """

    source: str
    target: str
    distance: float
    entry_angle: float
    exit_angle: float
    two_way: bool

    @property
    def steps(self) -> int:
        """tau(e) = ceil(w(e)): how many time steps the traversal takes (at least one)."""
        return max(1, math.ceil(round(self.distance, 9)))

    @property
    def name(self) -> str:
        """The edge as it appears in a path while a robot is on it: ``"u->v"``."""
        return f"{self.source}->{self.target}"


@dataclass
class Graph:
    """A directed weighted graph kept as ``graph[u][v] -> Edge``.

    ``grid`` is set for maps that came from a grid (MovingAI, YAML ASCII rows): it records the
    width, height and blocked cells so that pictures can draw walls.  Planners never look at it.
    """

    name: str = "graph"
    nodes: dict[str, Node] = field(default_factory=dict)
    adjacency: dict[str, dict[str, Edge]] = field(default_factory=dict)
    grid: "GridShape | None" = None
    _compiled: CompiledGraph | None = field(default=None, repr=False, compare=False)

    # -- building -------------------------------------------------------------------------
    def add_node(self, node_id: str, x: float, y: float) -> Node:
        """Add a node; its id must be new."""
        node_id = str(node_id)
        if node_id in self.nodes:
            raise GraphError(f"duplicate node id {node_id!r}")
        if "->" in node_id:
            raise GraphError(f"node id {node_id!r} must not contain '->' (that marks an edge in a path)")
        node = Node(node_id, float(x), float(y))
        self.nodes[node_id] = node
        self.adjacency[node_id] = {}
        self._compiled = None
        return node

    def add_edge(
        self,
        source: str,
        target: str,
        distance: float | None = None,
        entry_angle: float | None = None,
        exit_angle: float | None = None,
        two_way: bool = True,
    ) -> Edge:
        """Add the lane ``source -> target`` (and, if ``two_way``, its reverse).

        Missing values are derived from the node coordinates: the Euclidean distance and the
        straight-line heading.  The reverse of a two-way lane enters with the opposite of the
        forward exit angle and leaves with the opposite of the forward entry angle.
        """
        source, target = str(source), str(target)
        for end in (source, target):
            if end not in self.nodes:
                raise GraphError(f"edge {source}->{target}: unknown node {end!r}")
        if source == target:
            raise GraphError(f"edge {source}->{target}: a self-loop is not a lane (waiting is built in)")
        a, b = self.nodes[source], self.nodes[target]
        straight = heading_between(a.x, a.y, b.x, b.y)
        if distance is None:
            distance = math.hypot(b.x - a.x, b.y - a.y)
        distance = float(distance)
        if not math.isfinite(distance) or distance <= 0:
            raise GraphError(f"edge {source}->{target}: distance must be a positive number, got {distance}")
        entry = normalize_angle(straight if entry_angle is None else float(entry_angle))
        exit_ = normalize_angle(straight if exit_angle is None else float(exit_angle))
        edge = Edge(source, target, distance, entry, exit_, two_way)
        self.adjacency[source][target] = edge
        if two_way:
            back = Edge(target, source, distance, normalize_angle(exit_ + 180.0),
                        normalize_angle(entry + 180.0), True)
            self.adjacency[target][source] = back
        self._compiled = None
        return edge

    # -- reading --------------------------------------------------------------------------
    def __getitem__(self, node_id: str) -> dict[str, Edge]:
        return self.adjacency[node_id]

    def __contains__(self, node_id: object) -> bool:
        return node_id in self.nodes

    def __len__(self) -> int:
        return len(self.nodes)

    def has_edge(self, source: str, target: str) -> bool:
        return target in self.adjacency.get(source, {})

    def edge(self, source: str, target: str) -> Edge:
        try:
            return self.adjacency[source][target]
        except KeyError:
            raise GraphError(f"no edge {source}->{target}") from None

    def edges(self) -> Iterator[Edge]:
        for targets in self.adjacency.values():
            yield from targets.values()

    def edge_count(self) -> int:
        return sum(len(t) for t in self.adjacency.values())

    def why_not_a_node(self, node_id: object) -> str:
        """Why ``node_id`` is not a node, for a message: ``'3,4' is a wall of map 'm'``.

        On a grid map a goal on a wall and a goal off the map are different mistakes (a blocked
        cell of the right map, or a cell of another, bigger map, or x and y swapped); saying
        which one it is saves a person from checking the map by hand.
        """
        name = f"map {self.name!r}"
        if self.grid is not None and isinstance(node_id, str):
            found = re.fullmatch(r"\s*(-?\d+)\s*,\s*(-?\d+)\s*", node_id)
            if found is None:
                return f"{node_id!r} is not a node of {name} (grid cells are named 'x,y')"
            x, y = int(found.group(1)), int(found.group(2))
            width, height = self.grid.width, self.grid.height
            if not (0 <= x < width and 0 <= y < height):
                return (f"{node_id!r} is off {name}, which is {width} x {height} cells "
                        f"(x from 0 to {width - 1}, y from 0 to {height - 1})")
            if (x, y) in self.grid.blocked:
                return f"{node_id!r} is a wall (a blocked cell) of {name}"
        return f"{node_id!r} is not a node of {name}"

    def compile(self) -> CompiledGraph:
        """The integer-indexed form for planners; built once and cached until the graph changes."""
        if self._compiled is None:
            from chronofleet.shared.compiled import CompiledGraph

            self._compiled = CompiledGraph.from_graph(self)
        return self._compiled


@dataclass(frozen=True)
class GridShape:
    """Width, height and blocked cells of a grid map, kept for drawing."""

    width: int
    height: int
    blocked: frozenset[tuple[int, int]]


def grid_node_id(x: int, y: int) -> str:
    """The node id of grid cell (x, y): ``"x,y"``."""
    return f"{x},{y}"


def grid_from_passable(
    passable: list[list[bool]], name: str = "grid", eight_connected: bool = False
) -> Graph:
    """Build a grid graph from rows of passable flags (``passable[y][x]``).

    Four-connected by default: unit-distance two-way lanes between side neighbours.  With
    ``eight_connected`` diagonal lanes of length sqrt(2) are added too, but only where both side
    cells are free (no corner cutting), as in the MovingAI benchmark's octile maps.
    """
    height = len(passable)
    width = max((len(row) for row in passable), default=0)

    def free(x: int, y: int) -> bool:
        return 0 <= y < height and 0 <= x < len(passable[y]) and passable[y][x]

    graph = Graph(name=name)
    blocked = set()
    for y in range(height):
        for x in range(width):
            if free(x, y):
                graph.add_node(grid_node_id(x, y), x, y)
            else:
                blocked.add((x, y))
    graph.grid = GridShape(width, height, frozenset(blocked))
    for y in range(height):
        for x in range(width):
            if not free(x, y):
                continue
            here = grid_node_id(x, y)
            if free(x + 1, y):
                graph.add_edge(here, grid_node_id(x + 1, y), 1.0)
            if free(x, y + 1):
                graph.add_edge(here, grid_node_id(x, y + 1), 1.0)
            if eight_connected:
                for dx in (1, -1):
                    if free(x + dx, y + 1) and free(x + dx, y) and free(x, y + 1):
                        graph.add_edge(here, grid_node_id(x + dx, y + 1), math.sqrt(2.0))
    return graph
