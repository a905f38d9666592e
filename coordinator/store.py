"""Durable coordinator state in SQLite (stdlib), checked on every start so that none is silently lost.

The data folder (``chronofleet coordinator --data DIR``) holds:

* ``coordinator.sqlite``, in WAL mode with ``synchronous=FULL`` (while it is open, and after a
  crash, also ``coordinator.sqlite-wal`` and ``-shm``): a commit is on disk when :meth:`Store.save`
  returns.  The daemon saves every change *before* it publishes the messages that announce it, so a
  task is reported ``accepted`` only once it would survive a ``kill -9``.  Tables: ``meta`` (the
  clock's epoch and step length, the map name, the generation), ``tasks`` and ``robots`` (one JSON
  document per record: ``dataclasses.asdict`` of the fleet's ``TaskRecord`` and ``RobotRecord``).
* ``coordinator.generation``: the number of the last commit, kept outside the WAL.

Why a generation number outside the WAL
---------------------------------------
Until a checkpoint nearly all the data lives in the ``-wal`` file.  SQLite opens a database whose
WAL is missing, cut short or overwritten with garbage without a word: it keeps the frames whose
checksums hold and ignores the rest, so the state silently goes back to the last checkpoint or to
the last intact commit (finished tasks would run again, accepted ones vanish).  Nothing inside the
database can tell, because what would tell is what was lost.  So every commit also writes its
number ``g`` into ``meta`` and, once committed, into the generation file.  On start the database
must hold ``g`` or ``g + 1`` (``g + 1``: killed between the commit and the file's write; nothing
of that commit had been published, since the daemon publishes only after ``save`` returns).  Less
means lost commits; more means the generation file comes from an older copy of the folder.

The generation file is two fixed-width text lines, ``chronofleet-generation <g> <crc32>``; commit
``g`` overwrites line ``g % 2`` in place, then ``fdatasync``.  A write torn by a crash leaves a
line whose checksum fails next to the intact line of the commit before.  The daemon commits once
per batch of messages, so the cost is paid on every batch; measured by ``python -m chronofleet.bench.store``
(bench/results/store.md: ext4, a commit of 10 robot records, ``synchronous=FULL``, p50): the WAL
alone 0.36 ms, with the in-place line 0.52 ms.  The textbook atomic write instead (a new file,
fsync, rename, fsync of the folder) cost 1.11 ms, and a rollback journal instead of the WAL
(``journal_mode=DELETE``) 1.29 ms; the latter would keep committed data in the database file, but
would still not notice a folder put back from an older copy, nor a hot journal lost after a crash
in the middle of a commit.

Checks on open
--------------
:class:`Store` refuses, with a :class:`StoreError` naming the file, what is wrong and what to do:
a data folder that is a file, cannot be created or written, or is used by another running
coordinator (an exclusive ``flock`` on the folder); and, as :class:`DamagedState`, any saved state
that cannot be read in full: a generation file missing or unreadable, a database missing, empty,
not a database or failing ``PRAGMA integrity_check``, fewer (or more) commits than the generation
file records, a ``meta`` value of the wrong type, a record that does not fit (below); and, as
:class:`StateMismatch`, a folder saved by a coordinator with another map or step length.  The
check reads everything through a read-only connection before anything is written
(``immutable`` when there is no WAL), because a read-write one would, on closing, checkpoint what it
could read into the database and delete the WAL: a damaged folder is left byte for byte as found
(but for the ``-shm`` index, which SQLite rebuilds from the WAL).
Every record is checked before the fleet is rebuilt from them (:meth:`Store.load` hands them
out): the fields are exactly those of ``RobotRecord`` / ``TaskRecord`` (read from the dataclasses,
so fields added later are checked too; a record saved before a field with a default existed is
fine), each of the type its annotation says, every node and lane on the map.

``reset_state=True`` (``--reset-state``) first moves the state files into ``aside-<time>/`` inside
the folder, deleting nothing, and starts afresh.
"""

from __future__ import annotations

import dataclasses
import fcntl
import functools
import json
import os
import pwd
import sqlite3
import tempfile
import time
import types
import typing
import zlib
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable

from chronofleet.coordinator.errors import UsageError
from chronofleet.shared.fleet import Fleet, RobotRecord, TaskRecord
from chronofleet.shared.graph import Graph
from chronofleet.shared.protocol import TASK_STATES, is_key_chunk

DB_NAME = "coordinator.sqlite"
WAL_NAME = DB_NAME + "-wal"
SHM_NAME = DB_NAME + "-shm"
GENERATION_NAME = "coordinator.generation"
STATE_FILES = (DB_NAME, WAL_NAME, SHM_NAME, GENERATION_NAME)
"""What ``--reset-state`` moves aside."""
ASIDE_PREFIX = "aside-"

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS tasks (id TEXT PRIMARY KEY, doc TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS robots (id TEXT PRIMARY KEY, doc TEXT NOT NULL);
"""

META_TYPES: dict[str, type] = {"epoch": float, "map": str, "step_seconds": float}
"""The coordinator's own ``meta`` keys and their types (the generation is the store's own)."""

NODE_FIELDS: dict[type, tuple[str, ...]] = {RobotRecord: ("node",), TaskRecord: ("goal",)}
"""Record fields that name a node of the map."""
PATH_FIELDS: dict[type, tuple[str, ...]] = {RobotRecord: ("plan",), TaskRecord: ("goals",)}
"""Record fields that list plan entries: node ids, or lanes written ``"u->v"``."""
RECORD_KINDS: dict[type, str] = {RobotRecord: "robot", TaskRecord: "task"}

WAL_MAGIC = (0x377F0682, 0x377F0683)
"""The first four bytes of a SQLite WAL file (https://www.sqlite.org/fileformat.html#wal_file_format)."""


class StoreError(UsageError):
    """The data folder cannot be used as it is: one line naming the file, what is wrong, what to do."""


class DamagedState(StoreError):
    """The data folder holds state that cannot be read in full (or a record that cannot be restored)."""

    def __init__(self, path: Path, problem: str):
        self.path = path
        self.problem = problem
        super().__init__(
            f"{path}: {problem}. The saved state cannot be read in full: put the folder back from a backup, "
            f"or start afresh with --reset-state (it moves the old files into "
            f"{path.parent}/{ASIDE_PREFIX}<time>/ and deletes nothing)")


class GenerationFile:
    """The number of the last commit: two checksummed fixed-width lines, written in turn."""

    TAG = "chronofleet-generation"
    LINE_BYTES = len(TAG) + 1 + 20 + 1 + 8 + 1

    def __init__(self, path: Path, fd: int):
        self.path = path
        self._fd = fd

    @classmethod
    def line(cls, generation: int) -> bytes:
        head = f"{cls.TAG} {generation:020d}"
        return f"{head} {zlib.crc32(head.encode()):08x}\n".encode()

    @classmethod
    def create(cls, path: Path) -> GenerationFile:
        """A new file at generation 0, put in place whole (a crash never leaves half a file)."""
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as f:
            f.write(cls.line(0) * 2)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        _fsync_folder(path.parent)
        return cls(path, os.open(path, os.O_RDWR))

    @classmethod
    def open(cls, path: Path) -> GenerationFile:
        return cls(path, os.open(path, os.O_RDWR))

    @classmethod
    def read(cls, path: Path) -> int:
        """The newest generation whose line is intact; :class:`DamagedState` if neither is."""
        data = path.read_bytes()
        if len(data) != 2 * cls.LINE_BYTES:
            raise DamagedState(path, f"{len(data)} bytes where a generation file has {2 * cls.LINE_BYTES}")
        found = []
        for slot in (0, 1):
            raw = data[slot * cls.LINE_BYTES:(slot + 1) * cls.LINE_BYTES]
            try:
                generation = int(raw.split()[1])
            except (IndexError, ValueError):
                continue
            if raw == cls.line(generation) and generation % 2 == slot:
                found.append(generation)
        if not found:
            raise DamagedState(path, "neither of its two lines is intact (not a chronofleet generation file?)")
        return max(found)

    def write(self, generation: int) -> None:
        os.pwrite(self._fd, self.line(generation), (generation % 2) * self.LINE_BYTES)
        os.fdatasync(self._fd)

    def close(self) -> None:
        os.close(self._fd)


class StateMismatch(StoreError):
    """The data folder holds the state of a coordinator with another map or step length."""


class Store:
    """The coordinator's data folder: checked whole when opened, then one durable commit per save.

    ``graph`` and ``step_seconds`` are the coordinator's: a folder saved by one on another map or
    with another step length is refused (:class:`StateMismatch`), and the saved records are
    checked against ``graph``.  Every check reads; nothing is written before all of them passed.
    """

    def __init__(self, data_dir: str | Path, graph: Graph, step_seconds: float, *, reset_state: bool = False):
        self.folder = Path(data_dir)
        self.path = self.folder / DB_NAME
        self.graph = graph
        self.step_seconds = step_seconds
        self.moved_aside: Path | None = None
        """With ``reset_state``: the folder the old files were moved into (None: there were none)."""
        self._records: tuple[list[dict[str, Any]], list[dict[str, Any]]] = ([], [])
        self._lock = _claim_folder(self.folder)
        generation_file: GenerationFile | None = None
        try:
            if reset_state:
                self.moved_aside = self._move_aside()
            saved = self._check()
            generation_file = (GenerationFile.open(self.folder / GENERATION_NAME) if saved is not None
                               else self._start_afresh())
            self._db = self._open_for_writing()
        except BaseException:
            if generation_file is not None:
                generation_file.close()
            os.close(self._lock)
            raise
        self._generation_file = generation_file
        self.generation = saved or 0  # number of the last commit

    def close(self) -> None:
        self._db.close()  # a clean close checkpoints everything into coordinator.sqlite
        self._generation_file.close()
        os.close(self._lock)

    # -- meta ---------------------------------------------------------------------------
    def meta(self) -> dict[str, Any]:
        """The coordinator's saved settings (empty for a new folder); checked on open."""
        return {k: json.loads(v) for k, v in self._db.execute("SELECT key, value FROM meta") if k in META_TYPES}

    def set_meta(self, **values: Any) -> None:
        unknown = set(values) - set(META_TYPES)
        if unknown:
            raise KeyError(f"no meta key(s) {sorted(unknown)} in META_TYPES")
        self._commit(lambda db: db.executemany("INSERT OR REPLACE INTO meta VALUES (?, ?)",
                                               [(k, json.dumps(v)) for k, v in values.items()]))

    # -- records ------------------------------------------------------------------------
    def save(self, fleet: Fleet) -> int:
        """Write every task and robot the fleet marked dirty, in one durable commit."""
        tasks = [(t, json.dumps(asdict(fleet.tasks[t]))) for t in fleet.dirty_tasks if t in fleet.tasks]
        robots = [(r, json.dumps(fleet.robot_document(r))) for r in fleet.dirty_robots if r in fleet.robots]
        if not tasks and not robots:
            return 0

        def write(db: sqlite3.Connection) -> None:
            db.executemany("INSERT OR REPLACE INTO tasks VALUES (?, ?)", tasks)
            db.executemany("INSERT OR REPLACE INTO robots VALUES (?, ?)", robots)

        self._commit(write)
        fleet.dirty_tasks.clear()
        fleet.dirty_robots.clear()
        return len(tasks) + len(robots)

    def load(self) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
        """(robot documents, task documents) as found when the store was opened, every one checked.

        A record that does not fit its record class or the map stopped the opening with a
        :class:`DamagedState` naming it: the fleet is rebuilt from all of them or from none.
        Handed out once (the fleet owns them from then on).
        """
        records, self._records = self._records, ([], [])
        return records

    def _commit(self, write: Callable[[sqlite3.Connection], None]) -> None:
        """One transaction: ``write``, then the next generation; then the generation file."""
        generation = self.generation + 1
        db = self._db
        db.execute("BEGIN IMMEDIATE")
        try:
            write(db)
            db.execute("INSERT OR REPLACE INTO meta VALUES ('generation', ?)", (json.dumps(generation),))
            db.execute("COMMIT")
        except BaseException:
            if db.in_transaction:
                db.execute("ROLLBACK")
            raise
        self.generation = generation
        self._generation_file.write(generation)

    # -- opening ------------------------------------------------------------------------
    def _check(self) -> int | None:
        """The generation the saved state holds, once all of it has been checked; None for a new folder."""
        folder = self.folder
        present = {name for name in (DB_NAME, WAL_NAME, GENERATION_NAME) if os.path.lexists(folder / name)}
        if not present:
            return None
        generation_path = folder / GENERATION_NAME
        if GENERATION_NAME not in present:
            raise DamagedState(generation_path, f"missing, so {DB_NAME} cannot be checked for lost commits "
                                                "(a folder of an older chronofleet, or a lost file)")
        for name in present:
            _check_readable(folder / name)
        recorded = GenerationFile.read(generation_path)
        if DB_NAME not in present:
            if recorded == 0 and WAL_NAME not in present:
                return None  # the generation file was made, the database not yet: nothing was saved
            raise DamagedState(self.path, f"missing, while {GENERATION_NAME} records {recorded} commit(s)")
        if not self.path.is_file():
            raise DamagedState(self.path, "not a regular file")
        meta, rows = self._read_as_found()
        held = meta.get("generation", 0)
        if held < recorded:
            raise self._lost_commits(held, recorded)
        if held > recorded + 1:
            raise DamagedState(generation_path, f"records commit {recorded}, but {DB_NAME} holds commit {held}: "
                                                "the generation file is from an older copy of the folder")
        records = len(rows["robots"]) + len(rows["tasks"])
        if records and "epoch" not in meta:
            raise DamagedState(self.path, f"holds {records} record(s) but no clock epoch in meta")
        if "epoch" in meta and (meta.get("map"), meta.get("step_seconds")) != (self.graph.name, self.step_seconds):
            raise StateMismatch(
                f"{self.path} holds the state of a coordinator on map {meta.get('map')!r} with steps of "
                f"{meta.get('step_seconds')} s; this one serves {self.graph.name!r} with {self.step_seconds} s. "
                "Use another --data folder, or the same map and --step-seconds to resume")
        self._records = ([check_record(RobotRecord, key, doc, self.graph, self.path) for key, doc in rows["robots"]],
                         [check_record(TaskRecord, key, doc, self.graph, self.path) for key, doc in rows["tasks"]])
        return held

    def _read_as_found(self) -> tuple[dict[str, Any], dict[str, list[tuple[str, str]]]]:
        """The database's typed ``meta`` and its record rows, read-only, once it passed SQLite's integrity check."""
        wal = self.folder / WAL_NAME
        # immutable: without a WAL, read the file alone and create nothing (mode=ro would make an
        # empty -wal and -shm); with one, mode=ro reads it but never checkpoints or deletes it
        uri = self.path.resolve().as_uri() + ("?mode=ro" if wal.exists() else "?immutable=1")
        try:
            db = sqlite3.connect(uri, uri=True)
            try:
                problems = [row[0] for row in db.execute("PRAGMA integrity_check(3)")]
                if problems != ["ok"]:
                    raise DamagedState(self.path, f"fails SQLite's integrity check ({'; '.join(problems)})")
                tables = {name for (name,) in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
                texts = dict(db.execute("SELECT key, value FROM meta")) if "meta" in tables else {}
                rows = {t: db.execute(f"SELECT id, doc FROM {t}").fetchall() if t in tables else []
                        for t in ("robots", "tasks")}
            finally:
                db.close()
        except sqlite3.DatabaseError as exc:  # "file is not a database", "database disk image is malformed"
            raise DamagedState(self.path, str(exc)) from None
        meta: dict[str, Any] = {}
        for key, text in texts.items():
            expected = int if key == "generation" else META_TYPES.get(key)
            if expected is None:
                raise DamagedState(self.path, f"unknown meta key {key!r}")
            try:
                value = json.loads(text)
            except ValueError:
                raise DamagedState(self.path, f"meta {key!r} is not JSON: {text[:40]!r}") from None
            if not conforms(value, expected):
                raise DamagedState(self.path, f"meta {key!r} must be {type_name(expected)}, got {value!r}")
            meta[key] = value
        return meta, rows

    def _lost_commits(self, held: int, recorded: int) -> DamagedState:
        """Say which file lost the commits the generation file records."""
        wal = self.folder / WAL_NAME
        lost = f"{DB_NAME} holds commit {held} of the {recorded} that {GENERATION_NAME} records"
        if self.path.stat().st_size == 0:
            return DamagedState(self.path, f"empty, while {GENERATION_NAME} records {recorded} commit(s)")
        if not wal.exists():
            return DamagedState(wal, f"missing (nearly all recent data lives there), so {lost}")
        with open(wal, "rb") as f:
            head = f.read(4)
        if len(head) < 4 or int.from_bytes(head, "big") not in WAL_MAGIC:
            return DamagedState(wal, f"not a SQLite WAL ({wal.stat().st_size} bytes, no WAL header), so {lost}")
        return DamagedState(wal, f"ends before the last commits (cut short or overwritten?), so {lost}")

    def _start_afresh(self) -> GenerationFile:
        """A new folder: the generation file first, so that a database never exists without one."""
        return GenerationFile.create(self.folder / GENERATION_NAME)

    def _open_for_writing(self) -> sqlite3.Connection:
        try:
            db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
            db.execute("PRAGMA journal_mode=WAL")
            db.execute("PRAGMA synchronous=FULL")
            db.executescript(SCHEMA)
        except sqlite3.Error as exc:
            raise StoreError(f"{self.path}: cannot open it for writing ({exc})") from None
        return db

    def _move_aside(self) -> Path | None:
        """Move the state files into a new ``aside-<time>`` folder beside them; nothing is deleted."""
        present = [name for name in STATE_FILES if os.path.lexists(self.folder / name)]
        if not present:
            return None
        stamp = time.strftime("%Y%m%d-%H%M%S")
        aside = self.folder / f"{ASIDE_PREFIX}{stamp}"
        n = 1
        while aside.exists():
            n += 1
            aside = self.folder / f"{ASIDE_PREFIX}{stamp}-{n}"
        aside.mkdir()
        for name in present:
            os.rename(self.folder / name, aside / name)
        _fsync_folder(aside)
        _fsync_folder(self.folder)
        return aside


# -- saved records --------------------------------------------------------------------------

def check_record(cls: type, key: str, text: str, graph: Graph, source: Path) -> dict[str, Any]:
    """One saved record as a document ``cls(**doc)`` accepts, or :class:`DamagedState` naming it.

    The fields and their types are read from the dataclass itself, so a field added to
    ``RobotRecord`` or ``TaskRecord`` is checked without touching this; a saved record that lacks
    a field with a default is fine (it was saved before the field existed).
    """
    kind = RECORD_KINDS[cls]

    def bad(problem: str) -> DamagedState:
        return DamagedState(source, f"{kind} {key!r}: {problem}")

    try:
        doc = json.loads(text)
    except ValueError as exc:
        raise bad(f"not JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise bad(f"expected a JSON object, got {type(doc).__name__}")
    reservation = doc.pop("reservation", None) if cls is RobotRecord else None
    if reservation is not None:
        problem = _reservation_problem(reservation, graph)
        if problem is not None:
            raise bad(f"reservation: {problem}")
    hints, checks, required = _record_fields(cls)
    unknown = sorted(set(doc) - set(hints))
    if unknown:
        raise bad(f"unknown field {unknown[0]!r} (a {cls.__name__} has {', '.join(hints)})")
    missing = [name for name in required if name not in doc]
    if missing:
        raise bad(f"missing field {missing[0]!r}")
    for name, value in doc.items():
        if not checks[name](value):
            raise bad(f"field {name!r} must be {type_name(hints[name])}, got {value!r}")
    if not is_key_chunk(doc["id"]):
        raise bad(f"id {doc['id']!r} is not a valid id (ids become key chunks: no / * $ ? # @ or space)")
    if doc["id"] != key:
        raise bad(f"saved under id {key!r} but names itself {doc['id']!r}")
    if cls is TaskRecord and doc["state"] not in TASK_STATES:
        raise bad(f"state {doc['state']!r} is none of {', '.join(TASK_STATES)}")
    changed = " (was the map file changed?)"
    # a rejected task keeps the goal it asked for, which may be just why it was rejected
    node_fields = () if cls is TaskRecord and doc["state"] == "rejected" else NODE_FIELDS[cls]
    for name in node_fields:
        if name in doc and doc[name] not in graph:
            raise bad(f"{name} {doc[name]!r} is not a node of map {graph.name!r}{changed}")
    for name in () if cls is TaskRecord and doc["state"] == "rejected" else PATH_FIELDS[cls]:
        for i, entry in enumerate(doc.get(name, [])):
            u, lane, v = entry.partition("->")
            if not (graph.has_edge(u, v) if lane else entry in graph):
                what = "lane" if lane else "node"
                raise bad(f"{name}[{i}] {entry!r} is not a {what} of map {graph.name!r}{changed}")
    if reservation is not None:
        doc["reservation"] = reservation
    return doc


def _reservation_problem(res: Any, graph: Graph) -> str | None:
    """What is wrong with a robot's saved reservation (``Fleet.robot_document``), or None.

    ``{"first_step": int | null, "path": [node or "u->v", ...], "parked": [node, step] | null,
    "held": [[node, step], ...], "claim": step | null}``: what the reservation table held for the
    robot, and since when it claims its parking spot while others are still planned through it.
    """
    if not isinstance(res, dict) or not {"first_step", "path", "parked", "held"} <= set(res) \
            or not set(res) <= {"first_step", "path", "parked", "held", "claim"}:
        return "must have first_step, path, parked and held (and claim), nothing else"
    if res.get("claim") is not None and not (isinstance(res["claim"], int) and not isinstance(res["claim"], bool)):
        return "claim must be a step or null"

    def step_ok(value: Any) -> bool:
        return isinstance(value, int) and not isinstance(value, bool) and value >= 0

    def node_step_ok(value: Any) -> bool:
        return isinstance(value, list) and len(value) == 2 and value[0] in graph and step_ok(value[1])

    path = res["path"]
    if not isinstance(path, list) or (path and not step_ok(res["first_step"])):
        return "path must be a list, with a first_step when it is not empty"
    for i, entry in enumerate(path):
        u, lane, v = entry.partition("->") if isinstance(entry, str) else ("", "", "")
        if not (graph.has_edge(u, v) if lane else isinstance(entry, str) and entry in graph):
            return f"path[{i}] {entry!r} is not a node or lane of map {graph.name!r}"
    if res["parked"] is not None and not node_step_ok(res["parked"]):
        return f"parked {res['parked']!r} must be [node of the map, step]"
    if not isinstance(res["held"], list) or not all(node_step_ok(h) for h in res["held"]):
        return "held must be a list of [node of the map, step]"
    return None


@functools.cache
def _record_fields(cls: type) -> tuple[dict[str, Any], dict[str, Callable[[Any], bool]], tuple[str, ...]]:
    """The dataclass's fields: their evaluated annotations, a test for each, those without a default."""
    hints = typing.get_type_hints(cls)
    fields = dataclasses.fields(cls)
    required = tuple(f.name for f in fields
                     if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)
    return ({f.name: hints[f.name] for f in fields}, {f.name: _checker(hints[f.name]) for f in fields}, required)


def conforms(value: Any, hint: Any) -> bool:
    """Whether a JSON-decoded ``value`` fits the annotation ``hint``.

    Covers the annotations records use: ``str``, ``int``, ``float`` (an integer too, as for Python's
    type checkers: a heading of ``90`` is a float field holding an int), ``bool``, ``None``, unions,
    ``list[T]``, ``dict[K, V]``, ``tuple[...]`` (a list in JSON) and ``Any``.  Anything else is a
    :class:`TypeError`: a new kind of field must be taught here (and to ``Fleet.restore``).
    """
    return _checker(hint)(value)


@functools.cache
def _checker(hint: Any) -> Callable[[Any], bool]:
    """The test for one annotation, built once: a start checks every field of every saved record."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if hint is Any:
        return lambda value: True
    if hint is type(None) or hint is None:
        return lambda value: value is None
    if hint is bool:
        return lambda value: isinstance(value, bool)
    if hint is int:
        return lambda value: isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return lambda value: isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is str:
        return lambda value: isinstance(value, str)
    if origin in (typing.Union, types.UnionType):
        options = [_checker(arg) for arg in args]
        return lambda value: any(fits(value) for fits in options)
    if origin is list:
        item = _checker(args[0])
        return lambda value: isinstance(value, list) and all(item(v) for v in value)
    if origin is dict:
        key, item = _checker(args[0]), _checker(args[1])
        return lambda value: isinstance(value, dict) and all(key(k) and item(v) for k, v in value.items())
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        item = _checker(args[0])
        return lambda value: isinstance(value, list) and all(item(v) for v in value)
    if origin is tuple:
        items = [_checker(arg) for arg in args]
        return lambda value: (isinstance(value, list) and len(value) == len(items)
                              and all(fits(v) for fits, v in zip(items, value)))
    raise TypeError(f"the store cannot check a saved field annotated {hint!r}")


def type_name(hint: Any) -> str:
    return hint.__name__ if isinstance(hint, type) else str(hint).replace("typing.", "")


# -- the folder -----------------------------------------------------------------------------

def _claim_folder(folder: Path) -> int:
    """Make sure ``folder`` is a folder this process may write in and no other coordinator uses.

    Returns the folder's descriptor, which holds an exclusive ``flock`` until it is closed (the
    kernel drops it when the process dies, however it dies).  Writing is tried for real with an
    anonymous temporary file: permission bits say nothing for root, and nothing for read-only mounts.
    """
    where = f"data folder {folder}"
    try:
        if folder.exists() and not folder.is_dir():
            raise StoreError(f"{where}: is a file, not a folder; give --data a folder (it is created if missing)")
        folder.mkdir(parents=True, exist_ok=True)
    except StoreError:
        raise
    except OSError as exc:
        raise StoreError(f"{where}: cannot create or reach it ({_reason(exc)}); give --data a folder "
                         f"{_user()} may create or write in") from None
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise StoreError(f"{where}: cannot write in it ({exc.strerror or exc}); give --data a folder "
                         f"{_user()} may write in, or change its permissions") from None
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise StoreError(f"{where}: in use by another running coordinator; stop that one first, "
                         "or give this one another --data folder") from None
    return fd


def _check_readable(path: Path) -> None:
    try:
        with open(path, "rb"):
            pass
    except OSError as exc:
        raise StoreError(f"{path}: cannot read it ({_reason(exc)}); give {_user()} access to the data folder") from None


def _reason(exc: OSError) -> str:
    reason = exc.strerror or str(exc)
    return f"{reason}: {exc.filename}" if exc.filename and str(exc.filename) not in reason else reason


def _user() -> str:
    try:
        return f"user {pwd.getpwuid(os.geteuid()).pw_name}"
    except KeyError:
        return f"uid {os.geteuid()}"


def _fsync_folder(folder: Path) -> None:
    """Make a rename or a new name in ``folder`` durable (the entry lives in the folder)."""
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
