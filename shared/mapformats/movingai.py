"""MovingAI MAPF benchmark files: ``.map`` grids and ``.scen`` scenarios.

The benchmark (Stern et al., SoCS 2019) is the common yardstick for multi-agent path finding, so
reading its files lets chronofleet run on the same instances as published solvers.

``.map``::

    type octile
    height H
    width W
    map
    <H rows of W characters>

``.``, ``G`` and ``S`` are passable; ``@``, ``T``, ``O`` and ``W`` are blocked.  ``E`` is passable
too: it is the League of Robot Runners' emitter cell, the one letter its maps (same header, no
other new letters) add, so their ``.map`` files load as maps like any other.  Cell (x, y) is
column x of row y, origin top-left, and becomes node ``"x,y"``.

``.scen``: a ``version 1`` line, then one agent a row with nine tab-separated fields: bucket,
map file, map width, map height, start x, start y, goal x, goal y, optimal length.  An instance
with k agents is the first k rows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import PurePath

from chronofleet.shared.graph import Graph, grid_from_passable, grid_node_id
from chronofleet.shared.mapformats import MapFormatError

PASSABLE = frozenset(".GSE")
BLOCKED = frozenset("@TOW")


def _header_value(lines: list[str], index: int, keyword: str, source: str) -> int:
    """Read header line ``index`` (0-based) as ``"<keyword> N"`` with N a positive integer."""
    if index >= len(lines):
        raise MapFormatError(source, f"file ends before the '{keyword} N' header line", index + 1)
    parts = lines[index].split()
    if len(parts) != 2 or parts[0] != keyword or not parts[1].isdigit() or int(parts[1]) <= 0:
        raise MapFormatError(
            source, f"expected '{keyword} N' with N a positive integer, got {lines[index]!r}", index + 1
        )
    return int(parts[1])


def _cell_list(cells: frozenset[str]) -> str:
    return " ".join(sorted(cells))


def parse_movingai_passable(text: str, source: str, *, passable: frozenset[str] = PASSABLE,
                            blocked: frozenset[str] = BLOCKED) -> list[list[bool]]:
    """Parse a MovingAI ``.map`` into rows of passable flags (``rows[y][x]``).

    Kept separate from :func:`parse_movingai_map` so callers that want the raw grid (pictures,
    generators) need not rebuild it from the graph.  ``passable`` and ``blocked`` are the cell
    characters of the dialect: the League of Robot Runners writes the same header but its own
    cell letters (:mod:`chronofleet.shared.mapformats.lorr`).
    """
    lines = text.splitlines()
    if not lines or lines[0].split() != ["type", "octile"]:
        got = lines[0] if lines else ""
        raise MapFormatError(source, f"expected 'type octile', got {got!r}", 1)
    height = _header_value(lines, 1, "height", source)
    width = _header_value(lines, 2, "width", source)
    if len(lines) < 4 or lines[3].strip() != "map":
        got = lines[3] if len(lines) >= 4 else ""
        raise MapFormatError(source, f"expected 'map', got {got!r}", 4)

    body = lines[4:]
    while body and not body[-1].strip():  # trailing blank lines are harmless
        body.pop()
    if len(body) < height:
        raise MapFormatError(
            source, f"expected {height} map rows (height {height}), found only {len(body)}",
            5 + len(body),
        )
    if len(body) > height:
        raise MapFormatError(
            source, f"more rows than the declared height {height}", 4 + height + 1
        )

    rows: list[list[bool]] = []
    for y, raw in enumerate(body):
        line_no = 5 + y
        row = raw.rstrip()
        if len(row) != width:
            raise MapFormatError(
                source, f"row {y} has {len(row)} cells, expected width {width}", line_no
            )
        flags: list[bool] = []
        for x, cell in enumerate(row):
            if cell in passable:
                flags.append(True)
            elif cell in blocked:
                flags.append(False)
            else:
                raise MapFormatError(
                    source,
                    f"column {x + 1} (cell {x},{y}): unknown cell character {cell!r} "
                    f"(passable: {_cell_list(passable)}; blocked: {_cell_list(blocked)})",
                    line_no,
                )
        rows.append(flags)
    return rows


def parse_movingai_map(text: str, source: str, *, eight_connected: bool = False) -> Graph:
    """Parse a MovingAI ``.map`` into a grid graph named after the source's stem.

    Four-connected by default because MAPF on these maps (and the paper's robots) moves only
    along rows and columns; ``eight_connected`` adds diagonal lanes of length sqrt(2) without
    corner cutting, matching the benchmark's octile single-agent distances.
    """
    passable = parse_movingai_passable(text, source)
    return grid_from_passable(passable, name=PurePath(source).stem, eight_connected=eight_connected)


@dataclass(frozen=True)
class ScenAgent:
    """One row of a ``.scen`` file: an agent's start and goal cells as node ids ``"x,y"``.

    ``optimal_length`` is the benchmark's single-agent octile distance, kept for reference only
    (4-connected planning needs its own distances).  ``line`` is where the row is in the file,
    so later checks can point at it.
    """

    start: str
    goal: str
    bucket: int
    optimal_length: float
    map_name: str
    map_width: int
    map_height: int
    line: int


SCEN_FIELDS = (
    "bucket", "map", "width", "height", "start_x", "start_y", "goal_x", "goal_y", "optimal_length",
)


def _scen_int(value: str, field: str, source: str, line: int) -> int:
    try:
        number = int(value)
    except ValueError:
        raise MapFormatError(source, f"{field}: expected an integer, got {value!r}", line) from None
    if number < 0:
        raise MapFormatError(source, f"{field}: must not be negative, got {number}", line)
    return number


def parse_scen(text: str, source: str, agents: int | None = None) -> list[ScenAgent]:
    """Parse a MovingAI ``.scen`` file and return its first ``agents`` rows (all if None).

    The whole file is validated even when fewer agents are asked for, so a damaged file is
    noticed the first time it is used rather than when someone raises the agent count.
    """
    if agents is not None and (isinstance(agents, bool) or not isinstance(agents, int) or agents < 1):
        raise MapFormatError(source, f"the number of agents to read must be at least 1, got {agents!r}")
    lines = text.splitlines()
    first = lines[0].split() if lines else []
    if len(first) != 2 or first[0] != "version" or first[1] not in ("1", "1.0"):
        got = lines[0] if lines else ""
        raise MapFormatError(source, f"expected 'version 1', got {got!r}", 1)

    rows: list[ScenAgent] = []
    for index, raw in enumerate(lines[1:], start=2):
        if not raw.strip():
            continue
        fields = raw.rstrip("\r\n").split("\t")
        if len(fields) != len(SCEN_FIELDS):
            fields = raw.split()  # some hand-made files use spaces
        if len(fields) != len(SCEN_FIELDS):
            raise MapFormatError(
                source,
                f"expected {len(SCEN_FIELDS)} tab-separated fields ({', '.join(SCEN_FIELDS)}), "
                f"got {len(fields)}",
                index,
            )
        bucket = _scen_int(fields[0], "bucket", source, index)
        map_name = fields[1].strip()
        width = _scen_int(fields[2], "width", source, index)
        height = _scen_int(fields[3], "height", source, index)
        sx, sy, gx, gy = (
            _scen_int(fields[i], SCEN_FIELDS[i], source, index) for i in range(4, 8)
        )
        try:
            optimal = float(fields[8])
        except ValueError:
            raise MapFormatError(
                source, f"optimal_length: expected a number, got {fields[8]!r}", index
            ) from None
        if not math.isfinite(optimal) or optimal < 0:
            raise MapFormatError(
                source, f"optimal_length: must be a finite non-negative number, got {fields[8]!r}",
                index,
            )
        for name, x, y in (("start", sx, sy), ("goal", gx, gy)):
            if x >= width or y >= height:
                raise MapFormatError(
                    source, f"{name} ({x}, {y}) lies outside the {width}x{height} map", index
                )
        rows.append(
            ScenAgent(grid_node_id(sx, sy), grid_node_id(gx, gy), bucket, optimal,
                      map_name, width, height, index)
        )

    if agents is None:
        return rows
    if agents > len(rows):
        raise MapFormatError(
            source, f"asked for {agents} agents but the scenario has only {len(rows)} rows"
        )
    return rows[:agents]


def check_scen_on_graph(agents: list[ScenAgent], graph: Graph, source: str) -> None:
    """Raise :class:`MapFormatError` unless every start and goal is a distinct node of ``graph``.

    A scenario is only meaningful on the map it was made for: a start on a blocked cell means
    the wrong map (or a wrong map size), and two robots cannot share a start or a goal.
    """
    if graph.grid is not None:
        for agent in agents:
            if (agent.map_width, agent.map_height) != (graph.grid.width, graph.grid.height):
                raise MapFormatError(
                    source,
                    f"scenario is for a {agent.map_width}x{agent.map_height} map "
                    f"({agent.map_name}), but {graph.name} is "
                    f"{graph.grid.width}x{graph.grid.height}",
                    agent.line,
                )
    starts: dict[str, int] = {}
    goals: dict[str, int] = {}
    for agent in agents:
        for role, node, seen in (("start", agent.start, starts), ("goal", agent.goal, goals)):
            if node not in graph:
                raise MapFormatError(
                    source, f"{role} {graph.why_not_a_node(node)}", agent.line
                )
            if node in seen:
                raise MapFormatError(
                    source, f"{role} {node} is also the {role} of the agent on line {seen[node]}",
                    agent.line,
                )
            seen[node] = agent.line
