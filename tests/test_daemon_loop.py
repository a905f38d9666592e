"""The daemon's event loop puts the wire first: messages that come while planning works are
handled, and their releases published, before the planning pass ends.

In-process (no subprocess, no network): a real :class:`Coordinator` with its real loop tasks
(``_plan_forever``, the bridge's ``_on_batch``), publishing into a list instead of a session.
The planning pass is made long on purpose (many slices, each of which blocks the loop for a
moment, as searches do); what is checked is the order of events, not how fast anything is.
"""

from __future__ import annotations

import asyncio
import time

import zenoh

from chronofleet.coordinator.daemon import WIRE_CHUNK, Coordinator, DaemonSettings
from chronofleet.coordinator.zenoh_io import Incoming
from chronofleet.files.logs import EventLog
from chronofleet.shared import protocol
from chronofleet.shared.graph import grid_from_passable
from chronofleet.shared.protocol import Announce, AnnounceReply, Keys, Progress, Release, TaskRequest, decode, encode

SLICES = 200  # slices in the long planning pass


def _coordinator() -> Coordinator:
    settings = DaemonSettings(step_seconds=3600.0)  # a frozen clock: every message is at step 3
    coordinator = Coordinator(grid_from_passable([[True] * 10], name="corridor"), Keys("loop"), zenoh.Config(),
                              settings, EventLog("error", component="test"))
    coordinator.epoch = time.time() - 3 * settings.step_seconds - 1.0
    fleet = coordinator.fleet
    ready, fleet.state.heuristic_ready = fleet.state.heuristic_ready, None  # tables made as planned, here
    for robot, node in (("a", "1,0"), ("b", "0,0")):
        fleet.set_alive(robot, True, 0)
        assert fleet.announce(robot, node, None, 0).ok
        fleet.progress(robot, 0, node, None, None, now=0)
    for task, goal, robot in (("ta", "8,0", "a"), ("tb", "7,0", "b")):
        fleet.submit(TaskRequest(id=task, goal=goal, robot=robot), 0)
        fleet.assign(0, coordinator.epoch, settings.step_seconds)
    fleet.state.heuristic_ready = ready
    for step in (1, 2, 3):
        fleet.extend_releases(step)
    b = fleet.robots["b"]
    assert fleet.gate.waits_for(b, b.released_index + 1) == {"a"}  # b waits until a has moved on
    return coordinator


def test_a_release_is_published_while_a_long_planning_pass_is_still_running():
    coordinator = _coordinator()
    published: list[tuple[str, bytes, int]] = []  # (key, payload, planning slices run by then)
    slices = 0

    def long_planning_pass(*args, **kwargs):
        nonlocal slices
        slices += 1
        time.sleep(0.002)  # a slice's searches hold the loop
        coordinator.fleet.state.more_to_assign = slices < SLICES
        return []

    coordinator.fleet.assign = long_planning_pass  # type: ignore[method-assign]
    coordinator._put = lambda key, payload: published.append((key, payload, slices))  # type: ignore[method-assign]

    async def scenario() -> None:
        planner = asyncio.create_task(coordinator._plan_forever())
        coordinator._planning_wanted.set()
        while slices < 5:  # the pass is under way
            await asyncio.sleep(0)
        report = Progress(robot="a", step=3, node="2,0", order_id="ta", plan_index=3,
                          released_index=coordinator.fleet.robots["a"].released_index)
        coordinator._on_batch([Incoming("progress", coordinator.keys.robot("a", "progress"), encode(report))])
        while slices < SLICES:
            await asyncio.sleep(0)
        await asyncio.sleep(0)
        planner.cancel()

    asyncio.run(scenario())
    releases = [(decode(Release, payload), at) for key, payload, at in published if key.endswith("/release")]
    assert [r.robot for r, _ in releases] == ["b"], published
    release, at_slice = releases[0]
    assert release.released_index > 3
    assert at_slice < SLICES / 2, f"the release waited for {at_slice} of {SLICES} planning slices"
    assert coordinator.release_latency.samples  # and it was timed, from the report's arrival


def test_what_someone_waits_for_is_handled_before_a_backlog_of_progress():
    """A task put (and likewise an announce, a liveliness token, a query) that arrives behind
    a backlog of progress reports is handled in the wire's next turn, before the backlog."""
    coordinator = _coordinator()
    coordinator.settings.wire_slice_s = 0.0  # one chunk a turn: the turns can be counted
    coordinator._put = lambda key, payload: None  # type: ignore[method-assign]
    key = coordinator.keys.robot("a", "progress")
    backlog = [Incoming("progress", key, encode(Progress(robot="a", step=3, node="1,0", order_id="ta")))
               for _ in range(3 * WIRE_CHUNK)]
    task = Incoming("task", coordinator.keys.tasks, encode(TaskRequest(id="late", goal="9,0")))

    async def scenario() -> None:
        coordinator._on_batch(backlog + [task])
        coordinator._drain()  # one turn of the wire
        assert "late" in coordinator.fleet.tasks
        assert len(coordinator._pending) == 3 * WIRE_CHUNK  # before any of the backlog
        while coordinator._pending:
            coordinator._drain()

    asyncio.run(scenario())


class _Query:
    """A Zenoh query as the daemon uses one: answered once in a ``with``, or dropped."""

    def __init__(self) -> None:
        self.replies: list[bytes] = []
        self.dropped = False

    def __enter__(self) -> "_Query":
        return self

    def __exit__(self, *exc: object) -> None:
        pass

    def reply(self, key: str, payload: bytes) -> None:
        self.replies.append(payload)

    def drop(self) -> None:
        self.dropped = True


def test_an_announce_its_robot_has_sent_again_is_dropped_and_only_the_newest_is_answered():
    """A robot asks again only once its query has ended unanswered, so an older announce of the
    same robot still queued has nobody waiting on it: answering it would only put off the answer
    someone waits for.  (Answering every stale query kept 4,140 of 5,000 robots out for 303 s.)"""
    coordinator = _coordinator()
    coordinator._put = lambda key, payload: None  # type: ignore[method-assign]
    coordinator.fleet.set_alive("c", True, 3)
    key, payload = coordinator.keys.robot("c", "announce"), encode(Announce(robot="c", node="9,0"))
    stale, newest = _Query(), _Query()

    async def scenario() -> None:
        coordinator._on_batch([Incoming("announce", key, payload, query=stale),
                               Incoming("announce", key, payload, query=newest)])
        coordinator._drain()

    asyncio.run(scenario())
    assert stale.dropped and not stale.replies
    assert len(newest.replies) == 1 and decode(AnnounceReply, newest.replies[0]).ok
    assert coordinator.superseded_announces == 1 and coordinator.status_document()["announces_superseded"] == 1


def test_a_planning_slice_shorter_than_the_rounds_own_passes_still_plans():
    """Before its first search a planning round passes over every robot (who is idle, which tasks
    may be tried, the nearest robot).  With a thousand robots that took longer than the 5 ms
    slice, and the slice's budget was checked before the first search: every slice ended having
    planned nothing, and the next began the same way, a busy loop (1,000 robots on LoRR's map:
    0 plans in 40 steps at 0.94 of a core).  The budget counts from the first search, and a slice
    plans at least one task, so a coordinator with accepted tasks and free robots always plans."""
    settings = DaemonSettings(step_seconds=3600.0, planning_slice_s=0.0)  # any pass is over budget
    coordinator = Coordinator(grid_from_passable([[True] * 5] * 5, name="open"), Keys("slice"), zenoh.Config(),
                              settings, EventLog("error", component="test"))
    coordinator.epoch = time.time() - 3 * settings.step_seconds - 1.0
    fleet = coordinator.fleet
    fleet.state.heuristic_ready = None  # tables made as planned, here
    fleet.set_alive("r", True, 3)
    assert fleet.announce("r", "0,0", None, 3).ok
    fleet.progress("r", 3, "0,0", None, None, now=3)
    published: list[str] = []
    coordinator._put = lambda key, payload: published.append(key)  # type: ignore[method-assign]

    async def scenario() -> None:
        planner = asyncio.create_task(coordinator._plan_forever())
        coordinator._on_batch([Incoming("task", coordinator.keys.tasks, encode(TaskRequest(id="t", goal="4,4")))])
        for _ in range(1000):
            await asyncio.sleep(0)
            if fleet.tasks["t"].state == "planned":
                break
        planner.cancel()

    asyncio.run(scenario())
    assert fleet.tasks["t"].state == "planned"
    assert coordinator.keys.robot("r", "plan") in published


def test_the_status_summary_leaves_out_the_per_robot_map_but_keeps_the_count():
    """``status?robots=none`` (``Keys.status_summary``): what a tool polling the status every
    second needs, at a cost that does not grow with the fleet (the per-robot map of 5,000 robots
    held the loop for tens of milliseconds a query)."""
    coordinator = _coordinator()

    class Parameters(dict):
        pass

    full, summary = _Query(), _Query()
    summary.parameters = Parameters(robots="none")  # type: ignore[attr-defined]
    for query in (full, summary):
        coordinator._on_status(Incoming("status", coordinator.keys.status, b"", query=query))
    full_doc, summary_doc = (protocol.decode_document(q.replies[0]) for q in (full, summary))
    assert set(full_doc["robots"]) == {"a", "b"} and full_doc["robot_count"] == 2
    assert summary_doc["robots"] == {} and summary_doc["robot_count"] == 2
    assert summary_doc["tasks"] == full_doc["tasks"] and summary_doc["step"] == full_doc["step"]
    assert coordinator.keys.status_summary == coordinator.keys.status + "?robots=none"


def test_a_driving_robots_report_goes_before_idle_robots_reports_of_which_only_the_newest_waits():
    """At 1 s steps every robot reports at the same moment, and most are idle: their reports only
    say they are still there.  The report of a robot that drives (which may let the robots behind
    it go on) is handled first, not behind the whole burst; and of an idle robot only its newest
    report waits once its older one has waited half a step (with 5,000 robots on a starved machine
    the idle reports queued for 20 s, came stale and made robots count as silent)."""
    coordinator = _coordinator()
    coordinator.settings.wire_slice_s = 0.0  # one chunk a turn: the turns can be counted
    coordinator._put = lambda key, payload: None  # type: ignore[method-assign]
    fleet = coordinator.fleet
    fleet.set_alive("c", True, 3)
    assert fleet.announce("c", "9,0", None, 3).ok and fleet.robots["c"].task is None
    idle = [Incoming("progress", coordinator.keys.robot("c", "progress"),
                     encode(Progress(robot="c", step=3, node="9,0"))) for _ in range(3 * WIRE_CHUNK)]
    for i, item in enumerate(idle):  # the loop is a backlog behind: these came a second apart
        item.received -= (len(idle) - i) * coordinator.settings.step_seconds
    a = fleet.robots["a"]
    driving = Incoming("progress", coordinator.keys.robot("a", "progress"),
                       encode(Progress(robot="a", step=3, node="2,0", order_id="ta", plan_index=3,
                                       released_index=a.released_index)))

    async def scenario() -> None:
        coordinator._on_batch(idle + [driving])
        coordinator._drain()  # one turn of the wire
        assert a.progress_index == 3 and list(coordinator._idle_reports) == ["c"]
        assert coordinator._idle_reports["c"] == [idle[-1]] and coordinator.superseded_reports == len(idle) - 1
        coordinator._drain()
        assert not coordinator._idle_reports and fleet.robots["c"].reporting
        assert coordinator.status_document()["reports_superseded"] == len(idle) - 1

    asyncio.run(scenario())


def test_on_a_small_map_a_new_goals_table_is_made_in_the_planning_slice_not_in_the_worker(monkeypatch):
    """A cost-to-go table of a small state space (warehouse-large: 5,640 states, 0.3 ms) is made on
    the loop when planning first needs it, so a new task is planned in the first slice; a large
    one (the League of Robot Runners' warehouses) waits for the worker thread, and assignment
    passes over the task until it is there."""
    from chronofleet.coordinator import daemon

    def first_slice_plans() -> bool:
        settings = DaemonSettings(step_seconds=3600.0)
        coordinator = Coordinator(grid_from_passable([[True] * 10], name="corridor"), Keys("tables"),
                                  zenoh.Config(), settings, EventLog("error", component="test"))
        fleet = coordinator.fleet
        fleet.set_alive("a", True, 0)
        assert fleet.announce("a", "0,0", None, 0).ok
        fleet.progress("a", 0, "0,0", None, None, now=0)
        fleet.submit(TaskRequest(id="t", goal="6,0"), 0)
        out = fleet.assign(0, time.time(), settings.step_seconds, budget_s=settings.planning_slice_s)
        return any(isinstance(m, protocol.TaskStatus) and m.state == "planned" for m in out)

    assert first_slice_plans()
    monkeypatch.setattr(daemon, "WORKER_TABLES_FROM_STATES", 0)  # every exact table in the worker
    assert not first_slice_plans()
    # where the fleet searches with the grid bound (large grids), a table is the bound (1-2 ms):
    # made in the slice, never waited for (waiting let 500 queued tasks through 4 tables at a
    # time at 5,000 robots, while evicted tables made ready tasks wait again)
    from chronofleet.shared.fleet import state

    monkeypatch.setattr(state, "GRID_BOUND_STATES", 0)
    assert first_slice_plans()


def test_on_a_grid_bound_map_the_worker_makes_a_new_tasks_table_ahead_and_planning_takes_it(monkeypatch):
    """Where the fleet searches with the grid bound, a new task's table is made in the worker
    (on the other core) and taken, the same table, when planning asks for it; a goal nobody asked
    the worker about is made on the loop as before."""
    from chronofleet.coordinator import daemon
    from chronofleet.shared.fleet import state

    monkeypatch.setattr(state, "GRID_BOUND_STATES", 0)
    monkeypatch.setattr(daemon, "WORKER_TABLES_FROM_STATES", 0)
    settings = DaemonSettings(step_seconds=3600.0)
    coordinator = Coordinator(grid_from_passable([[True] * 10, [True] * 10], name="two-rows"), Keys("ahead"),
                              zenoh.Config(), settings, EventLog("error", component="test"))
    fleet, space = coordinator.fleet, coordinator.fleet.space
    assert space.lower_bound is not None and space.made_elsewhere is not None
    assert fleet.state.heuristic_ready is None  # nobody waits for the worker: it only works ahead
    fleet.set_alive("a", True, 0)
    assert fleet.announce("a", "0,0", None, 0).ok
    fleet.progress("a", 0, "0,0", None, None, now=0)
    goal = fleet.state.index("6,1")
    coordinator._make_ahead([goal])
    coordinator._made_ahead[goal][0].result(timeout=10)  # the worker has made it
    fleet.submit(TaskRequest(id="t", goal="6,1"), 0)
    out = fleet.assign(0, time.time(), settings.step_seconds)
    assert any(isinstance(m, protocol.TaskStatus) and m.state == "planned" for m in out)
    assert coordinator.tables_ahead == {"asked": 1, "taken": 1, "not_begun": 0} and not coordinator._made_ahead
    assert (space.cost_to_go(goal) == space.lower_bound.cost_to_go(goal)).all()
    other = fleet.state.index("9,0")
    assert (space.cost_to_go(other) == space.lower_bound.cost_to_go(other)).all()  # made on the loop
    assert coordinator.tables_ahead["taken"] == 1
    coordinator._heuristics.shutdown(wait=True)


def test_a_new_task_is_planned_with_the_messages_that_brought_it_not_after_the_backlog():
    """The chunk of messages that accepted a task runs one planning slice itself, once its own
    releases are out: the task's plan is published before the rest of a backlog of progress is
    handled (it used to wait for the planning task's next turn, behind the backlog and the
    tick's phases)."""
    coordinator = _coordinator()
    coordinator.settings.wire_slice_s = 0.0  # one chunk a turn
    fleet = coordinator.fleet
    fleet.set_alive("c", True, 0)
    assert fleet.announce("c", "9,0", None, 0).ok
    fleet.progress("c", 3, "9,0", None, None, now=3)
    published: list[str] = []
    coordinator._put = lambda key, payload: published.append(key)  # type: ignore[method-assign]
    key = coordinator.keys.robot("a", "progress")
    backlog = [Incoming("progress", key, encode(Progress(robot="a", step=3, node="1,0", order_id="ta")))
               for _ in range(3 * WIRE_CHUNK)]
    task = Incoming("task", coordinator.keys.tasks, encode(TaskRequest(id="new", goal="9,0", robot="c")))

    async def scenario() -> None:
        coordinator._on_batch(backlog + [task])
        coordinator._drain()  # one turn of the wire: the task (it goes first), nothing of the backlog yet
        assert fleet.tasks["new"].state == "planned"
        assert coordinator.keys.robot("c", "plan") in published
        assert len(coordinator._pending) == 3 * WIRE_CHUNK
        while coordinator._pending:
            coordinator._drain()

    asyncio.run(scenario())


def test_idle_robots_reports_get_a_short_turn_while_planning_waits():
    """Idle robots' reports only say a robot is still there: while planning has work waiting they
    get a turn of ``idle_slice_s``, not the wire's full turn (with 5,000 robots reporting every
    second, full turns of them held planning to a tenth of the loop); with nothing to plan they
    get the full turn."""
    coordinator = _coordinator()
    coordinator.settings.wire_slice_s = 60.0  # a full turn would take the whole backlog
    coordinator.settings.idle_slice_s = 0.0  # and a short one a single chunk
    coordinator._put = lambda key, payload: None  # type: ignore[method-assign]
    # robots without an order wait in that line (these are unknown to the fleet: refused, cheaply)
    idle = [Incoming("progress", coordinator.keys.robot(f"u{i}", "progress"),
                     encode(Progress(robot=f"u{i}", step=3, node="9,0"))) for i in range(3 * WIRE_CHUNK)]

    async def scenario() -> None:
        coordinator._on_batch(idle)
        coordinator._planning_wanted.set()  # a task to plan, say
        coordinator._drain()
        assert len(coordinator._idle_reports) == 2 * WIRE_CHUNK  # one chunk, then planning's turn
        coordinator._planning_wanted.clear()
        coordinator._drain()
        assert not coordinator._idle_reports  # nothing to plan: the rest in one turn

    asyncio.run(scenario())


# -- the fast lane: progress that releases someone is never in line behind the rest --------

def _report_of_a(coordinator: Coordinator, received: float | None = None) -> Incoming:
    report = Progress(robot="a", step=3, node="2,0", order_id="ta", plan_index=3,
                      released_index=coordinator.fleet.robots["a"].released_index)
    item = Incoming("progress", coordinator.keys.robot("a", "progress"), encode(report))
    if received is not None:
        item.received = received
    return item


def test_the_fast_lane_takes_the_progress_of_robots_that_others_wait_for_and_nothing_else():
    coordinator = _coordinator()
    coordinator._refresh_fast_lane()
    lane = coordinator.fast_lane
    assert lane.keys == {coordinator.keys.robot("a", "progress")}  # b waits for a; nobody for b
    b_report = Incoming("progress", coordinator.keys.robot("b", "progress"),
                        encode(Progress(robot="b", step=3, node="0,0", order_id="tb")))
    assert not lane.offer(b_report)
    assert lane.offer(_report_of_a(coordinator))
    assert [item.key for item in lane.take()] == [coordinator.keys.robot("a", "progress")]
    assert not lane.items


def test_a_fast_lane_report_is_served_after_the_try_under_way_and_the_slice_goes_on():
    """The bridge thread puts a waited-for robot's report in the fast lane while a planning
    slice runs; after the try under way (not at the slice's end) the release it unlocks is
    published, and then the slice goes on with the rest of its budget."""
    coordinator = _coordinator()
    coordinator.settings.planning_slice_s = 60.0  # only the interrupt can end the slice early
    coordinator._refresh_fast_lane()
    published: list[tuple[str, int]] = []  # (key, tries made by then)
    tries = 0

    def slice_of_many_tries(*args, interrupt=None, **kwargs):
        nonlocal tries
        while tries < SLICES:
            tries += 1
            time.sleep(0.001)  # a search holds the loop
            if tries == 5:  # meanwhile, on the bridge thread:
                assert coordinator.fast_lane.offer(_report_of_a(coordinator))
            if interrupt is not None and interrupt():
                break
        coordinator.fleet.state.more_to_assign = tries < SLICES
        return []

    coordinator.fleet.assign = slice_of_many_tries  # type: ignore[method-assign]
    coordinator._put = lambda key, payload: published.append((key, tries))  # type: ignore[method-assign]

    async def one_slice() -> bool:
        return coordinator._plan_slice()

    assert not asyncio.run(one_slice())  # the slice went on to the end of the pass
    assert tries == SLICES
    releases = [(key, at) for key, at in published if key.endswith("/release")]
    assert releases == [(coordinator.keys.robot("b", "release"), 5)], published
    assert not coordinator.fast_lane.items
    assert coordinator.release_latency.samples


def test_an_older_report_still_in_line_behind_a_fast_lane_report_is_passed_over_not_refused():
    coordinator = _coordinator()
    coordinator._put = lambda key, payload: None  # type: ignore[method-assign]
    coordinator._refresh_fast_lane()
    older = _report_of_a(coordinator, received=time.perf_counter())
    newer = _report_of_a(coordinator)
    assert coordinator.fast_lane.offer(newer)
    coordinator._serve_fast_lane()
    rejected_before = dict(coordinator.fleet.state.counters.rejected)

    async def scenario() -> None:
        coordinator._on_batch([older])
        coordinator._drain()

    asyncio.run(scenario())
    assert coordinator.superseded_reports == 1
    assert coordinator.fleet.state.counters.rejected == rejected_before  # not counted as stale
