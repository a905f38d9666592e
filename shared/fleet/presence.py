"""Where robots are, as they say it: announces, liveliness tokens, silence, and claims.

A robot's announce is a fact to plan around, not a request: it is parked where it says it
stands (:meth:`Presence.announce`, :meth:`Presence.place`), whatever the table planned there.
If other robots are still planned through that node, the robot *claims* it: the release gate
keeps everyone out of it, and every tick routes the robots planned through it off it
(:meth:`Presence.route_off_claims`, the ``claims`` phase), or, for a late robot boxed in behind
the claimer, has the claimer step aside first.  Whether a robot is there at all is told by its
liveliness token (:meth:`Presence.set_alive`) and by whether it still reports
(:meth:`Presence.silent_robots`); what the fleet does about a robot that is gone mid-plan is
:mod:`chronofleet.shared.fleet.faults`'s business.
"""

from __future__ import annotations

from dataclasses import replace

from chronofleet.shared.fleet.history import History
from chronofleet.shared.fleet.planning import RobotPlanner
from chronofleet.shared.fleet.records import ASIDE_PREFIX, RobotRecord
from chronofleet.shared.fleet.state import FleetState
from chronofleet.shared.fleet.tasks import TaskQueue
from chronofleet.shared.protocol import AnnounceReply, Message, RobotPlan
from chronofleet.shared.reservations import ReservationConflict


class Presence:
    """Places robots where they say they are and keeps the others off the nodes they claim."""

    def __init__(self, state: FleetState, task_queue: TaskQueue, history: History, planner: RobotPlanner):
        self.state = state
        self.task_queue = task_queue
        self.history = history
        self.planner = planner

    def announce(self, robot: str, node: str, heading: float | None, step: int) -> AnnounceReply:
        """A robot says where it is: that is a fact to plan around, not a request.

        It is held on that node from now on, whatever the table planned there: every robot
        planned to pass is routed around it (or held back by the release gate until it can be),
        and a task it was executing goes back to the queue (it lost its plan).  Refused only
        when it cannot be true or cannot be trusted: an unknown node, no liveliness token (a
        phantom), or another robot that answers and says it stands on that very node.
        """
        if node not in self.state.graph:
            self.state.counters.reject("unknown-node")
            return AnnounceReply(robot=robot, ok=False, reason=f"node {node!r} is not on map {self.state.graph.name!r}")
        if self.state.require_presence and robot not in self.state.tokens:
            self.state.counters.reject("no-token")
            return AnnounceReply(robot=robot, ok=False, reason=(
                f"robot {robot} has no liveliness token ({robot}/alive): declare it before announcing"))
        n = self.state.index(node)
        park = self.state.table.parked_by_other(n, robot)
        if park is not None:
            other = self.state.robots.get(park[1])
            if other is not None and other.alive and not other.silent and other.located and not other.stranded \
                    and other.node == node:
                self.state.counters.reject("node-contradiction")
                return AnnounceReply(robot=robot, ok=False, reason=(
                    f"robot {other.id} reports that it stands on {node}; two robots cannot stand on one node: "
                    f"check both robots' localisation"))
        record = self.state.robots.get(robot)
        if record is None:
            record = self.state.robots[robot] = RobotRecord(robot, node, heading)
        elif record.task is not None:
            # it comes back mid-order (its own restart): its plan is gone, plan its task again from here
            self.state.outbox += self.task_queue.hand_back(record, failed=f"robot {robot} restarted while executing it",
                                                           requeued=f"robot {robot} restarted; planned again")
            record.end_order()
        self.history.remember(record, step)
        self.state.table.release(robot)
        self.place(record, n, step)
        record.heading, record.alive = heading, True
        record.stranded, record.silent, record.located, record.implausible = False, False, True, 0
        # no task before its first report: one that never reports gets none
        record.reporting = not self.state.require_presence
        record.last_progress_step = step
        return AnnounceReply(robot=robot, ok=True)

    def set_alive(self, robot: str, alive: bool, step: int) -> None:
        """The robot's liveliness token appeared or vanished at ``step``."""
        if alive:
            self.state.tokens.add(robot)
        else:
            self.state.tokens.discard(robot)
        record = self.state.robots.get(robot)
        if record is not None and record.alive != alive:
            record.alive = alive
            record.lost_since = -1 if alive else step
            self.state.dirty_robots.add(robot)

    def silent_robots(self, step: int, timeout_steps: int) -> list[str]:
        """Mark robots (busy or idle) that sent no progress for ``timeout_steps`` steps.

        A hung robot keeps its liveliness token, so only this notices it.  A silent robot gets no
        new task; its reservations stay, so nobody drives into where it may still be.  Returns
        the robots newly marked.
        """
        newly = []
        for r in self.state.robots.values():
            if r.alive and not r.silent and r.last_progress_step >= 0 and step - r.last_progress_step > timeout_steps:
                r.silent = True
                self.state.dirty_robots.add(r.id)
                newly.append(r.id)
        return newly

    def place(self, record: RobotRecord, n: int, step: int) -> None:
        """``record`` stands on node ``n`` from ``step`` on, idle: park it there by claim.

        Another robot parked or holding there is known not to be there (it would have been a
        contradiction): it keeps its other holds, but where it is is unknown until it announces.
        Robots planned through ``n`` are routed around it now if they can be, later otherwise.
        """
        other = self.state.table.free_node(n) if self.state.table.parked_by_other(n, record.id) else None
        if other is not None and other in self.state.robots:
            b = self.state.robots[other]
            if b.task is not None and b.plan and b.progress_index < len(b.plan) - 1:
                pass  # its plan ends there but it has not arrived: routed off like any robot planned through
            else:
                b.located = False  # it was said to stand there, and another robot does
                self.state.events.append(("robot-displaced", {"robot": other, "node": self.state.compiled.node_ids[n],
                                                              "by": record.id}))
            self.state.dirty_robots.add(other)
        self.state.table.claim(record.id, n, step)
        record.node = self.state.compiled.node_ids[n]
        record.plan, record.plan_start = [record.node], step
        record.progress_index, record.released_index = 0, -1
        record.order_update += 1
        self.state.dirty_robots.add(record.id)
        if self._planned_through(n, step, record.id):
            self.state.claims[n] = (record.id, step)

    def _planned_through(self, n: int, step: int, robot: str) -> list[str]:
        """Robots other than ``robot`` planned to be on node ``n`` at ``step`` or later (or next to
        it), or planned there earlier but not there yet (late)."""
        gap = self.state.table.gap
        return sorted({other for t, other in self.state.table.node_steps.get(n, {}).items()
                       if other != robot and (t + gap >= step or self.state.progress_step(other) <= t)})

    def route_off_claims(self, step: int, epoch: float, step_seconds: float) -> list[Message]:
        """Give every robot planned through a node that a robot claimed (it said it stands there)
        a plan that avoids it.

        Each such robot keeps what it was already released for and is planned again from there;
        the node is parked for the claimer, so the search avoids it.  One that cannot be routed
        now is held back by the release gate (:meth:`ReleaseGate.may_enter`) and tried again next step; the
        claimer gets no order meanwhile (its plan would put the late robot first again), except
        to step aside for a late robot boxed in behind it (:meth:`_step_aside_for`).  A robot
        still held back after ``strand_after_steps`` gives its task back, so that the task is
        done by another robot or fails with the reason.  The claim ends when nobody is planned
        through the node any more, or when the claimer has driven off it.
        """
        out: list[Message] = []
        for n, (claimer, since) in list(self.state.claims.items()):
            holder = self.state.robots.get(claimer)
            if holder is None or holder.node != self.state.compiled.node_ids[n]:
                del self.state.claims[n]  # the claimer has driven off (or announced elsewhere)
                continue
            pending = False
            for rid in self._planned_through(n, since, claimer):
                r = self.state.robots.get(rid)
                if r is None or r.task is None or not r.plan or r.stranded:
                    pending = True
                    continue
                messages = self._route_off(r, n, claimer, step, epoch, step_seconds)
                if messages is None and self._planned_through(n, since, claimer) == [r.id]:
                    messages = self._step_aside_for(r, n, step, epoch, step_seconds)
                if messages is None:
                    pending = True
                    if step - since >= self.state.strand_after_steps:
                        where = self.state.compiled.node_ids[n]
                        out += self.task_queue.hand_back(
                            r, failed=f"robot {r.id} is boxed in behind robot {claimer}, which stands on {where}",
                            requeued=f"robot {r.id} is boxed in behind robot {claimer} on {where}; planned again")
                else:
                    out += messages
            if not pending and not self._planned_through(n, since, claimer):
                del self.state.claims[n]
        return out

    def _route_off(self, r: RobotRecord, n: int, claimer: str, step: int, epoch: float,
                   step_seconds: float) -> list[Message] | None:
        """An order update for ``r`` that avoids node ``n`` (claimed by ``claimer``), or None."""
        saved = self.state.table.snapshot(r.id)
        index = self.planner.node_frontier(r)
        goal = None
        if self.state.index(r.plan[-1]) == n:
            goal = self.planner.free_spot(self.state.positions(r)[index], step, avoid={n})
            if goal is None:
                return None
        try:
            self.state.table.truncate(r.id, r.plan_start + index)
            names = self.planner.continue_plan(r, index, step, goal=goal)
        except ReservationConflict:  # what it is released for already runs into the node
            names = None
        if names is None:
            self.state.table.put_back(r.id, *saved)
            return None
        r.plan = names
        r.order_update += 1
        self.state.dirty_robots.add(r.id)
        self.state.counters.plans_sent += 1
        messages: list[Message] = [RobotPlan.from_path(r.id, r.task or "", r.order_update, r.plan_start, names,
                                                       epoch, step_seconds, released_index=r.released_index)]
        if goal is not None:
            why = f"its goal is where robot {claimer} stands"
            messages += self.task_queue.hand_back(r, failed=f"robot {r.id} cannot reach it: {why}",
                                                  requeued=f"{why}; planned again")
        return messages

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
        claimer, since = self.state.claims[n]
        c = self.state.robots.get(claimer)
        if c is None or not c.idle or not c.available:
            return None
        saved_table = {x.id: self.state.table.snapshot(x.id) for x in (c, r)}
        saved_records = {x.id: replace(x) for x in (c, r)}
        index = self.planner.node_frontier(r)
        V = self.state.compiled.node_count
        way = {p if p < V else int(self.state.compiled.edge_target[p - V]) for p in self.state.positions(r)[index:]}
        aside = names = None
        del self.state.claims[n]  # lets the claimer be planned; put back below either way
        here = self.state.positions(r)[index]  # where the late robot waits, however long it has
        try:
            self.state.table.truncate(r.id, r.plan_start + index)
            # it stands there until it is planned again below: the claimer's way aside must not
            # run through it (its kept reservations end at the step it was planned to be there)
            self.state.table.park(r.id, here, r.plan_start + index)
            spot = self.planner.free_spot(n, step, avoid=way | {n}, blocked={here})
            if spot is not None:
                aside = self.planner.plan_idle_robot(c, f"{ASIDE_PREFIX}{next(self.state.aside_ids)}", spot, step,
                                                     epoch, step_seconds)
            if aside is not None:
                names = self.planner.continue_plan(r, index, step)
        except ReservationConflict:
            names = None
        self.state.claims[n] = (claimer, since)
        if aside is None or names is None:
            self.planner.undo(saved_table)
            self.planner.undo_records([c, r], saved_records)
            return None
        r.plan = names
        r.order_update += 1
        self.state.dirty_robots.add(r.id)
        self.state.counters.plans_sent += 1
        self.state.counters.aside_moves += 1
        return [aside, RobotPlan.from_path(r.id, r.task or "", r.order_update, r.plan_start, names, epoch,
                                           step_seconds, released_index=r.released_index)]
