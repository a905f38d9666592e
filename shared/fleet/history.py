"""The fleet's past: what it keeps of it, what it forgets, and the timeline it answers with.

Two kinds of past matter.  The reservation table's past steps are what robots still waiting
on a late robot check against, so they are forgotten only after ``history_steps`` and never
before their robot has driven them (:meth:`History.forget_past`, the first phase of a tick).
And the plans robots were given and that were replaced since (a re-plan, a move aside, an
announce) are what the timeline query shows; they are kept for the same time
(:meth:`History.remember`, called by every component just before it replaces a plan).
"""

from __future__ import annotations

from collections.abc import Iterable

from typing import Any

from chronofleet.shared.fleet.records import RobotRecord
from chronofleet.shared.fleet.state import FleetState
from chronofleet.shared.protocol import Message


def planned_index(record: RobotRecord, step: int) -> int:
    """The entry of ``record``'s plan it is planned to be on at ``step``.

    After its plan's end a robot stays on the last entry.  A stranded robot goes no further than
    its release, whatever its plan says beyond: it stops there (and settles there, starting its
    next plan from there), so the timeline shows it there and not on the way to a goal it gave up.
    """
    last = len(record.plan) - 1 if record.plan else 0
    if record.stranded:
        last = min(last, max(record.released_index, 0))
    return max(0, min(step - record.plan_start, last))


class History:
    """Forgets the table's old steps and remembers replaced plans, for the timeline query."""

    def __init__(self, state: FleetState):
        self.state = state

    def forget_past(self, step: int, robots: Iterable[str] | None = None) -> list[Message]:
        """Drop reservations older than ``history_steps`` (never before their robot has driven them),
        of every robot or of ``robots`` (a caller may go through the fleet in parts)."""
        before = step - self.state.history_steps
        for robot in self.state.table.robots if robots is None else robots:  # (an unknown robot holds nothing)
            # a late robot's past is not forgotten until it has driven it: others wait on it
            reached = self.state.progress_step(robot)
            self.state.table.forget_before(before if reached >= before else int(reached), robot)
        for robot in self.state.recent if robots is None else robots:
            recent = self.state.recent.get(robot)
            for t in [t for t in recent or () if t < before]:
                del recent[t]  # type: ignore[union-attr]
        return []

    def remember(self, record: RobotRecord, until: int) -> None:
        """Keep the steps before ``until`` of the plan ``record`` is about to replace."""
        plan = record.plan
        if not plan:
            return
        recent = self.state.recent.setdefault(record.id, {})
        for t in range(max(record.plan_start, until - self.state.history_steps), until):
            recent[t] = plan[planned_index(record, t)]

    def timeline_document(self, map_name: str, since: int) -> dict[str, Any]:
        """Every robot's planned positions from step ``since`` on, in the plan-file format.

        Built from each robot's current plan and, before that plan started, the plans it
        replaced (kept for ``history_steps``); a robot with no record for a step was parked on
        its plan's first node (plans start where the robot stands).  These are the planned
        steps, not what late robots actually did: that is what robots report as progress.
        """
        robots = []
        for rid in sorted(self.state.robots):
            record = self.state.robots[rid]
            plan = record.plan or [record.node]
            recent = self.state.recent.get(rid, {})
            end = max(since, record.plan_start + len(plan) - 1)
            path = [recent.get(t, plan[0]) if t < record.plan_start else plan[planned_index(record, t)]
                    for t in range(since, end + 1)]
            robots.append({"id": rid, "start": path[0], "goal": path[-1], "path": path, "cost": 0.0})
        return {"format": "chronofleet-plan", "version": 1, "map": map_name, "planner": "coordinator",
                "start_step": since, "cost_model": self.state.space.cost_model.to_dict(), "stats": {},
                "robots": robots, "unplanned": []}
