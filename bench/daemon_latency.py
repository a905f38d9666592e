"""``python -m chronofleet.bench.daemon_latency``: the coordinator daemon's latency and ingest rate with 100 robots.

What a deployment cares about is not the planner alone but the whole loop: a dispatcher puts a
task, and how long until the robot *holds its plan*?  This runs that loop for real, on loopback:

* the daemon is a subprocess (``python -m chronofleet.coordinator.cli coordinator``, started with
  :class:`chronofleet.coordinator.local_fleet.LocalFleet`) on a free 127.0.0.1 port, in router mode,
  durable (``--data`` in a temporary directory) unless ``--no-data``;
* ``--robots`` robots (default 100) live in a second process (multiprocessing "spawn": Zenoh
  sessions must not be forked), one client session each.  Every robot keeps a liveliness token,
  announces itself on a distinct node, subscribes to its own ``robots/<id>/plan`` and
  ``robots/<id>/release`` and executes each plan as released, one entry per step, reporting
  progress on every entry, so it finishes its task and is idle again (lifelong operation).  One
  thread drives all of them;
* this process is the dispatcher.

Measured, in one run so the numbers are comparable:

1. **raw Zenoh** through the daemon's router: query/reply to a queryable on another client
   session, and pub/sub ping-pong; plus a query to the daemon's own ``clock`` queryable, which
   goes through its asyncio loop;
2. **task-to-plan latency**: tasks (``robot`` unset, random goals) put at a moderate rate; the
   latency is from ``put`` to the plan message arriving in the robot's plan subscriber (both
   stamped with CLOCK_MONOTONIC, which is system-wide on Linux, so the two processes agree).
   Goals of unfinished tasks are not reused, as a warehouse system would not send two robots to
   one station at once, and at most half the fleet is busy, so a task should find an idle robot;
3. **ingest rate**: ``--ingest`` tasks put as fast as possible; the rate is tasks whose
   ``accepted`` status (published only after the SQLite commit) reached the dispatcher, per
   second from the first put.  These tasks queue for the robots; only acceptance is measured.

Everything is bounded (counts and time-outs), runs on 127.0.0.1 and stops by itself; the
daemon gets SIGTERM at the end (SIGKILL if it does not stop).  Results go to stdout and to
``bench/results/daemon_latency.md`` with the machine and the date.
"""

from __future__ import annotations

import argparse
import json
import importlib.metadata
import multiprocessing as mp
import os
import queue
import random
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import msgpack
import numpy as np
import zenoh

from chronofleet.bench import MAPS_DIR, RESULTS_DIR, machine_description, markdown_table
from chronofleet.connection import session_config
from chronofleet.coordinator.local_fleet import LocalFleet
from chronofleet.files.maps import load_map
from chronofleet.shared import protocol
from chronofleet.shared.protocol import Announce, AnnounceReply, Keys, Progress, Release, RobotPlan, TaskRequest, encode

FLEET = "bench"


def monotonic_ns() -> int:
    """CLOCK_MONOTONIC in ns: one clock for every process on the host, so stamps compare."""
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of a process (Linux /proc), to say how loaded each side was."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def _loadavg() -> str:
    """The 1/5/15-minute load averages: other work on the host skews every number here."""
    try:
        return " / ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "unknown"


# -- the robots (a separate process) ----------------------------------------------------------

@dataclass
class _Order:
    """What one robot is executing: its plan, how far it got, how far it may go."""

    plan: RobotPlan
    index: int = -1        # plan entry reached (-1: not started)
    released: int = -1
    moved_at: float = 0.0


class RobotHost:
    """Many robots in one process: one session each, one thread driving them all.

    Each robot executes its plans as the protocol asks: one plan entry per step at most, never
    before the entry's planned step, never beyond the released index (``robots/<id>/release``),
    and it reports progress every step (with ``plan_index`` while it has a plan), idle or not:
    a robot that goes quiet counts as hung and gets no tasks.  Zenoh callbacks only stamp and
    enqueue (never block a callback: head-of-line blocking); the driver thread decodes.
    """

    def __init__(self, endpoint: str, fleet: str, robots: Sequence[tuple[str, str]]):
        self.keys = Keys(fleet)
        self.robots = list(robots)
        self.sessions: dict[str, zenoh.Session] = {}
        self._declared: list[Any] = []
        self._inbox: queue.SimpleQueue[tuple[str, int, bytes]] = queue.SimpleQueue()
        self.received: list[tuple[str, str, int]] = []  # (order id, robot, monotonic ns) of new plans
        self.progress_sent = 0
        self._orders: dict[str, _Order] = {}
        self._nodes = dict(self.robots)                      # robot -> node it stands on
        self._reported: dict[str, int] = {}                  # robot -> step of its last report
        self._epoch: float | None = None
        self._step_seconds = 1.0
        self._stop = threading.Event()
        self._endpoint = endpoint
        self._driver = threading.Thread(target=self._drive, name="robot-driver", daemon=True)

    def open(self) -> list[str]:
        """Connect, declare and announce every robot; return the refusals (should be none)."""
        refused = []
        for rid, node in self.robots:
            session = zenoh.open(session_config(mode="client", connect=[self._endpoint]))
            self.sessions[rid] = session
            self._declared.append(session.liveliness().declare_token(self.keys.robot(rid, "alive")))
            self._declared.append(session.declare_subscriber(self.keys.robot(rid, "plan"), self._on("plan")))
            self._declared.append(session.declare_subscriber(self.keys.robot(rid, "release"), self._on("release")))
        self._driver.start()
        for rid, node in self.robots:
            replies = list(self.sessions[rid].get(self.keys.robot(rid, "announce"),
                                                  payload=encode(Announce(robot=rid, node=node)), timeout=10))
            reply = protocol.decode(AnnounceReply, replies[0].ok.payload.to_bytes()) if replies and replies[0].ok else None
            if reply is None or not reply.ok:
                refused.append(f"{rid}: {reply.reason if reply else 'no reply'}")
            elif self._epoch is None:
                self._epoch, self._step_seconds = reply.epoch, reply.step_seconds  # heartbeats start
        return refused

    def _on(self, kind: str):
        def callback(sample: zenoh.Sample) -> None:
            self._inbox.put((kind, monotonic_ns(), sample.payload.to_bytes()))
        return callback

    def _take(self, kind: str, stamp: int, payload: bytes) -> None:
        message = protocol.decode(RobotPlan if kind == "plan" else Release, payload)
        current = self._orders.get(message.robot)
        same = current is not None and (message.order_id, message.order_update_id) == (
            current.plan.order_id, current.plan.order_update_id)
        if isinstance(message, RobotPlan) and not same:
            self.received.append((message.order_id, message.robot, stamp))
            self._orders[message.robot] = _Order(message, released=message.released_index)
        elif same:  # a release, or the same plan sent again
            current.released = max(current.released, message.released_index)

    def _drive(self) -> None:
        while not self._stop.is_set():
            try:
                self._take(*self._inbox.get(timeout=0.005))
                while True:
                    self._take(*self._inbox.get_nowait())
            except queue.Empty:
                pass
            if self._epoch is None:
                continue
            now = time.time()
            step = int((now - self._epoch) // self._step_seconds)
            for rid in self._nodes:
                order = self._orders.get(rid)
                if order is not None and self._advance(order, now):
                    self._report(rid, step, order)
                elif self._reported.get(rid, -1) < step:  # every step, idle or held back
                    self._report(rid, step, order)

    def _advance(self, order: _Order, now: float) -> bool:
        """Move to the next plan entry if it is released and due; True if it moved."""
        plan = order.plan
        nxt = order.index + 1
        if nxt >= len(plan.path) or nxt > order.released:
            return False
        due = plan.epoch + (plan.start_step + nxt) * plan.step_seconds
        if nxt > 0:
            due = max(due, order.moved_at + plan.step_seconds)
        if now < due:
            return False
        order.index, order.moved_at = nxt, now
        return True

    def _report(self, rid: str, step: int, order: _Order | None) -> None:
        if order is None:
            msg = Progress(robot=rid, step=step, node=self._nodes[rid])
        else:
            plan, index = order.plan, max(order.index, 0)
            entry = plan.path[index]
            if "->" not in entry:
                self._nodes[rid] = entry
            state = "arrived" if index == len(plan.path) - 1 else "driving" if order.index >= 0 else "waiting"
            msg = Progress(robot=rid, step=step, node=self._nodes[rid], state=state, order_id=plan.order_id,
                           position=entry, plan_index=index)
        self.sessions[rid].put(self.keys.robot(rid, "progress"), encode(msg))
        self._reported[rid] = step
        self.progress_sent += 1

    def close(self) -> None:
        self._stop.set()
        if self._driver.is_alive():
            self._driver.join(timeout=5)
        for d in self._declared:
            d.undeclare()
        for s in self.sessions.values():
            s.close()


def robot_host_main(endpoint: str, fleet: str, robots: list[tuple[str, str]], conn: Any) -> None:
    """Entry point of the robots' process: serve ``dump`` and ``stop`` requests over ``conn``."""
    host = RobotHost(endpoint, fleet, robots)
    try:
        conn.send(("ready", host.open()))
        deadline = time.monotonic() + 3600  # a lost parent must not leave this running for ever
        while time.monotonic() < deadline:
            if not conn.poll(0.2):
                continue
            request = conn.recv()
            if request == "dump":
                conn.send((list(host.received), host.progress_sent))
            elif request == "stop":
                break
    except (EOFError, BrokenPipeError):
        pass
    finally:
        host.close()


# -- the dispatcher (this process) -----------------------------------------------------------

class Dispatcher:
    """Puts tasks and stamps the first time each (task, state) status arrives."""

    def __init__(self, session: zenoh.Session, keys: Keys):
        self.session = session
        self.keys = keys
        self.first: dict[tuple[str, str], int] = {}
        self.finished: set[str] = set()
        self.reasons: dict[str, str] = {}  # task -> reason of its failed / rejected status
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(keys.all_task_status, self._on_status)

    def _on_status(self, sample: zenoh.Sample) -> None:
        stamp = monotonic_ns()
        doc = msgpack.unpackb(sample.payload.to_bytes())
        task, state = doc["task_id"], doc["state"]
        with self._lock:
            self.first.setdefault((task, state), stamp)
            if state in ("done", "failed", "rejected"):
                self.finished.add(task)
            if state in ("failed", "rejected"):
                self.reasons.setdefault(task, doc.get("reason", ""))

    def put(self, task: TaskRequest) -> int:
        payload = encode(task)
        stamp = monotonic_ns()
        self.session.put(self.keys.tasks, payload)
        return stamp

    def count(self, ids: Sequence[str], states: Sequence[str]) -> int:
        with self._lock:
            return sum(1 for t in ids if any((t, s) in self.first for s in states))

    def stamp(self, task: str, state: str) -> int | None:
        with self._lock:
            return self.first.get((task, state))

    def is_finished(self, task: str) -> bool:
        with self._lock:
            return task in self.finished

    def close(self) -> None:
        self._sub.undeclare()


def wait_for(condition, timeout: float, poll: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(poll)
    return True


def stats_ms(samples_ns: Sequence[int]) -> dict[str, float | int | None]:
    if not samples_ns:
        return {"count": 0, "p50": None, "p99": None, "mean": None, "max": None}
    a = np.asarray(samples_ns, dtype=float) / 1e6
    p50, p99 = np.percentile(a, [50, 99])
    return {"count": len(a), "p50": float(p50), "p99": float(p99), "mean": float(a.mean()), "max": float(a.max())}


def raw_round_trips(endpoint: str, count: int) -> dict[str, dict[str, Any]]:
    """Query/reply and pub/sub ping-pong between two client sessions through the daemon's router."""
    a = zenoh.open(session_config(mode="client", connect=[endpoint]))
    b = zenoh.open(session_config(mode="client", connect=[endpoint]))
    pongs: queue.SimpleQueue[int] = queue.SimpleQueue()
    try:
        echo = b.declare_queryable("bench/rtt/echo", _echo)
        pong = b.declare_publisher("bench/rtt/pong")
        ping_sub = b.declare_subscriber("bench/rtt/ping", lambda s: pong.put(s.payload.to_bytes()))
        pong_sub = a.declare_subscriber("bench/rtt/pong", lambda s: pongs.put(monotonic_ns()))
        ping = a.declare_publisher("bench/rtt/ping")
        payload = b"x" * 64
        time.sleep(0.2)  # declarations reach the router
        query_ns, pubsub_ns, clock_ns = [], [], []
        for i in range(count + 20):  # the first 20 warm up
            t0 = monotonic_ns()
            replies = list(a.get("bench/rtt/echo", payload=payload, timeout=5))
            t1 = monotonic_ns()
            if i >= 20 and replies and replies[0].ok is not None:
                query_ns.append(t1 - t0)
        lost = 0
        for i in range(count + 20):
            t0 = monotonic_ns()
            ping.put(payload)
            try:
                t1 = pongs.get(timeout=2)
            except queue.Empty:
                lost += 1
                continue
            if i >= 20:
                pubsub_ns.append(t1 - t0)
        clock_key = Keys(FLEET).clock
        for i in range(count + 20):
            t0 = monotonic_ns()
            replies = list(a.get(clock_key, timeout=5))
            t1 = monotonic_ns()
            if i >= 20 and replies and replies[0].ok is not None:
                clock_ns.append(t1 - t0)
        for d in (ping, ping_sub, pong_sub, pong, echo):
            d.undeclare()
        return {"query": {"samples": query_ns}, "pubsub": {"samples": pubsub_ns, "lost": lost},
                "clock": {"samples": clock_ns}}
    finally:
        a.close()
        b.close()


def _echo(query: zenoh.Query) -> None:
    payload = query.payload.to_bytes() if query.payload is not None else b""
    with query:  # finalize, or the caller waits out its timeout (zenoh-python#459)
        query.reply(query.key_expr, payload)


def daemon_status(session: zenoh.Session) -> dict[str, Any] | None:
    replies = list(session.get(Keys(FLEET).status, timeout=5))
    if replies and replies[0].ok is not None:
        return msgpack.unpackb(replies[0].ok.payload.to_bytes())
    return None


# -- the run ---------------------------------------------------------------------------------

def run(args: argparse.Namespace) -> dict[str, Any]:
    graph = load_map(args.map)
    nodes = list(graph.nodes)
    rng = random.Random(args.seed)
    starts = rng.sample(nodes, args.robots)
    robots = [(f"r{i:03d}", node) for i, node in enumerate(starts)]
    keys = Keys(FLEET)
    tmp = tempfile.TemporaryDirectory(prefix="chronofleet-bench-")
    fleet = LocalFleet(args.map, tmp.name, fleet=FLEET, step_seconds=args.step_seconds)
    endpoint = fleet.endpoint
    result: dict[str, Any] = {"load_before": _loadavg(), "map": graph.name, "nodes": len(graph), "robots": args.robots,
                              "step_seconds": args.step_seconds, "durable": not args.no_data, "endpoint": endpoint}
    daemon = fleet.start_coordinator(*(() if args.no_data else ("--data", str(Path(tmp.name) / "data"))),
                                     log="daemon.log")
    log_path = daemon.log_path
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    host = None
    session = None
    dispatcher = None
    try:
        # the daemon is up once its clock queryable answers
        def daemon_up() -> bool:
            nonlocal session
            if daemon.poll() is not None:
                raise RuntimeError(f"daemon exited with {daemon.returncode}{daemon.log_tail()}")
            try:
                if session is None:
                    session = zenoh.open(session_config(mode="client", connect=[endpoint]))
                return bool(list(session.get(keys.clock, timeout=0.5)))
            except zenoh.ZError:
                return False
        if not wait_for(daemon_up, 20, poll=0.05):
            raise RuntimeError("the daemon did not come up within 20 s")
        assert session is not None

        print(f"daemon on {endpoint}; starting {args.robots} robots ...", flush=True)
        began = time.monotonic()
        host = ctx.Process(target=robot_host_main, args=(endpoint, FLEET, robots, child), daemon=True)
        host.start()
        if not parent.poll(120):
            raise RuntimeError("the robots did not come up within 120 s")
        _, refused = parent.recv()
        if refused:
            raise RuntimeError(f"announce refused: {refused[:5]}")
        result["robots_up_s"] = time.monotonic() - began
        def all_alive() -> bool:
            status = daemon_status(session)
            return bool(status) and len(status["robots"]) == args.robots and all(
                r["alive"] for r in status["robots"].values())
        if not wait_for(all_alive, 10, 0.1):
            raise RuntimeError("the daemon does not see every robot alive")

        print("raw Zenoh round trips ...", flush=True)
        result["rtt"] = raw_round_trips(endpoint, args.pings)

        dispatcher = Dispatcher(session, keys)
        time.sleep(0.2)
        print(f"task-to-plan latency: {args.tasks} tasks at {args.rate}/s ...", flush=True)
        cpu_before = (cpu_seconds(daemon.pid), cpu_seconds(host.pid), time.monotonic())
        result["latency"] = latency_phase(dispatcher, parent, nodes, rng, args)
        wall = time.monotonic() - cpu_before[2]
        result["cpu_share"] = {name: (after - before) / wall if after is not None and before is not None else None
                               for name, before, after in (("daemon", cpu_before[0], cpu_seconds(daemon.pid)),
                                                           ("robots", cpu_before[1], cpu_seconds(host.pid)))}
        result["status_after_latency"] = daemon_status(session)

        print(f"ingest: {args.ingest} tasks as fast as possible ...", flush=True)
        result["ingest"] = ingest_phase(dispatcher, nodes, rng, args)
        result["status_after_ingest"] = daemon_status(session)
        parent.send("dump")
        _, result["progress_sent"] = parent.recv() if parent.poll(30) else (None, None)
    finally:
        stop_began = time.monotonic()
        if host is not None and host.is_alive():
            try:
                parent.send("stop")
            except (BrokenPipeError, OSError):
                pass
            host.join(timeout=20)
            if host.is_alive():
                host.kill()
                host.join(timeout=5)
        result["robots_stop_s"] = time.monotonic() - stop_began
        if dispatcher is not None:
            dispatcher.close()
        if session is not None:
            session.close()
        if daemon.alive():
            term_sent = time.monotonic()
            code = daemon.stop(timeout=10)
            if daemon.incarnation.ended_by == "stopped":
                result["daemon_exit"] = code
                result["daemon_stop_s"] = time.monotonic() - term_sent
            else:
                result["daemon_exit"] = "killed after SIGTERM time-out"
        if args.keep_log is not None:
            args.keep_log.write_bytes(log_path.read_bytes())
        result["daemon_errors"] = sum(1 for line in log_path.read_text().splitlines() if '"level": "error"' in line)
        tmp.cleanup()
    return result


def latency_phase(dispatcher: Dispatcher, host: Any, nodes: list[str], rng: random.Random,
                  args: argparse.Namespace) -> dict[str, Any]:
    """Put ``args.tasks`` tasks at ``args.rate``/s, never more than half the fleet in flight."""
    put_at: dict[str, int] = {}
    goals: dict[str, str] = {}
    in_flight: list[str] = []
    cap = max(1, args.robots // 2)
    interval = 1.0 / args.rate
    began = time.monotonic()
    deadline = began + args.tasks * interval * 4 + 60
    held_back = 0
    for i in range(args.tasks):
        target = began + i * interval
        while time.monotonic() < target:
            time.sleep(min(0.002, max(0.0, target - time.monotonic())))
        in_flight = [t for t in in_flight if not dispatcher.is_finished(t)]
        if len(in_flight) >= cap:
            held_back += 1
            if not wait_for(lambda: sum(not dispatcher.is_finished(t) for t in in_flight) < cap,
                            max(0.0, deadline - time.monotonic())):
                break
            in_flight = [t for t in in_flight if not dispatcher.is_finished(t)]
        busy_goals = {goals[t] for t in in_flight}
        goal = rng.choice([n for n in nodes if n not in busy_goals])
        task_id = f"lat-{i:04d}"
        goals[task_id] = goal
        put_at[task_id] = dispatcher.put(TaskRequest(id=task_id, goal=goal))
        in_flight.append(task_id)
    put_seconds = time.monotonic() - began
    ids = list(put_at)
    wait_for(lambda: dispatcher.count(ids, ("planned", "failed", "rejected")) == len(ids),
             max(5.0, deadline - time.monotonic()))
    wait_for(lambda: dispatcher.count(ids, ("done", "failed", "rejected")) == len(ids), 30)
    host.send("dump")
    received, _ = host.recv() if host.poll(30) else ([], 0)
    first_plan: dict[str, int] = {}
    for order, _robot, stamp in received:
        first_plan.setdefault(order, stamp)
    timeline = [(t, put_at[t], dispatcher.stamp(t, "accepted"), first_plan.get(t)) for t in ids]
    to_plan = [first_plan[t] - put_at[t] for t in ids if t in first_plan]
    # planned on arrival: the plan came less than a step after the acceptance (no wait in the queue)
    step_ns = int(args.step_seconds * 1e9)
    on_arrival, queued = [], []
    for t in ids:
        accepted = dispatcher.stamp(t, "accepted")
        if t in first_plan and accepted is not None:
            (on_arrival if first_plan[t] - accepted < step_ns else queued).append(first_plan[t] - put_at[t])
    to_status = [s - put_at[t] for t in ids if (s := dispatcher.stamp(t, "planned")) is not None]
    to_accepted = [s - put_at[t] for t in ids if (s := dispatcher.stamp(t, "accepted")) is not None]
    failures = sorted({dispatcher.reasons[t] for t in ids if t in dispatcher.reasons})
    return {"put": len(ids), "put_seconds": put_seconds, "failure_reasons": failures, "rate": len(ids) / put_seconds if put_seconds else None,
            "held_back": held_back, "to_plan": to_plan, "to_plan_on_arrival": on_arrival,
            "to_plan_queued": queued, "per_task": timeline, "to_planned_status": to_status,
            "to_accepted": to_accepted,
            "planned": dispatcher.count(ids, ("planned",)), "done": dispatcher.count(ids, ("done",)),
            "failed": dispatcher.count(ids, ("failed",)), "rejected": dispatcher.count(ids, ("rejected",))}


def ingest_phase(dispatcher: Dispatcher, nodes: list[str], rng: random.Random,
                 args: argparse.Namespace) -> dict[str, Any]:
    """Put ``args.ingest`` tasks back to back; time until every ``accepted`` status is back."""
    tasks = [TaskRequest(id=f"ing-{i:05d}", goal=rng.choice(nodes)) for i in range(args.ingest)]
    ids = [t.id for t in tasks]
    first = None
    for task in tasks:
        stamp = dispatcher.put(task)
        first = first if first is not None else stamp
    put_done = monotonic_ns()
    complete = wait_for(lambda: dispatcher.count(ids, ("accepted", "rejected")) == len(ids), args.ingest_timeout, 0.02)
    stamps = [s for t in ids if (s := dispatcher.stamp(t, "accepted")) is not None]
    last = max(stamps) if stamps else put_done
    seconds = (last - first) / 1e9 if first is not None else 0.0
    return {"put": len(ids), "put_seconds": (put_done - first) / 1e9 if first else 0.0,
            "accepted": len(stamps), "rejected": dispatcher.count(ids, ("rejected",)),
            "complete": complete, "seconds": seconds, "rate": len(stamps) / seconds if seconds > 0 else None}


# -- report ----------------------------------------------------------------------------------

def _fmt(value: float | int | None, digits: int = 2) -> str:
    if value is None:
        return "-"
    return f"{value:.{digits}f}" if isinstance(value, float) else str(value)


def report(result: dict[str, Any], args: argparse.Namespace) -> str:
    rtt = result["rtt"]
    lat = result["latency"]
    ing = result["ingest"]
    status = result.get("status_after_latency") or {}
    internal = status.get("planning_latency", {})
    rows = []

    def row(what: str, samples: Sequence[int], note: str = "") -> None:
        s = stats_ms(samples)
        rows.append([what, s["count"], _fmt(s["p50"], 3), _fmt(s["p99"], 3), _fmt(s["mean"], 3), _fmt(s["max"], 3), note])

    row("raw Zenoh query/reply (client -> router -> client)", rtt["query"]["samples"], "64-byte payload")
    row("raw Zenoh pub/sub ping-pong (client -> router -> client)", rtt["pubsub"]["samples"],
        f"lost {rtt['pubsub']['lost']}")
    row("daemon clock queryable (through its asyncio loop)", rtt["clock"]["samples"], "")
    row("task put -> accepted status at the dispatcher", lat["to_accepted"],
        "after the SQLite commit" if result["durable"] else "no --data")
    row("**task put -> plan received by the robot**", lat["to_plan"], f"{lat['rate']:.1f} tasks/s offered")
    row("... of which planned on arrival (plan < 1 step after accepted)", lat["to_plan_on_arrival"], "")
    row("... of which waited in the queue for a robot or a free goal", lat["to_plan_queued"], "")
    row("task put -> planned status at the dispatcher", lat["to_planned_status"], "")
    rows.append(["daemon's own receive -> planned (status queryable)", internal.get("count", "-"),
                 _fmt(internal.get("p50_ms"), 3), _fmt(internal.get("p99_ms"), 3), "-", "-", "p90 " + _fmt(internal.get("p90_ms"), 3)])
    latency_table = markdown_table(["measurement", "n", "p50 ms", "p99 ms", "mean ms", "max ms", "note"], rows)
    ingest_table = markdown_table(
        ["ingest", "tasks", "put time s", "all accepted after s", "accepted tasks/s", "note"],
        [["tasks put back to back, `robot` unset, random goals", ing["put"], _fmt(ing["put_seconds"], 3),
          _fmt(ing["seconds"], 3), _fmt(ing["rate"], 1),
          ("complete" if ing["complete"] else f"INCOMPLETE after {args.ingest_timeout} s: {ing['accepted']} accepted")]])
    after = result.get("status_after_ingest") or {}
    machine = machine_description()
    try:
        machine["eclipse-zenoh"] = importlib.metadata.version("eclipse-zenoh")
    except importlib.metadata.PackageNotFoundError:
        pass
    machine["load average before / after the run"] = f"{result['load_before']} ; {_loadavg()}"
    lines = [
        "# Coordinator daemon: task-to-plan latency and ingest rate",
        "",
        "Measured by `python -m chronofleet.bench.daemon_latency` (bench/daemon_latency.py explains the method).",
        "",
        "## Machine",
        "",
        "\n".join(f"- **{k}**: {v}" for k, v in machine.items()),
        "",
        "## Setup",
        "",
        f"- map `{result['map']}` ({result['nodes']} nodes), {result['robots']} robots (one Zenoh client session "
        f"each, in one process; up in {result.get('robots_up_s', 0):.1f} s), step {result['step_seconds']} s",
        f"- daemon: router mode on {result['endpoint']}, "
        + ("durable (`--data`, SQLite WAL, synchronous=FULL)" if result["durable"] else "not durable (no `--data`)"),
        f"- latency phase: {lat['put']} tasks offered at {args.rate}/s (achieved {_fmt(lat['rate'], 1)}/s; "
        f"{lat['held_back']} held back by the half-the-fleet cap); planned {lat['planned']}, done {lat['done']}, "
        f"failed {lat['failed']}, rejected {lat['rejected']}"
        + (f" (reasons: {'; '.join(lat['failure_reasons'][:3])})" if lat["failure_reasons"] else ""),
        f"- CPU during the latency phase (share of one core): daemon {_fmt(result['cpu_share']['daemon'])}, "
        f"robots' process {_fmt(result['cpu_share']['robots'])}",
        f"- robots sent {result.get('progress_sent', '-')} progress messages; daemon: "
        f"{after.get('plans_sent', '-')} plans, {after.get('aside_moves', '-')} move-aside orders, "
        f"{after.get('tasks_done', '-')} tasks done, tasks by state {after.get('tasks', '-')}, "
        f"{result.get('daemon_errors', '-')} error log lines; at the end the robots closed their sessions in "
        f"{_fmt(result.get('robots_stop_s'), 1)} s and the daemon exited with {result.get('daemon_exit', '-')} "
        f"{_fmt(result.get('daemon_stop_s'), 2)} s after SIGTERM",
        "",
        "## Latency",
        "",
        latency_table,
        "",
        "The latencies are put-to-receipt on one host, so they include both Zenoh hops, the daemon's "
        "bridge into its event loop, the checks, the SQLite commit (with `--data`) and the search. The "
        "daemon plans on its event loop: while it searches for one robot every other message waits, so "
        "an expensive search (a failing one on warehouse-large takes 50-200 ms) shows up in the p99 "
        "of every row that goes through the loop.",
        "",
        "## Ingest",
        "",
        ingest_table,
        "",
    ]
    return "\n".join(lines)


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    p.add_argument("--map", type=Path, default=MAPS_DIR / "warehouse-large.yaml", help="map (default warehouse-large)")
    p.add_argument("--robots", type=int, default=100, help="connected robots (default 100)")
    p.add_argument("--tasks", type=int, default=500, help="tasks in the latency phase (default 500)")
    p.add_argument("--rate", type=float, default=20.0, help="tasks per second in the latency phase (default 20)")
    p.add_argument("--ingest", type=int, default=2000, help="tasks in the ingest phase (default 2000)")
    p.add_argument("--ingest-timeout", type=float, default=120.0, help="give up waiting for acceptance after this (s)")
    p.add_argument("--pings", type=int, default=1000, help="round trips per raw Zenoh measurement (default 1000)")
    p.add_argument("--step-seconds", type=float, default=0.1, help="the daemon's step (default 0.1 s)")
    p.add_argument("--no-data", action="store_true", help="run the daemon without --data (no SQLite)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--json", type=Path, metavar="FILE", help="also write every sample as JSON here")
    p.add_argument("--keep-log", type=Path, metavar="FILE", help="copy the daemon's JSON log here")
    p.add_argument("--out", type=Path, default=RESULTS_DIR / "daemon_latency.md", help="markdown report")
    return p


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    args = build_parser(prog).parse_args(argv)
    if args.robots < 1 or args.tasks < 1 or args.ingest < 1 or args.rate <= 0:
        raise SystemExit("--robots, --tasks, --ingest and --rate must be positive")
    result = run(args)
    text = report(result, args)
    print()
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    if args.json is not None:
        args.json.write_text(json.dumps(result, default=str))
    print(f"written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
