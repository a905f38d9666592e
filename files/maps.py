"""Reading map, scenario and task files from disk: the thin I/O layer over chronofleet.shared.mapformats.

The parsers in :mod:`chronofleet.shared.mapformats` are pure (text in, graph out); this module is the only
place that opens the files, so the planning core stays testable without a file system.  Every
error is a :class:`~chronofleet.shared.mapformats.MapFormatError` naming the file: a malformed one, and also
one that cannot be read at all (missing, a folder, not readable), so that a command reports it in
one line like any other bad input.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from chronofleet.shared.graph import Graph
from chronofleet.shared.mapformats import (
    DelayConfig,
    LorrInstance,
    MapFormatError,
    ScenAgent,
    YamlDocument,
    build_lorr_instance,
    format_path,
    load_yaml,
    parse_lorr_problem,
    parse_map,
    parse_scen,
)

TASK_KEYS = ("id", "start", "goal")


def _read_text(path: Path) -> str:
    """The file's text; a binary or unreadable file is reported as a format error, not a traceback."""
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise MapFormatError(path.name, f"not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except FileNotFoundError:
        raise MapFormatError(str(path), "no such file") from None
    except IsADirectoryError:
        raise MapFormatError(str(path), "is a folder; give the map (or scenario, or tasks) file in it") from None
    except OSError as exc:
        raise MapFormatError(str(path), f"cannot read it ({exc.strerror or exc})") from None


def load_map(
    path: str | os.PathLike[str], *, eight_connected: bool = False, level: str | None = None
) -> Graph:
    """Load a map file of any supported format; the graph is named after the file's stem.

    Naming by stem ("warehouse-small") rather than by the name inside the file keeps result
    tables and plan files consistent with what the user typed on the command line.
    """
    path = Path(path)
    graph = parse_map(_read_text(path), path.name, eight_connected=eight_connected, level=level)
    graph.name = path.stem
    return graph


def load_scen(path: str | os.PathLike[str], agents: int | None = None) -> list[ScenAgent]:
    """Load the first ``agents`` rows (all if None) of a MovingAI ``.scen`` file.

    Check them against the map with :func:`chronofleet.shared.mapformats.check_scen_on_graph`.
    """
    path = Path(path)
    return parse_scen(_read_text(path), path.name, agents)


@dataclass(frozen=True)
class TaskSpec:
    """One robot's job as written in a tasks file: its id and the node ids it goes between."""

    id: str
    start: str
    goal: str


def _task_field(value: Any, key: str, error: Callable[[str], MapFormatError]) -> str:
    """Ids may be written as strings or integers (RMF index ids, robot numbers)."""
    if isinstance(value, bool) or not isinstance(value, (str, int)) or value == "":
        raise error(f"{key!r} must be a non-empty string or integer, got {value!r}")
    return str(value)


def parse_tasks(text: str, source: str) -> list[TaskSpec]:
    """Parse a tasks document: a list of ``{id, start, goal}``, or ``{tasks: [...]}``.

    ``.json`` sources are read with the JSON parser (its error positions are exact); anything
    else as YAML, which also gives line numbers for each entry.  Unknown keys are errors so that
    a field the coordinator does not understand is not silently dropped.  Whether the nodes exist
    on the map is checked later, by :class:`chronofleet.shared.planners.problem.Problem`.
    """
    doc: YamlDocument | None = None
    if source.lower().endswith(".json"):
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise MapFormatError(source, f"JSON syntax error: {exc.msg} (column {exc.colno})",
                                 exc.lineno) from None
    else:
        doc = load_yaml(text, source)
        data = doc.data

    prefix: tuple[str, ...] = ()
    if isinstance(data, dict):
        unknown = sorted(str(k) for k in data if k != "tasks")
        if "tasks" not in data or unknown:
            raise MapFormatError(
                source, "expected a list of tasks or a mapping with only 'tasks'"
                + (f" (unknown key {unknown[0]!r})" if unknown else ""),
                doc.line(()) if doc else None,
            )
        data, prefix = data["tasks"], ("tasks",)
    if not isinstance(data, list):
        raise MapFormatError(source, "expected a list of {id, start, goal}",
                             doc.line(prefix) if doc else None)
    if not data:
        raise MapFormatError(source, "the file lists no tasks", doc.line(prefix) if doc else None)

    tasks: list[TaskSpec] = []
    first_seen: dict[str, int] = {}
    for index, entry in enumerate(data):
        path = prefix + (index,)

        def error(detail: str, path: tuple[str | int, ...] = path) -> MapFormatError:
            return MapFormatError(source, f"{format_path(path)}: {detail}",
                                  doc.line(path) if doc else None)

        if not isinstance(entry, dict):
            raise error(f"expected a mapping with {', '.join(TASK_KEYS)}, got {entry!r}")
        unknown = sorted(str(k) for k in entry if k not in TASK_KEYS)
        if unknown:
            raise error(f"unknown key {unknown[0]!r} (allowed: {', '.join(TASK_KEYS)})")
        missing = [key for key in TASK_KEYS if key not in entry]
        if missing:
            raise error(f"missing {', '.join(repr(k) for k in missing)}")
        task_id, start, goal = (_task_field(entry[key], key, error) for key in TASK_KEYS)
        if task_id in first_seen:
            raise error(f"duplicate task id {task_id!r} (also entry [{first_seen[task_id]}])")
        first_seen[task_id] = index
        tasks.append(TaskSpec(task_id, start, goal))
    return tasks


def load_tasks(path: str | os.PathLike[str]) -> list[TaskSpec]:
    """Load a YAML or JSON tasks file (see :func:`parse_tasks`)."""
    path = Path(path)
    return parse_tasks(_read_text(path), path.name)


def load_lorr_delays(path: str | os.PathLike[str]) -> DelayConfig:
    """The ``delayConfig`` of a League of Robot Runners problem ``.json`` (for a simulator's
    robots: ``chronofleet swarm --lorr-delays``); its map, agents and tasks files are not read."""
    path = Path(path)
    return parse_lorr_problem(_read_text(path), path.name).delay


def load_lorr_problem(path: str | os.PathLike[str]) -> LorrInstance:
    """Load a League of Robot Runners problem: its ``.json`` and the map, agents and tasks files
    it names (paths relative to the ``.json``, as LoRR reads them).  See
    :mod:`chronofleet.shared.mapformats.lorr`; the instance is named after the ``.json``'s stem."""
    path = Path(path)
    problem = parse_lorr_problem(_read_text(path), path.name)
    parts = {key: path.parent / name for key, name in
             (("map", problem.map_file), ("agents", problem.agent_file), ("tasks", problem.task_file))}
    return build_lorr_instance(
        problem, *(_read_text(parts[key]) for key in ("map", "agents", "tasks")), name=path.stem,
        map_source=parts["map"].name, agents_source=parts["agents"].name, tasks_source=parts["tasks"].name)
