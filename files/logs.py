"""Event logs: one event a line on stderr, with a level and an event name, for people or for tools.

``log.info("task-accepted", task="t1", robot="r3")`` prints, in the two formats:

* ``json`` (one object a line; grep and jq read it, nothing is lost to formatting)::

    {"ts": 1797152554.704, "level": "info", "event": "task-accepted", "task": "t1", "robot": "r3"}

* ``text`` (for a person at a terminal: the local time, the level, the event and its fields)::

    20:42:34.704 info    task-accepted  task=t1 robot=r3

:func:`default_format` picks text on a terminal and JSON otherwise (a file, a pipe, a service
manager's journal), so that neither reader has to ask for its format.
"""

from __future__ import annotations

import json
import sys
import time
from typing import Any, TextIO

LEVELS = {"debug": 10, "info": 20, "warning": 30, "error": 40}
FORMATS = ("text", "json")
MULTILINE_FIELDS = ("traceback",)
"""Fields a text line prints below itself, as they are, rather than squeezed into the line."""


def default_format(stream: TextIO | None = None) -> str:
    """``text`` when ``stream`` (default stderr) is a terminal, ``json`` otherwise."""
    stream = stream or sys.stderr
    try:
        return "text" if stream.isatty() else "json"
    except (AttributeError, ValueError):
        return "json"


class EventLog:
    def __init__(self, level: str = "info", stream: TextIO | None = None, *, format: str = "json",
                 **context: Any):
        if level not in LEVELS:
            raise ValueError(f"log level must be one of {', '.join(LEVELS)}")
        if format not in FORMATS:
            raise ValueError(f"log format must be one of {', '.join(FORMATS)}")
        self.threshold = LEVELS[level]
        self.stream = stream or sys.stderr
        self.format = format
        self.context = context

    def emit(self, level: str, event: str, **fields: Any) -> None:
        if LEVELS[level] < self.threshold:
            return
        now = time.time()
        if self.format == "json":
            record = {"ts": round(now, 3), "level": level, "event": event, **self.context, **fields}
            line = json.dumps(record, default=str) + "\n"
        else:
            line = text_line(now, level, event, fields)
        self.stream.write(line)
        self.stream.flush()

    def debug(self, event: str, **fields: Any) -> None:
        self.emit("debug", event, **fields)

    def info(self, event: str, **fields: Any) -> None:
        self.emit("info", event, **fields)

    def warning(self, event: str, **fields: Any) -> None:
        self.emit("warning", event, **fields)

    def error(self, event: str, **fields: Any) -> None:
        self.emit("error", event, **fields)


def text_line(ts: float, level: str, event: str, fields: dict[str, Any]) -> str:
    """``HH:MM:SS.mmm level event  key=value ...``: fields that are None are left out, values with
    spaces are quoted, and a traceback follows on its own lines.  The context (the component) is
    left out: a person reading a terminal knows which program it is."""
    clock = time.strftime("%H:%M:%S", time.localtime(ts)) + f".{int(ts * 1000) % 1000:03d}"
    parts = []
    below = []
    for key, value in fields.items():
        if value is None:
            continue
        if key in MULTILINE_FIELDS:
            below.append(str(value).rstrip("\n"))
            continue
        text = value if isinstance(value, str) else json.dumps(value, default=str)
        if isinstance(value, str) and (not text or any(c in text for c in " =\"\n")):
            text = json.dumps(text)
        parts.append(f"{key}={text}")
    line = f"{clock} {level:<7} {event}" + (f"  {' '.join(parts)}" if parts else "")
    return "\n".join([line, *below]) + "\n"


UNSTRUCTURED = "unstructured"
"""The event name :func:`parse_event_line` gives a line that is not a JSON event (a traceback, a
library's own output), so that a reader counts it instead of losing it."""


def parse_event_line(line: str) -> dict[str, Any]:
    """One line of a JSON event log back as the record it was written from.

    A line that is not a JSON object becomes ``{"event": "unstructured", "text": line}``.
    """
    try:
        record = json.loads(line)
    except json.JSONDecodeError:
        record = None
    if not isinstance(record, dict):
        return {"event": UNSTRUCTURED, "text": line.rstrip("\n")}
    return record


def read_events(text: str) -> list[dict[str, Any]]:
    """Every line of a JSON event log (:func:`parse_event_line`); a blank line too is unstructured."""
    return [parse_event_line(line) for line in text.splitlines()]
