"""``chronofleet coordinator``: the asyncio daemon that owns the graph and the reservation table.

It is a thin shell around :class:`chronofleet.shared.fleet.Fleet`:

1. Zenoh hands samples and queries to the event loop through :class:`LoopBridge`.
2. Each batch is decoded (:mod:`chronofleet.shared.protocol`) and applied to the fleet, which returns the
   messages to publish (task statuses, robot plans).
3. Changed records go to the SQLite store first (with ``--data``); only then are the messages
   published.  So ``accepted`` means "on disk".
4. A clock task ticks every ``--step-seconds``: it runs the tick's phases and publishes the clock.
5. A planning task plans queued tasks in short slices.

The wire comes first (docs/architecture.md, "The event loop"): nothing the loop does holds it for
more than a few milliseconds at a time, so progress, releases, announces and status replies never
wait for planning.  The status document says how long each kind of work held the loop.

Bad input never ends the daemon: each rejection is counted by reason, answered with a
``rejected`` status when the payload names a task id, and logged either way.
"""

from __future__ import annotations

import asyncio
import itertools
import math
from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor
import signal
import sys
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import zenoh

from chronofleet.connection import ConnectionSettings, Role, add_connection_options, open_session
from chronofleet.connection.config import config_value, endpoints_of
from chronofleet.coordinator.collector import CollectorWatch
from chronofleet.coordinator.errors import UsageError
from chronofleet.coordinator.store import Store
from chronofleet.coordinator.zenoh_io import FastLane, Incoming, LoopBridge, reply, reply_error
from chronofleet.files.logs import FORMATS, EventLog, default_format
from chronofleet.shared import protocol
from chronofleet.shared.fleet import DETOUR_FACTOR, DETOUR_TRIES, Fleet
from chronofleet.shared.fleet.assignment import ROUND_REUSE_S
from chronofleet.shared.planners.safe_interval_search import warm_up as warm_up_search
from chronofleet.shared.graph import Graph
from chronofleet.shared.protocol import (Announce, Clock, Keys, Message, Progress, ProtocolError, Release, RobotPlan,
                             TaskStatus, encode)


ANNOUNCE_TOKEN_WAIT_S = 2.0
"""How long an announce waits for its robot's liveliness token before it is refused."""

SWITCH_INTERVAL_S = 0.001
"""How often a thread holding the interpreter lock lets others (Zenoh's) have it (Python's default: 5 ms)."""

WIRE_CHUNK = 64
"""Messages handled before their releases are published (then the next chunk, within the slice)."""

ROBOTS_PER_PART = 25
"""Robots the tick's passes over every robot (forget, release) take before they let the wire in.
A part is also a wait for the fast lane: at 1,000 robots a part of 100 held the loop 12 ms at
p99 (publishing its releases), one of 25 4.5 ms, and the releases waiting on a fast-lane report
came after it (progress -> releases p99 22-42 ms, then 15-21 ms in three runs:
bench/results/execution-lorr-1000-fast-lane.md)."""

FORGET_EVERY_STEPS = 8
"""The past is forgotten every this many steps (a pass costs about as much for one step as for
eight), so the table holds up to ``history_steps`` + 7 steps of the past."""

HEURISTIC_AHEAD = 4
"""Goals' cost-to-go tables being computed (or waiting for the worker) at a time, in queue order."""

MADE_AHEAD = 48
"""Grid-bound tables the worker makes ahead for new tasks, at most (``Coordinator._make_ahead``)."""
MADE_AHEAD_KEPT_S = 2.0
"""A table made ahead that planning has not taken in this long gives its place to another."""
MADE_AHEAD_SCAN = 200
"""Queued tasks looked at, at each planning slice, for tables to make ahead."""

WORKER_TABLES_FROM_STATES = 20_000
"""Cost-to-go tables go to the worker thread only on state spaces at least this large.  A smaller
table is made on the loop when planning first needs it: on warehouse-large (5,640 states) it
takes 0.3 ms, while the hop to the worker and back (and the planning round it then wakes) took
tens of milliseconds of a new task's planning latency on a busy loop.  Exact tables only: where
the fleet searches with the grid bound (``FleetState.heuristic``, large grids such as the League
of Robot Runners' warehouses, 141,000 states), a goal's table is the bound, made in 1-2 ms, and
kept only 64 at a time (``BOUND_CACHED_TABLES``); waiting for the worker there let a queue of
500 tasks through 4 tables at a time, each round trip behind a turn of the wire, while evicted
tables made ready tasks wait again (put -> planned p99 6-7 s at 5,000 robots).  There the
worker makes a new task's bound ahead instead, and planning takes it without the hop
(``Coordinator._make_ahead``)."""


@dataclass
class DaemonSettings:
    step_seconds: float = 1.0
    data_dir: Path | None = None
    lead_steps: int = 2
    history_steps: int = 32
    max_payload: int = protocol.MAX_PAYLOAD_BYTES
    progress_timeout_steps: int = 50
    planning_slice_s: float = 0.005  # plan for at most this long before publishing and reading input
    wire_slice_s: float = 0.05       # a backlog of messages is handled this long (in published chunks) before others' turns
    idle_slice_s: float = 0.002      # idle robots' reports alone, while planning waits: this long a turn
    strand_after_s: float = 10.0    # a robot lost mid-plan this long is routed around
    replan_delay_steps: int = 8     # re-time a slow robot this many steps late (0: never)
    retry_backoff_steps: int = 1    # longest wait before a task that failed to plan is tried again
    detour_factor: float = DETOUR_FACTOR  # a plan takes at most this times its free route's steps (0: no limit)
    collector: str = "frozen"       # python, frozen or settled: what start-up's heap and full collections get (coordinator/collector.py)


def _clock_in() -> tuple[float, float]:
    """(wall clock, this thread's CPU clock) now: the start of a hold of the loop (``_held``)."""
    return time.perf_counter(), time.thread_time()


@dataclass
class LatencyLog:
    """Latencies (seconds) for the status queryable's percentiles: task put to planned (per task,
    from ``received``), or any other span given to :meth:`add`."""

    received: dict[str, float] = field(default_factory=dict)
    samples: list[float] = field(default_factory=list)

    def planned(self, task_id: str) -> None:
        began = self.received.pop(task_id, None)
        if began is not None:
            self.add(time.perf_counter() - began)

    def add(self, seconds: float) -> None:
        self.samples.append(seconds)
        if len(self.samples) > 10_000:
            del self.samples[:5_000]

    def summary(self) -> dict[str, float | None]:
        """:meth:`percentiles` and the largest sample (``max_ms``): the status's loop holds."""
        return {**self.percentiles(), "max_ms": round(1000 * max(self.samples), 3) if self.samples else None}

    def percentiles(self) -> dict[str, float | None]:
        if not self.samples:
            return {"p50_ms": None, "p90_ms": None, "p99_ms": None, "count": 0}
        p = np.percentile(np.array(self.samples) * 1000.0, [50, 90, 99])
        return {"p50_ms": round(float(p[0]), 3), "p90_ms": round(float(p[1]), 3),
                "p99_ms": round(float(p[2]), 3), "count": len(self.samples)}


class Coordinator:
    """The daemon: one Zenoh session, one fleet, one event loop."""

    def __init__(self, graph: Graph, keys: Keys, config: zenoh.Config, settings: DaemonSettings, log: EventLog,
                 *, reset_state: bool = False):
        self.graph = graph
        self.keys = keys
        self.config = config
        self.settings = settings
        self.log = log
        # a lost robot's plan is taken over only after its token has been gone (or its progress
        # silent) for 10 s or the progress timeout, whichever is longer: reconnecting clients and
        # Zenoh's own lease for hung hosts take that long
        strand_after = max(settings.progress_timeout_steps, math.ceil(settings.strand_after_s / settings.step_seconds))
        self.fleet = Fleet(graph, lead_steps=settings.lead_steps, history_steps=settings.history_steps,
                           strand_after_steps=strand_after, replan_delay_steps=settings.replan_delay_steps,
                           retry_backoff_steps=settings.retry_backoff_steps, require_presence=True,
                           detour_factor=settings.detour_factor)
        # the data folder is opened in _serve, once the session is up: a start that fails on its
        # endpoint writes nothing; reset_state (--reset-state) moves the old state aside first
        self.store: Store | None = None
        self._reset_state = reset_state
        self.epoch = time.time()
        self.latency = LatencyLog()
        # progress to the releases it unlocks: from Zenoh's thread handing over the batch's first
        # progress report to those releases being published (the wire must never wait for planning)
        self.release_latency = LatencyLog()
        # an announce from Zenoh's thread handing it over to its answer (the robot waits 2 s a try)
        self.announce_latency = LatencyLog()
        # any message from Zenoh's thread handing it over to the loop starting on it (the wire's queue)
        self.wire_wait = LatencyLog()
        # every pause of Python's cyclic garbage collector, per generation (coordinator/collector.py)
        self.collector_pauses: dict[int, LatencyLog] = {0: LatencyLog(), 1: LatencyLog(), 2: LatencyLog()}
        self.collector = CollectorWatch(lambda generation, seconds: self.collector_pauses[generation].add(seconds))
        self.session: zenoh.Session | None = None
        self._map_doc = encode(protocol.graph_document(graph))
        self._stopping = asyncio.Event()
        self._planning_wanted = asyncio.Event()  # the planning task has work: tasks queued, robots freed, a tick
        self._pending: list[Incoming] = []  # progress reports of robots with an order, not handled yet
        # the progress of robots that others wait for at the release gate: straight from the
        # bridge thread, handled at every pause in the loop's work (_serve_fast_lane)
        self.fast_lane = FastLane()
        self._fast_lane_version = -1  # the gate's waited_on_changes when the lane's keys were set
        self._progress_keys: dict[str, str] = {}  # robot -> its progress key
        self._served_ahead: dict[str, float] = {}  # robot -> when its newest fast-lane report came
        self.fast_lane_reports = 0  # reports handled from the fast lane
        # progress of robots without one, handled last: per robot, in the order the robots first
        # reported; once a robot's report has waited half a step, a newer one replaces it (an idle
        # robot's older report says nothing its newer one does not)
        self._idle_reports: dict[str, list[Incoming]] = {}
        self.superseded_reports = 0
        self._urgent: list[Incoming] = []   # everything else not handled yet: handled first (_on_batch)
        # how long each kind of work held the event loop in one go (the wire waits that long)
        self.loop_holds: dict[str, LatencyLog] = {}
        self.loop_work: dict[str, LatencyLog] = {}  # the same, in the loop thread's CPU time
        self._robot_of_key: dict[str, str | None] = {}  # key -> robot, for the keys every robot uses every step
        # goals' cost-to-go tables are computed in one worker thread (the compiled Dijkstra lets go
        # of the interpreter lock), and kept by the loop: 50-150 ms a goal on a large map
        self._heuristics = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cost-to-go")
        self._computing: set[int] = set()
        self._tables_in_worker = (self.fleet.space.state_count >= WORKER_TABLES_FROM_STATES
                                  and self.fleet.state.heuristic == "exact")
        self.fleet.state.heuristic_ready = self.fleet.space.has_cost_to_go if self._tables_in_worker else None
        # where the fleet searches with the grid bound (large grids), a new task's table is made
        # ahead in the same worker and taken when planning asks for it (_take_made_ahead)
        self._made_ahead: OrderedDict[int, tuple[Future, float]] = OrderedDict()  # goal -> (table, asked at)
        self.tables_ahead = {"asked": 0, "taken": 0, "not_begun": 0}  # for the status
        if not self._tables_in_worker and self.fleet.space.lower_bound is not None \
                and self.fleet.space.state_count >= WORKER_TABLES_FROM_STATES:
            self.fleet.space.made_elsewhere = self._take_made_ahead
        # a round that went through its pairs is kept a moment for tasks put meanwhile to join,
        # and planning is woken when the next may begin (_wake_for_next_round)
        self.fleet.assignment.round_reuse_s = ROUND_REUSE_S
        self.fleet.assignment.retry_within_step = True  # rounds come many times a step here
        self._round_wake: asyncio.TimerHandle | None = None
        self._drain_scheduled = False
        # announces that came before the robot's liveliness token did: answered when it comes
        self._awaiting_token: dict[str, list[tuple[Incoming, protocol.Announce, float]]] = {}
        # each robot's newest announce not handled yet: an older one is dropped unanswered
        self._newest_announce: dict[str, Incoming] = {}
        self.superseded_announces = 0

    # -- time ---------------------------------------------------------------------------
    @property
    def step(self) -> int:
        return max(0, math.floor((time.time() - self.epoch) / self.settings.step_seconds))

    def clock(self) -> Clock:
        return Clock(epoch=self.epoch, step_seconds=self.settings.step_seconds, step=self.step)

    # -- life cycle ---------------------------------------------------------------------
    def _restore(self) -> None:
        """Open the data folder and rebuild the fleet from it (or start it, for a new folder).

        :class:`Store` checks the whole folder first and refuses, with a ``StoreError`` naming the
        file, state that cannot be read in full or that belongs to another map or step length.
        """
        if self.settings.data_dir is None:
            return
        self.store = Store(self.settings.data_dir, self.graph, self.settings.step_seconds,
                           reset_state=self._reset_state)
        if self.store.moved_aside is not None:
            self.log.warning("state-reset", moved_to=str(self.store.moved_aside),
                             detail="--reset-state: the old state files were moved there; starting afresh")
        meta = self.store.meta()
        if "epoch" in meta:
            self.epoch = float(meta["epoch"])
            robots, tasks = self.store.load()
            self.fleet.restore(robots, tasks, self.step)
            # A robot that died while we were down never sends a DELETE for its token: count every
            # restored robot as lost until the liveliness subscriber (history=True) sees its token.
            for robot in self.fleet.robots.values():
                self.fleet.set_alive(robot.id, False, self.step)
            self.log.info("restored", robots=len(robots), tasks=len(tasks), step=self.step,
                          queued=len(self.fleet.queue), generation=self.store.generation)
            for problem in self.fleet.restore_problems:
                self.log.error("restore-conflict", detail=problem)
        else:
            self.store.set_meta(epoch=self.epoch, map=self.graph.name, step_seconds=self.settings.step_seconds)

    async def run(self) -> None:
        """Serve until SIGTERM / SIGINT (or :meth:`stop`), then close everything in order."""
        loop = asyncio.get_running_loop()
        # Not loop.add_signal_handler: that delivers a signal as a byte in the loop's self-pipe, and
        # the bridge's call_soon_threadsafe wakeups fill that pipe (278 one-byte writes) whenever
        # the loop is busy for a moment under a stream of progress; the signal is then dropped
        # ("Exception ignored when trying to write to the signal wakeup fd") and the daemon never
        # stops.  A plain handler runs in this thread whatever the pipe holds; the callback it
        # queues runs on the next loop iteration even if its own wakeup byte does not fit.
        previous: dict[int, Any] = {}
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                previous[sig] = signal.signal(sig, lambda *_: loop.call_soon_threadsafe(self.stop))
            except ValueError:  # not the main thread
                pass
        try:
            await self._serve(loop)
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)

    async def _serve(self, loop: asyncio.AbstractEventLoop) -> None:
        # Zenoh's threads need the interpreter lock for every sample and query they hand over; a
        # thread that waits for it gets it when the holder lets go, every switch interval (5 ms by
        # default). With thousands of robots that convoy, one message per interval per Zenoh
        # thread, is slower than the messages come: 1 ms makes the wait five times shorter.
        sys.setswitchinterval(min(sys.getswitchinterval(), SWITCH_INTERVAL_S))
        session = open_session(self.config)  # SessionError: the port is taken, no router at --connect, ...
        bridge: LoopBridge | None = None
        k = self.keys
        self.collector.install()
        try:
            with session:
                self.session = session
                self._restore()  # only now: a start that failed on its endpoint has written nothing
                began = time.perf_counter()
                warm_up_search()  # compiled (or loaded) now, not mid-plan
                self.fleet.space.move_arrays()  # this map's states as arrays (a second on a large map): now too
                if self.settings.collector == "settled":
                    self.collector.settle()  # the map, its arrays and the restored state: out of the collector's walks
                elif self.settings.collector == "frozen":
                    self.collector.freeze_start_up()  # the same; full collections as Python makes them
                self.log.info("search-ready", seconds=round(time.perf_counter() - began, 3))
                bridge = LoopBridge(loop, self._on_batch, fast_lane=self.fast_lane)
                declared = [
                    session.declare_subscriber(k.tasks, bridge.sample_callback("task")),
                    session.declare_subscriber(k.all_robots("progress"), bridge.sample_callback("progress")),
                    session.liveliness().declare_subscriber(k.all_robots("alive"), bridge.sample_callback("alive"),
                                                            history=True),
                    session.declare_queryable(k.all_robots("announce"), bridge.query_callback("announce")),
                    session.declare_queryable(k.timeline, bridge.query_callback("timeline")),
                    session.declare_queryable(k.status, bridge.query_callback("status")),
                    session.declare_queryable(k.map, bridge.query_callback("map")),
                    session.declare_queryable(k.clock, bridge.query_callback("clock")),
                    session.declare_queryable(k.all_task_status, bridge.query_callback("task_status")),
                ]
                mode = config_value(self.config, "mode") or "peer"
                endpoints = endpoints_of(self.config, "connect/endpoints" if mode == "client" else "listen/endpoints",
                                         mode)
                self.log.info("serving", fleet=k.fleet, map=self.graph.name, nodes=len(self.graph),
                              **{"connected_to" if mode == "client" else "listening_on": ", ".join(endpoints)},
                              step_seconds=self.settings.step_seconds, durable=self.store is not None,
                              data=None if self.settings.data_dir is None else str(self.settings.data_dir),
                              step=self.step)
                ticker = asyncio.create_task(self._tick_forever())
                planner = asyncio.create_task(self._plan_forever())
                await self._stopping.wait()
                ticker.cancel()
                planner.cancel()
                for d in declared:
                    d.undeclare()
                self.session = None
        finally:
            self.collector.remove()
            if bridge is not None:  # after the session: its callbacks can no longer fire
                bridge.close()
            self._heuristics.shutdown(wait=True, cancel_futures=True)
            if self.store is not None:
                self.store.close()
                self.store = None
        self.log.info("stopped")

    def stop(self) -> None:
        self._stopping.set()

    async def _tick_forever(self) -> None:
        dt = self.settings.step_seconds
        while True:
            step = self.step
            began = _clock_in()
            self._guarded("silent", lambda: self._mark_silent(step), step=step)
            self._guarded("announce-expiry", self._expire_announces, step=step)
            self._held("tick:silent", began)
            # one phase at a time, each committed and published on its own: a bug in one (logged
            # with its traceback) must not stop the others, releases above all, for everyone;
            # between phases the loop handles what arrived meanwhile (the wire first)
            for name, phase in self.fleet.tick_phases(step, self.epoch, dt, clock=lambda: self.step,
                                                      budget_s=self.settings.planning_slice_s):
                if name == "assign":
                    self._planning_wanted.set()  # the planning task plans, in slices (_plan_forever)
                    continue
                if name in ("forget", "release"):  # a pass over every robot: in parts, the wire in between
                    if name == "forget" and step % FORGET_EVERY_STEPS:
                        continue
                    part_of = self.fleet.forget_past if name == "forget" else self.fleet.extend_releases
                    robots = list(self.fleet.robots)
                    for first in range(0, len(robots), ROBOTS_PER_PART):
                        part = robots[first:first + ROBOTS_PER_PART]
                        self._serve_fast_lane()
                        began = _clock_in()
                        self._guarded(name, lambda: self._commit_and_publish(part_of(step, part)), step=step)
                        self._held(f"tick:{name}", began)
                        await asyncio.sleep(0)
                    continue
                self._serve_fast_lane()
                began = _clock_in()
                self._guarded(name, lambda: self._commit_and_publish(phase()), step=step)
                self._held(f"tick:{name}", began)
                await asyncio.sleep(0)
            self._log_fleet_events()
            self._guarded("clock", lambda: self._put(self.keys.clock, encode(self.clock())), step=step)
            self.collector.sweep_if_due()  # the hourly full collection (coordinator/collector.py)
            next_start = self.epoch + (step + 1) * dt
            await asyncio.sleep(max(0.0, next_start - time.time()))

    async def _plan_forever(self) -> None:
        """Plan queued tasks whenever there may be something to plan, one short slice at a time.

        Each slice (``planning_slice_s``; a slice ends after the task that passes it) is committed
        and published on its own, then the loop runs whatever came meanwhile (messages, the tick)
        before the next slice.  Woken by every tick, by accepted tasks and by robots that finished.
        (A chunk of messages that accepted a task also runs one slice itself: :meth:`_process`.)
        """
        while True:
            await self._planning_wanted.wait()
            self._planning_wanted.clear()
            while self._plan_slice():
                await asyncio.sleep(0)  # the wire first: messages that came meanwhile are handled now

    def _plan_slice(self) -> bool:
        """One planning slice (``planning_slice_s``): assign, commit, publish.  True if there is more
        to plan.

        A report in the fast lane ends the assignment after the try under way; it is served, and
        the slice goes on with what is left of its budget: planning keeps its share of the loop
        (slices that simply ended there made planning wait behind the wire's and the tick's
        turns: put -> planned p99 0.34 s -> 0.8-1.3 s at 1,000 robots)."""
        self._serve_fast_lane()
        self._guarded("cost-to-go", self._compute_heuristics_ahead)
        lane = self.fast_lane.items
        ends = time.perf_counter() + self.settings.planning_slice_s
        while True:
            began = _clock_in()
            out = self._guarded("assign", lambda: self.fleet.assign(
                self.step, self.epoch, self.settings.step_seconds, clock=lambda: self.step,
                budget_s=max(0.0, ends - began[0]), interrupt=lambda: bool(lane)))
            self._guarded("assign", lambda: self._commit_and_publish(out or []))
            self._log_fleet_events()
            self._held("planning", began)
            interrupted = bool(lane)
            self._serve_fast_lane()
            if not (interrupted and self.fleet.more_to_assign and time.perf_counter() < ends):
                self._wake_for_next_round()
                return self.fleet.more_to_assign

    def _wake_for_next_round(self) -> None:
        """Wake planning when the round kept for joining tasks may be replaced (ROUND_REUSE_S):
        robots freed and retries let through meanwhile are the next round's."""
        due = self.fleet.assignment.round_due_in()
        if not due or self._round_wake is not None:
            return
        def wake() -> None:
            self._round_wake = None
            self._planning_wanted.set()
        self._round_wake = asyncio.get_running_loop().call_later(due, wake)

    def _compute_heuristics_ahead(self) -> None:
        """Start computing, in the worker thread, the cost-to-go tables of the goals of queued tasks
        that lack one (in queue order, a few at a time); each is kept on the loop when done, and
        wakes planning.

        Assignment passes over a task whose table is not ready (``FleetState.heuristic_ready``),
        so a new goal never holds the loop for the 50-150 ms its table takes on a large map.

        Where the fleet searches with the grid bound instead, nobody waits for the worker: it
        makes the bounds of queued tasks never tried yet ahead (:meth:`_make_ahead`), and
        planning takes them when it asks.
        """
        if self.fleet.space.made_elsewhere is not None:  # grid bounds: new tasks' tables, in queue order
            tasks = self.fleet.tasks
            self._make_ahead(self.fleet.state.index(tasks[t].goal)
                             for t in itertools.islice(self.fleet.queue, MADE_AHEAD_SCAN) if not tasks[t].attempts)
            return
        if self.fleet.state.heuristic_ready is None:
            return  # tables are made on the loop, as planning needs them (small maps; or the worker failed)
        space, loop = self.fleet.space, asyncio.get_running_loop()
        for task_id in self.fleet.queue:
            if len(self._computing) >= HEURISTIC_AHEAD:
                break
            task = self.fleet.tasks.get(task_id)
            if task is None:
                continue
            goal = self.fleet.state.index(task.goal)
            if goal in self._computing or space.has_cost_to_go(goal):
                continue
            self._computing.add(goal)
            future = self._heuristics.submit(space.compute_cost_to_go, goal)
            future.add_done_callback(lambda done, goal=goal: loop.call_soon_threadsafe(self._keep_heuristic, goal, done))

    def _make_ahead(self, goals: Iterable[int]) -> None:
        """Have the worker make the grid bound of these goals (new tasks') while the loop plans.

        Why: on the League of Robot Runners' warehouses a bound table is 0.85 ms of compiled work
        (141,000 states) for each task, a third of what planning a task costs the loop, and the
        worker runs it on the other core (it lets go of the interpreter lock).  The table is taken
        when planning asks for it (:meth:`_take_made_ahead`), not handed over through the loop:
        that hop waited behind turns of the wire, 4 tables at a time, and let a queue of 500
        tasks wait seconds (WORKER_TABLES_FROM_STATES).  At most :data:`MADE_AHEAD` are kept
        (1.1 MB each); when that many wait, more are asked for as planning takes them
        (:meth:`_compute_heuristics_ahead`), and one nobody took for :data:`MADE_AHEAD_KEPT_S`
        makes room."""
        space = self.fleet.space
        now = time.monotonic()
        for goal in goals:
            if goal in self._made_ahead or space.has_cost_to_go(goal):
                continue
            if len(self._made_ahead) >= MADE_AHEAD:
                oldest, (future, asked_at) = next(iter(self._made_ahead.items()))
                if now - asked_at < MADE_AHEAD_KEPT_S:
                    return  # full of tables about to be taken
                del self._made_ahead[oldest]
                future.cancel()
            self._made_ahead[goal] = (self._heuristics.submit(space.compute_cost_to_go, goal), now)
            self.tables_ahead["asked"] += 1

    def _take_made_ahead(self, goal: int) -> np.ndarray | None:
        """The worker's table for ``goal`` if it was asked for one (``SearchSpace.made_elsewhere``):
        waited for if the worker is making it now (under a millisecond), None if it has not begun
        (it is taken off the worker's list, and planning makes it on the loop as before)."""
        found = self._made_ahead.pop(goal, None)
        if found is None:
            return None
        future = found[0]
        if future.cancel():
            self.tables_ahead["not_begun"] += 1
            return None
        try:
            table = future.result()
            self.tables_ahead["taken"] += 1
            return table
        except Exception as exc:  # a bug: logged; planning makes the table itself
            self.log.error("cost-to-go-failed", goal=goal, error=repr(exc))
            return None

    def _keep_heuristic(self, goal: int, done: Future) -> None:
        self._computing.discard(goal)
        if done.cancelled():
            return
        error = done.exception()
        if error is not None:  # a bug: logged; the task's table is then made the usual way
            self.fleet.state.heuristic_ready = None
            self.log.error("cost-to-go-failed", goal=goal, error=repr(error))
        else:
            self.fleet.space.keep_cost_to_go(goal, done.result())
        self._planning_wanted.set()

    def _held(self, what: str, began: tuple[float, float]) -> None:
        """Note that ``what`` held the event loop since ``began`` (:func:`_clock_in`): the wall time
        (the status's ``loop_holds``) and the loop thread's CPU time in it (``loop_work``; on a
        busy machine the two differ by the time the system gave to other processes)."""
        for holds, spent in ((self.loop_holds, time.perf_counter() - began[0]),
                             (self.loop_work, time.thread_time() - began[1])):
            log = holds.get(what)
            if log is None:
                log = holds[what] = LatencyLog()
            log.add(spent)

    def _mark_silent(self, step: int) -> None:
        for robot in self.fleet.silent_robots(step, self.settings.progress_timeout_steps):
            self.log.warning("robot-silent", robot=robot, step=step,
                             last_progress_step=self.fleet.robots[robot].last_progress_step)

    def _guarded(self, what: str, call, **fields: Any) -> Any:
        """Run ``call``; an exception (a bug) is counted and logged with its traceback, not raised.

        The daemon must keep serving whatever one message or one phase does; the count
        (``internal-error`` in the status) and the traceback in the log say that it happened.
        """
        try:
            return call()
        except Exception as exc:
            self.fleet.reject_undecodable("internal-error")
            self.log.error(f"{what}-failed", error=repr(exc), traceback=traceback.format_exc(), **fields)
            return None

    def _log_fleet_events(self) -> None:
        """What the fleet noted for the log (robots stranded, implausible reports, claims...)."""
        while self.fleet.newly_stranded:
            robot = self.fleet.newly_stranded.pop()
            self.log.warning("robot-stranded", robot=robot, step=self.step,
                             detail="held where it may be; the robots planned through there were re-routed")
        events, self.fleet.events = self.fleet.events, []
        for event, fields in events:
            self.log.warning(event, **fields)

    # -- incoming -----------------------------------------------------------------------
    def _on_batch(self, batch: list[Incoming]) -> None:
        """Take a batch the bridge posted; batches that come while one is pending are merged.

        Under a stream of progress the bridge posts many small batches, each as soon as it has
        one.  Handled one by one they cost one fsync'd commit each, the loop falls behind, the
        backlog of callbacks grows without bound and even SIGTERM waits behind it.  Merged,
        whatever piled up while the loop was busy is handled with one commit.

        Progress waits in its own line, behind everything else (announces and the liveliness
        tokens they wait for, tasks, queries): those are few and each has someone waiting for an
        answer with a time-out (a robot's announce, 2 s a try), while a backlog of progress from a
        thousand robots, on a machine that gives the daemon little time, can be seconds long.
        Within each line the order is kept.

        The reports of robots without an order come last of all: at 1 s steps every robot reports
        at the same moment, and of a thousand robots most are idle and only say they are still
        there, while a report of a robot that drives may let the robots behind it go on (its
        releases waited behind the whole burst: progress -> releases 56 ms at the median).
        A robot's reports stay in order unless it got an order in between; a report overtaken
        by a later one of the same robot is then refused as stale, and says nothing new.  Once an
        idle robot's report has waited half a step, its newer report replaces it: with 5,000
        robots on a starved machine the line of idle reports grew to 20 s, every report came
        stale and robots counted as silent.  (Within half a step every report is handled, so
        each bad one is refused and counted.)
        """
        if self._stopping.is_set():
            self._drop(batch)
            return
        self._serve_fast_lane()
        for item in batch:
            if item.kind == "progress":
                robot = self._robot_of(item.key)
                record = self.fleet.robots.get(robot) if robot is not None else None
                if robot is None or record is not None and record.task is not None:
                    self._pending.append(item)
                else:
                    waiting = self._idle_reports.get(robot)
                    if waiting is None:
                        self._idle_reports[robot] = [item]
                    elif item.received - waiting[0].received > self.settings.step_seconds / 2:
                        self.superseded_reports += len(waiting)  # a backlog: only the newest counts
                        waiting[:] = [item]  # keeps its robot's place in the line
                    else:
                        waiting.append(item)
                continue
            self._urgent.append(item)
            if item.kind == "announce":
                robot = self._robot_of(item.key)
                if robot is not None:
                    self._newest_announce[robot] = item
        if not self._drain_scheduled:
            self._drain_scheduled = True
            asyncio.get_running_loop().call_soon(self._drain)

    def _drain(self) -> None:
        """Handle what is pending, in chunks each published on its own, for up to ``wire_slice_s``;
        whatever is left is handled on the loop's next turn, after the others' work got its turn.

        The wire's turn is ten times planning's (50 ms against 5): a robot that waits is waiting
        for the release in a chunk, published as soon as the chunk is done, so a long turn costs
        nobody latency, while short turns behind planning slices let a backlog of progress grow
        (at 1,000 robots and 0.3 s steps on a starved daemon: releases 2 s late at the median).
        Planning still gets a slice after every turn.

        Idle robots' reports alone get a turn of ``idle_slice_s`` (2 ms) while planning has work
        waiting: they only say that a robot is still where it was, and with 5,000 robots
        reporting every second, 50 ms turns of them between 5 ms planning slices held planning
        to a tenth of the loop (put -> planned p99 2.4 s, the loop's messages waiting 0.75 s at
        the median), 10 ms turns to a third of it during the burst (p99 0.76-1.42 s; with 2 ms
        and the tables made ahead, 0.42-1.15 s, median 0.48 s:
        bench/results/execution-lorr-5000-made-ahead.md).  The line of idle reports holds one
        report a robot once it is half a step behind (``_on_batch``), so what waits longer is
        superseded, not handled late."""
        self._drain_scheduled = False
        if self._stopping.is_set():
            batch = self._urgent + self._pending + [i for items in self._idle_reports.values() for i in items]
            self._pending, self._urgent, self._idle_reports = [], [], {}
            self._drop(batch)
            return
        began = _clock_in()
        while self._urgent or self._pending or self._idle_reports:  # at least one chunk a turn
            self._serve_fast_lane()
            line = self._urgent or self._pending
            if line:
                batch = line[:WIRE_CHUNK]
                del line[:WIRE_CHUNK]
            else:
                batch = []
                for robot in list(itertools.islice(self._idle_reports, WIRE_CHUNK)):
                    batch += self._idle_reports.pop(robot)
                line = self._pending  # what the fast lane leaves of them goes first there
            line[:0] = self._process(batch, give_way=True)
            spent = time.perf_counter() - began[0]
            if spent >= self.settings.wire_slice_s:
                break
            if spent >= self.settings.idle_slice_s and not (self._urgent or self._pending) and self._planning_waits():
                break  # only idle robots' reports are left: planning first
        self._held("wire", began)
        if (self._urgent or self._pending or self._idle_reports) and not self._drain_scheduled:
            self._drain_scheduled = True
            asyncio.get_running_loop().call_soon(self._drain)

    def _serve_fast_lane(self) -> None:
        """Handle the fast lane's reports now (:class:`FastLane`): the progress of robots that
        others wait for at the release gate, whose releases those robots are standing for.

        Called at every pause in the loop's work: before each chunk of the wire's backlog,
        before and after each planning slice (which also ends early, between two tries, when the
        lane has reports: ``Fleet.assign``'s ``interrupt``), before each of the tick's phases and
        parts.  So a release waits for at most one piece of work, not for the backlog of the
        whole fleet's reports (at 1,000 robots reporting every second: progress -> releases
        33 ms at the median, 45 ms p99 before this).  An older report of the same robot still
        in line behind is then passed over, as superseded (:meth:`_process`)."""
        if not self.fast_lane.items or self._stopping.is_set():
            return
        batch = self.fast_lane.take()
        self.fast_lane_reports += len(batch)
        self._process(batch)
        for item in batch:
            robot = self._robot_of(item.key)
            if robot is not None:
                self._served_ahead[robot] = item.received

    def _refresh_fast_lane(self) -> None:
        """Point the fast lane at the progress keys of the robots others wait for now."""
        gate = self.fleet.gate
        if gate.waited_on_changes == self._fast_lane_version:
            return
        self._fast_lane_version = gate.waited_on_changes
        keys = []
        for robot in gate.waited_on():
            key = self._progress_keys.get(robot)
            if key is None:
                try:
                    key = self._progress_keys[robot] = self.keys.robot(robot, "progress")
                except ProtocolError:  # not an id a key can carry: it never reports anyway
                    continue
            keys.append(key)
        self.fast_lane.keys = frozenset(keys)

    def _planning_waits(self) -> bool:
        """Has planning work to do (a round under way, or woken for a new one)?"""
        return self.fleet.more_to_assign or self._planning_wanted.is_set()

    @staticmethod
    def _drop(batch: list[Incoming]) -> None:
        """Shutting down: input not handled yet is not answered (nothing was accepted from it)."""
        for item in batch:
            if item.query is not None:
                try:
                    item.query.drop()
                except Exception:  # the session may be closed already
                    pass

    def _process(self, batch: list[Incoming], *, give_way: bool = False) -> list[Incoming]:
        """Handle a batch: each message on its own, then the releases its progress unlocks, then
        one commit.  Accepted tasks and finished robots wake the planning task.

        With ``give_way`` the batch ends early, after the message under way, once the fast lane
        has a report (a chunk of 64 took up to 20 ms); what is left is returned, for the caller
        to put back at the head of its line.

        An exception in one message is counted and logged with its traceback; the others' messages
        are kept, committed and published as usual.
        """
        outbox: list[Message] = []
        rest: list[Incoming] = []
        now = time.perf_counter()
        if self._served_ahead:
            batch = [item for item in batch if not self._overtaken(item)]
        lane = self.fast_lane.items
        for i, item in enumerate(batch):
            if give_way and lane and i:
                batch, rest = batch[:i], batch[i:]
                break
            self.wire_wait.add(now - item.received)
            try:
                outbox += self._handle(item)
            except Exception as exc:  # never die of one message
                self.fleet.reject_undecodable("internal-error")
                self.log.error("handler-failed", kind=item.kind, key=item.key, error=repr(exc),
                               traceback=traceback.format_exc())
                if item.query is not None:
                    query, answer = item.query, f"internal error: {exc!r}".encode()  # now: `exc` is deleted when the except block ends
                    self._guarded("reply", lambda: reply_error(query, answer))
            outbox += self.fleet.outbox
            self.fleet.outbox = []
        accepted = any(isinstance(m, TaskStatus) and m.state == "accepted" for m in outbox)
        if accepted or any(isinstance(m, TaskStatus) and m.state == "done" for m in outbox):
            self._planning_wanted.set()  # a task to plan, or a robot free for one
        reports = [item for item in batch if item.kind == "progress"]
        unlocking: list[Incoming] = []  # reports of robots that others waited for
        if reports:  # robots that waited for these may go on now
            movers = {robot for robot in (self._robot_of(item.key) for item in reports) if robot is not None}
            waited_on = set(self.fleet.gate.waited_on()) & movers
            unlocking = [item for item in reports if self._robot_of(item.key) in waited_on]
            releases = self._guarded("release", lambda: self.fleet.release_waiting_on(movers, self.step)) or []
            if not releases:
                unlocking = []
            outbox += releases
        self._commit_and_publish(outbox)
        if unlocking:
            self.release_latency.add(time.perf_counter() - min(item.received for item in unlocking))
        self._log_fleet_events()
        if accepted and self.fleet.space.made_elsewhere is not None:
            self._make_ahead([self.fleet.state.index(self.fleet.tasks[m.task_id].goal) for m in outbox
                              if isinstance(m, TaskStatus) and m.state == "accepted" and m.task_id in self.fleet.tasks])
        if accepted and self.fleet.state.heuristic_ready is None:
            # a new task gets its slice now, after this chunk's releases are out, instead of
            # after the rest of the backlog and the tick's phases (which cost it 50-150 ms of
            # planning latency on a busy loop); only where its table needs no worker thread
            self._plan_slice()
        return rest

    def _overtaken(self, item: Incoming) -> bool:
        """A progress report older than one of the same robot's the fast lane handled already:
        it says nothing new (handled, it would be refused as stale), so it is passed over."""
        if item.kind != "progress":
            return False
        robot = self._robot_of(item.key)
        ahead = self._served_ahead.get(robot) if robot is not None else None
        if ahead is None:
            return False
        if item.received >= ahead:
            del self._served_ahead[robot]  # this one is newer: nothing behind it is older
            return False
        self.superseded_reports += 1
        return True

    def _robot_of(self, key: str) -> str | None:
        """:meth:`Keys.robot_of`, remembered: every robot publishes on the same keys every step."""
        if key in self._robot_of_key:
            return self._robot_of_key[key]
        if len(self._robot_of_key) > 1 << 17:
            self._robot_of_key.clear()
        robot = self._robot_of_key[key] = self.keys.robot_of(key)
        return robot

    def _handle(self, item: Incoming) -> list[Message]:
        handler = getattr(self, f"_on_{item.kind}")
        return handler(item) or []

    def _on_task(self, item: Incoming) -> list[Message]:
        received = time.perf_counter()
        try:
            task = protocol.decode_task(item.payload, limit=self.settings.max_payload)
        except ProtocolError as err:
            self.fleet.reject_undecodable(err.code)
            task_id = protocol.task_id_of(item.payload) if err.code != "too-large" else None
            self.log.warning("task-rejected", reason=err.code, detail=err.detail, task=task_id,
                             bytes=len(item.payload))
            if task_id is not None and task_id not in self.fleet.tasks:
                return [TaskStatus(task_id=task_id, state="rejected", reason=str(err))]
            return []
        out = self.fleet.submit(task, self.step)
        status = out[0]
        if status.state == "accepted":
            self.latency.received[task.id] = received
            self.log.info("task-accepted", task=task.id, goal=task.goal or None, goals=task.goals, robot=task.robot,
                          priority=task.priority)
        else:
            self.log.warning("task-rejected", task=task.id, reason=status.reason)
        return out

    def _on_progress(self, item: Incoming) -> list[Message]:
        try:
            msg = protocol.decode(Progress, item.payload, limit=self.settings.max_payload)
        except ProtocolError as err:
            self.fleet.reject_undecodable(err.code)
            self.log.warning("progress-rejected", key=item.key, reason=str(err))
            return []
        robot = self._robot_of(item.key)
        if robot != msg.robot:
            self.fleet.reject_undecodable("wrong-robot")
            self.log.warning("progress-rejected", key=item.key, reason=f"message names robot {msg.robot!r}")
            return []
        return self.fleet.progress(msg.robot, msg.step, msg.node, msg.heading, msg.order_id, msg.plan_index,
                                   released_index=msg.released_index, now=self.step)

    def _on_alive(self, item: Incoming) -> list[Message]:
        robot = self.keys.robot_of(item.key)
        if robot is not None:
            # zenoh-python 1.10's SampleKind has no ``.name``: the bridge hands us "SampleKind.PUT"
            alive = str(item.sample_kind).rsplit(".", 1)[-1] == "PUT"
            self.fleet.set_alive(robot, alive, self.step)
            self.log.info("robot-alive" if alive else "robot-lost", robot=robot)
            if alive:
                for waiting, msg, _ in self._awaiting_token.pop(robot, []):
                    self._answer_announce(waiting, msg)
            record = self.fleet.robots.get(robot)
            if alive and record is not None and record.task is not None and record.plan:
                # Back after a reconnect (its own, or our restart): it may have missed its plan or
                # releases meanwhile.  Send the current plan again (same order update id, so the
                # robot takes it as a re-send) and a Release of everything released so far (a
                # follower that ignores a re-sent plan still takes the release).
                return [RobotPlan.from_path(record.id, record.task, record.order_update, record.plan_start,
                                            record.plan, self.epoch, self.settings.step_seconds,
                                            released_index=record.released_index),
                        Release(robot=record.id, order_id=record.task, order_update_id=record.order_update,
                                released_index=record.released_index)]
        return []

    def _on_announce(self, item: Incoming) -> list[Message]:
        robot = self._robot_of(item.key)
        if robot is not None and self._newest_announce.get(robot, item) is not item:
            # the robot asked again since: it gave up on this query, and answering it would only
            # put off the answer it waits for (a backlog of such answers once kept 4,140 robots out)
            self.superseded_announces += 1
            self._guarded("drop", item.query.drop)
            return []
        if robot is not None and self._newest_announce.get(robot) is item:
            del self._newest_announce[robot]
        try:
            msg = protocol.decode(Announce, item.payload, limit=self.settings.max_payload)
            if msg.robot != robot:
                raise ProtocolError("wrong-robot", f"announce on the key of robot {robot!r} names {msg.robot!r}")
        except ProtocolError as err:
            self.fleet.reject_undecodable(err.code)
            answer = protocol.AnnounceReply(robot=robot or "", ok=False, reason=str(err))
            reply(item.query, item.key, encode(answer))
            return []
        if msg.robot not in self.fleet.tokens:
            # the token is declared just before the announce, but may reach us just after it
            waiting = self._awaiting_token.setdefault(msg.robot, [])
            for older, _, _ in waiting:  # it asked again: only the newest query has someone waiting on it
                self.superseded_announces += 1
                self._guarded("drop", older.query.drop)
            waiting[:] = [(item, msg, time.monotonic() + ANNOUNCE_TOKEN_WAIT_S)]
            return []
        self._answer_announce(item, msg)
        return []

    def _answer_announce(self, item: Incoming, msg: protocol.Announce) -> None:
        answer = self.fleet.announce(msg.robot, msg.node, msg.heading, self.step)
        answer.epoch, answer.step_seconds, answer.step = self.epoch, self.settings.step_seconds, self.step
        self._commit_and_publish(self.fleet.outbox)  # a task it was executing is queued again
        self.fleet.outbox = []
        reply(item.query, item.key, encode(answer))
        self.announce_latency.add(time.perf_counter() - item.received)
        self.log.info("robot-announced" if answer.ok else "announce-refused", robot=msg.robot, node=msg.node,
                      reason=answer.reason)

    def _expire_announces(self) -> None:
        """Refuse the announces whose robot's liveliness token did not come in time (phantoms)."""
        now = time.monotonic()
        for robot in list(self._awaiting_token):
            waiting = self._awaiting_token[robot]
            for entry in [e for e in waiting if e[2] <= now]:
                waiting.remove(entry)
                self._answer_announce(entry[0], entry[1])  # no token: the fleet refuses it, with the reason
            if not waiting:
                del self._awaiting_token[robot]

    def _on_timeline(self, item: Incoming) -> list[Message]:
        since = max(0, self.step - self.settings.history_steps)
        reply(item.query, item.key, encode(self.fleet.timeline_document(self.graph.name, since)))
        return []

    def _on_status(self, item: Incoming) -> list[Message]:
        parameters = getattr(item.query, "parameters", None)
        summary = parameters is not None and parameters.get("robots") == "none"  # Keys.status_summary
        reply(item.query, item.key, encode(self.status_document(robots=not summary)))
        return []

    def _on_task_status(self, item: Incoming) -> list[Message]:
        """A task's status as it is now, for a dispatcher that may have missed a put.

        Statuses are published after they are committed; a coordinator killed between the two
        has the new state on disk and never said it, and a dispatcher whose session was down for
        a moment missed what was said meanwhile.  Asking is how either catches up.
        """
        task_id = self.keys.task_of(item.key)
        status = None if task_id is None else self.fleet.task_status(task_id)
        if status is None:
            what = f"no task {task_id!r}" if task_id is not None else "ask for one task: tasks/<id>/status"
            reply_error(item.query, what.encode())
        else:
            reply(item.query, item.key, encode(status))
        return []

    def _on_map(self, item: Incoming) -> list[Message]:
        reply(item.query, item.key, self._map_doc)
        return []

    def _on_clock(self, item: Incoming) -> list[Message]:
        reply(item.query, item.key, encode(self.clock()))
        return []

    # -- outgoing -----------------------------------------------------------------------
    def status_document(self, robots: bool = True) -> dict[str, Any]:
        """The status queryable's document; without ``robots`` its per-robot map is left empty
        (with 5,000 robots that map alone held the loop for tens of milliseconds a query)."""
        f = self.fleet
        return {
            "version": protocol.SCHEMA_VERSION,
            "fleet": self.keys.fleet,
            "map": self.graph.name,
            "step": self.step,
            "epoch": self.epoch,
            "step_seconds": self.settings.step_seconds,
            "robots": {r.id: {"node": r.node, "idle": r.idle, "alive": r.alive, "silent": r.silent,
                              "task": None if r.stranded else r.task, "stranded": r.stranded,
                              "last_progress_step": r.last_progress_step} for r in f.robots.values()} if robots else {},
            "robot_count": len(f.robots),
            "tasks": f.task_counts(),
            "queued": len(f.queue),
            "planning_latency": self.latency.percentiles(),
            "release_latency": self.release_latency.percentiles(),
            "announce_latency": self.announce_latency.percentiles(),
            "announces_superseded": self.superseded_announces,
            "reports_superseded": self.superseded_reports,
            "fast_lane": {"robots": len(self.fast_lane.keys), "reports": self.fast_lane_reports},
            "tables_made_ahead": dict(self.tables_ahead),
            "wire_wait": self.wire_wait.percentiles(),
            "collector": {**{f"gen{g}": log.summary() for g, log in self.collector_pauses.items() if log.samples},
                          "frozen": self.collector.frozen, "sweeps": self.collector.sweeps,
                          "collected": list(self.collector.collected)},
            "loop_holds": {what: log.summary() for what, log in sorted(self.loop_holds.items()) if log.samples},
            "loop_work": {what: log.summary() for what, log in sorted(self.loop_work.items()) if log.samples},
            "rejected": dict(f.counters.rejected),
            "plans_sent": f.counters.plans_sent,
            "aside_moves": f.counters.aside_moves,
            "tasks_done": f.counters.tasks_done,
            "counters": {name: value for name, value in asdict(f.counters).items() if name != "rejected"},
        }

    def _save(self) -> None:
        if self.store is not None:
            self.store.save(self.fleet)

    def _commit_and_publish(self, outbox: list[Message]) -> None:
        self._refresh_fast_lane()
        if not outbox:
            self._save()
            return
        self._save()  # durable before anyone hears of it
        for m in outbox:
            if isinstance(m, TaskStatus):
                self._put(self.keys.task_status(m.task_id), encode(m))
                if m.state == "planned":
                    self.latency.planned(m.task_id)
                elif m.state in ("failed", "rejected"):
                    self.latency.received.pop(m.task_id, None)  # never planned: no latency to keep
                self.log.info("task-status", task=m.task_id, state=m.state, robot=m.robot, reason=m.reason or None)
            elif isinstance(m, RobotPlan):
                self._put(self.keys.robot(m.robot, "plan"), encode(m))
                self.log.info("plan-sent", robot=m.robot, order=m.order_id, start=m.start_step,
                              arrival=m.start_step + len(m.path) - 1, released=m.released_index)
            elif isinstance(m, Release):
                self._put(self.keys.robot(m.robot, "release"), encode(m))
                self.log.debug("released", robot=m.robot, order=m.order_id, index=m.released_index)

    def _put(self, key: str, payload: bytes) -> None:
        if self.session is not None:
            self.session.put(key, payload)


# -- command line ---------------------------------------------------------------------------

def add_arguments(parser) -> None:
    parser.add_argument("--map", required=True, help="map file (.map, .yaml native or Open-RMF)")
    parser.add_argument("--eight-connected", action="store_true", help="grid maps: allow diagonal moves")
    parser.add_argument("--level", help="Open-RMF nav graphs: the level to serve")
    parser.add_argument("--fleet", default="default", help="fleet name: the key prefix is chronofleet/<fleet> (default: default)")
    parser.add_argument("--step-seconds", type=float, default=1.0, help="length of one time step (default 1 s)")
    parser.add_argument("--data", metavar="DIR", help="keep tasks, plans and robots in DIR/coordinator.sqlite; "
                        "after a crash the daemon resumes from it, and refuses to start (exit 2) on state "
                        "it cannot read in full (docs/formats.md)")
    parser.add_argument("--reset-state", action="store_true",
                        help="start afresh: move the state files in --data DIR into DIR/aside-<time>/ "
                             "(nothing is deleted), e.g. after the coordinator refused damaged state")
    parser.add_argument("--lead-steps", type=int, default=2,
                        help="steps between planning and a robot's first move, for the plan to reach it (default 2)")
    parser.add_argument("--progress-timeout", type=int, default=50, metavar="STEPS",
                        help="a robot that sends no progress for this many steps gets no new tasks (default 50)")
    parser.add_argument("--strand-after", type=float, default=10.0, metavar="SECONDS",
                        help="a robot lost (or silent) this long while driving is held where it may be and "
                             "the others are routed around it (default 10; at least the progress timeout)")
    parser.add_argument("--replan-delay", type=int, default=8, metavar="STEPS",
                        help="a robot slow by its own measured pace and this many steps behind its plan is "
                             "re-timed and planned at its pace; those waiting for it are re-routed "
                             "(default 8; 0: never; see docs/planning.md)")
    parser.add_argument("--retry-backoff", type=int, default=1, metavar="STEPS",
                        help="a task that failed to plan is tried again after 1, 2, 4, ... steps, at most "
                             "STEPS (default 1: every step)")
    parser.add_argument("--detour-limit", type=float, default=DETOUR_FACTOR, metavar="FACTOR",
                        help=f"a task's plan may take at most FACTOR times the steps of its robot's free route "
                             f"(plus 2, and the wait for its goal); with no such path the task is tried again "
                             f"later, for its first {DETOUR_TRIES} tries (default {DETOUR_FACTOR}; 0: take any path "
                             f"found: planned sooner, fewer tasks done; see docs/planning.md)")
    parser.add_argument("--planning-slice", type=float, default=5.0, metavar="MS",
                        help="plan for about this long at a time before handling what arrived meanwhile "
                             "(default 5 ms; a slice ends after the task that passes it)")
    parser.add_argument("--collector", choices=["python", "frozen", "settled"], default="frozen",
                        help="frozen (default): after start-up its heap (the map's search space above all) is "
                             "frozen out of Python's garbage collector, whose full collections then walk only "
                             "what came since (at 5,000 robots 50-140 ms instead of 350 ms); python: the "
                             "collector as it comes; settled: frozen, and full collections once an hour "
                             "instead of every minute or two (see coordinator/collector.py for what each "
                             "measured). Every collection's pause is in the status (collector)")
    parser.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    parser.add_argument("--log-format", choices=FORMATS, default=None,
                        help="text: one readable line an event; json: one JSON object a line, for tools "
                             "(default: text on a terminal, json otherwise)")
    parser.add_argument("--profile", metavar="FILE",
                        help="profile the event loop (cProfile) and write the stats to FILE on exit, "
                             "for `python -m pstats FILE`")
    add_connection_options(parser, Role.COORDINATOR)


def run_from_args(args) -> int:
    from chronofleet.connection.zenoh_log import enable_zenoh_log
    from chronofleet.files.maps import load_map

    if not (args.step_seconds > 0 and math.isfinite(args.step_seconds)):
        raise UsageError(f"--step-seconds must be a positive number of seconds, got {args.step_seconds}")
    for option, value, least in (("--lead-steps", args.lead_steps, 0), ("--progress-timeout", args.progress_timeout, 1),
                                 ("--strand-after", args.strand_after, 0), ("--replan-delay", args.replan_delay, 0),
                                 ("--retry-backoff", args.retry_backoff, 1), ("--planning-slice", args.planning_slice, 0),
                                 ("--detour-limit", args.detour_limit, 0)):
        if not (value >= least and math.isfinite(value)):
            raise UsageError(f"{option} must be at least {least}, got {value}")
    if 0 < args.detour_limit < 1:
        raise UsageError(f"--detour-limit must be 0 (no limit) or at least 1 (the free route itself), got {args.detour_limit}")
    if args.reset_state and not args.data:
        raise UsageError("--reset-state needs --data DIR: the folder whose state to move aside")
    graph = load_map(args.map, eight_connected=args.eight_connected, level=args.level)
    keys = Keys(args.fleet)
    connection = ConnectionSettings.from_args(args, Role.COORDINATOR)
    config = connection.config()  # a bad --config file or endpoint: one line now, before anything starts
    if connection.zenoh_log is not None:
        enable_zenoh_log(connection.zenoh_log)
    settings = DaemonSettings(step_seconds=args.step_seconds, data_dir=Path(args.data) if args.data else None,
                              lead_steps=args.lead_steps, progress_timeout_steps=args.progress_timeout,
                              strand_after_s=args.strand_after, replan_delay_steps=args.replan_delay,
                              retry_backoff_steps=args.retry_backoff, planning_slice_s=args.planning_slice / 1000.0,
                              collector=args.collector, detour_factor=args.detour_limit)
    log = EventLog(args.log_level, format=args.log_format or default_format(), component="coordinator")
    coordinator = Coordinator(graph, keys, config, settings, log, reset_state=args.reset_state)
    if not args.profile:
        asyncio.run(coordinator.run())
        return 0
    import cProfile  # a developer's view of where the event loop's time goes

    profiler = cProfile.Profile()
    try:
        profiler.runcall(asyncio.run, coordinator.run())
    finally:
        profiler.dump_stats(args.profile)
    return 0
