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
from typing import Any, Callable, Iterable

import numpy as np
import yaml
import zenoh

from chronofleet.connection import ConnectionSettings, Role, add_connection_options
from chronofleet.coordinator.errors import NoCoordinatorError, UsageError, no_coordinator_message
from chronofleet.shared import protocol
from chronofleet.shared.audit import audit_plan, format_report
from chronofleet.shared.graph import Graph
from chronofleet.shared.protocol import Keys, TaskRequest, TaskStatus

FINAL_STATES = ("done", "failed", "rejected")

ASK_AFTER_S = 5.0
"""Seconds without any status after which a following dispatcher asks for its unfinished tasks'."""
ASK_AT_MOST = 64
"""Tasks asked about at a time (a question each), so that a large dispatch does not flood the coordinator."""
ASK_TIMEOUT_S = 2.0


@dataclass
class TaskWatch:
    """One dispatched task: when it was put and when each state was first seen."""

    request: TaskRequest
    put_at: float = 0.0
    seen: dict[str, float] = field(default_factory=dict)
    reason: str = ""
    robot: str | None = None
    state: str = "sent"
    """The latest state heard of ("sent" before any): a task may go back from planned to accepted."""
    planned_arrival_step: int | None = None
    deferred: bool = False
    """The coordinator put the task off for its goal at least once (protocol.DEFERRED_REASON)."""

    @property
    def final(self) -> str | None:
        return next((s for s in FINAL_STATES if s in self.seen), None)

    def latency_ms(self, state: str) -> float | None:
        return None if state not in self.seen else 1000.0 * (self.seen[state] - self.put_at)


def tasks_from_file(path: str | Path) -> list[TaskRequest]:
    """A YAML/JSON list of ``{id, goal, robot?, priority?}`` (or ``{tasks: [...]}``)."""
    try:
        doc = yaml.safe_load(Path(path).read_text())
    except yaml.YAMLError as exc:
        raise UsageError(f"{path}: not a YAML or JSON list of tasks ({str(exc).splitlines()[0]})") from None
    items = doc.get("tasks") if isinstance(doc, dict) else doc
    if not isinstance(items, list):
        raise UsageError(f"{path}: expected a list of tasks (or a mapping with 'tasks:')")
    tasks = []
    for i, item in enumerate(items):
        if not isinstance(item, dict) or "id" not in item or "goal" not in item:
            raise UsageError(f"{path}: tasks[{i}] needs at least 'id' and 'goal'")
        tasks.append(TaskRequest(id=str(item["id"]), goal=str(item["goal"]),
                                 robot=None if item.get("robot") is None else str(item["robot"]),
                                 priority=int(item.get("priority", 0))))
    return tasks


def tasks_from_scen(path: str | Path, agents: int, robot_prefix: str) -> list[TaskRequest]:
    """Row i of a MovingAI scen becomes task ``scen-i``: robot ``<prefix>i`` to the row's goal."""
    from chronofleet.files.maps import load_scen

    return [TaskRequest(id=f"scen-{i}", goal=row.goal, robot=f"{robot_prefix}{i}")
            for i, row in enumerate(load_scen(path, agents))]


def random_tasks(graph: Graph, count: int, seed: int, prefix: str) -> list[TaskRequest]:
    """``count`` tasks to random nodes, for whichever robot is nearest and idle."""
    rng = np.random.default_rng(seed)
    nodes = list(graph.nodes)
    return [TaskRequest(id=f"{prefix}{i}", goal=nodes[int(rng.integers(len(nodes)))]) for i in range(count)]


class Dispatcher:
    """Puts tasks and follows their statuses on one client session."""

    def __init__(self, session: zenoh.Session, keys: Keys, where: str = ""):
        self.session = session
        self.keys = keys
        self.where = where
        """The endpoint the session reached, for the message when no coordinator answers there."""
        self.watches: dict[str, TaskWatch] = {}
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self.last_change = time.time()
        """When a status last came in (unix time): while statuses come, the fleet is working."""
        self.on_answer: Callable[[TaskStatus], None] | None = None
        """Called with every status :meth:`ask_unfinished` got back (a recorder that counts them)."""
        self._sub = session.declare_subscriber(keys.all_task_status, self._on_status)

    def close(self) -> None:
        self._sub.undeclare()

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            status = protocol.decode(TaskStatus, sample.payload.to_bytes())
        except protocol.ProtocolError:
            return
        self._take(status)

    def _take(self, status: TaskStatus) -> None:
        """What a status says of a watched task, heard on the key or asked for."""
        now = time.perf_counter()
        with self._changed:
            watch = self.watches.get(status.task_id)
            if watch is None:
                return
            watch.seen.setdefault(status.state, now)
            if watch.final is None or status.state in FINAL_STATES:
                watch.state = status.state
            if status.planned_arrival_step is not None:
                watch.planned_arrival_step = status.planned_arrival_step
            self.last_change = time.time()
            if status.reason:
                watch.reason = status.reason
                if status.state == "accepted" and status.reason.startswith(protocol.DEFERRED_REASON):
                    watch.deferred = True
            if status.robot:
                watch.robot = status.robot
            self._changed.notify_all()

    def query(self, key: str, timeout: float = 5.0) -> Any:
        for reply in self.session.get(key, timeout=timeout):
            if reply.ok is not None:
                return protocol.decode_document(reply.ok.payload.to_bytes(), limit=1 << 30)
            raise RuntimeError(f"{key}: {reply.err.payload.to_bytes().decode(errors='replace')}")
        raise NoCoordinatorError(no_coordinator_message(key, timeout, self.keys.fleet, self.where))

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
                seen = self.query(self.keys.status_summary, timeout=min(5.0, timeout))["robot_count"]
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
        end = time.time() + timeout
        return self.follow(lambda watches, last_change: end)

    def follow(self, deadline: Callable[[list[TaskWatch], float], float]) -> bool:
        """Block until every task has ended or the deadline has passed; True if all ended.

        ``deadline(watches, last_change)`` gives it in unix time and is asked again each time
        round, so it may move as statuses come in (:meth:`Patience.deadline`).  After
        :data:`ASK_AFTER_S` without any status, the unfinished tasks' statuses are asked for
        (:meth:`ask_unfinished`): a put can be missed, an answer to a question cannot."""
        asked = time.time()
        while True:
            with self._changed:
                if all(w.final for w in self.watches.values()):
                    return True
                left = deadline(list(self.watches.values()), self.last_change) - time.time()
                if left <= 0:
                    return False
                self._changed.wait(min(left, 0.5))
                quiet = time.time() - max(self.last_change, asked)
            if quiet >= ASK_AFTER_S:  # outside the lock: the answers' callbacks take it
                self.ask_unfinished()
                asked = time.time()

    def ask_unfinished(self, limit: int = ASK_AT_MOST) -> int:
        """Ask the coordinator for the status of up to ``limit`` unfinished tasks; how many it answered.

        A dispatcher misses a status when its session was down as it went out (the coordinator's
        router restarting) or when the coordinator was killed between committing a state and
        publishing it: then the state is on disk and nobody heard it.  The coordinator answers
        ``tasks/<id>/status`` with the task's state as it is now.
        """
        with self._lock:
            unfinished = [w.request.id for w in self.watches.values() if not w.final][:limit]
        asked = []  # every question goes out before any answer is awaited: at most one time-out in all
        for task_id in unfinished:
            try:
                asked.append(self.session.get(self.keys.task_status(task_id), timeout=ASK_TIMEOUT_S))
            except zenoh.ZError:
                break  # the session is down: ask the rest next time
        answered = 0
        for replies in asked:
            for reply in replies:
                if reply.ok is None:
                    continue
                try:
                    status = protocol.decode(TaskStatus, reply.ok.payload.to_bytes())
                except protocol.ProtocolError:
                    continue
                self._take(status)
                answered += 1
                if self.on_answer is not None:
                    self.on_answer(status)
        return answered

    def counts(self) -> dict[str, int]:
        """How many tasks are in each state now ("sent": put, no status heard yet)."""
        with self._lock:
            found: dict[str, int] = {}
            for w in self.watches.values():
                found[w.state] = found.get(w.state, 0) + 1
            return found


STATE_ORDER = ("sent", "accepted", "planned", "active", "done", "failed", "rejected")
"""The order tasks go through, for counts a person reads left to right."""


def counts_line(counts: dict[str, int]) -> str:
    """``3 accepted, 12 planned, 40 done``: the states in their order, those with no task left out."""
    known = [s for s in STATE_ORDER if counts.get(s)] + sorted(set(counts) - set(STATE_ORDER))
    return ", ".join(f"{counts[s]} {s}" for s in known)


@dataclass(frozen=True)
class Patience:
    """How long ``dispatch`` waits for its tasks when no ``--timeout`` is given.

    A fixed time-out is wrong for every fleet but one: the README's 500 tasks at 1 s steps ran
    past the old 120 s with a task due at step 177, while the demo's 0.2 s steps need a fraction
    of it.  The coordinator's clock says what is
    due when: each planned task has its arrival step.  So the dispatcher waits

    * while any task is planned or driving and its planned arrival, plus ``late_steps`` for
      robots running late, is still ahead;
    * and, for tasks still waiting for a robot (they have no arrival yet), while the fleet keeps
      changing: it gives up only once no status at all has come for ``idle_steps`` steps.
    """

    epoch: float
    step_seconds: float
    late_steps: int = 50
    """The coordinator's default progress time-out: a robot this late has stopped reporting."""
    idle_steps: int = 60
    idle_at_least_s: float = 30.0

    def idle_s(self) -> float:
        return max(self.idle_at_least_s, self.idle_steps * self.step_seconds)

    def deadline(self, watches: Iterable[TaskWatch], last_change: float) -> float:
        due = [self.epoch + (w.planned_arrival_step + self.late_steps) * self.step_seconds
               for w in watches if w.final is None and w.planned_arrival_step is not None
               and w.state in ("planned", "active")]
        return max([last_change + self.idle_s(), *due])

    def step_at(self, when: float) -> int:
        return max(0, int((when - self.epoch) // self.step_seconds))


NAMED_UNFINISHED = 20
"""Unfinished tasks on robots named one a line at the end of ``dispatch`` before "and N more"."""
NAMED_PER_STATE = 8
"""Ids named on the one line for the tasks still waiting in a state."""


def _steps(count: int) -> str:
    return f"{count} step" if count == 1 else f"{count} steps"


WAITING = {"sent": "sent, no status heard from the coordinator",
           "accepted": "accepted, waiting for a free robot (or for a path to its goal)"}
"""What a task not yet on a robot waits for: one line for all of them in that state."""


def unfinished_lines(watches: list[TaskWatch], now_step: int | None) -> list[str]:
    """What did not end: a line per task on a robot (its state, robot and planned arrival) and
    one line per state for the tasks still waiting for one, naming the first of them.

    "2 unfinished" alone leaves a person guessing whether the fleet is stuck or was merely not
    given enough time; the planned arrival against the current step tells those apart.
    """
    left = [w for w in watches if w.final is None]
    lines = []
    for state, what in WAITING.items():
        waiting = [w.request.id for w in left if w.state == state]
        if waiting:
            named = ", ".join(waiting[:NAMED_PER_STATE])
            more = f" and {len(waiting) - NAMED_PER_STATE} more" if len(waiting) > NAMED_PER_STATE else ""
            lines.append(f"  {len(waiting)} unfinished {what}: {named}{more}")
    driving = [w for w in left if w.state not in WAITING]
    for w in driving[:NAMED_UNFINISHED]:
        what = f"{w.state} on robot {w.robot or '?'}"
        if w.planned_arrival_step is not None:
            what += f", planned to arrive at step {w.planned_arrival_step}"
            if now_step is not None:
                gap = w.planned_arrival_step - now_step
                what += f" ({_steps(gap)} from now)" if gap > 0 else f" ({_steps(-gap)} late)" if gap < 0 else " (now)"
        lines.append(f"  unfinished {w.request.id} (goal {w.request.goal}): {what}")
    if len(driving) > NAMED_UNFINISHED:
        lines.append(f"  ... and {len(driving) - NAMED_UNFINISHED} more unfinished on robots")
    return lines


def fleet_line(status: dict[str, Any]) -> str:
    """The robots as the coordinator sees them, which says why tasks wait: none present, all busy."""
    robots = list(status.get("robots", {}).values())
    present = [r for r in robots if r.get("alive", True) and not r.get("silent")]
    idle = [r for r in present if r.get("idle")]
    return (f"  the coordinator knows {len(robots)} robot(s): {len(present)} present and reporting "
            f"({len(idle)} idle), {len(robots) - len(present)} lost or silent; {status.get('queued', 0)} task(s) queued")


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
    parser.add_argument("--timeout", type=float, default=None, metavar="SECONDS",
                        help="give up waiting for the tasks after this long (default: follow the coordinator's "
                             "clock: wait while a planned arrival, plus 50 steps, is ahead, and while statuses "
                             "keep coming; give up after 60 steps (at least 30 s) without any)")
    parser.add_argument("--quiet", action="store_true", help="no per-task lines")


def run_from_args(args) -> int:
    if args.timeout is not None and not args.timeout > 0:
        raise UsageError(f"--timeout must be a positive number of seconds, got {args.timeout:g}")
    if args.rate is not None and not args.rate > 0:
        raise UsageError(f"--rate must be a positive number of tasks per second, got {args.rate:g}")
    if args.random is not None and args.random < 1:
        raise UsageError(f"--random must be at least 1 task, got {args.random}")
    keys = Keys(args.fleet)
    connection = ConnectionSettings.from_args(args, Role.CLIENT)
    with connection.open() as session:
        dispatcher = Dispatcher(session, keys, where=", ".join(connection.endpoints()))
        try:
            return dispatch(args, dispatcher)
        finally:
            dispatcher.close()


def dispatch(args, dispatcher: Dispatcher) -> int:
    """Send the tasks, show their states while they run, explain the end, audit the timeline."""
    from chronofleet.coordinator.progress import ProgressReport, Snapshot

    keys = dispatcher.keys
    status = dispatcher.query(keys.status)  # no coordinator: one line on how to start one
    graph = dispatcher.map()
    if args.scen:
        if not args.agents:
            raise UsageError("--scen needs --agents K")
        tasks = tasks_from_scen(args.scen, args.agents, args.robot_prefix)
    elif args.tasks:
        tasks = tasks_from_file(args.tasks)
    else:
        prefix = args.id_prefix or f"task-{int(time.time())}-"
        tasks = random_tasks(graph, args.random, args.seed, prefix)
    patience = Patience(epoch=float(status["epoch"]), step_seconds=float(status["step_seconds"]))
    began = time.time()
    if args.timeout is None:
        deadline = patience.deadline
        how_long = (f"while planned arrivals are ahead and statuses come (steps of {patience.step_seconds:g} s; "
                    f"--timeout bounds it)")
    else:
        def deadline(watches: list[TaskWatch], last_change: float) -> float:
            return began + args.timeout
        how_long = f"at most {args.timeout:g} s (--timeout)"
    rate = f" at {args.rate:g}/s" if args.rate else ""
    print(f"dispatching {len(tasks)} task(s){rate} to fleet {keys.fleet!r} on map {graph.name!r}\n"
          f"  following them {how_long}", flush=True)

    def snapshot() -> Snapshot:
        counts = dispatcher.counts()
        ended = sum(counts.get(s, 0) for s in FINAL_STATES)
        unsent = len(tasks) - sum(counts.values())
        return Snapshot(ended, len(tasks), counts_line({"to send": unsent, **counts} if unsent else counts))

    with ProgressReport("tasks", snapshot):
        dispatcher.send(tasks, args.rate)
        finished = dispatcher.follow(deadline)
    stopped = time.time()
    watches = list(dispatcher.watches.values())
    if not args.quiet:
        for w in watches:
            lat = " ".join(f"{s} {w.latency_ms(s):.0f} ms" for s in ("accepted", "planned", "done")
                           if w.latency_ms(s) is not None)
            print(f"  {w.request.id:<16} {w.final or 'unfinished':<10} robot {w.robot or '-':<8} {lat}"
                  + (f"  ({w.reason})" if w.reason else ""))
    print(summarize(watches))
    if not finished:
        why = (f"--timeout {args.timeout:g} s passed" if args.timeout is not None else
               f"no status for {stopped - dispatcher.last_change:.0f} s and no planned arrival ahead")
        print(f"stopped waiting after {stopped - began:.0f} s ({why}), at step {patience.step_at(stopped)}:")
        for line in unfinished_lines(watches, patience.step_at(stopped)):
            print(line)
        print(fleet_line(dispatcher.query(keys.status)))
    try:
        timeline = dispatcher.query_with_retries(keys.timeline)
    except TimeoutError as exc:  # e.g. the coordinator restarted and is still coming back
        print(f"timeline: not audited: {exc}")
        return 3
    report = audit_plan(graph, timeline)
    print("timeline " + format_report(report))
    if not report.ok:
        return 1
    return 0 if finished and all(w.final == "done" for w in watches) else 3
