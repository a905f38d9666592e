"""Progress reports: which to believe, what they say about a robot's pace, and the end of a plan.

A robot reports where it is after every step it drives.  A report is checked before it
changes anything (:meth:`ProgressReports._implausible`): old news is ignored, and a report that
cannot be true (from the future, off the plan, beyond the release, faster than one entry per
step) is counted and, repeated, makes the robot count as silent.  A believed report advances the
robot along its plan (which is what releases the robots that wait for it), measures its pace
(the share of its chances to move that it took, which planning uses for slow robots), and at
the plan's end finishes the task (or, on a plan that passes through the task's goal to park
beyond it, the goal does: a *visit*); a stranded robot that is back is settled by the fault policy.
A report also says which order the robot drives and how much of it it knows is released: a robot
that missed a message is sent its order and release again (:meth:`ProgressReports.send_again_if_missed`).
"""

from __future__ import annotations

from chronofleet.shared.fleet.faults import FaultPolicy
from chronofleet.shared.fleet.records import (FUTURE_STEPS, IMPLAUSIBLE_LIMIT, PACE_SMOOTHING, RESEND_STEPS, STALE_STEPS,
                                  RobotRecord)
from chronofleet.shared.fleet.state import FleetState
from chronofleet.shared.fleet.tasks import TaskQueue
from chronofleet.shared.plan import is_edge_position
from chronofleet.shared.protocol import Message, Release, RobotPlan


class ProgressReports:
    """Checks and applies the robots' progress reports."""

    def __init__(self, state: FleetState, task_queue: TaskQueue, faults: FaultPolicy):
        self.state = state
        self.task_queue = task_queue
        self.faults = faults
        # robot -> ((order, update, release) sent to it, the first report since it was): a missed message shows
        self._sent: dict[str, tuple[tuple[str | None, int, int], int]] = {}
        self._resent_at: dict[str, int] = {}

    def progress(self, robot: str, step: int, node: str, heading: float | None, order_id: str | None,
                 plan_index: int | None = None, released_index: int | None = None, *,
                 now: int | None = None) -> list[Message]:
        """A robot reports where it is; finish its task when it has reached its plan's end.

        ``plan_index`` (the index of its plan it has reached) is what releases the robots that
        wait for it; robots that do not send it are taken to be where the plan says if they are
        there.  ``released_index`` (the release the robot knew of when it drove) measures its
        pace; without it, it is not measured.  ``now`` is the coordinator's step.

        A report is checked before it changes anything (:meth:`_implausible`): one that cannot
        be true is counted (``implausible-progress``), noted in :attr:`FleetState.events`, and
        otherwise ignored; a robot that sends nothing else is taken for silent.
        """
        record = self.state.robots.get(robot)
        if record is None:
            self.state.counters.reject("unknown-robot")
            return []
        if node not in self.state.graph:
            self.state.counters.reject("unknown-node")
            return []
        counting = record.task is not None and order_id == record.task and bool(record.plan)
        if counting and plan_index is None:
            plan_index = self._index_of_uncounted(record, step, node)
        if now is not None and step < now - STALE_STEPS or step < record.last_progress_step \
                or counting and plan_index is not None and plan_index < record.progress_index:
            # old news (a late message, a replay, or what we heard first was a lie): nothing to learn
            self.state.counters.reject("stale-progress")
            return []
        why = self._implausible(record, step, node, plan_index if counting else None, now)
        if why is not None:
            self.state.counters.reject("implausible-progress")
            if step > record.implausible_step:  # per step: a flood of lies between two true reports is one
                record.implausible += 1
                record.implausible_step = step
            self.state.events.append(("implausible-progress", {"robot": robot, "step": step, "reason": why}))
            if record.implausible >= IMPLAUSIBLE_LIMIT and not record.silent:
                record.silent = True  # what it says cannot be trusted: like a robot that says nothing
                self.state.dirty_robots.add(robot)
                self.state.events.append(("robot-implausible", {"robot": robot, "reports": record.implausible}))
            return []
        record.implausible = 0
        record.reporting = True
        record.last_progress_step = step
        record.silent = False
        record.node = node
        if heading is not None:
            record.heading = heading
        self.state.dirty_robots.add(robot)
        out: list[Message] = self.send_again_if_missed(record, step, order_id, released_index, now)
        task = self.state.tasks.get(record.task) if record.task else None
        if task is not None and task.state == "planned" and order_id == task.id and task.assigned == robot:
            task.state = "active"
            out.append(self.task_queue.status(task))
        if counting:
            assert plan_index is not None
            before = record.progress_index
            record.progress_index = max(record.progress_index, plan_index)
            if released_index is not None:
                self._observe_pace(record, before, step, released_index)
            if record.stranded:
                if record.progress_index >= record.released_index:
                    out += self.faults.settle(record, step)  # back, and done with what it was released for
            else:
                if node == record.visiting and not record.goal_reached:
                    record.goal_reached = True  # passed through its goal (a visit): its task is done here
                    out += self._task_reached(record)
                if record.progress_index == len(record.plan) - 1 and node == record.plan[-1]:
                    out += self._finish(record)
        return out

    def send_again_if_missed(self, record: RobotRecord, step: int, order_id: str | None,
                             released_index: int | None, now: int | None = None) -> list[Message]:
        """Send ``record``'s order and release again if its reports say it missed them.

        Messages to a robot can be lost: the coordinator may be killed between committing a
        change and publishing it, or the robot may be paused while it was sent.  The robot
        would then wait for ever at its old release (safe, but its task is never done).  Its
        reports say which order it drives and how much of it it knows is released.  When the
        coordinator's order and release for it have stayed the same for ``RESEND_STEPS`` reports
        and the robot still reports another order, or less released, the message was lost, not
        on its way.  (A robot that follows another closely is a release behind a release that
        grows every step: that is not a lost message, and the unchanged-for rule tells them apart.)
        The count starts at the coordinator's step ``now`` when it first sees the change, so
        that a backlog of reports made before the change was published cannot count.
        """
        clock = self.state.clock
        sent = (record.task, record.order_update, record.released_index)
        if self._sent.get(record.id, (None, -1))[0] != sent:
            self._sent[record.id] = (sent, step if now is None else max(step, now))  # since the change
        behind = clock is not None and record.task is not None and bool(record.plan) and not record.stranded and (
            order_id != record.task or released_index is not None and released_index < record.released_index)
        if not behind or clock is None or record.task is None:
            return []
        since = self._sent[record.id][1]
        if step - since < RESEND_STEPS or step - self._resent_at.get(record.id, -RESEND_STEPS) < RESEND_STEPS:
            return []
        self._resent_at[record.id] = step
        self.state.counters.resent += 1
        self.state.events.append(("order-sent-again", {"robot": record.id, "order": record.task,
                                                       "released_index": record.released_index, "step": step}))
        epoch, step_seconds = clock
        return [RobotPlan.from_path(record.id, record.task, record.order_update, record.plan_start, record.plan,
                                    epoch, step_seconds, released_index=record.released_index),
                Release(robot=record.id, order_id=record.task, order_update_id=record.order_update,
                        released_index=record.released_index)]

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
          for, not due after ``step``, advanced by at most one move per step since its last
          report (a late robot passes its plan's waits at once), and the reported node is the plan's at that index (a lane's
          first node while on the lane).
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
        if record.plan_start + plan_index > step + 1:
            return f"plan index {plan_index} is due at step {record.plan_start + plan_index}, after step {step}"
        elapsed = step - record.last_progress_step if record.last_progress_step >= 0 else last
        moves = self._moves_between(record, record.progress_index, plan_index)
        if moves > max(elapsed, 0):
            return (f"plan index {plan_index} is {moves} moves on from "
                    f"{record.progress_index} in {max(elapsed, 0)} steps")
        expected = self._node_at(record, plan_index)
        if node != expected:
            return f"it reports {node} but plan index {plan_index} is at {expected}"
        return None

    @staticmethod
    def _moves_between(record: RobotRecord, start: int, end: int) -> int:
        """How many entries of ``record``'s plan after ``start`` up to ``end`` are a step of driving
        (they change its position, or are on a lane, where every step is one):
        a robot makes one move a step at most, and passes its plan's waits at once when it is
        late (a wait only lets others pass first, and the release gate orders it behind them)."""
        plan = record.plan
        return sum(1 for i in range(start + 1, end + 1) if plan[i] != plan[i - 1] or is_edge_position(plan[i]))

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
        positions = self.state.positions(record)
        if min(released, record.released_index) > before and record.plan_start + before + 1 <= step \
                and positions[before + 1] != positions[before]:
            record.pace_step = step
            record.pace += PACE_SMOOTHING * ((record.progress_index > before) - record.pace)

    def _finish(self, record: RobotRecord) -> list[Message]:
        """``record`` has reached its plan's end: it is idle again, and its task is reached (unless
        it was on the way, a visit)."""
        out = [] if record.goal_reached else self._task_reached(record)
        record.end_order()
        return out

    def _task_reached(self, record: RobotRecord) -> list[Message]:
        """``record`` has reached its task's goal: the task is done, or, if errands are left, queued
        for the next one with ``record`` (it belongs to it from now on)."""
        out: list[Message] = []
        task = self.state.tasks.get(record.task or "")
        if task is not None and task.assigned == record.id and task.state in ("planned", "active"):
            if task.errand + 1 < task.errands:
                task.errand += 1
                task.goal = task.goals[task.errand]
                task.robot = record.id  # LoRR's rule: after its first errand a task stays with its robot
                task.state, task.planned_arrival, task.attempts = "active", None, 0
                task.last_attempt_step, task.next_attempt_step = -1, 0
                self.state.counters.errands_done += 1
                self.state.queue.append(task.id)
            else:
                task.state = "done"
                self.state.counters.tasks_done += 1
                self.state.counters.errands_done += 1
            out.append(self.task_queue.status(task))
        return out
