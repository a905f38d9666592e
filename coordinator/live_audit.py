"""``chronofleet audit --live``: watch a running fleet, then audit its plans and what it really did.

The planners are checked offline by ``chronofleet audit PLAN``; this checks the running system.
For a bounded time it listens, on one client session, to every robot's progress (one wildcard
subscriber: each callback subscriber costs a thread), every plan the coordinator sends and every
task status.  From the progress messages it rebuilds where each robot was at every step (a
robot's position persists between its reports), and at the end it asks the coordinator for its
reservation timeline.  Both go through the independent audit (:mod:`chronofleet.shared.audit`):

* the **timeline** says whether the coordinator's reservations from now on are conflict-free;
* the **executed** trajectories say whether the robots, with their delays, actually kept apart.

Exit code: 0 both clean, 1 either has findings, 2 a usage or connection problem.

``--record FILE`` keeps the run (map, plans, task statuses, executed trajectories and the final
timeline) as a ``chronofleet-run`` document (docs/formats.md, "Recorded runs"), which
``chronofleet audit RUN_FILE`` audits again later.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import msgpack
import zenoh

from chronofleet.connection import ConnectionSettings, Role, SessionError
from chronofleet.coordinator.errors import UsageError
from chronofleet.coordinator.dispatcher import Dispatcher
from chronofleet.files.plans import is_msgpack
from chronofleet.shared import protocol
from chronofleet.shared.audit import AuditReport, audit_plan, format_report
from chronofleet.shared.executed_track import ExecutedTrack
from chronofleet.shared.graph import Graph
from chronofleet.shared.plan import Plan, RobotPlan as PlannedPath, is_edge_position
from chronofleet.shared.protocol import Keys, Progress, RobotPlan, TaskStatus

RUN_FORMAT = "chronofleet-run"
RUN_VERSION = 1


# -- what was observed ----------------------------------------------------------------------

@dataclass
class Observed:
    """One robot's executed track, as far as its progress messages tell."""

    track: ExecutedTrack = field(default_factory=ExecutedTrack)
    messages: int = 0


@dataclass
class ExecutedSpan:
    """The part of a robot's track that the audit can check, and what had to be assumed.

    A track is cut to start and end on a node: seen first (or last) in the middle of a lane, the
    robot's departure (or arrival) step is unknown, and the audit would call a path that starts
    or ends on a lane malformed.  Steps before a robot's first node report, down to the run's
    first step, are filled with that node (``padded`` of them): the audit needs one common start.
    """

    robot: str
    first: int
    last: int
    padded: int = 0
    gaps: int = 0


class CoordinatorError(Exception):
    """The coordinator answered a query with an error, or not at all: exit code 2."""


def _query(helper: Dispatcher, key: str) -> Any:
    try:
        return helper.query(key)
    except (TimeoutError, RuntimeError) as exc:
        raise CoordinatorError(str(exc)) from None


class RunRecorder:
    """Collects progress, plans and task statuses from Zenoh's callback threads.

    Callbacks only decode and append under a lock (never block: a slow callback stalls every
    later sample of that session).  Messages that do not decode, or whose robot id disagrees
    with the key they came on, are counted and dropped: the key is the robot's identity.
    """

    def __init__(self, keys: Keys, clock: Callable[[], float] = time.time):
        self.keys = keys
        self.clock = clock
        self.robots: dict[str, Observed] = {}
        self.plans: list[dict[str, Any]] = []
        self.statuses: list[dict[str, Any]] = []
        self.rejected: dict[str, int] = {}
        self.started_at = clock()
        self._lock = threading.Lock()

    def _reject(self, reason: str) -> None:
        with self._lock:
            self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def _decode(self, cls: type[protocol.Message], sample: zenoh.Sample) -> Any:
        try:
            return protocol.decode(cls, sample.payload.to_bytes())
        except protocol.ProtocolError as err:
            self._reject(f"{cls.KIND}:{err.code}")
            return None

    def on_progress(self, sample: zenoh.Sample) -> None:
        msg = self._decode(Progress, sample)
        if msg is None:
            return
        if msg.robot != self.keys.robot_of(str(sample.key_expr)):
            self._reject("progress:wrong-robot")
            return
        self.add_progress(msg)

    def add_progress(self, msg: Progress) -> None:
        """Record one report; ``position`` is the exact place (a node or ``"u->v"``)."""
        with self._lock:
            observed = self.robots.setdefault(msg.robot, Observed())
            observed.messages += 1
            observed.track.add(msg.step, msg.position or msg.node)

    def on_plan(self, sample: zenoh.Sample) -> None:
        msg = self._decode(RobotPlan, sample)
        if msg is not None:
            with self._lock:
                self.plans.append({"received_at": self.clock(), "plan": msg.to_dict()})

    def on_status(self, sample: zenoh.Sample) -> None:
        msg = self._decode(TaskStatus, sample)
        if msg is not None:
            with self._lock:
                self.statuses.append({"received_at": self.clock(), "status": msg.to_dict()})

    def add_answer(self, status: TaskStatus) -> None:
        """A status asked for (``Dispatcher.ask_unfinished``) rather than heard on its key."""
        with self._lock:
            self.statuses.append({"received_at": self.clock(), "status": status.to_dict(), "asked": True})

    def messages(self) -> tuple[list[dict[str, Any]], list[dict[str, Any]], dict[str, int]]:
        """Copies of the plans, task statuses and drop counts (callbacks may still append)."""
        with self._lock:
            return list(self.plans), list(self.statuses), dict(self.rejected)

    @property
    def progress_messages(self) -> int:
        with self._lock:
            return sum(o.messages for o in self.robots.values())

    # -- executed trajectories --------------------------------------------------------------
    def spans(self) -> list[ExecutedSpan]:
        """Each robot's checkable span (see :class:`ExecutedSpan`), robots in id order."""
        with self._lock:
            spans = [_node_span(rid, o.track) for rid, o in sorted(self.robots.items())]
        spans = [s for s in spans if s is not None]
        start = min((s.first for s in spans), default=0)
        for span in spans:
            span.padded = span.first - start
        return spans

    def executed_document(self, map_name: str) -> dict[str, Any]:
        """The executed trajectories as a plan document, from the run's first step on."""
        spans = self.spans()
        start = min((s.first for s in spans), default=0)
        robots = []
        with self._lock:
            for span in spans:
                path = self.robots[span.robot].track.path(span.first, span.last)
                path = [path[0]] * span.padded + path  # not the track's own padding: it may be a lane
                robots.append(PlannedPath(span.robot, path[0], path[-1], path))
        stats = {"source": "chronofleet audit --live (robots' progress messages, one entry per step)",
                 "robots": len(robots), "progress_messages": self.progress_messages,
                 "observed": {s.robot: {"first_step": s.first, "last_step": s.last,
                                        "padded_steps": s.padded, "unreported_steps": s.gaps}
                              for s in spans}}
        return Plan(map=map_name, planner="executed", robots=robots, stats=stats, start_step=start).to_dict()


def _node_span(robot: str, track: ExecutedTrack) -> ExecutedSpan | None:
    """First and last step the robot stood on a node; None if it was never seen on one."""
    runs = track.runs
    on_node = [i for i, (_, position) in enumerate(runs) if not is_edge_position(position)]
    if not on_node or track.last_step is None:
        return None
    first = runs[on_node[0]][0]
    last_run = on_node[-1]
    last = track.last_step if last_run == len(runs) - 1 else runs[last_run + 1][0] - 1
    return ExecutedSpan(robot, first, last, gaps=track.gaps)


# -- the run document -----------------------------------------------------------------------

def run_document(recorder: RunRecorder, keys: Keys, graph: Graph, map_doc: dict[str, Any],
                 executed: dict[str, Any], timeline: dict[str, Any] | None) -> dict[str, Any]:
    """Everything needed to audit (and draw) the run again without the fleet."""
    plans, statuses, rejected = recorder.messages()
    return {"format": RUN_FORMAT, "version": RUN_VERSION, "fleet": keys.fleet,
            "started_at": recorder.started_at, "ended_at": recorder.clock(),
            "map": map_doc, "plans": plans, "task_statuses": statuses,
            "executed": executed, "timeline": timeline, "rejected": rejected}


def write_run(doc: dict[str, Any], path: str | Path) -> Path:
    """JSON, or msgpack when the name ends in ``.msgpack`` (as plan files)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if is_msgpack(path):
        path.write_bytes(msgpack.packb(doc, use_bin_type=True))
    else:
        path.write_text(json.dumps(doc) + "\n")
    return path


def is_run_document(doc: Any) -> bool:
    return isinstance(doc, dict) and doc.get("format") == RUN_FORMAT


def run_graph(doc: dict[str, Any]) -> Graph:
    """The map embedded in a run document (so ``audit RUN_FILE`` needs no ``--map``)."""
    try:
        return protocol.graph_from_document(doc["map"])
    except (KeyError, TypeError, ValueError) as exc:
        raise UsageError(f"the run file has no usable map ({type(exc).__name__}: {exc}); give --map") from None


def audit_run_document(graph: Graph, doc: dict[str, Any]) -> list[tuple[str, AuditReport]]:
    """Audit a run's timeline (when it has one) and its executed trajectories."""
    if doc.get("version") != RUN_VERSION:
        raise UsageError(f"run file version {doc.get('version')!r} is not supported (expected {RUN_VERSION})")
    reports = []
    if doc.get("timeline") is not None:
        reports.append(("timeline", audit_plan(graph, doc["timeline"])))
    reports.append(("executed", audit_plan(graph, doc.get("executed"))))
    return reports


def print_reports(reports: list[tuple[str, AuditReport]], out=sys.stdout) -> bool:
    """Print each report; True if all are clean.  Steps in findings count from start_step."""
    for label, report in reports:
        print(f"{label} {format_report(report)}", file=out)
        if not report.ok and report.start_step:
            print(f"  ({label} steps above count from start_step {report.start_step}: "
                  f"coordinator step = {report.start_step} + step)", file=out)
    return all(report.ok for _, report in reports)


# -- live -----------------------------------------------------------------------------------

class _StopFlag:
    """SIGINT/SIGTERM end the watch early but still audit and record what was seen."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> "_StopFlag":
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._previous[signum] = signal.signal(signum, self._on_signal)
        return self

    def _on_signal(self, signum, frame) -> None:
        self.event.set()

    def __exit__(self, *exc) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)


def _subscriptions(session: zenoh.Session, keys: Keys, recorder: RunRecorder) -> Iterator[Any]:
    yield session.declare_subscriber(keys.all_robots("progress"), recorder.on_progress)
    yield session.declare_subscriber(keys.all_robots("plan"), recorder.on_plan)
    yield session.declare_subscriber(keys.all_task_status, recorder.on_status)


def _observation_lines(recorder: RunRecorder, spans: list[ExecutedSpan]) -> list[str]:
    """What the executed audit rests on: robots seen, steps assumed, messages dropped."""
    lines = [f"observed {len(spans)} robot(s), {recorder.progress_messages} progress message(s), "
             f"{len(recorder.plans)} plan(s), {len(recorder.statuses)} task status(es)"]
    if not spans:
        lines.append("  no robot reported progress on a node: the executed audit has nothing to check")
    padded = [f"{s.robot} ({s.padded})" for s in spans if s.padded]
    if padded:
        lines.append("  first seen after the run's first step (assumed on their first node before): "
                     + ", ".join(padded))
    gaps = [f"{s.robot} ({s.gaps})" for s in spans if s.gaps]
    if gaps:
        lines.append("  steps without a report (assumed where last seen): " + ", ".join(gaps))
    if recorder.rejected:
        lines.append("  dropped messages: " + ", ".join(f"{k} {v}" for k, v in sorted(recorder.rejected.items())))
    return lines


def watch(args) -> int:
    """Watch for ``args.duration`` seconds (or until a signal), audit, record; the exit code."""
    keys = Keys(args.fleet)
    connection = ConnectionSettings.from_args(args, Role.CLIENT)
    endpoints = connection.endpoints()
    recorder = RunRecorder(keys)
    with connection.open() as session:
        helper = Dispatcher(session, keys, where=", ".join(endpoints))  # its query helpers; its status watch stays empty
        try:
            map_doc = _query(helper, keys.map)  # first: no coordinator means exit 2 now, not later
            graph = protocol.graph_from_document(map_doc)
            subscribers = list(_subscriptions(session, keys, recorder))
            print(f"live audit: fleet {keys.fleet!r} on map {graph.name!r} via {', '.join(endpoints)}, "
                  f"watching for {args.duration:g} s", flush=True)
            with _StopFlag() as stop:
                stop.event.wait(args.duration)
            for sub in subscribers:
                sub.undeclare()
            timeline_error = None
            try:
                timeline = _query(helper, keys.timeline)
            except CoordinatorError as exc:
                timeline, timeline_error = None, exc
        finally:
            helper.close()
    executed = recorder.executed_document(graph.name)
    for line in _observation_lines(recorder, recorder.spans()):
        print(line)
    if args.record:
        path = write_run(run_document(recorder, keys, graph, map_doc, executed, timeline), args.record)
        print(f"run recorded to {path}")
    ok = print_reports(audit_run_document(graph, {"version": RUN_VERSION, "timeline": timeline,
                                                  "executed": executed}))
    if timeline_error is not None:
        print(f"chronofleet audit: error: no timeline at the end ({timeline_error})", file=sys.stderr)
        return 2
    return 0 if ok else 1


def run_from_args(args) -> int:
    """``audit --live``: connection problems are exit 2 with one line, like bad input files."""
    if args.duration is None or args.duration <= 0:
        raise UsageError("--live needs --duration SECONDS > 0 (how long to watch the fleet)")
    try:
        return watch(args)
    except (zenoh.ZError, CoordinatorError, SessionError) as exc:
        print(f"chronofleet audit: error: {exc}", file=sys.stderr)
        return 2
