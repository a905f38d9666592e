"""League of Robot Runners (LoRR) problem files: a ``.json`` problem, its map, agents and tasks.

LoRR is the lifelong multi-robot competition (MAPF-Competition/Start-Kit): thousands of robots
on warehouse grids, each finishing a task (a sequence of errands) and getting the next.  Reading
its start-kit instances lets chronofleet's lifelong benchmark run on the same problems as the
competition's entrants.

A problem is four files.  The ``.json`` names the other three by paths relative to itself::

    {"mapFile": "maps/warehouse_small.map", "agentFile": "agents/warehouse_small_200.agents",
     "teamSize": 200, "taskFile": "tasks/warehouse_small.tasks", "numTasksReveal": 1,
     "delayConfig": {"seed": 0, "minDelay": 1, "maxDelay": 5, "eventModel": "bernoulli",
                     "pDelay": 0.02, "durationModel": "gaussian",
                     "gaussMeanRatio": 0.5, "gaussStdRatio": 0.35}}

* the map is a MovingAI-style grid (same four header lines) whose cells are ``@`` and ``T``
  blocked, ``.``, ``E`` (emitter) and ``S`` (service point) free;
* ``.agents``: optional ``#`` comment lines, the number of agents n, then n start locations;
* ``.tasks``: optional ``#`` comment lines, the number of tasks m, then m lines of
  comma-separated locations, the task's errands in the order they must be visited;
* a location is one integer, ``row * width + column``; here it becomes node ``"column,row"``.

``teamSize`` robots start on the first ``teamSize`` agent locations.  LoRR keeps
``numTasksReveal * teamSize`` unfinished tasks revealed, revealing the next task of the file
(cycling back to the first after the last) whenever one is finished.  ``delayConfig`` is its
model of execution delays: each step, robots that are not delayed are picked (independently
with probability ``pDelay``, or a Poisson number with mean ``teamSize * pDelay``) and held for
a duration drawn between ``minDelay`` and ``maxDelay``.

The parsers are pure (text in); :func:`build_lorr_instance` checks the parts against each
other.  Every problem raises :class:`~chronofleet.shared.mapformats.MapFormatError` naming the file and
line, because a person who edits one of four files by hand needs to know which.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import PurePath
from typing import Any

from chronofleet.shared.graph import Graph, grid_from_passable, grid_node_id
from chronofleet.shared.mapformats import MapFormatError
from chronofleet.shared.mapformats.movingai import parse_movingai_passable

PASSABLE = frozenset(".ES")
BLOCKED = frozenset("@T")

REQUIRED_KEYS = ("mapFile", "agentFile", "teamSize", "taskFile", "delayConfig")
OPTIONAL_KEYS = ("numTasksReveal", "version", "agentCounter", "agentSize")
"""``version`` and ``agentCounter`` (LoRR's execution ticks per action) are read and kept for
reference; ``agentSize`` must be 1 (a robot fills one cell, as chronofleet models it)."""
DELAY_KEYS = ("seed", "minDelay", "maxDelay", "eventModel", "pDelay", "durationModel",
              "gaussMeanRatio", "gaussStdRatio")
IGNORED_DELAY_KEYS = ("poissonLambda",)
"""Written by older start-kit files; LoRR itself no longer reads it (the rate is teamSize*pDelay)."""
EVENT_MODELS = ("bernoulli", "poisson")
DURATION_MODELS = ("uniform", "gaussian")


@dataclass(frozen=True)
class DelayConfig:
    """LoRR's execution-delay model (``delayConfig``), with its field names in Python spelling."""

    seed: int
    min_delay: int
    max_delay: int
    event_model: str
    p_delay: float
    duration_model: str
    gauss_mean_ratio: float
    gauss_std_ratio: float


@dataclass(frozen=True)
class LorrProblem:
    """The ``.json`` of a LoRR problem: which files, how many robots, how tasks are revealed."""

    map_file: str
    agent_file: str
    task_file: str
    team_size: int
    num_tasks_reveal: float
    delay: DelayConfig
    agent_counter: int | None = None
    version: str | None = None

    def tasks_revealed(self, robots: int) -> int:
        """How many unfinished tasks LoRR keeps revealed for ``robots`` robots: it reveals while
        fewer than ``numTasksReveal * robots`` are open, so a fraction rounds up."""
        return math.ceil(self.num_tasks_reveal * robots - 1e-9)


@dataclass(frozen=True)
class LorrLocation:
    """One location of an agents or tasks file, with the line it is on (for later checks)."""

    location: int
    line: int


@dataclass(frozen=True)
class LorrTask:
    """One line of a tasks file: its errands' locations in order."""

    errands: tuple[int, ...]
    line: int


@dataclass(frozen=True)
class LorrInstance:
    """A LoRR problem with its parts read and checked: the graph, the robots' starts (the first
    ``teamSize`` agents) and every task's errands, all as node ids ``"x,y"``."""

    name: str
    problem: LorrProblem
    graph: Graph
    width: int
    height: int
    starts: list[str]
    tasks: list[tuple[str, ...]]


def location_node(location: int, width: int) -> str:
    """The node id of a linearised location ``row * width + column``."""
    return grid_node_id(location % width, location // width)


# -- the .json -----------------------------------------------------------------------------------

def _positive_int(value: Any, key: str, source: str, allow_zero: bool = False) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < (0 if allow_zero else 1):
        kind = "a non-negative" if allow_zero else "a positive"
        raise MapFormatError(source, f"{key}: expected {kind} integer, got {value!r}")
    return value


def _number(value: Any, key: str, source: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise MapFormatError(source, f"{key}: expected a number, got {value!r}")
    return float(value)


def _check_keys(data: dict, known: tuple[str, ...], required: tuple[str, ...], where: str,
                source: str) -> None:
    missing = [key for key in required if key not in data]
    if missing:
        raise MapFormatError(source, f"{where}missing key {missing[0]!r} "
                                     f"(required: {', '.join(required)})")
    unknown = sorted(str(key) for key in data if key not in known)
    if unknown:
        raise MapFormatError(source, f"{where}unknown key {unknown[0]!r} "
                                     f"(known: {', '.join(known)})")


def parse_delay_config(data: Any, source: str) -> DelayConfig:
    """Read a ``delayConfig`` mapping; every field LoRR requires must be there and sensible."""
    if not isinstance(data, dict):
        raise MapFormatError(source, f"delayConfig: expected a mapping, got {data!r}")
    _check_keys(data, DELAY_KEYS + IGNORED_DELAY_KEYS, DELAY_KEYS, "delayConfig: ", source)
    seed = _positive_int(data["seed"], "delayConfig.seed", source, allow_zero=True)
    low = _positive_int(data["minDelay"], "delayConfig.minDelay", source)
    high = _positive_int(data["maxDelay"], "delayConfig.maxDelay", source)
    if high < low:
        raise MapFormatError(source, f"delayConfig: maxDelay {high} is below minDelay {low}")
    event, duration = data["eventModel"], data["durationModel"]
    if event not in EVENT_MODELS:
        raise MapFormatError(source, f"delayConfig.eventModel: expected one of "
                                     f"{', '.join(EVENT_MODELS)}, got {event!r}")
    if duration not in DURATION_MODELS:
        raise MapFormatError(source, f"delayConfig.durationModel: expected one of "
                                     f"{', '.join(DURATION_MODELS)}, got {duration!r}")
    p = _number(data["pDelay"], "delayConfig.pDelay", source)
    if not 0.0 <= p <= 1.0:
        raise MapFormatError(source, f"delayConfig.pDelay: must be between 0 and 1, got {p}")
    mean = _number(data["gaussMeanRatio"], "delayConfig.gaussMeanRatio", source)
    std = _number(data["gaussStdRatio"], "delayConfig.gaussStdRatio", source)
    if not 0.0 <= mean <= 1.0 or std < 0.0:
        raise MapFormatError(source, f"delayConfig: gaussMeanRatio must be between 0 and 1 and "
                                     f"gaussStdRatio not negative, got {mean} and {std}")
    return DelayConfig(seed, low, high, event, p, duration, mean, std)


def parse_lorr_problem(text: str, source: str) -> LorrProblem:
    """Parse the ``.json`` of a LoRR problem (the other files are read by the caller)."""
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise MapFormatError(source, f"JSON syntax error: {exc.msg} (column {exc.colno})",
                             exc.lineno) from None
    if not isinstance(data, dict):
        raise MapFormatError(source, "expected a JSON object with " + ", ".join(REQUIRED_KEYS))
    _check_keys(data, REQUIRED_KEYS + OPTIONAL_KEYS, REQUIRED_KEYS, "", source)
    files = {}
    for key in ("mapFile", "agentFile", "taskFile"):
        if not isinstance(data[key], str) or not data[key].strip():
            raise MapFormatError(source, f"{key}: expected a file path, got {data[key]!r}")
        files[key] = data[key]
    team = _positive_int(data["teamSize"], "teamSize", source)
    reveal = _number(data.get("numTasksReveal", 1), "numTasksReveal", source)
    if reveal <= 0:
        raise MapFormatError(source, f"numTasksReveal: must be positive, got {reveal}")
    counter = data.get("agentCounter")
    if counter is not None:
        counter = _positive_int(counter, "agentCounter", source)
    size = data.get("agentSize", 1.0)
    if _number(size, "agentSize", source) != 1.0:
        raise MapFormatError(source, f"agentSize: only 1 (a robot fills one cell) is supported, got {size!r}")
    version = data.get("version")
    if version is not None and not isinstance(version, str):
        raise MapFormatError(source, f"version: expected a string, got {version!r}")
    return LorrProblem(files["mapFile"], files["agentFile"], files["taskFile"], team, reveal,
                       parse_delay_config(data["delayConfig"], source), counter, version)


# -- map, agents, tasks --------------------------------------------------------------------------

def parse_lorr_grid(text: str, source: str) -> list[list[bool]]:
    """A LoRR map as rows of passable flags (``rows[y][x]``): MovingAI's header, LoRR's cells."""
    return parse_movingai_passable(text, source, passable=PASSABLE, blocked=BLOCKED)


def parse_lorr_map(text: str, source: str) -> Graph:
    """A LoRR map as a four-connected grid graph named after the source's stem."""
    return grid_from_passable(parse_lorr_grid(text, source), name=PurePath(source).stem)


def _counted_lines(text: str, source: str, what: str) -> list[tuple[int, str]]:
    """The data lines of an agents or tasks file, after its comments and its count line, checked
    against that count; each as (line number, text)."""
    lines = [(number, raw.strip()) for number, raw in enumerate(text.splitlines(), start=1)]
    lines = [(number, raw) for number, raw in lines if raw and not raw.startswith("#")]
    if not lines:
        raise MapFormatError(source, f"empty: expected the number of {what}, then one a line")
    count_line, count_text = lines[0]
    if not count_text.isdigit() or int(count_text) < 1:
        raise MapFormatError(source, f"expected the number of {what} (a positive integer), "
                                     f"got {count_text!r}", count_line)
    count, body = int(count_text), lines[1:]
    if len(body) != count:
        raise MapFormatError(source, f"the file says {count} {what} but lists {len(body)}",
                             count_line)
    return body


def _location(text: str, source: str, line: int) -> int:
    text = text.strip()
    if not text.isdigit():
        raise MapFormatError(source, f"expected a location (a non-negative integer), got {text!r}",
                             line)
    return int(text)


def parse_lorr_agents(text: str, source: str) -> list[LorrLocation]:
    """Parse a ``.agents`` file: the agents' start locations, in order."""
    return [LorrLocation(_location(raw, source, line), line)
            for line, raw in _counted_lines(text, source, "agents")]


def parse_lorr_tasks(text: str, source: str) -> list[LorrTask]:
    """Parse a ``.tasks`` file: each task's errand locations, in order."""
    return [LorrTask(tuple(_location(part, source, line) for part in raw.split(",")), line)
            for line, raw in _counted_lines(text, source, "tasks")]


def _check_location(location: LorrLocation, rows: list[list[bool]], source: str, role: str) -> str:
    width, height = len(rows[0]), len(rows)
    if location.location >= width * height:
        raise MapFormatError(source, f"{role} location {location.location} is off the "
                                     f"{width}x{height} map (locations go up to {width * height - 1})",
                             location.line)
    x, y = location.location % width, location.location // width
    if not rows[y][x]:
        raise MapFormatError(source, f"{role} location {location.location} (cell {x},{y}) is an "
                                     f"obstacle", location.line)
    return grid_node_id(x, y)


def build_lorr_instance(problem: LorrProblem, map_text: str, agents_text: str, tasks_text: str,
                        *, name: str, map_source: str, agents_source: str, tasks_source: str) -> LorrInstance:
    """Parse a problem's three files and check them against each other and against ``problem``.

    The agents file must have at least ``teamSize`` agents (LoRR uses the first ``teamSize``),
    with distinct starts; every start and errand must be a free cell of the map.
    """
    rows = parse_lorr_grid(map_text, map_source)
    agents = parse_lorr_agents(agents_text, agents_source)
    if problem.team_size > len(agents):
        raise MapFormatError(agents_source, f"teamSize is {problem.team_size} but the file lists "
                                            f"only {len(agents)} agents")
    starts: list[str] = []
    first_line: dict[str, int] = {}
    for agent in agents[:problem.team_size]:
        node = _check_location(agent, rows, agents_source, "start")
        if node in first_line:
            raise MapFormatError(agents_source, f"start location {agent.location} is also the "
                                                f"start on line {first_line[node]}", agent.line)
        first_line[node] = agent.line
        starts.append(node)
    tasks = [tuple(_check_location(LorrLocation(loc, task.line), rows, tasks_source, "errand")
                   for loc in task.errands)
             for task in parse_lorr_tasks(tasks_text, tasks_source)]
    graph = grid_from_passable(rows, name=PurePath(map_source).stem)
    return LorrInstance(name, problem, graph, len(rows[0]), len(rows), starts, tasks)
