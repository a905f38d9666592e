"""The records the fleet keeps, and the numbers that tune its rules.

Everything the coordinator knows of a robot (:class:`RobotRecord`) and of a task
(:class:`TaskRecord`) is a plain dataclass: the store saves them with ``dataclasses.asdict`` and
rebuilds them with ``RobotRecord(**doc)``, so a field added here is saved and restored as it is.
The constants are the fleet's tuning, in one place, each with the reason for its value.
Nothing here knows the reservation table: this module is the bottom of the package.
"""

from __future__ import annotations

from dataclasses import dataclass, field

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
RESEND_STEPS = 5
"""A robot that reports for this many steps an older order, or less of its order released, than
the coordinator sent has missed a message: its order and release are sent again (at most this
often)."""
DEADLOCK_STEPS = 5
"""A robot held at the release gate this many steps by robots that cannot move either (each held
at the gate too, or standing on a node it claimed) is in a deadlock: the group is planned again."""
DEADLOCK_RETRY_STEPS = 5
"""A group that could not be planned again is tried again this many steps later."""
IMPLAUSIBLE_LIMIT = 5
"""This many implausible progress reports in a row and the robot is taken for silent (given no
task, and stranded like a lost robot if it was driving)."""
RETRY_FALLBACK_STEPS = 16
"""A task whose search failed is tried again when something it ran into is let go (the retry gate,
:mod:`chronofleet.shared.fleet.assignment`), or at the latest this many steps later: a few changes that are
not frees can change a search's answer too (time moving on moves its horizon, a claim ends, new
reservations prune a search that ran out of budget), and they are too rare to be worth tracking."""
ASSIGNMENT_WINDOW = 4
"""A round of assignment looks at the first (this many times the idle robots) tasks of the queue
(a window, for the min-cost match), not all of it: every task gets its turn in queue order, and a
long queue costs no more per round."""
MATCH_BATCH = 128
"""At most this many tasks are matched at once; their plans are made before the next are matched.
A fleet of thousands that starts with every robot idle then never builds a matrix of millions of
pairs, and the cost-to-go tables a batch needs are still cached when its searches run."""
GOAL_WAIT_DEFER_STEPS = 8
"""A task whose robot would have to wait more than this many steps for its goal (others are
planned through it until then, and a robot may park only after the last of them) is not planned
yet: it stays queued, its robot stays free for other tasks, and it is tried again once the wait
would be this short (the goal-wait deferral, :mod:`chronofleet.shared.fleet.assignment`).
Measured on the pure fleet model (200 robots on warehouse-large, one open random task per
robot): planning such waits into the paths made 40 % of every task's time a wait, and the waiting
robots held aisles that later plans had to wait for in turn (bench/results/fleet_throughput.md)."""
DETOUR_FACTOR = 1.1
"""A task's plan may take at most this many times the steps of its robot's cheapest route on the
free map (its cost over the cheapest cost of a step), plus :data:`DETOUR_SLACK_STEPS`, waits
included: a path found that is longer is not taken, and the task is tried again as after a
failed search (the next try picks another robot first, or finds the way clear).  In a busy
fleet the search finds *some* path almost always, and the worst are ruinous: on warehouse-large
with 200 robots, a trip of 11 steps planned as 167 moves around the shelves, because two robots
parked in its aisle (the table knows no end to a park: the robot that finished there may leave
in the next step).  Such a plan keeps its robot for all that time and holds nodes far ahead
that later plans wait and detour for in turn: reservations ran 150-250 steps ahead of the clock
and the throughput fell step after step.  Measured on the pure fleet model (``python -m
chronofleet.bench.fleet_throughput --methods in-order --runs A``, 200 robots, 10 % stalls, 500
steps, seeds 1-6; bench/results/fleet_throughput.md): tasks per 100 steps mean 526 with no limit,
599 with twice the route plus 10 steps (for the first 3 tries), 761 for the first 10 tries
(and visits limited too), 908 with 1.25 times plus 4 for the first 30, 976 with 1.1 times plus 2
(no task failed); 978 with exactly the route plus 2, with one run much lower."""
DETOUR_SLACK_STEPS = 2
"""Steps a plan may take beyond :data:`DETOUR_FACTOR` times its free route (a wait or two)."""
DETOUR_TRIES = 30
"""The detour limit holds for a task's first this many tries; after them, any path found is taken
(a task whose every way is long must still be done, and fails only after ``max_plan_attempts``)."""
VISIT_AFTER_STEPS = 25
"""A task put off for its goal (:data:`GOAL_WAIT_DEFER_STEPS`) this many steps ago, whose goal robots
still drive through for long, is planned as a *visit* if it can be: its robot passes through the
goal between them (the task is done there) and drives on to park on a free spot near it, instead
of waiting for the goal to be free for good.  Not at once: a task put off keeps its robot free
for other tasks, and most goals are free again within a few steps, while a visit keeps the robot
busy on its way to park and threads it through traffic that its stalls then hold up.  Measured
on the pure fleet model (``python -m chronofleet.bench.fleet_throughput --methods in-order --runs
A --seed 1 2 3 4 5``, 200 robots, 10 % stalls): tasks per 100 steps median 492 without visits,
488 for seed 1 with visits at once, 576 (mean 566) after 25 steps, 551 after 35, 560 after 50
(instead of planning the wait, bench/results/fleet_throughput.md)."""
VISIT_SLACK_STEPS = 10
"""A visit's plan (to the goal and on to a spot to park) may take :data:`DETOUR_FACTOR` times the
free route to the goal plus this many steps (the way on to park), or it is not taken (the task is
put off as before).  Without it, visits were the longest plans of all (a median of 29 steps, 266
at most, five times their free routes in all) and cost throughput."""
VISIT_SPOTS = 3
"""A visit (a goal that robots drive through, passed through instead of parked on) tries this
many of the free spots nearest the goal to park on afterwards before it gives up
(:meth:`chronofleet.shared.fleet.planning.RobotPlanner.plan_idle_robot`)."""
GOAL_DEFER_MAX_STEPS = 50
"""A deferred task is looked at again once its wait would be short; if robots planned through the
goal meanwhile make it long again, it is put off again only within this many steps of its first
deferral, then planned with the wait: a goal that robots keep driving through must not starve
its task."""
ASIDE_SPOTS = 3
"""A robot moved aside tries the free spots nearest to it, up to this many, until one can be
reached: the nearest may lie behind the robot it makes way for (which must not be moved), and
with the detour limit a robot that could not make way walled a task's only short way off."""
MAX_ASIDE_DEPTH = 3
"""How deep moving aside may chain: a robot boxed in by idle robots has them move first."""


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
    visiting: str | None = None      # its task's goal, when the plan passes through it and drives on to
    #                                  park elsewhere (a visit: the task is done there); None: the plan's end
    goal_reached: bool = False       # the visit is made: the rest of the plan only parks it

    @property
    def available(self) -> bool:
        """May be given a task: its token is there, it answers (it has since it announced), and we
        know where it is."""
        return self.alive and not self.silent and self.located and self.reporting

    @property
    def idle(self) -> bool:
        return self.task is None

    def end_order(self) -> None:
        """It has no order any more (done, or let go): idle."""
        self.task, self.visiting, self.goal_reached = None, None, False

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
    goals: list[str] = field(default_factory=list)  # every errand's goal, in order ([] : just ``goal``)
    errand: int = 0                  # index in ``goals`` of the errand under way (``goal`` is its goal)
    tried: list[str] = field(default_factory=list)  # idle robots it failed with, passed over until all have

    @property
    def errands(self) -> int:
        return max(1, len(self.goals))


@dataclass
class FleetCounters:
    """Counts for the status queryable."""

    rejected: dict[str, int] = field(default_factory=dict)
    tasks_done: int = 0
    errands_done: int = 0            # every goal reached for a task (a single-goal task's one included)
    plans_sent: int = 0
    aside_moves: int = 0
    stranded: int = 0
    retimed: int = 0
    deadlocks_broken: int = 0
    resent: int = 0
    searches: int = 0                 # single-robot searches run to plan an idle robot for a task
    searches_failed: int = 0          # ... of them, those that found no path
    searches_skipped: int = 0         # searches not run: the goal was walled off by parked robots
    retries_skipped: int = 0          # a failed task passed over: nothing that could change its answer changed
    tasks_deferred: int = 0           # tries put off: the goal is driven through until long after the robot could be there
    visits_planned: int = 0           # tasks planned to pass through such a goal and park beyond it instead
    detours_refused: int = 0          # tries with no path within the task's step limit (the detour limit)
    # tasks tried (their first try since they were queued: again after one is handed back, or
    # after a restart), and those planned at that try: a task's planning latency mostly hangs on
    # this share (one not planned at once waits for a later round; in the daemon, a later step)
    first_tries: int = 0
    first_tries_planned: int = 0

    def reject(self, reason_code: str) -> None:
        self.rejected[reason_code] = self.rejected.get(reason_code, 0) + 1
