"""The robot side: plan following without the network, then real daemons and swarms on 127.0.0.1.

The end-to-end tests run the coordinator daemon and ``chronofleet swarm`` as subprocesses on
free ports, drive them with a Zenoh client session from the test, and check what the robots
really did with the independent audit.  Every wait is bounded and every process is killed in a
``finally``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import random
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import msgpack
import pytest
import zenoh

from chronofleet.coordinator.local_fleet import FleetProcess, LocalFleet, stop_process
from chronofleet.files.maps import load_map
from chronofleet.robot_client import (AnnounceRefused, DriverError, ExecutedTrack, Faults, PlanFollower, RobotClient,
                          SimulatedDriver, fetch_map)
from chronofleet.robot_client.swarm import choose_starts
from chronofleet.shared.audit import audit_plan, format_report
from chronofleet.shared.graph import Graph, grid_from_passable
from chronofleet.shared.protocol import Keys, RobotPlan

REPO = Path(__file__).resolve().parent.parent
SMALL = REPO / "maps" / "warehouse-small.yaml"
STEP = 0.1


# -- plan following, no network -------------------------------------------------------------

def corridor(n: int = 6) -> Graph:
    return grid_from_passable([[True] * n], name="corridor")


def plan(path: list[str], start: int = 10, order: str = "t1", update: int = 1) -> RobotPlan:
    return RobotPlan.from_path("r", order, update, start, path, epoch=0.0, step_seconds=STEP)


def run(follower: PlanFollower, steps: range) -> list:
    return [follower.step(s) for s in steps]


def test_a_punctual_robot_is_where_the_plan_says_at_every_step():
    path = ["0,0", "0,0", "1,0", "1,0", "2,0", "3,0"]
    follower = PlanFollower("r", SimulatedDriver(corridor(), "0,0"))
    follower.offer(plan(path, start=10))
    reports = run(follower, range(10, 20))
    assert follower.track.path(10, 19) == path + ["3,0"] * 4
    assert [r.state for r in reports[:6]] == ["waiting", "driving", "waiting", "driving", "driving", "arrived"]
    assert all(r.order_id == "t1" for r in reports)
    assert reports[-1].heading == 0.0
    assert follower.counters.arrivals == 1 and follower.counters.max_lag == 0


def test_a_late_plan_skips_only_the_leading_waits_and_then_reports_its_lag():
    path = ["0,0", "0,0", "0,0", "1,0", "2,0"]
    on_time = PlanFollower("r", SimulatedDriver(corridor(), "0,0"))
    on_time.offer(plan(path, start=10))
    run(on_time, range(12, 16))  # two steps late: still on time (it was standing there anyway)
    assert on_time.track.path(12, 15) == ["0,0", "1,0", "2,0", "2,0"]
    assert on_time.counters.late_starts == 0
    late = PlanFollower("r", SimulatedDriver(corridor(), "0,0"))
    late.offer(plan(path, start=10))
    run(late, range(14, 18))  # four steps late: it cannot jump, so it drives two steps behind
    assert late.track.path(14, 17) == ["0,0", "1,0", "2,0", "2,0"]
    assert late.counters.late_starts == 1 and late.counters.max_lag == 2
    assert late.counters.arrival_delay_steps == 2


def test_delay_shifts_everything_after_a_stall_and_slow_moves_every_other_step():
    path = ["0,0", "1,0", "2,0", "3,0", "4,0"]
    stalled = PlanFollower("r", SimulatedDriver(corridor(), "0,0", faults=Faults(delay_prob=0.4), seed=3))
    stalled.offer(plan(path, start=0))
    run(stalled, range(0, 30))
    executed = stalled.track.path(0, 29)
    stalls = stalled.driver.counters.stalls
    assert stalls > 0
    assert executed.index("4,0") == 4 + stalls  # every stall pushed the arrival one step later
    assert [p for i, p in enumerate(executed) if i == 0 or p != executed[i - 1]] == path  # same route
    slow = PlanFollower("r", SimulatedDriver(corridor(), "0,0", faults=Faults(slow=True)))
    slow.offer(plan(path, start=0))
    run(slow, range(0, 12))
    assert slow.track.path(0, 8) == ["0,0", "0,0", "1,0", "1,0", "2,0", "2,0", "3,0", "3,0", "4,0"]


def test_lorr_delays_hold_a_robot_for_whole_stalls_of_the_models_lengths():
    from chronofleet.files.maps import load_lorr_delays

    lorr = load_lorr_delays(REPO / "maps" / "lorr" / "warehouse_large_5000.json")
    assert (lorr.p_delay, lorr.min_delay, lorr.max_delay) == (0.001, 1, 10)
    three = dataclasses.replace(lorr, p_delay=0.3, min_delay=3, max_delay=3)  # stalls of exactly 3 moves
    path = ["0,0", "1,0", "2,0", "3,0", "4,0", "5,0"]
    stalled = PlanFollower("r", SimulatedDriver(corridor(), "0,0", faults=Faults(delay_model=three), seed=5))
    stalled.offer(plan(path, start=0))
    run(stalled, range(0, 60))
    executed = stalled.track.path(0, 59)
    stalls = stalled.driver.counters.stalls
    assert stalls > 0 and stalls % 3 == 0
    assert executed.index("5,0") == 5 + stalls
    runs = [len(r) for r in "".join("s" if a == b else "m" for a, b in zip(executed, executed[1:])
                                    ).split("m") if r][:-1]  # the last run is the parked robot
    assert runs and all(n % 3 == 0 for n in runs)
    lengths = {SimulatedDriver(corridor(), "0,0", seed=i)._stall_length(lorr) for i in range(300)}
    assert lengths <= set(range(1, 11)) and len(lengths) > 5


def test_a_plan_that_does_not_start_at_the_robot_is_refused_and_the_robot_stays():
    follower = PlanFollower("r", SimulatedDriver(corridor(), "0,0"))
    follower.offer(plan(["3,0", "4,0"], start=0))
    reports = run(follower, range(0, 3))
    assert reports[-1].state == "error" and "starts at 3,0" in follower.error
    assert follower.track.path(0, 2) == ["0,0"] * 3
    follower.offer(plan(["0,0", "1,0"], start=3, order="t2"))  # a drivable plan clears the error
    reports = run(follower, range(3, 6))
    assert reports[-1].state == "arrived" and follower.track.path(3, 5) == ["0,0", "1,0", "1,0"]


def test_a_plan_made_before_the_robots_announce_is_dropped():
    """A restarted robot's old order is sent again the moment its token appears, before its
    announce is answered; driven, it would take the robot where the coordinator no longer has
    it reserved (the crash soak caught one doing so)."""
    follower = PlanFollower("r", SimulatedDriver(corridor(), "0,0"))
    follower.announced(12)
    follower.offer(plan(["0,0", "1,0", "2,0"], start=10, order="old"))
    reports = run(follower, range(12, 15))
    assert all(r.order_id is None for r in reports) and follower.track.path(12, 14) == ["0,0"] * 3
    assert follower.counters.plans_stale == 1
    follower.offer(plan(["0,0", "1,0"], start=15, order="new"))
    assert run(follower, range(15, 17))[-1].order_id == "new"


def test_a_plan_following_on_from_the_current_one_starts_on_arrival():
    follower = PlanFollower("r", SimulatedDriver(corridor(), "0,0"))
    follower.offer(plan(["0,0", "1,0", "2,0"], start=0, order="a"))
    follower.step(0)
    follower.offer(plan(["2,0", "3,0"], start=1, order="b"))
    run(follower, range(1, 6))
    assert follower.track.path(0, 5) == ["0,0", "1,0", "2,0", "3,0", "3,0", "3,0"]
    assert follower.plan.order_id == "b" and follower.counters.plans_refused == 0


def test_long_lanes_are_driven_entry_by_entry_and_jumps_are_refused():
    graph = Graph(name="lanes")
    for node, x in (("a", 0.0), ("b", 2.5), ("c", 3.5)):
        graph.add_node(node, x, 0.0)
    graph.add_edge("a", "b", 2.5)  # three steps
    graph.add_edge("b", "c", 1.0)
    follower = PlanFollower("r", SimulatedDriver(graph, "a"))
    follower.offer(RobotPlan.from_path("r", "t", 1, 0, ["a", "a->b", "a->b", "b", "c"], 0.0, STEP))
    reports = run(follower, range(0, 5))
    assert follower.track.path(0, 4) == ["a", "a->b", "a->b", "b", "c"]
    assert [r.node for r in reports] == ["a", "a", "a", "b", "c"]
    with pytest.raises(DriverError):
        SimulatedDriver(graph, "a").move_to("c")


def test_the_track_is_run_length_encoded_and_expands_to_every_step():
    track = ExecutedTrack()
    for step, position in [(5, "a"), (6, "a"), (7, "b"), (8, "b"), (9, "b")]:
        track.add(step, position)
    assert track.runs == [(5, "a"), (7, "b")]
    assert track.path() == ["a", "a", "b", "b", "b"]
    assert track.path(3, 10) == ["a", "a", "a", "a", "b", "b", "b", "b"]


# -- real processes -------------------------------------------------------------------------

def wait_until(predicate: Callable[[], Any], timeout: float, what: str, interval: float = 0.1) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def query(session: zenoh.Session, key: str, timeout: float = 2.0) -> dict | None:
    for reply in session.get(key, timeout=timeout):
        if reply.ok is not None:
            return msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
    return None


@contextlib.contextmanager
def coordinator(tmp_path: Path, fleet: str) -> Iterator[tuple[LocalFleet, zenoh.Session]]:
    """A daemon on a free port and a client session to it, both closed at the end."""
    with LocalFleet(SMALL, tmp_path, fleet=fleet, step_seconds=STEP) as local:
        # four steps (0.4 s) between planning and a robot's first move, not the default two: a loaded
        # test machine must not make plans arrive late, which the no-fault audit would rightly flag
        local.start_coordinator("--lead-steps", "4", log=f"coordinator-{fleet}.log")
        with local.session(timeout=20) as session:
            yield local, session


def swarm(local: LocalFleet, count: int, *args: str) -> FleetProcess:
    return local.start_swarm(count, "--announce-timeout", "10", *args, log="swarm.log")


def robots_of(session: zenoh.Session, fleet: str) -> dict[str, dict]:
    doc = query(session, Keys(fleet).status)
    return doc["robots"] if doc else {}


class StatusLog:
    """Every task status the coordinator publishes, gathered by a callback that never blocks."""

    def __init__(self, session: zenoh.Session, keys: Keys):
        self.latest: dict[str, dict] = {}
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(keys.all_task_status, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        doc = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
        with self._lock:
            self.latest[doc["task_id"]] = doc

    def states(self) -> dict[str, str]:
        with self._lock:
            return {t: d["state"] for t, d in self.latest.items()}

    def close(self) -> None:
        self._sub.undeclare()


@pytest.mark.slow
def test_swarm_robots_carry_out_their_tasks_and_what_they_did_passes_the_audit(tmp_path):
    fleet, count = "e2e", 8
    keys = Keys(fleet)
    graph = load_map(SMALL)
    record, report = tmp_path / "executed.json", tmp_path / "report.json"
    with coordinator(tmp_path, fleet) as (local, session):
        statuses = StatusLog(session, keys)
        proc = swarm(local, count, "--processes", "2",
                     "--seed", "4", "--duration", "60", "--record", str(record), "--report", str(report))
        try:
            robots = wait_until(lambda: len(robots_of(session, fleet)) == count and robots_of(session, fleet),
                                30, "every robot to announce")
            held = {r["node"] for r in robots.values()}
            goals = random.Random(1).sample(sorted(set(graph.nodes) - held), count)
            tasks = {f"t{i}": goal for i, goal in enumerate(goals)}
            for task_id, goal in tasks.items():
                session.put(keys.tasks, json.dumps({"id": task_id, "goal": goal}))
            wait_until(lambda: statuses.states() == {t: "done" for t in tasks}
                       or any(s in ("rejected", "failed") for s in statuses.states().values()),
                       40, "every task to be done")
            assert statuses.states() == {t: "done" for t in tasks}, statuses.latest
            alive = robots_of(session, fleet)
            assert all(r["alive"] and r["last_progress_step"] > 0 for r in alive.values())
        finally:
            code = stop_process(proc, timeout=30)
            statuses.close()
    output = (tmp_path / "swarm.log").read_text()
    assert code == 0, output
    doc = json.loads(record.read_text())
    audit = audit_plan(graph, doc)
    assert audit.ok, format_report(audit)
    paths = {r["id"]: r["path"] for r in doc["robots"]}
    for task_id, goal in tasks.items():
        assert goal in paths[statuses.latest[task_id]["robot"]], task_id
    numbers = json.loads(report.read_text())
    assert numbers["announced"] == count
    assert numbers["counters"]["arrivals"] >= count
    assert numbers["counters"]["late_starts"] == 0 and numbers["counters"]["max_lag"] == 0, numbers
    assert numbers["resources"]["cpu_total_s"] > 0 and numbers["resources"]["peak_rss_per_robot_mib"] > 0
    assert "resources:" in output


@pytest.mark.slow
def test_an_announce_on_a_held_node_gets_the_coordinators_refusal_as_a_clear_error(tmp_path):
    fleet = "refuse"
    keys = Keys(fleet)
    with coordinator(tmp_path, fleet) as (local, session):
        graph = fetch_map(session, keys)
        node = choose_starts(graph, 1, "random", seed=7)[0]  # the node `swarm --seed 7` picks
        first = RobotClient(session, keys, "a", SimulatedDriver(graph, node))
        try:
            accepted = first.start(timeout=5)
            assert accepted.ok and accepted.step_seconds == STEP
            second = RobotClient(session, keys, "b", SimulatedDriver(graph, node))
            with pytest.raises(AnnounceRefused) as refused:
                second.start(timeout=5)
            assert f"robot a reports that it stands on {node}" in str(refused.value)
            assert str(refused.value).startswith(f"robot b: announce at node {node} refused by the coordinator")
            # the same through the command line: exit code 2 and the reason, at once
            result = subprocess.run([sys.executable, "-m", "chronofleet.coordinator.cli", "swarm", "--map", str(SMALL),
                                     "--connect", local.endpoint, "--fleet", fleet, "--count", "1", "--seed", "7",
                                     "--id-prefix", "b", "--duration", "5"],
                                    cwd=REPO, capture_output=True, text=True, timeout=60)
            assert result.returncode == 2, result.stdout + result.stderr
            assert f"chronofleet swarm: error: robot b0: announce at node {node} refused by the coordinator: " \
                   f"robot a reports that it stands on {node}" in result.stderr
            # the embedded robot kept reporting progress all along (its own ticker thread)
            wait_until(lambda: robots_of(session, fleet).get("a", {}).get("last_progress_step", -1) > accepted.step + 5,
                       5, "progress from the embedded robot")
        finally:
            first.close()


@pytest.mark.slow
def test_a_hung_robot_keeps_its_token_and_a_killed_process_loses_its_robots(tmp_path):
    fleet = "faults"
    with coordinator(tmp_path, fleet) as (local, session):
        proc = swarm(local, 4, "--processes", "2", "--seed", "2",
                     "--duration", "4", "--hang", "r3", "--hang-after", "0.5", "--kill-after", "1.0",
                     "--kill", "r0")
        try:
            wait_until(lambda: len(robots_of(session, fleet)) == 4, 30, "every robot to announce")
            robots = wait_until(lambda: (lambda r: r if not r["r0"]["alive"] and not r["r1"]["alive"] else None)(
                robots_of(session, fleet)), 10, "the killed process's robots to be lost")
            first = robots["r3"]["last_progress_step"]
            time.sleep(1.0)
            later = robots_of(session, fleet)
            assert later["r3"]["alive"] and later["r3"]["last_progress_step"] == first  # hung: silent, not gone
            assert later["r2"]["alive"] and later["r2"]["last_progress_step"] > first + 5
            assert proc.wait(timeout=40) == 0
        finally:
            stop_process(proc)
    assert "process 0 (robots r0 .. r1) died on purpose" in (tmp_path / "swarm.log").read_text()


def test_an_announce_the_coordinator_did_not_answer_in_time_is_sent_again_not_given_up(monkeypatch):
    """Zenoh answers a query nobody replied to in time with an error reply ``Timeout``: a
    coordinator busy for a moment, not a refusal.  The robot asks again until its own deadline
    (with 3,000 robots, 1,343 announces once ended on that reply; issue 12)."""
    from chronofleet.connection import session_config
    from chronofleet.coordinator.local_fleet import free_port
    from chronofleet.robot_client import client as robot_client
    from chronofleet.shared import protocol
    from chronofleet.shared.protocol import AnnounceReply

    monkeypatch.setattr(robot_client, "ANNOUNCE_TRY_S", 1.0)  # the querier's time-out: 1 s, not 24
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys("late")
    held: list[zenoh.Query] = []

    def coordinator(query: zenoh.Query) -> None:
        if not held:  # the first announce is left unanswered (its query times out at the robot)
            held.append(query)
            return
        with query:
            query.reply(str(query.key_expr), protocol.encode(AnnounceReply(robot="a", ok=True, epoch=time.time(),
                                                                           step_seconds=STEP, step=3)))

    with zenoh.open(session_config(mode="router", listen=[endpoint])) as router:
        answering = router.declare_queryable(keys.robot("a", "announce"), coordinator)
        try:
            with zenoh.open(session_config(mode="client", connect=[endpoint])) as session:
                client = RobotClient(session, keys, "a", SimulatedDriver(corridor(), "0,0"))
                try:
                    assert client.start(timeout=6.0).step == 3  # AnnounceError here if it gave up
                    assert client.counters.announces == 2 and len(held) == 1
                finally:
                    client.close()
        finally:
            for query in held:
                query.drop()
            answering.undeclare()


def test_a_robot_waits_for_its_announce_answer_and_does_not_ask_again_while_it_may_come():
    """A coordinator that takes announces one after another answers the later ones seconds after
    they came.  A robot that gave up on its query after a short try (3 s) lost the answer the
    coordinator had already sent, asked again behind the others and was taken in twice: 5,000
    robots were all in by the coordinator's count after 64 s but had their answers only after
    85 s, and on a loaded machine the re-asks outgrew the answers (issue 12).  So a robot's
    query waits for as long as its querier lets it: answered 3.5 s after it came, the robot is
    in with one announce."""
    from chronofleet.connection import session_config
    from chronofleet.coordinator.local_fleet import free_port
    from chronofleet.shared import protocol
    from chronofleet.shared.protocol import AnnounceReply

    endpoint, keys = f"tcp/127.0.0.1:{free_port()}", Keys("slow")
    queries: list[tuple[float, zenoh.Query]] = []
    lock, stop = threading.Lock(), threading.Event()

    def answer_late() -> None:  # every announce is answered 3.5 s after it came
        while not stop.is_set():
            with lock:
                due = [q for q in queries if time.monotonic() - q[0] >= 3.5]
                for q in due:
                    queries.remove(q)
            for _, query in due:
                with query:
                    query.reply(str(query.key_expr), protocol.encode(AnnounceReply(
                        robot="a", ok=True, epoch=time.time(), step_seconds=STEP, step=3)))
            time.sleep(0.01)

    def coordinator(query: zenoh.Query) -> None:
        with lock:
            queries.append((time.monotonic(), query))

    with zenoh.open(session_config(mode="router", listen=[endpoint])) as router:
        answering = router.declare_queryable(keys.robot("a", "announce"), coordinator)
        answerer = threading.Thread(target=answer_late)
        answerer.start()
        try:
            with zenoh.open(session_config(mode="client", connect=[endpoint])) as session:
                client = RobotClient(session, keys, "a", SimulatedDriver(corridor(), "0,0"))
                try:
                    began = time.monotonic()
                    assert client.start(timeout=10.0).step == 3
                    assert client.counters.announces == 1  # it waited for the answer, it did not ask again
                    assert time.monotonic() - began < 5.0  # in with the first answer, not a later one
                finally:
                    client.close()
        finally:
            stop.set()
            answerer.join(timeout=5)
            for _, query in queries:
                query.drop()
            answering.undeclare()


def test_announces_go_a_window_at_a_time_and_each_robot_joins_as_soon_as_it_is_answered():
    """A coordinator takes announces one after another: sent all at once, 5,000 robots' queries
    waited behind each other past their time-out and were sent again behind those still queued,
    and a swarm process held every robot back until its last one was in (issue 12).  So at most
    ``window`` queries are in flight, the next goes as one is answered, and a robot joins (its
    ticker drives it) the moment its own answer comes."""
    from chronofleet.connection import session_config
    from chronofleet.coordinator.local_fleet import free_port
    from chronofleet.robot_client.client import StepTicker, announce_all
    from chronofleet.shared import protocol
    from chronofleet.shared.protocol import AnnounceReply

    endpoint, keys, window, count = f"tcp/127.0.0.1:{free_port()}", Keys("window"), 3, 10
    held: list[zenoh.Query] = []
    lock = threading.Lock()
    most_held = 0

    def coordinator(query: zenoh.Query) -> None:  # holds every announce until the test answers it
        nonlocal most_held
        with lock:
            held.append(query)
            most_held = max(most_held, len(held))

    with zenoh.open(session_config(mode="router", listen=[endpoint])) as router:
        answering = router.declare_queryable(keys.all_robots("announce"), coordinator)
        try:
            with zenoh.open(session_config(mode="client", connect=[endpoint])) as session:
                ticker = StepTicker(session, keys)
                clients = [RobotClient(session, keys, f"w{i}", SimulatedDriver(corridor(count), f"{i},0"), ticker=ticker)
                           for i in range(count)]
                outcome: dict[str, Any] = {}
                announcing = threading.Thread(target=lambda: outcome.update(
                    announce_all(clients, timeout=30.0, window=window)))
                announcing.start()
                try:
                    for _ in range(count):
                        query = wait_until(lambda: held and held[0], 10.0, what="an announce to answer")
                        with lock:
                            held.pop(0)
                        robot = keys.robot_of(str(query.key_expr))
                        with query:
                            query.reply(str(query.key_expr), protocol.encode(AnnounceReply(
                                robot=robot, ok=True, epoch=time.time(), step_seconds=STEP, step=3)))
                        joined = next(c for c in clients if c.robot_id == robot)
                        wait_until(lambda: joined.accepted is not None, 10.0, what=f"{robot} to join")
                        # the others are still waiting: it joined on its own answer
                        assert sum(c.accepted is not None for c in clients) <= count - len(held)
                finally:
                    announcing.join(timeout=30)
                assert outcome == {c.robot_id: None for c in clients}
                assert most_held <= window
                assert all(c.counters.announces == 1 for c in clients)
                for c in clients:
                    c.close()
                ticker.close()
        finally:
            with lock:
                for query in held:
                    query.drop()
            answering.undeclare()


def test_a_release_that_comes_after_half_a_step_still_lets_the_robot_drive_on_that_step():
    """A robot held back at a step's start looks for releases again at 0.5 and at 0.85 of the
    step (``LOOKS_AGAIN_AT``): a release that comes back later than half a step (the round trip
    through the coordinator at 0.1 s steps with 200 robots) still lets it make its move at the
    next step, and the step is not counted as held.  Steps of 1 s here, the release put at 0.7
    of a step, so the margins stay wide on a loaded machine."""
    from chronofleet.connection import session_config
    from chronofleet.coordinator.local_fleet import free_port
    from chronofleet.robot_client.client import LOOKS_AGAIN_AT
    from chronofleet.shared import protocol
    from chronofleet.shared.protocol import AnnounceReply, Release

    assert LOOKS_AGAIN_AT[0] < 0.7 < LOOKS_AGAIN_AT[-1]
    endpoint, keys, step_s = f"tcp/127.0.0.1:{free_port()}", Keys("looks"), 1.0
    epoch = time.time() - 0.9  # step 0 began 0.9 s ago: step 1 starts in 0.1 s

    def coordinator(query: zenoh.Query) -> None:
        with query:
            query.reply(str(query.key_expr), protocol.encode(AnnounceReply(
                robot="a", ok=True, epoch=epoch, step_seconds=step_s, step=0)))

    def at(moment: float) -> None:
        time.sleep(max(0.0, epoch + moment * step_s - time.time()))

    with zenoh.open(session_config(mode="router", listen=[endpoint])) as router:
        answering = router.declare_queryable(keys.robot("a", "announce"), coordinator)
        try:
            with zenoh.open(session_config(mode="client", connect=[endpoint])) as session:
                client = RobotClient(session, keys, "a", SimulatedDriver(corridor(), "0,0"))
                try:
                    client.start(timeout=5.0)
                    # it may drive to 1,0 (released) at begin + 1; to 2,0, due at begin + 2, once released
                    begin = math.floor((time.time() - epoch) / step_s) + 2
                    router.put(keys.robot("a", "plan"), protocol.encode(RobotPlan.from_path(
                        "a", "t1", 1, begin, ["0,0", "1,0", "2,0", "3,0"], epoch, step_s, released_index=1)))
                    at(begin + 1 + 0.7)  # the step at whose start it was held back for 2,0, late in it
                    router.put(keys.robot("a", "release"), protocol.encode(
                        Release(robot="a", order_id="t1", order_update_id=1, released_index=3)))
                    at(begin + 2 + 0.3)
                    track = client.follower.track.path(begin, begin + 2)
                    assert track == ["0,0", "1,0", "2,0"]  # on 2,0 at its step: the late release was seen
                    assert client.follower.counters.held_steps == 0
                finally:
                    client.close()
        finally:
            answering.undeclare()


def test_a_late_robot_catches_up_through_its_plans_waits_but_never_gets_ahead():
    path = ["0,0", "1,0", "1,0", "1,0", "2,0", "3,0"]
    late = PlanFollower("r", SimulatedDriver(corridor(), "0,0"))
    late.offer(plan(path, start=10))
    run(late, range(11, 17))  # one step late from the start: the wait at 1,0 takes it up
    assert late.track.path(11, 16) == ["0,0", "1,0", "1,0", "2,0", "3,0", "3,0"]
    assert late.counters.arrival_delay_steps == 0
    on_time = PlanFollower("r", SimulatedDriver(corridor(), "0,0"))
    on_time.offer(plan(path, start=10))
    run(on_time, range(10, 17))  # on time: it waits as planned, never ahead of its steps
    assert on_time.track.path(10, 16) == path + ["3,0"]
