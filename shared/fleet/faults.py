"""The fault policy: what the fleet does about robots that stop, vanish or fall behind mid-plan.

A robot that stops while executing a plan may be anywhere on the stretch it was released for,
and the robots planned to pass there after it would wait for it for ever (the release gate is
safe, not live).  Two phases of a tick deal with that, each all of it or nothing:

* ``strand`` (:meth:`FaultPolicy.strand_lost_robots`): a robot without its token or its progress
  for ``strand_after_steps`` is *stranded*: the robots planned through its stretch are routed
  around it, the stretch is held for it, and its task goes back to the queue.  When it comes
  back and has driven what it was released for, it is let go of its stretch and parked
  (:meth:`FaultPolicy.settle`).
* ``retime`` (:meth:`FaultPolicy.retime_late_robots`): a robot that is slow by its own pace and
  more than ``replan_delay_steps`` behind is re-planned at its pace, and the robots that would
  wait for it are routed around its stretch.

Whether a robot is lost or silent is :mod:`chronofleet.shared.fleet.presence`'s (and the progress checks')
call; this module decides what follows from it.
"""

from __future__ import annotations

from chronofleet.shared.fleet.history import History
from chronofleet.shared.fleet.planning import RobotPlanner
from chronofleet.shared.fleet.presence import Presence
from chronofleet.shared.fleet.records import SLOW_PACE, RobotRecord
from chronofleet.shared.fleet.state import FleetState
from chronofleet.shared.fleet.tasks import TaskQueue
from chronofleet.shared.protocol import Message, Release, RobotPlan
from chronofleet.shared.reservations import ReservationConflict


class FaultPolicy:
    """Strands lost robots, re-times late ones, and routes the others around them."""

    def __init__(self, state: FleetState, task_queue: TaskQueue, history: History, planner: RobotPlanner,
                 presence: Presence):
        self.state = state
        self.task_queue = task_queue
        self.history = history
        self.planner = planner
        self.presence = presence
        # the steps before which a failed try is not repeated, per robot
        self._strand_retry: dict[str, int] = {}
        self._retime_retry: dict[str, int] = {}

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
        for x in list(self.state.robots.values()):
            quiet_since = x.last_progress_step if x.alive else x.lost_since
            if x.task is not None and not x.available and not x.stranded and x.plan \
                    and step - quiet_since >= self.state.strand_after_steps and step >= self._strand_retry.get(x.id, 0):
                self._strand_retry[x.id] = step + 5  # a failed try is not repeated every step
                out += self._strand(x, step, epoch, step_seconds)
                if not x.stranded and step - quiet_since >= 2 * self.state.strand_after_steps:
                    out += self.task_queue.hand_back(x, failed=f"robot {x.id} was lost while executing it",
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
        if self.state.replan_delay_steps <= 0:
            return out
        for r in list(self.state.robots.values()):
            if r.task is None or not r.plan or not r.available or r.stranded or r.progress_index >= len(r.plan) - 1:
                continue
            if r.pace >= SLOW_PACE:
                continue  # late from waiting for others: a new plan of its own would not help
            late = step - (r.plan_start + r.progress_index)
            if late > self.state.replan_delay_steps and step >= self._retime_retry.get(r.id, 0):
                self._retime_retry[r.id] = step + self.state.replan_delay_steps
                out += self._reroute(r, step, epoch, step_seconds, keep_x_going=True) or []
        return out

    def _reroute(self, x: RobotRecord, step: int, epoch: float, step_seconds: float,
                 keep_x_going: bool) -> list[Message] | None:
        """The robots planned through ``x``'s stretch after it, re-planned around it (see callers).

        Returns their order updates (and ``x``'s, with ``keep_x_going``), or None if it cannot be
        done now, in which case nothing has changed.
        """
        stretch = self._stretch_of(x)
        gap = self.state.table.gap
        affected: set[str] = set()
        for n, t_n in stretch.items():
            for t, other in self.state.table.node_steps.get(n, {}).items():
                if other != x.id and t + gap >= t_n:
                    affected.add(other)
        reroutes = [self.state.robots[r] for r in sorted(affected)]
        if any(r.task is None or not r.plan or not r.available or r.stranded for r in reroutes):
            return None  # an idle or lost robot in the way: nothing to route now
        if keep_x_going and not reroutes:
            return None  # nobody waits for it: no reason to touch its plan
        saved = {r.id: self.state.table.snapshot(r.id) for r in reroutes + [x]}
        try:
            messages = self._route_around(x, reroutes, stretch, step, epoch, step_seconds, keep_x_going)
        except ReservationConflict:
            messages = None
        if messages is None:
            self.planner.undo(saved)
            return None
        if keep_x_going:
            self.state.counters.retimed += 1
        return messages

    def _stretch_of(self, x: RobotRecord) -> dict[int, int]:
        """Nodes where ``x`` may be (from its progress to its release), with the first plan step.

        A robot on a lane has left the lane's first node (others may already be released through
        it) and is bound for its last: holding that one for good also closes the lane, since no
        plan can drive a lane without arriving at its end.
        """
        positions = self.state.positions(x)
        V = self.state.compiled.node_count
        stretch: dict[int, int] = {}
        last = max(x.progress_index, x.released_index)
        for i in range(x.progress_index, last + 1):
            p = positions[i]
            n = p if p < V else int(self.state.compiled.edge_target[p - V])
            stretch.setdefault(n, x.plan_start + i)
        return stretch

    def _strand(self, x: RobotRecord, step: int, epoch: float, step_seconds: float) -> list[Message]:
        """Route the others around lost ``x``, hold its stretch for it, and hand its task back; or
        nothing at all if the others cannot be routed now."""
        messages = self._reroute(x, step, epoch, step_seconds, keep_x_going=False)
        if messages is None:
            return []  # not now: tried again later, everybody waits safely meanwhile
        messages += self._requeue_task_of(x)
        # it keeps its order: if it comes back it drives on to the end of its release (a robot
        # that is released onto a lane drives to the lane's end, which the stretch holds), and
        # only then is it idle again (:meth:`settle`)
        frontier = self.planner.node_frontier(x)
        if frontier > x.released_index:
            x.released_index = frontier
            messages.append(Release(robot=x.id, order_id=x.task or "", order_update_id=x.order_update,
                                    released_index=frontier))
        x.stranded = True
        self.state.counters.stranded += 1
        self.state.newly_stranded.append(x.id)
        self.state.dirty_robots.add(x.id)
        return messages

    def _route_around(self, x: RobotRecord, reroutes: list[RobotRecord], stretch: dict[int, int], step: int,
                      epoch: float, step_seconds: float, keep_x_going: bool = False) -> list[Message] | None:
        """Re-plan ``reroutes`` around ``x``'s stretch; with ``keep_x_going`` re-plan ``x`` too
        (from its release, after the others), otherwise hold the stretch for it for good."""
        frontier: dict[str, int] = {}
        for r in reroutes:
            index = self.planner.node_frontier(r)
            frontier[r.id] = index
            self.state.table.truncate(r.id, r.plan_start + index)
        self.state.table.truncate(x.id, x.plan_start + self.planner.node_frontier(x))  # a lane is driven to its end
        for n, t_n in stretch.items():
            self.state.table.hold(x.id, n, t_n)
        continued, cut_short = [], []
        for r in reroutes:
            goal = None
            if self.state.index(r.plan[-1]) in stretch:  # where it was going is where x may be
                if keep_x_going:
                    return None  # x will move on: not a reason to take r's task away
                goal = self.planner.free_spot(self.state.positions(r)[frontier[r.id]], step, avoid=set(stretch))
                if goal is None:
                    return None
                cut_short.append(r)
            names = self.planner.continue_plan(r, frontier[r.id], step, goal=goal)
            if names is None:
                return None
            continued.append((r, names))
        if keep_x_going:  # the holds only kept the others off its stretch while they planned
            names = self.planner.continue_plan(x, self.planner.node_frontier(x), step)
            if names is None:
                return None
            continued.append((x, names))
        messages: list[Message] = []
        for r, names in continued:  # only now, when every robot could be routed, change records
            r.plan = names
            r.order_update += 1
            self.state.dirty_robots.add(r.id)
            self.state.counters.plans_sent += 1
            messages.append(RobotPlan.from_path(r.id, r.task or "", r.order_update, r.plan_start, names, epoch,
                                                step_seconds, released_index=r.released_index))
        for r in cut_short:
            why = f"its goal is held by robot {x.id}, which may be standing there"
            messages += self.task_queue.hand_back(r, failed=f"robot {r.id} cannot reach it: {why}",
                                                  requeued=f"{why}; planned again")
        return messages

    def _requeue_task_of(self, x: RobotRecord) -> list[Message]:
        """The lost robot's task: back in the queue, or failed if it named that robot.  The robot
        keeps the order id (``x.task``), so that its progress on it is still understood."""
        return self.task_queue.hand_back(x, failed=f"robot {x.id} was lost while executing it",
                                         requeued=f"robot {x.id} was lost; planned again")

    def settle(self, x: RobotRecord, step: int) -> list[Message]:
        """A stranded robot is back and has driven all it was released for: it stands on its
        plan's node there.  Its stretch is let go and it parks where it is, idle."""
        here = self.state.positions(x)[x.progress_index]
        if here >= self.state.compiled.node_count:
            return []  # still on a lane: it drives on to the lane's end
        self.history.remember(x, step)
        self.state.table.release(x.id)
        x.end_order()
        self.presence.place(x, here, step)
        x.stranded = False
        self.state.events.append(("robot-settled", {"robot": x.id, "node": x.node, "step": step}))
        return []
