"""``chronofleet swarm``: many simulated robots on one host, for tests, load and fault drills.

The parent process never opens a Zenoh session.  It picks the robots' start nodes, starts
``--processes`` workers with the ``spawn`` start method (a forked child of a process with an
open session hangs in ``zenoh.open``: shared/notes/zenoh.md), waits, and reports.  Each worker
opens ONE client session (or, when ``--config`` is a pattern with ``{robot}``, one per robot,
each with the identity its own file gives it under an access-control list), fetches the coordinator's map, announces its robots
(a window of them at a time, in a thread of its own: ``announce_all``) and ticks them from its main
thread with one :class:`~chronofleet.robot_client.client.StepTicker`, each robot from the moment its own
answer comes, so a worker with 250 robots runs the Zenoh threads plus two of its own.

At the end every worker sends back its robots' executed tracks, counters and resource use; the
parent prints CPU time and peak RSS per robot (``resource``, ``/proc``: psutil is not used) and
with ``--record`` writes the tracks as a plan document that ``chronofleet audit`` checks.

``--duration`` counts from the moment every robot has announced; the announce phase is bounded
by ``--announce-timeout``.  Without ``--duration`` the swarm runs until Ctrl-C or SIGTERM.

With ``--state DIR`` the robots keep their physical positions on disk, one file per worker,
written before every step in which any robot moves (robot_client/swarm_state.py), so a swarm
that is killed and started again with the same command brings every robot back on the node it
stood on instead of teleporting it to a fresh start.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import multiprocessing as mp
import os
import queue
import random
import resource
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Collection, Iterator, Mapping

from chronofleet.connection import ConnectionSettings, Role, SessionError, add_connection_options
from chronofleet.robot_client.client import AnnounceError
from chronofleet.robot_client.driver import DIE_EXIT_CODE, Faults, StoppingPoint
from chronofleet.robot_client.swarm_state import (StateError, StateLock, StoredState, lay_out, move_aside, read_state,
                                      worker_file)
from chronofleet.shared.errors import UsageError

WORKER_SPAWN_SECONDS = 60.0
"""Allowance for a spawned worker to import Python, numpy and zenoh before it can announce."""
SHUTDOWN_SECONDS = 30.0


# -- what to run ----------------------------------------------------------------------------

@dataclass
class RobotSpec:
    id: str
    start: str
    faults: Faults = field(default_factory=Faults)
    heading: float | None = None


@dataclass
class WorkerSpec:
    """Everything a worker needs; pickled to the spawned process, so plain data only."""

    index: int
    robots: list[RobotSpec]
    connection: ConnectionSettings
    fleet: str
    seed: int
    announce_timeout: float
    parent_pid: int
    log_level: str = "warning"
    state_folder: str | None = None


@dataclass
class SwarmPlan:
    """The parsed command line: which robots, where, in which processes, with which faults."""

    map_name: str
    robots: list[RobotSpec]
    workers: list[WorkerSpec]
    endpoint: str
    duration: float | None
    record: Path | None
    report: Path | None
    state_lock: StateLock | None = None
    notes: list[str] = field(default_factory=list)
    nice: int = 0  # added to the swarm's niceness (its workers' too) before they start


def robot_ids(count: int, prefix: str) -> list[str]:
    from chronofleet.shared.protocol import numbered_ids

    return numbered_ids(prefix, count)


class SwarmOptionError(UsageError, ValueError):
    """A swarm command line that cannot work (a count, a robot id, a start): one line, exit 2."""


def choose_starts(graph, count: int, starts: str, seed: int, avoid: Collection[str] = ()) -> list[str]:
    """Distinct start nodes: random ones (seeded) off the nodes in ``avoid``, or the starts of a
    .scen file's first rows."""
    from chronofleet.files.maps import load_scen
    from chronofleet.shared.mapformats import check_scen_on_graph

    if count < 1:
        raise SwarmOptionError("--count must be at least 1")
    if starts == "random":
        nodes = [n for n in graph.nodes if n not in avoid]
        if count > len(nodes):
            free = f"{len(nodes)} free nodes" if avoid else f"{len(nodes)} nodes"
            raise SwarmOptionError(f"map {graph.name} has {free}: too few for {count} robots")
        return random.Random(seed).sample(nodes, count)
    rows = load_scen(starts, count)
    check_scen_on_graph(rows, graph, Path(starts).name)
    return [row.start for row in rows]


def place_robots(graph, ids: list[str], args: argparse.Namespace, stored: Mapping[str, StoppingPoint]) \
        -> dict[str, StoppingPoint]:
    """Where each robot starts: where the state folder has it, or a fresh start that avoids those."""
    fresh = [rid for rid in ids if rid not in stored]
    taken = {p.node: rid for rid, p in stored.items()}
    if args.starts == "random":
        nodes = choose_starts(graph, len(fresh), args.starts, args.seed, taken) if fresh else []
        chosen = dict(zip(fresh, nodes))
    else:  # row i of the .scen file is robot i's start, when it has no stored position
        rows = choose_starts(graph, len(ids), args.starts, args.seed)
        chosen = {rid: node for rid, node in zip(ids, rows) if rid in fresh}
        for rid, node in chosen.items():
            if node in taken:
                raise SwarmOptionError(f"{Path(args.starts).name}: robot {rid}'s start {node} is where robot "
                                 f"{taken[node]} stands (the state folder says so)")
    return {rid: stored[rid] if rid in stored else StoppingPoint(chosen[rid], None) for rid in ids}


def split(items: list[Any], parts: int) -> list[list[Any]]:
    """``parts`` contiguous chunks of nearly equal size (so a killed process holds a block of ids)."""
    size, extra = divmod(len(items), parts)
    out, at = [], 0
    for i in range(parts):
        n = size + (1 if i < extra else 0)
        out.append(items[at:at + n])
        at += n
    return out


def default_processes(count: int) -> int:
    return max(1, min(os.cpu_count() or 1, math.ceil(count / 250)))


def plan_swarm(args: argparse.Namespace) -> SwarmPlan:
    """Check the command line and lay out robots and workers (raises ValueError on bad input)."""
    from chronofleet.files.maps import load_lorr_delays, load_map
    from chronofleet.shared.protocol import Keys, check_key_chunk

    Keys(args.fleet)
    check_key_chunk(args.id_prefix + "0", "robot id prefix")
    if args.duration is not None and args.duration <= 0:
        raise SwarmOptionError("--duration must be positive")
    graph = load_map(args.map, eight_connected=args.eight_connected, level=args.level)
    if args.count < 1:
        raise SwarmOptionError("--count must be at least 1")
    if args.reset_state and not args.state:
        raise SwarmOptionError("--reset-state needs --state DIR (the folder to move aside)")
    ids = robot_ids(args.count, args.id_prefix)
    connection = ConnectionSettings.from_args(args, Role.CLIENT)
    endpoint = ", ".join(connection.for_robot(ids[0]).endpoints())  # a bad --config: one line, before any worker
    delay_model = None
    if args.lorr_delays:
        if args.delay_prob:
            raise SwarmOptionError("--lorr-delays and --delay-prob: choose one delay model")
        delay_model = load_lorr_delays(args.lorr_delays)
    try:
        faults = {rid: Faults(delay_prob=args.delay_prob, delay_model=delay_model) for rid in ids}
    except ValueError as exc:
        raise SwarmOptionError(f"--delay-prob: {exc}") from None
    for option, names in (("--slow", args.slow), ("--hang", args.hang), ("--kill", [args.kill] if args.kill else [])):
        unknown = sorted(set(names or []) - set(ids))
        if unknown:
            raise SwarmOptionError(f"{option}: no robot {', '.join(unknown)} in this swarm (ids are {ids[0]} .. {ids[-1]})")
    for rid in args.slow or []:
        faults[rid].slow = True
    for rid in args.hang or []:
        faults[rid].hang_after = args.hang_after
    if args.kill_after is not None:
        faults[args.kill or ids[0]].die_after = args.kill_after
    processes = args.processes or default_processes(args.count)
    if processes < 1:
        raise SwarmOptionError("--processes must be at least 1")
    if not 0 <= args.nice <= 19:
        raise SwarmOptionError(f"--nice must be 0..19 (a lower CPU priority), got {args.nice}")
    notes: list[str] = []  # the command line is fine: only now touch the state folder
    lock, stored = (open_state(Path(args.state), graph, args.reset_state, notes) if args.state
                    else (None, StoredState(Path("."))))
    places = place_robots(graph, ids, args, stored.robots)
    robots = [RobotSpec(rid, places[rid].node, faults[rid], heading=places[rid].heading) for rid in ids]
    chunks = split(robots, min(processes, len(robots)))
    workers = [WorkerSpec(index=i, robots=chunk, connection=connection, fleet=args.fleet, seed=args.seed, announce_timeout=args.announce_timeout,
                          parent_pid=os.getpid(), log_level=args.log_level, state_folder=args.state)
               for i, chunk in enumerate(chunks)]
    if lock is not None:
        lay_out(stored, graph.name, [{r.id: places[r.id] for r in chunk} for chunk in chunks])
        lock.shared()  # from now on: this swarm's processes use the folder
        kept = sorted(rid for rid in ids if rid in stored.robots)
        notes.append(f"state {args.state}: {len(kept)} robot(s) where they stood, {len(ids) - len(kept)} on fresh starts"
                     + (f"; {len(stored.robots) - len(kept)} stored robot(s) not in this swarm stay parked"
                        if len(stored.robots) > len(kept) else ""))
    return SwarmPlan(map_name=graph.name, robots=robots, workers=workers,
                     endpoint=endpoint, duration=args.duration,
                     record=Path(args.record) if args.record else None,
                     report=Path(args.report) if args.report else None, state_lock=lock, notes=notes,
                     nice=args.nice)


def open_state(folder: Path, graph, reset: bool, notes: list[str]) -> tuple[StateLock, StoredState]:
    """Take the state folder for this swarm (waiting for a killed swarm's processes to end),
    move it aside first with ``--reset-state``, and read where its robots stand."""
    def say(text: str) -> None:
        print(f"swarm: {text}", flush=True)

    lock = StateLock(folder)
    lock.exclusive(say=say)
    if reset:
        aside = move_aside(folder)
        lock.close()
        notes.append(f"state folder {folder} moved aside to {aside}; every robot on a fresh start")
        lock = StateLock(folder)
        lock.exclusive(say=say)
    return lock, read_state(folder, graph)


# -- resources (no psutil: the kernel's own numbers) ----------------------------------------

def proc_status_kib(field_name: str) -> int:
    """A ``/proc/self/status`` memory field (VmRSS, VmHWM) in KiB, 0 where /proc is missing."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field_name + ":"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


def peak_rss_kib() -> int:
    """This process's peak RSS.  VmHWM, not ``ru_maxrss``: Linux carries ``ru_maxrss`` across
    fork and exec, so a spawned worker would report its parent's size at the fork."""
    return proc_status_kib("VmHWM") or resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def cpu_seconds(who: int = resource.RUSAGE_SELF) -> float:
    usage = resource.getrusage(who)
    return usage.ru_utime + usage.ru_stime


# -- the worker process ---------------------------------------------------------------------

@dataclass
class WorkerResult:
    """What a worker sends back at the end (or just before it dies on purpose)."""

    index: int
    robots: list[str]
    tracks: dict[str, tuple[int | None, int | None, list[tuple[int, str]]]]
    counters: dict[str, int]
    ticker: dict[str, Any]
    cpu_seconds: float
    cpu_at_ready: float
    peak_rss_kib: int
    baseline_rss_kib: int
    died: bool = False
    first_step: int | None = None
    last_step: int | None = None
    threads: int = 0
    state: dict[str, Any] | None = None
    niceness: int = 0  # the worker's own (``--nice`` on top of what the swarm was started with)


def _sum_counters(clients) -> dict[str, int]:
    total: dict[str, int] = {}
    for c in clients:
        for source in (c.follower.counters, c.counters, getattr(c.driver, "counters", None)):
            if source is None:
                continue
            for name, value in asdict(source).items():
                if name == "max_lag":
                    total[name] = max(total.get(name, 0), value)
                else:
                    total[name] = total.get(name, 0) + value
    return total


def _result(spec: WorkerSpec, clients, ticker, cpu_at_ready: float, baseline: int, died: bool,
            recorder=None) -> WorkerResult:
    tracks = {c.robot_id: (c.follower.track.first_step, c.follower.track.last_step, c.follower.track.runs)
              for c in clients}
    firsts = [t[0] for t in tracks.values() if t[0] is not None]
    lasts = [t[1] for t in tracks.values() if t[1] is not None]
    return WorkerResult(index=spec.index, robots=[c.robot_id for c in clients], tracks=tracks,
                        counters=_sum_counters(clients), ticker=ticker.stats.to_dict(),
                        cpu_seconds=cpu_seconds(), cpu_at_ready=cpu_at_ready,
                        peak_rss_kib=peak_rss_kib(),
                        baseline_rss_kib=baseline, died=died, first_step=min(firsts, default=None),
                        last_step=max(lasts, default=None),
                        threads=_os_threads(), state=recorder.stats() if recorder is not None else None,
                        niceness=os.nice(0))


def _os_threads() -> int:
    """OS threads of this process, Zenoh's runtime included (Python's count misses those)."""
    try:
        return len(os.listdir("/proc/self/task"))
    except OSError:
        return threading.active_count()


class _Joining:
    """What a worker's announce thread hands its ticking thread once every robot had its answer."""

    def __init__(self) -> None:
        self.accepted: list[Any] = []
        self.cpu_at_ready = 0.0
        self.faults: _FaultClock | None = None

    def done(self, accepted: list[Any], cpu_at_ready: float, faults: "_FaultClock") -> None:
        self.accepted, self.cpu_at_ready = accepted, cpu_at_ready
        self.faults = faults  # last: on_step reads the others once it sees this


class _FaultClock:
    """Hang and die faults of one worker's robots, due a number of seconds after they started."""

    def __init__(self, robots: list[tuple[Any, Faults]], began: float):
        self.began = began
        self.hangs = [(client, f.hang_after) for client, f in robots if f.hang_after is not None]
        dies = [f.die_after for _, f in robots if f.die_after is not None]
        self.die_at = min(dies) if dies else None

    def due_to_die(self, now: float) -> bool:
        return self.die_at is not None and now - self.began >= self.die_at

    def apply_hangs(self, now: float) -> None:
        due = [(client, after) for client, after in self.hangs if now - self.began >= after]
        for client, after in due:
            client.hang()
            self.hangs.remove((client, after))


def worker_main(spec: WorkerSpec, events, stop) -> None:
    """Run one worker: one session, its robots, one ticker in this (the main) thread."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the parent decides
    terminate = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: terminate.set())
    try:
        _run_worker(spec, events, stop, terminate)
    except (SessionError, AnnounceError, StateError) as exc:  # ours: the message says it all
        events.put(("failed", spec.index, str(exc)))
    except Exception as exc:  # reported to the parent, which prints it and exits non-zero
        events.put(("failed", spec.index, f"{type(exc).__name__}: {exc}"))


def _run_worker(spec: WorkerSpec, events, stop, terminate: threading.Event) -> None:
    from chronofleet.files.logs import EventLog
    from chronofleet.robot_client.client import RobotClient, StepTicker, announce_all, fetch_map
    from chronofleet.robot_client.driver import SimulatedDriver
    from chronofleet.robot_client.swarm_state import StateRecorder
    from chronofleet.shared.protocol import Keys

    keys = Keys(spec.fleet)
    if spec.state_folder is not None:  # held until this process ends, however it ends
        state_lock = StateLock(Path(spec.state_folder))
        state_lock.shared()
    log = EventLog(spec.log_level, component="swarm", worker=spec.index)
    deadline = time.monotonic() + spec.announce_timeout  # one bound for connecting, the map and announcing

    def remaining() -> float:
        return max(0.1, deadline - time.monotonic())

    # one session for the worker, or (a {robot} pattern in --config) one per robot with its own
    # identity; the first also carries the map query and the ticker's clock
    with contextlib.ExitStack() as sessions:
        robot_ids_here = [r.id for r in spec.robots] if spec.connection.per_robot else [spec.robots[0].id]
        opened = {rid: sessions.enter_context(spec.connection.for_robot(rid).open(connect_timeout_s=remaining()))
                  for rid in robot_ids_here}
        session = opened[spec.robots[0].id]
        graph = fetch_map(session, keys, timeout=remaining())
        baseline = proc_status_kib("VmRSS")
        ticker = StepTicker(session, keys, log)
        clients = [RobotClient(opened.get(r.id, session), keys, r.id,
                               SimulatedDriver(graph, r.start, heading=r.heading, faults=r.faults,
                                               seed=f"{spec.seed}:{r.id}"),
                               ticker=ticker, log=log) for r in spec.robots]
        recorder = None if spec.state_folder is None else StateRecorder(
            worker_file(Path(spec.state_folder), spec.index), graph.name, spec.index,
            {c.robot_id: c.driver for c in clients})
        # The robots announce in a thread of their own while this one ticks them: each robot
        # drives from the moment its answer comes, as a real robot would, not once the last of
        # the process's robots is in (with thousands, the first would sit silent for a minute)
        joined = _Joining()

        def should_stop() -> bool:
            return stop.is_set() or terminate.is_set() or os.getppid() != spec.parent_pid

        def announce() -> None:
            try:
                outcome = announce_all(clients, timeout=remaining(), stop=should_stop)
            except Exception as exc:  # a bug: reported, and the worker ends
                events.put(("failed", spec.index, f"announcing: {type(exc).__name__}: {exc}"))
                terminate.set()
                return
            refused = {rid: str(err) for rid, err in outcome.items() if err is not None}
            accepted = [c for c in clients if outcome.get(c.robot_id) is None]
            specs = {r.id: r.faults for r in spec.robots}
            joined.done(accepted, cpu_seconds(), _FaultClock([(c, specs[c.robot_id]) for c in accepted],
                                                             time.monotonic()))
            events.put(("announced", spec.index, [c.robot_id for c in accepted], refused))

        announcer = threading.Thread(target=announce, name="announce", daemon=True)
        announcer.start()

        def on_step(step: int) -> None:
            if joined.faults is None:  # faults count from the end of the announce phase
                return
            now = time.monotonic()
            joined.faults.apply_hangs(now)
            if joined.faults.due_to_die(now):
                _die(spec, events, joined.accepted, ticker, joined.cpu_at_ready, baseline, recorder)

        ticker.run(should_stop, on_step, before_step=recorder.record if recorder is not None else None)
        announcer.join(timeout=remaining() + 10.0)
        accepted, cpu_at_ready = joined.accepted, joined.cpu_at_ready
        for client in accepted:
            client.close()  # stops the driver: a move still under way is not made
        ticker.close()
        if recorder is not None:
            recorder.record(ticker.last_step)
        result = _result(spec, accepted, ticker, cpu_at_ready, baseline, died=False, recorder=recorder)
    events.put(("done", spec.index, result))


def _die(spec: WorkerSpec, events, clients, ticker, cpu_at_ready: float, baseline: int, recorder) -> None:
    """The ``die`` fault: report what happened so far, then exit without closing anything."""
    result = _result(spec, clients, ticker, cpu_at_ready, baseline, died=True, recorder=recorder)
    events.put(("died", spec.index, result))
    events.close()
    events.join_thread()  # the report must leave before the process does
    os._exit(DIE_EXIT_CODE)


# -- the parent -----------------------------------------------------------------------------

@contextlib.contextmanager
def _main_module_hidden() -> Iterator[None]:
    """Keep spawned workers from re-importing the parent's ``__main__`` (the whole CLI).

    A "spawn" child first runs the parent's main module again (by name, or by path), so that
    objects defined there can be unpickled.  Workers need nothing from it -- their target lives
    in this module -- and ``chronofleet.coordinator.cli`` pulls in the planners, numpy and scipy: about
    45 MiB per worker for nothing.  ``Process.start()`` reads ``__main__.__spec__`` and
    ``__file__`` synchronously, so hiding them for the duration of the starts is enough; it is
    what the child sees when the parent is an interactive interpreter.
    """
    main = sys.modules.get("__main__")
    saved = {name: main.__dict__[name] for name in ("__spec__", "__file__") if main and name in main.__dict__}
    try:
        if main is not None:
            main.__dict__["__spec__"] = None
            main.__dict__.pop("__file__", None)
        yield
    finally:
        if main is not None:
            main.__dict__.update(saved)

@dataclass
class SwarmOutcome:
    announced: dict[int, list[str]] = field(default_factory=dict)
    refused: dict[str, str] = field(default_factory=dict)
    failures: dict[int, str] = field(default_factory=dict)
    results: dict[int, WorkerResult] = field(default_factory=dict)
    announce_seconds: float | None = None
    run_seconds: float = 0.0
    interrupted: bool = False


class Swarm:
    """Start the workers, wait for the announces and the duration, collect and report."""

    def __init__(self, plan: SwarmPlan, out=None):
        self.plan = plan
        self.out = out or sys.stdout
        self.ctx = mp.get_context("spawn")
        self.events = self.ctx.Queue()
        self.stop = self.ctx.Event()
        self.outcome = SwarmOutcome()
        self._interrupted = threading.Event()
        self._told: set[int] = set()

    def say(self, text: str) -> None:
        print(f"swarm: {text}", file=self.out, flush=True)

    def run(self) -> int:
        plan = self.plan
        self.say(f"{len(plan.robots)} robots on {plan.map_name} in {len(plan.workers)} process(es), "
                 f"coordinator at {plan.endpoint}")
        for note in plan.notes:
            self.say(note)
        if plan.nice:  # before the workers start: they inherit it
            os.nice(plan.nice)
        previous = {sig: signal.signal(sig, self._on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
        procs = [self.ctx.Process(target=worker_main, args=(w, self.events, self.stop), name=f"swarm-worker-{w.index}")
                 for w in plan.workers]
        began = time.monotonic()
        try:
            with _main_module_hidden():
                for p in procs:
                    p.start()
            ok = self._await_announces(procs, began)
            if ok:
                self._run_for_duration(procs)
        finally:
            self.stop.set()
            self._collect(procs)
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        return self._report()

    def _on_signal(self, signum, frame) -> None:
        self._interrupted.set()
        self.outcome.interrupted = True

    def _handle(self, event: tuple) -> None:
        kind, index = event[0], event[1]
        if kind == "announced":
            self.outcome.announced[index] = event[2]
            self.outcome.refused.update(event[3])
        elif kind == "failed":
            self.outcome.failures[index] = event[2]
        elif kind in ("done", "died"):
            self.outcome.results[index] = event[2]
            if kind == "died":
                w = self.plan.workers[index]
                self.say(f"process {index} (robots {w.robots[0].id} .. {w.robots[-1].id}) died on purpose "
                         f"(--kill-after), exit {DIE_EXIT_CODE}")

    def _drain(self, wait: float) -> None:
        try:
            self._handle(self.events.get(timeout=wait))
            while True:
                self._handle(self.events.get_nowait())
        except queue.Empty:
            pass

    def _finished(self, index: int, proc) -> bool:
        return index in self.outcome.results or index in self.outcome.failures or \
            (proc.exitcode is not None and self.events.empty())

    def _await_announces(self, procs, began: float) -> bool:
        deadline = began + WORKER_SPAWN_SECONDS + max(w.announce_timeout for w in self.plan.workers)
        while time.monotonic() < deadline and not self._interrupted.is_set():
            self._drain(0.2)
            pending = [i for i, p in enumerate(procs)
                       if i not in self.outcome.announced and not self._finished(i, p)]
            if not pending:
                break
        self.outcome.announce_seconds = time.monotonic() - began
        total = sum(len(v) for v in self.outcome.announced.values())
        self.say(f"{total}/{len(self.plan.robots)} robots announced in {self.outcome.announce_seconds:.2f} s")
        for rid, reason in sorted(self.outcome.refused.items()):
            print(f"chronofleet swarm: error: {reason}", file=sys.stderr, flush=True)
        self._tell_failures()
        missing = len(self.plan.workers) - len(self.outcome.announced) - len(self.outcome.failures)
        if missing > 0 and not self._interrupted.is_set():
            print(f"chronofleet swarm: error: {missing} process(es) did not report their announces in time",
                  file=sys.stderr, flush=True)
        return total == len(self.plan.robots)

    def _tell_failures(self) -> None:
        """One line per reason for the processes that failed since the last time."""
        by_reason: dict[str, list[str]] = {}
        for index, reason in sorted(self.outcome.failures.items()):
            if index not in self._told:
                by_reason.setdefault(reason, []).append(str(index))
                self._told.add(index)
        for reason, indices in by_reason.items():
            print(f"chronofleet swarm: error: process {', '.join(indices)}: {reason}", file=sys.stderr, flush=True)

    def _run_for_duration(self, procs) -> None:
        began = time.monotonic()
        end = None if self.plan.duration is None else began + self.plan.duration
        while not self._interrupted.is_set() and (end is None or time.monotonic() < end):
            self._drain(0.2)
            if all(self._finished(i, p) for i, p in enumerate(procs)):
                break
        self.outcome.run_seconds = time.monotonic() - began

    def _collect(self, procs) -> None:
        deadline = time.monotonic() + SHUTDOWN_SECONDS
        while time.monotonic() < deadline and not all(self._finished(i, p) for i, p in enumerate(procs)):
            self._drain(0.2)
        self._drain(0.0)
        for p in procs:
            p.join(timeout=max(0.1, deadline - time.monotonic()))
            if p.is_alive():
                p.kill()
                p.join(timeout=5)

    # -- the report -------------------------------------------------------------------------
    def _report(self) -> int:
        o = self.outcome
        results = [o.results[i] for i in sorted(o.results)]
        summary = summarize(self.plan, o, results)
        counters = summary["counters"]
        if results:
            self.say(f"ran {o.run_seconds:.1f} s after announcing, steps {summary['first_step']}..{summary['last_step']}")
            self.say("plans {plans_received} received, {plans_started} started, {plans_refused} refused, "
                     "{late_starts} started late; arrivals {arrivals} ({arrival_delay_steps} steps late in all), "
                     "max lag {max_lag} steps; stalls {stalls}, slow skips {slow_skips}; progress sent "
                     "{progress_sent}".format(**{k: counters.get(k, 0) for k in (
                         "plans_received", "plans_started", "plans_refused", "late_starts", "arrivals",
                         "arrival_delay_steps", "max_lag", "stalls", "slow_skips", "progress_sent")}))
            t = summary["ticker"]
            self.say(f"timer: {t['ticks']} ticks, {t['missed_steps']} steps handled late, "
                     f"tick work mean {t['mean_tick_ms']:.2f} ms, max {t['max_tick_ms']:.2f} ms (per process)")
            print(resource_line(summary["resources"]), file=self.out, flush=True)
            if summary["state"] is not None:
                st = summary["state"]
                self.say(f"state: {st['writes']} writes in all (up to {st['robots']} robots a file), "
                         f"mean {st['mean_write_ms']:.2f} ms, max {st['max_write_ms']:.2f} ms per write")
        if self.plan.record is not None and results:
            written = write_record(self.plan, results)
            self.say(f"executed trajectories of {written} robot(s) written to {self.plan.record}")
        if self.plan.report is not None:
            self.plan.report.parent.mkdir(parents=True, exist_ok=True)
            self.plan.report.write_text(json.dumps(summary, indent=1) + "\n")
        self._tell_failures()  # a process that failed after announcing (say, its state file became unwritable)
        if o.refused or o.failures or sum(len(v) for v in o.announced.values()) < len(self.plan.robots):
            return 2
        lost = [i for i in range(len(self.plan.workers)) if i not in o.results]
        if lost and not o.interrupted:
            print(f"chronofleet swarm: error: process(es) {lost} ended without a report", file=sys.stderr)
            return 1
        return 0


def summarize(plan: SwarmPlan, outcome: SwarmOutcome, results: list[WorkerResult]) -> dict[str, Any]:
    """Every number of the final report, as one JSON-ready document."""
    counters: dict[str, int] = {}
    for r in results:
        for name, value in r.counters.items():
            counters[name] = max(counters.get(name, 0), value) if name == "max_lag" else counters.get(name, 0) + value
    ticks = [r.ticker for r in results]
    ticker = {"ticks": max((t["ticks"] for t in ticks), default=0),
              "missed_steps": sum(t["missed_steps"] for t in ticks),
              "mean_tick_ms": max((t["mean_tick_ms"] for t in ticks), default=0.0),
              "max_tick_ms": max((t["max_tick_ms"] for t in ticks), default=0.0)}
    robots = sum(len(r.robots) for r in results) or len(plan.robots)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    peak = sum(r.peak_rss_kib for r in results)
    baseline = sum(r.baseline_rss_kib for r in results)
    steady = sum(r.cpu_seconds - r.cpu_at_ready for r in results)
    resources = {
        "robots": robots, "processes": len(plan.workers), "run_seconds": round(outcome.run_seconds, 3),
        "announce_seconds": round(outcome.announce_seconds or 0.0, 3),
        "cpu_user_s": round(children.ru_utime, 3), "cpu_sys_s": round(children.ru_stime, 3),
        "cpu_total_s": round(children.ru_utime + children.ru_stime, 3),
        "cpu_per_robot_s": round((children.ru_utime + children.ru_stime) / robots, 5),
        "cpu_after_announce_s": round(steady, 3),
        "core_share_per_robot_pct": round(100 * steady / robots / outcome.run_seconds, 4) if outcome.run_seconds else None,
        "peak_rss_total_mib": round(peak / 1024, 2), "peak_rss_per_robot_mib": round(peak / 1024 / robots, 4),
        "baseline_rss_per_process_mib": round(baseline / 1024 / max(1, len(results)), 2),
        "rss_per_robot_beyond_baseline_kib": round((peak - baseline) / robots, 1),
        "threads_per_process": max((r.threads for r in results), default=0),
        "worker_niceness": max((r.niceness for r in results), default=0),
    }
    states = [r.state for r in results if r.state is not None]
    state = None if not states else {
        "writes": sum(s["writes"] for s in states), "robots": max(s["robots"] for s in states),
        "mean_write_ms": round(sum(s["mean_write_ms"] * s["writes"] for s in states)
                               / max(1, sum(s["writes"] for s in states)), 3),
        "max_write_ms": max(s["max_write_ms"] for s in states)}
    return {"map": plan.map_name, "robots": len(plan.robots),
            "announced": sum(len(v) for v in outcome.announced.values()), "refused": outcome.refused,
            "failures": {str(k): v for k, v in outcome.failures.items()},
            "died": [r.index for r in results if r.died],
            "first_step": min((r.first_step for r in results if r.first_step is not None), default=None),
            "last_step": max((r.last_step for r in results if r.last_step is not None), default=None),
            "counters": counters, "ticker": ticker, "resources": resources, "state": state}


def resource_line(r: dict[str, Any]) -> str:
    share = f"{r['core_share_per_robot_pct']:.3f} % of a core per robot after announcing" \
        if r["core_share_per_robot_pct"] is not None else "no steady-state time"
    return (f"resources: {r['robots']} robots in {r['processes']} process(es): CPU {r['cpu_total_s']:.2f} s "
            f"(user {r['cpu_user_s']:.2f} + sys {r['cpu_sys_s']:.2f}) = {r['cpu_per_robot_s'] * 1000:.2f} ms per robot "
            f"({share}, {r['cpu_after_announce_s']:.2f} s in {r['run_seconds']:.1f} s); peak RSS {r['peak_rss_total_mib']:.1f} MiB "
            f"= {r['peak_rss_per_robot_mib']:.3f} MiB per robot (a process is {r['baseline_rss_per_process_mib']:.1f} MiB "
            f"with its session open and no robots; {r['rss_per_robot_beyond_baseline_kib']:.1f} KiB per robot beyond "
            f"that); {r['threads_per_process']} threads per process")


def write_record(plan: SwarmPlan, results: list[WorkerResult]) -> int:
    """The executed tracks as a plan document (docs/formats.md) on one common step range."""
    from chronofleet.files.plans import write_plan
    from chronofleet.shared.executed_track import ExecutedTrack
    from chronofleet.shared.plan import Plan, RobotPlan, Unplanned

    tracks: dict[str, ExecutedTrack] = {}
    for r in results:
        for rid, (first, last, runs) in r.tracks.items():
            tracks[rid] = ExecutedTrack(first_step=first, last_step=last, runs=[tuple(run) for run in runs])
    recorded = [t for t in tracks.values() if t.first_step is not None]
    start = min((t.first_step for t in recorded), default=0)
    end = max((t.last_step for t in recorded), default=start)
    robots, unplanned = [], []
    for spec in plan.robots:
        track = tracks.get(spec.id)
        if track is None or track.first_step is None:
            unplanned.append(Unplanned(spec.id, spec.start, spec.start, "no executed positions recorded"))
            continue
        path = track.path(start, track.last_step)
        robots.append(RobotPlan(spec.id, path[0], path[-1], path))
    stats = {"source": "chronofleet swarm (executed positions, one entry per coordinator step)",
             "robots": len(robots), "steps": end - start + 1,
             "faults": {s.id: asdict(s.faults) for s in plan.robots if s.faults.any}}
    doc = Plan(map=plan.map_name, planner="executed", robots=robots, unplanned=unplanned, stats=stats, start_step=start)
    assert plan.record is not None
    write_plan(doc, plan.record)
    return len(robots)


# -- command line ---------------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--count", type=int, required=True, help="number of simulated robots")
    parser.add_argument("--map", required=True, help="the coordinator's map file (start nodes are picked on it)")
    parser.add_argument("--eight-connected", action="store_true", help="grid maps: diagonal moves (as the coordinator)")
    parser.add_argument("--level", help="Open-RMF nav graphs: the level")
    add_connection_options(parser, Role.CLIENT, per_robot=True)
    parser.add_argument("--fleet", default="default", help="fleet name (key prefix chronofleet/<fleet>)")
    parser.add_argument("--starts", default="random", metavar="SCEN|random",
                        help="start nodes: 'random' distinct nodes (default) or the starts of a .scen file's first rows")
    parser.add_argument("--seed", type=int, default=0, help="seed for random starts and faults (default 0)")
    parser.add_argument("--id-prefix", default="r", help="robot ids are PREFIX0, PREFIX1, ... (default r)")
    parser.add_argument("--processes", type=int, help="worker processes, one Zenoh session each "
                        "(default: one per 250 robots, at most one per CPU)")
    parser.add_argument("--duration", type=float, metavar="SECONDS",
                        help="run this long after every robot announced (default: until Ctrl-C / SIGTERM)")
    parser.add_argument("--announce-timeout", type=float, default=15.0, metavar="SECONDS",
                        help="how long robots keep asking when no coordinator answers (default 15)")
    faults = parser.add_argument_group("faults (they break the plans' timing on purpose)")
    faults.add_argument("--delay-prob", type=float, default=0.0, metavar="P",
                        help="every robot: on each step it should move, it stalls with probability P")
    faults.add_argument("--lorr-delays", metavar="PROBLEM.json",
                        help="every robot: the League of Robot Runners problem's delayConfig (stalls of "
                             "minDelay..maxDelay moves, starting with pDelay per move)")
    faults.add_argument("--slow", action="append", metavar="ROBOT", help="this robot moves every other step; repeatable")
    faults.add_argument("--hang", action="append", metavar="ROBOT",
                        help="this robot stops driving and reporting (liveliness kept) after --hang-after; repeatable")
    faults.add_argument("--hang-after", type=float, default=2.0, metavar="SECONDS",
                        help="seconds after announcing when --hang robots freeze (default 2)")
    faults.add_argument("--kill-after", type=float, metavar="SECONDS",
                        help="the process hosting --kill ROBOT exits abruptly this long after announcing")
    faults.add_argument("--kill", metavar="ROBOT", help="with --kill-after: whose process dies (default: the first robot)")
    parser.add_argument("--record", metavar="FILE", help="write the executed trajectories as a plan document "
                        "(check it with: chronofleet audit FILE --map MAP)")
    parser.add_argument("--report", metavar="FILE", help="also write the final numbers as JSON")
    parser.add_argument("--state", metavar="DIR", help="keep every robot's physical position in DIR (one file per "
                        "process, written before each step in which a robot moves); a swarm started again with the "
                        "same DIR puts the robots it finds there where they stood, the others on free nodes")
    parser.add_argument("--reset-state", action="store_true",
                        help="move the --state folder aside (renamed DIR.reset-<time>, nothing deleted) and start afresh")
    parser.add_argument("--nice", type=int, default=0, metavar="N",
                        help="run the swarm N steps nicer (0..19, default 0): robots simulated on the "
                             "coordinator's own host then take the CPU it leaves, as robots on their own "
                             "computers would, instead of sharing it with the coordinator at its busiest")
    parser.add_argument("--log-level", default="warning", choices=["debug", "info", "warning", "error"])


def run_from_args(args: argparse.Namespace) -> int:
    if args.kill is not None and args.kill_after is None:
        raise SwarmOptionError("--kill needs --kill-after SECONDS")
    return Swarm(plan_swarm(args)).run()
