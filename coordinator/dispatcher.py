"""``chronofleet dispatch``: put tasks to a running coordinator, follow them, audit the timeline.

It is what a warehouse system (or a person testing one) does: send tasks on
``chronofleet/<fleet>/tasks`` at a chosen rate, watch ``tasks/<id>/status`` until every task has
ended (done, failed or rejected) or a time limit passes, print each task's latencies and a
summary, and finally ask the coordinator for its reservation timeline and check it with the
independent audit.  Exit code: 0 all done and the timeline is clean, 1 the audit found
conflicts, 3 some task did not finish.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
import zenoh

from connection import ConnectionSettings, Role, add_connection_options
from shared import protocol
from shared.audit import audit_plan, format_report
from shared.graph import Graph
from shared.protocol import Keys, TaskRequest, TaskStatus

FINAL_STATES = ("done", "failed", "rejected")


@dataclass
class TaskWatch:
    """One dispatched task: when it was put and when each state was first seen."""

    request: TaskRequest
    put_at: float = 0.0
    seen: dict[str, float] = field(default_factory=dict)
    reason: str = ""
    robot: str | None = None

    @property
    def final(self) -> str | None:
        return next((s for s in FINAL_STATES if s in self.seen), None)

    def latency_ms(self, state: str) -> float | None:
        return None if state not in self.seen else 1000.0 * (self.seen[state] - self.put_at)


def tasks_from_file(path: str | Path) -> list[TaskRequest]:
    """A YAML/JSON list of ``{id, goal, robot?, priority?}`` (or ``{tasks: [...]}``)."""
    doc = yaml.safe_load(Path(path).read_text())
    items = doc.get("tasks") if isinstance(doc, dict) else doc
    if not isinstance(items, list):
        raise ValueError(f"{path}: expected a list of tasks (or a mapping with 'tasks:')")
    tasks = []
    for i, item in enumerate(items):
        if not isinstance(item, dict) or "id" not in item or "goal" not in item:
            raise ValueError(f"{path}: tasks[{i}] needs at least 'id' and 'goal'")
        tasks.append(TaskRequest(id=str(item["id"]), goal=str(item["goal"]),
                                 robot=None if item.get("robot") is None else str(item["robot"]),
                                 priority=int(item.get("priority", 0))))
    return tasks


def tasks_from_scen(path: str | Path, agents: int, robot_prefix: str) -> list[TaskRequest]:
    """Row i of a MovingAI scen becomes task ``scen-i``: robot ``<prefix>i`` to the row's goal."""
    from files.maps import load_scen

    return [TaskRequest(id=f"scen-{i}", goal=row.goal, robot=f"{robot_prefix}{i}")
            for i, row in enumerate(load_scen(path, agents))]


def random_tasks(graph: Graph, count: int, seed: int, prefix: str) -> list[TaskRequest]:
    """``count`` tasks to random nodes, for whichever robot is nearest and idle."""
    rng = np.random.default_rng(seed)
    nodes = list(graph.nodes)
    return [TaskRequest(id=f"{prefix}{i}", goal=nodes[int(rng.integers(len(nodes)))]) for i in range(count)]


class Dispatcher:
    """Puts tasks and follows their statuses on one client session."""

    def __init__(self, session: zenoh.Session, keys: Keys):
        self.session = session
        self.keys = keys
        self.watches: dict[str, TaskWatch] = {}
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._sub = session.declare_subscriber(keys.all_task_status, self._on_status)

    def close(self) -> None:
        self._sub.undeclare()

    def _on_status(self, sample: zenoh.Sample) -> None:
        now = time.perf_counter()
        try:
            status = protocol.decode(TaskStatus, sample.payload.to_bytes())
        except protocol.ProtocolError:
            return
        with self._changed:
            watch = self.watches.get(status.task_id)
            if watch is None:
                return
            watch.seen.setdefault(status.state, now)
            if status.reason:
                watch.reason = status.reason
            if status.robot:
                watch.robot = status.robot
            self._changed.notify_all()

    def query(self, key: str, timeout: float = 5.0) -> Any:
        for reply in self.session.get(key, timeout=timeout):
            if reply.ok is not None:
                return protocol.decode_document(reply.ok.payload.to_bytes(), limit=1 << 30)
            raise RuntimeError(f"{key}: {reply.err.payload.to_bytes().decode(errors='replace')}")
        raise TimeoutError(f"no answer on {key} within {timeout} s: is the coordinator running?")

    def query_with_retries(self, key: str, attempts: int = 3, timeout: float = 5.0) -> Any:
        """:meth:`query`, asked again a few times, a second apart.

        After the coordinator restarts, a client that was connected before can get *zero
        replies at once* for a while, although the queryable is there again: a known bug of
        zenoh 1.10 (eclipse-zenoh/zenoh#2767, "Query immediately returns zero replies after
        queryable reconnect"; a second later the same query works).  Fresh sessions are not
        affected."""
        for attempt in range(attempts):
            try:
                return self.query(key, timeout=timeout)
            except TimeoutError:
                if attempt == attempts - 1:
                    raise
                time.sleep(1.0)
        raise AssertionError("unreachable")

    def wait_for_robots(self, count: int, timeout: float) -> int:
        """Poll the status until the coordinator knows ``count`` robots (or ``timeout`` passes);
        returns how many it knows."""
        deadline = time.monotonic() + timeout
        seen = 0
        while time.monotonic() < deadline:
            try:
                seen = len(self.query(self.keys.status, timeout=min(5.0, timeout))["robots"])
            except (TimeoutError, RuntimeError):
                seen = 0
            if seen >= count:
                break
            time.sleep(0.3)
        return seen

    def map(self) -> Graph:
        return protocol.graph_from_document(self.query(self.keys.map))

    def send(self, tasks: list[TaskRequest], rate: float | None) -> None:
        """Put every task, ``rate`` per second (as fast as possible if None)."""
        began = time.perf_counter()
        for i, task in enumerate(tasks):
            if rate:
                delay = began + i / rate - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
            with self._lock:
                self.watches[task.id] = TaskWatch(task, put_at=time.perf_counter())
            self.session.put(self.keys.tasks, protocol.encode(task))

    def wait(self, timeout: float) -> bool:
        """Block until every task has ended or ``timeout`` seconds pass; True if all ended."""
        deadline = time.perf_counter() + timeout
        with self._changed:
            while not all(w.final for w in self.watches.values()):
                left = deadline - time.perf_counter()
                if left <= 0:
                    return False
                self._changed.wait(min(left, 0.5))
        return True


def summarize(watches: list[TaskWatch]) -> str:
    lines = []
    finals: dict[str, int] = {}
    for w in watches:
        finals[w.final or "unfinished"] = finals.get(w.final or "unfinished", 0) + 1
    lines.append("tasks: " + ", ".join(f"{n} {s}" for s, n in sorted(finals.items())))
    for state in ("accepted", "planned", "done"):
        values = [v for v in (w.latency_ms(state) for w in watches) if v is not None]
        if values:
            p50, p99 = np.percentile(values, [50, 99])
            lines.append(f"  put -> {state:<8}: p50 {p50:8.1f} ms   p99 {p99:8.1f} ms   ({len(values)} tasks)")
    return "\n".join(lines)


def add_arguments(parser) -> None:
    add_connection_options(parser, Role.CLIENT)
    parser.add_argument("--fleet", default="default", help="fleet name (default: default)")
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--scen", help="MovingAI .scen: row i sends robot <prefix>i to the row's goal (with --agents)")
    what.add_argument("--tasks", help="YAML/JSON list of {id, goal, robot?, priority?}")
    what.add_argument("--random", type=int, metavar="N", help="N tasks to random nodes of the coordinator's map")
    parser.add_argument("--agents", type=int, help="with --scen: how many rows")
    parser.add_argument("--robot-prefix", default="r", help="with --scen: robot ids are PREFIX0, PREFIX1, ... (default r)")
    parser.add_argument("--seed", type=int, default=0, help="with --random: random seed (default 0)")
    parser.add_argument("--id-prefix", default=None, help="with --random: task id prefix (default: task-<time>-)")
    parser.add_argument("--rate", type=float, default=None, help="tasks per second (default: as fast as possible)")
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for tasks to end (default 120)")
    parser.add_argument("--quiet", action="store_true", help="no per-task lines")


def run_from_args(args) -> int:
    keys = Keys(args.fleet)
    with ConnectionSettings.from_args(args, Role.CLIENT).open() as session:
        dispatcher = Dispatcher(session, keys)
        try:
            graph = dispatcher.map()
            if args.scen:
                if not args.agents:
                    raise ValueError("--scen needs --agents K")
                tasks = tasks_from_scen(args.scen, args.agents, args.robot_prefix)
            elif args.tasks:
                tasks = tasks_from_file(args.tasks)
            else:
                prefix = args.id_prefix or f"task-{int(time.time())}-"
                tasks = random_tasks(graph, args.random, args.seed, prefix)
            print(f"dispatching {len(tasks)} task(s) to fleet {keys.fleet!r} on map {graph.name!r}")
            dispatcher.send(tasks, args.rate)
            finished = dispatcher.wait(args.timeout)
            watches = list(dispatcher.watches.values())
            if not args.quiet:
                for w in watches:
                    lat = " ".join(f"{s} {w.latency_ms(s):.0f} ms" for s in ("accepted", "planned", "done")
                                   if w.latency_ms(s) is not None)
                    print(f"  {w.request.id:<16} {w.final or 'unfinished':<10} robot {w.robot or '-':<8} {lat}"
                          + (f"  ({w.reason})" if w.reason else ""))
            print(summarize(watches))
            try:
                timeline = dispatcher.query_with_retries(keys.timeline)
            except TimeoutError as exc:  # e.g. the coordinator restarted and is still coming back
                print(f"timeline: not audited: {exc}")
                return 3
            report = audit_plan(graph, timeline)
            print("timeline " + format_report(report))
        finally:
            dispatcher.close()
    if not report.ok:
        return 1
    return 0 if finished and all(w.final == "done" for w in watches) else 3
