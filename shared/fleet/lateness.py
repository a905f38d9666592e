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

So while the fleet plans, each late robot's remaining nodes also count as held for as long as it
is late (``shadow`` node-steps: its node at step ``t`` is also held at ``t+1 .. t+d``), and the
searches route new plans around it, or plan the wait into the path (where it is a known wait that
robots planned later are timed around) instead of leaving it to the gate.  The shadows live only in
the search's view of the table (:class:`~chronofleet.shared.reservation_index.ReservationIndex`),
written under the late robot's own number (so its own searches ignore them), only on node-steps
nobody holds, and taken out again when the planning call ends: the table itself, the release gate
and the audit never see them, so they can only make a plan more careful, never less safe.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np

from chronofleet.shared.fleet.state import FleetState

LATE_SHADOW_MIN = int(__import__("os").environ.get("X_MIN", "2"))
"""A robot this many steps (or more) behind its plan is shadowed; one step is a stall's noise."""
LATE_SHADOW_MAX = int(__import__("os").environ.get("X_MAX", "24"))
"""The longest shadow, in steps: enough to steer plans off the worst lanes, bounded in cost."""


def shadow_cells(state: FleetState, step: int) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Per late robot: the node-steps where it may still be although its plan has left them.

    A robot's last report (made at ``step - 1``) says which index of its plan it reached, so it
    is ``d = step - 1 - (plan_start + progress_index)`` steps late; each node of its plan from
    there on, planned at ``t``, is shadowed at ``t+1 .. t+d`` (from ``step`` on: the past does
    not steer a new plan), wherever the table holds nothing.
    """
    V = state.compiled.node_count
    holder = state.table.node_holder
    out: list[tuple[str, np.ndarray, np.ndarray]] = []
    for r in state.robots.values():
        if r.task is None or not r.plan or r.stranded or r.progress_index >= len(r.plan) - 1:
            continue
        late = min(step - 1 - (r.plan_start + r.progress_index), LATE_SHADOW_MAX)
        if late < LATE_SHADOW_MIN:
            continue
        positions = state.positions(r)
        keys: list[int] = []
        steps: list[int] = []
        for i in range(r.progress_index, len(positions)):
            p = positions[i]
            if p >= V:
                continue  # a lane: its end node is shadowed, and a lane cannot be driven without it
            t_i = r.plan_start + i
            for t in range(max(t_i + 1, step), t_i + late + 1):
                if t * V + p not in holder:
                    keys.append(p)
                    steps.append(t)
        if keys:
            out.append((r.id, np.array(keys, dtype=np.int64), np.array(steps, dtype=np.int64)))
    return out


@contextmanager
def late_robots_shadowed(state: FleetState, step: int) -> Iterator[None]:
    """Within the block, the search's view of the table holds late robots where they may still be
    (see the module docstring); afterwards it says exactly what the table says again."""
    index = state.table.index()
    cells = shadow_cells(state, step)
    for robot, keys, steps in cells:
        index.nodes.add(keys, steps, index.robot_number(robot))
    try:
        yield
    finally:
        V = state.compiled.node_count
        holder = state.table.node_holder
        for robot, keys, steps in cells:
            # a node-step the table has given someone meanwhile holds that robot in the index (a
            # write replaces); only the shadows still there are taken out
            free = np.fromiter(((int(t) * V + int(n)) not in holder for n, t in zip(keys, steps)), dtype=bool,
                               count=len(keys))
            if free.any():
                index.nodes.remove(keys[free], steps[free], index.robot_number(robot))
