"""Partitions of a secured fleet across network namespaces: a cut uplink, a router restart and a
partial partition, with 0 executed conflicts and every task done or failed with a reason.

``python -m chronofleet.bench.partitions`` (root, Linux: ``ip netns``) builds four network namespaces
joined by veth pairs, which stand for four hosts::

    coord  10.213.1.1 ---- 10.213.1.2  site  10.213.2.1 ---- 10.213.2.2  robots (group A)
                                             10.213.3.1 ---- 10.213.3.2         (group B)

and runs the fleet ``chronofleet deploy`` makes for them (mutual TLS, the generated access-control
lists): the coordinator in ``coord``, the site router in ``site``, one swarm in ``robots`` whose
robots of group A reach the site router over the first link and those of group B over the
second, and, in ``coord``, a dispatcher that keeps tasks coming and polls the coordinator's
status.  Traffic goes only between these namespaces.  On a schedule:

1. the uplink (coord -- site) is cut for ``--cut`` seconds: every robot is cut off;
2. the site router is killed and started again;
3. group B's link is cut for ``--partition`` seconds, longer than ``--strand-after``, while group
   A keeps driving: B's robots are lost mid-task, held where they may be, and A's are routed
   around them.

Afterwards it audits what the robots did (the swarm's recording, every robot at every step) and
the coordinator's timeline, counts tasks by how they ended, and measures each robot's recovery:
from the moment its link (or router) was back to the first status in which its progress is
newer than at that moment.  ``--quick`` is the short schedule the test suite runs
(tests/test_partitions.py).  Results: bench/results/partitions.md.

The robots of each group run in a swarm process of their own, as robots on their own hosts
would; ``--one-process`` puts both groups in one process (one Zenoh runtime for all their
sessions), to tell a simulator's artefact from what the network does.

An open finding (bench/results/partitions.md, partitions-one-process.md): while group B is cut
off, the robots of group A, whose link is never cut, often send no progress that reaches the
coordinator for about 10 s, and the coordinator strands them too: in 9 of 15 full runs, with
a process per group as with one process, and in 7 of 10 after main's presence changes were
merged, among them 4 of the 6 in bench/results/.  The coordinator
answers its status every 0.2 s throughout, and an observer's session on the coordinator's router
does not receive A's progress either: the reports stop between A's sessions and the coordinator's
router (the site router, or the uplink it shares with B's traffic), starting when B's sessions
are declared lost.  More Zenoh tx threads on the routers (4) or closing a blocked link after 1 s
instead of 5 did not change it.  It matches an open Zenoh bug, eclipse-zenoh/zenoh#2718: a
router stalls all its forwarding for ~10 s when it closes the link of a peer that vanished
without a TCP close, at lease expiry, whatever the lease; 10 s is the SO_LINGER the TCP and TLS
links set (``TCP_LINGER_TIMEOUT``/``TLS_LINGER_TIMEOUT`` in zenoh-link-tcp/-tls, fixed when the
wheel is built: ``zconfigurable!`` reads it with ``option_env!``), and a dead link always has
unsent bytes (keep-alives), so the close waits it out.  Not resolved here; a site that must
not stall its healthy robots might give each group of robots a router of its own (not measured).  There is
never an executed conflict.  Some
runs also left tasks active after the last was put, the coordinator's, open as well
(tests/test_partitions.py expects both to fail until they are fixed).

Found by this lab and mended: in about one quick run in four the coordinator's timeline held
a conflict, a robot along no lane and onto a node another robot held (the run folder keeps
``timeline.json``).  It was the timeline's drawing of a stranded robot: on along its old plan to
the goal it gave up, then back at the end of its release, where it had stopped and settled.
The timeline now shows it stopping there (``shared.fleet.history.planned_index``); 6 quick runs
after the change, 0 timeline conflicts.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from chronofleet.bench import MAPS_DIR, REPO_ROOT, RESULTS_DIR, machine_description, markdown_table, run_command
from chronofleet.coordinator.local_fleet import stop_process

FLEET = "lab"
MAP = MAPS_DIR / "warehouse-small.yaml"
STEP_SECONDS = 0.2
PORT = 7447


def netns_unavailable() -> str | None:
    """Why this machine cannot run the lab (not root, no ``ip``, namespaces refused), or None."""
    if os.geteuid() != 0:
        return "needs root (ip netns)"
    if shutil.which("ip") is None:
        return "needs the ip command (iproute2)"
    probe = f"cfprobe{os.getpid()}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if made.returncode != 0:
        return f"ip netns add refused: {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


# -- the namespaces -------------------------------------------------------------------------

@dataclass(frozen=True)
class Link:
    """A veth pair between two namespaces, with an address on each end (a /24 of its own)."""

    name: str
    left: str
    right: str
    subnet: int

    @property
    def left_address(self) -> str:
        return f"10.213.{self.subnet}.1"

    @property
    def right_address(self) -> str:
        return f"10.213.{self.subnet}.2"


class NetnsLab:
    """Network namespaces joined by veth pairs; deleting a namespace removes its links too."""

    def __init__(self, tag: str, names: list[str], links: list[tuple[str, str, str]]):
        self.tag = tag
        self.namespaces = {name: f"cf{tag}-{name}" for name in names}
        self.links = {name: Link(name, left, right, subnet=i + 1) for i, (name, left, right) in enumerate(links)}
        self.made: list[str] = []

    def _ip(self, *args: str) -> None:
        result = subprocess.run(["ip", *args], capture_output=True, text=True)
        if result.returncode != 0:
            raise RuntimeError(f"ip {' '.join(args)}: {result.stderr.strip()}")

    def _veth(self, link: Link, end: str) -> str:
        return f"cf{self.tag}{link.name}{end}"[:15]

    def __enter__(self) -> NetnsLab:
        try:
            for ns in self.namespaces.values():
                self._ip("netns", "add", ns)
                self.made.append(ns)
                self._ip("-n", ns, "link", "set", "lo", "up")
            for link in self.links.values():
                a, b = self._veth(link, "l"), self._veth(link, "r")
                left, right = self.namespaces[link.left], self.namespaces[link.right]
                self._ip("link", "add", a, "netns", left, "type", "veth", "peer", "name", b, "netns", right)
                self._ip("-n", left, "addr", "add", f"{link.left_address}/24", "dev", a)
                self._ip("-n", right, "addr", "add", f"{link.right_address}/24", "dev", b)
                self._ip("-n", left, "link", "set", a, "up")
                self._ip("-n", right, "link", "set", b, "up")
        except Exception:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc: Any) -> None:
        for ns in reversed(self.made):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        self.made.clear()

    def set_link(self, name: str, up: bool) -> None:
        """Cut or restore a link: its left end down (the peer loses its carrier) or up."""
        link = self.links[name]
        self._ip("-n", self.namespaces[link.left], "link", "set", self._veth(link, "l"), "up" if up else "down")

    def popen(self, namespace: str, argv: list[str], **kwargs: Any) -> subprocess.Popen:
        return subprocess.Popen(["ip", "netns", "exec", self.namespaces[namespace], *argv], cwd=REPO_ROOT, **kwargs)


# -- the schedule ---------------------------------------------------------------------------

@dataclass(frozen=True)
class Schedule:
    robots_a: int
    robots_b: int
    settle_s: float          # driving before the first event
    cut_s: float             # the uplink cut
    partition_s: float       # group B's cut, longer than strand_after_s
    strand_after_s: float
    gap_s: float             # driving between events, and after the last
    open_tasks: int          # unfinished tasks the dispatcher keeps
    one_process: bool = False  # both groups in one swarm process (else one process per group, as hosts)

    @classmethod
    def full(cls) -> Schedule:
        return cls(robots_a=4, robots_b=4, settle_s=8, cut_s=8, partition_s=14, strand_after_s=5, gap_s=12,
                   open_tasks=8)

    @classmethod
    def quick(cls) -> Schedule:
        return cls(robots_a=3, robots_b=3, settle_s=2, cut_s=3, partition_s=4, strand_after_s=2, gap_s=4,
                   open_tasks=6)


@dataclass
class Event:
    name: str
    robots: list[str]
    began: float
    restored: float = 0.0
    recovery_s: dict[str, float | None] = field(default_factory=dict)


# -- the dispatcher inside coord ------------------------------------------------------------

def watch_fleet(args: argparse.Namespace) -> int:
    """In the coordinator's namespace: keep ``--open`` tasks going, poll the status, write JSONL.

    Lines: ``{"ready": t}`` once every robot announced, ``{"t", "robots", "wire"}`` about every
    0.2 s, and at SIGTERM ``{"tasks": {id: [state, reason]}, "timeline_ok": bool,
    "timeline_findings": n}``.  ``wire`` is the newest progress step of each robot that an
    observer's session beside the coordinator received: progress that reached the coordinator's
    router, whether or not the coordinator took it.
    """
    from chronofleet.bench.execution import LifelongFeeder
    from chronofleet.connection import ConnectionSettings
    from chronofleet.coordinator.dispatcher import Dispatcher
    from chronofleet.shared import protocol
    from chronofleet.shared.audit import audit_plan
    from chronofleet.shared.protocol import Keys, Progress

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    keys = Keys(FLEET)
    out = open(args.out, "w", buffering=1)
    wire: dict[str, int] = {}

    def on_progress(sample) -> None:
        try:
            progress = protocol.decode(Progress, sample.payload.to_bytes())
        except protocol.ProtocolError:
            return
        wire[progress.robot] = max(wire.get(progress.robot, -1), progress.step)

    with ConnectionSettings(config_file=args.config).open(connect_timeout_s=30) as session, \
            ConnectionSettings(config_file=args.observer_config).open(connect_timeout_s=30) as observer:
        observer.declare_subscriber(keys.all_robots("progress"), on_progress)
        dispatcher = Dispatcher(session, keys)
        try:
            dispatcher.wait_for_robots(args.robots, timeout=60)
            graph = protocol.graph_from_document(dispatcher.query(keys.map))
            out.write(json.dumps({"ready": time.time()}) + "\n")
            feeder = LifelongFeeder(dispatcher, sorted(graph.nodes), args.open, max_tasks=10_000, seed=7,
                                    prefix="lab-")
            feeder.start()
            while not stop.wait(0.2):
                try:
                    status = dispatcher.query(keys.status, timeout=1.0)
                except (TimeoutError, RuntimeError):
                    continue  # the coordinator is unreachable just now: that is a partition too
                out.write(json.dumps({"t": time.time(), "step": status.get("step"), "robots": {
                    rid: {k: r.get(k) for k in ("alive", "silent", "last_progress_step", "node")}
                    for rid, r in status.get("robots", {}).items()}, "wire": dict(wire)}) + "\n")
            feeder.close()
            dispatcher.wait(30)  # the open tasks end (done, or failed with a reason)
            timeline = dispatcher.query_with_retries(keys.timeline)
            report = audit_plan(graph, timeline)
            Path(args.out).with_name("timeline.json").write_text(json.dumps(timeline))
            out.write(json.dumps({"tasks": {t: [w.final or "unfinished", w.reason] for t, w in dispatcher.watches.items()},
                                  "timeline_ok": report.ok, "timeline_findings": len(report.findings),
                                  "timeline_conflicts": [f.message for f in report.findings][:10]}) + "\n")
        finally:
            dispatcher.close()
    return 0


# -- one run --------------------------------------------------------------------------------

def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "chronofleet.coordinator.cli", *args]


def _edit_connect(config: Path, endpoint: str) -> None:
    """Point a written client config at one endpoint (group A's or B's link to the site router)."""
    lines = config.read_text().splitlines(keepends=True)
    header = [line for line in lines if line.lstrip().startswith("//")]
    doc = json.loads("".join(line for line in lines if not line.lstrip().startswith("//")))
    doc["connect"]["endpoints"] = [endpoint]
    config.write_text("".join(header) + json.dumps(doc, indent=2) + "\n")


def run_lab(schedule: Schedule, workdir: Path) -> dict[str, Any]:
    """Build the lab, run the schedule, tear it down; the measured results."""
    import yaml

    from chronofleet.files.maps import load_map
    from chronofleet.files.plans import read_plan_document
    from chronofleet.shared.audit import audit_plan
    from chronofleet.shared.protocol import numbered_ids

    robots = numbered_ids("r", schedule.robots_a + schedule.robots_b)
    group_a, group_b = robots[:schedule.robots_a], robots[schedule.robots_a:]
    lab = NetnsLab(str(os.getpid() % 100000), ["coord", "site", "robots"],
                   [("u", "coord", "site"), ("a", "site", "robots"), ("b", "site", "robots")])
    uplink, link_a, link_b = lab.links["u"], lab.links["a"], lab.links["b"]
    description = {"fleet": FLEET, "auth": "mtls",
                   "coordinator": {"endpoints": [f"tls/{uplink.left_address}:{PORT}"]},
                   "robots": [], "dispatchers": ["wms"], "observers": ["ops"],
                   "routers": [{"name": "site", "robots": robots,
                                "endpoints": [f"tls/{link_a.left_address}:{PORT}", f"tls/{link_b.left_address}:{PORT}"]}]}
    workdir.mkdir(parents=True, exist_ok=True)
    (workdir / "fleet.yaml").write_text(yaml.safe_dump(description))
    out = workdir / "fleet-out"
    shutil.rmtree(out, ignore_errors=True)
    made = subprocess.run(_cli("deploy", str(workdir / "fleet.yaml"), "--out", str(out)), cwd=REPO_ROOT,
                          capture_output=True, text=True)
    if made.returncode != 0:
        raise RuntimeError(made.stderr.strip())
    for rid in group_a:
        _edit_connect(out / "robots" / rid / "robot.json5", f"tls/{link_a.left_address}:{PORT}")
    for rid in group_b:
        _edit_connect(out / "robots" / rid / "robot.json5", f"tls/{link_b.left_address}:{PORT}")
    record, watch_log = workdir / "run.json", workdir / "watch.jsonl"
    record.unlink(missing_ok=True)
    router_argv = _cli("router", "--config", str(out / "routers/site/router.json5"), "--zenoh-log", "refusals")
    logs = {name: open(workdir / f"{name}.log", "w") for name in ("coordinator", "router", "swarm", "watch")}
    daemon = router = swarm = watcher = None
    events: list[Event] = []
    with lab:
        try:
            daemon = lab.popen("coord", _cli("coordinator", "--map", str(MAP), "--fleet", FLEET,
                                             "--step-seconds", str(STEP_SECONDS), "--progress-timeout", "10",
                                             "--strand-after", str(schedule.strand_after_s),
                                             "--config", str(out / "coordinator/coordinator.json5"),
                                             "--zenoh-log", "refusals"),
                               stdout=logs["coordinator"], stderr=subprocess.STDOUT)
            router = lab.popen("site", router_argv, stdout=logs["router"], stderr=subprocess.STDOUT)
            swarm = lab.popen("robots", _cli("swarm", "--count", str(len(robots)), "--map", str(MAP),
                                             "--processes", "1" if schedule.one_process else "2",
                                             "--fleet", FLEET,
                                             "--config", str(out / "robots/{robot}/robot.json5"),
                                             "--announce-timeout", "60", "--record", str(record)),
                              stdout=logs["swarm"], stderr=subprocess.STDOUT)
            watcher = lab.popen("coord", [sys.executable, "-m", "chronofleet.bench.partitions", "watch",
                                          "--config", str(out / "dispatchers/wms/dispatcher.json5"),
                                          "--observer-config", str(out / "observers/ops/observer.json5"),
                                          "--robots", str(len(robots)), "--open", str(schedule.open_tasks),
                                          "--out", str(watch_log)], stdout=logs["watch"], stderr=subprocess.STDOUT)
            deadline = time.monotonic() + 90
            while not (watch_log.exists() and '"ready"' in watch_log.read_text()):
                if time.monotonic() > deadline or watcher.poll() is not None:
                    raise RuntimeError(f"the fleet did not come up; see {workdir}/*.log")
                time.sleep(0.2)
            time.sleep(schedule.settle_s)

            cut = Event("uplink cut (every robot)", robots, time.time())
            lab.set_link("u", up=False)
            time.sleep(schedule.cut_s)
            lab.set_link("u", up=True)
            cut.restored = time.time()
            events.append(cut)
            time.sleep(schedule.gap_s)

            restart = Event("site router restart (every robot)", robots, time.time())
            stop_process(router, timeout=20.0)
            router = lab.popen("site", router_argv, stdout=logs["router"], stderr=subprocess.STDOUT)
            restart.restored = time.time()
            events.append(restart)
            time.sleep(schedule.gap_s)

            partition = Event(f"partial partition (group B, {len(group_b)} of {len(robots)} robots)", group_b,
                              time.time())
            lab.set_link("b", up=False)
            time.sleep(schedule.partition_s)
            lab.set_link("b", up=True)
            partition.restored = time.time()
            events.append(partition)
            time.sleep(schedule.gap_s)
        finally:
            stop_process(watcher, timeout=60)
            stop_process(swarm, timeout=20.0)
            stop_process(router, timeout=20.0)
            stop_process(daemon, timeout=20.0)
            for log in logs.values():
                log.close()
    lines = [json.loads(line) for line in watch_log.read_text().splitlines() if line.strip()]
    snapshots = [line for line in lines if "robots" in line]
    final = next((line for line in lines if "tasks" in line), None)
    if final is None:
        raise RuntimeError(f"the dispatcher wrote no final report; see {workdir}/watch.log")
    for event in events:
        event.recovery_s = {rid: _recovery(snapshots, rid, event.restored) for rid in event.robots}
    graph = load_map(MAP)
    executed = audit_plan(graph, read_plan_document(record)) if record.exists() else None
    ends: dict[str, int] = {}
    reasons: dict[str, int] = {}
    for state, reason in final["tasks"].values():
        ends[state] = ends.get(state, 0) + 1
        if state != "done":
            reasons[reason or "(no reason)"] = reasons.get(reason or "(no reason)", 0) + 1
    return {"schedule": schedule, "robots": robots, "group_b": group_b, "events": events, "tasks": ends,
            "reasons": reasons, "timeline_ok": final["timeline_ok"], "timeline_findings": final["timeline_findings"],
            "executed_ok": executed.ok if executed else None,
            "executed_findings": len(executed.findings) if executed else None,
            "executed_conflicts": [f.message for f in executed.findings][:10] if executed else [],
            "timeline_conflicts": final.get("timeline_conflicts", []),
            "lost_seen": _logged_while(workdir / "coordinator.log", "robot-lost", group_b, events[-1]),
            "group_a_moves": _moves_while(snapshots, group_a, events[-1]),
            "group_a_stall_s": _longest_stall(snapshots, group_a, events[-1]),
            "group_a_wire_stall_s": _longest_stall(snapshots, group_a, events[-1], wire=True),
            "group_a_stranded": _logged_while(workdir / "coordinator.log", "robot-stranded", group_a, events[-1]),
            "coordinator_events": _coordinator_events(workdir / "coordinator.log")}


def _moves_while(snapshots: list[dict], robots: list[str], event: Event) -> int:
    """Node changes of ``robots`` in the status polls during ``event``: that they kept driving."""
    during = [s for s in snapshots if event.began < s["t"] < event.restored]
    moves = 0
    for rid in robots:
        nodes = [s["robots"].get(rid, {}).get("node") for s in during]
        moves += sum(1 for a, b in zip(nodes, nodes[1:]) if a != b and b is not None)
    return moves


def _coordinator_events(log: Path) -> dict[str, int]:
    """How often the coordinator logged that robots were lost, stranded, back (its JSON lines)."""
    counts: dict[str, int] = {}
    for line in log.read_text().splitlines():
        if line.startswith("{"):
            event = json.loads(line).get("event", "")
            if event.startswith("robot-") or event == "implausible-progress":
                counts[event] = counts.get(event, 0) + 1
    return counts


def _recovery(snapshots: list[dict], robot: str, restored: float) -> float | None:
    """Seconds from ``restored`` to the first status in which ``robot`` is alive and reports newer
    progress than it had at ``restored``; None if it never did."""
    before = [s for s in snapshots if s["t"] <= restored]
    last = before[-1]["robots"].get(robot, {}).get("last_progress_step") if before else None
    for s in snapshots:
        if s["t"] <= restored:
            continue
        r = s["robots"].get(robot)
        if r and r.get("alive") and r.get("last_progress_step") is not None and \
                (last is None or r["last_progress_step"] > last):
            return s["t"] - restored
    return None


def _logged_while(log: Path, name: str, robots: list[str], event: Event) -> int:
    """How many of ``robots`` the coordinator logged event ``name`` for (``robot-lost``,
    ``robot-stranded``) during ``event``."""
    found = set()
    for line in log.read_text().splitlines():
        if line.startswith("{"):
            entry = json.loads(line)
            if entry.get("event") == name and event.began <= entry.get("ts", 0) <= event.restored:
                found.add(entry.get("robot"))
    return len(found & set(robots))


def _longest_stall(snapshots: list[dict], robots: list[str], event: Event, wire: bool = False) -> float:
    """The longest time during ``event`` that one of ``robots`` reported no newer progress: at the
    coordinator (its status), or with ``wire`` on the coordinator's router (the observer)."""
    during = [s for s in snapshots if event.began <= s["t"] <= event.restored]
    longest = 0.0
    for rid in robots:
        since, last = event.began, None
        for s in during:
            step = s.get("wire", {}).get(rid) if wire else s["robots"].get(rid, {}).get("last_progress_step")
            longest = max(longest, s["t"] - since)  # no newer progress from ``since`` until this poll
            if step != last:
                since, last = s["t"], step
    return longest


# -- the report -----------------------------------------------------------------------------

def render(results: list[dict[str, Any]], args: argparse.Namespace, elapsed: float) -> str:
    s: Schedule = results[0]["schedule"]
    recovery_rows, partition_rows, safety_rows = [], [], []
    for run_no, result in enumerate(results, 1):
        for event in result["events"]:
            values = [v for v in event.recovery_s.values() if v is not None]
            missing = [rid for rid, v in event.recovery_s.items() if v is None]
            recovery_rows.append((run_no, event.name, f"{event.restored - event.began:.1f} s", len(event.robots),
                                  f"{min(values):.1f} / {statistics.median(values):.1f} / {max(values):.1f} s"
                                  if values else "-", ", ".join(missing) or "none"))
        partition_rows.append((run_no, f"{result['lost_seen']} of {len(result['group_b'])}", result["group_a_moves"],
                               f"{result['group_a_stall_s']:.1f} s", f"{result['group_a_wire_stall_s']:.1f} s",
                               f"{result['group_a_stranded']} of {s.robots_a}"))
        tasks = ", ".join(f"{n} {state}" for state, n in sorted(result["tasks"].items()))
        reasons = "; ".join(f"{n}x {reason}" for reason, n in sorted(result["reasons"].items())) or "none"
        safety_rows.append((run_no, "-" if result["executed_findings"] is None else result["executed_findings"],
                            result["timeline_findings"], tasks, reasons,
                            ", ".join(f"{e} {n}" for e, n in sorted(result["coordinator_events"].items())) or "none"))
    findings = [f"run {i}: " + "; ".join(r["executed_conflicts"]) for i, r in enumerate(results, 1)
                if r["executed_conflicts"]]
    timeline_findings = [f"run {i}: " + "; ".join(r["timeline_conflicts"]) for i, r in enumerate(results, 1)
                         if r["timeline_conflicts"]]
    machine = machine_description()
    return "\n".join([
        "# Partitions of a secured fleet across network namespaces",
        "",
        f"`python -m chronofleet.bench.partitions{' --quick' if args.quick else ''}{' --one-process' if args.one_process else ''}"
        f"{f' --repeat {args.repeat}' if args.repeat > 1 else ''}` "
        f"(bench/partitions.py): coordinator, site router and robots in separate network namespaces joined by veth "
        f"pairs, mutual TLS and the access-control lists of `chronofleet deploy`; {s.robots_a + s.robots_b} simulated "
        f"robots behind the site router ({s.robots_a} over link A, {s.robots_b} over link B, "
        f"{'all in one swarm process' if s.one_process else 'each group in a swarm process of its own'}, one session "
        f"per robot), steps of {STEP_SECONDS} s, `--strand-after {s.strand_after_s:g}`, "
        f"{s.open_tasks} tasks kept open. {len(results)} run(s), {elapsed:.0f} s in all.",
        "",
        "## Recovery",
        "",
        "From the moment the link (or the router) was back to the first coordinator status in which the "
        "robot is alive and reports newer progress (the status is polled every 0.2 s, so each figure is up "
        "to 0.2 s late). A restarted router's own start (a Python process opening its session, about a "
        "second) counts in its robots' recovery.",
        "",
        markdown_table(["run", "event", "lasted", "robots", "recovery min / median / max", "never recovered"],
                       recovery_rows),
        "",
        "## The partial partition",
        "",
        "Group B cut off for longer than `--strand-after`: how many of B the coordinator logged as lost, "
        "and what group A (not cut off) did meanwhile: its node changes in the status polls, the longest "
        "one of its robots went without newer progress at the coordinator (its status) and on the "
        "coordinator's router (an observer's subscription beside it), and how many of them the "
        "coordinator stranded (held as if lost).",
        "",
        markdown_table(["run", "B logged lost", "A node changes", "A longest without progress (coordinator)",
                        "(on the router)", "A stranded"], partition_rows),
        "",
        "## Safety and tasks",
        "",
        "Executed conflicts: the audit of every robot's recorded position at every step (the swarm's "
        "recording); timeline conflicts: the audit of the coordinator's reservations.",
        "",
        markdown_table(["run", "executed conflicts", "timeline conflicts", "tasks", "not done, by reason",
                        "the coordinator's robot events"], safety_rows),
        *(["", "Executed findings: " + " | ".join(findings)] if findings else []),
        *(["", "Timeline findings (the timeline is in the run folder, timeline.json): " + " | ".join(timeline_findings)]
          if timeline_findings else []),
        "",
        "## Machine",
        "",
        markdown_table(["", ""], machine.items()),
        "",
    ])


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quick", action="store_true", help="the short schedule (3 s cut, 5 s partition, 6 robots)")
    parser.add_argument("--repeat", type=int, default=1, help="run the schedule this many times (default 1)")
    parser.add_argument("--one-process", action="store_true",
                        help="both groups' robots in one swarm process (default: a process per group, as on hosts)")
    parser.add_argument("--workdir", default="/tmp/chronofleet-partitions", help="run folder (logs, configs, recording)")
    parser.add_argument("--out", help=f"write the report here (default: {RESULTS_DIR / 'partitions.md'}; "
                                      "--quick: print only)")


def run(args: argparse.Namespace) -> int:
    why = netns_unavailable()
    if why:
        print(f"bench partitions: cannot run here: {why}", file=sys.stderr)
        return 2
    began = time.monotonic()
    schedule = dataclasses.replace(Schedule.quick() if args.quick else Schedule.full(), one_process=args.one_process)
    results = [run_lab(schedule, Path(args.workdir) / f"run-{i + 1}") for i in range(max(1, args.repeat))]
    text = render(results, args, time.monotonic() - began)
    out = args.out or (None if args.quick else str(RESULTS_DIR / "partitions.md"))
    if out:
        Path(out).write_text(text)
        print(f"report written to {out}")
    print(text)
    # what the robots did is the judge; the timeline is what is planned, and while a robot that
    # said where it stands holds a node a late robot is still planned through (a claim, until
    # that robot is routed off), the two plans meet there on paper and the release gate keeps
    # them apart: the timeline's count is reported, not judged
    return 0 if all(r["executed_findings"] == 0 for r in results) else 1


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["watch"]:  # the dispatcher the lab runs inside the coordinator's namespace
        parser = argparse.ArgumentParser(prog="chronofleet.bench.partitions watch")
        parser.add_argument("--config", required=True)
        parser.add_argument("--observer-config", required=True)
        parser.add_argument("--robots", type=int, required=True)
        parser.add_argument("--open", type=int, required=True)
        parser.add_argument("--out", required=True)
        return watch_fleet(parser.parse_args(argv[1:]))
    return run_command(argv, prog or "python -m chronofleet.bench.partitions", __doc__, add_arguments, run)


if __name__ == "__main__":
    sys.exit(main())
