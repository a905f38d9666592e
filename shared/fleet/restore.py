"""Restart: what is saved of each robot, and the fleet rebuilt from it.

The store (``coordinator/store.py``) saves every robot and task the fleet marked dirty.  A
robot is saved with exactly what the table holds for it (:meth:`Restore.robot_document`), so that
a restarted coordinator rebuilds the same table, including a stranded robot's held stretch, a
claim, or a plan cut short; :meth:`Restore.restore` puts it all back, and where saved records
contradict each other, believes where the robots were last seen over what was planned.
"""

from __future__ import annotations

import itertools
from dataclasses import asdict
from typing import Any

from chronofleet.shared.fleet.history import History
from chronofleet.shared.fleet.presence import Presence
from chronofleet.shared.fleet.records import ASIDE_PREFIX, RobotRecord, TaskRecord
from chronofleet.shared.fleet.state import FleetState
from chronofleet.shared.fleet.tasks import TaskQueue
from chronofleet.shared.reservations import ReservationConflict, TimedPath


class Restore:
    """Saves robots as documents and rebuilds a fleet from saved robots and tasks."""

    def __init__(self, state: FleetState, task_queue: TaskQueue, history: History, presence: Presence):
        self.state = state
        self.task_queue = task_queue
        self.history = history
        self.presence = presence

    def robot_document(self, robot: str) -> dict[str, Any]:
        """What is saved of a robot: its record, and what the table holds for it (exactly, so that a
        restart rebuilds the same table: a stranded robot's held stretch, a claim, a cut plan)."""
        doc = asdict(self.state.robots[robot])
        path, parked, held = self.state.table.snapshot(robot)
        name = self.state.compiled.node_ids
        doc["reservation"] = {
            "first_step": path.first_step if path else None,
            "path": [self.state.table.position_name(p) for p in path.positions] if path else [],
            "parked": [name[parked[0]], parked[1]] if parked else None,
            "held": [[name[n], t] for n, t in held],
            # a node it claimed (said it stands there) that robots are still planned through
            "claim": next((since for n, (claimer, since) in self.state.claims.items() if claimer == robot), None),
        }
        return doc

    def restore(self, robots: list[dict[str, Any]], tasks: list[dict[str, Any]], step: int) -> None:
        """Rebuild robots, tasks and reservations from saved records (:meth:`robot_document`, and
        ``dataclasses.asdict`` of each task).

        Each robot gets back exactly what the table held for it.  Should that contradict another
        robot's (a record written by hand, an older format), the robot is still where it was
        last known: it claims that node, like an announce, and the robots planned through it
        are routed around it; what is wrong is said in :attr:`FleetState.restore_problems`.
        Unfinished tasks that were only accepted are queued again in their original order.
        """
        for doc in tasks:
            task = TaskRecord(**doc)
            self.state.tasks[task.id] = task
        troubled: list[RobotRecord] = []
        for doc in robots:
            doc = dict(doc)
            reservation = doc.pop("reservation", None)
            record = RobotRecord(**doc)
            self.state.robots[record.id] = record
            try:
                self._reserve_saved(record, reservation)
                parked = self.state.table.parked_node_of(record.id)
                if reservation is not None and reservation.get("claim") is not None and parked is not None:
                    self.state.claims[parked] = (record.id, int(reservation["claim"]))
            except (ReservationConflict, KeyError, ValueError) as exc:
                self.state.table.release(record.id)
                self.state.restore_problems.append(f"robot {record.id}: {exc}; it is held where it was last seen, "
                                                   f"{record.node}")
                troubled.append(record)
        for record in troubled:  # after everybody else is back: a fact overrides a plan
            if record.task is not None:
                self.task_queue.hand_back(
                    record, failed=f"robot {record.id}'s saved plan could not be restored",
                    requeued=f"robot {record.id}'s saved plan could not be restored; planned again")
                record.end_order()
            n = self.state.index(record.node)
            park = self.state.table.parked_by_other(n, record.id)
            if park is not None:
                other = self.state.robots.get(park[1])
                self.state.restore_problems.append(f"robots {record.id} and {park[1]} were both saved on {record.node}")
                if other is not None:
                    other.located = False  # neither can be trusted now: both must announce again
                record.located = False
                self.state.table.free_node(n)
            self.presence.place(record, n, step)
        self.history.forget_past(step)  # as every tick does: never a late robot's past, others wait on it
        def waiting(t: TaskRecord) -> bool:  # queued: not given to a robot yet, or between two errands
            holder = self.state.robots.get(t.assigned or "")
            return t.state == "accepted" or (t.errand > 0 and t.state in ("planned", "active")
                                             and (holder is None or holder.task != t.id or holder.goal_reached))
        self.state.queue = [t.id for t in sorted(self.state.tasks.values(), key=lambda t: t.sequence) if waiting(t)]
        self.state.sequence = itertools.count(max((t.sequence for t in self.state.tasks.values()), default=0) + 1)
        aside = [int(r.task[len(ASIDE_PREFIX):]) for r in self.state.robots.values()
                 if r.task and r.task.startswith(ASIDE_PREFIX)]
        self.state.aside_ids = itertools.count(max(aside, default=0) + 1)

    def _reserve_saved(self, record: RobotRecord, reservation: dict[str, Any] | None) -> None:
        """Put back what was saved for ``record``.

        A saved reservation is what the live table held, and the live table only ever let two
        robots' reservations meet where one claimed a node the other was planned through (see
        :meth:`Presence.announce`): so it is put back as it was, and only a node parked or held
        twice is a contradiction.  A record without one (an older format) is reserved along its
        plan, checked, and parked at its end.
        """
        if reservation is None:
            if not record.plan:
                raise ReservationConflict("no saved plan")
            self.state.table.reserve(record.id, TimedPath(record.plan_start,
                                                          [self.state.position(p) for p in record.plan]))
            return
        path = TimedPath(int(reservation["first_step"]), [self.state.position(p) for p in reservation["path"]]) \
            if reservation["path"] else None
        parked = (self.state.index(reservation["parked"][0]), int(reservation["parked"][1])) \
            if reservation["parked"] is not None else None
        held = [(self.state.index(node), int(from_step)) for node, from_step in reservation["held"]]
        for n, _ in ([parked] if parked else []) + held:
            other = self.state.table.parked_by_other(n, record.id)
            if other is not None:
                raise ReservationConflict(f"node {self.state.compiled.node_ids[n]} is also saved for robot {other[1]}")
        self.state.table.put_back(record.id, path, parked, held)
