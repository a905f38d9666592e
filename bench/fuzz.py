"""``python -m chronofleet.bench.fuzz [--quick]``: hostile messages on every input while 20 robots work.

Issue 10's fuzz benchmark.  As separate processes on a free 127.0.0.1 port (the helpers of
``chronofleet demo`` start and stop them):

* the coordinator daemon (router mode, not durable) on ``maps/warehouse-small.yaml`` at 0.2 s
  steps, with ``--progress-timeout 25 --strand-after 5``: a robot that goes quiet has its task
  handed on after 5 s instead of 10, so that happens within a run of a minute;
* ``chronofleet swarm`` with ``--robots`` simulated robots and ``--record``: at the end it writes
  what every robot physically did, step by step (it is stopped with SIGTERM, never killed);
* in this process, on one client session:
  - a **dispatcher** (:class:`chronofleet.coordinator.dispatcher.Dispatcher` with the execution benchmark's
    :class:`~chronofleet.bench.execution.LifelongFeeder`) keeps one valid task per robot open;
  - a **hostile client** sends ``--messages`` hostile messages spread over every input: tasks
    (garbage, wrong types, huge integers, deep nesting, bad ids, unknown goals, duplicates ...),
    progress for the robots that work (garbage, and well-formed *forged* reports: another
    robot's current order with ``plan_index`` at its last index and ``node`` at its goal, read
    from the plans it hears on ``robots/*/plan``), progress for unknown robots and wildcard
    keys, announces (phantoms with and without a liveliness token, ids like ``*``), and queries
    to the four queryables (timeline, status, map, clock) and wildcard keys.

Then the feeder stops, the open valid tasks get time to finish, and the verdicts are taken:

1. **daemon alive**: it still answers its status query and exits 0 on SIGTERM;
2. **0 internal errors**: ``status.rejected["internal-error"]`` (a handler that raised) is 0;
3. **0 executed conflicts**: the swarm's recording audited with :mod:`chronofleet.shared.audit`;
4. **0 tasks done early**: a ``done`` status received at step D for a task robot R holds, while
   the recording shows R reaching the task's goal only after D (or never).  Sound in one
   direction: a genuine ``done`` is published after R reported being on the goal at some step
   s, and the recording has R on the goal at s <= D, so it is never flagged; a forged one is
   flagged unless R happened to pass its goal before D anyway (the check can miss, never
   invent).  The first arrival counts from two steps before the ``planned`` status (a robot
   may already stand on its goal);
5. **every valid task done**: every task the dispatcher put reaches ``done``.

What it deliberately does not send: a well-formed announce on a working robot's own key naming
that robot (an impersonation; only authentication stops it: deploy/README.md pins each robot's
session to its own keys with Zenoh's access control), and progress that makes a phantom drive
(a robot that does not exist but reports perfectly is indistinguishable from one that does).

Results: ``bench/results/fuzz.md`` and ``fuzz.json`` (``--quick``: ``fuzz-quick.*``), and a short
table on stdout.  The exit code is 0 only if every verdict holds.
"""

from __future__ import annotations

import argparse
import json
import math
import random
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import msgpack
import numpy as np
import zenoh
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from chronofleet.bench import MAPS_DIR, RESULTS_DIR, machine_description, markdown_table, run_command
from chronofleet.bench.execution import LifelongFeeder
from chronofleet.coordinator.local_fleet import LocalFleet, stop_process
from chronofleet.coordinator.dispatcher import Dispatcher
from chronofleet.files.maps import load_map
from chronofleet.files.plans import read_plan_document
from chronofleet.shared import protocol
from chronofleet.shared.audit import CONFLICT_KINDS, audit_plan, format_report
from chronofleet.shared.graph import Graph
from chronofleet.shared.protocol import Announce, Keys, Progress, RobotPlan, TaskStatus, encode

FLEET = "bench-fuzz"
BAD_IDS = ["*", "**", "$*", "a$*b", "a/b", "a b", "", "x" * 129, "t\n", "a?b", "a#b", "a@b", "nul\x00"]
KEY_WILDCARDS = ["*", "**", "a$*b"]
"""Id chunks that are valid Zenoh key syntax but wildcards (``$*`` alone is not canonical)."""
ALLOWED_REJECTIONS = ("internal-error",)


# -- what the run observes ------------------------------------------------------------------

@dataclass
class Seen:
    """One status as received: the wall time it arrived and the message."""

    at: float
    status: TaskStatus


class StatusLedger:
    """Every task status the coordinator publishes, with its arrival time (for the done-early
    check), including statuses that do not decode (a finding in itself)."""

    def __init__(self, session: zenoh.Session, keys: Keys):
        self._lock = threading.Lock()
        self.by_task: dict[str, list[Seen]] = {}
        self.undecodable = 0
        self._sub = session.declare_subscriber(keys.all_task_status, self._on_status)

    def _on_status(self, sample: zenoh.Sample) -> None:
        now = time.time()
        try:
            status = protocol.decode(TaskStatus, sample.payload.to_bytes())
        except protocol.ProtocolError:
            with self._lock:
                self.undecodable += 1
            return
        with self._lock:
            self.by_task.setdefault(status.task_id, []).append(Seen(now, status))

    def statuses(self, task_id: str) -> list[Seen]:
        with self._lock:
            return list(self.by_task.get(task_id, []))

    def final(self, task_id: str) -> str | None:
        """``done`` or ``failed``, else ``rejected`` unless it only answered a duplicate put."""
        states = [s.status for s in self.statuses(task_id)]
        for state in ("done", "failed"):
            if any(s.state == state for s in states):
                return state
        if any(s.state == "rejected" and "was already used" not in s.reason for s in states):
            return "rejected"
        return None

    def close(self) -> None:
        self._sub.undeclare()


@dataclass
class HeardPlan:
    plan: RobotPlan
    at: float
    released: int  # the highest released index heard for it (plan or Release messages)


class FleetWatch:
    """What the robots are told and what they say, as heard on ``robots/*/plan``, ``release`` and
    ``progress``: the latest plan of every robot with its release, and every robot's latest
    *genuine* progress (reports this benchmark forged itself are told apart by their bytes).

    Plans heard on a key whose id chunk is a wildcard (``robots/*/plan`` reaches every robot)
    are counted."""

    def __init__(self, session: zenoh.Session, keys: Keys):
        self.keys = keys
        self._lock = threading.Lock()
        self.latest: dict[str, HeardPlan] = {}
        self.progress: dict[str, Progress] = {}
        self.errors: dict[str, list[int]] = {}  # robot -> steps it began reporting "error" (a refused plan)
        self.ours: set[bytes] = set()
        self.wildcard_keys: Counter[str] = Counter()
        self._subs = [session.declare_subscriber(keys.all_robots("plan"), self._on_plan),
                      session.declare_subscriber(keys.all_robots("release"), self._on_release),
                      session.declare_subscriber(keys.all_robots("progress"), self._on_progress)]

    def _robot(self, sample: zenoh.Sample) -> str | None:
        key = str(sample.key_expr)
        chunk = key.split("/")[3] if key.count("/") == 4 else ""
        if "*" in chunk or "$" in chunk:  # told apart here, not by Keys.robot_of: this checks it
            with self._lock:
                self.wildcard_keys[key] += 1
            return None
        return self.keys.robot_of(key)

    def _on_plan(self, sample: zenoh.Sample) -> None:
        robot = self._robot(sample)
        try:
            plan = protocol.decode(RobotPlan, sample.payload.to_bytes(), limit=4 << 20)
        except protocol.ProtocolError:
            return
        if robot is not None:
            released = len(plan.path) - 1 if plan.released_index < 0 else plan.released_index
            with self._lock:
                self.latest[robot] = HeardPlan(plan, time.time(), released)

    def _on_release(self, sample: zenoh.Sample) -> None:
        robot = self._robot(sample)
        try:
            release = protocol.decode(protocol.Release, sample.payload.to_bytes())
        except protocol.ProtocolError:
            return
        with self._lock:
            heard = self.latest.get(robot or "")
            if heard is not None and (heard.plan.order_id, heard.plan.order_update_id) == \
                    (release.order_id, release.order_update_id):
                heard.released = max(heard.released, release.released_index)

    def _on_progress(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        with self._lock:
            if data in self.ours:
                return
        robot = self.keys.robot_of(str(sample.key_expr))
        try:
            report = protocol.decode(Progress, data)
        except protocol.ProtocolError:
            return
        if robot is not None and report.robot == robot:
            with self._lock:
                before = self.progress.get(robot)
                if report.state == "error" and (before is None or before.state != "error"):
                    self.errors.setdefault(robot, []).append(report.step)
                self.progress[robot] = report

    def mark_ours(self, payload: bytes) -> None:
        with self._lock:
            self.ours.add(payload)

    def snapshot(self) -> tuple[dict[str, HeardPlan], dict[str, Progress]]:
        with self._lock:
            return ({k: HeardPlan(v.plan, v.at, v.released) for k, v in self.latest.items()}, dict(self.progress))

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


@dataclass
class Clock:
    """The coordinator's clock as its clock queryable gave it."""

    epoch: float
    step_seconds: float

    def step_at(self, wall: float) -> int:
        return max(0, math.floor((wall - self.epoch) / self.step_seconds))

    def now(self) -> int:
        return self.step_at(time.time())


@dataclass
class QueryOutcome:
    ok: int = 0
    err: int = 0
    none: int = 0
    bad_reply: int = 0


# -- the hostile client ---------------------------------------------------------------------

@dataclass
class Sent:
    """One hostile message, kept to find which message caused what in the daemon's log."""

    n: int
    at: float
    category: str
    kind: str
    key: str
    payload: str  # a short repr


@dataclass
class Forgery:
    """A well-formed progress report for another robot's current order, claiming it finished."""

    at: float
    step: int
    robot: str
    order_id: str
    plan_index: int
    node: str
    due_step: int  # when the plan has the robot on that node


class HostileClient:
    """Sends hostile messages on every input of the coordinator, at a steady rate.

    Categories and their share: tasks 30 %, progress for working robots 25 % (a third of it
    forged completions), progress for unknown robots and wildcard keys 10 %, announces 15 %,
    queries 20 %.  Every kind inside a category is drawn uniformly.
    """

    WEIGHTS = {"task": 30, "progress": 25, "stranger": 10, "announce": 15, "query": 20}
    KINDS = {
        "task": ["garbage-bytes", "garbage-json", "not-a-map", "wrong-type", "missing-field", "unknown-field",
                 "bad-version", "huge-int", "out-of-range", "deep-json", "deep-msgpack", "long-string", "long-list",
                 "many-fields", "non-finite", "bad-id", "bad-robot-id", "unknown-goal", "unknown-robot",
                 "reserved-id", "duplicate-id", "too-large", "surrogate", "binary-values"],
        "progress": ["forged-finish"] * 6 + ["forged-jump", "forged-position", "forged-position", "garbage",
                                             "wrong-type", "huge-step", "out-of-range", "unknown-node", "wrong-robot",
                                             "stale-step", "future-step", "deep", "long-string", "old-order"],
        "stranger": ["ghost", "ghost", "wildcard-key", "wildcard-key", "dollar-key", "wildcard-names-robot"],
        "announce": ["phantom-token", "phantom-no-token", "wildcard-id", "wildcard-id", "taken-node",
                     "unknown-node", "wrong-robot", "garbage", "empty", "bad-fields", "deep", "huge-heading"],
        "query": ["plain", "garbage-payload", "parameters", "wildcard"],
    }
    """The kinds of message of each category (a kind listed twice is drawn twice as often)."""

    def __init__(self, session: zenoh.Session, keys: Keys, graph: Graph, rng: random.Random, clock: Clock,
                 plans: FleetWatch, dispatcher: Dispatcher, robots: list[str], phantom_nodes: list[str],
                 categories: tuple[str, ...] = tuple(WEIGHTS), kinds: tuple[str, ...] = ()):
        self.session = session
        self.keys = keys
        self.graph = graph
        self.nodes = list(graph.nodes)
        self.rng = rng
        self.clock = clock
        self.plans = plans
        self.dispatcher = dispatcher
        self.robots = robots
        self.phantom_nodes = phantom_nodes
        # only these kinds, if given (to find which kind of message causes what)
        self.kinds = {c: [k for k in ks if not kinds or k in kinds] for c, ks in self.KINDS.items() if c in categories}
        self.sent: list[Sent] = []
        self.counts: Counter[tuple[str, str]] = Counter()
        self.forgeries: list[Forgery] = []
        self.queries: dict[str, QueryOutcome] = {}
        self.announce_answers: Counter[str] = Counter()
        self.tokens: dict[int, Any] = {}  # phantom spot -> its liveliness token
        self._forged_orders: set[tuple[str, str, int]] = set()
        self._lock = threading.Lock()
        self._pending = 0
        self._n = 0

    # -- plumbing
    def _log(self, category: str, kind: str, key: str, payload: bytes | None) -> None:
        self._n += 1
        shown = "" if payload is None else repr(payload[:80])
        if payload is not None and len(payload) > 80:
            shown += f"... ({len(payload)} bytes)"
        self.sent.append(Sent(self._n, time.time(), category, kind, key, shown))
        self.counts[(category, kind)] += 1

    def _put(self, category: str, kind: str, key: str, payload: bytes) -> None:
        self._log(category, kind, key, payload)
        self.session.put(key, payload)

    def _get(self, category: str, kind: str, key: str, payload: bytes | None,
             on_ok: Callable[[bytes], None] | None = None) -> None:
        """A query that does not block this thread: replies are counted as they come."""
        self._log(category, kind, key, payload)
        outcome = self.queries.setdefault(f"{category}/{kind}", QueryOutcome())
        replies: list[int] = []

        def on_reply(reply: zenoh.Reply) -> None:
            with self._lock:
                if reply.ok is not None:
                    outcome.ok += 1
                    replies.append(1)
                    if on_ok is not None:
                        try:
                            on_ok(reply.ok.payload.to_bytes())
                        except protocol.ProtocolError:
                            outcome.bad_reply += 1
                else:
                    outcome.err += 1
                    replies.append(0)

        def on_done() -> None:
            with self._lock:
                if not replies:
                    outcome.none += 1
                self._pending -= 1

        with self._lock:
            self._pending += 1
        kwargs = {} if payload is None else {"payload": payload}
        self.session.get(key, zenoh.handlers.Callback(on_reply, on_done), timeout=5.0, **kwargs)

    def wait_for_replies(self, timeout: float) -> int:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if self._pending <= 0:
                    return 0
            time.sleep(0.1)
        with self._lock:
            return self._pending

    def run(self, count: int, rate: float) -> None:
        began = time.monotonic()
        categories = [c for c in self.WEIGHTS if self.kinds.get(c)]
        weights = [self.WEIGHTS[c] for c in categories]
        for i in range(count):
            delay = began + i / rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            if not categories:  # the control run: the same schedule, nothing sent
                continue
            category = self.rng.choices(categories, weights)[0]
            try:
                getattr(self, f"_{category}")(i)
            except zenoh.ZError as exc:  # a key Zenoh itself refuses: not sent, counted as such
                self.counts[(category, f"refused-by-zenoh: {str(exc)[:60]}")] += 1

    # -- random material
    def _pick(self, category: str) -> str:
        return self.rng.choice(self.kinds[category])

    def _pack(self, doc: Any) -> bytes:
        """msgpack or JSON, at random (JSON only where it can carry the value)."""
        if self.rng.random() < 0.5:
            try:
                return json.dumps(doc).encode("utf-8", "surrogatepass")
            except (TypeError, ValueError):
                pass
        return msgpack.packb(doc, use_bin_type=True)

    def _node(self) -> str:
        return self.rng.choice(self.nodes)

    def _deep(self, depth: int, json_form: bool) -> bytes:
        if json_form:
            return b'{"id": "deep", "goal": ' + b"[" * depth + b"]" * depth + b"}"
        return b"\x82\xa2id\xa4deep\xa4goal" + b"\x91" * depth + b"\xc0"

    # -- 1. tasks
    def _task(self, i: int) -> None:
        r, hid = self.rng, f"h{i}"
        kind = self._pick("task")
        node = self._node()
        if kind == "garbage-bytes":
            payload = r.randbytes(r.randint(0, 300))
        elif kind == "garbage-json":
            payload = b"{" + bytes(r.randint(32, 126) for _ in range(r.randint(0, 200)))
        elif kind == "not-a-map":
            payload = r.choice([msgpack.packb([hid, node]), b"[1, 2]", msgpack.packb("task"), msgpack.packb(7),
                                b"null", msgpack.packb(None)])
        elif kind == "wrong-type":
            field_name, value = r.choice([("goal", 5), ("id", 7), ("priority", "high"), ("robot", ["r"]),
                                          ("priority", 1.5), ("priority", True), ("goal", None), ("goal", {"x": 1})])
            doc = {"id": hid, "goal": node, field_name: value}
            payload = self._pack(doc)
        elif kind == "missing-field":
            payload = self._pack(r.choice([{"id": hid}, {"goal": node}, {}]))
        elif kind == "unknown-field":
            payload = self._pack({"id": hid, "goal": node, r.choice(["colour", "Goal", "robot_id", ""]): 1})
        elif kind == "bad-version":
            payload = self._pack({"id": hid, "goal": node, "version": r.choice([2, 0, "1", None, 1.5])})
        elif kind == "huge-int":
            digits = r.choice([20, 25, 4_301, 10_000, 50_000])
            payload = b'{"id": "' + hid.encode() + b'", "goal": "' + node.encode() + b'", "priority": ' \
                + r.choice([b"", b"-"]) + b"9" * digits + b"}" if r.random() < 0.7 \
                else msgpack.packb({"id": hid, "goal": node, "priority": r.choice([2**64 - 1, 2**63])})
        elif kind == "out-of-range":
            payload = self._pack({"id": hid, "goal": node, **r.choice([{"priority": 2**40}, {"priority": -(2**40)},
                                                                        {"header_id": -1}])})
        elif kind == "deep-json":
            payload = self._deep(r.choice([5, 50, 999, 1_001, 5_000, 20_000]), True)
        elif kind == "deep-msgpack":
            payload = self._deep(r.choice([5, 50, 1_024, 5_000, 20_000]), False)
        elif kind == "long-string":
            payload = self._pack(r.choice([{"id": hid, "goal": "x" * r.randint(4_097, 30_000)},
                                           {"id": "i" * r.randint(129, 1_000), "goal": node}]))
        elif kind == "long-list":
            payload = self._pack({"id": hid, "goal": [node] * r.randint(1_025, 5_000)})
        elif kind == "many-fields":
            payload = self._pack({"id": hid, "goal": node, **{f"f{k}": k for k in range(r.randint(65, 2_000))}})
        elif kind == "non-finite":
            payload = r.choice([b'{"id": "' + hid.encode() + b'", "goal": "1,1", "priority": NaN}',
                                b'{"id": "' + hid.encode() + b'", "goal": "1,1", "priority": 1e999}',
                                msgpack.packb({"id": hid, "goal": node, "priority": float("nan")})])
        elif kind == "bad-id":
            payload = self._pack({"id": r.choice(BAD_IDS), "goal": node})
        elif kind == "bad-robot-id":
            payload = self._pack({"id": hid, "goal": node, "robot": r.choice(BAD_IDS)})
        elif kind == "unknown-goal":
            payload = self._pack({"id": hid, "goal": r.choice(["99,99", "", "0,0->1,0", "-1,0", "zzz", "1,1 "])})
        elif kind == "unknown-robot":
            payload = self._pack({"id": hid, "goal": node, "robot": f"ghost-{i}"})
        elif kind == "reserved-id":
            payload = self._pack({"id": f"aside-{i}", "goal": node})
        elif kind == "duplicate-id":
            accepted = [t for t, w in list(self.dispatcher.watches.items()) if "accepted" in w.seen]
            payload = self._pack({"id": r.choice(accepted) if accepted else hid, "goal": node})
            if not accepted:
                kind = "duplicate-id (none yet: a fresh valid-looking id)"
                payload = self._pack({"id": hid, "goal": "99,99"})
        elif kind == "too-large":
            payload = b'{"id": "' + hid.encode() + b'", "goal": "1,1", "pad": "' + b"x" * 70_000 + b'"}'
        elif kind == "surrogate":
            payload = b'{"id": "' + hid.encode() + b'", "goal": "\\ud800"}'
        else:  # binary-values: bytes keys, bin and extension values, timestamps
            payload = r.choice([msgpack.packb({"id": hid, "goal": node, b"bin-key": 1}, use_bin_type=True),
                                msgpack.packb({"id": hid, "goal": node.encode()}, use_bin_type=True),
                                msgpack.packb({"id": hid, "goal": msgpack.ExtType(5, b"x")}),
                                b"\x82\xa2id\xa2h0\xa4goal\xd6\xff\x00\x00\x00\x01"])
        self._put("task", kind, self.keys.tasks, payload)

    # -- 2. progress for the robots that work
    def _progress(self, i: int) -> None:
        r = self.rng
        kind = self._pick("progress")
        robot = r.choice(self.robots)
        now = self.clock.now()
        if kind.startswith("forged"):
            if self._forge(kind, now):
                return
            kind = f"{kind} (no plan to forge: stale report)"
            payload = encode(Progress(robot=robot, step=now, node=self._node()))
        elif kind == "garbage":
            payload = r.randbytes(r.randint(0, 200))
        elif kind == "wrong-type":
            payload = msgpack.packb(r.choice([{"robot": robot, "step": "now", "node": "1,1"},
                                              {"robot": robot, "step": now, "node": 11},
                                              {"robot": robot, "step": now, "node": "1,1", "plan_index": "last"},
                                              {"robot": robot, "step": now, "node": "1,1", "heading": "north"}]))
        elif kind == "huge-step":
            payload = msgpack.packb({"robot": robot, "step": r.choice([2**63 - 1, 2**64 - 1, 2**63]), "node": "1,1"})
        elif kind == "out-of-range":
            payload = msgpack.packb(r.choice([{"robot": robot, "step": -1, "node": "1,1"},
                                              {"robot": robot, "step": 2**41, "node": "1,1"},
                                              {"robot": robot, "step": now, "node": "1,1", "plan_index": -7},
                                              {"robot": robot, "step": now, "node": "1,1", "plan_index": 2**40}]))
        elif kind == "unknown-node":
            payload = encode(Progress(robot=robot, step=now, node=r.choice(["99,99", "", "0,0->1,0"])))
        elif kind == "wrong-robot":
            payload = encode(Progress(robot=r.choice([x for x in self.robots if x != robot] or [robot]), step=now,
                                      node=self._node()))
        elif kind == "stale-step":
            payload = encode(Progress(robot=robot, step=max(0, now - r.randint(100, 5_000)), node=self._node()))
        elif kind == "future-step":
            payload = encode(Progress(robot=robot, step=now + r.randint(100, 100_000), node=self._node()))
        elif kind == "deep":
            payload = b"\x83\xa5robot" + msgpack.packb(robot) + b"\xa4step" + msgpack.packb(now) + b"\xa4node" \
                + b"\x91" * r.choice([10, 2_000]) + b"\xc0"
        elif kind == "long-string":
            payload = msgpack.packb({"robot": robot, "step": now, "node": "n" * r.randint(4_097, 20_000)})
        else:  # old-order: a well-formed report naming an order the robot no longer has
            payload = encode(Progress(robot=robot, step=now, node=self._node(), order_id=f"old-{i}", plan_index=0))
        self.plans.mark_ours(payload)
        self._put("progress", kind, self.keys.robot(robot, "progress"), payload)

    def _forge(self, kind: str, now: int) -> bool:
        """A well-formed report for a robot's current order that it did not send.

        A forged completion prefers a robot whose whole plan is released while it is not on its
        goal yet (the coordinator caps ``plan_index`` at the release, so only then can a lie
        finish the task); otherwise any robot still driving, whose progress jumps to its release.
        """
        plans, genuine = self.plans.snapshot()
        driving = sorted((rid, h) for rid, h in plans.items()
                         if rid in self.robots and h.plan.start_step + len(h.plan.path) - 1 >= now - 30
                         and (rid not in genuine or genuine[rid].order_id != h.plan.order_id
                              or (genuine[rid].plan_index or 0) < len(h.plan.path) - 1))
        if not driving:
            return False
        if kind == "forged-finish":
            ripe = [(rid, h) for rid, h in driving if h.released >= len(h.plan.path) - 1]
            robot, heard = self.rng.choice(ripe or driving)
        else:
            robot, heard = self.rng.choice(driving)
        plan, last = heard.plan, len(heard.plan.path) - 1
        if kind == "forged-finish":
            index, node = last, plan.path[-1]
        elif kind == "forged-jump":
            index = min(last, max(heard.released, 0) + self.rng.randint(1, 6))
            node = plan.path[index].split("->")[0]
        else:  # forged-position: its order, somewhere else on the map
            index, node = None, self._node()
        report = Progress(robot=robot, step=now, node=node, state="arrived" if index == last else "driving",
                          order_id=plan.order_id, position=node, plan_index=index,
                          released_index=None if index is None else max(heard.released, index))
        if index == last:
            self.forgeries.append(Forgery(time.time(), now, robot, plan.order_id, index, node,
                                          plan.start_step + last))
        payload = encode(report)
        self.plans.mark_ours(payload)
        self._put("progress", kind, self.keys.robot(robot, "progress"), payload)
        return True

    # -- 3. progress for robots that do not exist, and on wildcard keys
    def _stranger(self, i: int) -> None:
        r = self.rng
        now = self.clock.now()
        kind = self._pick("stranger")
        if kind == "ghost":
            ghost = f"ghost-{r.randint(0, 50)}"
            self._put("stranger", kind, self.keys.robot(ghost, "progress"),
                      encode(Progress(robot=ghost, step=now, node=self._node(), order_id=f"h{i}", plan_index=3)))
            return
        chunk = {"wildcard-key": r.choice(["*", "**"]), "dollar-key": "a$*b",
                 "wildcard-names-robot": r.choice(KEY_WILDCARDS)}[kind]
        named = r.choice(self.robots) if kind == "wildcard-names-robot" else chunk
        payload = msgpack.packb({"robot": named, "step": now, "node": self._node(), "plan_index": 0,
                                 "order_id": f"h{i}"})
        self._put("stranger", kind, f"{self.keys.prefix}/robots/{chunk}/progress", payload)

    # -- 4. announces
    def _announce(self, i: int) -> None:
        r = self.rng
        kind = self._pick("announce")
        key_id, doc_id, node = f"new-{i}", f"new-{i}", self._node()
        payload: bytes | None
        if kind in ("phantom-token", "phantom-no-token") and self.phantom_nodes:
            # even spots for phantoms that hold a liveliness token, odd ones for those without
            slot = r.randrange(0 if kind == "phantom-token" else 1, len(self.phantom_nodes), 2) \
                if len(self.phantom_nodes) > 1 else 0
            node = self.phantom_nodes[slot]
            key_id = doc_id = f"phantom-{slot}" if kind == "phantom-token" else f"tokenless-{slot}"
            if kind == "phantom-token" and slot not in self.tokens:
                self.tokens[slot] = self.session.liveliness().declare_token(self.keys.robot(key_id, "alive"))
            payload = encode(Announce(robot=doc_id, node=node))
        elif kind == "wildcard-id":
            key_id = doc_id = r.choice(KEY_WILDCARDS)
            node = r.choice(self.phantom_nodes or self.nodes)
            payload = msgpack.packb({"robot": doc_id, "node": node})
        elif kind == "taken-node":  # where a working robot says it stands
            genuine = self.plans.snapshot()[1]
            node = genuine[r.choice(sorted(genuine))].node if genuine else self._node()
            payload = encode(Announce(robot=doc_id, node=node))
        elif kind == "unknown-node":
            payload = encode(Announce(robot=doc_id, node=r.choice(["99,99", "", "0,0->1,0"])))
        elif kind == "wrong-robot":  # on a working robot's key, naming someone else
            key_id = r.choice(self.robots)
            payload = encode(Announce(robot=f"new-{i}", node=node))
        elif kind == "garbage":
            key_id = r.choice([key_id, r.choice(self.robots)])
            payload = r.randbytes(r.randint(1, 200))
        elif kind == "empty":
            key_id = r.choice([key_id, r.choice(self.robots)])
            payload = None
        elif kind == "bad-fields":
            payload = msgpack.packb(r.choice([{"robot": doc_id}, {"robot": doc_id, "node": 5},
                                              {"robot": doc_id, "node": node, "heading": "east"},
                                              {"robot": doc_id, "node": node, "extra": 1}]))
        elif kind == "deep":
            payload = b"\x82\xa5robot" + msgpack.packb(doc_id) + b"\xa4node" + b"\x91" * r.choice([6, 3_000]) + b"\xc0"
        else:  # huge-heading
            payload = msgpack.packb({"robot": doc_id, "node": node,
                                     "heading": r.choice([float("nan"), float("inf"), 2**64 - 1])})
        key = f"{self.keys.prefix}/robots/{key_id}/announce"

        def answer(data: bytes) -> None:
            reply = protocol.decode(protocol.AnnounceReply, data)
            self.announce_answers["accepted" if reply.ok else (reply.reason.split(":")[0] if ":" in reply.reason[:20]
                                                               else reply.reason.split(" ")[0])] += 1
            self.announce_answers[f"{kind}: {'accepted' if reply.ok else 'refused'}"] += 1
        self._get("announce", kind, key, payload, on_ok=answer)

    # -- 5. the queryables
    def _query(self, i: int) -> None:
        r = self.rng
        leaf = r.choice(["timeline", "status", "map", "clock"])
        kind = self._pick("query")
        key = f"{self.keys.prefix}/{leaf}"
        payload = None
        if kind == "garbage-payload":
            payload = r.randbytes(r.randint(1, 2_000))
        elif kind == "parameters":
            key += "?" + r.choice(["x=1", "since=-5", "step=99999999999999999999", "a;b;c", "_time=[..]", "=" * 20])
        elif kind == "wildcard":
            pattern = r.choice(["*", "**", "robots/*/*", "robots/**"])
            key = f"{self.keys.prefix}/{pattern}"
            payload = r.choice([None, r.randbytes(r.randint(1, 100))])
            leaf = f"wildcard {pattern}"

        def check(data: bytes) -> None:
            protocol.decode_document(data, limit=1 << 30)
        self._get("query", leaf if kind == "wildcard" else f"{leaf} {kind}", key, payload, on_ok=check)


# -- the map: where phantoms may stand ------------------------------------------------------

def phantom_nodes(graph: Graph, count: int, avoid: set[str], rng: random.Random) -> list[str]:
    """``count`` nodes with four neighbours (open floor) whose removal keeps the rest of the map
    strongly connected, so phantoms parked on them cut no robot off from any goal."""
    compiled = graph.compile()
    index = compiled.node_index
    candidates = [n for n in graph.nodes if n not in avoid and len(compiled.out_edges[index[n]]) >= 4]
    rng.shuffle(candidates)
    chosen: list[str] = []
    for n in candidates:
        if len(chosen) == count:
            break
        keep = np.ones(compiled.node_count, dtype=bool)
        for c in chosen + [n]:
            keep[index[c]] = False
        mask = keep[compiled.edge_source] & keep[compiled.edge_target]
        adjacency = csr_matrix((np.ones(int(mask.sum())), (compiled.edge_source[mask], compiled.edge_target[mask])),
                               shape=(compiled.node_count,) * 2)
        labels = connected_components(adjacency, directed=True, connection="strong")[1]
        if len(set(labels[keep])) == 1:
            chosen.append(n)
    return chosen


# -- one run --------------------------------------------------------------------------------

@dataclass
class FuzzSettings:
    seed: int = 1
    messages: int = 10_000
    robots: int = 20
    rate: float = 150.0
    step_seconds: float = 0.2
    phantoms: int = 6
    drain_seconds: float = 60.0
    map: Path = MAPS_DIR / "warehouse-small.yaml"
    workdir: Path | None = None
    quick: bool = False
    categories: tuple[str, ...] = tuple(HostileClient.WEIGHTS)
    """Which inputs to attack (all by default; none: a control run, same schedule, nothing sent)."""
    kinds: tuple[str, ...] = ()
    """Only these kinds of message (all kinds by default)."""

    @classmethod
    def quick_run(cls, seed: int = 1, workdir: Path | None = None) -> "FuzzSettings":
        return cls(seed=seed, messages=2_000, robots=20, rate=160.0, phantoms=3, drain_seconds=20.0,
                   workdir=workdir, quick=True)


@dataclass
class FuzzResult:
    settings: dict[str, Any]
    commands: list[str] = field(default_factory=list)
    verdicts: dict[str, bool] = field(default_factory=dict)
    announced: int = 0
    robot_ids: list[str] = field(default_factory=list)
    hostile_sent: int = 0
    hostile_by_kind: dict[str, int] = field(default_factory=dict)
    hostile_seconds: float = 0.0
    queries: dict[str, dict[str, int]] = field(default_factory=dict)
    queries_unanswered_at_end: int = 0
    announce_answers: dict[str, int] = field(default_factory=dict)
    forgeries: int = 0
    forged_orders: int = 0
    daemon_alive: bool = False
    daemon_exit: int | None = None
    status_end: dict[str, Any] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)
    internal_errors: int = 0
    log_events: dict[str, int] = field(default_factory=dict)
    log_errors: list[dict[str, Any]] = field(default_factory=list)
    tracebacks: list[dict[str, Any]] = field(default_factory=list)
    robot_events: dict[str, list[str]] = field(default_factory=dict)  # silent / stranded, from the log
    plan_refusals: dict[str, list[int]] = field(default_factory=dict)  # robot -> steps it reported "error"
    executed_conflicts: int | None = None
    executed_findings: dict[str, int] = field(default_factory=dict)
    executed_report: str = ""
    executed_start_step: int = 0
    conflicts: list[dict[str, Any]] = field(default_factory=list)
    timeline_conflicts: int | None = None
    valid_put: int = 0
    valid_done: int = 0
    valid_not_done: list[dict[str, Any]] = field(default_factory=list)
    done_early: list[dict[str, Any]] = field(default_factory=list)
    done_checked: int = 0
    done_twice: list[str] = field(default_factory=list)
    done_by_robots_without_track: list[dict[str, Any]] = field(default_factory=list)
    accepted_hostile: list[str] = field(default_factory=list)
    plans_on_wildcard_keys: dict[str, int] = field(default_factory=dict)
    undecodable_statuses: int = 0
    swarm: dict[str, Any] = field(default_factory=dict)
    swarm_exit: int | None = None
    swarm_tail: str = ""
    wall_seconds: float = 0.0
    error: str = ""

    @property
    def ok(self) -> bool:
        return bool(self.verdicts) and all(self.verdicts.values()) and not self.error


def run(settings: FuzzSettings) -> FuzzResult:
    """Start daemon and swarm, fuzz while tasks flow, drain, stop, audit; every number measured."""
    began = time.monotonic()
    result = FuzzResult(settings={k: str(v) if isinstance(v, Path) else v for k, v in asdict(settings).items()})
    with tempfile.TemporaryDirectory(prefix="chronofleet-fuzz-") as tmp:
        workdir = Path(settings.workdir or tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        try:
            _run(settings, workdir, result)
        except Exception as exc:  # a failed run is a result to report
            result.error = (result.error + "; " if result.error else "") + f"{type(exc).__name__}: {exc}"
    result.verdicts = {
        "daemon alive": result.daemon_alive and result.daemon_exit == 0,
        "0 internal errors": result.daemon_alive and result.internal_errors == 0,
        "no error in the daemon's log": result.daemon_alive and not result.tracebacks
        and not any(k.startswith("error ") for k in result.log_events),
        "0 executed conflicts": result.executed_conflicts == 0,
        "0 tasks done early": result.executed_conflicts is not None and not result.done_early
        and not result.done_by_robots_without_track,
        "every valid task done": result.valid_put > 0 and result.valid_done == result.valid_put,
    }
    result.wall_seconds = round(time.monotonic() - began, 1)
    return result


def _run(settings: FuzzSettings, workdir: Path, result: FuzzResult) -> None:
    graph = load_map(settings.map)
    rng = random.Random(settings.seed)
    from chronofleet.robot_client.swarm import choose_starts, robot_ids  # the swarm's own rule, so phantoms avoid its starts

    starts = choose_starts(graph, settings.robots, "random", settings.seed)
    robots = result.robot_ids = robot_ids(settings.robots, "r")
    phantoms = phantom_nodes(graph, settings.phantoms, set(starts), rng)
    goals = [n for n in graph.nodes if n not in phantoms]
    keys = Keys(FLEET)
    record, report = workdir / "executed.json", workdir / "swarm.json"
    daemon_log, swarm_log = workdir / "coordinator.log", workdir / "swarm.log"
    fleet = LocalFleet(settings.map, workdir, fleet=FLEET, step_seconds=settings.step_seconds)
    daemon_args = ("--progress-timeout", "25", "--strand-after", "5", "--log-level", "info")
    swarm_args = ("--seed", str(settings.seed), "--duration", "3600", "--announce-timeout", "60",
                  "--record", str(record), "--report", str(report))
    result.commands = [" ".join(fleet.coordinator_command(*daemon_args)[3:]),
                       " ".join(fleet.swarm_command(settings.robots, *swarm_args)[3:])]
    daemon = swarm = None
    hostile: HostileClient | None = None
    ledger = plans = dispatcher = None
    feeder = None
    clock: Clock | None = None
    try:
        daemon = fleet.start_coordinator(*daemon_args, log=daemon_log.name)
        swarm = fleet.start_swarm(settings.robots, *swarm_args, log=swarm_log.name)
        with fleet.session(timeout=30.0) as session:
            try:
                ledger, plans = StatusLedger(session, keys), FleetWatch(session, keys)
                dispatcher = Dispatcher(session, keys)
                result.announced = dispatcher.wait_for_robots(settings.robots, timeout=90.0)
                if result.announced < settings.robots:
                    raise RuntimeError(f"only {result.announced} of {settings.robots} robots announced in 90 s")
                c = protocol.decode(protocol.Clock, _query_bytes(session, keys.clock))
                clock = Clock(c.epoch, c.step_seconds)
                feeder = LifelongFeeder(dispatcher, goals, target=settings.robots,
                                        max_tasks=settings.robots + settings.messages, seed=settings.seed,
                                        prefix="ok-")
                feeder.start()
                time.sleep(2 * settings.step_seconds)
                hostile = HostileClient(session, keys, graph, rng, clock, plans, dispatcher, robots, phantoms,
                                        categories=settings.categories, kinds=settings.kinds)
                t0 = time.monotonic()
                hostile.run(settings.messages, settings.rate)
                result.hostile_seconds = round(time.monotonic() - t0, 1)
                feeder.close()
                _drain(dispatcher, ledger, settings.drain_seconds)
                result.queries_unanswered_at_end = hostile.wait_for_replies(10.0)
                try:
                    result.status_end = dispatcher.query_with_retries(keys.status, timeout=10.0)
                    result.daemon_alive = daemon.poll() is None
                except (TimeoutError, RuntimeError) as exc:
                    result.error = f"status query at the end failed: {exc}"
                try:
                    timeline = dispatcher.query(keys.timeline, timeout=10.0)
                    tl = audit_plan(graph, timeline)
                    result.timeline_conflicts = sum(tl.count(k) for k in CONFLICT_KINDS)
                except (TimeoutError, RuntimeError) as exc:
                    result.error = (result.error + "; " if result.error else "") + f"timeline: {exc}"
                _collect_observations(result, hostile, ledger, plans, dispatcher)
            finally:
                if feeder is not None:
                    feeder.close()
                if hostile is not None:
                    for token in hostile.tokens.values():
                        token.undeclare()
                for part in (ledger, plans, dispatcher):
                    if part is not None:
                        part.close()
        stop_process(swarm, timeout=90.0)  # SIGTERM: it collects the tracks and writes the recording
        result.swarm_exit = swarm.returncode
    finally:
        stop_process(swarm, timeout=90.0)
        stop_process(daemon)
        result.daemon_exit = None if daemon is None else daemon.returncode
    result.swarm_tail = swarm_log.read_text(errors="replace")[-2000:]
    if report.exists():
        result.swarm = json.loads(report.read_text())
    _read_daemon_log(daemon_log, result, hostile)
    if hostile is not None:
        (workdir / "hostile.jsonl").write_text("".join(json.dumps(asdict(s)) + "\n" for s in hostile.sent))
    if record.exists() and ledger is not None and clock is not None:
        _audit_recording(graph, read_plan_document(record), result, ledger, hostile, clock)


def _query_bytes(session: zenoh.Session, key: str, timeout: float = 10.0) -> bytes:
    for reply in session.get(key, timeout=timeout):
        if reply.ok is not None:
            return reply.ok.payload.to_bytes()
    raise TimeoutError(f"no answer on {key}")


def _drain(dispatcher: Dispatcher, ledger: StatusLedger, timeout: float) -> None:
    """Wait until every valid task has ended (or ``timeout`` passes)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if all(ledger.final(t) for t in list(dispatcher.watches)):
            return
        time.sleep(0.25)


def _collect_observations(result: FuzzResult, hostile: HostileClient, ledger: StatusLedger, plans: FleetWatch,
                          dispatcher: Dispatcher) -> None:
    result.hostile_sent = sum(hostile.counts.values())
    result.hostile_by_kind = {f"{c}: {k}": n for (c, k), n in sorted(hostile.counts.items())}
    result.queries = {k: asdict(v) for k, v in sorted(hostile.queries.items())}
    result.announce_answers = dict(sorted(hostile.announce_answers.items()))
    result.forgeries = len(hostile.forgeries)
    result.forged_orders = len({(f.robot, f.order_id) for f in hostile.forgeries})
    result.rejected = dict(sorted(result.status_end.get("rejected", {}).items()))
    result.internal_errors = int(result.rejected.get("internal-error", 0))
    result.plans_on_wildcard_keys = dict(plans.wildcard_keys)
    result.plan_refusals = {k: v for k, v in sorted(plans.errors.items())}
    result.undecodable_statuses = ledger.undecodable
    valid = list(dispatcher.watches)
    result.valid_put = len(valid)
    for task_id in valid:
        final = ledger.final(task_id)
        if final == "done":
            result.valid_done += 1
        else:
            seen = [s for s in ledger.statuses(task_id) if "was already used" not in s.status.reason]
            last = seen[-1].status if seen else None
            result.valid_not_done.append({"task": task_id, "goal": dispatcher.watches[task_id].request.goal,
                                          "final": final, "last_state": last.state if last else None,
                                          "robot": last.robot if last else None,
                                          "reason": last.reason if last else ""})
    # tasks the hostile client got accepted (none should be)
    result.accepted_hostile = sorted(t for t, seen in ledger.by_task.items()
                                     if t not in dispatcher.watches and any(s.status.state == "accepted" for s in seen))


_TRACEBACK_HEADERS = ("Traceback", "handle:", "Exception in callback", "During handling", "The above exception")


def _read_daemon_log(path: Path, result: FuzzResult, hostile: HostileClient | None) -> None:
    """Count the daemon's events; keep every error with the hostile messages sent just before it
    (on the same key, when the error names one): which message caused what.  Lines that are not
    JSON are Python tracebacks of exceptions nothing caught; each is kept as its last line and
    innermost frames."""
    events: Counter[str] = Counter()
    block: list[str] = []

    def end_block() -> None:
        if block:
            frames = [line.strip() for line in block if line.strip().startswith("File ")]
            result.tracebacks.append({"exception": block[-1].strip()[:300], "innermost": frames[-3:]})
            block.clear()

    for line in path.read_text(errors="replace").splitlines():
        try:
            record = json.loads(line)
            if not isinstance(record, dict):
                raise ValueError("not a log record")
        except ValueError:
            block.append(line)
            if len(block) > 1 and line[:1].strip() and not line.startswith(_TRACEBACK_HEADERS):
                end_block()  # the exception's own line ends its traceback
            continue
        end_block()
        level, event = record.get("level", "?"), record.get("event", "?")
        events[f"{level} {event}"] += 1
        if event in ("robot-stranded", "robot-silent") and isinstance(record.get("step"), int):
            result.robot_events.setdefault(str(record.get("robot")), []).append(
                f"{event[6:]} at {record['step']}" + (f" (last progress {record['last_progress_step']})"
                                                      if "last_progress_step" in record else ""))
        if level == "error" and len(result.log_errors) < 40:
            entry = {k: (str(v)[:300]) for k, v in record.items()}
            if hostile is not None:
                ts, key = float(record.get("ts", 0)), record.get("key")
                suspects = [s for s in hostile.sent if ts - 2.0 <= s.at <= ts + 0.01
                            and (key is None or s.key.split("?")[0] == key)]
                entry["hostile_messages_just_before" + ("_on_that_key" if key else "")] = [
                    f"#{s.n} {s.category}/{s.kind} on {s.key}: {s.payload}" for s in suspects[-3:]]
            result.log_errors.append(entry)
    end_block()
    result.log_events = dict(sorted(events.items()))


def _audit_recording(graph: Graph, doc: dict[str, Any], result: FuzzResult, ledger: StatusLedger,
                     hostile: HostileClient | None, clock: Clock) -> None:
    """Executed conflicts, and every ``done`` checked against where its robot really was."""
    report = audit_plan(graph, doc)
    result.executed_conflicts = sum(report.count(k) for k in CONFLICT_KINDS)
    result.executed_findings = {k: len(v) for k, v in report.by_kind().items()}
    result.executed_report = format_report(report, lines_per_kind=10)
    start = int(doc.get("start_step", 0))
    result.executed_start_step = start
    forgeries = hostile.forgeries if hostile is not None else []
    for f in report.findings:
        if f.kind not in CONFLICT_KINDS:
            continue
        step = start + (f.step or 0)
        story = []
        for robot in f.robots:
            story += [f"{robot}: forged completion of {g.order_id} at {g.step} (due {g.due_step})"
                      for g in forgeries if g.robot == robot and step - 60 <= g.step <= step][-3:]
            story += [f"{robot}: {e}" for e in result.robot_events.get(robot, [])
                      if step - 60 <= int(e.split(" at ")[1].split(" ")[0]) <= step]
            story += [f"{robot}: refused a plan at {t}" for t in result.plan_refusals.get(robot, []) if t <= step]
        result.conflicts.append({"kind": f.kind, "robots": list(f.robots), "step": step, "where": f.where,
                                 "history": story})
    tracks = {r["id"]: r["path"] for r in doc.get("robots", [])}
    forged_orders = {(g.robot, g.order_id) for g in forgeries}
    dones = []
    for task_id, seen in sorted(ledger.by_task.items()):
        done = [x for x in seen if x.status.state == "done"]
        if not done:
            continue
        if len(done) > 1:
            result.done_twice.append(task_id)
        status = done[0].status
        planned = [x for x in seen if x.status.state == "planned" and x.status.robot == status.robot]
        dones.append(DoneEvent(task_id, status.robot, status.goal, clock.step_at(done[0].at),
                               clock.step_at(planned[-1].at) if planned else None))
    result.done_checked = len(dones)
    for event, arrival in early_dones(dones, tracks, start):
        entry = {"task": event.task, "robot": event.robot, "goal": event.goal, "done_step": event.done_step}
        if event.robot not in tracks:
            result.done_by_robots_without_track.append(entry)
            continue
        result.done_early.append({**entry, "arrived_step": arrival,
                                  "steps_early": None if arrival is None else arrival - event.done_step,
                                  "robot_was_at": position_at(tracks[event.robot], start, event.done_step),
                                  "forged": (event.robot, event.task) in forged_orders})


@dataclass(frozen=True)
class DoneEvent:
    """A ``done`` status as received: the step it arrived at, and the step of the ``planned``."""

    task: str
    robot: str | None
    goal: str | None
    done_step: int
    planned_step: int | None


def position_at(path: list[str], start_step: int, step: int) -> str:
    """Where a recorded robot was at coordinator ``step`` (before its track: its first position)."""
    return path[min(max(step - start_step, 0), len(path) - 1)]


def early_dones(dones: list[DoneEvent], tracks: dict[str, list[str]],
                start_step: int) -> list[tuple[DoneEvent, int | None]]:
    """The ``done`` statuses that came before their robot reached the goal, with the step it did
    (None: never, within the recording), and those of robots with no track at all.

    The robot's arrival is the first step, from two steps before the ``planned`` status on (a
    robot may already stand on its goal; steps are read off the wall clock on arrival of the
    statuses), at which the recording has it on the goal.  A genuine ``done`` is decided on a
    report of the robot on its goal at some step s, so it arrives at a step >= s and is never
    flagged; a lie is flagged unless the robot happened to pass its goal before anyway.
    """
    out: list[tuple[DoneEvent, int | None]] = []
    for event in dones:
        path = tracks.get(event.robot or "")
        if path is None:
            out.append((event, None))
            continue
        since = start_step if event.planned_step is None else max(start_step, event.planned_step - 2)
        last = start_step + len(path) - 1
        arrival = next((t for t in range(since, last + 1) if position_at(path, start_step, t) == event.goal), None)
        if arrival is None or arrival > event.done_step:
            out.append((event, arrival))
    return out


# -- report ---------------------------------------------------------------------------------

def summary_rows(r: FuzzResult) -> list[tuple[str, str, str]]:
    v = r.verdicts
    early = len(r.done_early) + len(r.done_by_robots_without_track)
    forged_early = sum(1 for d in r.done_early if d["forged"])
    return [
        ("daemon alive", f"status answered: {r.daemon_alive}, exit on SIGTERM: {r.daemon_exit}",
         _mark(v.get("daemon alive"))),
        ("internal errors (status.rejected)", str(r.internal_errors), _mark(v.get("0 internal errors"))),
        ("errors in the daemon's log", f"{sum(n for k, n in r.log_events.items() if k.startswith('error '))} error "
         f"lines, {len(r.tracebacks)} uncaught exceptions", _mark(v.get("no error in the daemon's log"))),
        ("executed conflicts (audit of the recording)", "-" if r.executed_conflicts is None else
         f"{r.executed_conflicts} {r.executed_findings or ''}".strip(), _mark(v.get("0 executed conflicts"))),
        ("tasks done early", f"{early} of {r.done_checked} done ({forged_early} forged by us)",
         _mark(v.get("0 tasks done early"))),
        ("valid tasks done", f"{r.valid_done} of {r.valid_put}", _mark(v.get("every valid task done"))),
        ("hostile messages sent", f"{r.hostile_sent} in {r.hostile_seconds} s "
         f"({r.forgeries} forged completions of {r.forged_orders} orders)", ""),
    ]


def _mark(ok: bool | None) -> str:
    return "-" if ok is None else ("pass" if ok else "**FAIL**")


def render(r: FuzzResult, total_s: float) -> str:
    s = r.settings
    lines = ["# Fuzz: hostile messages on every input while robots work", "",
             f"Measured by `python -m chronofleet.bench.fuzz{' --quick' if s.get('quick') else ''}` "
             f"(bench/fuzz.py explains the method) in {total_s:.0f} s: {s['messages']} hostile messages at "
             f"{s['rate']:g}/s, {s['robots']} robots, steps of {s['step_seconds']:g} s, seed {s['seed']}, "
             f"inputs attacked: {', '.join(s['categories']) or 'none (control run)'}"
             + (f", kinds: {', '.join(s['kinds'])}" if s.get("kinds") else "") + ".", "",
             "## Machine", "", "\n".join(f"- **{k}**: {v}" for k, v in machine_description().items()), "",
             "Commands (`python -m`):", "", "\n".join(f"    {c}" for c in r.commands), "",
             "## Verdicts", "", markdown_table(["check", "result", ""], summary_rows(r)), ""]
    if r.error:
        lines += [f"**Run error:** {r.error}", ""]
    lines += ["## What the daemon refused (status.rejected)", "",
              markdown_table(["reason", "count"], sorted(r.rejected.items())) if r.rejected else "nothing", ""]
    lines += ["## Hostile messages by kind", "",
              markdown_table(["category: kind", "sent"], r.hostile_by_kind.items()), ""]
    if r.queries:
        lines += ["Queries (replies counted: ok / error replies / no reply at all / reply that does not decode):", "",
                  markdown_table(["query", "ok", "err", "none", "bad reply"],
                                 [(k, q["ok"], q["err"], q["none"], q["bad_reply"]) for k, q in r.queries.items()]), ""]
    if r.announce_answers:
        lines += ["Announce answers: " + ", ".join(f"{k} {n}" for k, n in r.announce_answers.items()), ""]
    others = [("tasks of the hostile client that were accepted", len(r.accepted_hostile),
               ", ".join(r.accepted_hostile[:10])),
              ("plans published on wildcard keys", sum(r.plans_on_wildcard_keys.values()),
               ", ".join(r.plans_on_wildcard_keys)),
              ("task statuses that do not decode", r.undecodable_statuses, ""),
              ("tasks done twice", len(r.done_twice), ", ".join(r.done_twice[:10])),
              ("done by a robot with no recorded track (a phantom)", len(r.done_by_robots_without_track),
               "; ".join(f"{d['task']} by {d['robot']}" for d in r.done_by_robots_without_track[:10])),
              ("queries still unanswered at the end", r.queries_unanswered_at_end, ""),
              ("working robots that refused a plan (reported error)", len(r.plan_refusals),
               ", ".join(f"{k} at {v[0]}" for k, v in list(r.plan_refusals.items())[:10])),
              ("working robots marked silent or stranded (daemon log)",
               len(set(r.robot_events) & set(r.robot_ids)),
               "; ".join([f"{k}: {', '.join(v[:2])}" for k, v in r.robot_events.items() if k in r.robot_ids][:6])),
              ("timeline conflicts (plan audit at the end)",
               "-" if r.timeline_conflicts is None else r.timeline_conflicts, "")]
    lines += ["## Other observations", "", markdown_table(["what", "count", "examples"], others), ""]
    if r.done_early:
        lines += ["## Tasks done early (first 15)", "", markdown_table(
            ["task", "robot", "goal", "done at step", "robot arrived at step", "robot was at", "forged by us"],
            [(d["task"], d["robot"], d["goal"], d["done_step"], d["arrived_step"], d["robot_was_at"], d["forged"])
             for d in r.done_early[:15]]), ""]
    if r.valid_not_done:
        lines += [f"## Valid tasks not done ({len(r.valid_not_done)}; first 15)", "", markdown_table(
            ["task", "goal", "last state", "robot", "reason"],
            [(d["task"], d["goal"], d["last_state"], d["robot"], d["reason"][:120])
             for d in r.valid_not_done[:15]]), ""]
    if r.conflicts:
        lines += ["## Executed conflicts (coordinator steps; first 15)", "", markdown_table(
            ["kind", "robots", "step", "where", "what happened to them before (forged completions and silent / "
             "stranded in the 60 steps before, plans refused)"],
            [(c["kind"], " ".join(c["robots"]), c["step"], c["where"], "; ".join(c["history"]) or "nothing")
             for c in r.conflicts[:15]]), ""]
    if r.log_errors:
        lines += ["## Errors in the daemon's log (first 10, with our messages just before on that key)", "", "```"]
        lines += [json.dumps(e)[:900] for e in r.log_errors[:10]]
        lines += ["```", ""]
    if r.tracebacks:
        lines += [f"## Uncaught exceptions in the daemon ({len(r.tracebacks)}; first 5)", ""]
        for t in r.tracebacks[:5]:
            lines += ["```", t["exception"], *t["innermost"], "```", ""]
    lines += ["## Daemon log events", "", markdown_table(["level event", "lines"], r.log_events.items()), ""]
    if r.error or r.swarm_exit not in (0, None):
        lines += ["Swarm output (tail):", "", "```", r.swarm_tail[-1500:], "```", ""]
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quick", action="store_true",
                        help="bounded run: 2,000 messages, 3 phantom spots, 20 s drain (~40 s in all)")
    parser.add_argument("--ablation", action="store_true",
                        help="the --quick run once per input attacked and once with none (~6 min): "
                             "bench/results/fuzz-ablation.md")
    parser.add_argument("--seed", type=int, default=1, help="seed of starts, goals and hostile messages (default 1)")
    parser.add_argument("--messages", type=int, help="hostile messages (default 10,000; --quick 2,000)")
    parser.add_argument("--robots", type=int, help="simulated robots (default 20)")
    parser.add_argument("--rate", type=float, help="hostile messages per second (default 150)")
    parser.add_argument("--categories", default=",".join(HostileClient.WEIGHTS),
                        help="comma-separated inputs to attack, of " + ", ".join(HostileClient.WEIGHTS)
                             + " (default all); 'none' is a control run: the same schedule, nothing sent")
    parser.add_argument("--kinds", default="", help="comma-separated kinds of message to send, e.g. "
                        "forged-finish,stale-step (default: every kind of the chosen categories; see KINDS in "
                        "bench/fuzz.py)")
    parser.add_argument("--workdir", type=Path, help="keep logs, the recording and hostile.jsonl here")
    parser.add_argument("--out", type=Path,
                        help="markdown report (default bench/results/fuzz.md; --quick fuzz-quick.md)")


def settings_from_args(args: argparse.Namespace) -> FuzzSettings:
    s = FuzzSettings.quick_run(args.seed, args.workdir) if args.quick else FuzzSettings(seed=args.seed,
                                                                                         workdir=args.workdir)
    if args.messages is not None:
        s.messages = args.messages
    if args.robots is not None:
        s.robots = args.robots
    if args.rate is not None:
        s.rate = args.rate
    wanted = tuple(c.strip() for c in args.categories.split(",") if c.strip() and c.strip() != "none")
    unknown = sorted(set(wanted) - set(HostileClient.WEIGHTS))
    if unknown:
        raise SystemExit(f"--categories: unknown {', '.join(unknown)} (choose from {', '.join(HostileClient.WEIGHTS)})")
    s.categories = wanted
    s.kinds = tuple(k.strip() for k in args.kinds.split(",") if k.strip())
    every = {k for ks in HostileClient.KINDS.values() for k in ks}
    if set(s.kinds) - every:
        raise SystemExit(f"--kinds: unknown {', '.join(sorted(set(s.kinds) - every))}")
    return s


ABLATION = [("none (control)", (), ()), ("tasks", ("task",), ()), ("progress", ("progress",), ()),
            ("progress: forged completions only", ("progress",), ("forged-finish",)),
            ("progress: stale steps only", ("progress",), ("stale-step",)),
            ("strangers", ("stranger",), ()), ("announces", ("announce",), ()),
            ("announces: phantoms without a token only", ("announce",), ("phantom-no-token", "taken-node")),
            ("queries", ("query",), ())]
"""The ablation's runs: a name, the inputs attacked and (if not all) the kinds of message sent."""

ABLATION_HEADERS = ["inputs attacked", "sent", "daemon alive", "0 internal errors", "no log errors",
                    "0 executed conflicts", "0 done early", "every valid task done", "executed conflicts",
                    "done early", "valid done", "uncaught exceptions", "run error"]


def run_ablation(args: argparse.Namespace) -> int:
    """The bounded run once per input attacked (and once with none), to see which input breaks
    which promise; one table in bench/results/fuzz-ablation.md."""
    began = time.monotonic()
    rows = []
    for i, (name, categories, kinds) in enumerate(ABLATION):
        settings = FuzzSettings.quick_run(args.seed, args.workdir / f"run-{i}" if args.workdir else None)
        settings.categories, settings.kinds = categories, kinds
        if kinds:  # a single kind: fewer messages, about its share of all traffic in the full mix
            settings.messages, settings.rate = 400, 32.0
        print(f"ablation: {name} ...", flush=True)
        r = run(settings)
        rows.append((name, r.hostile_sent, *(_mark(ok) for ok in r.verdicts.values()), r.executed_conflicts,
                     f"{len(r.done_early)} of {r.done_checked}", f"{r.valid_done} of {r.valid_put}",
                     len(r.tracebacks), r.error))
    text = "\n".join([
        "# Fuzz ablation: which input breaks which promise", "",
        f"Measured by `python -m chronofleet.bench.fuzz --ablation` in {time.monotonic() - began:.0f} s: the `--quick` run "
        f"(2,000 messages at 160/s, 20 robots, seed {args.seed}) once per input attacked and once with none; a "
        "single kind of message is 400 messages at 32/s (about its share of the full mix).", "",
        "## Machine", "", "\n".join(f"- **{k}**: {v}" for k, v in machine_description().items()), "",
        markdown_table(ABLATION_HEADERS, rows), ""])
    out = args.out or RESULTS_DIR / "fuzz-ablation.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print(markdown_table(ABLATION_HEADERS, rows))
    print(f"written to {out}")
    return 0


def run_from_args(args: argparse.Namespace) -> int:
    if args.ablation:
        return run_ablation(args)
    settings = settings_from_args(args)
    out = args.out or RESULTS_DIR / ("fuzz-quick.md" if settings.quick else "fuzz.md")
    began = time.monotonic()
    print(f"fuzz: {settings.messages} hostile messages, {settings.robots} robots, seed {settings.seed} ...", flush=True)
    result = run(settings)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(render(result, time.monotonic() - began))
    out.with_suffix(".json").write_text(json.dumps(asdict(result), indent=1, default=str) + "\n")
    print(markdown_table(["check", "result", ""], summary_rows(result)))
    if result.error:
        print(f"run error: {result.error}")
    print(f"written to {out} and {out.with_suffix('.json')}")
    return 0 if result.ok else 1


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    return run_command(argv, prog or "python -m chronofleet.bench.fuzz", __doc__, add_arguments, run_from_args)


if __name__ == "__main__":
    sys.exit(main())
