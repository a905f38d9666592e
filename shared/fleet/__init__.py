"""The coordinator's brain, without any I/O: robots, tasks and the live reservation table.

The daemon (``coordinator/daemon.py``) feeds a :class:`Fleet` what arrives over Zenoh, with the
current step of its clock, and publishes the messages it returns.  Keeping this logic pure
makes every rule here testable in microseconds, and the daemon a thin shell.

The package
-----------
:class:`Fleet` is a facade: the whole public API, and nothing else.  What a fleet knows lives in
one :class:`~chronofleet.shared.fleet.state.FleetState` (the reservation table, robots, tasks, claims), and
each module below is one component that reads and writes it for one purpose (rmf_traffic's cut
of one database and components around it).  Each module imports only those above it here:

===================  ==========================================================================
module               answers
===================  ==========================================================================
``walk``             Can a robot reach a node at all around the parked robots?  (compiled)
``records``          What is known of a robot, of a task?  The tuning constants.
``state``            Where is everything held?  (and: which index is this node, which step
                     has that robot reached?)
``history``          What of the past is kept (for the timeline query) and what is forgotten?
``tasks``            Is this task accepted?  In what order does the queue run?  How does a
                     task come back when its robot cannot finish it?
``release_gate``     How far along its plan may a robot drive now?
``planning``         What is this robot's plan?  (a new order, a plan continued from where it
                     is, an idle robot moved aside)
``presence``         Where does a robot say it stands, is it there at all, and who must be
                     routed off a node it claimed?
``faults``           What happens when a robot is lost, silent or slow mid-plan?
``deadlocks``        Which robots wait for each other for ever, and how are they planned again?
``progress``         Which progress reports are true, how fast is the robot, is its task done?
``assignment``       Which idle robot takes which queued task?
``restore``          What is saved of a robot, and how is a fleet rebuilt after a restart?
===================  ==========================================================================

A tick (:meth:`Fleet.tick_phases`) runs, in order: ``forget`` (history), ``strand`` (faults),
``claims`` (presence), ``retime`` (faults), ``deadlocks`` (deadlocks), ``assign`` (assignment),
``release`` (release gate).  Between ticks the daemon hands over messages as they arrive: announces and liveliness
(presence), progress (progress), tasks (tasks).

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

import time
from typing import Any, Callable, Iterable

from chronofleet.shared.compiled import CompiledGraph
from chronofleet.shared.costs import CostModel
from chronofleet.shared.fleet.assignment import Assignment
from chronofleet.shared.fleet.deadlocks import DeadlockBreaker
from chronofleet.shared.fleet.faults import FaultPolicy
from chronofleet.shared.fleet.history import History
from chronofleet.shared.fleet.lateness import LateShadows
from chronofleet.shared.fleet.planning import RobotPlanner
from chronofleet.shared.fleet.presence import Presence
from chronofleet.shared.fleet.progress import ProgressReports
from chronofleet.shared.fleet.records import (ASIDE_PREFIX, DEADLOCK_STEPS, DETOUR_FACTOR, DETOUR_TRIES, FUTURE_STEPS,
                                  IMPLAUSIBLE_LIMIT, MAX_ASIDE_DEPTH, MAX_DWELL, PACE_SMOOTHING, RESEND_STEPS, SLOW_PACE,
                                  STALE_STEPS, FleetCounters, RobotRecord, TaskRecord)
from chronofleet.shared.fleet.release_gate import ReleaseGate
from chronofleet.shared.fleet.restore import Restore
from chronofleet.shared.fleet.state import FleetState
from chronofleet.shared.fleet.tasks import TaskQueue
from chronofleet.shared.graph import Graph
from chronofleet.shared.protocol import AnnounceReply, Message, TaskRequest, TaskStatus
from chronofleet.shared.reservations import ReservationTable
from chronofleet.shared.search_space import SearchSpace

__all__ = [
    "ASIDE_PREFIX", "DEADLOCK_STEPS", "DETOUR_FACTOR", "DETOUR_TRIES", "FUTURE_STEPS", "IMPLAUSIBLE_LIMIT", "MAX_ASIDE_DEPTH", "MAX_DWELL",
    "PACE_SMOOTHING", "RESEND_STEPS", "SLOW_PACE", "STALE_STEPS", "Fleet", "FleetCounters", "FleetState", "RobotRecord", "TaskRecord",
]


class Fleet:
    """Robots, tasks and the reservation table of one fleet on one map."""

    def __init__(self, graph: Graph, cost_model: CostModel | None = None, *, lead_steps: int = 2,
                 history_steps: int = 32, max_plan_attempts: int = 100, gap: int = 1,
                 expansion_budget: int = 30_000, strand_after_steps: int = 100, replan_delay_steps: int = 0,
                 retry_backoff_steps: int = 1, require_presence: bool = False, heuristic: str = "auto",
                 heuristic_weight: float = 1.0, detour_factor: float = DETOUR_FACTOR):
        self.state = state = FleetState(
            graph, cost_model, lead_steps=lead_steps, history_steps=history_steps,
            max_plan_attempts=max_plan_attempts, gap=gap, expansion_budget=expansion_budget,
            strand_after_steps=strand_after_steps, replan_delay_steps=replan_delay_steps,
            retry_backoff_steps=retry_backoff_steps, require_presence=require_presence, heuristic=heuristic,
            heuristic_weight=heuristic_weight)
        self.history = History(state)
        self.task_queue = TaskQueue(state)
        self.gate = ReleaseGate(state)
        self.planner = RobotPlanner(state, self.history, self.gate)
        self.presence = Presence(state, self.task_queue, self.history, self.planner)
        self.faults = FaultPolicy(state, self.task_queue, self.history, self.planner, self.presence)
        self.progress_reports = ProgressReports(state, self.task_queue, self.faults)
        self.assignment = Assignment(state, self.task_queue, self.planner)
        self.assignment.detour_factor = detour_factor  # a plan's most steps over its free route's (0: no limit)
        self.deadlocks = DeadlockBreaker(state, self.task_queue, self.planner, self.gate)
        self.restorer = Restore(state, self.task_queue, self.history, self.presence)
        self.late_shadows = LateShadows()  # late robots where they may still be, for the searches

    # -- robots -------------------------------------------------------------------------
    def announce(self, robot: str, node: str, heading: float | None, step: int) -> AnnounceReply:
        """A robot says where it is (:meth:`Presence.announce`)."""
        return self.presence.announce(robot, node, heading, step)

    def set_alive(self, robot: str, alive: bool, step: int) -> None:
        """The robot's liveliness token appeared or vanished at ``step``."""
        self.presence.set_alive(robot, alive, step)

    def silent_robots(self, step: int, timeout_steps: int) -> list[str]:
        """Mark robots that sent no progress for ``timeout_steps``; the newly marked."""
        return self.presence.silent_robots(step, timeout_steps)

    def progress(self, robot: str, step: int, node: str, heading: float | None, order_id: str | None,
                 plan_index: int | None = None, released_index: int | None = None, *,
                 now: int | None = None) -> list[Message]:
        """A robot reports where it is (:meth:`ProgressReports.progress`)."""
        return self.progress_reports.progress(robot, step, node, heading, order_id, plan_index, released_index,
                                              now=now)

    def dwell_of(self, record: RobotRecord) -> int:
        """Steps to stand before each move when planning ``record`` (:meth:`RobotPlanner.dwell_of`)."""
        return self.planner.dwell_of(record)

    # -- tasks --------------------------------------------------------------------------
    def check_task(self, task: TaskRequest) -> tuple[str, str] | None:
        """Why ``task`` cannot be accepted, as (reason code, sentence), or None if it can."""
        return self.task_queue.check_task(task)

    def submit(self, task: TaskRequest, step: int) -> list[Message]:
        """Accept or reject a decoded task.  Returns its status message.  An accepted task joins
        the assignment round under way, if any (:meth:`Assignment.note_new_task`)."""
        out = self.task_queue.submit(task, step)
        if out and isinstance(out[0], TaskStatus) and out[0].state == "accepted":
            self.assignment.note_new_task(task.id)
        return out

    def reject_undecodable(self, code: str) -> None:
        """Count a message that could not be taken in, under ``code``."""
        self.state.counters.reject(code)

    def task_counts(self) -> dict[str, int]:
        """How many tasks are in each state."""
        return self.task_queue.task_counts()

    def task_status(self, task_id: str) -> TaskStatus | None:
        """The status of task ``task_id`` as it is now, or None for a task never accepted or rejected."""
        task = self.state.tasks.get(task_id)
        return None if task is None else self.task_queue.current_status(task)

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
        self.state.clock = (epoch, step_seconds)  # for what is sent between ticks (orders sent again)
        return [
            ("forget", lambda: self.forget_past(step)),
            ("strand", lambda: self.strand_lost_robots(step, epoch, step_seconds)),
            ("claims", lambda: self.route_off_claims(step, epoch, step_seconds)),
            ("retime", lambda: self.retime_late_robots(step, epoch, step_seconds)),
            ("deadlocks", lambda: self.break_deadlocks(step, epoch, step_seconds)),
            ("assign", lambda: self.assign(step, epoch, step_seconds, clock=clock, budget_s=budget_s)),
            ("release", lambda: self.extend_releases(step)),
        ]

    def forget_past(self, step: int, robots: Iterable[str] | None = None) -> list[Message]:
        """Drop reservations older than ``history_steps`` (:meth:`History.forget_past`)."""
        return self.history.forget_past(step, robots)

    def strand_lost_robots(self, step: int, epoch: float, step_seconds: float) -> list[Message]:
        """Deal with robots lost mid-plan (:meth:`FaultPolicy.strand_lost_robots`)."""
        return self.faults.strand_lost_robots(step, epoch, step_seconds)

    def route_off_claims(self, step: int, epoch: float, step_seconds: float) -> list[Message]:
        """Route robots off nodes that robots claimed (:meth:`Presence.route_off_claims`)."""
        return self.presence.route_off_claims(step, epoch, step_seconds)

    def retime_late_robots(self, step: int, epoch: float, step_seconds: float) -> list[Message]:
        """Re-plan around slow, late robots (:meth:`FaultPolicy.retime_late_robots`)."""
        return self.faults.retime_late_robots(step, epoch, step_seconds)

    def break_deadlocks(self, step: int, epoch: float, step_seconds: float) -> list[Message]:
        """Plan again groups of robots that wait for each other (:meth:`DeadlockBreaker.break_deadlocks`)."""
        return self.deadlocks.break_deadlocks(step, epoch, step_seconds)

    def assign(self, step: int, epoch: float, step_seconds: float, *, clock: Callable[[], int] | None = None,
               budget_s: float | None = None, interrupt: Callable[[], bool] | None = None) -> list[Message]:
        """Give queued tasks to idle robots and plan them (:meth:`Assignment.assign`), with late
        robots held where they may still be (:class:`LateShadows`).  Making the shadows counts
        against ``budget_s``: with 5,000 robots it takes tens of milliseconds, and a step's
        planning must still end within its budget (LoRR's 1 s a step).  ``interrupt`` ends the
        call between two tries as the budget would (the daemon: a message that must not wait)."""
        began = time.perf_counter()
        if self.assignment.shadow_late:
            self.late_shadows.update(self.state, step)
        else:
            self.late_shadows.clear(self.state)
        if budget_s is not None:
            budget_s = max(0.0, budget_s - (time.perf_counter() - began))
        return self.assignment.assign(step, epoch, step_seconds, clock=clock, budget_s=budget_s, interrupt=interrupt)

    def may_enter(self, record: RobotRecord, index: int) -> bool:
        """True if ``record`` may drive on to ``plan[index]`` now (:meth:`ReleaseGate.may_enter`)."""
        return self.gate.may_enter(record, index)

    def extend_releases(self, step: int, robots: Iterable[str] | None = None) -> list[Message]:
        """Release more of every plan (or of ``robots``' plans) as far as its dependencies allow;
        one message per change."""
        return self.gate.extend_releases(step, robots)

    def release_waiting_on(self, robots: set[str], step: int) -> list[Message]:
        """Release more of the plans that waited for ``robots``, which just reported progress
        (:meth:`ReleaseGate.release_waiting_on`)."""
        return self.gate.release_waiting_on(robots, step)

    # -- views and restart --------------------------------------------------------------
    def timeline_document(self, map_name: str, since: int) -> dict[str, Any]:
        """Every robot's planned positions from step ``since`` on, in the plan-file format."""
        return self.history.timeline_document(map_name, since)

    def robot_document(self, robot: str) -> dict[str, Any]:
        """What is saved of a robot (:meth:`Restore.robot_document`)."""
        return self.restorer.robot_document(robot)

    def restore(self, robots: list[dict[str, Any]], tasks: list[dict[str, Any]], step: int) -> None:
        """Rebuild robots, tasks and reservations from saved records (:meth:`Restore.restore`)."""
        self.restorer.restore(robots, tasks, step)

    # -- what the fleet knows (held in :attr:`state`) -----------------------------------
    @property
    def graph(self) -> Graph:
        return self.state.graph

    @property
    def compiled(self) -> CompiledGraph:
        return self.state.compiled

    @property
    def space(self) -> SearchSpace:
        return self.state.space

    @property
    def table(self) -> ReservationTable:
        return self.state.table

    @property
    def robots(self) -> dict[str, RobotRecord]:
        return self.state.robots

    @property
    def tasks(self) -> dict[str, TaskRecord]:
        return self.state.tasks

    @property
    def queue(self) -> list[str]:
        """Ids of the accepted tasks waiting for a robot."""
        return self.state.queue

    @property
    def counters(self) -> FleetCounters:
        return self.state.counters

    @property
    def dirty_tasks(self) -> set[str]:
        """Tasks changed since the store last saved them (the store empties it)."""
        return self.state.dirty_tasks

    @property
    def dirty_robots(self) -> set[str]:
        """Robots changed since the store last saved them (the store empties it)."""
        return self.state.dirty_robots

    @property
    def tokens(self) -> set[str]:
        """Robots whose liveliness token is present now."""
        return self.state.tokens

    @property
    def outbox(self) -> list[Message]:
        """Messages of calls that answer something else (announce); the shell sends and empties it."""
        return self.state.outbox

    @outbox.setter
    def outbox(self, messages: list[Message]) -> None:
        self.state.outbox = messages

    @property
    def events(self) -> list[tuple[str, dict[str, Any]]]:
        """(event, fields) for the shell to log; it empties it."""
        return self.state.events

    @events.setter
    def events(self, events: list[tuple[str, dict[str, Any]]]) -> None:
        self.state.events = events

    @property
    def newly_stranded(self) -> list[str]:
        """Robots stranded since the shell last logged them; it empties the list."""
        return self.state.newly_stranded

    @property
    def more_to_assign(self) -> bool:
        """The last :meth:`assign` stopped at its time budget with tasks left to try."""
        return self.state.more_to_assign

    @property
    def last_failure(self) -> str:
        """Why the last search (or planning attempt) failed."""
        return self.state.last_failure

    @property
    def restore_problems(self) -> list[str]:
        """What was wrong with the saved records :meth:`restore` was given."""
        return self.state.restore_problems

    @property
    def _claims(self) -> dict[int, tuple[str, int]]:
        """Nodes robots claimed -> (robot, step) (the tests compare it across a restart)."""
        return self.state.claims

    @property
    def lead_steps(self) -> int:
        return self.state.lead_steps

    @property
    def history_steps(self) -> int:
        return self.state.history_steps

    @property
    def max_plan_attempts(self) -> int:
        return self.state.max_plan_attempts

    @property
    def expansion_budget(self) -> int:
        return self.state.expansion_budget

    @property
    def strand_after_steps(self) -> int:
        return self.state.strand_after_steps

    @property
    def replan_delay_steps(self) -> int:
        return self.state.replan_delay_steps

    @property
    def retry_backoff_steps(self) -> int:
        return self.state.retry_backoff_steps

    @property
    def require_presence(self) -> bool:
        return self.state.require_presence
