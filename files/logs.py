"""Structured logs: one JSON object a line on stderr, with a level and an event name.

``log.info("task-accepted", task="t1", robot="r3")`` prints
``{"ts": 1797152554.704, "level": "info", "event": "task-accepted", "task": "t1", "robot": "r3"}``;
grep and jq read it, and nothing is lost to formatting.
"""

from __future__ import annotations

import json
import sys
import time
from typing import Any, TextIO

LEVELS = {"debug": 10, "info": 20, "warning": 30, "error": 40}


class EventLog:
    def __init__(self, level: str = "info", stream: TextIO | None = None, **context: Any):
        if level not in LEVELS:
            raise ValueError(f"log level must be one of {', '.join(LEVELS)}")
        self.threshold = LEVELS[level]
        self.stream = stream or sys.stderr
        self.context = context

    def emit(self, level: str, event: str, **fields: Any) -> None:
        if LEVELS[level] < self.threshold:
            return
        record = {"ts": round(time.time(), 3), "level": level, "event": event, **self.context, **fields}
        self.stream.write(json.dumps(record, default=str) + "\n")
        self.stream.flush()

    def debug(self, event: str, **fields: Any) -> None:
        self.emit("debug", event, **fields)

    def info(self, event: str, **fields: Any) -> None:
        self.emit("info", event, **fields)

    def warning(self, event: str, **fields: Any) -> None:
        self.emit("warning", event, **fields)

    def error(self, event: str, **fields: Any) -> None:
        self.emit("error", event, **fields)
