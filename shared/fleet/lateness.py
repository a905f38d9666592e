"""Late robots as the planner should see them: where they will really be, not where their plans say.

A plan is a schedule, and a robot that stalled, or waited at the release gate for a robot ahead of
it, drives its schedule late.  The table still holds it where its plan says, at steps that have
passed or soon will, while the robot gets there ``d`` steps later.  A plan made now through one of
those nodes goes after the late robot (its step there is earlier), so the release gate holds the
new robot until the late one has passed: it starts out late too, and every robot planned behind
*it* inherits the delay in turn.  On chronofleet.bench.execution's run A (200 robots, 10 % stalls,
``python -m chronofleet.bench.fleet_throughput``) that cascade, not the stalls, was most of the
waiting: a task's median delay was 1 step but its p90 35 (a median of 0 steps held at the gate, a
p90 of 33), behind robots that were themselves 20-55 steps late.

So while the fleet plans (from the first planning call of a step to the first of the next:
:class:`LateShadows`, applied by ``Fleet.assign``), each late robot's remaining nodes also count as held for as long as it
is late (``shadow`` node-steps: its node at step ``t`` is also held at ``t+1 .. t+d``), and the
searches route new plans around it, or plan the wait into the path (where it is a known wait that
robots planned later are timed around) instead of leaving it to the gate.  The shadows live only in
the search's view of the table (:class:`~chronofleet.shared.reservation_index.ReservationIndex`),
written under the late robot's own number (so its own searches ignore them), only on node-steps
nobody holds, and taken out again at the next step's update: the table itself, the release gate,
the retry gate's journal, the saved robot documents and the audit never see them, so they can only
make a plan more careful, never less safe.  (The readable search reads the table's dicts, not the
index: it does not see them.)  docs/planning.md has the measurements.
"""

from __future__ import annotations

import numpy as np

from chronofleet.shared.fleet.state import FleetState

LATE_SHADOW_MIN = 2
"""A robot this many steps (or more) behind its plan is shadowed; one step is a stall's noise."""
LATE_SHADOW_MAX = 24
"""The longest shadow, in steps: enough to steer plans off the worst lanes, bounded in cost."""


def shadow_cells(state: FleetState, step: int) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Per late robot: the node-steps where it may still be although its plan has left them.

    A robot's last report (made at ``step - 1``) says which index of its plan it reached, so it
    is ``d = step - 1 - (plan_start + progress_index)`` steps late (at most ``LATE_SHADOW_MAX``);
    each node of its plan from there on, planned at ``t``, is shadowed at ``t+1 .. t+d``, from
    ``step`` on (the past does not steer a new plan).  Whether the table holds one of them is
    the caller's question: it changes as plans are made.
    """
    V = state.compiled.node_count
    out: list[tuple[str, np.ndarray, np.ndarray]] = []
    for r in state.robots.values():
        if r.task is None or not r.plan or r.stranded or r.progress_index >= len(r.plan) - 1:
            continue
        late = min(step - 1 - (r.plan_start + r.progress_index), LATE_SHADOW_MAX)
        if late < LATE_SHADOW_MIN:
            continue
        rest = np.asarray(state.positions(r)[r.progress_index:], dtype=np.int64)
        planned = r.plan_start + r.progress_index + np.arange(len(rest), dtype=np.int64)
        on_node = rest < V  # a lane: its end node is shadowed, and no plan drives a lane without it
        nodes = np.repeat(rest[on_node], late)
        steps = (planned[on_node][:, None] + np.arange(1, late + 1, dtype=np.int64)[None, :]).ravel()
        future = steps >= step
        if future.any():
            out.append((r.id, nodes[future], steps[future]))
    return out


def _not_held(holder: dict[int, str], V: int, nodes: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """Which of the node-steps the table gives nobody."""
    return np.fromiter((k not in holder for k in (steps * V + nodes).tolist()), dtype=bool, count=len(nodes))


class LateShadows:
    """The shadows of late robots in the search's view of the table, made anew once a step.

    They stay there from the first planning call of a step to the first of the next: the daemon
    plans in slices of a few milliseconds, many a step, and late robots only move on between
    steps.  Every search in between sees them (a re-routing or a deadlock's new plans too), which
    can only make those plans more careful.
    """

    def __init__(self) -> None:
        self.step: int | None = None
        self._added: list[tuple[int, np.ndarray, np.ndarray]] = []  # (robot number, nodes, steps)

    def update(self, state: FleetState, step: int) -> None:
        """Take the last step's shadows out and put this step's in (once a step)."""
        if self.step == step:
            return
        self.clear(state)
        self.step = step
        index = state.table.index()
        V = state.compiled.node_count
        for robot, nodes, steps in shadow_cells(state, step):
            free = _not_held(state.table.node_holder, V, nodes, steps)  # a write into the index replaces its holder
            if free.any():
                number = index.robot_number(robot)
                index.nodes.add(nodes[free], steps[free], number)
                self._added.append((number, nodes[free], steps[free]))

    def clear(self, state: FleetState) -> None:
        """The search's view says exactly what the table says again."""
        if not self._added:
            self.step = None
            return
        index = state.table.index()
        V = state.compiled.node_count
        for number, nodes, steps in self._added:
            # a node-step the table gave someone meanwhile holds that robot in the index now (the
            # write replaced the shadow); only the shadows still there are taken out
            free = _not_held(state.table.node_holder, V, nodes, steps)
            if free.any():
                index.nodes.remove(nodes[free], steps[free], number)
        self._added = []
        self.step = None
