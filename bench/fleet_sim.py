"""A fleet simulated step by step against the pure coordinator logic (:class:`shared.fleet.Fleet`).

No network and no clock: one loop plays both sides.  Each step it submits random tasks, lets the
fleet tick (plans, order updates, releases), and moves every simulated robot the way the real
simulated driver does (:mod:`robot_client.driver`): a robot drives on to the next entry of its
plan only when that step is due and released to it, and a robot with a stall probability ``p``
stays put on a *move* with probability ``p`` (standing still in the plan is not a move, so there
is nothing to be late at).  Every robot then reports its progress with its plan index.

It is what the fleet tests run (``tests/test_fleet.py``) and what ``python -m bench.slow_robots``
measures, so that a claim like "re-timing helps" is checked on exactly the loop the tests trust.
The loop also checks the protocol's promises as it goes and raises :class:`OrderViolation` when
one breaks: an order update agrees with everything the robot has driven, a robot gets at most one
new order per step, and a new order starts where the robot stands.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Collection, Protocol

import numpy as np

from shared.fleet import Fleet
from shared.protocol import RobotPlan, TaskRequest, TaskStatus


class OrderViolation(AssertionError):
    """The coordinator sent an order that breaks a promise of the protocol."""


class TaskFeed(Protocol):
    """Tasks that depend on what happened, for a lifelong run (``bench.lifelong``): the feed is
    asked for the step's new tasks before each tick and told every task status the fleet sends."""

    def due(self, step: int) -> list[TaskRequest]:
        """The tasks to submit at ``step``."""
        ...

    def report(self, status: TaskStatus, step: int) -> None:
        """A status the fleet sent at ``step`` (accepted, planned, done, failed, rejected...)."""
        ...


@dataclass
class SimulationResult:
    """What happened: every robot's executed positions, and counts per robot."""

    fleet: Fleet
    executed: dict[str, list[str]]
    done: dict[str, int] = field(default_factory=dict)
    """Tasks finished, per robot."""
    blocked: dict[str, int] = field(default_factory=dict)
    """Steps a robot stood still although its next step was due, because it was not released."""
    tick_seconds: list[float] = field(default_factory=list)
    """Per step, the wall time of :meth:`Fleet.tick` (planning, order updates, releases)."""
    coordinator_seconds: list[float] = field(default_factory=list)
    """Per step, the wall time of all the fleet's calls: submits, the tick and every progress."""

    @property
    def tasks_done(self) -> int:
        return sum(self.done.values())

    def trajectories(self) -> dict[str, Any]:
        """The executed trajectories as a plan document (step 0 on), for :func:`shared.audit.audit_plan`."""
        return {"format": "chronofleet-plan", "version": 1, "planner": "executed", "start_step": 0, "unplanned": [],
                "robots": [{"id": r, "start": p[0], "goal": p[-1], "path": p} for r, p in self.executed.items()]}


def simulate(fleet: Fleet, *, robots: int, steps: int, seed: int, delay_prob: float = 0.0,
             slow: dict[str, float] | None = None, deaths: dict[str, int] | None = None,
             tasks_per_step: int = 1, every: int = 1, respect_releases: bool = True,
             epoch: float = 1000.0, step_seconds: float = 1.0, starts: dict[str, str] | None = None,
             tasks: dict[int, list[TaskRequest]] | None = None, feed: TaskFeed | None = None,
             held: Callable[[int], Collection[str]] | None = None,
             time_limit: float | None = None) -> SimulationResult:
    """Run ``robots`` robots (``r0``, ``r1``, ...) on ``fleet`` for ``steps`` steps.

    * ``delay_prob``: every robot's stall probability per move; ``slow`` overrides it per robot.
    * ``deaths``: robot -> step at which it stops for good (no moves, no reports, token gone).
    * ``tasks_per_step`` random goals are submitted every ``every`` steps (from step 0).
    * ``respect_releases=False`` is the control experiment: robots drive their whole plan as
      soon as each step is due, ignoring what the coordinator has released.
    * ``starts`` (robot -> node) and ``tasks`` (step -> tasks to submit then) replace the random
      starts and goals, for a scene set up by hand; a ``feed`` instead hands out tasks as the
      run goes (it hears every task status).
    * ``held(step)``: the robots held up at ``step`` (an execution-delay model): they make no
      move that step, on top of ``delay_prob``.
    * ``time_limit``: stop after the step during which this many seconds of wall time have
      passed (``len(result.tick_seconds)`` says how many steps ran).
    """
    slow, deaths = slow or {}, deaths or {}
    nodes = list(fleet.graph.nodes)
    rng = np.random.default_rng(seed)
    if starts is None:
        starts = {f"r{i}": nodes[n] for i, n in enumerate(rng.choice(len(nodes), robots, replace=False))}
    for robot, node in starts.items():
        if not fleet.announce(robot, node, None, 0).ok:
            raise ValueError(f"{robot} could not announce itself on {node}")
    orders: dict[str, RobotPlan] = {}
    index: dict[str, int] = {}
    result = SimulationResult(fleet, {r: [] for r in fleet.robots}, {r: 0 for r in fleet.robots},
                              {r: 0 for r in fleet.robots})
    executed = result.executed

    def where(rid: str) -> str:
        return executed[rid][-1] if executed[rid] else fleet.robots[rid].node

    def tell(messages: list[Any], step: int) -> None:
        if feed is not None:
            for message in messages:
                if isinstance(message, TaskStatus):
                    feed.report(message, step)

    run_began = time.perf_counter()
    for step in range(steps):
        if time_limit is not None and step > 0 and time.perf_counter() - run_began > time_limit:
            break
        began = time.perf_counter()
        if feed is not None:
            for task in feed.due(step):
                tell(fleet.submit(task, step), step)
        elif tasks is not None:
            for task in tasks.get(step, []):
                fleet.submit(task, step)
        elif step % every == 0:
            for k in range(tasks_per_step):
                fleet.submit(TaskRequest(id=f"t{step}-{k}", goal=nodes[int(rng.integers(len(nodes)))]), step)
        coordinator = time.perf_counter() - began
        began = time.perf_counter()
        messages = fleet.tick(step, epoch, step_seconds)
        result.tick_seconds.append(time.perf_counter() - began)
        coordinator += result.tick_seconds[-1]
        tell(messages, step)
        held_now = held(step) if held is not None else ()
        new_orders: set[str] = set()
        for m in messages:
            if not isinstance(m, RobotPlan):
                continue
            old = orders.get(m.robot)
            if old is not None and old.order_id == m.order_id and m.order_update_id > old.order_update_id \
                    and m.start_step == old.start_step:  # an update (as robot_client's follower tells them)
                driven = index[m.robot] + 1
                if m.path[:driven] != old.path[:driven]:
                    raise OrderViolation(f"step {step}: update {m.order_update_id} of {m.robot}'s order "
                                         f"{m.order_id} rewrites what it has driven")
                orders[m.robot] = m
                continue
            if m.robot in new_orders:
                raise OrderViolation(f"robot {m.robot} got two orders at step {step}")
            new_orders.add(m.robot)
            if m.path[0] != where(m.robot):
                raise OrderViolation(f"{m.robot}'s order {m.order_id} starts at {m.path[0]}, "
                                     f"the robot is at {where(m.robot)}")
            orders[m.robot], index[m.robot] = m, 0
        for rid in fleet.robots:
            order = orders.get(rid)
            if rid in deaths and step >= deaths[rid]:
                if step == deaths[rid]:
                    fleet.set_alive(rid, False, step)  # its token vanishes
                executed[rid].append(where(rid))
                continue
            if order is None:
                executed[rid].append(fleet.robots[rid].node)
                continue
            i = index[rid]
            record = fleet.robots[rid]
            current = record.task == order.order_id
            released = record.released_index if respect_releases and current else len(order.path) - 1
            due = i + 1 < len(order.path) and order.start_step + i + 1 <= step
            is_move = due and order.path[i + 1] != order.path[i]
            stalled = is_move and (rid in held_now or rng.random() < slow.get(rid, delay_prob))
            if due and i + 1 > released and current:
                result.blocked[rid] += 1
            if due and i + 1 <= released and not stalled:
                i += 1
            index[rid] = i
            executed[rid].append(order.path[i])
            began = time.perf_counter()
            out = fleet.progress(rid, step, order.path[i].split("->")[0], None, order.order_id, plan_index=i,
                                 released_index=released)
            coordinator += time.perf_counter() - began
            result.done[rid] += sum(1 for s in out if isinstance(s, TaskStatus) and s.state == "done")
            tell(out, step)
        result.coordinator_seconds.append(coordinator)
    return result
