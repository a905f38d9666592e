"""The task queue: which tasks are accepted, in what order they wait, and how they come back.

A task is checked before it is accepted (duplicate id, unknown goal or robot, a goal no robot
can reach), then queued by priority and arrival.  Whatever happens to the robot that executes
it later (it restarts, it is lost, it is boxed in, its goal is taken), the task comes back here
the one same way (:meth:`TaskQueue.hand_back`): queued again, or failed with the reason if it
named that robot.  Every change of a task's state leaves through :meth:`TaskQueue.status`,
which also marks it for the store.  Who takes a queued task is :mod:`chronofleet.shared.fleet.assignment`'s
business.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix  # type: ignore[import-untyped]
from scipy.sparse.csgraph import connected_components  # type: ignore[import-untyped]

from chronofleet.shared.compiled import CompiledGraph
from chronofleet.shared.fleet.records import ASIDE_PREFIX, RobotRecord, TaskRecord
from chronofleet.shared.fleet.state import FleetState
from chronofleet.shared.protocol import Message, TaskRequest, TaskStatus
from chronofleet.shared.search_space import INF


class TaskQueue:
    """Accepts, queues, hands back and reports tasks."""

    def __init__(self, state: FleetState):
        self.state = state
        self._components = _strong_components(state.compiled)

    def status(self, task: TaskRecord) -> TaskStatus:
        """The status message of ``task`` as it is now (and a note for the store to save it)."""
        self.state.dirty_tasks.add(task.id)
        return self.current_status(task)

    @staticmethod
    def current_status(task: TaskRecord) -> TaskStatus:
        """The status message of ``task`` as it is now, for whoever asks (nothing changed: nothing to save)."""
        several = len(task.goals) > 1
        return TaskStatus(task_id=task.id, state=task.state, reason=task.reason, robot=task.assigned,
                          goal=task.goal, planned_arrival_step=task.planned_arrival,
                          errand=task.errand if several else None, errands=len(task.goals) if several else None)

    def check_task(self, task: TaskRequest) -> tuple[str, str] | None:
        """Why ``task`` cannot be accepted, as (reason code, sentence), or None if it can."""
        if task.id in self.state.tasks:
            return "duplicate-id", f"task id {task.id!r} was already used (state {self.state.tasks[task.id].state})"
        if task.id.startswith(ASIDE_PREFIX):
            return "bad-id", f"task ids starting with {ASIDE_PREFIX!r} are reserved for the coordinator"
        errands = task.errands
        for i, goal_id in enumerate(errands):
            if goal_id not in self.state.graph:
                which = f"goal {i + 1} of {len(errands)}" if len(errands) > 1 else "goal"
                return "unknown-node", f"{which} {self.state.graph.why_not_a_node(goal_id)}"
        if task.robot is not None and task.robot not in self.state.robots:
            return "unknown-robot", f"robot {task.robot!r} has not announced itself to this coordinator"
        goal = self.state.index(errands[0])
        candidates = [self.state.robots[task.robot]] if task.robot else list(self.state.robots.values())
        if candidates and not any(self._reachable(self.state.index(r.plan[-1] if r.plan else r.node), goal)
                                  for r in candidates):
            who = f"robot {task.robot}" if task.robot else "any robot"
            return "unreachable", f"goal {errands[0]} cannot be reached from where {who} is"
        for before, after in zip(errands, errands[1:]):
            if not self._reachable(self.state.index(before), self.state.index(after)):
                return "unreachable", f"goal {after} cannot be reached from the goal before it, {before}"
        return None

    def _reachable(self, source: int, goal: int) -> bool:
        """Can a robot on ``source`` ever reach ``goal``?  Same strongly connected component: yes
        at once (the usual case, and cheap); otherwise ask the exact cost-to-go."""
        if self._components[source] == self._components[goal]:
            return True
        h = self.state.space.cost_to_go(goal)
        return bool(h[self.state.space.state(source)] != INF)

    def submit(self, task: TaskRequest, step: int) -> list[Message]:
        """Accept or reject a decoded task.  Returns its status message."""
        problem = self.check_task(task)
        if problem is not None:
            code, reason = problem
            self.state.counters.reject(code)
            first = task.errands[0]
            if code == "duplicate-id":  # do not overwrite the real task's record
                return [TaskStatus(task_id=task.id, state="rejected", reason=reason, goal=first)]
            record = TaskRecord(task.id, first, task.robot, task.priority, "rejected", reason,
                                accepted_step=step, goals=list(task.goals or []))
            self.state.tasks[task.id] = record
            return [self.status(record)]
        record = TaskRecord(task.id, task.errands[0], task.robot, task.priority, "accepted",
                            accepted_step=step, sequence=next(self.state.sequence), goals=list(task.goals or []))
        self.state.tasks[task.id] = record
        self.state.queue.append(task.id)
        return [self.status(record)]

    def hand_back(self, r: RobotRecord, *, failed: str, requeued: str) -> list[Message]:
        """The task ``r`` executes goes back to the queue (or fails, if it named ``r``), with the
        reason; nothing if ``r`` no longer holds it.  ``r``'s order itself is the caller's affair
        (a robot cut short keeps driving it to where it now ends)."""
        task = self.state.tasks.get(r.task or "")
        if task is None or task.state not in ("planned", "active") or task.assigned != r.id or r.goal_reached:
            return []  # (a robot that has made its visit only drives on to park: the task is done with it)
        if task.robot == r.id:
            task.state, task.reason = "failed", failed
        else:
            task.state, task.assigned, task.reason = "accepted", None, requeued
            self.state.queue.append(task.id)
        return [self.status(task)]

    def task_counts(self) -> dict[str, int]:
        """How many tasks are in each state."""
        counts: dict[str, int] = {}
        for t in self.state.tasks.values():
            counts[t.state] = counts.get(t.state, 0) + 1
        return counts


def _strong_components(graph: CompiledGraph) -> np.ndarray:
    """Strongly connected component label of every node (one-way lanes can split a map)."""
    n = graph.node_count
    adjacency = csr_matrix((np.ones(graph.edge_count), (graph.edge_source, graph.edge_target)), shape=(n, n))
    return connected_components(adjacency, directed=True, connection="strong")[1]
