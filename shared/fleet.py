"""The coordinator's brain, without any I/O: robots, tasks and the live reservation table.

The daemon (``coordinator/daemon.py``) feeds a :class:`Fleet` what arrives over Zenoh, with the
current step of its clock, and publishes the messages it returns.  Keeping this logic pure
makes every rule here testable in microseconds, and the daemon a thin shell.

Rules
-----
* **Announce.** A robot says where it is; it is reserved (parked) on that node from now on.  An
  unknown node, or a node another robot holds now or later, is refused with the reason.
* **Tasks.** A task names a goal and optionally a robot.  It is checked (duplicate id, unknown
  goal or robot, goal unreachable) and, if good, accepted and queued by priority (higher first),
  then arrival.  A queued task gets the robot it names when that robot is idle, otherwise the
  idle robot with the cheapest route to the goal.
* **Planning.** The robot is planned from its parked node, ``lead_steps`` after now (time for
  the plan to reach it), against everything else in the table, with the single-robot search of
  the paper's method.  Its path is reserved, and it parks on the goal.
* **Moving aside.** If the goal is the parking spot of an idle robot, or the search fails while
  idle robots stand on the route, those robots are first sent to the nearest free nodes.
* **Releases.** Plans are made with no following (``gap=1``) and released step by step: a robot
  may drive on to a node or lane once every robot planned there earlier has driven past it
  (:meth:`Fleet.may_enter`), so late robots never collide (docs/planning.md).
* **Completion.** A robot's progress at the end of its plan finishes the task; the robot is idle
  again and the next queued task may take it (lifelong operation).
* **Silence.** A robot without progress for the timeout is given no new task.
* **The past is forgotten**: reservations older than ``history_steps`` are dropped, but never
  before the robot that holds them has driven them.
"""

from __future__ import annotations

import itertools
import time
from collections import deque
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any, Callable

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from shared.costs import CostModel
from shared.graph import Graph
from shared.planners.safe_interval_search import plan_robot
from shared.protocol import AnnounceReply, Message, Release, RobotPlan, TaskRequest, TaskStatus
from shared.reservations import ReservationConflict, ReservationTable, TimedPath
from shared.search_space import INF

ASIDE_PREFIX = "aside-"
"""Order ids of the internal move-aside orders."""

PACE_SMOOTHING = 0.1
"""Weight of the newest chance in a robot's pace (a moving average over about ten chances)."""
SLOW_PACE = 0.7
"""A robot that takes fewer than this share of its chances to move is planned at its pace."""
MAX_DWELL = 8
"""At most this many steps of standing are planned before each move of a slow robot."""
FUTURE_STEPS = 2
"""A progress report may name a step at most this far ahead of the coordinator's clock (clocks
drift a little; a report from further ahead is a lie)."""
STALE_STEPS = 30
"""A progress report for a step this far behind the coordinator's clock is old news: ignored."""
IMPLAUSIBLE_LIMIT = 5
"""This many implausible progress reports in a row and the robot is taken for silent (given no
task, and stranded like a lost robot if it was driving)."""


@dataclass
class RobotRecord:
    """What the coordinator knows of one robot."""

    id: str
    node: str
    heading: float | None = None
    task: str | None = None          # task (or move-aside order) it is executing
    order_update: int = 0
    plan_start: int = 0
    plan: list[str] = field(default_factory=list)
    alive: bool = True
    last_progress_step: int = -1
    progress_index: int = 0          # index of ``plan`` the robot has reached
    released_index: int = -1         # index of ``plan`` it may drive up to
    silent: bool = False             # executing, but no progress for longer than the timeout
    stranded: bool = False           # lost mid-plan: held where it may be, others routed around
    lost_since: int = -1             # step its token vanished (-1: it is there)
    pace: float = 1.0                # share of its chances to move that it took (moving average)
    pace_step: int = -1              # last step that counted for ``pace``
    implausible: int = 0             # steps in a row with only implausible progress reports
    implausible_step: int = -1       # the last step an implausible report counted for
    located: bool = True             # False: another robot stands where it was last known; it must announce
    reporting: bool = True           # it has reported progress since it announced

    @property
    def available(self) -> bool:
        """May be given a task: its token is there, it answers (it has since it announced), and we
        know where it is."""
        return self.alive and not self.silent and self.located and self.reporting

    @property
    def idle(self) -> bool:
        return self.task is None

    @property
    def arrival_step(self) -> int:
        return self.plan_start + len(self.plan) - 1 if self.plan else -1


@dataclass
class TaskRecord:
    """One task and where it is in its life: accepted -> planned -> active -> done (or failed)."""

    id: str
    goal: str
    robot: str | None
    priority: int
    state: str
    reason: str = ""
    assigned: str | None = None
    accepted_step: int = 0
    planned_arrival: int | None = None
    attempts: int = 0
    sequence: int = 0
    last_attempt_step: int = -1      # a task that could not be planned is tried again next step
    next_attempt_step: int = 0       # ... or later, after repeated failures (Fleet.retry_backoff_steps)
    waiting_for: str | None = None   # a busy robot that will park on the goal and must leave it first


@dataclass
class FleetCounters:
    """Counts for the status queryable."""

    rejected: dict[str, int] = field(default_factory=dict)
    tasks_done: int = 0
    plans_sent: int = 0
    aside_moves: int = 0
    stranded: int = 0
    retimed: int = 0

    def reject(self, reason_code: str) -> None:
        self.rejected[reason_code] = self.rejected.get(reason_code, 0) + 1


class Fleet:
    """Robots, tasks and the reservation table of one fleet on one map."""

    def __init__(self, graph: Graph, cost_model: CostModel | None = None, *, lead_steps: int = 2,
                 history_steps: int = 32, max_plan_attempts: int = 100, gap: int = 1,
                 expansion_budget: int = 30_000, strand_after_steps: int = 100, replan_delay_steps: int = 0,
                 retry_backoff_steps: int = 1, require_presence: bool = False):
        self.graph = graph
        self.compiled = graph.compile()
        self.space = self.compiled.search_space(cost_model or CostModel())
        self.table = ReservationTable(self.compiled, gap=gap)
        self.lead_steps = lead_steps
        self.history_steps = history_steps
        self.max_plan_attempts = max_plan_attempts
        # a live coordinator retries a failed search every step, so each try is kept short:
        # a failing search must not hold up everything else on the event loop for long
        self.expansion_budget = expansion_budget
        self.strand_after_steps = strand_after_steps
        self.replan_delay_steps = replan_delay_steps  # 0: never
        # a failed search is tried again after 1, 2, 4, ... steps, at most this many: searches
        # that fail (each a full expansion budget) must not crowd out those that would succeed
        self.retry_backoff_steps = retry_backoff_steps
        self.robots: dict[str, RobotRecord] = {}
        self.tasks: dict[str, TaskRecord] = {}
        self.queue: list[str] = []
        self.counters = FleetCounters()
        self._sequence = itertools.count()
        self._aside_ids = itertools.count(1)
        self.dirty_tasks: set[str] = set()
        self.dirty_robots: set[str] = set()
        self._position_cache: dict[str, tuple[tuple[int, int], list[int]]] = {}
        self.more_to_assign = False
        self.last_failure = ""
        self.restore_problems: list[str] = []
        self._recent: dict[str, dict[int, str]] = {}  # robot -> step -> position, of replaced plans
        self._strand_retry: dict[str, int] = {}
        self._state_cache: dict[tuple[str, float | None], int] = {}
        self._retime_retry: dict[str, int] = {}
        self.newly_stranded: list[str] = []  # for the shell to log; it empties the list
        self.outbox: list[Message] = []  # messages of calls that answer something else (announce); the shell sends them
        self.events: list[tuple[str, dict[str, Any]]] = []  # (event, fields) for the shell to log; it empties it
        # presence, as the daemon sees it (tests of the pure logic may leave it off): an announce
        # counts only from a robot whose liveliness token is there, and a robot gets a task only
        # once it has reported progress since it announced (no phantoms, no robot that never reports)
        self.require_presence = require_presence
        self.tokens: set[str] = set()  # robots whose liveliness token is present now
        self._claims: dict[int, tuple[str, int]] = {}  # node -> (robot, step): said it is there, others not yet routed off
        self._components = _strong_components(self.compiled)

    # -- helpers ------------------------------------------------------------------------
    def _index(self, node: str) -> int:
        return self.compiled.node_index[node]

    def _status(self, task: TaskRecord) -> TaskStatus:
        self.dirty_tasks.add(task.id)
        return TaskStatus(task_id=task.id, state=task.state, reason=task.reason, robot=task.assigned,
                          goal=task.goal, planned_arrival_step=task.planned_arrival)

    # -- robots -------------------------------------------------------------------------
    def announce(self, robot: str, node: str, heading: float | None, step: int) -> AnnounceReply:
        """A robot says where it is: that is a fact to plan around, not a request.

        It is held on that node from now on, whatever the table planned there: every robot
        planned to pass is routed around it (or held back by the release gate until it can be),
        and a task it was executing goes back to the queue (it lost its plan).  Refused only
        when it cannot be true or cannot be trusted: an unknown node, no liveliness token (a
        phantom), or another robot that answers and says it stands on that very node.
        """
        if node not in self.graph:
            self.counters.reject("unknown-node")
            return AnnounceReply(robot=robot, ok=False, reason=f"node {node!r} is not on map {self.graph.name!r}")
        if self.require_presence and robot not in self.tokens:
            self.counters.reject("no-token")
            return AnnounceReply(robot=robot, ok=False, reason=(
                f"robot {robot} has no liveliness token ({robot}/alive): declare it before announcing"))
        n = self._index(node)
        park = self.table.parked_by_other(n, robot)
        if park is not None:
            other = self.robots.get(park[1])
            if other is not None and other.alive and not other.silent and other.located and not other.stranded \
                    and other.node == node:
                self.counters.reject("node-contradiction")
                return AnnounceReply(robot=robot, ok=False, reason=(
                    f"robot {other.id} reports that it stands on {node}; two robots cannot stand on one node: "
                    f"check both robots' localisation"))
        record = self.robots.get(robot)
        if record is None:
            record = self.robots[robot] = RobotRecord(robot, node, heading)
        elif record.task is not None:
            # it comes back mid-order (its own restart): its plan is gone, plan its task again from here
            self.outbox += self._hand_back_task(record, failed=f"robot {robot} restarted while executing it",
                                                requeued=f"robot {robot} restarted; planned again")
            record.task = None
        self._remember(record, step)
        self.table.release(robot)
        self._place(record, n, step)
        record.heading, record.alive = heading, True
        record.stranded, record.silent, record.located, record.implausible = False, False, True, 0
        record.reporting = not self.require_presence  # no task before its first report: one that never reports gets none
        record.last_progress_step = step
        return AnnounceReply(robot=robot, ok=True)

    def _place(self, record: RobotRecord, n: int, step: int) -> None:
        """``record`` stands on node ``n`` from ``step`` on, idle: park it there by claim.

        Another robot parked or holding there is known not to be there (it would have been a
        contradiction): it keeps its other holds, but where it is is unknown until it announces.
        Robots planned through ``n`` are routed around it now if they can be, later otherwise.
        """
        other = self.table.free_node(n) if self.table.parked_by_other(n, record.id) else None
        if other is not None and other in self.robots:
            b = self.robots[other]
            if b.task is not None and b.plan and b.progress_index < len(b.plan) - 1:
                pass  # its plan ends there but it has not arrived: routed off like any robot planned through
            else:
                b.located = False  # it was said to stand there, and another robot does
                self.events.append(("robot-displaced", {"robot": other, "node": self.compiled.node_ids[n],
                                                        "by": record.id}))
            self.dirty_robots.add(other)
        self.table.claim(record.id, n, step)
        record.node = self.compiled.node_ids[n]
        record.plan, record.plan_start = [record.node], step
        record.progress_index, record.released_index = 0, -1
        record.order_update += 1
        self.dirty_robots.add(record.id)
        if self._planned_through(n, step, record.id):
            self._claims[n] = (record.id, step)

    def _claiming(self, robot: str) -> bool:
        """Does ``robot`` stand on a node it claimed that others are still planned through?"""
        return any(claimer == robot for claimer, _ in self._claims.values())

    def _planned_through(self, n: int, step: int, robot: str) -> list[str]:
        """Robots other than ``robot`` planned to be on node ``n`` at ``step`` or later (or next to
        it), or planned there earlier but not there yet (late)."""
        gap = self.table.gap
        return sorted({other for t, other in self.table.node_steps.get(n, {}).items()
                       if other != robot and (t + gap >= step or self._progress_step(other) <= t)})

    def route_off_claims(self, step: int, epoch: float, step_seconds: float) -> list[Message]:
        """Give every robot planned through a node that a robot claimed (it said it stands there)
        a plan that avoids it.

        Each such robot keeps what it was already released for and is planned again from there;
        the node is parked for the claimer, so the search avoids it.  One that cannot be routed
        now is held back by the release gate (:meth:`may_enter`) and tried again next step; the
        claimer gets no order meanwhile (its plan would put the late robot first again), except
        to step aside for a late robot boxed in behind it (:meth:`_step_aside_for`).  A robot
        still held back after ``strand_after_steps`` gives its task back, so that the task is
        done by another robot or fails with the reason.  The claim ends when nobody is planned
        through the node any more, or when the claimer has driven off it.
        """
        out: list[Message] = []
        for n, (claimer, since) in list(self._claims.items()):
            holder = self.robots.get(claimer)
            if holder is None or holder.node != self.compiled.node_ids[n]:
                del self._claims[n]  # the claimer has driven off (or announced elsewhere)
                continue
            pending = False
            for rid in self._planned_through(n, since, claimer):
                r = self.robots.get(rid)
                if r is None or r.task is None or not r.plan or r.stranded:
                    pending = True
                    continue
                messages = self._route_off(r, n, claimer, step, epoch, step_seconds)
                if messages is None and self._planned_through(n, since, claimer) == [r.id]:
                    messages = self._step_aside_for(r, n, step, epoch, step_seconds)
                if messages is None:
                    pending = True
                    if step - since >= self.strand_after_steps:
                        where = self.compiled.node_ids[n]
                        out += self._hand_back_task(
                            r, failed=f"robot {r.id} is boxed in behind robot {claimer}, which stands on {where}",
                            requeued=f"robot {r.id} is boxed in behind robot {claimer} on {where}; planned again")
                else:
                    out += messages
            if not pending and not self._planned_through(n, since, claimer):
                del self._claims[n]
        return out

    def _step_aside_for(self, r: RobotRecord, n: int, step: int, epoch: float,
                        step_seconds: float) -> list[Message] | None:
        """The claimer of ``n`` moves aside and ``r``, the one late robot planned through ``n``,
        goes on after it: all of it or nothing.

        For a late robot boxed in behind the robot that claimed its way (a corridor): it cannot
        be routed off, and the claimer must not move while it is planned through.  So, in one
        go: ``r`` keeps what it was released for and lets the rest of its old plan go, the
        claimer is sent to a free spot off ``r``'s way, and ``r`` is planned again from its
        release, through ``n`` after the claimer has left it.  The claim (and the gate) stays
        until the claimer has driven off ``n``.
        """
        claimer, since = self._claims[n]
        c = self.robots.get(claimer)
        if c is None or not c.idle or not c.available:
            return None
        saved_table = {x.id: self.table.snapshot(x.id) for x in (c, r)}
        saved_records = {x.id: replace(x) for x in (c, r)}
        index = self._node_frontier(r)
        V = self.compiled.node_count
        way = {p if p < V else int(self.compiled.edge_target[p - V]) for p in self._positions(r)[index:]}
        aside = names = None
        del self._claims[n]  # lets the claimer be planned; put back below either way
        try:
            self.table.truncate(r.id, r.plan_start + index)
            spot = self._free_spot(n, step, avoid=way | {n})
            if spot is not None:
                aside = self._plan_robot(c, f"{ASIDE_PREFIX}{next(self._aside_ids)}", spot, step, epoch, step_seconds)
            if aside is not None:
                names = self._continue_plan(r, index, step)
        except ReservationConflict:
            names = None
        self._claims[n] = (claimer, since)
        if aside is None or names is None:
            self._undo(saved_table)
            for x in (c, r):
                for f in fields(x):
                    setattr(x, f.name, getattr(saved_records[x.id], f.name))
            return None
        r.plan = names
        r.order_update += 1
        self.dirty_robots.add(r.id)
        self.counters.plans_sent += 1
        self.counters.aside_moves += 1
        return [aside, RobotPlan.from_path(r.id, r.task or "", r.order_update, r.plan_start, names, epoch,
                                           step_seconds, released_index=r.released_index)]

    def _route_off(self, r: RobotRecord, n: int, claimer: str, step: int, epoch: float,
                   step_seconds: float) -> list[Message] | None:
        """An order update for ``r`` that avoids node ``n`` (claimed by ``claimer``), or None."""
        saved = self.table.snapshot(r.id)
        index = self._node_frontier(r)
        goal = None
        if self._index(r.plan[-1]) == n:
            goal = self._free_spot(self._positions(r)[index], step, avoid={n})
            if goal is None:
                return None
        try:
            self.table.truncate(r.id, r.plan_start + index)
            names = self._continue_plan(r, index, step, goal=goal)
        except ReservationConflict:  # what it is released for already runs into the node
            names = None
        if names is None:
            self.table.put_back(r.id, *saved)
            return None
        r.plan = names
        r.order_update += 1
        self.dirty_robots.add(r.id)
        self.counters.plans_sent += 1
        messages: list[Message] = [RobotPlan.from_path(r.id, r.task or "", r.order_update, r.plan_start, names,
                                                       epoch, step_seconds, released_index=r.released_index)]
        if goal is not None:
            why = f"its goal is where robot {claimer} stands"
            messages += self._hand_back_task(r, failed=f"robot {r.id} cannot reach it: {why}",
                                             requeued=f"{why}; planned again")
        return messages

    def silent_robots(self, step: int, timeout_steps: int) -> list[str]:
        """Mark robots (busy or idle) that sent no progress for ``timeout_steps`` steps.

        A hung robot keeps its liveliness token, so only this notices it.  A silent robot gets no
        new task; its reservations stay, so nobody drives into where it may still be.  Returns
        the robots newly marked.
        """
        newly = []
        for r in self.robots.values():
            if r.alive and not r.silent and r.last_progress_step >= 0 and step - r.last_progress_step > timeout_steps:
                r.silent = True
                self.dirty_robots.add(r.id)
                newly.append(r.id)
        return newly

    def set_alive(self, robot: str, alive: bool, step: int) -> None:
        """The robot's liveliness token appeared or vanished at ``step``."""
        if alive:
            self.tokens.add(robot)
        else:
            self.tokens.discard(robot)
        record = self.robots.get(robot)
        if record is not None and record.alive != alive:
            record.alive = alive
            record.lost_since = -1 if alive else step
            self.dirty_robots.add(robot)

    def progress(self, robot: str, step: int, node: str, heading: float | None, order_id: str | None,
                 plan_index: int | None = None, released_index: int | None = None, *,
                 now: int | None = None) -> list[Message]:
        """A robot reports where it is; finish its task when it has reached its plan's end.

        ``plan_index`` (the index of its plan it has reached) is what releases the robots that
        wait for it; robots that do not send it are taken to be where the plan says if they are
        there.  ``released_index`` (the release the robot knew of when it drove) measures its
        pace; without it, it is not measured.  ``now`` is the coordinator's step.

        A report is checked before it changes anything (:meth:`_implausible`): one that cannot
        be true is counted (``implausible-progress``), noted in :attr:`events`, and otherwise
        ignored; a robot that sends nothing else is taken for silent.
        """
        record = self.robots.get(robot)
        if record is None:
            self.counters.reject("unknown-robot")
            return []
        if node not in self.graph:
            self.counters.reject("unknown-node")
            return []
        counting = record.task is not None and order_id == record.task and bool(record.plan)
        if counting and plan_index is None:
            plan_index = self._index_of_uncounted(record, step, node)
        if now is not None and step < now - STALE_STEPS or step < record.last_progress_step \
                or counting and plan_index is not None and plan_index < record.progress_index:
            # old news (a late message, a replay, or what we heard first was a lie): nothing to learn
            self.counters.reject("stale-progress")
            return []
        why = self._implausible(record, step, node, plan_index if counting else None, now)
        if why is not None:
            self.counters.reject("implausible-progress")
            if step > record.implausible_step:  # per step: a flood of lies between two true reports is one
                record.implausible += 1
                record.implausible_step = step
            self.events.append(("implausible-progress", {"robot": robot, "step": step, "reason": why}))
            if record.implausible >= IMPLAUSIBLE_LIMIT and not record.silent:
                record.silent = True  # what it says cannot be trusted: like a robot that says nothing
                self.dirty_robots.add(robot)
                self.events.append(("robot-implausible", {"robot": robot, "reports": record.implausible}))
            return []
        record.implausible = 0
        record.reporting = True
        record.last_progress_step = step
        record.silent = False
        record.node = node
        if heading is not None:
            record.heading = heading
        self.dirty_robots.add(robot)
        out: list[Message] = []
        task = self.tasks.get(record.task) if record.task else None
        if task is not None and task.state == "planned" and order_id == task.id and task.assigned == robot:
            task.state = "active"
            out.append(self._status(task))
        if counting:
            assert plan_index is not None
            before = record.progress_index
            record.progress_index = max(record.progress_index, plan_index)
            if released_index is not None:
                self._observe_pace(record, before, step, released_index)
            if record.stranded:
                if record.progress_index >= record.released_index:
                    out += self._settle(record, step)  # back, and done with what it was released for
            elif record.progress_index == len(record.plan) - 1 and node == record.plan[-1]:
                out += self._finish(record)
        return out

    def _index_of_uncounted(self, record: RobotRecord, step: int, node: str) -> int:
        """For a robot that does not send its plan index: the plan's index for ``step`` if it is
        there, else the index it had reached (it is late)."""
        last = len(record.plan) - 1
        due = min(max(step - record.plan_start, 0), last, max(record.released_index, record.progress_index))
        return due if self._node_at(record, due) == node else record.progress_index

    def _node_at(self, record: RobotRecord, index: int) -> str:
        """The node a robot at ``plan[index]`` reports: the node, or the lane's first node on a lane."""
        return record.plan[index].split("->")[0]

    def _implausible(self, record: RobotRecord, step: int, node: str, plan_index: int | None,
                     now: int | None) -> str | None:
        """Why a progress report cannot be true, or None.

        * Its step is at most :data:`FUTURE_STEPS` ahead of the coordinator's clock.
        * Counting its current order: the index is on the plan, never beyond what it was released
          for, advanced by at most one entry per step since its last report (the leading waits
          of a plan, which a robot that starts late skips, aside), and the reported node is the
          plan's at that index (a lane's first node while on the lane).
        * Otherwise (no order, another order, no index) it stands where the coordinator has it.
        """
        if now is not None and step > now + FUTURE_STEPS:
            return f"step {step} is ahead of the coordinator's step {now}"
        if plan_index is None:
            expected = self._node_at(record, record.progress_index) if record.plan else record.node
            if node != expected:
                return f"it reports {node} but stands on {expected} as far as its orders go"
            return None
        last = len(record.plan) - 1
        if not 0 <= plan_index <= last:
            return f"plan index {plan_index} is not on its plan of {last + 1} entries"
        if record.released_index >= 0 and plan_index > record.released_index:
            return f"plan index {plan_index} is beyond its release ({record.released_index})"
        start = record.progress_index
        if start == 0:
            while start < last and record.plan[start + 1] == record.plan[0]:
                start += 1  # the leading waits: a plan that reaches a robot late starts after them
        elapsed = step - record.last_progress_step if record.last_progress_step >= 0 else last
        if plan_index - start > max(elapsed, 0):
            return (f"plan index {plan_index} is {plan_index - record.progress_index} entries on from "
                    f"{record.progress_index} in {max(elapsed, 0)} steps")
        expected = self._node_at(record, plan_index)
        if node != expected:
            return f"it reports {node} but plan index {plan_index} is at {expected}"
        return None

    def _observe_pace(self, record: RobotRecord, before: int, step: int, released: int) -> None:
        """Count whether the robot took its chance to move at ``step``: it knew it was released
        (``released``, from its own report) past ``before``, that move was due, and it is a move
        (standing still in a plan tests nothing).

        Robots report after they drive a step, so a robot that keeps up counts 1 for every move
        and a robot that stalls counts 0 for every step it stays put instead.  The robot's own
        release matters: the coordinator may have released more since, which the robot could not
        have known when it drove.
        """
        if step <= record.pace_step or before + 1 >= len(record.plan):
            return
        positions = self._positions(record)
        if min(released, record.released_index) > before and record.plan_start + before + 1 <= step \
                and positions[before + 1] != positions[before]:
            record.pace_step = step
            record.pace += PACE_SMOOTHING * ((record.progress_index > before) - record.pace)

    def dwell_of(self, record: RobotRecord) -> int:
        """Steps to stand before each move when planning ``record``: 0 for a robot that keeps up,
        about ``1 / pace - 1`` for one that is known to be slow (only with re-timing on)."""
        if self.replan_delay_steps <= 0 or record.pace >= SLOW_PACE:
            return 0
        return min(MAX_DWELL, round(1.0 / max(record.pace, 1e-3)) - 1)

    def _finish(self, record: RobotRecord) -> list[Message]:
        out: list[Message] = []
        task = self.tasks.get(record.task or "")
        if task is not None and task.assigned == record.id and task.state in ("planned", "active"):
            task.state = "done"
            self.counters.tasks_done += 1
            out.append(self._status(task))
        record.task = None
        return out

    # -- tasks --------------------------------------------------------------------------
    def check_task(self, task: TaskRequest) -> tuple[str, str] | None:
        """Why ``task`` cannot be accepted, as (reason code, sentence), or None if it can."""
        if task.id in self.tasks:
            return "duplicate-id", f"task id {task.id!r} was already used (state {self.tasks[task.id].state})"
        if task.id.startswith(ASIDE_PREFIX):
            return "bad-id", f"task ids starting with {ASIDE_PREFIX!r} are reserved for the coordinator"
        if task.goal not in self.graph:
            return "unknown-node", f"goal {self.graph.why_not_a_node(task.goal)}"
        if task.robot is not None and task.robot not in self.robots:
            return "unknown-robot", f"robot {task.robot!r} has not announced itself to this coordinator"
        goal = self._index(task.goal)
        candidates = [self.robots[task.robot]] if task.robot else list(self.robots.values())
        if candidates and not any(self._reachable(self._index(r.plan[-1] if r.plan else r.node), goal)
                                  for r in candidates):
            who = f"robot {task.robot}" if task.robot else "any robot"
            return "unreachable", f"goal {task.goal} cannot be reached from where {who} is"
        return None

    def _reachable(self, source: int, goal: int) -> bool:
        """Can a robot on ``source`` ever reach ``goal``?  Same strongly connected component: yes
        at once (the usual case, and cheap); otherwise ask the exact cost-to-go."""
        if self._components[source] == self._components[goal]:
            return True
        h = self.space.cost_to_go(goal)
        return bool(h[self.space.state(source)] != INF)

    def submit(self, task: TaskRequest, step: int) -> list[Message]:
        """Accept or reject a decoded task.  Returns its status message."""
        problem = self.check_task(task)
        if problem is not None:
            code, reason = problem
            self.counters.reject(code)
            if code == "duplicate-id":  # do not overwrite the real task's record
                return [TaskStatus(task_id=task.id, state="rejected", reason=reason, goal=task.goal)]
            record = TaskRecord(task.id, task.goal, task.robot, task.priority, "rejected", reason,
                                accepted_step=step)
            self.tasks[task.id] = record
            return [self._status(record)]
        record = TaskRecord(task.id, task.goal, task.robot, task.priority, "accepted",
                            accepted_step=step, sequence=next(self._sequence))
        self.tasks[task.id] = record
        self.queue.append(task.id)
        return [self._status(record)]

    def reject_undecodable(self, code: str) -> None:
        self.counters.reject(code)

    # -- the clock ----------------------------------------------------------------------
    def tick(self, step: int, epoch: float, step_seconds: float, *, clock: Callable[[], int] | None = None,
             budget_s: float | None = None) -> list[Message]:
        """Called every step: forget the past, plan what is queued, release what robots may drive.

        The daemon runs the same phases one by one (:meth:`tick_phases`), so that a bug in one
        does not stop the others (releases above all) for everyone.
        """
        out: list[Message] = []
        for _, phase in self.tick_phases(step, epoch, step_seconds, clock=clock, budget_s=budget_s):
            out += phase()
        return out

    def tick_phases(self, step: int, epoch: float, step_seconds: float, *, clock: Callable[[], int] | None = None,
                    budget_s: float | None = None) -> list[tuple[str, Callable[[], list[Message]]]]:
        """The phases of a tick, in order, as (name, call) pairs."""
        return [
            ("forget", lambda: self.forget_past(step)),
            ("strand", lambda: self.strand_lost_robots(step, epoch, step_seconds)),
            ("claims", lambda: self.route_off_claims(step, epoch, step_seconds)),
            ("retime", lambda: self.retime_late_robots(step, epoch, step_seconds)),
            ("assign", lambda: self.assign(step, epoch, step_seconds, clock=clock, budget_s=budget_s)),
            ("release", lambda: self.extend_releases(step)),
        ]

    def forget_past(self, step: int) -> list[Message]:
        """Drop reservations older than ``history_steps`` (never before their robot has driven them)."""
        for robot in self.table.robots:
            # a late robot's past is not forgotten until it has driven it: others wait on it
            self.table.forget_before(min(step - self.history_steps, self._progress_step(robot)), robot)
        for recent in self._recent.values():
            for t in [t for t in recent if t < step - self.history_steps]:
                del recent[t]
        return []

    # -- robots that stop mid-plan: hold them where they may be, route the others around --
    def strand_lost_robots(self, step: int, epoch: float, step_seconds: float) -> list[Message]:
        """Deal with every robot that was lost or fell silent while executing a plan.

        Only after ``strand_after_steps`` without its token or its progress: a coordinator that
        restarts sees every robot's token come back within seconds, and that is no reason to
        take their tasks away.

        Such a robot may be anywhere on the stretch of its plan it was released for, and the
        robots planned to pass there after it would wait for it for ever.  So: the robots
        planned through that stretch are given new plans (an update of the same order: what
        they were already released for is kept, the rest is planned again from there), then
        every node of the stretch is held by the lost robot, and its task goes back to the
        queue.  All of it or nothing: if any of those robots cannot be routed around now, the
        fleet is left as it is (safe: they wait) and it is tried again five steps later.

        A robot that still cannot be stranded after twice that time (another lost robot, or an
        idle one, is in the way) keeps its reservations, so everybody stays safe, but its task
        is handed back: another robot can do it, or it fails with the reason, instead of
        waiting for ever for a robot that may never come back.
        """
        out: list[Message] = []
        for x in list(self.robots.values()):
            quiet_since = x.last_progress_step if x.alive else x.lost_since
            if x.task is not None and not x.available and not x.stranded and x.plan \
                    and step - quiet_since >= self.strand_after_steps and step >= self._strand_retry.get(x.id, 0):
                self._strand_retry[x.id] = step + 5  # a failed try is not repeated every step
                out += self._strand(x, step, epoch, step_seconds)
                if not x.stranded and step - quiet_since >= 2 * self.strand_after_steps:
                    out += self._hand_back_task(x, failed=f"robot {x.id} was lost while executing it",
                                                requeued=f"robot {x.id} was lost; planned again")
        return out

    def retime_late_robots(self, step: int, epoch: float, step_seconds: float) -> list[Message]:
        """Re-plan around a robot, slow by its own pace, that runs more than ``replan_delay_steps``
        behind its plan.

        The robots planned after it on the stretch where it may be would wait for it however
        late it is.  They get order updates that avoid that stretch, and the late robot gets one
        that continues from where it is released to, from now on: its plan matches its pace
        again.  All of it or nothing, as for a lost robot (and at most once per delay bound).
        """
        out: list[Message] = []
        if self.replan_delay_steps <= 0:
            return out
        for r in list(self.robots.values()):
            if r.task is None or not r.plan or not r.available or r.stranded or r.progress_index >= len(r.plan) - 1:
                continue
            if r.pace >= SLOW_PACE:
                continue  # late from waiting for others: a new plan of its own would not help
            late = step - (r.plan_start + r.progress_index)
            if late > self.replan_delay_steps and step >= self._retime_retry.get(r.id, 0):
                self._retime_retry[r.id] = step + self.replan_delay_steps
                out += self._reroute(r, step, epoch, step_seconds, keep_x_going=True) or []
        return out

    def _reroute(self, x: RobotRecord, step: int, epoch: float, step_seconds: float,
                 keep_x_going: bool) -> list[Message] | None:
        """The robots planned through ``x``'s stretch after it, re-planned around it (see callers).

        Returns their order updates (and ``x``'s, with ``keep_x_going``), or None if it cannot be
        done now, in which case nothing has changed.
        """
        stretch = self._stretch_of(x)
        gap = self.table.gap
        affected: set[str] = set()
        for n, t_n in stretch.items():
            for t, other in self.table.node_steps.get(n, {}).items():
                if other != x.id and t + gap >= t_n:
                    affected.add(other)
        reroutes = [self.robots[r] for r in sorted(affected)]
        if any(r.task is None or not r.plan or not r.available or r.stranded for r in reroutes):
            return None  # an idle or lost robot in the way: nothing to route now
        if keep_x_going and not reroutes:
            return None  # nobody waits for it: no reason to touch its plan
        saved = {r.id: self.table.snapshot(r.id) for r in reroutes + [x]}
        try:
            messages = self._route_around(x, reroutes, stretch, step, epoch, step_seconds, keep_x_going)
        except ReservationConflict:
            messages = None
        if messages is None:
            self._undo(saved)
            return None
        if keep_x_going:
            self.counters.retimed += 1
        return messages

    def _stretch_of(self, x: RobotRecord) -> dict[int, int]:
        """Nodes where ``x`` may be (from its progress to its release), with the first plan step.

        A robot on a lane has left the lane's first node (others may already be released through
        it) and is bound for its last: holding that one for good also closes the lane, since no
        plan can drive a lane without arriving at its end.
        """
        positions = self._positions(x)
        V = self.compiled.node_count
        stretch: dict[int, int] = {}
        last = max(x.progress_index, x.released_index)
        for i in range(x.progress_index, last + 1):
            p = positions[i]
            n = p if p < V else int(self.compiled.edge_target[p - V])
            stretch.setdefault(n, x.plan_start + i)
        return stretch

    def _strand(self, x: RobotRecord, step: int, epoch: float, step_seconds: float) -> list[Message]:
        messages = self._reroute(x, step, epoch, step_seconds, keep_x_going=False)
        if messages is None:
            return []  # not now: tried again later, everybody waits safely meanwhile
        messages += self._requeue_task_of(x)
        # it keeps its order: if it comes back it drives on to the end of its release (a robot
        # that is released onto a lane drives to the lane's end, which the stretch holds), and
        # only then is it idle again (:meth:`_settle`)
        frontier = self._node_frontier(x)
        if frontier > x.released_index:
            x.released_index = frontier
            messages.append(Release(robot=x.id, order_id=x.task or "", order_update_id=x.order_update,
                                    released_index=frontier))
        x.stranded = True
        self.counters.stranded += 1
        self.newly_stranded.append(x.id)
        self.dirty_robots.add(x.id)
        return messages

    def _route_around(self, x: RobotRecord, reroutes: list[RobotRecord], stretch: dict[int, int], step: int,
                      epoch: float, step_seconds: float, keep_x_going: bool = False) -> list[Message] | None:
        """Re-plan ``reroutes`` around ``x``'s stretch; with ``keep_x_going`` re-plan ``x`` too
        (from its release, after the others), otherwise hold the stretch for it for good."""
        frontier: dict[str, int] = {}
        for r in reroutes:
            index = self._node_frontier(r)
            frontier[r.id] = index
            self.table.truncate(r.id, r.plan_start + index)
        self.table.truncate(x.id, x.plan_start + self._node_frontier(x))  # a lane is driven to its end
        for n, t_n in stretch.items():
            self.table.hold(x.id, n, t_n)
        continued, cut_short = [], []
        for r in reroutes:
            goal = None
            if self._index(r.plan[-1]) in stretch:  # where it was going is where x may be
                if keep_x_going:
                    return None  # x will move on: not a reason to take r's task away
                goal = self._free_spot(self._positions(r)[frontier[r.id]], step, avoid=set(stretch))
                if goal is None:
                    return None
                cut_short.append(r)
            names = self._continue_plan(r, frontier[r.id], step, goal=goal)
            if names is None:
                return None
            continued.append((r, names))
        if keep_x_going:  # the holds only kept the others off its stretch while they planned
            names = self._continue_plan(x, self._node_frontier(x), step)
            if names is None:
                return None
            continued.append((x, names))
        messages: list[Message] = []
        for r, names in continued:  # only now, when every robot could be routed, change records
            r.plan = names
            r.order_update += 1
            self.dirty_robots.add(r.id)
            self.counters.plans_sent += 1
            messages.append(RobotPlan.from_path(r.id, r.task or "", r.order_update, r.plan_start, names, epoch,
                                                step_seconds, released_index=r.released_index))
        for r in cut_short:
            why = f"its goal is held by robot {x.id}, which may be standing there"
            messages += self._hand_back_task(r, failed=f"robot {r.id} cannot reach it: {why}",
                                             requeued=f"{why}; planned again")
        return messages

    def _hand_back_task(self, r: RobotRecord, *, failed: str, requeued: str) -> list[Message]:
        """The task ``r`` executes goes back to the queue (or fails, if it named ``r``), with the
        reason; nothing if ``r`` no longer holds it.  ``r``'s order itself is the caller's affair
        (a robot cut short keeps driving it to where it now ends)."""
        task = self.tasks.get(r.task or "")
        if task is None or task.state not in ("planned", "active") or task.assigned != r.id:
            return []
        if task.robot == r.id:
            task.state, task.reason = "failed", failed
        else:
            task.state, task.assigned, task.reason = "accepted", None, requeued
            self.queue.append(task.id)
        return [self._status(task)]

    def _node_frontier(self, r: RobotRecord) -> int:
        """The first index of ``r``'s plan, from what it has reached or been released for, that is
        on a node.

        A new plan can only start on a node.  A robot released onto a lane drives on to its end
        whatever happens, so its plan is kept up to there (those steps are reserved for it).
        """
        index = max(r.released_index, r.progress_index)
        positions, V = self._positions(r), self.compiled.node_count
        while positions[index] >= V:
            index += 1  # a plan never ends on a lane
        return index

    def _continue_plan(self, r: RobotRecord, index: int, step: int, goal: int | None = None) -> list[str] | None:
        """Keep ``r``'s plan up to ``index``, wait there as needed, plan again to its goal (or to
        ``goal``); reserve it.

        Returns the new plan's positions (from the same first step as the old plan, so the indices
        the robot has reached and been released for stay the same), or None.
        """
        kept = self.table.path_of(r.id)
        assert kept is not None
        here, since = self._positions(r)[index], r.plan_start + index
        depart = max(since, step + self.lead_steps)
        waited = TimedPath(kept.first_step, kept.positions + [here] * (depart - since))
        self.table.release(r.id)
        self.table.reserve(r.id, waited, park=False)  # raises if it cannot wait there
        goal = self._index(r.plan[-1]) if goal is None else goal
        result = plan_robot(self.space, self.table, r.id, here, goal, start_step=depart,
                            expansion_budget=self.expansion_budget, dwell=self.dwell_of(r))
        if not result.ok:
            self.last_failure = result.reason
            return None
        self.table.release(r.id)
        self.table.reserve(r.id, TimedPath(kept.first_step, waited.positions + result.path.positions[1:]))
        tail = [self.table.position_name(p) for p in [here] * (depart - since) + result.path.positions[1:]]
        return r.plan[: index + 1] + tail

    def _undo(self, saved: dict[str, Any]) -> None:
        """Put every touched robot's reservations back exactly as they were (``table.snapshot``)."""
        for rid in saved:
            self.table.release(rid)
        for rid, snapshot in saved.items():
            self.table.put_back(rid, *snapshot)

    def _requeue_task_of(self, x: RobotRecord) -> list[Message]:
        """The lost robot's task: back in the queue, or failed if it named that robot.  The robot
        keeps the order id (``x.task``), so that its progress on it is still understood."""
        return self._hand_back_task(x, failed=f"robot {x.id} was lost while executing it",
                                    requeued=f"robot {x.id} was lost; planned again")

    def _settle(self, x: RobotRecord, step: int) -> list[Message]:
        """A stranded robot is back and has driven all it was released for: it stands on its
        plan's node there.  Its stretch is let go and it parks where it is, idle."""
        here = self._positions(x)[x.progress_index]
        if here >= self.compiled.node_count:
            return []  # still on a lane: it drives on to the lane's end
        self._remember(x, step)
        self.table.release(x.id)
        x.task = None
        self._place(x, here, step)
        x.stranded = False
        self.events.append(("robot-settled", {"robot": x.id, "node": x.node, "step": step}))
        return []

    # -- releasing plans as robots pass (execution that tolerates delays) ---------------
    def _progress_step(self, robot: str) -> float:
        """The plan step a robot has reached; infinite once it has finished its plan."""
        record = self.robots.get(robot)
        if record is None or record.task is None:
            return INF
        return record.plan_start + record.progress_index

    def _positions(self, record: RobotRecord) -> list[int]:
        cached = self._position_cache.get(record.id)
        if cached is None or cached[0] != (record.plan_start, record.order_update):
            cached = self._position_cache[record.id] = (
                (record.plan_start, record.order_update), [self._position(p) for p in record.plan])
        return cached[1]

    def may_enter(self, record: RobotRecord, index: int) -> bool:
        """True if ``record`` may drive on to ``plan[index]`` now.

        It may once every other robot planned to hold the node (or lane) it enters at an earlier
        step has driven past that step (Hönig et al.'s action dependencies, RA-L 2019).
        """
        positions = self._positions(record)
        prev, here = positions[index - 1], positions[index]
        if here == prev:
            return True  # waiting or turning in place needs nothing new
        V = self.compiled.node_count
        step = record.plan_start + index
        bound = here if here < V else int(self.compiled.edge_target[here - V])
        claim = self._claims.get(bound)
        if claim is not None and claim[0] != record.id:
            return False  # a robot said it stands there, after this plan was made: never drive into it
        needs: list[tuple[dict[int, str] | None, int]] = []
        if here < V:
            needs.append((self.table.node_steps.get(here), step))
        if prev < V:  # setting off along a lane: it is held from the departure step
            edge = here - V if here >= V else self.compiled.edge_index[(prev, here)]
            needs.append((self.table.lane_steps.get(int(self.compiled.edge_lane[edge])), step - 1))
        for holders, until in needs:
            for t, other in (holders or {}).items():
                if other != record.id and t < until and self._progress_step(other) <= t:
                    return False
        return True

    def extend_releases(self, step: int) -> list[Message]:
        """Release more of every plan as far as its dependencies allow; one message per change.

        Nothing beyond ``step + lead_steps`` is released: plans made from now on only use steps
        after that, and a robot must also wait for them if they come first.
        """
        out: list[Message] = []
        for record in self.robots.values():
            if record.task is None or not record.plan or record.stranded:
                continue  # a stranded robot is released no further: the others were routed around it
            before = record.released_index
            index = self._release_limit(record, step)
            if index > before:
                record.released_index = index
                self.dirty_robots.add(record.id)
                out.append(Release(robot=record.id, order_id=record.task, order_update_id=record.order_update,
                                   released_index=index))
        return out

    def _release_limit(self, record: RobotRecord, step: int) -> int:
        index = max(record.released_index, 0)
        limit = min(len(record.plan) - 1, step + self.lead_steps - record.plan_start)
        while index < limit and self.may_enter(record, index + 1):
            index += 1
        return index

    def assign(self, step: int, epoch: float, step_seconds: float, *, clock: Callable[[], int] | None = None,
               budget_s: float | None = None) -> list[Message]:
        """Give queued tasks to idle robots and plan them.

        With ``clock`` each plan starts at the step it gives (planning many tasks takes time, and
        a plan stamped with a step already past would reach its robot late).  With ``budget_s``
        planning stops after that many seconds, so the caller can publish what is ready and
        come back (``more_to_assign`` says whether there is more).
        """
        out: list[Message] = []
        began = time.perf_counter()
        self.more_to_assign = False
        self.queue.sort(key=lambda t: (-self.tasks[t].priority, self.tasks[t].sequence))
        idle = [r for r in self.robots.values() if r.idle and r.available and not self._claiming(r.id)]
        for task_id in list(self.queue):
            if budget_s is not None and time.perf_counter() - began > budget_s:
                self.more_to_assign = True
                break
            if clock is not None:
                step = clock()
            task = self.tasks[task_id]
            if task.last_attempt_step == step or step < task.next_attempt_step:
                continue  # it failed this step already, or is backing off after failing again and again
            if task.robot is None and not idle:
                continue  # nobody free for it this round
            robot = self._pick_robot(task, idle)
            if robot is None:
                continue
            task.waiting_for = None
            messages = self._plan_task(task, robot, step, epoch, step_seconds)
            out += messages or []  # move-aside plans are reserved, so sent, even if the task is not planned
            if task.state != "planned":
                task.last_attempt_step = step
                if task.waiting_for is not None:
                    continue
                task.attempts += 1
                task.next_attempt_step = step + min(2 ** (task.attempts - 1), self.retry_backoff_steps)
                if task.attempts >= self.max_plan_attempts:
                    self.queue.remove(task_id)
                    task.state, task.reason = "failed", (
                        f"no conflict-free path for robot {robot.id} to {task.goal} after {task.attempts} attempts"
                        + (f" (last search: {self.last_failure})" if self.last_failure else ""))
                    out.append(self._status(task))
                continue
            self.queue.remove(task_id)
        return out

    def _pick_robot(self, task: TaskRecord, idle: list[RobotRecord]) -> RobotRecord | None:
        """The robot the task names, if idle; else the idle robot with the cheapest route.

        ``idle`` is the round's list of idle robots (made once per round: a fleet of a thousand
        robots with a thousand queued tasks must not rescan the fleet per task).
        """
        if task.robot is not None:
            r = self.robots.get(task.robot)
            return r if r is not None and r.idle and r.available else None
        idle[:] = [r for r in idle if r.idle]  # some got orders earlier in this round
        if not idle:
            return None
        h = self.space.cost_to_go(self._index(task.goal))
        states = np.fromiter((self._search_state(r) for r in idle), dtype=np.int64, count=len(idle))
        costs = h[states]
        cheapest = costs.min()
        return min((r for r, c in zip(idle, costs) if c == cheapest), key=lambda r: r.id)

    def _search_state(self, robot: RobotRecord) -> int:
        """The (node, heading) search state a robot stands in, cached: asked per task per robot."""
        key = (robot.node, robot.heading)
        state = self._state_cache.get(key)
        if state is None:
            state = self._state_cache[key] = self.space.heading_state(self._index(robot.node), robot.heading)
        return state

    def _plan_task(self, task: TaskRecord, robot: RobotRecord, step: int, epoch: float,
                   step_seconds: float) -> list[Message] | None:
        out: list[Message] = []
        goal = self._index(task.goal)
        parked = self.table.parked_by_other(goal, robot.id)
        if parked is not None:
            blocker = self.robots.get(parked[1])
            if blocker is not None and not blocker.idle and blocker.available:
                task.waiting_for = blocker.id  # it will finish and then be moved aside: not a failure
                return None
            if blocker is None or not blocker.idle or not blocker.available:
                self.last_failure = f"goal {task.goal} is held by robot {parked[1]}, which is lost or silent"
                return None  # a lost robot cannot be sent anywhere
            aside = self._move_aside(blocker, step, epoch, step_seconds, avoid={goal}, keep={robot.id})
            if aside is None:
                return None
            out += aside
        plan = self._plan_robot(robot, task.id, goal, step, epoch, step_seconds)
        if plan is None:
            moved = self._clear_route(robot, goal, step, epoch, step_seconds, keep={robot.id})
            out += moved
            # the same search on the same table fails the same way: search again only if robots moved
            plan = self._plan_robot(robot, task.id, goal, step, epoch, step_seconds) if moved else None
            if plan is None:
                return out or None
        task.state, task.assigned = "planned", robot.id
        task.planned_arrival = plan.start_step + len(plan.path) - 1
        out.append(plan)
        out.append(self._status(task))
        return out

    def _plan_robot(self, robot: RobotRecord, order_id: str, goal: int, step: int, epoch: float,
                    step_seconds: float) -> RobotPlan | None:
        """Plan idle ``robot`` from its parked node to ``goal``; reserve and return the plan message.

        Only an idle robot is ever planned: replacing an order the robot may already be driving
        (or may not have received yet) would free reservations it still needs.
        """
        if not robot.idle:
            self.last_failure = f"robot {robot.id} already has order {robot.task}"
            return None
        if self._claiming(robot.id):
            # a late robot is still planned through where it stands: the claim (and the release
            # gate it sets) must stay until that robot is routed off, so it stays put meanwhile
            self.last_failure = f"robot {robot.id} stands where another robot is still planned to pass"
            return None
        parked = self.table.parked_node_of(robot.id)  # where an idle robot stands
        here = parked if parked is not None else self._index(robot.plan[-1] if robot.plan else robot.node)
        depart = step + self.lead_steps
        saved = self.table.snapshot(robot.id)
        self.table.release(robot.id)
        result = plan_robot(self.space, self.table, robot.id, here, goal, start_step=depart,
                            start_heading=robot.heading, expansion_budget=self.expansion_budget,
                            dwell=self.dwell_of(robot))
        if not result.ok:
            self.last_failure = result.reason
            self.table.put_back(robot.id, *saved)
            return None
        path = TimedPath(step, [here] * self.lead_steps + result.path.positions)
        try:
            self.table.reserve(robot.id, path)
        except ReservationConflict as exc:
            # the search starts at ``depart``; the steps before it, standing on ``here``, are only
            # checked here.  In a consistent table an idle robot's spot is its own: say so loudly
            self.table.put_back(robot.id, *saved)
            self.last_failure = f"the reservation of the plan failed: {exc}"
            self.counters.reject("plan-reservation-failed")
            self.events.append(("plan-reservation-failed", {"robot": robot.id, "detail": str(exc)}))
            return None
        names = [self.table.position_name(p) for p in path.positions]
        self._remember(robot, step)
        robot.task, robot.plan, robot.plan_start = order_id, names, step
        robot.order_update += 1
        robot.progress_index, robot.released_index = 0, -1
        robot.released_index = self._release_limit(robot, step)
        robot.heading = self._final_heading(names, robot.heading)
        self.counters.plans_sent += 1
        self.dirty_robots.add(robot.id)
        return RobotPlan.from_path(robot.id, order_id, robot.order_update, step, names, epoch, step_seconds,
                                   released_index=robot.released_index)

    def _final_heading(self, names: list[str], heading: float | None) -> float | None:
        """The exit angle of the last lane in ``names`` (the heading the robot will park with)."""
        for a, b in zip(reversed(names[:-1]), reversed(names[1:])):
            if a != b:
                return self.graph.edge(a.split("->")[0], b.split("->")[-1]).exit_angle
        return heading

    # -- moving idle robots out of the way ----------------------------------------------
    def _free_spot(self, start: int, step: int, avoid: set[int]) -> int | None:
        """Nearest node (in hops) where a robot could park from now on without bothering anyone."""
        goals = {self._index(self.tasks[t].goal) for t in self.queue}
        seen = {start}
        frontier = deque([start])
        while frontier:
            n = frontier.popleft()
            if n != start and n not in avoid and n not in goals and self.table.parked.get(n) is None \
                    and self.table.last_step_held_by_others(n, "") < step + self.lead_steps:
                return n
            for e in self.compiled.out_edges[n]:
                v = int(self.compiled.edge_target[e])
                if v not in seen:
                    seen.add(v)
                    frontier.append(v)
        return None

    MAX_ASIDE_DEPTH = 3
    """How deep moving aside may chain: a robot boxed in by idle robots has them move first."""

    def _move_aside(self, robot: RobotRecord, step: int, epoch: float, step_seconds: float,
                    avoid: set[int], keep: set[str], depth: int = 0) -> list[Message] | None:
        """Send idle ``robot`` to the nearest free spot outside ``avoid``.

        ``keep`` are robots that must not be moved on the way (the one being planned): a robot
        gets at most one new order per planning round, so no order ever replaces another one
        that the robot may not have received yet.
        """
        if not robot.available:
            return None
        spot = self._free_spot(self._index(robot.node), step, avoid)
        if spot is None:
            return None
        order = f"{ASIDE_PREFIX}{next(self._aside_ids)}"
        plan = self._plan_robot(robot, order, spot, step, epoch, step_seconds)
        out: list[Message] = []
        if plan is None and depth + 1 < self.MAX_ASIDE_DEPTH:
            # boxed in by other idle robots (a row of parked robots in an aisle): they go first
            out = self._clear_route(robot, spot, step, epoch, step_seconds, avoid=avoid, keep=keep,
                                    depth=depth + 1)
            plan = self._plan_robot(robot, order, spot, step, epoch, step_seconds) if out else None
        if plan is None:
            return out or None
        self.counters.aside_moves += 1
        return out + [plan]

    def _clear_route(self, robot: RobotRecord, goal: int, step: int, epoch: float, step_seconds: float,
                     avoid: set[int] = frozenset(), keep: set[str] = frozenset(), depth: int = 0) -> list[Message]:
        """Move aside the idle robots parked on ``robot``'s free-map route to ``goal``."""
        route = self._free_route(robot, goal)
        keep_clear = set(avoid) | route | {self._index(robot.node)}
        keep = set(keep) | {robot.id}
        out: list[Message] = []
        for other in list(self.robots.values()):
            if other.id not in keep and other.idle and other.available and self._index(other.node) in route:
                moved = self._move_aside(other, step, epoch, step_seconds, avoid=keep_clear, keep=keep, depth=depth)
                if moved:
                    out += moved
        return out

    def _free_route(self, robot: RobotRecord, goal: int) -> set[int]:
        h = self.space.cost_to_go(goal)
        state = self.space.heading_state(self._index(robot.node), robot.heading)
        route = {self.space.state_node[state]}
        for _ in range(self.compiled.node_count):
            node = self.space.state_node[state]
            if node == goal or not self.space.moves[state]:
                break
            move = min(self.space.moves[state], key=lambda m: m.cost + h[m.next_state])
            if h[move.next_state] == INF:
                break
            state = move.next_state
            route.add(move.target)
        return route

    # -- views --------------------------------------------------------------------------
    def timeline_document(self, map_name: str, since: int) -> dict[str, Any]:
        """Every robot's planned positions from step ``since`` on, in the plan-file format.

        Built from each robot's current plan and, before that plan started, the plans it
        replaced (kept for ``history_steps``); a robot with no record for a step was parked on
        its plan's first node (plans start where the robot stands).  These are the planned
        steps, not what late robots actually did: that is what robots report as progress.
        """
        robots = []
        for rid in sorted(self.robots):
            record = self.robots[rid]
            plan = record.plan or [record.node]
            recent = self._recent.get(rid, {})
            end = max(since, record.plan_start + len(plan) - 1)
            path = [recent.get(t, plan[0]) if t < record.plan_start else plan[min(t - record.plan_start, len(plan) - 1)]
                    for t in range(since, end + 1)]
            robots.append({"id": rid, "start": path[0], "goal": path[-1], "path": path, "cost": 0.0})
        return {"format": "chronofleet-plan", "version": 1, "map": map_name, "planner": "coordinator",
                "start_step": since, "cost_model": self.space.cost_model.to_dict(), "stats": {},
                "robots": robots, "unplanned": []}

    def _remember(self, record: RobotRecord, until: int) -> None:
        """Keep the steps before ``until`` of the plan ``record`` is about to replace."""
        plan = record.plan
        if not plan:
            return
        recent = self._recent.setdefault(record.id, {})
        for t in range(max(record.plan_start, until - self.history_steps), until):
            recent[t] = plan[min(t - record.plan_start, len(plan) - 1)]

    def task_counts(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for t in self.tasks.values():
            counts[t.state] = counts.get(t.state, 0) + 1
        return counts

    # -- restart ------------------------------------------------------------------------
    def robot_document(self, robot: str) -> dict[str, Any]:
        """What is saved of a robot: its record, and what the table holds for it (exactly, so that a
        restart rebuilds the same table: a stranded robot's held stretch, a claim, a cut plan)."""
        doc = asdict(self.robots[robot])
        path, parked, held = self.table.snapshot(robot)
        name = self.compiled.node_ids
        doc["reservation"] = {
            "first_step": path.first_step if path else None,
            "path": [self.table.position_name(p) for p in path.positions] if path else [],
            "parked": [name[parked[0]], parked[1]] if parked else None,
            "held": [[name[n], t] for n, t in held],
            # a node it claimed (said it stands there) that robots are still planned through
            "claim": next((since for n, (claimer, since) in self._claims.items() if claimer == robot), None),
        }
        return doc

    def restore(self, robots: list[dict[str, Any]], tasks: list[dict[str, Any]], step: int) -> None:
        """Rebuild robots, tasks and reservations from saved records (:meth:`robot_document`, and
        ``dataclasses.asdict`` of each task).

        Each robot gets back exactly what the table held for it.  Should that contradict another
        robot's (a record written by hand, an older format), the robot is still where it was
        last known: it claims that node, like an announce, and the robots planned through it
        are routed around it; what is wrong is said in :attr:`restore_problems`.  Unfinished
        tasks that were only accepted are queued again in their original order.
        """
        for doc in tasks:
            record = TaskRecord(**doc)
            self.tasks[record.id] = record
        troubled: list[RobotRecord] = []
        for doc in robots:
            doc = dict(doc)
            reservation = doc.pop("reservation", None)
            record = RobotRecord(**doc)
            self.robots[record.id] = record
            try:
                self._reserve_saved(record, reservation)
                parked = self.table.parked_node_of(record.id)
                if reservation is not None and reservation.get("claim") is not None and parked is not None:
                    self._claims[parked] = (record.id, int(reservation["claim"]))
            except (ReservationConflict, KeyError, ValueError) as exc:
                self.table.release(record.id)
                self.restore_problems.append(f"robot {record.id}: {exc}; it is held where it was last seen, "
                                             f"{record.node}")
                troubled.append(record)
        for record in troubled:  # after everybody else is back: a fact overrides a plan
            if record.task is not None:
                self._hand_back_task(record, failed=f"robot {record.id}'s saved plan could not be restored",
                                     requeued=f"robot {record.id}'s saved plan could not be restored; planned again")
                record.task = None
            n = self._index(record.node)
            park = self.table.parked_by_other(n, record.id)
            if park is not None:
                other = self.robots.get(park[1])
                self.restore_problems.append(f"robots {record.id} and {park[1]} were both saved on {record.node}")
                if other is not None:
                    other.located = False  # neither can be trusted now: both must announce again
                record.located = False
                self.table.free_node(n)
            self._place(record, n, step)
        self.forget_past(step)  # as every tick does: never a late robot's past, others wait on it
        self.queue = [t.id for t in sorted(self.tasks.values(), key=lambda t: t.sequence) if t.state == "accepted"]
        self._sequence = itertools.count(max((t.sequence for t in self.tasks.values()), default=0) + 1)
        aside = [int(r.task[len(ASIDE_PREFIX):]) for r in self.robots.values()
                 if r.task and r.task.startswith(ASIDE_PREFIX)]
        self._aside_ids = itertools.count(max(aside, default=0) + 1)

    def _reserve_saved(self, record: RobotRecord, reservation: dict[str, Any] | None) -> None:
        """Put back what was saved for ``record``.

        A saved reservation is what the live table held, and the live table only ever let two
        robots' reservations meet where one claimed a node the other was planned through (see
        :meth:`announce`): so it is put back as it was, and only a node parked or held twice is
        a contradiction.  A record without one (an older format) is reserved along its plan,
        checked, and parked at its end.
        """
        if reservation is None:
            if not record.plan:
                raise ReservationConflict("no saved plan")
            self.table.reserve(record.id, TimedPath(record.plan_start, [self._position(p) for p in record.plan]))
            return
        path = TimedPath(int(reservation["first_step"]), [self._position(p) for p in reservation["path"]]) \
            if reservation["path"] else None
        parked = (self._index(reservation["parked"][0]), int(reservation["parked"][1])) \
            if reservation["parked"] is not None else None
        held = [(self._index(node), int(from_step)) for node, from_step in reservation["held"]]
        for n, _ in ([parked] if parked else []) + held:
            other = self.table.parked_by_other(n, record.id)
            if other is not None:
                raise ReservationConflict(f"node {self.compiled.node_ids[n]} is also saved for robot {other[1]}")
        self.table.put_back(record.id, path, parked, held)

    def _position(self, name: str) -> int:
        """A plan entry (node id or ``"u->v"``) as a table position."""
        if "->" in name:
            u, v = name.split("->")
            return self.compiled.node_count + self.compiled.edge_index[(self._index(u), self._index(v))]
        return self._index(name)


def _strong_components(graph) -> np.ndarray:
    """Strongly connected component label of every node (one-way lanes can split a map)."""
    n = graph.node_count
    adjacency = csr_matrix((np.ones(graph.edge_count), (graph.edge_source, graph.edge_target)), shape=(n, n))
    return connected_components(adjacency, directed=True, connection="strong")[1]
