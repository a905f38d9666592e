"""A fleet simulated step by step against the pure coordinator logic (:class:`chronofleet.shared.fleet.Fleet`).

No network and no clock: one loop plays both sides, and each side is the code that runs for
real.  The robots are what ``chronofleet swarm`` runs: a
:class:`~chronofleet.robot_client.follower.PlanFollower` (the robot's rules: order updates, releases, where
a plan may start) on a :class:`~chronofleet.robot_client.driver.SimulatedDriver` (a robot with a stall
probability ``p`` stays put on a *move* with probability ``p``; standing still in the plan is not
a move, so there is nothing to be late at).  Each step ``s``, in the order the live system has
them (the daemon's clock and the robots' ticker both start the step at the same instant):

1. random tasks are submitted and the fleet ticks (plans, order updates, releases); what it
   sends is on its way;
2. every robot takes its step (reads its driver, moves its plan on, commands the next entry)
   and reports its progress, to which the fleet answers; then the fleet extends the releases
   those reports unlock (:meth:`Fleet.extend_releases`), as the daemon does after each batch of
   progress;
3. half a step later everything sent has arrived and every robot looks again
   (:meth:`PlanFollower.retry`), as the robot client's ticker does.

So a robot acts on a release within the step it is made, and its report says what it knew
when it drove, which is what the fleet measures its pace by.

It is what the fleet tests run (``tests/test_fleet.py``) and what ``python -m chronofleet.bench.slow_robots``
measures, so that a claim like "re-timing helps" is checked on exactly the loop the tests trust.
The loop also checks the protocol's promises as it goes and raises :class:`OrderViolation` when
one breaks: an order update agrees with everything the robot has driven, a robot gets at most one
new order per step, and a new order starts where the robot stands.
"""

from __future__ import annotations

import gc
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Collection, Protocol

import numpy as np

from chronofleet.robot_client.driver import Faults, SimulatedDriver
from chronofleet.robot_client.follower import PlanFollower
from chronofleet.shared.fleet import Fleet
from chronofleet.shared.protocol import Message, Release, RobotPlan, TaskRequest, TaskStatus


class OrderViolation(AssertionError):
    """The coordinator sent an order that breaks a promise of the protocol."""


class TaskFeed(Protocol):
    """Tasks that depend on what happened, for a lifelong run (``chronofleet.bench.lifelong``): the feed is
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
    robots: dict[str, PlanFollower] = field(default_factory=dict)
    """Every robot's follower, with its counters (plans started, late starts, held steps, ...)."""
    blocked: dict[str, int] = field(default_factory=dict)
    """Steps a robot stood still although its next step was due, because it was not released
    (the follower's ``held_steps``)."""
    tick_seconds: list[float] = field(default_factory=list)
    """Per step, the wall time of :meth:`Fleet.tick` (planning, order updates, releases)."""
    coordinator_seconds: list[float] = field(default_factory=list)
    """Per step, the wall time of all the fleet's calls: submits, the tick and every progress."""

    @property
    def tasks_done(self) -> int:
        return sum(self.done.values())

    def trajectories(self) -> dict[str, Any]:
        """The executed trajectories as a plan document (step 0 on), for :func:`chronofleet.shared.audit.audit_plan`."""
        return {"format": "chronofleet-plan", "version": 1, "planner": "executed", "start_step": 0, "unplanned": [],
                "robots": [{"id": r, "start": p[0], "goal": p[-1], "path": p} for r, p in self.executed.items()]}


def simulate(fleet: Fleet, *, robots: int, steps: int, seed: int, delay_prob: float = 0.0,
             slow: dict[str, float] | None = None, deaths: dict[str, int] | None = None,
             tasks_per_step: int = 1, every: int = 1, respect_releases: bool = True,
             epoch: float = 1000.0, step_seconds: float = 1.0, starts: dict[str, str] | None = None,
             tasks: dict[int, list[TaskRequest]] | None = None, feed: TaskFeed | None = None,
             held: Callable[[int], Collection[str]] | None = None,
             time_limit: float | None = None, budget_s: float | None = None,
             freeze_heap: bool = False) -> SimulationResult:
    """Run ``robots`` robots (``r0``, ``r1``, ...) on ``fleet`` for ``steps`` steps.

    * ``delay_prob``: every robot's stall probability per move; ``slow`` overrides it per robot.
    * ``deaths``: robot -> step at which it stops for good (no moves, no reports, token gone).
    * ``tasks_per_step`` random goals are submitted every ``every`` steps (from step 0).
    * ``respect_releases=False`` is the control experiment: each plan reaches its robot released
      in full, so robots drive their whole plan as soon as each step is due.
    * ``starts`` (robot -> node) and ``tasks`` (step -> tasks to submit then) replace the random
      starts and goals, for a scene set up by hand; a ``feed`` instead hands out tasks as the
      run goes (it hears every task status).
    * ``held(step)``: the robots held up at ``step`` (an execution-delay model): they make no
      move that step, on top of ``delay_prob``.
    * ``budget_s``: the assignment of each tick stops planning after this many seconds
      (:meth:`Fleet.assign`); what is left waits for the next step, as in the daemon.
    * ``freeze_heap``: once the robots announced, move everything alive into the collector's
      permanent generation (``gc.freeze``): a large fleet's full collections then skip it.
    * ``time_limit``: stop after the step during which this many seconds of wall time have
      passed (``len(result.tick_seconds)`` says how many steps ran).
    """
    slow, deaths = slow or {}, deaths or {}
    nodes = list(fleet.graph.nodes)
    rng = np.random.default_rng(seed)
    if starts is None:
        starts = {f"r{i}": nodes[n] for i, n in enumerate(rng.choice(len(nodes), robots, replace=False))}
    followers: dict[str, PlanFollower] = {}
    drivers: dict[str, SimulatedDriver] = {}
    for robot, node in starts.items():
        if not fleet.announce(robot, node, None, 0).ok:
            raise ValueError(f"{robot} could not announce itself on {node}")
        driver = SimulatedDriver(fleet.graph, node, faults=Faults(delay_prob=slow.get(robot, delay_prob)),
                                 seed=f"{seed}-{robot}")
        drivers[robot] = driver
        followers[robot] = PlanFollower(robot, driver)
        followers[robot].announced(0)
    result = SimulationResult(fleet, {}, {r: 0 for r in followers}, followers)
    if freeze_heap:
        gc.collect()
        gc.freeze()
    wire = _Wire(followers, starts, result, respect_releases)

    def tell(messages: list[Any], step: int) -> None:
        if feed is not None:
            for message in messages:
                if isinstance(message, TaskStatus):
                    feed.report(message, step)

    run_began = time.perf_counter()
    for step in range(steps):
        wire.step = step
        if time_limit is not None and step > 0 and time.perf_counter() - run_began > time_limit:
            break
        began = time.perf_counter()
        if feed is not None:
            for task in feed.due(step):
                out = fleet.submit(task, step)
                tell(out, step)
                wire.send(out)
        elif tasks is not None:
            for task in tasks.get(step, []):
                wire.send(fleet.submit(task, step))
        elif step % every == 0:
            for k in range(tasks_per_step):
                wire.send(fleet.submit(TaskRequest(id=f"t{step}-{k}", goal=nodes[int(rng.integers(len(nodes)))]),
                                       step))
        coordinator = time.perf_counter() - began
        began = time.perf_counter()
        messages = fleet.tick(step, epoch, step_seconds, budget_s=budget_s)
        result.tick_seconds.append(time.perf_counter() - began)
        coordinator += result.tick_seconds[-1]
        tell(messages, step)
        wire.send(messages)
        held_now = held(step) if held is not None else ()
        for rid, follower in followers.items():
            if deaths.get(rid) == step:
                fleet.set_alive(rid, False, step)  # its token vanishes
                follower.freeze()  # and it stops where it is, for good
            drivers[rid].held = rid in held_now  # an execution delay: no move this step
            report = follower.step(step)
            if report is not None:
                began = time.perf_counter()
                out = fleet.progress(rid, report.step, report.node, report.heading, report.order_id,
                                     plan_index=report.plan_index, released_index=report.released_index, now=step)
                coordinator += time.perf_counter() - began
                tell(out, step)
                wire.send(out)
        # as the daemon does after each batch of progress: robots that waited may go on now
        began = time.perf_counter()
        unlocked = fleet.extend_releases(step)
        coordinator += time.perf_counter() - began
        wire.send(unlocked)
        wire.arrive()
        for follower in followers.values():
            follower.retry(step)
        result.coordinator_seconds.append(coordinator)
    ran = len(result.tick_seconds)
    for rid, follower in followers.items():
        result.executed[rid] = follower.track.path(0, ran - 1)
        result.blocked[rid] = follower.counters.held_steps
    return result


class _Wire:
    """The network between the fleet and its robots: what is sent in a step arrives half a step later.

    It checks the protocol's promises on every order it carries (:class:`OrderViolation`): a new
    order when it is sent (against what the fleet could know: where the robot stood), an order
    update when it arrives (against what the robot has driven by then).
    """

    def __init__(self, followers: dict[str, PlanFollower], starts: dict[str, str], result: SimulationResult,
                 respect_releases: bool):
        self.followers = followers
        self.starts = starts
        self.result = result
        self.respect_releases = respect_releases
        self.step = 0
        self._in_flight: list[Message] = []
        self._new_orders: dict[str, int] = {}  # robot -> the step it last got a new order

    def send(self, messages: list[Message]) -> None:
        for m in messages:
            if isinstance(m, RobotPlan) and not self._is_update(m):
                self._check_new_order(m)
            elif isinstance(m, TaskStatus) and m.state == "done" and m.robot is not None:
                self.result.done[m.robot] += 1
        self._in_flight += messages

    def arrive(self) -> None:
        messages, self._in_flight = self._in_flight, []
        for m in messages:
            if isinstance(m, RobotPlan):
                follower = self.followers[m.robot]
                if self._is_update(m):
                    self._check_update(m)
                follower.offer(m)
                if not self.respect_releases:
                    follower.release(m.order_id, m.order_update_id, len(m.path) - 1)
            elif isinstance(m, Release) and self.respect_releases:
                self.followers[m.robot].release(m.order_id, m.order_update_id, m.released_index)

    def _is_update(self, m: RobotPlan) -> bool:
        """A newer version of the order the robot drives (as the follower tells them), or the same again."""
        old = self.followers[m.robot].plan
        return old is not None and old.order_id == m.order_id and m.order_update_id >= old.order_update_id \
            and m.start_step == old.start_step

    def _check_update(self, m: RobotPlan) -> None:
        follower = self.followers[m.robot]
        assert follower.plan is not None
        driven = follower.cursor + 1
        if m.path[:driven] != follower.plan.path[:driven]:
            raise OrderViolation(f"step {self.step}: update {m.order_update_id} of {m.robot}'s order "
                                 f"{m.order_id} rewrites what it has driven")

    def _check_new_order(self, m: RobotPlan) -> None:
        if self._new_orders.get(m.robot) == self.step:
            raise OrderViolation(f"robot {m.robot} got two orders at step {self.step}")
        self._new_orders[m.robot] = self.step
        track = self.followers[m.robot].track
        here = track.runs[-1][1] if track.runs else self.starts[m.robot]
        if m.path[0] != here:
            raise OrderViolation(f"{m.robot}'s order {m.order_id} starts at {m.path[0]}, the robot is at {here}")
