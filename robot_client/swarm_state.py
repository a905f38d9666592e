"""Where ``chronofleet swarm``'s robots physically stand, kept on disk (``--state DIR``).

A real robot that restarts knows where it is (its localisation); a simulated one only knows
what its process remembered.  Without this, a swarm restarted after ``kill -9`` put every robot
back on the start node its seed picks while the coordinator still had it where it had driven
to, and robots drove into each other.  With ``--state DIR`` every robot comes back exactly where
it stood.

What is stored, and when
------------------------
For each robot, its :class:`~chronofleet.robot_client.driver.StoppingPoint`: the node it stands on once
it stops, its heading there, and the lane it finishes on the way if it is on one.  A robot
cannot stop on a lane and announce there (announces are on nodes), so a robot on the lane
``u->v`` is stored on ``v``, the node it drives on to -- never on ``u``, which it has left (the
coordinator, for a lost robot, holds the end of its lane for the same reason).

The simulated driver keeps a commanded move *under way* until the robot's position is next
read, at the start of the next step (robot_client/driver.py).  Each worker writes its file at
exactly that moment, before the robots read their drivers for the step
(``StepTicker.run(before_step=...)``): the file names the end of every move under way, and
only then are the moves made and reported.  So whenever a worker is killed, each of its robots
stands on the node the file names: a move not yet recorded was never made, and every
position a robot ever reported was on disk first.  (The only difference a kill can make is
that a robot is one entry of its plan further than its last progress message said: its
record was written at the start of a step, the kill came before that step's report.  That
node was reserved and released for it.)

One file per worker process (``DIR/worker-<i>.json``), not one for the swarm: each worker
writes its own robots with no lock and no reading of the others' records, so the cost per step
grows with the robots of that worker only.

Cost, measured on the development machine (2 cores shared with other work, ext4 on a virtual
disk), for 250 robots in one worker: one write -- the 250 records as JSON (about 10 KB), write,
``fsync``, rename, ``fsync`` of the folder -- takes 1.3 ms median, 1.9 ms mean, 11 ms at p99 with
every robot moving every step (the JSON alone is 0.6 ms).  In a running swarm (warehouse-large,
0.2 s steps, 40 s of random tasks at 20 a second) 140 of 201 steps were written (a step after
which no robot goes anywhere new is not), 2.5 ms mean and 11 ms at most per write; the work of a
whole step (all 250 robots) was 14.0 ms mean with ``--state`` against 13.4 ms without.

Start-up
--------
The parent process reads every file (strictly: any file it cannot read in full is a one-line
error, exit 2, never a silent fresh start; ``--reset-state`` moves the folder aside, it deletes
nothing), places the robots it found where they stand and the others on fresh nodes that
avoid them, and writes the new layout before any worker starts.  If the layout changed
(another ``--count`` or ``--processes``), records move between files, so it writes in two
passes: first every new file with its robots *and* what it held before, then each file with
only its own robots (and stored robots this swarm does not run to ``parked.json``).  A kill at
any moment of that leaves every record in at least one file, and a robot found in two files
has the same record in both.

``DIR/lock`` keeps two swarms off one folder: every process of a running swarm holds it shared
(``flock``), a starting swarm takes it exclusively, so it waits for the processes of a killed
swarm to end before it reads where their robots are.

Format: docs/formats.md ("Swarm state").
"""

from __future__ import annotations

import fcntl
import json
import math
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

from chronofleet.robot_client.driver import SimulatedDriver, StoppingPoint
from chronofleet.shared.errors import UsageError
from chronofleet.shared.graph import Graph
from chronofleet.shared.plan import is_edge_position, split_edge_position
from chronofleet.shared.protocol import ProtocolError, check_key_chunk

STATE_FORMAT = "chronofleet-swarm-state"
STATE_VERSION = 1
PARKED_FILE = "parked.json"
LOCK_FILE = "lock"
LOCK_WAIT_SECONDS = 15.0
"""How long a starting swarm waits for the processes of another swarm on its folder to end."""
RESET_HINT = "move the folder aside with --reset-state to start afresh"
_FILE_FIELDS = {"format", "version", "map", "worker", "step", "robots"}
_ROBOT_FIELDS = {"node", "heading", "lane"}
_WORKER_FILE = re.compile(r"worker-(\d+)\.json")


class StateError(UsageError, ValueError):
    """The state folder cannot be used as it is: one line that says which file and why."""


def worker_file(folder: Path, index: int) -> Path:
    return folder / f"worker-{index}.json"


# -- reading --------------------------------------------------------------------------------

@dataclass
class StoredState:
    """What a state folder holds: every file's records, and all of them merged by robot id."""

    folder: Path
    files: dict[Path, dict[str, StoppingPoint]] = field(default_factory=dict)
    robots: dict[str, StoppingPoint] = field(default_factory=dict)


def read_state(folder: Path, graph: Graph) -> StoredState:
    """Every ``worker-*.json`` and ``parked.json`` of ``folder``, checked against ``graph``.

    Raises :class:`StateError` if any file cannot be read in full, or if the files disagree
    (a robot recorded at two places, two robots on one node).
    """
    state = StoredState(folder)
    paths = sorted((p for p in folder.glob("worker-*.json") if _WORKER_FILE.fullmatch(p.name)), key=_index_of)
    paths += [p for p in [folder / PARKED_FILE] if p.exists()]
    where: dict[str, Path] = {}
    for path in paths:
        records = read_state_file(path, graph)
        state.files[path] = records
        for rid, point in records.items():
            if rid in state.robots and state.robots[rid] != point:
                raise StateError(f"state folder {folder}: robot {rid} is on {state.robots[rid].node} in "
                                 f"{where[rid].name} but on {point.node} in {path.name} ({RESET_HINT})")
            state.robots[rid], where[rid] = point, path
    on_node: dict[str, str] = {}
    for rid, point in sorted(state.robots.items()):
        if point.node in on_node:
            raise StateError(f"state folder {folder}: robots {on_node[point.node]} and {rid} are both on node "
                             f"{point.node} ({RESET_HINT})")
        on_node[point.node] = rid
    return state


def read_state_file(path: Path, graph: Graph) -> dict[str, StoppingPoint]:
    """One state file's records; :class:`StateError` (naming the file) for anything wrong."""
    def bad(what: str) -> StateError:
        return StateError(f"state file {path}: {what} ({RESET_HINT})")

    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise bad(f"cannot be read: {getattr(exc, 'strerror', None) or exc}") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise bad(f"not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}") from None
    except (ValueError, RecursionError) as exc:
        raise bad(f"not valid JSON: {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != STATE_FORMAT:
        raise bad(f"not a swarm state file (no \"format\": \"{STATE_FORMAT}\")")
    if doc.get("version") != STATE_VERSION:
        raise bad(f"version {doc.get('version')!r}, this swarm reads version {STATE_VERSION}")
    unknown = sorted(set(doc) - _FILE_FIELDS)
    if unknown:
        raise bad(f"unknown field(s) {', '.join(unknown)}")
    if doc.get("map") != graph.name:
        raise bad(f"written for map {doc.get('map')!r}, not {graph.name!r}")
    robots = doc.get("robots")
    if not isinstance(robots, dict):
        raise bad("\"robots\" must be an object of robot id -> record")
    out: dict[str, StoppingPoint] = {}
    for rid, record in robots.items():
        try:
            check_key_chunk(rid, "robot id")
        except ProtocolError as exc:
            raise bad(str(exc)) from None
        out[rid] = _point(record, graph, lambda what, rid=rid: bad(f"robot {rid}: {what}"))
    return out


def _point(record: Any, graph: Graph, bad: Callable[[str], StateError]) -> StoppingPoint:
    if not isinstance(record, dict):
        raise bad("the record must be an object")
    unknown = sorted(set(record) - _ROBOT_FIELDS)
    if unknown:
        raise bad(f"unknown field(s) {', '.join(unknown)}")
    node, heading, lane = record.get("node"), record.get("heading"), record.get("lane")
    if not isinstance(node, str) or node not in graph:
        raise bad(f"node {node!r} is not on map {graph.name!r}")
    if heading is not None and (isinstance(heading, bool) or not isinstance(heading, (int, float))
                                or not math.isfinite(heading)):
        raise bad(f"heading {heading!r} is not a number of degrees")
    if lane is not None:
        if not isinstance(lane, str) or not is_edge_position(lane):
            raise bad(f"lane {lane!r} is not of the form 'u->v'")
        u, v = split_edge_position(lane)
        if v != node or not graph.has_edge(u, v):
            raise bad(f"lane {lane} is not a lane of the map that ends on its node {node}")
    return StoppingPoint(node, None if heading is None else float(heading), lane)


# -- writing --------------------------------------------------------------------------------

def state_document(map_name: str, robots: Mapping[str, StoppingPoint], worker: int | None,
                   step: int | None) -> dict[str, Any]:
    records = {}
    for rid, p in robots.items():
        records[rid] = {"node": p.node, "heading": p.heading} | ({"lane": p.lane} if p.lane else {})
    return {"format": STATE_FORMAT, "version": STATE_VERSION, "map": map_name, "worker": worker,
            "step": step, "robots": records}


def write_state_file(path: Path, doc: dict[str, Any]) -> None:
    """Replace ``path`` atomically and durably: a temporary file, fsync, rename, fsync the folder.

    A reader (or a restart after ``kill -9`` or a power cut) sees the old file or the new one,
    never a mixture.
    """
    tmp = path.with_name(path.name + ".tmp")
    data = json.dumps(doc, separators=(",", ":")).encode()
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError as exc:
        raise StateError(f"cannot write state file {path}: {exc.strerror or exc}") from None


def lay_out(state: StoredState, map_name: str, layout: list[dict[str, StoppingPoint]]) -> None:
    """Make worker ``i``'s file hold exactly ``layout[i]``, and ``parked.json`` the stored robots
    that no worker runs, without a moment at which a record is in no file (module docstring)."""
    folder = state.folder
    targets = {worker_file(folder, i): part for i, part in enumerate(layout)}
    in_swarm = {rid for part in layout for rid in part}
    parked = {rid: p for rid, p in sorted(state.robots.items()) if rid not in in_swarm}
    parked_path = folder / PARKED_FILE
    for path, part in targets.items():  # pass 1: nothing leaves a file yet
        merged = {**state.files.get(path, {}), **part}
        if merged != state.files.get(path):
            write_state_file(path, state_document(map_name, merged, _index_of(path), None))
    if parked:
        write_state_file(parked_path, state_document(map_name, parked, None, None))
    for path, part in targets.items():  # pass 2: every record is also where it belongs now
        if part != {**state.files.get(path, {}), **part}:
            write_state_file(path, state_document(map_name, part, _index_of(path), None))
    for path in state.files:
        if path not in targets and not (path == parked_path and parked):
            try:
                path.unlink()
            except OSError as exc:
                raise StateError(f"cannot remove superseded state file {path}: {exc.strerror or exc}") from None


def _index_of(path: Path) -> int:
    match = _WORKER_FILE.fullmatch(path.name)
    assert match is not None, path
    return int(match.group(1))


class StateRecorder:
    """One worker's writer: before every step, where its robots' moves under way will end.

    ``record`` is the ticker's ``before_step`` hook (see the module docstring for why there).
    A step after which no robot is going anywhere new is not written again.
    """

    def __init__(self, path: Path, map_name: str, worker: int, drivers: Mapping[str, SimulatedDriver]):
        self.path, self.map_name, self.worker = path, map_name, worker
        self.drivers = dict(drivers)
        self.writes = 0
        self.write_seconds = 0.0
        self.max_write_seconds = 0.0
        self._written: dict[str, StoppingPoint] | None = None

    def record(self, step: int | None) -> None:
        points = {rid: d.stopping_point() for rid, d in self.drivers.items()}
        if points == self._written:
            return
        began = time.perf_counter()
        write_state_file(self.path, state_document(self.map_name, points, self.worker, step))
        took = time.perf_counter() - began
        self._written = points
        self.writes += 1
        self.write_seconds += took
        self.max_write_seconds = max(self.max_write_seconds, took)

    def stats(self) -> dict[str, Any]:
        mean = self.write_seconds / self.writes if self.writes else 0.0
        return {"writes": self.writes, "robots": len(self.drivers), "mean_write_ms": round(mean * 1000, 3),
                "max_write_ms": round(self.max_write_seconds * 1000, 3)}


# -- the folder: lock and reset -------------------------------------------------------------

class StateLock:
    """``DIR/lock``: shared by every process of the swarm using the folder, exclusive while one
    starts (it reads and lays out the files only when no process of another swarm runs)."""

    def __init__(self, folder: Path):
        try:
            folder.mkdir(parents=True, exist_ok=True)
            self._file = open(folder / LOCK_FILE, "a+b")
        except FileExistsError:
            raise StateError(f"--state {folder}: exists and is not a folder") from None
        except OSError as exc:
            raise StateError(f"--state {folder}: cannot use it as the state folder: {exc.strerror or exc}") from None
        self.folder = folder

    def exclusive(self, wait: float = LOCK_WAIT_SECONDS, say: Callable[[str], None] | None = None) -> None:
        deadline = time.monotonic() + wait
        told = False
        while True:
            try:
                fcntl.flock(self._file, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    raise StateError(f"state folder {self.folder} is in use by another chronofleet swarm "
                                     f"(still running, or its processes did not end within {wait:g} s)") from None
                if not told and say is not None:
                    say(f"state folder {self.folder} is in use; waiting up to {wait:g} s for its swarm to end")
                    told = True
                time.sleep(0.1)

    def shared(self) -> None:
        fcntl.flock(self._file, fcntl.LOCK_SH)

    def close(self) -> None:
        self._file.close()


def move_aside(folder: Path) -> Path:
    """Rename the state folder to ``<name>.reset-<time>`` (a number added if that exists)."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    target = folder.with_name(f"{folder.name}.reset-{stamp}")
    n = 1
    while target.exists():
        n += 1
        target = folder.with_name(f"{folder.name}.reset-{stamp}-{n}")
    try:
        folder.rename(target)
    except OSError as exc:
        raise StateError(f"--reset-state: cannot move {folder} aside to {target}: {exc.strerror or exc}") from None
    return target
