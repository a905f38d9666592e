"""The robot client over Zenoh: announce, follow plans on the coordinator's clock, report progress.

Embedding it in a robot (or a simulator hosting hundreds of robots) takes a Zenoh session, the
fleet's :class:`~chronofleet.shared.protocol.Keys`, an id and a :class:`~chronofleet.robot_client.driver.Driver`::

    ticker = StepTicker(session, keys)            # one per session, shared by every robot on it
    robot = RobotClient(session, keys, "r7", driver, ticker=ticker)
    robot.start()                                 # announce; AnnounceRefused says why not
    ticker.start()                                # or ticker.run(should_stop) in your own thread

Why it is shaped this way (facts from shared/notes/zenoh.md):

* **Few threads.**  zenoh-python gives every *callback* subscriber its own Python thread, so a
  robot here declares its plan subscriber with a ``RingChannel`` (no thread) and the ticker
  polls it once a step.  A process with 250 robots has one timer thread, not 250.
* **Never block in a Zenoh callback**: there are none here; the only blocking calls (the
  announce queries) run in the caller's thread, before the robot is ticked.
* **A ring, not a FIFO**: a full FIFO would stall the session's receive path; for plans the
  newest is what counts, so dropping the oldest is right (and the ring holds several).
* **One publisher per robot** for progress: the key is resolved once, not on every put.

Every step ``s`` (see :class:`StepTicker`), each robot reads its driver, moves its plan on
(:class:`~chronofleet.robot_client.follower.PlanFollower`), commands the next entry and publishes
:class:`~chronofleet.shared.protocol.Progress` for step ``s`` on ``robots/<id>/progress``.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable, Iterable

import zenoh

from chronofleet.files.logs import EventLog
from chronofleet.robot_client.driver import Driver
from chronofleet.robot_client.follower import PlanFollower
from chronofleet.shared import protocol
from chronofleet.shared.graph import Graph
from chronofleet.shared.plan import is_edge_position
from chronofleet.shared.protocol import Announce, AnnounceReply, Clock, Keys, Progress, ProtocolError, Release, RobotPlan, encode

PLAN_RING = 8
RELEASE_RING = 4  # only the newest release matters; older ones are implied by it
"""Plans buffered per robot between two steps (the oldest are dropped beyond that)."""
MAP_LIMIT = 64 * 1024 * 1024
"""Largest map document a robot accepts (a 50x50 grid is about 0.3 MiB)."""
PLAN_LIMIT = 4 * 1024 * 1024
ANNOUNCE_TRY_S = 24.0
"""How long an announce query waits for the coordinator's answer (the robot's querier's own
time-out) before the robot asks again.  A query that ends without an answer (no coordinator
there yet, or it dropped the query) is sent again a moment later: a try that merely waits is never cut
short, because the coordinator may already have taken the robot in and its answer be on the way."""
ANNOUNCE_WINDOW = 32
"""Announce queries one :func:`announce_all` keeps in flight at a time (the next goes as one ends)."""


class AnnounceError(RuntimeError):
    """The robot could not join the fleet: no coordinator answered, or it answered with an error."""


class AnnounceRefused(AnnounceError):
    """The coordinator answered the announce and said no (unknown node, node held by another robot)."""

    def __init__(self, robot: str, node: str, reason: str):
        super().__init__(f"robot {robot}: announce at node {node} refused by the coordinator: {reason}")
        self.robot, self.node, self.reason = robot, node, reason


# -- the shared clock -----------------------------------------------------------------------

@dataclass
class TickerStats:
    """How well the timer kept up (a step handled late delays every robot on it)."""

    ticks: int = 0
    missed_steps: int = 0
    busy_seconds: float = 0.0
    max_busy_seconds: float = 0.0
    clock_changes: int = 0

    def to_dict(self) -> dict[str, Any]:
        mean = self.busy_seconds / self.ticks if self.ticks else 0.0
        return {"ticks": self.ticks, "missed_steps": self.missed_steps, "clock_changes": self.clock_changes,
                "mean_tick_ms": round(mean * 1000, 3), "max_tick_ms": round(self.max_busy_seconds * 1000, 3)}


LOOKS_AGAIN_AT = (0.5, 0.85)
"""When, as fractions of a step, robots held back at the step's start look for releases again.

A robot that follows another may drive on once the other's report of this step has reached the
coordinator and the release it unlocks has come back: a round trip through both processes and
the coordinator's loop, begun at the step's start.  One look half a step later lost the step
whenever that took longer than half a step, as it often did at 0.1 s steps with 200 robots
(chronofleet.bench.execution's run B: 16,000 of 100,000 robot-steps held with no stalls at all);
a second look at 85 % gives the round trip most of the step and still commands the move before
the next step starts, when a robot makes it."""


class StepTicker:
    """One timer for every robot of a session: at the start of each coordinator step, tick them all.

    The clock comes from the announce replies and then from ``chronofleet/<fleet>/clock`` (kept in
    a one-slot ring and read once a step).  If the coordinator's epoch or step length changes
    (it restarted without its store and forgot the fleet), every robot announces itself again
    where it stands.  A step or two the timer could not handle in time (the process was starved
    for a moment) are still ticked, in order, so tracks stay dense; only the newest is published.
    After a longer gap (the process was stopped, SIGSTOP) the missed steps are not replayed: the
    robot stood still meanwhile, and driving them all at once on resuming would move it along
    its plan in no time at all, with its moves dated to steps at which it did not move.  It is
    simply late, and the release protocol copes with late robots.
    """

    MAX_CATCH_UP = 2

    def __init__(self, session: zenoh.Session, keys: Keys, log: EventLog | None = None):
        self.session = session
        self.keys = keys
        self.log = log or EventLog("warning", component="robot-client")
        self.epoch: float | None = None
        self.step_seconds: float | None = None
        self.last_step: int | None = None
        self.stats = TickerStats()
        self._clients: dict[str, RobotClient] = {}
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._clock_sub = session.declare_subscriber(keys.clock, zenoh.handlers.RingChannel(1))

    # -- membership and clock ---------------------------------------------------------------
    def add(self, client: RobotClient) -> None:
        with self._lock:
            self._clients[client.robot_id] = client

    def remove(self, client: RobotClient) -> None:
        with self._lock:
            self._clients.pop(client.robot_id, None)

    def adopt(self, epoch: float, step_seconds: float) -> bool:
        """Take the coordinator's clock; True if it differs from the one in use."""
        if step_seconds <= 0 or not math.isfinite(epoch):
            return False
        changed = self.epoch is not None and (epoch, step_seconds) != (self.epoch, self.step_seconds)
        if changed:
            self.stats.clock_changes += 1
            self.log.warning("clock-changed", old_epoch=self.epoch, epoch=epoch, step_seconds=step_seconds)
            self.last_step = None
        self.epoch, self.step_seconds = epoch, step_seconds
        return changed

    def current_step(self, now: float | None = None) -> int | None:
        if self.epoch is None or self.step_seconds is None:
            return None
        return max(0, math.floor(((time.time() if now is None else now) - self.epoch) / self.step_seconds))

    def _poll_clock(self) -> bool:
        sample = self._clock_sub.try_recv()
        if sample is None:
            return False
        try:
            clock = protocol.decode(Clock, sample.payload.to_bytes())
        except ProtocolError as err:
            self.log.warning("clock-rejected", reason=str(err))
            return False
        assert isinstance(clock, Clock)
        return self.adopt(clock.epoch, clock.step_seconds)

    # -- running ----------------------------------------------------------------------------
    def run(self, should_stop: Callable[[], bool] = lambda: False,
            on_step: Callable[[int], None] | None = None,
            before_step: Callable[[int | None], None] | None = None) -> None:
        """Tick until ``should_stop()`` (checked every step) or :meth:`close`; blocks the caller.

        ``on_step(s)`` runs after the robots handled step ``s``; ``before_step(s)`` runs before
        they read their drivers for it (for every step ticked, caught-up ones included), and
        ``before_step(None)`` before they read them to announce again: the moments a simulator
        records where its robots are before they are reported (robot_client/swarm_state.py).
        """
        while not should_stop() and not self._wake.is_set():
            if self._poll_clock():
                if before_step is not None:
                    before_step(None)
                self._reannounce_all()
            current = self.current_step()
            if current is None:
                self._wake.wait(0.05)
                continue
            if self.last_step is None or current > self.last_step:
                self._tick_steps(current, before_step)
                if on_step is not None:
                    on_step(current)
            assert self.epoch is not None and self.step_seconds is not None
            # later in the step, robots held back at the step's start look for releases again:
            # the robot they wait for reported at the same instant, so its release comes now
            for n, fraction in enumerate(LOOKS_AGAIN_AT):
                moment = self.epoch + (current + fraction) * self.step_seconds
                if self._wake.wait(max(0.0, moment - time.time())) or self.current_step() != current:
                    break
                with self._lock:
                    for client in list(self._clients.values()):
                        client.retry(current, last=n == len(LOOKS_AGAIN_AT) - 1)
            next_start = self.epoch + (current + 1) * self.step_seconds
            self._wake.wait(max(0.0, next_start - time.time()) + 0.001)

    def _tick_steps(self, current: int, before_step: Callable[[int | None], None] | None = None) -> None:
        behind = current - self.last_step - 1 if self.last_step is not None else 0
        first = current if self.last_step is None or behind > self.MAX_CATCH_UP else self.last_step + 1
        if self.last_step is not None:
            self.stats.missed_steps += current - self.last_step - 1
        began = time.perf_counter()
        with self._lock:
            clients = list(self._clients.values())
            for step in range(first, current + 1):
                if before_step is not None:
                    before_step(step)
                for client in clients:
                    client.tick(step, publish=step == current)
        busy = time.perf_counter() - began
        self.last_step = current
        self.stats.ticks += 1
        self.stats.busy_seconds += busy
        self.stats.max_busy_seconds = max(self.stats.max_busy_seconds, busy)

    def _reannounce_all(self) -> None:
        with self._lock:
            clients = list(self._clients.values())
        failures = announce_all(clients, timeout=2.0)
        for robot, err in failures.items():
            if err is not None:
                self.log.error("reannounce-failed", robot=robot, error=str(err))

    def start(self) -> threading.Thread:
        """Tick in a background thread (for embedding); :meth:`close` stops it."""
        if self._thread is None:
            self._thread = threading.Thread(target=self.run, name="chronofleet-ticker", daemon=True)
            self._thread.start()
        return self._thread

    def close(self) -> None:
        """Stop ticking (joins the background thread) and drop the clock subscription."""
        self._wake.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5)
        self._clock_sub.undeclare()


# -- one robot ------------------------------------------------------------------------------

@dataclass
class ClientCounters:
    progress_sent: int = 0
    plans_undecodable: int = 0
    tick_errors: int = 0
    announces: int = 0


@dataclass
class _Announcing:
    """An announce query in flight, given up on at ``expires`` (monotonic seconds)."""

    client: "RobotClient"
    replies: Any
    expires: float

    def poll(self, now: float) -> tuple[bool, AnnounceReply | None]:
        """(ended, the coordinator's answer): not ended yet, answered, or ended unanswered.

        Raises :class:`AnnounceError` for an error reply other than Zenoh's own time-out.
        """
        try:
            reply = self.replies.try_recv()
        except zenoh.ZError:  # "channel is empty and closed": the query ended without a reply
            return True, None
        if reply is None:
            return now >= self.expires, None
        return True, _decode_announce_reply(self.client.robot_id, reply)


class RobotClient:
    """One robot on the fleet: its announce, liveliness token, plan subscriber and progress publisher.

    Many clients may share one session and one :class:`StepTicker`.  Without a ticker the
    client makes its own (one thread, for a single embedded robot) when it starts.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, robot_id: str, driver: Driver, *,
                 ticker: StepTicker | None = None, log: EventLog | None = None):
        protocol.check_key_chunk(robot_id, "robot id")
        self.session = session
        self.keys = keys
        self.robot_id = robot_id
        self.driver = driver
        self.log = log or EventLog("warning", component="robot-client", robot=robot_id)
        self.follower = PlanFollower(robot_id, driver)
        self.counters = ClientCounters()
        self.accepted: AnnounceReply | None = None
        self.hung = False
        self._own_ticker = ticker is None
        self.ticker = ticker
        self._plans: Any = None
        self._releases: Any = None
        self._token: Any = None
        self._progress: Any = None
        self._querier: Any = None

    # -- joining ----------------------------------------------------------------------------
    def start(self, timeout: float = 10.0) -> AnnounceReply:
        """Announce (retrying while no coordinator answers, up to ``timeout`` s) and start ticking.

        Raises :class:`AnnounceRefused` if the coordinator says no, :class:`AnnounceError` if none
        answers in time.
        """
        if self.ticker is None:
            self.ticker = StepTicker(self.session, self.keys, self.log)
        err = announce_all([self], timeout=timeout).get(self.robot_id)
        if err is not None:
            if self._own_ticker:
                self.ticker.close()
                self.ticker = None
            raise err
        if self._own_ticker:
            self.ticker.start()
        assert self.accepted is not None
        return self.accepted

    def _send_announce(self, timeout: float) -> _Announcing:
        """Send the announce query (declaring the plan subscriber first, so no plan is missed).

        The query goes through a :class:`zenoh.Querier` declared once per robot: a router works
        out where a plain ``get`` goes anew for every query, in time that grows with the number
        of keys it knows (thousands of robots), while a querier's route is worked out once and
        kept, so asking again costs the router next to nothing.
        """
        if self._plans is None:
            self._plans = self.session.declare_subscriber(self.keys.robot(self.robot_id, "plan"),
                                                          zenoh.handlers.RingChannel(PLAN_RING))
            self._releases = self.session.declare_subscriber(self.keys.robot(self.robot_id, "release"),
                                                             zenoh.handlers.RingChannel(RELEASE_RING))
        node, heading = self.driver.position()
        if is_edge_position(node):
            raise AnnounceError(f"robot {self.robot_id} is on lane {node}: it must announce on a node")
        if self._token is None:
            # the coordinator takes an announce only from a robot whose token is there (no phantoms)
            self._token = self.session.liveliness().declare_token(self.keys.robot(self.robot_id, "alive"))
        if self._querier is None:
            self._querier = self.session.declare_querier(self.keys.robot(self.robot_id, "announce"),
                                                         timeout=ANNOUNCE_TRY_S)
        # One query waits as long as the querier lets it (ANNOUNCE_TRY_S), not a short try that
        # is sent again: the coordinator takes announces one after another, and once it has
        # taken a robot in, the answer is on its way; a robot that gave up on its query a moment
        # before lost that answer, asked again behind the others and was taken in a second time
        # (tries of 3 s doubling to 24 s, 5,000 robots: the coordinator had them all in after
        # 64 s, the robots had their answers after 85 s; on a loaded machine the re-asks
        # outgrew the answers and the robots never got in).  A query that Zenoh ends without an
        # answer is sent again a moment later (announce_all).
        self.counters.announces += 1
        hello = Announce(robot=self.robot_id, node=node, heading=heading)
        replies = self._querier.get(payload=encode(hello))
        return _Announcing(self, replies, time.monotonic() + min(timeout, ANNOUNCE_TRY_S))

    def _accept(self, reply: AnnounceReply) -> None:
        """The coordinator's answer: join (token, publisher, ticker) or raise the refusal."""
        node = self.driver.position()[0]
        assert self.ticker is not None
        if not reply.ok:
            self.ticker.remove(self)
            self._undeclare()
            raise AnnounceRefused(self.robot_id, node, reply.reason)
        if self.accepted is not None:
            # announcing again after the coordinator's clock changed: plans and steps of the old
            # clock mean nothing now
            self.follower.restart()
        self.accepted = reply
        self.follower.announced(reply.step)
        self.ticker.adopt(reply.epoch, reply.step_seconds)
        if self._token is None:
            self._token = self.session.liveliness().declare_token(self.keys.robot(self.robot_id, "alive"))
        if self._progress is None:
            self._progress = self.session.declare_publisher(self.keys.robot(self.robot_id, "progress"))
        self.ticker.add(self)
        self.log.info("announced", robot=self.robot_id, node=node, step=reply.step)

    # -- every step ---------------------------------------------------------------------
    def tick(self, step: int, publish: bool = True) -> None:
        """Handle step ``step``: take new plans, drive, record, and (if asked) publish progress."""
        try:
            self._take_plans()
            report = self.follower.step(step)
            if report is None or not publish or self.hung:
                return
            msg = Progress(robot=self.robot_id, step=report.step, node=report.node, heading=report.heading,
                           state=report.state, order_id=report.order_id, position=report.position,
                           plan_index=report.plan_index, released_index=report.released_index)
            self._progress.put(encode(msg))
            self.counters.progress_sent += 1
        except Exception as exc:  # one robot's bug must not stop the others on the ticker
            self.counters.tick_errors += 1
            if self.counters.tick_errors <= 3:
                self.log.error("tick-failed", robot=self.robot_id, step=step, error=repr(exc))

    def retry(self, step: int, last: bool = True) -> None:
        """Mid-step: take releases that came since the step began and drive on if now allowed
        (``last``: the step's last look, after which a robot still held back has lost the step)."""
        if self.hung:
            return
        try:
            self._take_plans()
            self.follower.retry(step, last=last)
        except Exception as exc:
            self.counters.tick_errors += 1
            if self.counters.tick_errors <= 3:
                self.log.error("retry-failed", robot=self.robot_id, step=step, error=repr(exc))

    def _take_plans(self) -> None:
        while self._plans is not None and (sample := self._plans.try_recv()) is not None:
            try:
                plan = protocol.decode(RobotPlan, sample.payload.to_bytes(), limit=PLAN_LIMIT)
            except ProtocolError as err:
                self.counters.plans_undecodable += 1
                self.log.warning("plan-rejected", robot=self.robot_id, reason=str(err))
                continue
            assert isinstance(plan, RobotPlan)
            self.follower.offer(plan)
        while self._releases is not None and (sample := self._releases.try_recv()) is not None:
            try:
                release = protocol.decode(Release, sample.payload.to_bytes())
            except ProtocolError as err:
                self.counters.plans_undecodable += 1
                self.log.warning("release-rejected", robot=self.robot_id, reason=str(err))
                continue
            assert isinstance(release, Release)
            self.follower.release(release.order_id, release.order_update_id, release.released_index)

    # -- faults and shutdown --------------------------------------------------------------
    def hang(self) -> None:
        """Fault injection: the robot's software freezes.  It stops driving and reporting, but
        its session and liveliness token stay, so only a progress timeout can notice."""
        self.hung = True
        self.follower.freeze()
        self.log.warning("hung", robot=self.robot_id)

    def close(self) -> None:
        """Leave the fleet: off the ticker, token withdrawn (the coordinator sees it go at once)."""
        if self.ticker is not None:
            self.ticker.remove(self)
            if self._own_ticker:
                self.ticker.close()
        self.driver.stop()
        self._undeclare()

    def _undeclare(self) -> None:
        for name in ("_token", "_progress", "_plans", "_releases", "_querier"):
            handle = getattr(self, name)
            if handle is not None:
                handle.undeclare()
                setattr(self, name, None)


def announce_all(clients: Iterable[RobotClient], timeout: float = 10.0,
                 retry_interval: float = 0.25, window: int = ANNOUNCE_WINDOW,
                 stop: Callable[[], bool] = lambda: False) -> dict[str, AnnounceError | None]:
    """Announce many robots, ``window`` queries in flight at a time, retrying unanswered ones.

    Returns each robot's outcome: None (accepted) or the error.  A refusal is final; silence
    (no coordinator yet, or it did not answer within a try) is retried until ``timeout``, or
    until ``stop()`` says to give up (the robots not in yet then end unanswered).

    Why a window, not every query at once: a coordinator (and the router in front of it) takes
    queries one after another, so with thousands sent together the last wait behind all the
    others, past their time-out, and are sent again behind the ones still queued: 5,000 robots
    in 8 processes then never got in (bench/results/execution-lorr-5000.md).  With a window each
    query waits only for the few ahead of it, and the next robot's query goes as soon as one is
    answered, so the whole fleet is in as fast as the coordinator answers.  Each robot joins as
    soon as its answer comes (``RobotClient._accept`` puts it on its ticker).
    """
    deadline = time.monotonic() + timeout
    to_send = deque(clients)
    again: deque[tuple[float, RobotClient]] = deque()  # unanswered: (when to ask again, robot)
    in_flight: list[_Announcing] = []
    outcome: dict[str, AnnounceError | None] = {}
    while to_send or again or in_flight:
        now = time.monotonic()
        if stop():
            deadline = now
        while again and again[0][0] <= now:
            to_send.append(again.popleft()[1])
        while to_send and len(in_flight) < window and now < deadline:
            client = to_send.popleft()
            try:
                in_flight.append(client._send_announce(max(0.1, deadline - now)))
            except AnnounceError as err:
                outcome[client.robot_id] = err
        still: list[_Announcing] = []
        for attempt in in_flight:
            robot = attempt.client.robot_id
            try:
                ended, reply = attempt.poll(now)
                if not ended:
                    still.append(attempt)
                elif reply is None:
                    again.append((now + retry_interval, attempt.client))
                else:
                    attempt.client._accept(reply)
                    outcome[robot] = None
            except AnnounceError as err:
                outcome[robot] = err
        in_flight = still
        if now >= deadline and not in_flight:
            for client in [*to_send, *(c for _, c in again)]:
                client._undeclare()
                outcome[client.robot_id] = AnnounceError(
                    f"robot {client.robot_id}: no coordinator answered on {client.keys.robot(client.robot_id, 'announce')} "
                    f"within {timeout:g} s (is it running, on this fleet, reachable at the endpoint?)")
            break
        if in_flight or to_send:
            time.sleep(0.002)
        elif again:
            time.sleep(max(0.0, min(again[0][0], deadline) - now))
    return outcome


ZENOH_TIMEOUT = b"Timeout"
"""The error reply Zenoh itself gives a query nobody answered within its timeout (eclipse-zenoh
1.10): a busy coordinator, not a refusal, so the announce is sent again until its own deadline."""


def _decode_announce_reply(robot: str, reply: Any) -> AnnounceReply | None:
    """The coordinator's decoded answer, None for Zenoh's own time-out (asked again)."""
    if reply.ok is None:
        raw = reply.err.payload.to_bytes() if reply.err else b""
        if raw == ZENOH_TIMEOUT:
            return None
        message = raw.decode("utf-8", "replace") if raw else "empty reply"
        raise AnnounceError(f"robot {robot}: the coordinator failed to handle the announce: {message}")
    try:
        answer = protocol.decode(AnnounceReply, reply.ok.payload.to_bytes())
    except ProtocolError as err:
        raise AnnounceError(f"robot {robot}: undecodable announce reply ({err})") from None
    assert isinstance(answer, AnnounceReply)
    return answer


def fetch_map(session: zenoh.Session, keys: Keys, timeout: float = 10.0) -> Graph:
    """The coordinator's map (``chronofleet/<fleet>/map``), waiting up to ``timeout`` s for it."""
    deadline = time.monotonic() + timeout
    while True:
        for reply in session.get(keys.map, timeout=max(0.1, min(2.0, deadline - time.monotonic()))):
            if reply.ok is not None:
                doc = protocol.decode_document(reply.ok.payload.to_bytes(), limit=MAP_LIMIT)
                return protocol.graph_from_document(doc)
        if time.monotonic() >= deadline:
            raise AnnounceError(f"no coordinator answered on {keys.map} within {timeout:g} s")
        time.sleep(0.25)
