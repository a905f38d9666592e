"""Assignment: which idle robot takes which queued task, and the planning of it.

Once per tick (the ``assign`` phase, and again whenever the daemon has time) the queue is taken
in order of priority, then arrival.  A task gets the robot it names when that robot is idle,
otherwise the idle robot with the cheapest route to the goal.  An idle robot parked on the goal
is moved aside first; a busy robot that will park on it is waited for (not a failure).  A task
that cannot be planned is tried again after 1, 2, 4, ... steps (at most
``retry_backoff_steps``) and fails after ``max_plan_attempts``, with the reason of the last
search.
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from chronofleet.shared.fleet.planning import RobotPlanner
from chronofleet.shared.fleet.records import RobotRecord, TaskRecord
from chronofleet.shared.fleet.state import FleetState
from chronofleet.shared.fleet.tasks import TaskQueue
from chronofleet.shared.protocol import Message


class Assignment:
    """Gives queued tasks to idle robots and plans them."""

    def __init__(self, state: FleetState, task_queue: TaskQueue, planner: RobotPlanner):
        self.state = state
        self.task_queue = task_queue
        self.planner = planner
        self._state_cache: dict[tuple[str, float | None], int] = {}  # (node, heading) -> search state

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
        self.state.more_to_assign = False
        self.state.queue.sort(key=lambda t: (-self.state.tasks[t].priority, self.state.tasks[t].sequence))
        named = {self.state.tasks[t].robot for t in self.state.queue}  # kept for the tasks that name them
        idle = [r for r in self.state.robots.values()
                if r.idle and r.available and not self.state.claiming(r.id) and r.id not in named]
        for task_id in list(self.state.queue):
            if budget_s is not None and time.perf_counter() - began > budget_s:
                self.state.more_to_assign = True
                break
            if clock is not None:
                step = clock()
            task = self.state.tasks[task_id]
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
                if task.robot is None and robot.id not in task.tried:
                    task.tried.append(robot.id)
                task.attempts += 1
                task.next_attempt_step = step + min(2 ** (task.attempts - 1), self.state.retry_backoff_steps)
                if task.attempts >= self.state.max_plan_attempts:
                    self.state.queue.remove(task_id)
                    task.state, task.reason = "failed", (
                        f"no conflict-free path for robot {robot.id} to {task.goal} after {task.attempts} attempts"
                        + (f" (last search: {self.state.last_failure})" if self.state.last_failure else ""))
                    out.append(self.task_queue.status(task))
                continue
            self.state.queue.remove(task_id)
        return out

    def _pick_robot(self, task: TaskRecord, idle: list[RobotRecord]) -> RobotRecord | None:
        """The robot the task names, if idle; else the idle robot with the cheapest route, among
        those that have not failed it since it last failed with every idle robot.

        The cheapest robot by the free map can be the one that cannot go: boxed in, in a dead
        end, by an idle robot that could only move out of its way through where it stands
        (while the next robot would have driven straight there).  So a robot the task failed
        with is passed over (``TaskRecord.tried``) until every idle robot has had its go.
        ``idle`` is the round's list of idle robots (made once per round: a fleet of a thousand
        robots with a thousand queued tasks must not rescan the fleet per task).
        """
        if task.robot is not None:
            r = self.state.robots.get(task.robot)
            return r if r is not None and r.idle and r.available else None
        idle[:] = [r for r in idle if r.idle]  # some got orders earlier in this round
        candidates = [r for r in idle if r.id not in task.tried] or idle
        if not candidates:
            return None
        if len(candidates) == len(idle) and task.tried:
            task.tried = []  # every idle robot failed it (or those that did are busy): a new round
        h = self.state.space.cost_to_go(self.state.index(task.goal))
        states = np.fromiter((self._search_state(r) for r in candidates), dtype=np.int64, count=len(candidates))
        costs = h[states]
        cheapest = costs.min()
        return min((r for r, c in zip(candidates, costs) if c == cheapest), key=lambda r: r.id)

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
        parked = self.state.table.parked_by_other(goal, robot.id)
        if parked is not None:
            blocker = self.state.robots.get(parked[1])
            if blocker is not None and not blocker.idle and blocker.available:
                task.waiting_for = blocker.id  # it will finish and then be moved aside: not a failure
                return None
            if blocker is None or not blocker.idle or not blocker.available:
                self.state.last_failure = f"goal {task.goal} is held by robot {parked[1]}, which is lost or silent"
                return None  # a lost robot cannot be sent anywhere
            aside = self.planner.move_aside(blocker, step, epoch, step_seconds, avoid={goal}, keep={robot.id})
            if aside is None:
                return None
            out += aside
        plan = self.planner.plan_idle_robot(robot, task.id, goal, step, epoch, step_seconds,
                                            check_walls=task.attempts > 0)
        if plan is None:
            moved = self.planner.clear_route(robot, goal, step, epoch, step_seconds, keep={robot.id})
            out += moved
            # the same search on the same table fails the same way: search again only if robots moved
            plan = self.planner.plan_idle_robot(robot, task.id, goal, step, epoch, step_seconds) if moved else None
            if plan is None:
                return out or None
        task.state, task.assigned, task.tried = "planned", robot.id, []
        task.planned_arrival = plan.start_step + len(plan.path) - 1
        out.append(plan)
        out.append(self.task_queue.status(task))
        return out
