"""``python -m chronofleet.bench.soak [--quick]``: the crash soak of issue 10, run for real and audited from outside.

The fleet's first promise is that robots never meet, and a promise about crashes can only be
checked by crashing things.  So this starts the real processes on a free 127.0.0.1 port (with
:class:`chronofleet.coordinator.local_fleet.LocalFleet`, whose processes are killed, paused and
started again as below) -- the coordinator daemon (durable: ``--data``), two ``chronofleet swarm``
processes (robots ``a..`` and ``b..``) -- keeps a lifelong stream of random tasks open, and meanwhile, at seeded random
moments:

* SIGKILLs the coordinator and starts it again with the same command (``--coordinator-kills``,
  ``--kill-gap`` seconds apart);
* SIGKILLs a swarm (its whole process group: the parent and its workers, as a host crash
  would) and starts it again with the same command (``--swarm-kills``);
* SIGSTOPs a swarm's process group for ``--pause-seconds`` and SIGCONTs it (``--pauses``): a
  hung host whose robots stop reporting but keep their sessions until the lease runs out.

Why record from outside
    What the robots did must be known even for the processes that are killed (a swarm's own
    ``--record`` is written only when it stops cleanly).  This process subscribes to every
    robot's progress itself (:class:`chronofleet.coordinator.live_audit.RunRecorder`, the recorder of
    ``chronofleet audit --live``) and keeps every report.  Its session goes through the
    coordinator's router, so while the coordinator is down (a few seconds per restart) it hears
    nothing, although the robots keep driving what they were released for.  Those steps are filled
    from the swarms' own recordings where a swarm lived to write one (every swarm is stopped
    cleanly at the end, so only the tracks of killed incarnations are missing), and otherwise
    assumed to be where the robot was last seen.  Every executed conflict says where its
    positions come from: ``reported`` (both robots said so at that step), ``swarm-record`` or
    ``assumed``.  ``--topology separate-router`` makes this process the Zenoh router and the
    coordinator a client of it: then nothing is missed, and a coordinator crash no longer cuts
    the robots off (a different fault: robots keep their sessions and tokens).

What is reported
    Executed conflicts (the independent audit, :mod:`chronofleet.shared.audit`, of the merged recording),
    tasks accepted / done / failed (with reasons) / never final ("lost") / done twice (from the
    statuses this process heard and from each coordinator's log, which also holds what was
    published while this process was cut off), the recovery time after each coordinator restart
    (from the restart until the first plan is sent, and until the first task is planned), and
    the coordinator's warnings and errors per incarnation.  For every conflict the folder of the
    run (``--files``) gets the context needed to find its cause: the faults before it, both
    robots' reports around it, the plans they drove and the coordinator's log lines about them
    (``conflicts.md``); for every task that never ended, its statuses, its robot's last reports and
    plans and the coordinator's log lines about either (``lost.md``).  The report is ``bench/results/soak.md`` (``soak-quick.md``) and the raw
    numbers ``soak.json``; the run itself is kept as a ``chronofleet-run`` document
    (``run.json``: ``chronofleet audit run.json`` audits it again) next to the logs.

Robots that restart must come back where they physically were.  By default (``--restart-at
state``) every swarm runs with ``--state`` (a folder in the run folder): it keeps each robot's
stopping point on disk and a restarted swarm brings its robots back there, as a robot keeps its
localisation.  With ``--restart-at last-report`` a swarm's starts file is rewritten before each
restart with every robot's last reported node instead (the simulated robot had at most one more
step driven, and nobody was released behind it for that step).  ``--restart-at first-start`` restarts on the first start nodes instead: the robots
teleport, and every conflict that follows is the simulation's fault (the report marks conflicts
where a robot stood where it had just reappeared).  ``--swarm-args`` (e.g. ``--swarm-args
"--state {state}"``) are passed to every start of a swarm, with ``{state}`` replaced by that
swarm's own file in the run folder and ``{swarm}`` by its name, for a swarm that keeps its
robots' positions itself.  A swarm that ends by itself (it gives up on all its robots when the
coordinator refuses one announce) is started again a few seconds later, for as long as the run
lasts.
"""

from __future__ import annotations

import argparse
import heapq
import json
import random
import shlex
import shutil
import sys
import threading
import time
from collections import Counter, defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import zenoh

from chronofleet.bench import MAPS_DIR, RESULTS_DIR, machine_description, markdown_table
from chronofleet.bench.execution import LifelongFeeder
from chronofleet.files.logs import UNSTRUCTURED, read_events
from chronofleet.files.maps import load_map
from chronofleet.files.plans import read_plan_document
from chronofleet.robot_client.swarm import robot_ids
from chronofleet.coordinator.local_fleet import FleetProcess, LocalFleet
from chronofleet.coordinator.dispatcher import Dispatcher
from chronofleet.coordinator.live_audit import RunRecorder, run_document, write_run
from chronofleet.connection import session_config
from chronofleet.shared import protocol
from chronofleet.shared.audit import CONFLICT_KINDS, MOVEMENT_KINDS, audit_plan, format_report
from chronofleet.shared.graph import Graph
from chronofleet.shared.plan import Plan, RobotPlan as PlannedPath, is_edge_position, split_edge_position
from chronofleet.shared.protocol import Keys, Progress

FLEET = "soak"
SWARM_NAMES = ("a", "b")
SWARM_RECOVERY_S = 5.0
"""Allowance for a resumed or restarted swarm to be back before the next fault on it."""
CONFLICT_ROWS = 80
"""Executed conflicts listed in the markdown report (the JSON and conflicts.md have all)."""
SWARM_RETRY_S = 3.0
"""A swarm that ended by itself (e.g. a robot's announce was refused) is started again this much later."""
DRAIN_ASK_S = 3.0
"""While draining, the open tasks' statuses are asked for this often (see ``Soak._drain``)."""
COORDINATOR_BACK_S = 60.0
"""How long a restarted coordinator may take to answer again before the run gives up."""


# -- what to run ----------------------------------------------------------------------------

@dataclass
class SoakSpec:
    """The run: fleet, clock, faults and their spacing, all from the command line."""

    robots: int = 30
    step_seconds: float = 0.2
    coordinator_kills: int = 20
    swarm_kills: int = 3
    pauses: int = 3
    pause_seconds: float = 20.0
    kill_gap: tuple[float, float] = (10.0, 30.0)
    swarm_down_seconds: float = 2.0
    warmup_seconds: float = 10.0
    drain_seconds: float = 60.0
    open_tasks: int | None = None
    seed: int = 1
    map: str = str(MAPS_DIR / "warehouse-small.yaml")
    topology: str = "coordinator-router"
    swarm_args: str = ""
    coordinator_args: str = ""
    restart_at: str = "state"
    quick: bool = False

    @property
    def target_open(self) -> int:
        return self.robots if self.open_tasks is None else self.open_tasks


@dataclass(order=True)
class Fault:
    """One scheduled action, ``at`` seconds after the fleet is up."""

    at: float
    kind: str = field(compare=False)   # coordinator-kill, swarm-kill, swarm-pause
    target: str = field(default="coordinator", compare=False)


def fault_schedule(spec: SoakSpec, rng: random.Random) -> list[Fault]:
    """Coordinator kills ``kill_gap`` apart; swarm kills and pauses spread over the same span.

    Swarm faults alternate between the two swarms and are placed in evenly spaced slots (with
    seeded jitter); one is pushed later if need be, so that a swarm is never hit while it is
    paused or still coming back from the fault before.
    """
    faults, at = [], spec.warmup_seconds
    for _ in range(spec.coordinator_kills):
        at += rng.uniform(*spec.kill_gap)
        faults.append(Fault(at, "coordinator-kill"))
    kinds = ["swarm-kill"] * spec.swarm_kills + ["swarm-pause"] * spec.pauses
    # the swarm faults share the coordinator kills' span, or get one of their own without them
    own_span = len(kinds) * (sum(spec.kill_gap) / 2 + spec.pause_seconds)
    span_end = at + rng.uniform(*spec.kill_gap) if spec.coordinator_kills else spec.warmup_seconds + own_span
    rng.shuffle(kinds)
    slot = (span_end - spec.warmup_seconds) / max(1, len(kinds))
    busy_until = dict.fromkeys(SWARM_NAMES, 0.0)
    for i, kind in enumerate(kinds):
        target = SWARM_NAMES[i % len(SWARM_NAMES)]
        at = max(spec.warmup_seconds + i * slot + rng.uniform(0.1, 0.6) * slot, busy_until[target])
        faults.append(Fault(at, kind, target))
        busy_until[target] = at + (spec.pause_seconds if kind == "swarm-pause" else spec.swarm_down_seconds) \
            + SWARM_RECOVERY_S
    return sorted(faults)


def write_scen(graph: Graph, nodes: list[str], path: Path) -> Path:
    """Nodes as the start (and goal) of ``.scen`` rows, for ``chronofleet swarm --starts``.

    A scen row holds a start and a goal; the swarm uses only the start, so the goal repeats it.
    """
    if graph.grid is None:
        raise ValueError(f"map {graph.name} is not a grid map: the soak writes its robots' starts as .scen rows")
    rows = ["version 1"]
    for node in nodes:
        x, y = node.split(",")
        rows.append("\t".join(["0", graph.name, str(graph.grid.width), str(graph.grid.height), x, y, x, y, "0"]))
    path.write_text("\n".join(rows) + "\n")
    return path


def initial_starts(graph: Graph, counts: list[int], seed: int) -> list[list[str]]:
    """Distinct random start nodes, one list per swarm: two swarms that each picked their own
    from their own seed could pick the same node, and the second robot there would be refused."""
    nodes = random.Random(seed).sample(list(graph.nodes), sum(counts))
    out, at = [], 0
    for count in counts:
        out.append(nodes[at:at + count])
        at += count
    return out


# -- tasks and what is heard --------------------------------------------------------------

class SoakFeeder(LifelongFeeder):
    """The lifelong feeder of the execution benchmark, paused while the coordinator is down.

    A task put while no coordinator listens is lost on the wire (nobody accepted it, so that is
    no fault of the fleet): one with no status at all after ``unanswered_s`` stops counting as
    open, so the stream stays ``target`` strong.  Its watch stays, and a late status still counts.
    """

    def __init__(self, *args: Any, unanswered_s: float = 15.0, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.unanswered_s = unanswered_s
        self.paused = threading.Event()
        self.feeding = True

    def _top_up(self) -> None:
        if self.paused.is_set() or not self.feeding:
            return
        now = time.perf_counter()
        watches = self.dispatcher.watches
        self.open = [t for t in self.open if watches[t].seen or now - watches[t].put_at < self.unanswered_s]
        super()._top_up()


class SoakRecorder(RunRecorder):
    """:class:`RunRecorder` that also keeps every report as it came (for the conflict analysis).

    The reports are written to ``progress.jsonl`` and can be replayed into a new recorder
    (:meth:`replay`), so a run folder can be analysed again without running the soak again.
    """

    def __init__(self, keys: Keys):
        super().__init__(keys)
        self.reports: list[tuple[str, int, str, str | None, str | None, int | None, int | None, str, float]] = []

    def add_progress(self, msg: Progress, received_at: float | None = None) -> None:
        super().add_progress(msg)
        with self._lock:
            self.reports.append((msg.robot, msg.step, msg.node, msg.position or msg.node, msg.order_id,
                                 msg.plan_index, msg.released_index, msg.state,
                                 round(self.clock() if received_at is None else received_at, 3)))

    def replay(self, rows: Iterable[list[Any]]) -> None:
        for robot, step, node, position, order, index, released, state, received_at in rows:
            self.add_progress(Progress(robot=robot, step=step, node=node, position=position, order_id=order,
                                       plan_index=index, released_index=released, state=state), received_at)

    def last_nodes(self) -> dict[str, str]:
        """Each robot's last reported node (on a lane: the node it left)."""
        with self._lock:
            return {robot: node for robot, _, node, *_ in self.reports}

    def reported_positions(self) -> dict[str, dict[int, str]]:
        out: dict[str, dict[int, str]] = defaultdict(dict)
        with self._lock:
            for robot, step, _, position, *_ in self.reports:
                out[robot].setdefault(step, position)
        return out


# -- the run ----------------------------------------------------------------------------------

@dataclass
class SoakResult:
    """Everything measured (plain data for the JSON), filled in by :func:`run_soak` and :func:`analyse`."""

    spec: dict[str, Any]
    commands: dict[str, str] = field(default_factory=dict)
    schedule: list[dict[str, Any]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    epoch: float | None = None
    first_step: int | None = None
    last_step: int | None = None
    wall_seconds: float = 0.0
    error: str = ""
    incarnations: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    tasks: dict[str, Any] = field(default_factory=dict)
    recovery: dict[str, Any] = field(default_factory=dict)
    executed: dict[str, Any] = field(default_factory=dict)
    timeline: dict[str, Any] = field(default_factory=dict)
    log_events: dict[str, Any] = field(default_factory=dict)
    swarm_errors: list[str] = field(default_factory=list)
    recording: dict[str, Any] = field(default_factory=dict)
    tasks_put: list[str] = field(default_factory=list)


class Soak:
    """Runs one soak: start, feed, fault, drain, stop.  :func:`analyse` then reads what it left."""

    def __init__(self, spec: SoakSpec, files: Path):
        self.spec = spec
        self.files = files
        self.keys = Keys(FLEET)
        self.graph = load_map(spec.map)
        self.rng = random.Random(spec.seed)
        self.result = SoakResult(spec={**asdict(spec), "kill_gap": list(spec.kill_gap)})
        self.began = time.monotonic()
        counts = [spec.robots - spec.robots // 2, spec.robots // 2]
        self.starts = dict(zip(SWARM_NAMES, initial_starts(self.graph, counts, spec.seed)))
        self.ids = {name: robot_ids(count, name) for name, count in zip(SWARM_NAMES, counts)}
        scens = [write_scen(self.graph, self.starts[name], files / f"starts-{name}.scen") for name in SWARM_NAMES]
        if spec.topology not in ("coordinator-router", "separate-router"):
            raise ValueError(f"--topology must be coordinator-router or separate-router, not {spec.topology!r}")
        # the processes: every start of each writes a log of its own (coordinator-00.log, ...)
        self.fleet = LocalFleet(spec.map, files, fleet=FLEET, step_seconds=spec.step_seconds)
        self.endpoint = self.fleet.endpoint
        self.coordinator_listens = spec.topology == "coordinator-router"
        self.coordinator_args = ("--data", str(files / "data"),
                                 *(() if self.coordinator_listens else ("--connect", self.endpoint)),
                                 "--log-level", "info", *shlex.split(spec.coordinator_args))
        self.swarm_args: dict[str, tuple[int, tuple[str, ...]]] = {}
        for index, (name, count, scen) in enumerate(zip(SWARM_NAMES, counts, scens)):
            extra = shlex.split(spec.swarm_args.format(state=files / f"swarm-{name}.state", swarm=name, files=files))
            if spec.restart_at == "state":  # the swarm keeps its robots' positions itself
                extra += ["--state", str(files / f"swarm-{name}.state")]
            self.swarm_args[name] = (count, ("--id-prefix", name, "--starts", str(scen), "--seed", str(spec.seed + index),
                                             "--announce-timeout", "30",
                                             "--record", str(files / f"swarm-{name}-record.json"), *extra))
        commands = {"coordinator": self.fleet.coordinator_command(*self.coordinator_args, listen=self.coordinator_listens)}
        commands |= {f"swarm-{name}": self.fleet.swarm_command(count, *args)
                     for name, (count, args) in self.swarm_args.items()}
        self.result.commands = {name: " ".join(argv[1:]) for name, argv in commands.items()}
        self.coordinator: FleetProcess | None = None   # each started in run()
        self.swarms: dict[str, FleetProcess] = {}
        self.recorder = SoakRecorder(self.keys)
        self.map_doc: dict[str, Any] | None = None
        self.timeline_doc: dict[str, Any] | None = None

    def note(self, kind: str, **fields: Any) -> None:
        event = {"t": round(time.monotonic() - self.began, 2), "at": round(time.time(), 3), "event": kind, **fields}
        self.result.events.append(event)
        print(f"  [{event['t']:7.1f} s] {kind} " + " ".join(f"{k}={v}" for k, v in fields.items()), flush=True)

    # -- the whole run ----------------------------------------------------------------------
    def run(self) -> SoakResult:
        session = None
        try:
            if not self.coordinator_listens:
                session = zenoh.open(session_config(mode="router", listen=[self.endpoint]))
            self.coordinator = self.fleet.start_coordinator(*self.coordinator_args, log="coordinator-{n:02d}.log",
                                                            listen=self.coordinator_listens, start_new_session=True)
            if session is None:
                session = self.fleet.session(timeout=60.0)
            self._serve(session)
        except Exception as exc:  # a failed run is still reported, with what it saw
            self.result.error = f"{type(exc).__name__}: {exc}"
            self.note("run-error", error=self.result.error)
        finally:
            for swarm in self.swarms.values():
                swarm.stop(timeout=60.0)
            if self.coordinator is not None:
                self.coordinator.stop(timeout=20.0)
            if session is not None:
                session.close()
        self.result.wall_seconds = round(time.monotonic() - self.began, 1)
        processes = {"coordinator": self.coordinator, **{f"swarm-{name}": p for name, p in self.swarms.items()}}
        self.result.incarnations = {name: [asdict(i) for i in p.incarnations]
                                    for name, p in processes.items() if p is not None}
        self.save()
        return self.result

    def save(self) -> None:
        """What was heard and done, as files (``raw.json``, ``progress.jsonl``): :func:`analyse` reads them."""
        plans, statuses, rejected = self.recorder.messages()
        raw = {"spec": asdict(self.spec), "result": asdict(self.result), "map": self.map_doc,
               "timeline": self.timeline_doc, "plans": plans, "task_statuses": statuses, "rejected": rejected,
               "started_at": self.recorder.started_at, "ended_at": time.time()}
        (self.files / "raw.json").write_text(json.dumps(raw) + "\n")
        with open(self.files / "progress.jsonl", "w") as f:
            for row in self.recorder.reports:
                f.write(json.dumps(row) + "\n")

    def _serve(self, session: zenoh.Session) -> None:
        subscribers = [session.declare_subscriber(self.keys.all_robots("progress"), self.recorder.on_progress),
                       session.declare_subscriber(self.keys.all_robots("plan"), self.recorder.on_plan),
                       session.declare_subscriber(self.keys.all_task_status, self.recorder.on_status)]
        dispatcher = Dispatcher(session, self.keys)
        feeder = None
        timeline = None
        try:
            self.map_doc = dispatcher.query_with_retries(self.keys.map, attempts=30, timeout=2.0)
            for name in SWARM_NAMES:
                self._launch_swarm(name)
            known = dispatcher.wait_for_robots(self.spec.robots, timeout=120.0)
            if known < self.spec.robots:
                raise RuntimeError(f"only {known} of {self.spec.robots} robots announced within 120 s")
            status = dispatcher.query_with_retries(self.keys.status)
            self.result.epoch, self.result.first_step = status["epoch"], status["step"]
            self.note("fleet-up", robots=known, step=status["step"])
            feeder = SoakFeeder(dispatcher, list(self.graph.nodes), target=self.spec.target_open,
                                max_tasks=100_000, seed=self.spec.seed, prefix=f"soak{self.spec.seed}-")
            feeder.start()
            schedule = fault_schedule(self.spec, self.rng)
            self.result.schedule = [asdict(f) for f in schedule]
            self._run_faults(schedule, dispatcher, feeder)
            self._drain(dispatcher, feeder)
            try:
                timeline = dispatcher.query_with_retries(self.keys.timeline, timeout=10.0)
            except (TimeoutError, RuntimeError) as exc:
                self.note("no-timeline", error=str(exc))
            try:
                self.result.last_step = dispatcher.query_with_retries(self.keys.status)["step"]
            except (TimeoutError, RuntimeError):
                pass
            for swarm in self.swarms.values():  # cleanly, while the coordinator still runs: they write records
                swarm.stop(timeout=60.0)
            time.sleep(1.0)  # the last progress and statuses come in
        finally:
            if feeder is not None:
                feeder.close()
            dispatcher.close()
            for sub in subscribers:
                sub.undeclare()
            self.result.tasks_put = [w.request.id for w in dispatcher.watches.values()]
            self.timeline_doc = timeline

    # -- faults -----------------------------------------------------------------------------
    def _run_faults(self, schedule: list[Fault], dispatcher: Dispatcher, feeder: SoakFeeder) -> None:
        """Work through the schedule; meanwhile restart what ended by itself and resume feeding
        when a restarted coordinator answers again."""
        assert self.coordinator is not None
        t0 = time.monotonic()
        pending: list[tuple[float, int, str, str]] = []  # (due, order, action, target)
        order = 0
        for f in schedule:
            heapq.heappush(pending, (t0 + f.at, order, f.kind, f.target))
            order += 1
        while pending or feeder.paused.is_set():
            now = time.monotonic()
            if pending and pending[0][0] <= now:
                _, _, action, target = heapq.heappop(pending)
                for due, follow, follow_target in self._act(action, target, feeder):
                    heapq.heappush(pending, (time.monotonic() + due, order, follow, follow_target))
                    order += 1
                continue
            if feeder.paused.is_set() and self._coordinator_answers(dispatcher):
                feeder.paused.clear()
                self.note("coordinator-answers", incarnation=self.coordinator.incarnation.number)
            self._watch_processes(feeder)
            wait = 0.3 if not pending else min(0.3, max(0.0, pending[0][0] - time.monotonic()))
            time.sleep(wait)

    def _act(self, action: str, target: str, feeder: SoakFeeder) -> list[tuple[float, str, str]]:
        """Carry out one action; returns follow-up actions (seconds from now, action, target)."""
        assert self.coordinator is not None
        if action == "coordinator-kill":
            feeder.paused.set()
            self.coordinator.kill()
            self.note("coordinator-killed", incarnation=self.coordinator.incarnation.number)
            self.coordinator.start()
            self.note("coordinator-started", incarnation=self.coordinator.incarnation.number)
            return []
        swarm = self.swarms[target]
        if action == "swarm-kill":
            swarm.kill()
            self.note("swarm-killed", swarm=target, incarnation=swarm.incarnation.number)
            return [(self.spec.swarm_down_seconds, "swarm-start", target)]
        if action == "swarm-start":
            self._start_swarm(target)
            return []
        if action == "swarm-pause":
            swarm.pause()
            self.note("swarm-paused", swarm=target, seconds=self.spec.pause_seconds)
            return [(self.spec.pause_seconds, "swarm-resume", target)]
        if action == "swarm-resume":
            swarm.resume()
            self.note("swarm-resumed", swarm=target)
            return []
        raise ValueError(f"unknown action {action}")

    def _coordinator_answers(self, dispatcher: Dispatcher) -> bool:
        assert self.coordinator is not None
        if time.time() - self.coordinator.incarnation.started_at > COORDINATOR_BACK_S:
            raise RuntimeError(f"the coordinator did not answer within {COORDINATOR_BACK_S:g} s of a restart")
        try:
            dispatcher.query(self.keys.status, timeout=1.0)
            return True
        except (TimeoutError, RuntimeError):
            return False

    def _watch_processes(self, feeder: SoakFeeder) -> None:
        """A process that ended by itself is a finding; it is started again so the run goes on.

        A swarm ends by itself when the coordinator refuses one of its robots' announces (the
        swarm gives up on all its robots then); it is tried again every ``SWARM_RETRY_S``, as a
        robot host that keeps trying to rejoin would.
        """
        assert self.coordinator is not None
        if self.coordinator.noticed_exit():
            inc = self.coordinator.incarnation
            self.note("coordinator-exited", incarnation=inc.number, exit_code=inc.exit_code)
            feeder.paused.set()
            self.coordinator.start()
        for name, swarm in self.swarms.items():
            if swarm.noticed_exit():
                inc = swarm.incarnation
                self.note("swarm-exited", swarm=name, incarnation=inc.number, exit_code=inc.exit_code)
            ended = swarm.incarnation.ended_at
            if not swarm.alive() and ended is not None and swarm.incarnation.ended_by == "exited" \
                    and time.time() - ended >= SWARM_RETRY_S:
                self._start_swarm(name)

    def _start_swarm(self, name: str) -> None:
        """Start a swarm again; with ``restart_at == "last-report"`` its robots start where they
        were last heard of (a lane's first node if on a lane), as a robot that keeps its
        localisation would, instead of on their first start nodes."""
        if self.spec.restart_at == "last-report":
            last = self.recorder.last_nodes()
            nodes = [last.get(rid, start) for rid, start in zip(self.ids[name], self.starts[name])]
            write_scen(self.graph, nodes, self.files / f"starts-{name}.scen")
        swarm = self._launch_swarm(name)
        self.note("swarm-started", swarm=name, incarnation=swarm.incarnation.number, starts=self.spec.restart_at)

    def _launch_swarm(self, name: str) -> FleetProcess:
        """Start a swarm's command (again), in a process group of its own (as every process here,
        the coordinator too): a kill or a pause then reaches its workers too, as a host's crash or
        hang would, and a Ctrl-C at this terminal reaches only this process, which stops them."""
        if name in self.swarms:
            return self.swarms[name].start()
        count, args = self.swarm_args[name]
        self.swarms[name] = self.fleet.start_swarm(count, *args, log=f"swarm-{name}-{{n:02d}}.log",
                                                   start_new_session=True)
        return self.swarms[name]

    def _drain(self, dispatcher: Dispatcher, feeder: SoakFeeder) -> None:
        """No new tasks; wait (bounded) until every task the coordinator accepted has ended.

        Open tasks' statuses are asked for every :data:`DRAIN_ASK_S`, as a dispatcher that hears
        nothing does (``Dispatcher.ask_unfinished``): a coordinator killed between committing a
        task's end and publishing it has it on disk, and only a question brings it out.  Answers
        count as heard (``asked`` in the recording)."""
        feeder.feeding = False
        self.note("draining", seconds=self.spec.drain_seconds)
        dispatcher.on_answer = self.recorder.add_answer
        deadline = time.monotonic() + self.spec.drain_seconds
        asked = time.monotonic()
        while time.monotonic() < deadline:
            open_tasks = [w for w in dispatcher.watches.values() if w.seen and not w.final]
            if not open_tasks:
                break
            if time.monotonic() - asked >= DRAIN_ASK_S:
                answered = dispatcher.ask_unfinished(limit=len(open_tasks))
                self.note("asked", open=len(open_tasks), answered=answered)
                asked = time.monotonic()
            self._watch_processes(feeder)
            time.sleep(0.5)
        left = [w.request.id for w in dispatcher.watches.values() if w.seen and not w.final]
        self.note("drained", open=len(left))


# -- analysis -------------------------------------------------------------------------------

def task_outcomes(heard: list[dict[str, Any]], logs: list[list[dict[str, Any]]],
                  put: Iterable[str]) -> dict[str, Any]:
    """Every task's statuses, from what was heard live and from what each coordinator logged."""
    published: dict[str, list[tuple[str, str]]] = defaultdict(list)   # task -> [(state, reason)]
    for log in logs:
        for r in log:
            if r.get("event") == "task-status":
                published[r["task"]].append((r["state"], r.get("reason") or ""))
    received: dict[str, list[tuple[str, str]]] = defaultdict(list)
    answers: dict[str, int] = Counter()  # task -> "done" answers to a question (not a second execution)
    for s in heard:
        status = s["status"]
        received[status["task_id"]].append((status["state"], status.get("reason") or ""))
        if s.get("asked") and status["state"] == "done":
            answers[status["task_id"]] += 1
    put = set(put)
    states = {t: {state for state, _ in published.get(t, []) + received.get(t, [])} for t in put}
    accepted = sorted(t for t, s in states.items() if s - {"rejected"})
    done = [t for t in accepted if "done" in states[t]]
    failed = [t for t in accepted if "failed" in states[t] and "done" not in states[t]]
    lost = [t for t in accepted if not states[t] & {"done", "failed"}]
    reasons = Counter(reason for t in failed for state, reason in published.get(t, []) + received.get(t, [])
                      if state == "failed")
    done_twice = sorted(t for t in put if sum(1 for state, _ in published.get(t, []) if state == "done") > 1
                        or sum(1 for state, _ in received.get(t, []) if state == "done") - answers[t] > 1)
    after_done = sorted(t for t in done if _states_after(published.get(t, []), "done"))
    missed = sum(max(0, len(published.get(t, [])) - len(received.get(t, []))) for t in put)
    last_state = {t: (published.get(t) or received.get(t) or [("?", "")])[-1][0] for t in lost}
    return {"put": len(put), "unanswered": sum(1 for t in put if not states[t]),
            "rejected": sum(1 for t in put if states[t] == {"rejected"}),
            "accepted": len(accepted), "done": len(done), "failed": len(failed), "lost": len(lost),
            "failed_reasons": dict(reasons.most_common()), "lost_tasks": {t: last_state[t] for t in lost},
            "done_twice": done_twice, "planned_again_after_done": after_done,
            "statuses_published": sum(len(v) for v in published.values()),
            "ended_by_an_answer": sorted(t for t in answers if not any(state == "done" for state, _ in published.get(t, []))),
            "statuses_missed_live": missed}


def _states_after(statuses: list[tuple[str, str]], state: str) -> list[str]:
    seen = [s for s, _ in statuses]
    return seen[seen.index(state) + 1:] if state in seen else []


def recovery_times(coordinator: list[dict[str, Any]], logs: list[list[dict[str, Any]]]) -> dict[str, Any]:
    """Per restart: seconds from the restart to ``serving``, to the first plan sent, to the first
    task planned, and until every restored robot's token was back."""
    rows = []
    for inc, log in zip(coordinator[1:], logs[1:]):
        start = inc["started_at"]

        def first(pred) -> float | None:
            ts = next((r["ts"] for r in log if pred(r)), None)
            return None if ts is None else round(ts - start, 2)

        restored = next((r for r in log if r.get("event") == "restored"), {})
        alive = [r["ts"] for r in log if r.get("event") == "robot-alive"]
        rows.append({"incarnation": inc["number"],
                     "serving_s": first(lambda r: r.get("event") == "serving"),
                     "first_plan_s": first(lambda r: r.get("event") == "plan-sent"),
                     "first_task_planned_s": first(lambda r: r.get("event") == "task-status" and r.get("state") == "planned"),
                     "tokens_back_s": round(sorted(alive)[restored.get("robots", 0) - 1] - start, 2)
                     if restored.get("robots") and len(alive) >= restored["robots"] else None,
                     "restored_robots": restored.get("robots"), "restored_tasks": restored.get("tasks"),
                     "restore_conflicts": [r.get("detail") for r in log if r.get("event") == "restore-conflict"]})
    summary: dict[str, Any] = {"restarts": rows}
    for key in ("first_plan_s", "first_task_planned_s", "serving_s"):
        values = [r[key] for r in rows if r[key] is not None]
        summary[key] = {"p50": round(float(np.percentile(values, 50)), 2) if values else None,
                        "max": max(values) if values else None, "missing": len(rows) - len(values)}
    return summary


def log_event_counts(logs: list[list[dict[str, Any]]]) -> dict[str, Any]:
    """Warnings and errors by event name, per incarnation and in all, with a sample of each."""
    total: Counter = Counter()
    per: list[dict[str, int]] = []
    samples: dict[str, str] = {}
    for log in logs:
        counts: Counter = Counter()
        for r in log:
            if r.get("level") in ("warning", "error") or r.get("event") == UNSTRUCTURED:
                name = r.get("event", "?")
                counts[name] += 1
                samples.setdefault(name, json.dumps(r)[:400])
        per.append(dict(counts))
        total.update(counts)
    return {"total": dict(total.most_common()), "per_incarnation": per, "samples": samples}


def swarm_record_positions(paths: Iterable[Path]) -> dict[str, dict[int, str]]:
    """Step -> position of every robot from the swarms' own recordings (dense, one per step)."""
    out: dict[str, dict[int, str]] = defaultdict(dict)
    for path in paths:
        try:
            doc = read_plan_document(path)
        except (OSError, ValueError):
            continue
        start = doc.get("start_step", 0)
        for robot in doc.get("robots", []):
            for i, position in enumerate(robot["path"]):
                out[robot["id"]].setdefault(start + i, position)
    return out


def merged_tracks(reported: dict[str, dict[int, str]], recorded: dict[str, dict[int, str]]
                  ) -> tuple[int, dict[str, list[tuple[str, str]]]]:
    """Each robot's (position, source) per step from the run's first report to its last.

    Inside a robot's observed span a step it did not report comes from a swarm recording if
    one has it, else the last reported position is assumed; before its first report it stood
    on its first position (as ``RunRecorder.executed_document`` pads).
    """
    if not reported:
        return 0, {}
    start = min(min(steps) for steps in reported.values())
    tracks: dict[str, list[tuple[str, str]]] = {}
    for robot, steps in sorted(reported.items()):
        first, last = min(steps), max(steps)
        own = recorded.get(robot, {})
        track = [(steps[first], "assumed")] * (first - start)
        current = steps[first]
        for t in range(first, last + 1):
            if t in steps:
                current = steps[t]
                track.append((current, "reported"))
            elif t in own:
                current = own[t]
                track.append((current, "swarm-record"))
            else:
                track.append((current, "assumed"))
        tracks[robot] = track
    return start, tracks


def executed_document(map_name: str, start: int, tracks: dict[str, list[tuple[str, str]]]) -> dict[str, Any]:
    """The merged tracks as an ``executed`` plan document (what ``chronofleet audit`` reads)."""
    robots = [PlannedPath(robot, track[0][0], track[-1][0], [p for p, _ in track]) for robot, track in tracks.items()]
    sources = {robot: dict(Counter(s for _, s in track)) for robot, track in tracks.items()}
    return Plan(map=map_name, planner="executed", robots=robots, start_step=start,
                stats={"source": "chronofleet.bench.soak: robots' progress heard from outside, gaps filled from the swarms' "
                                 "own recordings where they have the step", "steps_by_source": sources}).to_dict()


def _drivable(graph: Graph, a: str, b: str) -> bool:
    """Could a robot be at ``a`` at one step and at ``b`` at the next?"""
    if a == b:
        return True
    if is_edge_position(a):
        return b == split_edge_position(a)[1]
    if is_edge_position(b):
        return a == split_edge_position(b)[0]
    return graph.has_edge(a, b)


def sat_where_it_reappeared(graph: Graph, track: list[tuple[str, str]], at: int) -> bool:
    """True if the robot's last jump (a position it could not have driven to: a restart on
    another node, as a simulated robot without saved state does) is at or before ``at`` and it
    has not moved since: it then stands where the coordinator was told it is, not where it was."""
    at = min(at, len(track) - 1)
    i = at
    while i > 0 and track[i - 1][0] == track[at][0]:
        i -= 1
    return i > 0 and not _drivable(graph, track[i - 1][0], track[i][0])


def audit_executed(graph: Graph, start: int, tracks: dict[str, list[tuple[str, str]]]) -> dict[str, Any]:
    """The audit of the merged tracks; each conflict says where its positions come from and
    which robot (if any) stood where it had just reappeared after a jump."""
    doc = executed_document(graph.name, start, tracks)
    report = audit_plan(graph, doc)
    conflicts = []
    for f in report.findings:
        if f.kind not in CONFLICT_KINDS:
            continue
        at = f.step or 0
        sources = [tracks[r][at][1] if at < len(tracks[r]) else "parked" for r in f.robots]
        conflicts.append({"kind": f.kind, "robots": list(f.robots), "step": start + at,
                          "until": None if f.until is None else start + f.until, "where": f.where,
                          "sources": sources, "observed": all(s == "reported" for s in sources),
                          "after_jump": [r for r in f.robots if sat_where_it_reappeared(graph, tracks[r], at)]})
    movement = [{"kind": f.kind, "robot": f.robots[0] if f.robots else "", "step": start + (f.step or 0),
                 "where": f.where, "message": f.message} for f in report.findings if f.kind in MOVEMENT_KINDS]
    return {"doc": doc, "conflicts": conflicts, "movement": movement,
            "report": format_report(report, lines_per_kind=20), "robots": len(tracks)}


def lateness(reports: list[tuple], plans: list[dict[str, Any]]) -> Any:
    """A function (robot, step) -> how many steps the robot was behind the plan it drove then.

    From its report at that step (order and plan index) and the newest plan of that order heard
    before the report; None when either is missing (a step nobody heard, a plan sent while this
    process was cut off).
    """
    at = {(r[0], r[1]): r for r in reports}
    by_order: dict[tuple[str, str], list[tuple[float, dict[str, Any]]]] = defaultdict(list)
    for p in plans:
        by_order[(p["plan"]["robot"], p["plan"]["order_id"])].append((p["received_at"], p["plan"]))

    def late(robot: str, step: int) -> int | None:
        report = at.get((robot, step))
        if report is None or report[4] is None or report[5] is None:
            return None
        heard = [plan for received, plan in by_order.get((robot, report[4]), []) if received <= report[8]]
        if not heard:
            return None
        return step - (heard[-1]["start_step"] + report[5])

    return late


def _report_line(report: tuple) -> str:
    """One recorded progress report: step, position, order, plan index, released index, state."""
    return f"  {report[1]} {report[3]:<8} {report[4]} idx={report[5]} rel={report[6]} {report[7]}"


def _plan_line(plan: dict[str, Any]) -> str:
    """One received plan: order/update, start step, released index and its first 40 positions."""
    return (f"{plan['order_id']}/{plan['order_update_id']} start {plan['start_step']} "
            f"released {plan.get('released_index')}: {' '.join(plan['path'][:40])}")


def conflict_context(conflict: dict[str, Any], result: SoakResult, reports: list[tuple], plans: list[dict[str, Any]],
                     logs: list[list[dict[str, Any]]], step_seconds: float) -> str:
    """What is needed to explain one conflict, as markdown (see the module doc)."""
    step, robots = conflict["step"], conflict["robots"]
    epoch = result.epoch or 0.0
    when = epoch + step * step_seconds
    lines = [f"### {conflict['kind']} {' / '.join(robots)} on {conflict['where']} at step {step}"
             + (f" .. {conflict['until']}" if conflict["until"] else "")
             + f" (positions: {', '.join(conflict['sources'])}"
             + (f"; {', '.join(conflict['after_jump'])} stood where it reappeared after a jump" if conflict["after_jump"] else "")
             + f"; steps behind plan: {' / '.join(_f(x) for x in conflict.get('late', []))}"
             + f"; {_f(conflict.get('after_restart_s'))} s after a coordinator restart)", ""]
    recent = [e for e in result.events if when - 90 <= e["at"] <= when + 5 and e["event"] not in ("coordinator-answers",)]
    lines += ["Faults and harness events before it (seconds before the conflict step began):", ""]
    lines += [f"- {when - e['at']:+.1f} s: {e['event']} "
              + " ".join(f"{k}={v}" for k, v in e.items() if k not in ("t", "at", "event")) for e in recent] or ["- none"]
    lines += ["", "Reports (step, position, order, plan_index, released, state):", "", "```"]
    for robot in robots:
        rows = [r for r in reports if r[0] == robot and step - 12 <= r[1] <= step + 3]
        lines.append(f"{robot}:")
        lines += [_report_line(r) for r in rows] or ["  (no reports)"]
    lines += ["```", "", "Plans received before it (newest last):", "", "```"]
    for robot in robots:
        theirs = [p for p in plans if p["plan"]["robot"] == robot and p["received_at"] <= when + step_seconds][-3:]
        lines += [f"{robot} {_plan_line(p['plan'])}" for p in theirs]
    lines += ["```", "", "Coordinator log about them (90 s before to 2 s after):", "", "```"]
    for number, log in enumerate(logs):
        for r in log:
            ts = r.get("ts")
            if ts is None or not when - 90 <= ts <= when + 2 or r.get("event") == "released":
                continue
            text = json.dumps(r)
            if any(f'"{robot}"' in text or f"robot {robot}" in text or f"'{robot}'" in text for robot in robots) \
                    or r.get("event") in ("restored", "serving", "tick-failed", "restore-conflict"):
                lines.append(f"[{number}] {ts - when:+7.2f} s {text[:300]}")
    lines += ["```", ""]
    return "\n".join(lines)


def lost_task_context(task: str, result: SoakResult, reports: list[tuple], plans: list[dict[str, Any]],
                      logs: list[list[dict[str, Any]]]) -> str:
    """What is needed to explain a task that never ended, as markdown: its statuses, the robot it
    was last given to, that robot's last reports and plans, and what each coordinator logged about
    either (a CI run leaves only this behind)."""
    robot = None
    lines = [f"### {task}", "", "Statuses each coordinator published:", "", "```"]
    for number, log in enumerate(logs):
        for r in log:
            if r.get("event") == "task-status" and r.get("task") == task:
                robot = r.get("robot") or robot
                lines.append(f"[{number}] {r['ts']:.2f} {r['state']} robot={r.get('robot')} {r.get('reason') or ''}")
    lines += ["```", ""]
    if robot is None:
        return "\n".join(lines + ["No robot was ever given it.", ""])
    lines += [f"The last reports of {robot} (step, position, order, plan_index, released, state, received):", "", "```"]
    theirs = [r for r in reports if r[0] == robot]
    lines += [f"{_report_line(r)} {r[8]:.2f}" for r in theirs[-25:]] or ["  (none)"]
    lines += ["```", "", f"The last plans {robot} received:", "", "```"]
    lines += [f"{p['received_at']:.2f} {_plan_line(p['plan'])}" for p in plans if p["plan"]["robot"] == robot][-4:]
    lines += ["```", "", f"What each coordinator logged about {robot} or {task} (the last 60 lines):", "", "```"]
    about = []
    for number, log in enumerate(logs):
        for r in log:
            text = json.dumps(r)
            if r.get("event") in ("restored", "serving") or task in text or f'"{robot}"' in text:
                about.append(f"[{number}] {text[:300]}")
    lines += about[-60:] + ["```", ""]
    return "\n".join(lines)


def load_run(files: Path) -> tuple[SoakSpec, SoakResult, dict[str, Any], SoakRecorder]:
    """A run folder's spec, result so far, raw document and a recorder replayed from its reports."""
    raw = json.loads((files / "raw.json").read_text())
    spec = SoakSpec(**{**raw["spec"], "kill_gap": tuple(raw["spec"]["kill_gap"])})
    result = SoakResult(**raw["result"])
    recorder = SoakRecorder(Keys(FLEET))
    recorder.started_at, recorder.clock = raw["started_at"], lambda: raw["ended_at"]
    recorder.plans, recorder.statuses, recorder.rejected = raw["plans"], raw["task_statuses"], raw["rejected"]
    with open(files / "progress.jsonl") as f:
        recorder.replay(json.loads(line) for line in f)
    return spec, result, raw, recorder


def analyse(files: Path) -> tuple[SoakSpec, SoakResult]:
    """Read a run folder (logs, statuses, reports, swarm recordings), audit, and write its
    ``run.json`` and ``conflicts.md``."""
    spec, result, raw, recorder = load_run(files)
    graph = protocol.graph_from_document(raw["map"]) if raw.get("map") else load_map(spec.map)
    logs = [read_events((files / inc["log"]).read_text(errors="replace"))
            for inc in result.incarnations.get("coordinator", [])]
    plans, heard, dropped = recorder.messages()
    result.tasks = task_outcomes(heard, logs, result.tasks_put)
    result.recovery = recovery_times(result.incarnations.get("coordinator", []), logs)
    result.log_events = log_event_counts(logs)
    result.swarm_errors = []
    for name in SWARM_NAMES:
        for inc in result.incarnations.get(f"swarm-{name}", []):
            text = (files / inc["log"]).read_text(errors="replace")
            result.swarm_errors += [f"swarm-{name}/{inc['number']}: {line}" for line in text.splitlines()
                                    if "error" in line.lower()][:10]
    reported = recorder.reported_positions()
    recorded = swarm_record_positions(sorted(files.glob("swarm-*-record.json")))
    start, tracks = merged_tracks(reported, recorded)
    audit = audit_executed(graph, start, tracks)
    sources = Counter(s for track in tracks.values() for _, s in track)
    result.recording = {"progress_messages": len(recorder.reports), "robots": len(tracks),
                        "steps_by_source": dict(sources), "dropped": dropped}
    late = lateness(recorder.reports, plans)
    epoch = result.epoch or 0.0
    restarts = [inc["started_at"] for inc in result.incarnations.get("coordinator", [])[1:]]
    for c in audit["conflicts"]:
        c["late"] = [late(robot, c["step"]) for robot in c["robots"]]
        when = epoch + c["step"] * spec.step_seconds
        before = [t for t in restarts if t <= when]
        c["after_restart_s"] = round(when - before[-1], 1) if before else None
    result.executed = {k: audit[k] for k in ("conflicts", "movement", "report", "robots")}
    result.executed["count"] = len(audit["conflicts"])
    result.executed["observed"] = sum(1 for c in audit["conflicts"] if c["observed"])
    result.executed["after_jump"] = sum(1 for c in audit["conflicts"] if c["after_jump"])
    if raw.get("timeline") is not None:
        tl = audit_plan(graph, raw["timeline"])
        result.timeline = {"conflicts": sum(tl.count(k) for k in CONFLICT_KINDS), "ok": tl.ok,
                           "report": format_report(tl, lines_per_kind=10)}
    write_run(run_document(recorder, recorder.keys, graph, raw.get("map") or {}, audit["doc"], raw.get("timeline")),
              files / "run.json")
    context = [conflict_context(c, result, recorder.reports, plans, logs, spec.step_seconds)
               for c in audit["conflicts"]]
    (files / "conflicts.md").write_text("# Executed conflicts of this run, with their context\n\n"
                                        + ("\n".join(context) if context else "None.\n"))
    lost = [lost_task_context(task, result, recorder.reports, plans, logs) for task in sorted(result.tasks["lost_tasks"])]
    (files / "lost.md").write_text("# Accepted tasks that never ended, with their context\n\n"
                                   + ("\n".join(lost) if lost else "None.\n"))
    return spec, result


# -- the report -----------------------------------------------------------------------------

def _f(value: Any) -> str:
    return "-" if value is None else str(value)


def summary_rows(r: SoakResult) -> list[list[Any]]:
    t, rec = r.tasks, r.recovery
    faults = Counter(e["event"] for e in r.events)
    return [
        ["executed conflicts (vertex / edge / swap)",
         f"**{r.executed.get('count', '-')}** ("
         + " / ".join(str(sum(1 for c in r.executed.get("conflicts", []) if c["kind"] == k)) for k in CONFLICT_KINDS)
         + f"; {r.executed.get('observed', 0)} with both positions reported, {r.executed.get('after_jump', 0)} "
           "with a robot standing where it reappeared after a restart)"],
        ["timeline conflicts at the end", _f(r.timeline.get("conflicts"))],
        ["faults done: coordinator kills / swarm kills / pauses",
         f"{faults['coordinator-killed']} / {faults['swarm-killed']} / {faults['swarm-paused']}"],
        ["processes that ended by themselves", str(faults["coordinator-exited"] + faults["swarm-exited"])],
        ["tasks put / unanswered / accepted", f"{t.get('put')} / {t.get('unanswered')} / {t.get('accepted')}"],
        ["accepted: done / failed / never final (lost)",
         f"{t.get('done')} / {t.get('failed')} / **{t.get('lost')}**"],
        ["ended tasks whose end nobody heard: only the coordinator's answer told (committed, then killed before publishing)",
         str(len(t.get("ended_by_an_answer", [])))],
        ["tasks done twice / planned again after done",
         f"{len(t.get('done_twice', []))} / {len(t.get('planned_again_after_done', []))}"],
        ["recovery after a restart: first plan sent, p50 / max",
         f"{_f(rec.get('first_plan_s', {}).get('p50'))} s / {_f(rec.get('first_plan_s', {}).get('max'))} s"],
        ["recovery: first task planned, p50 / max",
         f"{_f(rec.get('first_task_planned_s', {}).get('p50'))} s / {_f(rec.get('first_task_planned_s', {}).get('max'))} s"],
        ["coordinator steps covered", f"{_f(r.first_step)} .. {_f(r.last_step)}"],
        ["wall time", f"{r.wall_seconds:.0f} s"],
    ]


def render(r: SoakResult, spec: SoakSpec, files: Path) -> str:
    machine = machine_description()
    lines = [f"# Crash soak{' (quick)' if spec.quick else ''}: executed conflicts and lost tasks under kills and hangs", "",
             f"Measured by `python -m chronofleet.bench.soak{' --quick' if spec.quick else ''}` (bench/soak.py explains the "
             f"method): {spec.robots} robots in two swarms on `{Path(spec.map).name}`, steps of {spec.step_seconds} s, "
             f"about {spec.target_open} open tasks at all times, topology `{spec.topology}`, seed {spec.seed}.", "",
             "## Machine", "", "\n".join(f"- **{k}**: {v}" for k, v in machine.items()), "",
             "## Summary", "", markdown_table(["what", "result"], summary_rows(r)), ""]
    if r.error:
        lines += [f"**Run error:** {r.error}", ""]
    conflicts = r.executed.get("conflicts", [])
    if conflicts:
        lines += ["## Executed conflicts", "",
                  markdown_table(["kind", "robots", "step", "where", "positions from", "steps behind plan",
                                  "s after a coordinator restart", "reappeared there"],
                                 [[c["kind"], " / ".join(c["robots"]),
                                   f"{c['step']}" + (f"..{c['until']}" if c["until"] else ""), c["where"],
                                   ", ".join(c["sources"]), " / ".join(_f(x) for x in c.get("late", [])),
                                   _f(c.get("after_restart_s")), ", ".join(c["after_jump"]) or "-"]
                                  for c in conflicts[:CONFLICT_ROWS]]), "",
                  *([f"... and {len(conflicts) - CONFLICT_ROWS} more (all of them in the JSON)", ""]
                    if len(conflicts) > CONFLICT_ROWS else []),
                  f"Context of each (faults before it, both robots' reports and plans, the coordinator's log about "
                  f"them): `conflicts.md` in the run folder ({files}).", ""]
    movement = r.executed.get("movement", [])
    if movement:
        lines += [f"Movement findings in the recording ({len(movement)}; a robot that restarts away from where it "
                  "stood, or a step nobody heard, shows as a jump):", "", "```",
                  *[f"{m['robot']} step {m['step']}: {m['message']}" for m in movement[:15]], "```", ""]
    t = r.tasks
    if t.get("failed_reasons") or t.get("lost_tasks") or t.get("done_twice"):
        lines += ["## Tasks", ""]
        if t.get("failed_reasons"):
            lines += ["Failed, by reason:", "", *[f"- {n} x {reason}" for reason, n in t["failed_reasons"].items()], ""]
        if t.get("lost_tasks"):
            lines += ["Never final (last state published): "
                      + ", ".join(f"{k} ({v})" for k, v in sorted(t["lost_tasks"].items())[:40]), ""]
        if t.get("done_twice"):
            lines += ["Done twice: " + ", ".join(t["done_twice"]), ""]
    rows = r.recovery.get("restarts", [])
    if rows:
        lines += ["## Coordinator restarts", "",
                  markdown_table(["#", "serving", "first plan", "first task planned", "all tokens back",
                                  "restored robots / tasks", "restore conflicts"],
                                 [[x["incarnation"], _f(x["serving_s"]), _f(x["first_plan_s"]),
                                   _f(x["first_task_planned_s"]), _f(x["tokens_back_s"]),
                                   f"{_f(x['restored_robots'])} / {_f(x['restored_tasks'])}",
                                   "; ".join(x["restore_conflicts"])[:200] or "-"] for x in rows]), "",
                  "Seconds from the restart (the new process started) to its first `serving` log line, its first "
                  "`plan-sent`, its first task `planned`, and until every restored robot's token was seen.", ""]
    if r.log_events.get("total"):
        lines += ["## Coordinator warnings and errors", "",
                  markdown_table(["event", "count", "sample"],
                                 [[k, v, "`" + r.log_events["samples"].get(k, "")[:160].replace("|", "/") + "`"]
                                  for k, v in r.log_events["total"].items()]), ""]
    if r.swarm_errors:
        lines += ["## Swarm errors", "", "```", *[e[:300] for e in r.swarm_errors[:20]], "```", ""]
    rec = r.recording
    lines += ["## Recording", "",
              f"{rec.get('progress_messages', 0)} progress messages heard from {rec.get('robots', 0)} robots; steps by "
              f"source: {rec.get('steps_by_source', {})}; dropped: {rec.get('dropped') or 'none'}.", "",
              "## Faults", "", "```",
              *[f"{e['t']:7.1f} s  {e['event']} " + " ".join(f"{k}={v}" for k, v in e.items() if k not in ("t", "at", "event"))
                for e in r.events], "```", "",
              "## Commands (`python -m`)", "", *[f"    {c}" for c in r.commands.values()], ""]
    return "\n".join(lines)


# -- command line ---------------------------------------------------------------------------

def spec_from_args(args: argparse.Namespace) -> SoakSpec:
    if args.quick:
        spec = SoakSpec(robots=8, coordinator_kills=2, swarm_kills=1, pauses=1, pause_seconds=4.0,
                        kill_gap=(8.0, 12.0), warmup_seconds=4.0, drain_seconds=15.0, quick=True)
    else:
        spec = SoakSpec()
    for name in ("robots", "step_seconds", "coordinator_kills", "swarm_kills", "pauses", "pause_seconds",
                 "drain_seconds", "open_tasks", "seed", "map", "topology", "swarm_args", "coordinator_args",
                 "restart_at"):
        value = getattr(args, name)
        if value is not None:
            setattr(spec, name, value)
    if args.kill_gap is not None:
        spec.kill_gap = tuple(args.kill_gap)
    if spec.robots < 2:
        raise SystemExit("--robots: at least 2 (one per swarm)")
    if spec.kill_gap[0] <= 0 or spec.kill_gap[1] < spec.kill_gap[0]:
        raise SystemExit("--kill-gap: MIN > 0 and MAX >= MIN")
    return spec


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", action="store_true",
                   help="bounded: 8 robots, 2 coordinator kills, 1 swarm kill, 1 pause of 4 s (about a minute)")
    p.add_argument("--robots", type=int, help="robots in all, split over two swarms (default 30)")
    p.add_argument("--step-seconds", type=float, help="coordinator step (default 0.2)")
    p.add_argument("--coordinator-kills", type=int, help="coordinator SIGKILL + restart count (default 20)")
    p.add_argument("--kill-gap", type=float, nargs=2, metavar=("MIN", "MAX"),
                   help="seconds between coordinator kills, drawn uniformly (default 10 30)")
    p.add_argument("--swarm-kills", type=int, help="swarm SIGKILL + restart count (default 3)")
    p.add_argument("--pauses", type=int, help="swarm SIGSTOP / SIGCONT count (default 3)")
    p.add_argument("--pause-seconds", type=float, help="length of a pause (default 20)")
    p.add_argument("--drain-seconds", type=float, help="at the end, wait this long at most for open tasks (default 60)")
    p.add_argument("--open-tasks", type=int, help="tasks kept open (default: one per robot)")
    p.add_argument("--seed", type=int, help="seed of starts, goals and fault times (default 1)")
    p.add_argument("--map", help="grid map (default maps/warehouse-small.yaml)")
    p.add_argument("--topology", choices=["coordinator-router", "separate-router"],
                   help="coordinator-router (default): the coordinator is the Zenoh router, as deployed by default; "
                        "separate-router: this process is the router and the coordinator connects to it")
    p.add_argument("--swarm-args", help="extra options for every swarm start; {state} is that swarm's state file "
                                        "in the run folder, {swarm} its name (e.g. \"--state {state}\")")
    p.add_argument("--coordinator-args", help="extra options for every coordinator start")
    p.add_argument("--restart-at", choices=["state", "last-report", "first-start"],
                   help="where a restarted swarm's robots start: state (default; every swarm keeps its robots' "
                        "positions with --state in the run folder), last-report (its starts file is rewritten with "
                        "each robot's last reported node) or first-start (the swarm's first start nodes again: the "
                        "robots teleport)")
    p.add_argument("--out", type=Path, default=RESULTS_DIR, help="folder of soak.md and soak.json (default bench/results)")
    p.add_argument("--files", type=Path, help="run folder: logs, recording, conflicts.md (default OUT/soak-run or soak-quick-run)")
    p.add_argument("--analyse", type=Path, metavar="FOLDER",
                   help="do not run: analyse the run folder of an earlier run again and rewrite the report")


def run(args: argparse.Namespace) -> int:
    if args.analyse is not None:
        files = args.analyse
        quick = json.loads((files / "raw.json").read_text())["spec"]["quick"]
    else:
        spec = spec_from_args(args)
        quick = spec.quick
        files = args.files or args.out / f"{'soak-quick' if quick else 'soak'}-run"
        files.mkdir(parents=True, exist_ok=True)
        for stale in set(files.glob("*.log")) | set(files.glob("swarm-*")) | set(files.glob("data/*")):
            shutil.rmtree(stale) if stale.is_dir() else stale.unlink(missing_ok=True)  # a swarm's --state is a folder
        print(f"soak: {spec.robots} robots, {spec.coordinator_kills} coordinator kills, {spec.swarm_kills} swarm "
              f"kills, {spec.pauses} pauses of {spec.pause_seconds:g} s; files in {files}", flush=True)
        Soak(spec, files).run()
    spec, result = analyse(files)
    name = "soak-quick" if quick else "soak"
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{name}.md").write_text(render(result, spec, files))
    (args.out / f"{name}.json").write_text(json.dumps(asdict(result), indent=1, default=str) + "\n")
    print()
    print(markdown_table(["what", "result"], summary_rows(result)))
    print(f"\nwritten {args.out / (name + '.md')}, {args.out / (name + '.json')}; run folder {files}")
    clean = not result.error and result.executed.get("count") == 0 and result.tasks.get("lost") == 0 \
        and not result.tasks.get("done_twice")
    return 0 if clean else 1


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    from chronofleet.bench import run_command

    return run_command(argv, prog or "python -m chronofleet.bench.soak", __doc__, add_arguments, run)


if __name__ == "__main__":
    sys.exit(main())
