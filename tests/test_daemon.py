"""The coordinator daemon as it is deployed: a subprocess serving real Zenoh on loopback.

Each test starts ``python -m chronofleet.coordinator.cli coordinator`` on a free 127.0.0.1 port with
``--step-seconds 0.05`` and talks to it through one client session of its own, which plays the
dispatcher (puts tasks, watches ``tasks/*/status``) and the robots (liveliness token, announce
query, plans driven as far as they are released, progress every step).  Nothing is mocked: the codecs, the bridge into
the event loop, SQLite and the signal handling are the ones a user runs.

The daemon is started with :class:`chronofleet.coordinator.local_fleet.LocalFleet`, as the demo and
the benchmarks start theirs: its JSON log in a file of the test's folder, waited on event by
event.  Every wait is bounded and every daemon is stopped when its ``with`` ends, so a broken
daemon fails a test in seconds instead of hanging the suite.
"""

from __future__ import annotations

import json
import queue
import re
import signal
import subprocess
import threading
import time
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator

import msgpack
import pytest
import zenoh

from chronofleet.connection import session_config
from chronofleet.coordinator.local_fleet import FleetProcess, LocalFleet, free_endpoint
from chronofleet.files.logs import UNSTRUCTURED
from chronofleet.files.maps import load_map
from chronofleet.shared import protocol
from chronofleet.shared.audit import audit_plan
from chronofleet.shared.protocol import (MAX_PAYLOAD_BYTES, Announce, AnnounceReply, Clock, Keys, Progress, Release,
                             RobotPlan, TaskRequest, TaskStatus, encode)

pytestmark = pytest.mark.slow  # every test here starts real processes (the `slow` marker, pyproject.toml)

REPO = Path(__file__).resolve().parent.parent
DEPLOY = REPO / "deploy"
STEP = 0.05
FLEET = "test"
KEYS = Keys(FLEET)
WAIT = 10.0
"""Upper bound for any single wait; a healthy daemon answers in milliseconds."""

# Two islands: columns 0-5 and 7-9, with the wall in column 6 between them, so a goal on one
# island cannot be reached from the other.
TWO_ISLANDS = """\
name: two-islands
connectivity: 4
grid:
  - "......@..."
  - "......@..."
  - "......@..."
  - "......@..."
"""


# -- helpers --------------------------------------------------------------------------------

def wait_until(condition: Callable[[], Any], timeout: float = WAIT,
               what: str | Callable[[], str] = "condition") -> Any:
    """Poll ``condition`` until it is truthy (and return it), failing the test after ``timeout``.

    ``what`` may be a callable, so the failure message shows the state at the end of the wait.
    """
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout} s waiting for {what() if callable(what) else what}")
        time.sleep(0.01)


def local_fleet(map_path: Path, folder: Path, endpoint: str | None = None) -> LocalFleet:
    """The test's fleet: its coordinators run on ``map_path`` with the test's fleet name and step,
    their logs in ``folder``."""
    return LocalFleet(map_path, folder, fleet=FLEET, step_seconds=STEP, endpoint=endpoint)


class Client:
    """The test's Zenoh session: a dispatcher and the robots' radio, sharing one connection."""

    def __init__(self, endpoint: str):
        self.session = zenoh.open(session_config(mode="client", connect=[endpoint]))
        self._lock = threading.Lock()
        self.statuses: dict[str, list[TaskStatus]] = {}
        self.plans: list[RobotPlan] = []
        self.releases: list[Release] = []
        self.robots: dict[str, "SimRobot"] = {}
        self._closed = False
        self._declared = [
            self.session.declare_subscriber(KEYS.all_task_status, self._on_status),
            self.session.declare_subscriber(KEYS.all_robots("plan"), self._on_plan),
            self.session.declare_subscriber(KEYS.all_robots("release"), self._on_release),
        ]

    # Zenoh callbacks: decode and hand over, never block (zenoh.md: head-of-line blocking)
    def _on_status(self, sample: zenoh.Sample) -> None:
        status = protocol.decode(TaskStatus, sample.payload.to_bytes())
        with self._lock:
            self.statuses.setdefault(status.task_id, []).append(status)

    def _on_plan(self, sample: zenoh.Sample) -> None:
        plan = protocol.decode(RobotPlan, sample.payload.to_bytes())
        assert isinstance(plan, RobotPlan)
        with self._lock:
            self.plans.append(plan)
            robot = self.robots.get(plan.robot)
        if robot is not None:
            robot.inbox.put(plan)

    def _on_release(self, sample: zenoh.Sample) -> None:
        release = protocol.decode(Release, sample.payload.to_bytes())
        assert isinstance(release, Release)
        with self._lock:
            self.releases.append(release)
            robot = self.robots.get(release.robot)
        if robot is not None:
            robot.inbox.put(release)

    # dispatcher
    def put_task(self, payload: bytes | dict[str, Any], encoding: str = "json") -> None:
        if isinstance(payload, dict):
            payload = json.dumps(payload).encode() if encoding == "json" else msgpack.packb(payload)
        self.session.put(KEYS.tasks, payload)

    def states(self, task_id: str) -> list[str]:
        with self._lock:
            return [s.state for s in self.statuses.get(task_id, [])]

    def last_status(self, task_id: str) -> TaskStatus | None:
        with self._lock:
            found = self.statuses.get(task_id)
            return found[-1] if found else None

    def wait_state(self, task_id: str, state: str, timeout: float = WAIT) -> TaskStatus:
        def reached() -> TaskStatus | None:
            with self._lock:
                return next((s for s in self.statuses.get(task_id, []) if s.state == state), None)
        return wait_until(reached, timeout, lambda: f"task {task_id} to be {state} (seen {self.states(task_id)})")

    def plans_for(self, order_id: str) -> list[RobotPlan]:
        with self._lock:
            return [p for p in self.plans if p.order_id == order_id]

    # queryables
    def query(self, key: str, payload: bytes | None = None, timeout: float = 5.0) -> bytes:
        replies = list(self.session.get(key, payload=payload, timeout=timeout))
        assert len(replies) == 1, f"{key}: {len(replies)} replies"
        assert replies[0].ok is not None, f"{key}: error reply {replies[0].err.payload.to_bytes()!r}"
        return replies[0].ok.payload.to_bytes()

    def query_doc(self, key: str) -> dict[str, Any]:
        return msgpack.unpackb(self.query(key))

    def status(self) -> dict[str, Any]:
        return self.query_doc(KEYS.status)

    def robot(self, robot_id: str, node: str, *, token: bool = True, paused: bool = False) -> "SimRobot":
        robot = SimRobot(self, robot_id, node, token=token, paused=paused)
        with self._lock:
            self.robots[robot_id] = robot
        return robot

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for robot in list(self.robots.values()):
            robot.stop()
        for d in self._declared:
            d.undeclare()
        self.session.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class SimRobot:
    """A robot that executes its plans the way the protocol asks.

    It drives in wall time (step s starts at ``epoch + s * step_seconds``), one plan entry per
    step at most, never before the entry's planned step and never beyond the plan's released
    index (extended by ``robots/<id>/release``), and reports progress every step (with
    ``plan_index`` while it has a plan; idle robots that go quiet count as hung).  ``paused``
    robots neither drive nor report (a hung robot), to hold a task in ``planned`` for as long as
    a test needs; once resumed they drive their latest plan.
    """

    def __init__(self, client: Client, robot_id: str, node: str, *, token: bool, paused: bool):
        self.client = client
        self.id = robot_id
        self.node = node
        self.inbox: queue.SimpleQueue[RobotPlan | Release] = queue.SimpleQueue()
        self.token = client.session.liveliness().declare_token(KEYS.robot(robot_id, "alive")) if token else None
        self.running = threading.Event()
        if not paused:
            self.running.set()
        self._stopped = threading.Event()
        self._plan: RobotPlan | None = None
        self._index = -1          # the plan entry it has reached (-1: not started)
        self._released = -1
        self._moved_at = 0.0
        self._reported_at = 0.0
        self.epoch: float | None = None  # the coordinator's clock, once announced
        self._thread = threading.Thread(target=self._drive, name=f"robot-{robot_id}", daemon=True)
        self._thread.start()

    def announce(self, node: str | None = None, robot: str | None = None) -> AnnounceReply:
        """The announce query; ``robot`` lets a test put another id in the payload than in the key."""
        payload = encode(Announce(robot=robot or self.id, node=node or self.node))
        reply = protocol.decode(AnnounceReply, self.client.query(KEYS.robot(self.id, "announce"), payload))
        assert isinstance(reply, AnnounceReply)
        if reply.ok and robot is None:
            self.node = node or self.node
            self.epoch = reply.epoch  # from now on it reports progress every step
            self._report(time.time())  # its first report at once, paused or not, as a robot client's first tick
        return reply

    def resume(self) -> None:
        self.running.set()

    def stop(self) -> None:
        self._stopped.set()
        self.running.set()
        self._thread.join(timeout=5)
        if self.token is not None:
            self.token.undeclare()
            self.token = None

    def _take(self, message: RobotPlan | Release) -> None:
        current = self._plan
        same_order = current is not None and (message.order_id, message.order_update_id) == (
            current.order_id, current.order_update_id)
        if isinstance(message, RobotPlan) and not same_order:
            self._plan, self._index, self._released = message, -1, message.released_index
        elif same_order:  # a release, or the coordinator sending the current plan again
            self._released = max(self._released, message.released_index)

    def _drive(self) -> None:
        while not self._stopped.is_set():
            self.running.wait()
            try:
                self._take(self.inbox.get(timeout=0.005))
                while True:
                    self._take(self.inbox.get_nowait())
            except queue.Empty:
                pass
            plan, now = self._plan, time.time()
            if plan is not None and self._index < len(plan.path) - 1:
                nxt = self._index + 1
                due = max(plan.epoch + (plan.start_step + nxt) * plan.step_seconds,
                          self._moved_at + plan.step_seconds if nxt > 0 else 0.0)
                if nxt <= self._released and now >= due:
                    self._index, self._moved_at = nxt, now
                    if "->" not in plan.path[nxt]:
                        self.node = plan.path[nxt]
                    self._report(now)
                    continue
            if self.epoch is not None and now - self._reported_at >= STEP:  # every step, idle or held back
                self._report(now)

    def _report(self, now: float) -> None:
        plan = self._plan
        if plan is None:
            assert self.epoch is not None
            progress = Progress(robot=self.id, step=int((now - self.epoch) // STEP), node=self.node)
        else:
            last = self._index == len(plan.path) - 1
            progress = Progress(robot=self.id, step=int((now - plan.epoch) // plan.step_seconds), node=self.node,
                                state="arrived" if last else "driving" if self._index >= 0 else "waiting",
                                order_id=plan.order_id, position=plan.path[max(self._index, 0)],
                                plan_index=max(self._index, 0))
        self.client.session.put(KEYS.robot(self.id, "progress"), encode(progress))
        self._reported_at = now


@pytest.fixture
def islands_map(tmp_path: Path) -> Path:
    path = tmp_path / "two-islands.yaml"
    path.write_text(TWO_ISLANDS)
    return path


@contextmanager
def serving(map_path: Path, folder: Path, *extra: str) -> Iterator[tuple[FleetProcess, Client]]:
    """A daemon on ``map_path`` and a client connected to it; both gone afterwards, whatever happens."""
    with local_fleet(map_path, folder) as fleet:
        daemon = fleet.start_coordinator(*extra)
        daemon.wait_event("serving")
        with Client(fleet.endpoint) as client:
            yield daemon, client


@pytest.fixture
def served(islands_map: Path, tmp_path: Path) -> Iterator[tuple[FleetProcess, Client]]:
    """A daemon on the two-island map and a client connected to it."""
    with serving(islands_map, tmp_path) as pair:
        yield pair


# -- config files ---------------------------------------------------------------------------

def test_deploy_configs_load_and_say_what_the_guide_says():
    coordinator = zenoh.Config.from_file(str(DEPLOY / "coordinator.json5"))
    assert json.loads(coordinator.get_json("mode")) == "router"
    assert json.loads(coordinator.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(coordinator.get_json("scouting/multicast/enabled")) is False
    assert json.loads(coordinator.get_json("transport/shared_memory/enabled")) is False
    assert json.loads(coordinator.get_json("transport/unicast/max_sessions")) == 2000
    robot = zenoh.Config.from_file(str(DEPLOY / "robot.json5"))
    assert json.loads(robot.get_json("mode")) == "client"
    assert json.loads(robot.get_json("transport/link/tx/lease")) == 2000
    assert json.loads(robot.get_json("transport/shared_memory/enabled")) is False
    # the optional keys the guide tells people to uncomment exist in this Zenoh (unknown keys raise)
    for key, value in [("transport/auth/usrpwd/dictionary_file", '"/etc/chronofleet/credentials.txt"'),
                       ("transport/link/tls/listen_certificate", '"c.crt"'),
                       ("transport/link/tls/listen_private_key", '"c.key"'),
                       ("transport/link/tls/root_ca_certificate", '"ca.crt"'),
                       ("transport/link/tls/enable_mtls", "true")]:
        coordinator.insert_json5(key, value)
    for key, value in [("transport/auth/usrpwd/user", '"robot-17"'), ("transport/auth/usrpwd/password", '"x"'),
                       ("transport/link/tls/connect_certificate", '"r.crt"'),
                       ("transport/link/tls/connect_private_key", '"r.key"')]:
        robot.insert_json5(key, value)


def test_daemon_serves_with_the_deploy_config_on_its_listen_endpoint(islands_map: Path, tmp_path: Path):
    """``--config`` without ``--listen``: the daemon listens where the file says."""
    endpoint = free_endpoint()
    text = (DEPLOY / "coordinator.json5").read_text().replace("tcp/127.0.0.1:7447", endpoint)
    config = tmp_path / "coordinator.json5"
    config.write_text(text)
    with local_fleet(islands_map, tmp_path, endpoint) as fleet:
        fleet.start_coordinator("--config", str(config), listen=False).wait_event("serving")
        with Client(endpoint) as client:
            clock = protocol.decode(Clock, client.query(KEYS.clock))
            assert isinstance(clock, Clock) and clock.step_seconds == STEP


def _uncomment_auth(text: str) -> str:
    """Uncomment the ``auth`` block of a deploy config, as deploy/README.md tells people to."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.strip() == "// auth: {")
    for i in range(start, start + 3):
        lines[i] = lines[i].replace("// ", "", 1)
    return "\n".join(lines) + "\n"


def test_the_guides_user_password_setup_lets_in_only_the_right_robot(islands_map: Path, tmp_path: Path):
    endpoint = free_endpoint()
    credentials = tmp_path / "credentials.txt"
    credentials.write_text("robot-17:s3cret\n")
    coordinator = _uncomment_auth((DEPLOY / "coordinator.json5").read_text())
    coordinator = coordinator.replace("/etc/chronofleet/credentials.txt", str(credentials))
    (tmp_path / "coordinator.json5").write_text(coordinator.replace("tcp/127.0.0.1:7447", endpoint))
    robot = _uncomment_auth((DEPLOY / "robot.json5").read_text()).replace("tcp/coordinator.example.net:7447", endpoint)
    with local_fleet(islands_map, tmp_path, endpoint) as fleet:
        fleet.start_coordinator("--config", str(tmp_path / "coordinator.json5"), listen=False).wait_event("serving")
        for password, allowed in (("s3cret", True), ("wrong", False)):
            config = zenoh.Config.from_json5(robot.replace('"change-me"', json.dumps(password)))
            if not allowed:
                with pytest.raises(zenoh.ZError):
                    zenoh.open(config).close()
                continue
            with zenoh.open(config) as session:
                assert len(list(session.get(KEYS.clock, timeout=5))) == 1
        with pytest.raises(zenoh.ZError):  # no credentials at all
            zenoh.open(session_config(mode="client", connect=[endpoint])).close()


# -- tasking --------------------------------------------------------------------------------

def test_task_life_over_json_and_msgpack(served):
    daemon, client = served
    r1, r2 = client.robot("r1", "0,0"), client.robot("r2", "0,3")
    assert r1.announce().ok and r2.announce().ok
    client.put_task({"id": "t-json", "goal": "5,0", "robot": "r1"}, "json")
    client.put_task(TaskRequest(id="t-msgpack", goal="5,3", robot="r2").to_dict(), "msgpack")
    for task_id, robot, start, goal in (("t-json", "r1", "0,0", "5,0"), ("t-msgpack", "r2", "0,3", "5,3")):
        done = client.wait_state(task_id, "done")
        assert client.states(task_id) == ["accepted", "planned", "active", "done"]
        assert done.robot == robot and done.goal == goal
        # one plan (a robot slow to show it has it may be sent the same plan again: it is the same)
        (plan,) = {(p.order_id, p.order_update_id): p for p in client.plans_for(task_id)}.values()
        planned = next(s for s in client.statuses[task_id] if s.state == "planned")
        assert plan.robot == robot and plan.path[0] == start and plan.path[-1] == goal
        assert planned.planned_arrival_step == plan.start_step + len(plan.path) - 1
        assert [n.sequence_id for n in plan.nodes] == list(range(0, 2 * len(plan.nodes), 2))
        assert plan.nodes[0].node_id == start and plan.nodes[-1].node_id == goal
        assert plan.step_seconds == STEP
    # lifelong: the robot that finished takes the next task, unnamed tasks go to the nearest robot
    client.put_task({"id": "t-next", "goal": "3,0"})
    assert client.wait_state("t-next", "done").robot == "r1"
    status = client.status()
    assert status["tasks"] == {"done": 3}
    assert status["tasks_done"] == 3 and status["robots"]["r1"]["idle"]
    assert status["counters"]["tasks_done"] == 3 and status["counters"]["searches"] >= 3
    assert {"retries_skipped", "searches_failed", "resent", "deadlocks_broken"} <= set(status["counters"])
    # every pause of Python's collector is timed (default --collector frozen: start-up's heap frozen)
    assert status["collector"]["gen0"]["count"] >= 1 and status["collector"]["frozen"] > 10_000


@pytest.mark.parametrize("mode", ["python", "frozen", "settled"])
def test_every_collector_mode_still_plans_and_says_what_it_froze(islands_map, tmp_path, mode):
    with serving(islands_map, tmp_path, "--collector", mode) as (daemon, client):
        assert client.robot("r1", "0,0").announce().ok
        client.put_task({"id": "t1", "goal": "5,0", "robot": "r1"})
        assert client.wait_state("t1", "done").robot == "r1"
        collector = client.status()["collector"]
        if mode == "python":
            assert collector["frozen"] == 0 and collector["sweeps"] == 0
        else:
            assert collector["frozen"] > 10_000 and collector["sweeps"] == 1  # start-up's sweep, then none


def test_a_goal_held_by_a_lost_robot_fails_the_task_with_a_reason(served):
    """The goal is where a busy robot will park.  While that robot is around the task waits for
    it; once it is lost (token gone) the task is tried once a step and then fails, instead of
    waiting for ever."""
    daemon, client = served
    holder, other = client.robot("holder", "0,0", paused=True), client.robot("other", "0,3")
    assert holder.announce().ok and other.announce().ok
    client.put_task({"id": "t-hold", "goal": "5,0", "robot": "holder"})
    client.wait_state("t-hold", "planned")
    client.put_task({"id": "t-blocked", "goal": "5,0", "robot": "other"})
    client.wait_state("t-blocked", "accepted")
    time.sleep(10 * STEP)
    assert client.states("t-blocked") == ["accepted"]  # waiting for the holder, not failing
    holder.token.undeclare()
    holder.token = None
    failed = client.wait_state("t-blocked", "failed", timeout=20)
    assert client.states("t-blocked") == ["accepted", "failed"]
    assert re.match(r"no conflict-free path for robot other to 5,0 after \d+ attempts", failed.reason), failed.reason
    assert client.status()["tasks"] == {"planned": 1, "failed": 1}


CORRIDOR = """\
name: corridor
connectivity: 4
grid:
  - "......"
  - "@@@@@."
"""


def test_a_task_blocked_behind_a_busy_robot_fails_after_moving_the_idle_one_aside(tmp_path: Path):
    """The goal's idle occupant is moved aside, but a busy robot parks in the corridor for good:
    the task must end ``failed``, not stay ``accepted`` with nobody retrying it."""
    corridor = tmp_path / "corridor.yaml"
    corridor.write_text(CORRIDOR)
    with serving(corridor, tmp_path) as (daemon, client):
        stuck, worker, sleeper = (client.robot("stuck", "3,0", paused=True), client.robot("worker", "0,0"),
                                  client.robot("sleeper", "5,0"))
        assert stuck.announce().ok and worker.announce().ok and sleeper.announce().ok
        client.put_task({"id": "t-stuck", "goal": "2,0", "robot": "stuck"})
        client.wait_state("t-stuck", "planned")
        client.put_task({"id": "t-w", "goal": "5,0", "robot": "worker"})
        failed = client.wait_state("t-w", "failed", timeout=20)
        assert re.match(r"no conflict-free path for robot worker to 5,0 after \d+ attempts", failed.reason)
        asides = [p.order_id for p in client.plans if p.robot == "sleeper"]
        assert asides and all(order.startswith("aside-") for order in asides)
        status = client.status()
        assert status["aside_moves"] == len(asides) and status["queued"] == 0
        assert status["tasks"] == {"planned": 1, "failed": 1}


def test_daemon_joins_an_existing_network_with_connect(islands_map: Path, tmp_path: Path):
    """``--connect``: the daemon is a client of someone else's router (here the test's own)."""
    endpoint = free_endpoint()
    router = zenoh.open(session_config(mode="router", listen=[endpoint]))
    try:
        with local_fleet(islands_map, tmp_path, endpoint) as fleet:
            fleet.start_coordinator("--connect", endpoint, listen=False).wait_event("serving")
            with Client(endpoint) as client:
                robot = client.robot("c1", "0,0")
                assert wait_until(lambda: _try_announce(robot), what="announce through the router").ok
                client.put_task({"id": "t-c", "goal": "2,1"})
                client.wait_state("t-c", "done")
    finally:
        router.close()


def _try_announce(robot: "SimRobot") -> AnnounceReply | None:
    """Announce, or None while the daemon's queryable has not reached the router yet."""
    try:
        return robot.announce()
    except AssertionError:
        return None


def test_an_announce_counts_only_with_the_robots_liveliness_token(served):
    """No phantoms: an announce with no token behind it is refused (after waiting a moment for the
    token, which may reach the coordinator just after the announce), so no robot without a
    process behind it ever gets a task or holds a node."""
    daemon, client = served
    phantom = client.robot("phantom", "2,2", token=False)
    refused = phantom.announce()
    assert not refused.ok and "no liveliness token" in refused.reason
    assert "phantom" not in client.status()["robots"] and client.status()["rejected"]["no-token"] == 1
    # a token declared just after the announce was sent: the announce waits for it
    late = client.robot("late", "2,2", token=False)
    timer = threading.Timer(0.3, lambda: setattr(late, "token", client.session.liveliness().declare_token(
        KEYS.robot("late", "alive"))))
    timer.start()
    assert late.announce().ok
    timer.join()


def test_a_robot_whose_token_vanishes_and_comes_back_gets_tasks_again(served):
    """Liveliness PUT means alive: a robot that reconnects (token re-declared) is not lost."""
    daemon, client = served
    robot = client.robot("late", "2,2")
    assert robot.announce().ok
    daemon.wait_event("robot-alive", robot="late")
    client.put_task({"id": "t-late", "goal": "2,0"})
    client.wait_state("t-late", "done")
    # and a vanished token makes it unavailable until it comes back
    robot.token.undeclare()
    daemon.wait_event("robot-lost", robot="late")
    wait_until(lambda: not client.status()["robots"]["late"]["alive"], what="robot marked lost")
    client.put_task({"id": "t-while-lost", "goal": "3,3", "robot": "late"})
    client.wait_state("t-while-lost", "accepted")
    time.sleep(5 * STEP)
    assert client.states("t-while-lost") == ["accepted"]
    robot.token = client.session.liveliness().declare_token(KEYS.robot("late", "alive"))
    client.wait_state("t-while-lost", "done")


BAD_TASKS: list[tuple[str, bytes, str | None, str]] = [
    # (reason code, payload, task id the status is addressed to or None, text the reason must contain)
    ("undecodable", b"\xc1\xc1\xc1 not msgpack", None, ""),
    ("undecodable", b'{"id": "t-trunc", "goal": ', None, ""),
    ("undecodable", b"", None, ""),
    ("wrong-type", msgpack.packb(["t-list", "0,0"]), None, ""),
    ("wrong-type", b'{"id": "t-goal-int", "goal": 5}', "t-goal-int", "TaskRequest.goal must be str, got int"),
    ("wrong-type", b'{"id": "t-prio", "goal": "1,1", "priority": "high"}', "t-prio",
     "TaskRequest.priority must be int, got str"),
    ("wrong-type", b'{"id": "t-null", "goal": null}', "t-null", "TaskRequest.goal must not be null"),
    ("wrong-type", b'{"id": "t-empty-goal", "goal": ""}', "t-empty-goal", "non-empty goal"),
    ("wrong-type", msgpack.packb({"id": 7, "goal": "1,1"}), None, ""),
    ("missing-field", b'{"id": "t-nogoal"}', "t-nogoal", "TaskRequest needs a non-empty goal"),
    ("unknown-field", b'{"id": "t-colour", "goal": "1,1", "colour": "red"}', "t-colour",
     "TaskRequest has no field(s) colour"),
    ("bad-version", b'{"id": "t-v2", "goal": "1,1", "version": 2}', "t-v2", "schema version 2 is not supported"),
    ("bad-id", b'{"id": "a/b", "goal": "1,1"}', None, ""),
    ("bad-id", b'{"id": "all*", "goal": "1,1"}', None, ""),
    ("bad-id", b'{"id": "t-robot-slash", "goal": "1,1", "robot": "r/1"}', "t-robot-slash",
     "robot id 'r/1' must not contain '/'"),
    ("bad-id", b'{"id": "aside-7", "goal": "1,1"}', "aside-7", "reserved for the coordinator"),
    ("unknown-node", b'{"id": "t-nowhere", "goal": "99,99"}', "t-nowhere", "goal '99,99' is off map"),
    ("unreachable", b'{"id": "t-island", "goal": "8,1"}', "t-island", "goal 8,1 cannot be reached from where any robot is"),
    ("unreachable", b'{"id": "t-island-r", "goal": "9,3", "robot": "worker"}', "t-island-r",
     "cannot be reached from where robot worker is"),
    ("unknown-robot", b'{"id": "t-ghost", "goal": "1,1", "robot": "ghost"}', "t-ghost",
     "robot 'ghost' has not announced itself"),
    ("too-large", b'{"id": "t-big", "goal": "1,1", "pad": "' + b"x" * (MAX_PAYLOAD_BYTES + 1) + b'"}', None, ""),
]


def test_every_bad_task_is_rejected_with_its_reason_and_the_daemon_carries_on(served):
    daemon, client = served
    worker = client.robot("worker", "0,0")
    assert worker.announce().ok
    client.put_task({"id": "t-first", "goal": "3,0"})
    client.wait_state("t-first", "done")
    for _, payload, _, _ in BAD_TASKS:
        client.put_task(payload)
    client.put_task({"id": "t-first", "goal": "4,0"})  # duplicate id of a finished task
    # good tasks after the bad ones are still served
    client.put_task({"id": "t-after", "goal": "1,3"})
    client.wait_state("t-after", "done")

    for code, _, task_id, text in BAD_TASKS:
        if task_id is None:
            continue
        status = client.wait_state(task_id, "rejected")
        assert text in status.reason, (code, status.reason)
        assert client.states(task_id) == ["rejected"], task_id
    duplicate = wait_until(lambda: client.states("t-first")[4:], what="duplicate rejection")
    assert duplicate == ["rejected"] and "task id 't-first' was already used (state done)" in client.last_status("t-first").reason
    assert client.states("t-first")[:4] == ["accepted", "planned", "active", "done"]

    expected: dict[str, int] = {"duplicate-id": 1}
    for code, *_ in BAD_TASKS:
        expected[code] = expected.get(code, 0) + 1
    status = wait_until(lambda: (s := client.status())["rejected"] == expected and s,
                        what=f"rejected counts {expected}")
    assert status["tasks"]["done"] == 2
    # inputs without a usable task id are logged with their reason
    for code in ("undecodable", "too-large", "bad-id"):
        record = daemon.find_event("task-rejected", reason=code, task=None)
        assert record is not None and record["level"] == "warning" and record["detail"], code
    big = daemon.find_event("task-rejected", reason="too-large")
    assert f"exceeds the limit of {MAX_PAYLOAD_BYTES}" in big["detail"]
    assert daemon.alive()


def test_bad_progress_is_counted_not_fatal(served):
    daemon, client = served
    robot = client.robot("p1", "1,1")
    assert robot.announce().ok
    put = client.session.put
    put(KEYS.robot("p1", "progress"), b"\x00garbage")
    put(KEYS.robot("p1", "progress"), encode(Progress(robot="p2", step=1, node="1,1")))    # wrong key
    put(KEYS.robot("nobody", "progress"), encode(Progress(robot="nobody", step=1, node="1,1")))
    put(KEYS.robot("p1", "progress"), encode(Progress(robot="p1", step=1, node="nowhere")))
    expected = {"undecodable": 1, "wrong-robot": 1, "unknown-robot": 1, "unknown-node": 1}
    wait_until(lambda: client.status()["rejected"] == expected, what=f"progress rejections {expected}")
    client.put_task({"id": "t-p", "goal": "1,2"})
    client.wait_state("t-p", "done")


def test_announce_refusals_say_why_and_an_announce_on_a_planned_path_is_a_fact(islands_map: Path, tmp_path: Path):
    # a long lead keeps a1's planned path in the future long enough to announce onto it
    with serving(islands_map, tmp_path, "--lead-steps", "40") as (daemon, client):
        _check_announce_refusals(daemon, client)


def _check_announce_refusals(daemon: FleetProcess, client: Client) -> None:
    r1 = client.robot("a1", "0,0", paused=True)
    assert r1.announce().ok
    nowhere = client.robot("a2", "0,0").announce(node="42,42")
    assert not nowhere.ok and nowhere.reason == "node '42,42' is not on map 'two-islands'"
    taken = client.robot("a3", "0,0").announce()
    assert not taken.ok and taken.reason.startswith("robot a1 reports that it stands on 0,0")
    # a node on another robot's planned path (a1 planned through 3,0 but not yet driving): the
    # robot that says it stands there is there; a1 gets an order update around it
    client.put_task({"id": "t-a1", "goal": "5,0", "robot": "a1"})
    plan = client.wait_state("t-a1", "planned") and client.plans_for("t-a1")[0]
    assert "3,0" in plan.path
    on_path = client.robot("a4", "3,0").announce()
    assert on_path.ok
    def updated() -> RobotPlan | None:
        later = [p for p in client.plans_for("t-a1") if p.order_update_id > plan.order_update_id]
        return later[-1] if later else None
    update = wait_until(updated, what="a1's order update around a4")
    assert "3,0" not in update.path and update.path[-1] == "5,0"
    # the payload must name the robot of the key
    impostor = client.robot("a5", "1,3").announce(robot="a1")
    assert not impostor.ok and "announce on the key of robot 'a5' names 'a1'" in impostor.reason
    garbage = protocol.decode(AnnounceReply, client.query(KEYS.robot("a6", "announce"), b"\xc1"))
    assert not garbage.ok and garbage.reason.startswith("undecodable: not valid msgpack")
    rejected = client.status()["rejected"]
    assert rejected == {"unknown-node": 1, "node-contradiction": 1, "wrong-robot": 1, "undecodable": 1}
    assert sorted(client.status()["robots"]) == ["a1", "a4"]
    assert daemon.find_event("announce-refused", robot="a3")["reason"] == taken.reason


# -- queryables -----------------------------------------------------------------------------

def test_queryables_timeline_status_map_clock(served, islands_map: Path):
    daemon, client = served
    graph = load_map(islands_map)
    # q1 stays put (paused), so its plan stays reserved and the timeline has a path in it
    robots = [client.robot(f"q{i}", node, paused=i == 1) for i, node in enumerate(["0,0", "5,3", "0,3", "8,0"])]
    assert all(r.announce().ok for r in robots)
    for i, goal in enumerate(["5,0", "0,1", "3,2", "9,3"]):
        client.put_task({"id": f"t-q{i}", "goal": goal, "robot": f"q{i}"})
    for task_id in ("t-q0", "t-q2", "t-q3"):
        client.wait_state(task_id, "done")
    client.wait_state("t-q1", "planned")

    timeline = client.query_doc(KEYS.timeline)
    assert timeline["format"] == "chronofleet-plan" and timeline["map"] == "two-islands"
    assert sorted(r["id"] for r in timeline["robots"]) == ["q0", "q1", "q2", "q3"]
    report = audit_plan(graph, timeline)
    assert report.ok, report.findings[:5]
    q1 = next(r for r in timeline["robots"] if r["id"] == "q1")
    assert q1["goal"] == "0,1" and len(set(q1["path"])) > 1

    status = client.status()
    assert status["fleet"] == FLEET and status["map"] == "two-islands" and status["step_seconds"] == STEP
    assert status["tasks"] == {"done": 3, "planned": 1} and status["queued"] == 0
    q1_status = status["robots"]["q1"]
    assert (q1_status["node"], q1_status["idle"], q1_status["alive"], q1_status["task"]) == ("5,3", False, True, "t-q1")
    latency = status["planning_latency"]
    assert latency["count"] == 4 and 0 < latency["p50_ms"] <= latency["p90_ms"] <= latency["p99_ms"] < 1000
    releases = status["release_latency"]  # progress -> releases it unlocked (robots drove, so some were)
    assert set(releases) == {"p50_ms", "p90_ms", "p99_ms", "count"}
    assert releases["count"] == 0 or 0 < releases["p50_ms"] <= releases["p99_ms"]
    assert status["plans_sent"] == 4 + status["aside_moves"] and status["rejected"] == {}

    rebuilt = protocol.graph_from_document(client.query_doc(KEYS.map))
    assert len(rebuilt) == len(graph) and rebuilt.edge_count() == graph.edge_count()
    assert set(rebuilt.nodes) == set(graph.nodes)

    clock = protocol.decode(Clock, client.query(KEYS.clock))
    assert isinstance(clock, Clock) and clock.step_seconds == STEP
    assert clock.epoch == status["epoch"]
    now_step = (time.time() - clock.epoch) / STEP
    assert now_step - 3 <= clock.step <= now_step + 1
    # the clock is also published every step
    heard: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    sub = client.session.declare_subscriber(KEYS.clock, lambda s: heard.put(s.payload.to_bytes()))
    try:
        ticks = [protocol.decode(Clock, heard.get(timeout=2)).step for _ in range(3)]
    finally:
        sub.undeclare()
    assert ticks == sorted(ticks) and ticks[-1] > ticks[0]


# -- durability and shutdown ----------------------------------------------------------------

def test_sigkill_and_restart_loses_no_accepted_task(islands_map: Path, tmp_path: Path):
    data = tmp_path / "data"
    graph = load_map(islands_map)
    with local_fleet(islands_map, tmp_path) as fleet, ExitStack() as clients:
        endpoint = fleet.endpoint
        daemon = fleet.start_coordinator("--data", str(data))
        daemon.wait_event("serving")
        client = clients.enter_context(Client(endpoint))
        busy = client.robot("busy", "0,0", paused=True)
        free = client.robot("free", "0,3")
        assert busy.announce().ok and free.announce().ok
        # a robot on its own session that dies while the coordinator is down
        doomed = clients.enter_context(Client(endpoint))
        assert doomed.robot("doomed", "3,3").announce().ok
        client.put_task({"id": "d-done", "goal": "5,3", "robot": "free"})
        client.wait_state("d-done", "done")
        client.put_task({"id": "d-1", "goal": "5,0", "robot": "busy"})
        client.wait_state("d-1", "planned")
        queued = [("d-2", "2,2", 0), ("d-3", "4,1", 0), ("d-4", "1,2", 5)]  # d-4: higher priority
        for task_id, goal, priority in queued:
            client.put_task({"id": task_id, "goal": goal, "robot": "busy", "priority": priority})
        client.put_task({"id": "d-bad", "goal": "nowhere"})
        for task_id, _, _ in queued:
            client.wait_state(task_id, "accepted")
        client.wait_state("d-bad", "rejected")
        before = client.status()
        assert before["tasks"] == {"done": 1, "planned": 1, "accepted": 3, "rejected": 1}

        daemon.kill()  # SIGKILL: no chance to flush anything
        doomed.close()
        daemon.start()  # the same command, on the same data folder and endpoint
        restored = daemon.wait_event("restored")
        assert restored["tasks"] == 6 and restored["robots"] == 3 and restored["queued"] == 3
        # the client session reconnects by itself (retry 1 s) and re-declares its tokens
        # (both robots' tokens: they come back one after the other)
        after = wait_until(lambda: (s := _try_status(client)) and s["robots"]["busy"]["alive"]
                           and s["robots"]["free"]["alive"] and s,
                           timeout=WAIT, what="the robots' tokens back at the restarted daemon")
        assert after["tasks"] == before["tasks"] and after["epoch"] == before["epoch"]
        assert after["robots"]["busy"]["task"] == "d-1"
        assert not after["robots"]["doomed"]["alive"]  # its token never came back
        report = audit_plan(graph, client.query_doc(KEYS.timeline))
        assert report.ok, report.findings[:5]
        # the restored task table still knows every id
        client.put_task({"id": "d-done", "goal": "1,1"})
        wait_until(lambda: client.states("d-done")[-1] == "rejected", what="duplicate after restart")
        assert "already used (state done)" in client.last_status("d-done").reason

        busy.resume()  # it drives the d-1 plan it got before the crash, then the queued tasks
        for task_id in ("d-1", "d-4", "d-2", "d-3"):
            client.wait_state(task_id, "done", timeout=15)
        order = [s.task_id for s in _all_statuses(client) if s.state == "planned" and s.task_id in ("d-2", "d-3", "d-4")]
        assert order == ["d-4", "d-2", "d-3"]
        final = client.status()
        assert final["tasks"] == {"done": 5, "rejected": 1}
        assert audit_plan(graph, client.query_doc(KEYS.timeline)).ok


def _try_status(client: Client) -> dict[str, Any] | None:
    try:
        replies = list(client.session.get(KEYS.status, timeout=0.5))
    except zenoh.ZError:
        return None
    if replies and replies[0].ok is not None:
        return msgpack.unpackb(replies[0].ok.payload.to_bytes())
    return None


def _all_statuses(client: Client) -> list[TaskStatus]:
    with client._lock:
        return sorted((s for ss in client.statuses.values() for s in ss), key=lambda s: (s.timestamp, s.header_id))


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_ends_the_daemon_cleanly(islands_map: Path, tmp_path: Path, sig: int):
    with local_fleet(islands_map, tmp_path) as fleet:
        daemon = fleet.start_coordinator("--data", str(tmp_path / "data"))
        daemon.wait_event("serving")
        with Client(fleet.endpoint) as client:  # a connected robot must not keep the daemon alive
            assert client.robot("s1", "0,0").announce().ok
            began = time.monotonic()
            assert daemon.stop(timeout=5, sig=sig) == 0, daemon.log_tail()
            assert time.monotonic() - began < 5
            daemon.wait_event("stopped", timeout=2)


def test_sigterm_under_a_stream_of_progress_still_ends_the_daemon(islands_map: Path, tmp_path: Path):
    """A durable daemon flooded with progress: SIGTERM must not be lost in the loop's full
    wakeup pipe, nor wait behind a backlog of batches (it used to wait until the flood ended)."""
    with local_fleet(islands_map, tmp_path) as fleet:
        daemon = fleet.start_coordinator("--data", str(tmp_path / "data"))
        daemon.wait_event("serving")
        with Client(fleet.endpoint) as client:
            robots = [client.robot(f"f{i}", node) for i, node in enumerate(["0,0", "1,1", "2,2", "3,3"])]
            assert all(r.announce().ok for r in robots)
            stop = threading.Event()

            def publish() -> None:
                i = 0
                while not stop.is_set():
                    r = robots[i % len(robots)]
                    client.session.put(KEYS.robot(r.id, "progress"), encode(Progress(robot=r.id, step=i, node=r.node)))
                    i += 1
                    if i % 20 == 0:
                        time.sleep(0.001)

            flood = threading.Thread(target=publish, daemon=True)
            flood.start()
            try:
                time.sleep(1.5)
                began = time.monotonic()
                assert daemon.stop(timeout=5) == 0, daemon.log_tail()
                assert time.monotonic() - began < 5
                assert not [r for r in daemon.events() if r.get("event") == UNSTRUCTURED], daemon.log_tail()
            finally:
                stop.set()  # before the client's session closes under it
                flood.join(timeout=5)


def test_a_data_folder_of_another_map_is_refused_with_a_reason(islands_map: Path, tmp_path: Path):
    """Resuming from state made on another map would reserve nodes that do not exist: refuse."""
    data = tmp_path / "data"
    with local_fleet(islands_map, tmp_path) as fleet:
        fleet.start_coordinator("--data", str(data))
        wait_until(lambda: (data / "coordinator.sqlite").exists(), timeout=WAIT)
        time.sleep(0.5)
    other = local_fleet(REPO / "maps" / "warehouse-small.yaml", tmp_path).coordinator_command("--data", str(data))
    refused = subprocess.run(other, cwd=REPO, capture_output=True, text=True, timeout=60)  # stderr alone
    assert refused.returncode == 2
    assert "holds the state of a coordinator on map" in refused.stderr and "Traceback" not in refused.stderr


def test_a_dispatcher_that_missed_a_status_asks_for_it(islands_map: Path, tmp_path: Path, monkeypatch):
    """Statuses are put after they are committed: a coordinator killed between the two, or a
    dispatcher whose session was down, leaves a state nobody heard.  The coordinator answers
    ``tasks/<id>/status`` with the task's state now, and a following dispatcher asks after a
    quiet spell (here a tenth of its usual 5 s)."""
    from chronofleet.coordinator import dispatcher as dispatching
    from chronofleet.shared.protocol import TaskRequest

    with serving(islands_map, tmp_path) as (daemon, client):
        client.put_task({"id": "gone-by", "goal": "nowhere"})
        client.wait_state("gone-by", "rejected")
        late = dispatching.Dispatcher(client.session, KEYS)  # subscribed after the status went out
        try:
            late.watches["gone-by"] = dispatching.TaskWatch(TaskRequest(id="gone-by", goal="nowhere"))
            monkeypatch.setattr(dispatching, "ASK_AFTER_S", 0.5)
            assert late.follow(lambda watches, last_change: time.time() + 20)
            assert late.watches["gone-by"].state == "rejected"
            assert "nowhere" in late.watches["gone-by"].reason
        finally:
            late.close()
        unknown = list(client.session.get(KEYS.task_status("never-put"), timeout=5))
        assert unknown and unknown[0].err is not None
        assert b"no task 'never-put'" in unknown[0].err.payload.to_bytes()
