"""Durable coordinator state in SQLite (stdlib), so a crash loses no accepted task.

One file, ``<data dir>/coordinator.sqlite``, in WAL mode with ``synchronous=FULL``: a commit is on
disk when :meth:`Store.save` returns.  The daemon saves every change *before* it publishes the
messages that announce it, so a task is reported ``accepted`` only once it would survive a
``kill -9``.

Tables: ``meta`` (the clock's epoch and step length, the map name), ``tasks`` and ``robots`` (one
JSON document per record: ``dataclasses.asdict`` of the fleet's ``TaskRecord`` and ``RobotRecord``).
"""

from __future__ import annotations

import json
import sqlite3
from dataclasses import asdict
from pathlib import Path
from typing import Any

from shared.fleet import Fleet

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS tasks (id TEXT PRIMARY KEY, doc TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS robots (id TEXT PRIMARY KEY, doc TEXT NOT NULL);
"""


class Store:
    """The coordinator's SQLite file."""

    def __init__(self, data_dir: str | Path):
        self.path = Path(data_dir) / "coordinator.sqlite"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.executescript(SCHEMA)

    def close(self) -> None:
        self._db.close()

    # -- meta ---------------------------------------------------------------------------
    def meta(self) -> dict[str, Any]:
        return {k: json.loads(v) for k, v in self._db.execute("SELECT key, value FROM meta")}

    def set_meta(self, **values: Any) -> None:
        with self._transaction():
            self._db.executemany("INSERT OR REPLACE INTO meta VALUES (?, ?)",
                                 [(k, json.dumps(v)) for k, v in values.items()])

    # -- records ------------------------------------------------------------------------
    def save(self, fleet: Fleet) -> int:
        """Write every task and robot the fleet marked dirty, in one durable commit."""
        tasks = [(t, json.dumps(asdict(fleet.tasks[t]))) for t in fleet.dirty_tasks if t in fleet.tasks]
        robots = [(r, json.dumps(fleet.robot_document(r))) for r in fleet.dirty_robots if r in fleet.robots]
        if not tasks and not robots:
            return 0
        with self._transaction():
            self._db.executemany("INSERT OR REPLACE INTO tasks VALUES (?, ?)", tasks)
            self._db.executemany("INSERT OR REPLACE INTO robots VALUES (?, ?)", robots)
        fleet.dirty_tasks.clear()
        fleet.dirty_robots.clear()
        return len(tasks) + len(robots)

    def load(self) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
        """(robot documents, task documents) as saved."""
        robots = [json.loads(d) for (d,) in self._db.execute("SELECT doc FROM robots")]
        tasks = [json.loads(d) for (d,) in self._db.execute("SELECT doc FROM tasks")]
        return robots, tasks

    def _transaction(self):
        db = self._db

        class _Tx:
            def __enter__(self):
                db.execute("BEGIN IMMEDIATE")

            def __exit__(self, exc_type, *_):
                db.execute("ROLLBACK" if exc_type else "COMMIT")
                return False

        return _Tx()
