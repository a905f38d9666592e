"""Assignment: which idle robot takes which queued task, and the planning of it.

Once per tick (the ``assign`` phase, and again whenever the daemon has time) the queue is taken
in order of priority, then arrival, in three passes, a *round*; a round that a planning budget
cuts short goes on in the next call of the same step (:class:`_Round`), so that its passes over
every robot are not made again before every slice:

1. **Which tasks may be tried now.**  A task whose search failed is not searched again every
   step: it is *gated* (:class:`RetryGate`) until something that could change the answer has
   changed.  The planner says, when a search fails, on which nodes a reservation let go could
   make a path (:meth:`RobotPlanner.failure_region`: the parks that wall the robot in, or all it
   can reach), and the reservation table numbers every release and notes it on the nodes it
   frees (``ReservationTable.freed_at``).  The gate opens when a node of its region was freed
   since, when an idle robot it has not failed with is there (a robot that finished elsewhere:
   another question, if it can reach the goal around the walls), or after
   :data:`RETRY_FALLBACK_STEPS` at the latest (liveness does not hang on the journal being
   complete).  A step a task is passed over is counted (``retries_skipped``) and is a try whose
   answer is known: it backs off, and fails after ``max_plan_attempts`` tries, as a searched one.
   Of the tasks that may be tried, within a priority level, those never tried go first, then
   those tried again after failing (in queue order within each): a first try mostly finds a
   path, a retry mostly fails again at the search's full cost, and with planning in slices (the
   daemon's 5 ms) a new task otherwise waited behind every retry the gates let through.
2. **Who takes which task**, in one pass over the queue with the round's list of idle robots: a
   task that names a robot gets it when it is idle; the others, in queue order, each take the
   idle robot nearest to the goal by the exact cost-to-go tables (one vectorised look-up over
   the idle robots per task); a robot whose try failed stays free for the next task of the
   round.  Only the first :data:`ASSIGNMENT_WINDOW` times as many tasks as there are idle
   robots are looked at in a round (each costs its goal's cost-to-go table, a Dijkstra of a few
   milliseconds on a large map; on fulfill-example_2500 with 500 robots, looking at the whole
   queue every round took half of all planning time).  A robot the task failed with is passed over (``TaskRecord.tried``) until every idle
   robot has had its go.  Two batched rules are there to be measured against it
   (``Assignment.method``): ``"min-cost"``, a minimum-cost assignment (SciPy's
   ``linear_sum_assignment``) over the cost-to-go, priority level by priority level, in windows
   of the queue :data:`ASSIGNMENT_WINDOW` times as long as there are idle robots (at most
   :data:`MATCH_BATCH` tasks, each window planned before the next is matched), a task's waiting
   steps counted as driving steps (``aging``) so that the far ones do not starve; and
   ``"nearest"``, the cheapest pair of a window first, then the cheapest of the rest.  Measured
   (docs/planning.md): min-cost does about as many random tasks on warehouse-large (within the
   quarter single runs vary by), and half as many on the League of Robot Runners'
   warehouse_small_200, where many errands name the
   cell a robot already stands on and taking the queue in order serves them at once; so the
   queue's order is the default.
3. **Planning** the pairs in queue order, each robot against the table.  An idle robot parked on
   the goal is moved aside first; a busy robot that will park on it is waited for (not a
   failure).  A goal that robots planned earlier drive through until long after this robot could
   be there is waited for too (the **goal-wait deferral**): a robot may park only after the last
   of them, and a plan that waits for that holds the robot (and, parked or waiting mid-route, the
   nodes it stands on) for all that time, while another task could use it meanwhile.  So when
   even the fastest route would have to wait more than :data:`GOAL_WAIT_DEFER_STEPS` for the
   goal, the task is not planned yet: it stays queued, the robot stays free for the next task of
   the round, and the task is looked at again once the wait would be that short (the reservations
   it waits for are finite).  Robots planned through the goal meanwhile can put it off again, but
   only within :data:`GOAL_DEFER_MAX_STEPS` of its first deferral; then it is planned with its
   wait (a goal that robots keep driving through must not starve its task).  Measured on the pure fleet model
   (``chronofleet.bench.fleet_throughput``, 200 robots, one open random task each on
   warehouse-large, 500 steps): tasks per 100 steps from 376-435 to 677-718 without stalls, and
   from 270-281 to 449-458 with 10 % stalls; the waits no longer pile up (plans that waited for
   goals held aisles that later plans waited for in turn), and the robots left free make a pool
   from which the nearest to a new goal is much nearer (a free route of 5-6 steps instead of 13-15).
   A task put off for :data:`VISIT_AFTER_STEPS` is looked at again by then and, if it can be,
   planned as a **visit**: its robot passes through the goal between the robots planned through
   it and parks beyond (:meth:`RobotPlanner.plan_idle_robot`).  Every plan of a task keeps to the
   **detour limit** (:meth:`Assignment._step_limit`, :data:`DETOUR_FACTOR`) for the task's first
   :data:`DETOUR_TRIES` tries: a path far longer than the robot's free route is not taken, the
   try fails, and the next round tries again (idle robots in the way are moved aside first, as
   after any failed search).  A task that cannot be planned is gated, and tried again at the
   soonest after 1, 2, 4, ... steps (at most ``retry_backoff_steps``; in the daemon, whose rounds
   come many times a step, a first failure may be tried once more in the same step when its
   region frees: :meth:`Assignment._again_this_step`); it fails after ``max_plan_attempts``
   tries, with the reason of the last search.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np
from scipy.optimize import linear_sum_assignment  # type: ignore[import-untyped]

from chronofleet.shared.fleet.planning import FailureRegion, RobotPlanner
from chronofleet.shared.fleet.records import (ASSIGNMENT_WINDOW, DETOUR_FACTOR, DETOUR_SLACK_STEPS, DETOUR_TRIES,
                                               GOAL_DEFER_MAX_STEPS, GOAL_WAIT_DEFER_STEPS, MATCH_BATCH,
                                               RETRY_FALLBACK_STEPS, VISIT_AFTER_STEPS, VISIT_SLACK_STEPS, RobotRecord,
                                               TaskRecord)
from chronofleet.shared.fleet.state import FleetState
from chronofleet.shared.fleet.tasks import TaskQueue
from chronofleet.shared.protocol import DEFERRED_REASON, Message
from chronofleet.shared.search_space import INF

UNASSIGNABLE = 1e18
"""The cost of a pair that must not be matched (a robot the task failed with, an unreachable goal)."""

ROUND_REUSE_S = 0.25
"""The daemon's ``Assignment.round_reuse_s``: a round that has gone through all its pairs is kept
this long (within its step) for the tasks put meanwhile to join (:meth:`Assignment.note_new_task`),
before a call makes a new round.  A new
round's passes over every robot cost 28 ms at 5,000 robots, and with a round made on every wake
(a task put, a robot done: 19 rounds a second at 90 tasks a second) they were a sixth of the
daemon's time; robots freed and retries let through meanwhile wait at most this long for the
next round (the daemon wakes planning when it is due: :meth:`Assignment.round_due_in`)."""

ROUND_REUSE_FROM_ROBOTS = 500
"""A round is kept for joining tasks (``ROUND_REUSE_S``) only in a fleet of at least this many
robots.  The kept round's pool of idle robots is the one it began with, so a task that joins it
misses the robots freed since.  In a fleet of thousands the pool holds hundreds as near, and a
new round costs 4-28 ms; in a small fleet a new round costs well under a millisecond, and a
missed robot is often the nearest one (a task put just after two robots finished went to the
farther one: the nearer had finished after the round began; tests/test_daemon.py, 1 run in 5)."""


@dataclass
class RetryGate:
    """Why a task that failed is not searched again yet.

    ``since`` is the reservation table's free-event number when the gate was set (the first
    failure of this round); ``region`` the nodes where a free could change the answer (None:
    anywhere), ``reach`` where an idle robot would be another question (None: anywhere but
    the robots it tried), ``slips`` whether a path let go anywhere could change it too; from
    ``deadline`` on it is tried anyway.
    """

    since: int
    region: np.ndarray | None
    reach: np.ndarray | None
    slips: bool
    deadline: int
    counted_step: int = -1  # the last step its skip was counted (assign may run several times a step)


class Assignment:
    """Gives queued tasks to idle robots and plans them."""

    def __init__(self, state: FleetState, task_queue: TaskQueue, planner: RobotPlanner):
        self.state = state
        self.task_queue = task_queue
        self.planner = planner
        self.method = "in-order"  # or "min-cost", "nearest": see the module doc
        self.gating = True  # False: a failed task is tried again every step (to measure the gate against)
        self.aging = 1.0  # weight of a task's waiting steps, in cheapest steps of driving
        self.gates: dict[str, RetryGate] = {}  # task -> its gate, while its last search failed
        self.failure_region: FailureRegion | None = None  # of the last failed try (None: anywhere)
        self._reach: dict[str, np.ndarray] = {}  # this round: tasks open only to robots that can reach the goal
        self._state_cache: dict[tuple[str, float | None], int] = {}  # (node, heading) -> search state
        # False: plan as if late robots kept to their plans (to measure the shadows against:
        # shared/fleet/lateness.py; Fleet.assign applies them)
        self.shadow_late = True
        self.deferral = True  # False: plan a goal's wait into the path at once (to measure the deferral against)
        self.visits = True  # False: never pass through a goal that robots drive through (to measure visits against)
        self.detour_factor = DETOUR_FACTOR  # 0: take whatever path the search finds (the daemon's --detour-limit)
        # task -> (the step of its first deferral, the step before which it is not looked at again):
        # derived, not saved (after a restart a task is simply looked at again)
        self.deferred: dict[str, tuple[int, int]] = {}
        self._deferred_try = False  # the last _plan_task put its task off (not a failure)
        # queued tasks tried at least once (the ``first_tries`` counters); derived, not saved
        self.tried_once: set[str] = set()
        self._round: _Round | None = None  # the round a call cut short by its budget left for the next
        # how long a round that went through its pairs is kept for tasks put meanwhile (the
        # daemon: ROUND_REUSE_S; 0, the default, makes a new round on every call after it, so a
        # fleet stepped by a simulation behaves the same whatever the machine's speed)
        self.round_reuse_s = 0.0
        self.round_reuse_from_robots = ROUND_REUSE_FROM_ROBOTS  # smaller fleets: a new round every call
        # a task whose first try failed may be tried once more in the same step, in a later round,
        # if a reservation on its region was let go meanwhile (:meth:`_again_this_step`); off in
        # the pure model (one round a step: nothing would change), on in the daemon
        self.retry_within_step = False

    def assign(self, step: int, epoch: float, step_seconds: float, *, clock: Callable[[], int] | None = None,
               budget_s: float | None = None, interrupt: Callable[[], bool] | None = None) -> list[Message]:
        """Give queued tasks to idle robots and plan them.

        With ``clock`` each plan starts at the step it gives (planning many tasks takes time, and
        a plan stamped with a step already past would reach its robot late).  With ``budget_s``
        planning stops within that many seconds, so the caller can publish what is ready and
        come back (``more_to_assign`` says whether there is more): a task's try is not started
        once the longest try of this call would no longer fit (one try, a search that fails at
        its expansion budget, idle robots moved aside and a second search, took up to 0.4 s
        on the League of Robot Runners' large warehouse with 5,000 robots, where most take a few
        milliseconds).  The first try always runs.  ``interrupt``, if given and true after a
        try, ends the call there as the budget would.

        A call cut short by its budget leaves its round (:class:`_Round`) for the next call of the
        same step to go on with, so the passes over every robot that make a round (who is idle,
        which tasks may be tried, the pool of idle robots) are made once a round, not once a
        slice: with 5,000 robots they took 30-60 ms, and a daemon that plans in 5 ms slices made
        them before every one or two searches (put -> planned p50 6.2 s,
        bench/results/execution-lorr-5000.md).  What changed since the round began is checked
        as each pair comes up: a robot that is no longer idle, available and unclaimed is not
        planned (another is picked), a task no longer queued is not tried; tasks queued and
        robots freed meanwhile are the next round's, which begins as soon as this one ends.
        """
        out: list[Message] = []
        # the budget counts the passes before the first try too (a step's planning time is what
        # LoRR's 1 s bounds), and the first try always runs: with thousands of robots the passes
        # alone can outlast a 5 ms slice, and a check before the first try would end every call
        # with nothing planned (a busy loop: bench/results/execution-lorr-1000.md)
        began = time.perf_counter()
        state = self.state
        state.more_to_assign = False
        state.table.journal_from = step + state.lead_steps  # what is let go before that is the past
        round_ = self._round
        if round_ is None or round_.step != step or round_.done and self.round_due_in() == 0.0:
            round_ = self._round = self._new_round(step, out)
        self.planner.queued_goals = round_.queued_goals
        longest = 0.0  # the longest try of this call: the next one may take as long
        tries = 0
        try:
            while True:
                pair = round_.next_pair(lambda: self._fresh_pair(round_))
                if pair is None:
                    round_.done = True  # tasks put meanwhile may still join, for ROUND_REUSE_S
                    break
                task, robot = pair
                if tries and (budget_s is not None and time.perf_counter() - began + longest > budget_s
                              or interrupt is not None and interrupt()):
                    round_.put_back(pair)  # the next call of this step goes on from here
                    state.more_to_assign = True
                    break
                if task.id not in state.queue:
                    continue  # (planned or failed by this round already)
                if clock is not None:
                    step = clock()
                if task.robot is not None:
                    if not (robot.idle and robot.available):
                        continue  # the robot it names got busy or went away meanwhile: its next round
                elif not round_.may_take(robot):
                    # it was moved aside for a task before this one, or went away meanwhile
                    other = self._pick_robot(task, round_.pool)
                    if other is None:
                        continue
                    robot = other
                tried = time.perf_counter()
                out += self._try(task, robot, step, epoch, step_seconds)
                longest = max(longest, time.perf_counter() - tried)
                tries += 1
        finally:
            self.planner.queued_goals = None
        return out

    def _new_round(self, step: int, out: list[Message]) -> "_Round":
        """The passes over every robot and every queued task that begin a round (the module's
        passes 1 and 2 up to the pairs, which are made as the round goes)."""
        state = self.state
        state.queue.sort(key=lambda t: (-state.tasks[t].priority, state.tasks[t].sequence))
        if self.deferred or self.tried_once:
            queued = set(state.queue)
            self.deferred = {t: d for t, d in self.deferred.items() if t in queued}
            self.tried_once &= queued
        named = {state.tasks[t].robot for t in state.queue}  # kept for the tasks that name them
        claimers = {claimer for claimer, _ in state.claims.values()}
        idle = [r for r in state.robots.values()
                if r.idle and r.available and r.id not in claimers and r.id not in named]
        ready = self._ready(step, idle, out)
        pool = IdlePool(idle, self._search_state, may_take=lambda r: r.idle and r.available
                        and not state.claiming(r.id))
        top = max((t.priority for t in ready), default=None)
        round_ = _Round(step, self._pairs(ready, idle, pool, step), pool, top)
        round_.queued_goals = self.planner.goals_of_queue()  # once a round (0.5 ms with 500 queued)
        return round_

    def round_due_in(self) -> float | None:
        """Seconds until the next call makes a new round (0: it will), or None while the round
        under way still has pairs of its own to plan."""
        round_ = self._round
        if round_ is None:
            return 0.0
        if not round_.done:
            return None
        reuse_s = self.round_reuse_s if len(self.state.robots) >= self.round_reuse_from_robots else 0.0
        return max(0.0, round_.began + reuse_s - time.perf_counter())

    def note_new_task(self, task_id: str) -> None:
        """A task was just accepted: if a round is under way, it joins it, ahead of the round's
        remaining pairs (:meth:`_fresh_pair`), unless the round holds tasks of higher priority.

        Why: a round made at the start of a step runs until its pairs are done, in slices, and a
        task put meanwhile was only looked at by the next round, at the next step.  With 5,000
        robots at 1 s steps that wait was most of a task's put -> planned (p99 0.73-0.92 s); a
        new task's first try mostly finds a path, as the round's order already has it.
        """
        round_ = self._round
        task = self.state.tasks.get(task_id)
        if round_ is not None and task is not None and (round_.top_priority is None
                                                        or task.priority >= round_.top_priority):
            round_.fresh.append(task_id)
            round_.queued_goals.add(self.state.index(task.goal))

    def _fresh_pair(self, round_: "_Round") -> tuple[TaskRecord, RobotRecord] | None:
        """The first task that joined ``round_`` (:meth:`note_new_task`) and may be tried now,
        with its robot: the one it names, or the nearest of the round's idle robots.  A task whose
        goal's cost-to-go table is still being made (the daemon's worker) stays in line for it;
        one that was planned, failed or cannot be paired now is left to the next round."""
        state = self.state
        waiting: list[str] = []  # for their tables: they keep their places
        pair = None
        for n, task_id in enumerate(round_.fresh):
            task = state.tasks.get(task_id)
            if task is None or task_id not in state.queue or task.attempts or task.last_attempt_step == round_.step:
                continue
            if state.heuristic_ready is not None and not state.heuristic_ready(state.index(task.goal)):
                waiting.append(task_id)
                continue
            robot = self._pick_robot(task, round_.pool)
            if robot is not None:
                pair = task, robot
                waiting += round_.fresh[n + 1:]
                break
        round_.fresh = waiting
        return pair

    def _ready(self, step: int, idle: list[RobotRecord], out: list[Message]) -> list[TaskRecord]:
        """The queued tasks that may be tried now, in queue order (pass 1 of the module's doc);
        the statuses of tasks that fail meanwhile go to ``out``."""
        ready = []
        self._reach.clear()
        idle_at = _IdleNodes(idle, self.state.index)  # made on first use: only a gated task asks
        for task_id in self.state.queue:
            task = self.state.tasks[task_id]
            if (task.last_attempt_step == step or step < task.next_attempt_step) \
                    and not self._again_this_step(task, step):
                continue  # it failed this step already, or is backing off after failing again and again
            if task.robot is None and not idle:
                continue  # nobody free for it this round
            if self._still_waiting(task):
                continue  # for the busy robot that will park on its goal: nothing to try before it is done
            deferral = self.deferred.get(task_id)
            if deferral is not None and step < deferral[1]:
                continue  # its goal is driven through until later: not a try, nothing to count
            if self.state.heuristic_ready is not None and not self.state.heuristic_ready(self.state.index(task.goal)):
                continue  # its goal's cost-to-go table is being computed elsewhere (the daemon's worker): next round
            gate = self.gates.get(task_id)
            if gate is not None:
                if self._gate_open(gate, task, idle_at, step):
                    del self.gates[task_id]
                    if self._freed(gate) or step >= gate.deadline:
                        task.tried = []  # the table changed: every robot is a new question
                    elif gate.reach is not None:
                        self._reach[task_id] = gate.reach  # only a robot that can reach the goal
                else:
                    if gate.counted_step != step:
                        gate.counted_step = step
                        self.state.counters.retries_skipped += 1
                        # a try whose answer is known: it counts as one, and the task still fails
                        # after ``max_plan_attempts`` of them (and backs off as after a search)
                        out += self._failed_try(task, *self.state.last_failure_of.get(task_id, ("?", "")), step)
                    continue
            ready.append(task)
        # within a priority level, tasks never tried (a first try is a search that mostly finds a
        # path) go before tasks tried again after failing (whose searches mostly fail, at their
        # expansion budget): with planning in slices (the daemon), a new task otherwise waited
        # behind every retry the round's gates let through
        ready.sort(key=lambda t: (-t.priority, t.attempts > 0))  # stable: queue order within
        return ready

    def _again_this_step(self, task: TaskRecord, step: int) -> bool:
        """May ``task``, whose first try failed earlier in this step, be tried once more in it?
        Only with ``retry_within_step`` (the daemon, whose rounds come many times a step), and
        only if a reservation was let go on its failure region since (its gate's own test).

        Why: the retry gate and the back-off count in steps, and with 1 s steps a task whose
        first try failed waited a whole second whatever changed meanwhile: at 5,000 robots on
        the League of Robot Runners' warehouse such tasks (1 % of them) were most of the
        slowest 1 % of put -> planned.  Once, not again and again: a second failure waits for the
        next step as before.
        """
        if not self.retry_within_step or task.attempts != 1 or task.last_attempt_step != step:
            return False
        gate = self.gates.get(task.id)
        return gate is not None and self._freed(gate)

    def _failed_try(self, task: TaskRecord, robot: str, reason: str, step: int) -> list[Message]:
        """Count a failed try of ``task`` (with ``robot``, for ``reason``): back off, and fail it at
        ``max_plan_attempts``."""
        state = self.state
        task.last_attempt_step = step
        task.attempts += 1
        task.next_attempt_step = step + min(2 ** (task.attempts - 1), state.retry_backoff_steps)
        if task.attempts < state.max_plan_attempts:
            return []
        state.queue.remove(task.id)
        self.gates.pop(task.id, None)
        state.last_failure_of.pop(task.id, None)
        task.state, task.reason = "failed", (
            f"no conflict-free path for robot {robot} to {task.goal} after {task.attempts} attempts"
            + (f" (last search: {reason})" if reason else ""))
        return [self.task_queue.status(task)]

    def _still_waiting(self, task: TaskRecord) -> bool:
        """Is ``task`` waiting for a busy robot that will park on its goal, and still busy?  (Such
        a task is not a failure, and a try would only find the same robot in the way: on a large
        map each try costs the goal's cost-to-go table, and thousands of such tasks cost seconds
        per round.)"""
        if task.waiting_for is None:
            return False
        blocker = self.state.robots.get(task.waiting_for)
        park = self.state.table.parked.get(self.state.index(task.goal))
        return blocker is not None and not blocker.idle and blocker.available and park is not None \
            and park[1] == blocker.id

    def _freed(self, gate: RetryGate) -> bool:
        table = self.state.table
        return table.freed_since(gate.region, gate.since) or gate.slips and table.moving_freed > gate.since

    def _gate_open(self, gate: RetryGate, task: TaskRecord, idle_at: "_IdleNodes", step: int) -> bool:
        """Could a search for ``task`` now find what the last ones did not?"""
        if step >= gate.deadline or self._freed(gate):
            return True
        if task.robot is not None:
            return False
        # an idle robot it has not failed with (one that finished a task elsewhere) is a new
        # question, if it can reach the goal around the walls
        tried = task.tried
        reach = gate.reach
        if reach is None:
            return any(rid not in tried for rid in idle_at.ids)
        return any(rid not in tried and reach[node] for rid, node in idle_at.items())

    def _pairs(self, ready: list[TaskRecord], idle: list[RobotRecord], pool: "IdlePool",
               step: int) -> Iterator[tuple[TaskRecord, RobotRecord]]:
        """Who takes which of the ``ready`` tasks (pass 2 of the module's doc), as the planning
        goes: tasks that name their robot at once, then the others window by window (the pairs of
        one window are planned before the next is matched, with the robots still idle then)."""
        for task in ready:
            if task.robot is not None:
                r = self.state.robots.get(task.robot)
                if r is not None and r.idle and r.available:
                    yield task, r
        unnamed = [t for t in ready if t.robot is None]
        free = list(idle)
        if self.method == "in-order":
            # the first tasks of the queue, ASSIGNMENT_WINDOW times as many as robots are idle: a
            # long queue on a large map would otherwise cost one cost-to-go table per task, per round
            for task in unnamed[: ASSIGNMENT_WINDOW * len(free)]:
                robot = self._pick_robot(task, pool)  # (a robot that failed a task may take the next)
                if robot is not None:
                    yield task, robot
            return
        for priority in sorted({t.priority for t in unnamed}, reverse=True):
            level = [t for t in unnamed if t.priority == priority]
            while level:
                free = [r for r in free if r.idle]  # some were moved aside meanwhile
                if not free:
                    return
                size = min(ASSIGNMENT_WINDOW * len(free), MATCH_BATCH)
                window, level = level[:size], level[size:]
                yield from self._match(window, free, step)  # a robot that failed one may take the next window's

    def _match(self, tasks: list[TaskRecord], robots: list[RobotRecord],
               step: int) -> list[tuple[TaskRecord, RobotRecord]]:
        """A minimum-cost assignment of ``robots`` to ``tasks`` (each robot at most one task, each
        task at most one robot, as many pairs as possible), over the cost-to-go tables."""
        if not tasks or not robots:
            return []
        space = self.state.space
        states = np.fromiter((self._search_state(r) for r in robots), dtype=np.int64, count=len(robots))
        nodes = np.fromiter((self.state.index(r.node) for r in robots), dtype=np.int64, count=len(robots))
        cost = np.empty((len(tasks), len(robots)))
        ids = [r.id for r in robots]
        for i, task in enumerate(tasks):
            row = space.cost_to_go(self.state.index(task.goal))[states]
            row = np.where(row == INF, UNASSIGNABLE, row)
            reach = self._reach.get(task.id)
            if reach is not None:  # walled off from the others: they would fail the same way
                row = np.where(reach[nodes], row, UNASSIGNABLE)
            if task.tried:
                tried = set(task.tried)
                mask = np.fromiter((rid in tried for rid in ids), dtype=bool, count=len(ids))
                if not mask.all():  # passed over until every idle robot has had its go
                    row = np.where(mask, UNASSIGNABLE, row)
                else:
                    task.tried = []  # every idle robot failed it: a new round
            # waiting counts as driving (one cheapest step per step): the old are not left behind
            cost[i] = row - self.aging * space.min_step_cost * (step - task.accepted_step)
        if self.method == "nearest":
            return self._nearest_first(tasks, robots, cost)
        rows, cols = linear_sum_assignment(cost)
        return [(tasks[i], robots[j]) for i, j in zip(rows, cols) if cost[i, j] < UNASSIGNABLE / 2]

    @staticmethod
    def _nearest_first(tasks: list[TaskRecord], robots: list[RobotRecord],
                       cost: np.ndarray) -> list[tuple[TaskRecord, RobotRecord]]:
        """The cheapest pair of all, then the cheapest of what is left, and so on."""
        order = np.argsort(cost, axis=None, kind="stable")
        used_rows, used_cols = np.zeros(len(tasks), dtype=bool), np.zeros(len(robots), dtype=bool)
        pairs = []
        for flat in order:
            i, j = divmod(int(flat), len(robots))
            if used_rows[i] or used_cols[j] or cost[i, j] >= UNASSIGNABLE / 2:
                continue
            used_rows[i] = used_cols[j] = True
            pairs.append((tasks[i], robots[j]))
            if len(pairs) == min(len(tasks), len(robots)):
                break
        return pairs

    def _try(self, task: TaskRecord, robot: RobotRecord, step: int, epoch: float,
             step_seconds: float) -> list[Message]:
        """Plan ``robot`` for ``task``; on failure, count it, gate it, and fail it at the limit."""
        state = self.state
        task.waiting_for = None
        since = state.table.free_events  # frees from now on may change this try's answer
        self._deferred_try = False
        first_try = task.id not in self.tried_once
        self.tried_once.add(task.id)
        messages = self._plan_task(task, robot, step, epoch, step_seconds)
        out = list(messages or [])  # move-aside plans are reserved, so sent, even if the task is not planned
        if first_try:
            state.counters.first_tries += 1
            state.counters.first_tries_planned += task.state == "planned"
        if task.state == "planned":
            state.queue.remove(task.id)
            self.gates.pop(task.id, None)
            self.deferred.pop(task.id, None)
            self.tried_once.discard(task.id)
            state.last_failure_of.pop(task.id, None)
            return out
        if self._deferred_try:
            return out  # put off for its goal, not tried: the robot stays free for the next task
        task.last_attempt_step = step
        if task.waiting_for is not None:
            return out
        if task.robot is None and robot.id not in task.tried:
            task.tried.append(robot.id)
        state.last_failure_of[task.id] = (robot.id, state.last_failure)
        failed = self._failed_try(task, robot.id, state.last_failure, step)
        if failed:
            return out + failed
        if self.gating:
            self._gate(task, robot, since, step)
        return out

    def _gate(self, task: TaskRecord, robot: RobotRecord, since: int, step: int) -> None:
        """Gate ``task`` after a failed try with ``robot``: until its region sees a free (pass 1)."""
        found = self.failure_region
        gate = RetryGate(since, None, None, False, step + RETRY_FALLBACK_STEPS) if found is None else \
            RetryGate(since, found.nodes, found.reach, found.slips, step + RETRY_FALLBACK_STEPS)
        old = self.gates.get(task.id)
        if old is not None:  # another robot of the same round: any change either could use opens it
            gate.since, gate.deadline, gate.slips = old.since, old.deadline, old.slips or gate.slips
            gate.region = None if old.region is None or gate.region is None else np.union1d(old.region, gate.region)
            gate.reach = None if old.reach is None or gate.reach is None else old.reach | gate.reach
        self.gates[task.id] = gate

    def _pick_robot(self, task: TaskRecord, idle: "IdlePool") -> RobotRecord | None:
        """The robot the task names, if idle; else the idle robot with the cheapest route, among
        those that have not failed it since it last failed with every idle robot.

        The cheapest robot by the free map can be the one that cannot go: boxed in, in a dead
        end, by an idle robot that could only move out of its way through where it stands
        (while the next robot would have driven straight there).  So a robot the task failed
        with is passed over (``TaskRecord.tried``) until every idle robot has had its go.
        ``idle`` is the round's pool of idle robots (made once per round: a fleet of thousands
        of robots with thousands of queued tasks must not rescan the fleet per task).
        """
        if task.robot is not None:
            r = self.state.robots.get(task.robot)
            return r if r is not None and r.idle and r.available else None
        return idle.nearest(task, self.state.space.cost_to_go(self.state.index(task.goal)))

    def _search_state(self, robot: RobotRecord) -> int:
        """The (node, heading) search state a robot stands in, cached: asked per task per robot."""
        key = (robot.node, robot.heading)
        search_state = self._state_cache.get(key)
        if search_state is None:
            search_state = self._state_cache[key] = self.state.space.heading_state(self.state.index(robot.node),
                                                                                   robot.heading)
        return search_state

    def _plan_task(self, task: TaskRecord, robot: RobotRecord, step: int, epoch: float,
                   step_seconds: float) -> list[Message] | None:
        """Plan ``robot`` for ``task``, moving idle robots off its goal and route first if need be.

        Returns the messages to send (the plan and the task's status, and any move-aside plans,
        which are reserved and so sent even if the task itself could not be planned), or None.
        """
        out: list[Message] = []
        goal = self.state.index(task.goal)
        self.failure_region = None  # where a free could change a failure's answer (None: anywhere)
        parked = self.state.table.parked_by_other(goal, robot.id)
        if parked is not None:
            blocker = self.state.robots.get(parked[1])
            if blocker is not None and not blocker.idle and blocker.available:
                task.waiting_for = blocker.id  # it will finish and then be moved aside: not a failure
                return None
            if blocker is None or not blocker.idle or not blocker.available:
                self.state.last_failure = f"goal {task.goal} is held by robot {parked[1]}, which is lost or silent"
                self.failure_region = FailureRegion(np.array([goal], dtype=np.int64), None, False)  # until it leaves
                return None  # a lost robot cannot be sent anywhere
            # off the goal, and off the robot's way to it (parked there, it would make that way a detour)
            aside = self.planner.move_aside(blocker, step, epoch, step_seconds,
                                            avoid={goal} | self.planner.free_route(robot, goal), keep={robot.id})
            if aside is None:
                return None  # no free spot for the blocker: one may open anywhere
            out += aside
        plan = None
        route = self._route(robot, goal, step)
        if route is not None and route.goal_wait > GOAL_WAIT_DEFER_STEPS and (self.deferral or self.visits):
            # robots drive through the goal until long after this one could be there
            if self.visits and step - self.deferred.get(task.id, (step, step))[0] >= VISIT_AFTER_STEPS:
                # put off for long already: pass through it between them, and park beyond it
                plan = self.planner.plan_idle_robot(robot, task.id, goal, step, epoch, step_seconds, visit=True,
                                                    max_steps=self._step_limit(route, VISIT_SLACK_STEPS))
            deferral = None if plan is not None else self._defer_for_goal(task, step, route)
            if deferral is not None:
                return out + deferral or None
        limit = self._step_limit(route, DETOUR_SLACK_STEPS) if task.attempts < DETOUR_TRIES else None
        if plan is None:
            plan = self.planner.plan_idle_robot(robot, task.id, goal, step, epoch, step_seconds,
                                                check_walls=task.attempts > 0, max_steps=limit)
        if plan is None:
            moved = self.planner.clear_route(robot, goal, step, epoch, step_seconds, keep={robot.id})
            out += moved
            # the same search on the same table fails the same way: search again only if robots moved
            plan = self.planner.plan_idle_robot(robot, task.id, goal, step, epoch, step_seconds,
                                                max_steps=limit) if moved else None
            if plan is None:
                if robot.idle and not self.state.claiming(robot.id):  # a search ran (or was walled off)
                    here = self.state.table.parked_node_of(robot.id)
                    self.failure_region = self.planner.failure_region(
                        robot.id, here if here is not None else self.state.index(robot.node), goal,
                        step + self.state.lead_steps, any_robot=task.robot is None)
                return out or None
        task.state, task.assigned, task.tried = "planned", robot.id, []
        if task.reason.startswith(DEFERRED_REASON):
            task.reason = ""  # it was put off for its goal: no longer
        # a visit reaches the goal on the way (its first time there), a plan that parks on it at its end
        task.planned_arrival = plan.start_step + (plan.path.index(task.goal) if robot.visiting else len(plan.path) - 1)
        out.append(plan)
        out.append(self.task_queue.status(task))
        return out

    def _route(self, robot: RobotRecord, goal: int, step: int) -> "_Route | None":
        """``robot``'s cheapest route to ``goal`` on the free map, and the wait for the goal that no
        plan of it can avoid; None if there is no route (the search says why).

        A robot may park on the goal only after the last step another robot is planned on it
        (``last_held``), and, with no following, not at the step right after.  It can be there at
        the earliest ``lead_steps`` from now plus the steps of its cheapest route on the free map,
        which are at most that route's cost over the cheapest cost of a step: so any plan waits
        at least the difference (a lower bound; the search may find it must wait more, never less).
        """
        space, state = self.state.space, self.state
        cost = float(space.cost_to_go(goal)[self._search_state(robot)])
        if cost == INF:
            return None
        steps = cost / space.min_step_cost
        last_held = state.table.last_step_held_by_others(goal, robot.id)
        wait = last_held + state.table.gap + 1 - (step + state.lead_steps + steps) if last_held >= 0 else 0.0
        return _Route(steps, max(0.0, wait), last_held)

    def _step_limit(self, route: "_Route | None", slack: int) -> int | None:
        """The most steps a plan along ``route`` may take (:data:`DETOUR_FACTOR`): the route's
        steps times the factor, plus ``slack``, plus the goal's wait that no plan can avoid (at
        most :data:`GOAL_WAIT_DEFER_STEPS`, or the task would be put off); None without the limit
        (``detour_factor`` 0, or no route at all)."""
        if not self.detour_factor or route is None:
            return None
        return int(self.detour_factor * route.steps + route.goal_wait) + slack

    def _defer_for_goal(self, task: TaskRecord, step: int, route: "_Route") -> list[Message] | None:
        """Put ``task`` off: its robot would have to wait ``route.goal_wait`` steps, more than
        :data:`GOAL_WAIT_DEFER_STEPS`, for the goal (:meth:`_route`, pass 3 of the module's doc);
        None if it is not put off after all (no deferral, or put off for long enough).  The
        first time a task is put off, its status says so (``accepted``, reason ``deferred: ...``:
        whoever waits for the task sees why it is not planned yet); the list holds that status,
        or nothing.
        """
        wait, last_held = route.goal_wait, route.last_held
        if not self.deferral:
            return None
        first = self.deferred.get(task.id, (step, step))[0]
        if step - first >= GOAL_DEFER_MAX_STEPS:
            return None  # deferred again and again (robots planned through since): plan it with its wait
        state = self.state
        # looked at again once the wait would be short, and at the latest when a visit may be
        # tried, or when the task is put off no longer (robots planned through the goal for a long
        # time ahead must not put it off for all of it)
        latest = first + (VISIT_AFTER_STEPS if self.visits else GOAL_DEFER_MAX_STEPS)
        again = max(step + 1, min(step + int(wait) - GOAL_WAIT_DEFER_STEPS, latest))
        said = task.id in self.deferred
        self.deferred[task.id] = (first, again)
        state.counters.tasks_deferred += 1
        self._deferred_try = True
        if said:
            return []
        task.reason = (f"{DEFERRED_REASON} robots drive through {task.goal} until step {last_held}; "
                       f"looked at again from step {again}")
        return [self.task_queue.status(task)]


class IdlePool:
    """The idle robots of one round of assignment, as arrays: who is nearest to a goal is one
    vectorised look-up in the goal's cost-to-go table.

    Robots are kept in the order of their ids, so the first of the cheapest is the one the rule
    picks on a tie.  A robot that gets an order during the round (a plan, or moved aside for
    another task), or that is lost or claims a node meanwhile (a round may span several of the
    daemon's slices), is noticed when it would be picked and dropped then (``may_take``): the
    pool is never rebuilt within the round.
    """

    def __init__(self, idle: list[RobotRecord], search_state: Callable[[RobotRecord], int],
                 may_take: Callable[[RobotRecord], bool] = lambda r: r.idle):
        self.may_take = may_take  # still free to take a task (the round may outlast a slice)
        self.robots = sorted(idle, key=lambda r: r.id)
        self.position = {r.id: i for i, r in enumerate(self.robots)}
        self.states = np.fromiter((search_state(r) for r in self.robots), dtype=np.int64, count=len(self.robots))
        self.alive = np.ones(len(self.robots), dtype=bool)

    def _still_idle(self, i: int) -> bool:
        if self.alive[i] and not self.may_take(self.robots[i]):
            self.alive[i] = False
        return bool(self.alive[i])

    def _any_idle(self) -> bool:
        """Is any robot of the pool still idle?  (Those found busy on the way are dropped.)"""
        return any(self._still_idle(int(i)) for i in np.flatnonzero(self.alive))

    def nearest(self, task: TaskRecord, cost_to_go: np.ndarray) -> RobotRecord | None:
        """The idle robot with the least ``cost_to_go``, passing over those ``task`` failed with
        until every idle robot has (then ``task.tried`` starts again)."""
        idle_tried = [i for i in (self.position[rid] for rid in task.tried if rid in self.position)
                      if self._still_idle(i)]
        if not self._any_idle():
            return None
        if task.tried and not idle_tried:
            task.tried = []  # none of the robots it failed with is idle now: a new round
        eligible = self.alive.copy()
        eligible[idle_tried] = False
        while True:
            candidates = np.flatnonzero(eligible)
            if candidates.size == 0:  # every idle robot failed it: a new round
                eligible = self.alive.copy()
                task.tried = []
                continue
            i = int(candidates[np.argmin(cost_to_go[self.states[candidates]])])
            if self._still_idle(i):
                return self.robots[i]
            eligible[i] = False


class _IdleNodes:
    """The idle robots' ids and, when first asked, the node each stands on (the retry gate asks
    only for gated tasks, and with thousands of idle robots the look-ups cost milliseconds)."""

    def __init__(self, idle: list[RobotRecord], index: Callable[[str], int]):
        self.ids = [r.id for r in idle]
        self._idle = idle
        self._index = index
        self._nodes: list[int] | None = None

    def items(self) -> Iterator[tuple[str, int]]:
        if self._nodes is None:
            self._nodes = [self._index(r.node) for r in self._idle]
        return zip(self.ids, self._nodes)


@dataclass
class _Route:
    """A robot's cheapest route to a goal on the free map, as planning's rules see it
    (:meth:`Assignment._route`)."""

    steps: float       # its steps at most: its cost over the cheapest cost of a step
    goal_wait: float   # steps any plan must wait for the goal (robots planned through it earlier), >= 0
    last_held: int     # the last step another robot is planned on the goal (-1: none)


class _Round:
    """One round of assignment: its pairs, made as it goes (:meth:`Assignment._pairs`), and its
    pool of idle robots, kept across the calls of one step that a budget cuts short."""

    def __init__(self, step: int, pairs: Iterator[tuple[TaskRecord, RobotRecord]], pool: IdlePool,
                 top_priority: int | None = None):
        self.step = step
        self.began = time.perf_counter()
        self.done = False  # every pair of its own planned: only tasks that join are left
        self.pool = pool
        self.top_priority = top_priority  # of the tasks the round began with (None: none)
        self.fresh: list[str] = []  # tasks accepted since the round began, that join it
        self.queued_goals: set[int] = set()  # the queued tasks' goals (RobotPlanner.queued_goals)
        self._pairs = pairs
        self._back: list[tuple[TaskRecord, RobotRecord]] = []  # put back, the last first

    def next_pair(self, fresh: Callable[[], tuple[TaskRecord, RobotRecord] | None] | None = None
                  ) -> tuple[TaskRecord, RobotRecord] | None:
        """A task that joined (``fresh``), else the pair put back, else the round's next pair."""
        if self.fresh and fresh is not None:
            pair = fresh()
            if pair is not None:
                return pair
        if self._back:
            return self._back.pop()
        return next(self._pairs, None)

    def put_back(self, pair: tuple[TaskRecord, RobotRecord]) -> None:
        self._back.append(pair)

    def may_take(self, robot: RobotRecord) -> bool:
        return self.pool.may_take(robot)
