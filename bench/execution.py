"""``python -m chronofleet.bench.execution [--quick]``: the issue-5 execution benchmark, run for real.

The question is not "is the plan conflict-free" (the planner benchmarks answer that) but "does
the fleet stay collision-free, and how much throughput does it lose, when robots are late?".
So this runs the whole system as separate processes on a free 127.0.0.1 port, as
``chronofleet demo`` does (its helpers start and stop them):

* the coordinator daemon (router mode, not durable: no ``--data``) on ``maps/warehouse-large.yaml``,
* ``chronofleet swarm`` with the robots, ``--delay-prob`` stalls, ``--record`` and ``--report``,
* in this process, a *lifelong* dispatcher: a thread keeps one unfinished task per robot (a new
  random goal whenever a task ends, no two unfinished tasks to one goal, bounded in total), so the
  fleet stays busy for the whole measured window instead of draining a fixed batch.

The measured window is a number of *coordinator steps*: the daemon's clock is wall time
(``floor((now - epoch) / step_seconds)``), so 500 steps at 0.1 s are 50 s whatever the load; a
machine that cannot keep up shows it as late swarm ticks and a daemon near 100 % of a core, not
as fewer steps.  Runs (full):

* A: 200 robots, delay probability 0.1, 500 steps of 0.1 s;
* B: the same with delay probability 0 (same seed: same starts, same goal sequence), the
  reference for the throughput ratio;
* C: 1,000 robots in 4 swarm processes, delay 0.1, 300 steps (``--big-step`` sets its step).

Per run: tasks done in the window and per 100 steps, tasks by final state, executed conflicts
(the independent audit of the swarm's recording: what the robots actually did), the audit of the
coordinator's reservation timeline, the swarm's counters (stalls injected, steps robots waited
for a release, max lag), CPU and peak RSS per robot (the swarm report), the daemon's CPU
(utime+stime from ``/proc/<pid>/stat`` over the window and in all, read before it is stopped)
and its peak RSS (``VmHWM``), and how responsive the daemon stayed (round trip of its status
query).  The report goes to ``bench/results/execution.md`` and stdout.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from chronofleet.bench import MAPS_DIR, RESULTS_DIR, machine_description, markdown_table
from chronofleet.coordinator.local_fleet import FleetProcess, LocalFleet, chronofleet_command, stop_process
from chronofleet.coordinator.dispatcher import Dispatcher
from chronofleet.files.maps import load_map
from chronofleet.files.plans import read_plan_document
from chronofleet.shared.audit import CONFLICT_KINDS, audit_plan, format_report
from chronofleet.shared.protocol import Keys, TaskRequest

FLEET = "bench-exec"
CLK_TCK = os.sysconf("SC_CLK_TCK")


@dataclass
class RunSpec:
    """One benchmark run: the fleet, the fault rate and how many coordinator steps to measure."""

    name: str
    robots: int
    processes: int
    steps: int
    step_seconds: float
    delay_prob: float
    seed: int
    map: Path
    open_tasks: int | None = None       # tasks kept unfinished (default: one per robot)
    swarm_args: tuple[str, ...] = ()    # more options for the swarm (e.g. --lorr-delays FILE)
    delays: str = ""                    # how robots are delayed, for the report (default: delay p)
    warmup_s: float = 0.0               # before the window: wait up to this long for the first tasks to be planned
    topology: str = "embedded"          # "embedded": the daemon is the Zenoh router; "site-router": a
    #                                     separate `chronofleet router` that daemon and swarm connect to
    swarm_nice: int = 0                 # the swarm's `--nice` (0: it shares the CPU with the daemon as an equal)

    def describe(self) -> str:
        delays = self.delays or f"delay p={self.delay_prob:g}"
        tasks = "" if self.open_tasks is None else f", {self.open_tasks} tasks kept open"
        where = "" if self.topology == "embedded" else ", robots and daemon connected to a separate site router"
        nice = f", the swarm at nice {self.swarm_nice}" if self.swarm_nice else ""
        return (f"{self.name}: {self.robots} robots ({self.processes} swarm process(es)), {delays}{tasks}, "
                f"{self.steps} steps of {self.step_seconds:g} s on {self.map.stem}, seed {self.seed}{where}{nice}")


@dataclass
class RunResult:
    """Everything measured in one run (plain data, so it can be dumped as JSON)."""

    spec: RunSpec
    commands: list[str] = field(default_factory=list)
    load_at_start: str = ""
    announced: int = 0
    announce_seconds: float = 0.0
    coordinator_ready_s: float = 0.0
    warmup_seconds: float = 0.0
    planned_latency_s: dict[str, float | None] = field(default_factory=dict)
    # the same, of the tasks the coordinator never put off for their goal (the goal-wait deferral)
    planned_latency_undeferred_s: dict[str, float | None] = field(default_factory=dict)
    never_planned_in_window: int = 0
    slowest_planned_by_second: list[list[float]] = field(default_factory=list)
    """Where the slowest 1 % of put -> planned (tasks never deferred) were put: [second of the
    window, how many of them, their longest in seconds], the busiest seconds first; a few
    seconds holding them all point at a stall, many at a steady queue."""
    window_steps: int = 0
    window_seconds: float = 0.0
    done_in_window: int = 0
    tasks_put: int = 0
    finals: dict[str, int] = field(default_factory=dict)
    unfinished_at_end: int = 0
    oldest_unfinished_s: float | None = None
    done_latency_s: dict[str, float | None] = field(default_factory=dict)
    failure_reasons: list[str] = field(default_factory=list)
    executed_conflicts: int | None = None
    executed_findings: dict[str, int] = field(default_factory=dict)
    executed_report: str = ""
    executed_start_step: int = 0
    timeline_conflicts: int | None = None
    timeline_findings: dict[str, int] = field(default_factory=dict)
    timeline_report: str = ""
    swarm: dict[str, Any] = field(default_factory=dict)
    swarm_exit: int | None = None
    swarm_tail: str = ""
    daemon_cpu_window_s: float | None = None
    router_cpu_window_s: float | None = None  # the site router's process (topology "site-router")
    router_cpu_total_s: float | None = None
    router_hwm_mib: float | None = None
    daemon_cpu_total_s: float | None = None
    daemon_hwm_mib: float | None = None
    daemon_exit: int | None = None
    daemon_log_levels: dict[str, int] = field(default_factory=dict)
    daemon_log_samples: list[str] = field(default_factory=list)
    status_end: dict[str, Any] = field(default_factory=dict)
    status_rtt_ms: list[float] = field(default_factory=list)
    wall_seconds: float = 0.0
    error: str = ""

    @property
    def per_100_steps(self) -> float | None:
        return 100.0 * self.done_in_window / self.window_steps if self.window_steps else None


# -- /proc readings of the daemon ------------------------------------------------------------

def proc_cpu_seconds(pid: int) -> float | None:
    """utime + stime of a live process (``/proc/<pid>/stat`` fields 14 and 15), None if gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()  # the command name may contain spaces
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def proc_hwm_mib(pid: int) -> float | None:
    """Peak resident set (``VmHWM``) of a live process in MiB, None if gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


# -- the lifelong dispatcher -----------------------------------------------------------------

class LifelongFeeder:
    """Keeps ``target`` tasks unfinished: whenever one ends, another random goal is put.

    Why this shape: lifelong MAPF throughput is only meaningful while every robot has work, and
    a fixed batch would measure the tail of the last tasks instead.  Goals of unfinished tasks are
    not reused (a warehouse system does not send two robots to one station at once); the total is
    bounded by ``max_tasks`` so a coordinator that ends tasks instantly cannot make this loop run
    away.  The goal sequence depends only on the seed, so runs A and B draw the same goals.
    """

    def __init__(self, dispatcher: Dispatcher, nodes: list[str], target: int, max_tasks: int, seed: int,
                 prefix: str):
        self.dispatcher = dispatcher
        self.nodes = nodes
        self.target = target
        self.max_tasks = max_tasks
        self.rng = random.Random(seed)
        self.prefix = prefix
        self.put = 0
        self.open: list[str] = []
        self.goals: dict[str, str] = {}
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="lifelong-feeder", daemon=True)

    def start(self) -> None:
        self.thread.start()

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=10)

    def _top_up(self) -> None:
        watches = self.dispatcher.watches
        self.open = [t for t in self.open if not watches[t].final]
        busy = {self.goals[t] for t in self.open}
        batch = []
        while len(self.open) + len(batch) < self.target and self.put + len(batch) < self.max_tasks:
            goal = self.rng.choice(self.nodes)
            if goal in busy:
                continue
            busy.add(goal)
            task = TaskRequest(id=f"{self.prefix}{self.put + len(batch):06d}", goal=goal)
            self.goals[task.id] = goal
            batch.append(task)
        if batch:
            self.dispatcher.send(batch, rate=None)
            self.put += len(batch)
            self.open.extend(t.id for t in batch)

    def _run(self) -> None:
        while not self.stop.is_set():
            self._top_up()
            self.stop.wait(0.05)


# -- one run ---------------------------------------------------------------------------------

def _status(dispatcher: Dispatcher, keys: Keys, rtts: list[float], full: bool = False) -> dict[str, Any]:
    """The daemon's status document, timing the round trip (how responsive its loop is); without
    ``full`` its per-robot map is left out (polled every second, that map alone would load a
    daemon with thousands of robots, and the measurement with it)."""
    began = time.perf_counter()
    status = dispatcher.query(keys.status if full else keys.status_summary, timeout=10.0)
    rtts.append(1000.0 * (time.perf_counter() - began))
    return status


def _read_log(path: Path, result: RunResult) -> None:
    """Count the daemon's JSON log lines by level; keep a few warnings and errors for the report."""
    levels: dict[str, int] = {}
    for line in path.read_text(errors="replace").splitlines():
        try:
            level = json.loads(line).get("level", "?")
        except (json.JSONDecodeError, AttributeError):
            level = "unparsed"
        levels[level] = levels.get(level, 0) + 1
        if level in ("warning", "error", "unparsed") and len(result.daemon_log_samples) < 12:
            result.daemon_log_samples.append(line[:400])
    result.daemon_log_levels = levels


def run_one(spec: RunSpec, workdir: Path, daemon_log_level: str, profile: bool = False,
            daemon_args: tuple[str, ...] = ()) -> RunResult:
    """Start daemon and swarm, keep the fleet busy for ``spec.steps`` steps, stop, audit."""
    result = RunResult(spec)
    began_wall = time.monotonic()
    try:
        result.load_at_start = f"{spec.name}: " + " / ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        pass
    graph = load_map(spec.map)
    nodes = list(graph.nodes)
    keys = Keys(FLEET)
    out = workdir / spec.name
    out.mkdir(parents=True, exist_ok=True)
    record, report, log_path, swarm_log = out / "run.json", out / "swarm.json", out / "coordinator.log", out / "swarm.log"
    settle_s = 60.0 + spec.robots / 20  # spawn + announce allowance, grows with the fleet
    window_s = spec.steps * spec.step_seconds
    fleet = LocalFleet(spec.map, out, fleet=FLEET, step_seconds=spec.step_seconds)
    daemon_args = ("--log-level", daemon_log_level) + tuple(daemon_args)
    if profile:  # where the daemon's event loop spends its time: python -m pstats <workdir>/<run>/coordinator.prof
        daemon_args += ("--profile", str(out / "coordinator.prof"))
    swarm_args = ("--processes", str(spec.processes), "--delay-prob", str(spec.delay_prob),
                  "--seed", str(spec.seed), "--duration", str(round(window_s + settle_s + spec.warmup_s + 60)),
                  "--announce-timeout", str(round(settle_s)), "--record", str(record), "--report", str(report),
                  *spec.swarm_args, *(("--nice", str(spec.swarm_nice)) if spec.swarm_nice else ()))
    result.commands = [" ".join(fleet.coordinator_command(*daemon_args)[3:]),
                       " ".join(fleet.swarm_command(spec.robots, *swarm_args)[3:])]
    router = None
    if spec.topology == "site-router":  # the daemon is a client of a separate router, as the robots are
        result.commands.insert(0, " ".join(chronofleet_command("router", "--listen", fleet.endpoint)[3:]))
        result.commands[1] = " ".join(fleet.coordinator_command(*daemon_args, "--connect", fleet.endpoint,
                                                                listen=False)[3:])
    elif spec.topology != "embedded":
        raise ValueError(f"unknown topology {spec.topology!r} (embedded, site-router)")
    daemon = swarm = None
    feeder = None
    timeline: dict[str, Any] | None = None
    try:
        # the coordinator first (on a large map it builds its search space for a while), then the
        # swarm: the announce time counts from the swarm's start
        t_start = time.monotonic()
        if spec.topology == "site-router":
            router = FleetProcess("router", chronofleet_command("router", "--listen", fleet.endpoint), out,
                                  "router.log", fleet.env).start()
            router.wait_event("routing", timeout=60.0)
            daemon = fleet.start_coordinator(*daemon_args, "--connect", fleet.endpoint, log=log_path.name, listen=False)
        else:
            daemon = fleet.start_coordinator(*daemon_args, log=log_path.name)
        with fleet.session(timeout=300.0) as session:
            fleet.wait_ready(session, timeout=300.0)
            result.coordinator_ready_s = time.monotonic() - t_start
            swarm = fleet.start_swarm(spec.robots, *swarm_args, log=swarm_log.name)
            dispatcher = Dispatcher(session, keys)
            try:
                t_announce = time.monotonic()
                result.announced = dispatcher.wait_for_robots(spec.robots, timeout=settle_s)
                result.announce_seconds = time.monotonic() - t_announce
                if result.announced < spec.robots:
                    raise RuntimeError(f"only {result.announced} of {spec.robots} robots announced "
                                       f"within {settle_s:.0f} s")
                open_tasks = spec.open_tasks or spec.robots
                feeder = LifelongFeeder(dispatcher, nodes, target=open_tasks,
                                        max_tasks=open_tasks * 2 + spec.steps * spec.robots // 10,
                                        seed=spec.seed, prefix=f"{spec.name}-")
                if spec.warmup_s:  # the first burst of tasks (every robot idle) is not the steady state
                    t_warm = time.monotonic()
                    feeder.start()
                    while time.monotonic() - t_warm < spec.warmup_s:
                        time.sleep(1.0)
                        try:
                            if _status(dispatcher, keys, result.status_rtt_ms)["queued"] == 0:
                                break
                        except (TimeoutError, RuntimeError):
                            pass
                    result.warmup_seconds = time.monotonic() - t_warm
                    # the bound is the window's: a long warm-up must not use it up (it once did, in
                    # 240 s, and the window then measured a fleet running out of tasks)
                    feeder.max_tasks = feeder.put + open_tasks * 2 + spec.steps * spec.robots // 10
                status = _status(dispatcher, keys, result.status_rtt_ms)
                start_step, t0 = status["step"], time.perf_counter()
                cpu0 = proc_cpu_seconds(daemon.pid)
                router_cpu0 = None if router is None else proc_cpu_seconds(router.pid)
                if not spec.warmup_s:
                    feeder.start()
                end_step = start_step + spec.steps
                deadline = time.perf_counter() + window_s * 3 + 60  # a bound even if the clock misbehaves
                step = start_step
                while step < end_step and time.perf_counter() < deadline:
                    time.sleep(min(1.0, max(0.05, (end_step - step) * spec.step_seconds)))
                    try:
                        step = _status(dispatcher, keys, result.status_rtt_ms)["step"]
                    except (TimeoutError, RuntimeError) as exc:
                        result.error = f"status query failed during the window: {exc}"
                t1 = time.perf_counter()
                feeder.close()
                cpu1 = proc_cpu_seconds(daemon.pid)
                router_cpu1 = None if router is None else proc_cpu_seconds(router.pid)
                result.window_steps, result.window_seconds = step - start_step, t1 - t0
                if cpu0 is not None and cpu1 is not None:
                    result.daemon_cpu_window_s = cpu1 - cpu0
                if router_cpu0 is not None and router_cpu1 is not None:
                    result.router_cpu_window_s = router_cpu1 - router_cpu0
                watches = list(dispatcher.watches.values())
                done_at = [w.seen["done"] for w in watches if "done" in w.seen]
                result.done_in_window = sum(1 for t in done_at if t0 <= t <= t1)
                result.tasks_put = len(watches)
                for w in watches:
                    state = w.final or "unfinished"
                    result.finals[state] = result.finals.get(state, 0) + 1
                unfinished = [w for w in watches if not w.final]
                result.unfinished_at_end = len(unfinished)
                if unfinished:
                    result.oldest_unfinished_s = round(t1 - min(w.put_at for w in unfinished), 1)
                put_in_window = [w for w in watches if t0 <= w.put_at <= t1]
                planned = [w.seen["planned"] - w.put_at for w in put_in_window if "planned" in w.seen]
                result.never_planned_in_window = len(put_in_window) - len(planned)
                result.planned_latency_s = _latencies(planned)
                result.planned_latency_undeferred_s = _latencies(
                    [w.seen["planned"] - w.put_at for w in put_in_window if "planned" in w.seen and not w.deferred])
                result.slowest_planned_by_second = _slowest_by_second(
                    [(w.put_at - t0, w.seen["planned"] - w.put_at) for w in put_in_window
                     if "planned" in w.seen and not w.deferred])
                lat = [w.seen["done"] - w.put_at for w in watches if "done" in w.seen]
                if lat:
                    p50, p99 = np.percentile(lat, [50, 99])
                    result.done_latency_s = {"p50": round(float(p50), 2), "p99": round(float(p99), 2),
                                             "max": round(max(lat), 2)}
                result.failure_reasons = sorted({w.reason for w in watches if w.final in ("failed", "rejected")})[:5]
                result.status_end = _status(dispatcher, keys, result.status_rtt_ms, full=True)
                timeline = dispatcher.query(keys.timeline, timeout=30.0)
            finally:
                if feeder is not None:
                    feeder.close()
                dispatcher.close()
        stop_process(swarm, timeout=90.0)  # on SIGTERM it collects the tracks and writes the recording
        result.swarm_exit = swarm.returncode
        result.daemon_cpu_total_s = proc_cpu_seconds(daemon.pid)
        result.daemon_hwm_mib = proc_hwm_mib(daemon.pid)
    except Exception as exc:  # a failed run is a result to report; the others still run
        result.error = (result.error + "; " if result.error else "") + f"{type(exc).__name__}: {exc}"
    finally:
        stop_process(swarm, timeout=90.0)
        if daemon is not None and result.daemon_hwm_mib is None:
            result.daemon_cpu_total_s = proc_cpu_seconds(daemon.pid)
            result.daemon_hwm_mib = proc_hwm_mib(daemon.pid)
        stop_process(daemon)
        result.daemon_exit = None if daemon is None else daemon.returncode
        if router is not None:
            result.router_cpu_total_s = proc_cpu_seconds(router.pid)
            result.router_hwm_mib = proc_hwm_mib(router.pid)
            stop_process(router)
    if timeline is not None:
        tl = audit_plan(graph, timeline)
        result.timeline_conflicts = sum(tl.count(k) for k in CONFLICT_KINDS)
        result.timeline_findings = {k: len(v) for k, v in tl.by_kind().items()}
        result.timeline_report = format_report(tl, lines_per_kind=5)
    if record.exists():
        ex = audit_plan(graph, read_plan_document(record))
        result.executed_conflicts = sum(ex.count(k) for k in CONFLICT_KINDS)
        result.executed_findings = {k: len(v) for k, v in ex.by_kind().items()}
        result.executed_report = format_report(ex, lines_per_kind=5)
        result.executed_start_step = ex.start_step
    if report.exists():
        result.swarm = json.loads(report.read_text())
    result.swarm_tail = swarm_log.read_text(errors="replace")[-3000:]
    _read_log(log_path, result)
    result.wall_seconds = time.monotonic() - began_wall
    return result


# -- report ----------------------------------------------------------------------------------

def _f(value: Any, digits: int = 2) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def _latencies(seconds: list[float]) -> dict[str, float | None]:
    """p50, p99, max and count of latencies in seconds (empty: nothing measured)."""
    if not seconds:
        return {}
    p50, p99 = np.percentile(seconds, [50, 99])
    return {"p50": round(float(p50), 3), "p99": round(float(p99), 3), "max": round(max(seconds), 3),
            "count": len(seconds)}


def _slowest_by_second(put_and_latency: list[tuple[float, float]], share: float = 0.01,
                       rows: int = 8) -> list[list[float]]:
    """The slowest ``share`` of the latencies, counted by the whole second of the window in which
    their tasks were put: ``[second, count, longest]``, the busiest seconds first."""
    if not put_and_latency:
        return []
    ranked = sorted(put_and_latency, key=lambda pl: -pl[1])[:max(1, int(len(put_and_latency) * share))]
    seconds: dict[int, list[float]] = {}
    for put, latency in ranked:
        seconds.setdefault(int(put), []).append(latency)
    busiest = sorted(seconds.items(), key=lambda kv: (-len(kv[1]), kv[0]))
    return [[second, len(lat), round(max(lat), 3)] for second, lat in busiest[:rows]] + \
        ([[-1, sum(len(lat) for _, lat in busiest[rows:]), 0.0]] if len(busiest) > rows else [])


def _first_tries(counters: dict[str, Any]) -> str:
    """``first_tries_planned`` of ``first_tries`` (the fleet's counters in the status), as a share."""
    tries, planned = counters.get("first_tries"), counters.get("first_tries_planned")
    if not tries or planned is None:
        return "-"
    return f"{planned} of {tries} ({100 * planned / tries:.1f} %)"


def _latency_row(latencies: dict[str, float | None]) -> str:
    return " / ".join(f"{1000 * latencies[k]:.0f} ms" if latencies.get(k) is not None else "-"
                      for k in ("p50", "p99", "max")) + f" / {latencies.get('count', 0)}"


def _holds(holds: dict[str, dict[str, Any]]) -> str:
    """The daemon's ``loop_holds``: how long each kind of work held its event loop in one go."""
    if not holds:
        return "-"
    return "; ".join(f"{what} {_f(h.get('p99_ms'), 1)} / {_f(h.get('max_ms'), 1)} ms" for what, h in holds.items())


def _collections(collector: dict[str, Any]) -> str:
    """The daemon's ``collector``: the cyclic garbage collector's pauses, which hold every thread."""
    gens = [f"{g} {_f(c.get('p99_ms'), 1)} / {_f(c.get('max_ms'), 1)} ms ({_f(c.get('count'))})"
            for g, c in sorted(collector.items()) if isinstance(c, dict)]
    return "; ".join(gens) + f"; frozen {_f(collector.get('frozen'))}" if gens else "-"


def run_table(r: RunResult) -> str:
    """One run as a two-column markdown table (what, result)."""
    s = r.spec
    c = r.swarm.get("counters", {})
    res = r.swarm.get("resources", {})
    tick = r.swarm.get("ticker", {})
    robots = res.get("robots") or s.robots
    rtt = r.status_rtt_ms
    daemon_share = (r.daemon_cpu_window_s / r.window_seconds) if r.daemon_cpu_window_s is not None and r.window_seconds else None
    router_share = (r.router_cpu_window_s / r.window_seconds) if r.router_cpu_window_s is not None and r.window_seconds else None
    rows = [
        ("Zenoh routing", "in the daemon's process (it is the router)" if s.topology == "embedded" else
         "a separate `chronofleet router` process; daemon and swarm are its clients"),
        ("coordinator ready (answers its status) after start", f"{r.coordinator_ready_s:.1f} s"),
        ("robots that had the coordinator's answer to their announce (the swarm's count)",
         f"{_f(r.swarm.get('announced'))} of {s.robots}" + (f" ({len(r.swarm.get('refused') or {})} refused or "
                                                             "unanswered)" if r.swarm.get("refused") else "")),
        ("robots the coordinator took in (its status)", f"{r.announced} of {s.robots} (in {r.announce_seconds:.1f} s from the swarm's start, "
                             f"swarm processes: {s.processes})"),
        ("first tasks planned before the window (warm-up)", f"{r.warmup_seconds:.1f} s" if s.warmup_s else "-"),
        ("measured window", f"{r.window_steps} coordinator steps = {r.window_seconds:.1f} s (step {s.step_seconds:g} s)"),
        ("**tasks done in the window**", str(r.done_in_window)),
        ("**tasks done per 100 steps**", _f(r.per_100_steps, 1)),
        ("tasks put / by final state", f"{r.tasks_put}: " + ", ".join(f"{n} {k}" for k, n in sorted(r.finals.items()))),
        ("**task put -> planned** (tasks put in the window, dispatcher's clock), p50 / p99 / max / count",
         _latency_row(r.planned_latency_s)
         + (f" ({r.never_planned_in_window} put in the window not planned by its end)" if r.never_planned_in_window else "")),
        ("task put -> planned, tasks never put off for their goal (the goal-wait deferral), p50 / p99 / max / count",
         _latency_row(r.planned_latency_undeferred_s)),
        ("the slowest 1 % of those by the second of the window they were put in: second (count, longest)",
         ", ".join(f"{int(s)} s ({int(n)}, {lat:.2f} s)" if s >= 0 else f"{int(n)} in other seconds"
                   for s, n, lat in r.slowest_planned_by_second) or "-"),
        ("task put -> done, p50 / p99 / max", " / ".join(f"{r.done_latency_s.get(k, '-')} s" for k in ("p50", "p99", "max"))),
        ("unfinished at the end of the window (oldest)", f"{r.unfinished_at_end} ({_f(r.oldest_unfinished_s, 1)} s)"),
        ("**executed conflicts** (audit of what the robots did)",
         _f(r.executed_conflicts) + ("" if not r.executed_findings else f" (findings: {r.executed_findings})")),
        ("conflicts in the coordinator's timeline (plan audit)",
         _f(r.timeline_conflicts) + ("" if not r.timeline_findings else f" (findings: {r.timeline_findings})")),
        ("stalls injected", _f(c.get("stalls"))),
        ("steps robots waited for a release (held_steps)", _f(c.get("held_steps"))),
        ("max lag behind plan (steps)", _f(c.get("max_lag"))),
        ("arrivals (steps late in all)", f"{_f(c.get('arrivals'))} ({_f(c.get('arrival_delay_steps'))})"),
        ("swarm: CPU per robot (whole run) / core share per robot after announcing",
         f"{_f(1000 * res['cpu_per_robot_s'] if 'cpu_per_robot_s' in res else None, 1)} ms / "
         f"{_f(res.get('core_share_per_robot_pct'), 3)} %"),
        ("swarm: peak RSS per robot (all processes / robots)",
         f"{_f(res.get('peak_rss_per_robot_mib'), 3)} MiB (total {_f(res.get('peak_rss_total_mib'), 1)} MiB; "
         f"{_f(res.get('rss_per_robot_beyond_baseline_kib'), 1)} KiB per robot beyond an empty process)"),
        ("swarm: ticks / steps handled late (sum over processes) / max tick work",
         f"{_f(tick.get('ticks'))} / {_f(tick.get('missed_steps'))} / {_f(tick.get('max_tick_ms'), 1)} ms"),
        ("daemon: CPU in the window (share of one core)",
         f"{_f(r.daemon_cpu_window_s, 1)} s ({_f(daemon_share, 2)})"),
        *([] if s.topology == "embedded" else [
            ("site router (its own process; not in the daemon's CPU above): CPU in the window (share of one "
             "core) / in all / peak RSS",
             f"{_f(r.router_cpu_window_s, 1)} s ({_f(router_share, 2)}) / {_f(r.router_cpu_total_s, 1)} s / "
             f"{_f(r.router_hwm_mib, 1)} MiB")]),
        ("daemon: CPU in all / per robot", f"{_f(r.daemon_cpu_total_s, 1)} s / "
         f"{_f(1000 * r.daemon_cpu_total_s / robots if r.daemon_cpu_total_s is not None else None, 1)} ms"),
        ("daemon: peak RSS (VmHWM)", f"{_f(r.daemon_hwm_mib, 1)} MiB"),
        ("daemon: status query round trip p50 / max",
         f"{_f(float(np.percentile(rtt, 50)) if rtt else None, 1)} / {_f(max(rtt) if rtt else None, 1)} ms"),
        ("daemon: plans sent / move-aside orders / planning latency p50 / p99",
         f"{_f(r.status_end.get('plans_sent'))} / {_f(r.status_end.get('aside_moves'))} / "
         f"{_f(r.status_end.get('planning_latency', {}).get('p50_ms'))} / "
         f"{_f(r.status_end.get('planning_latency', {}).get('p99_ms'))} ms"),
        ("daemon: tasks planned at their first try (the others wait for a later round: planning latency)",
         _first_tries(r.status_end.get("counters", {}))),
        ("daemon: progress -> the releases it unlocks, p50 / p99 / count",
         f"{_f(r.status_end.get('release_latency', {}).get('p50_ms'))} / "
         f"{_f(r.status_end.get('release_latency', {}).get('p99_ms'))} ms / "
         f"{_f(r.status_end.get('release_latency', {}).get('count'))}"),
        ("daemon: reports handled from the fast lane (robots others waited for) / robots in it at the end",
         f"{_f(r.status_end.get('fast_lane', {}).get('reports'))} / {_f(r.status_end.get('fast_lane', {}).get('robots'))}"),
        ("daemon: longest holds of its event loop, p99 / max (messages, planning slices, tick phases)",
         _holds(r.status_end.get("loop_holds", {}))),
        ("daemon: the same holds in the loop thread's own CPU time, p99 / max",
         _holds(r.status_end.get("loop_work", {}))),
        ("daemon: Python's garbage collections, pauses p99 / max per generation (count); objects frozen",
         _collections(r.status_end.get("collector", {}))),
        ("daemon log lines by level", ", ".join(f"{n} {k}" for k, n in sorted(r.daemon_log_levels.items())) or "-"),
        ("exit codes: swarm / daemon", f"{_f(r.swarm_exit)} / {_f(r.daemon_exit)}"),
        ("wall time of the run (setup, window, stop, audit)", f"{r.wall_seconds:.0f} s"),
    ]
    return markdown_table(["what", "result"], rows)


def render(results: list[RunResult], args: argparse.Namespace, total_s: float,
           title: str = "Execution under delays: lifelong tasks, executed conflicts, throughput, resources",
           command: str = "python -m chronofleet.bench.execution") -> str:
    machine = machine_description()
    try:
        machine["load average at the end"] = " / ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        pass
    loads = sorted({r.load_at_start for r in results if r.load_at_start})
    if loads:
        machine["load average at each run's start"] = "; ".join(loads)
    module = command.split()[-1].replace(".", "/")
    lines = [f"# {title}", "",
             f"Measured by `{command}{' --quick' if args.quick else ''}` "
             f"({module}.py explains the method) in {total_s:.0f} s.", "",
             "## Machine", "", "\n".join(f"- **{k}**: {v}" for k, v in machine.items()), "",
             "## Method", "",
             "Daemon, swarm and this dispatcher are separate processes on 127.0.0.1. The dispatcher keeps one "
             "unfinished random task per robot, or as many as the run says (lifelong: a new goal whenever a task "
             "ends). The window is counted "
             "in coordinator steps, whose clock is wall time. *Executed conflicts* is the independent audit "
             "(`shared/audit.py`) of the swarm's recording of where every robot actually was at every step; the "
             "plan audit checks the coordinator's reservation timeline at the end. Swarm counters and resources "
             "cover the swarm's whole life (announce included); the daemon is not durable (no `--data`).", ""]
    by_name = {r.spec.name: r for r in results}
    a, b = by_name.get("A"), by_name.get("B")
    if a is not None and b is not None and a.per_100_steps and b.per_100_steps:
        lines += ["## Throughput with delays against without", "",
                  markdown_table(["run", "delay p", "tasks done", "steps", "tasks / 100 steps"],
                                 [[r.spec.name, r.spec.delay_prob, r.done_in_window, r.window_steps, _f(r.per_100_steps, 1)]
                                  for r in (a, b)]),
                  "", f"**Ratio A / B (throughput kept under 10 % delays): {a.per_100_steps / b.per_100_steps:.3f}**", ""]
    for r in results:
        lines += [f"## Run {r.spec.describe()}", "", "Commands (`python -m`):", "",
                  "\n".join(f"    {c}" for c in r.commands), "", run_table(r), ""]
        if r.error:
            lines += [f"**Run error:** {r.error}", ""]
        if r.executed_conflicts or r.timeline_conflicts or r.executed_findings or r.timeline_findings:
            lines += [f"Audit details (the audit counts steps from the document's start_step: add "
                      f"{r.executed_start_step} to the executed steps for coordinator steps):", "", "```", "executed " + r.executed_report, "timeline " + r.timeline_report,
                      "```", ""]
        if r.failure_reasons:
            lines += ["Reasons of failed / rejected tasks: " + "; ".join(r.failure_reasons), ""]
        if r.daemon_log_samples:
            lines += ["First warning / error lines of the daemon:", "", "```", *r.daemon_log_samples, "```", ""]
        if r.error or r.swarm_exit not in (0, None):
            lines += ["Swarm output (tail):", "", "```", r.swarm_tail[-1500:], "```", ""]
    return "\n".join(lines)


SWARM_NICE_HELP = ("the swarm's --nice (0..19, default 0): robots simulated on this host then take the CPU "
                   "the coordinator leaves, as robots on their own computers would, rather than share the "
                   "cores with it at its busiest (the steps when they all report)")


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="smoke test: 50 robots, 150 steps, A and B only (< 2 min)")
    p.add_argument("--map", type=Path, default=MAPS_DIR / "warehouse-large.yaml", help="map (default warehouse-large)")
    p.add_argument("--seed", type=int, default=1, help="seed of starts, stalls and goals (default 1)")
    p.add_argument("--step-seconds", type=float, default=0.1, help="coordinator step of runs A and B (default 0.1)")
    p.add_argument("--big-step", type=float, default=0.1, help="coordinator step of run C, 1,000 robots (default 0.1)")
    p.add_argument("--runs", default=None, help="comma-separated subset of A,B,C (default: all; --quick: A,B)")
    p.add_argument("--daemon-log-level", default="info", choices=["debug", "info", "warning", "error"])
    p.add_argument("--replan-delay", type=int, help="the daemon's --replan-delay (default: the daemon's)")
    p.add_argument("--retry-backoff", type=int, help="the daemon's --retry-backoff (default: the daemon's)")
    p.add_argument("--detour-limit", type=float, help="the daemon's --detour-limit (default: the daemon's; 0: none)")
    p.add_argument("--daemon-profile", action="store_true",
                   help="profile the daemon's event loop: coordinator.prof in each run's folder (use --workdir)")
    p.add_argument("--swarm-nice", type=int, default=0, metavar="N", help=SWARM_NICE_HELP)
    p.add_argument("--workdir", type=Path, help="keep logs, recordings and reports here (default: a temporary folder)")
    p.add_argument("--out", type=Path, help="markdown report (default bench/results/execution.md; "
                                            "--quick: bench/results/execution-quick.md)")
    p.add_argument("--json", type=Path, metavar="FILE", help="also dump every measured number as JSON")
    return p


def plan_runs(args: argparse.Namespace) -> list[RunSpec]:
    if args.quick:
        robots, steps, big = 50, 150, None
    else:
        robots, steps, big = 200, 500, RunSpec("C", 1000, 4, 300, args.big_step, 0.1, args.seed, args.map)
    specs = [RunSpec("A", robots, 1, steps, args.step_seconds, 0.1, args.seed, args.map),
             RunSpec("B", robots, 1, steps, args.step_seconds, 0.0, args.seed, args.map)]
    for spec in specs + ([big] if big is not None else []):
        spec.swarm_nice = args.swarm_nice
    if big is not None:
        specs.append(big)
    wanted = [n.strip() for n in (args.runs or ",".join(s.name for s in specs)).split(",") if n.strip()]
    unknown = sorted(set(wanted) - {s.name for s in specs})
    if unknown:
        raise SystemExit(f"--runs: unknown run(s) {', '.join(unknown)} (choose from {', '.join(s.name for s in specs)})")
    return [s for s in specs if s.name in wanted]


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    args = build_parser(prog).parse_args(argv)
    out = args.out or RESULTS_DIR / ("execution-quick.md" if args.quick else "execution.md")
    began = time.monotonic()
    results = []
    with tempfile.TemporaryDirectory(prefix="chronofleet-exec-") as tmp:
        workdir = args.workdir or Path(tmp)
        for spec in plan_runs(args):
            print(f"run {spec.describe()} ...", flush=True)
            extra = tuple(part for flag, value in (("--replan-delay", args.replan_delay),
                                                   ("--retry-backoff", args.retry_backoff),
                                                   ("--detour-limit", args.detour_limit)) if value is not None
                          for part in (flag, str(value)))
            r = run_one(spec, workdir, args.daemon_log_level, profile=args.daemon_profile, daemon_args=extra)
            print(f"  done {r.done_in_window} tasks in {r.window_steps} steps, executed conflicts "
                  f"{_f(r.executed_conflicts)}, timeline conflicts {_f(r.timeline_conflicts)}, {r.wall_seconds:.0f} s"
                  + (f"; error: {r.error}" if r.error else ""), flush=True)
            results.append(r)
    text = render(results, args, time.monotonic() - began)
    print()
    print(text)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    if args.json is not None:
        args.json.write_text(json.dumps([{**r.__dict__, "spec": {**r.spec.__dict__, "map": str(r.spec.map)}}
                                         for r in results], default=str, indent=1))
    print(f"written to {out}")
    clean = all(r.executed_conflicts == 0 and r.timeline_conflicts == 0 and not r.error for r in results)
    return 0 if clean else 1


if __name__ == "__main__":
    sys.exit(main())
