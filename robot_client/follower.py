"""Following a timed plan on the coordinator's clock, step by step, without any I/O.

This is the robot's half of the paper's contract: the coordinator reserved every node and lane
of ``plan.path`` for one step each, so the robot must be at ``path[s - start_step]`` at step
``s``.  :class:`PlanFollower` turns plans into one driver command per step and reports what the
robot really did.  It is pure (a driver in, reports out) so its rules are tested without Zenoh;
:class:`chronofleet.robot_client.client.RobotClient` is the thin shell that feeds it plans and publishes its
reports.

Rules
-----
* **An entry counts as done only when the driver says so**: the follower commands
  ``path[cursor + 1]`` and advances ``cursor`` at the next step only if ``driver.position()``
  is there.  A robot that stalls stays behind, and everything after shifts, **except that a late
  robot catches up through its plan's waits**: a wait is there to let others pass first, and the
  release gate lets the robot on only after them whatever the step, so a late robot drives on
  to the entry after a wait as soon as that entry is released and due (still one move a step at
  most, and never ahead of its plan's steps).
* **A plan starts where the robot stands.**  It becomes active once its ``start_step`` has come
  and the robot is on its first node.  If the plan reaches the robot late, the leading waits
  on the first node are skipped (standing there is what the robot did anyway); if it is later
  than that, the robot starts behind and says so (``late_starts``, ``lag``).
* A plan that starts at the end of the current one waits until the robot gets there; a plan
  that starts anywhere else cannot be driven: it is refused, the robot stops and reports
  ``error`` until a plan it can drive arrives.
* After the last entry the robot parks and reports ``arrived`` with the order id, every step,
  so the coordinator can finish the task even if one report is lost.
* **It never drives past what is released** (``released_index``, extended by ``Release``
  messages as the robots it must let pass have passed), and never ahead of the plan's step.
  That is what keeps a fleet with late robots collision-free (docs/planning.md).
"""

from __future__ import annotations

from dataclasses import dataclass

from chronofleet.robot_client.driver import Driver, DriverError
from chronofleet.shared.executed_track import ExecutedTrack
from chronofleet.shared.plan import is_edge_position, split_edge_position
from chronofleet.shared.protocol import RobotPlan


@dataclass
class StepReport:
    """What the robot says about one step (the fields of :class:`chronofleet.shared.protocol.Progress`)."""

    step: int
    node: str
    position: str
    heading: float | None
    state: str
    order_id: str | None
    plan_index: int | None = None
    released_index: int | None = None


@dataclass
class FollowerCounters:
    """How the robot kept to its plans, for the swarm's report."""

    plans_received: int = 0
    plans_started: int = 0
    plans_refused: int = 0
    late_starts: int = 0
    arrivals: int = 0
    arrival_delay_steps: int = 0
    max_lag: int = 0
    driver_errors: int = 0
    held_steps: int = 0
    plan_updates: int = 0
    plans_stale: int = 0


class PlanFollower:
    """One robot's plan-following state: the active plan, the cursor into it, the next plan."""

    def __init__(self, robot_id: str, driver: Driver):
        self.robot_id = robot_id
        self.driver = driver
        self.plan: RobotPlan | None = None
        self.cursor = 0
        self.pending: RobotPlan | None = None
        self.error = ""
        self.frozen = False
        self.track = ExecutedTrack()
        self.counters = FollowerCounters()
        self._commanded: int | None = None
        self._arrived_counted = False
        self.released = -1
        self._releases: dict[tuple[str, int], int] = {}
        self.announced_step: int | None = None  # plans made before it do not know where it stands

    # -- input ----------------------------------------------------------------------------
    def announced(self, step: int) -> None:
        """The coordinator accepted this robot's announce at ``step``: it knows where it stands."""
        self.announced_step = step

    def offer(self, plan: RobotPlan) -> None:
        """A plan arrived; it replaces any plan not yet started (the newest order update wins).

        A plan that starts before the step of the robot's announce was made before the
        coordinator knew where the robot stands (a restarted robot gets its old order sent again
        the moment its liveliness token appears, before its announce): it is dropped.
        """
        if plan.robot != self.robot_id or not plan.path:
            self.counters.plans_refused += 1  # misaddressed or empty: nothing to drive, nothing to stop
            return
        if self.announced_step is not None and plan.start_step < self.announced_step:
            self.counters.plans_stale += 1
            return
        current = self.plan
        if current is not None and (plan.order_id, plan.order_update_id) == (current.order_id, current.order_update_id):
            return  # the same order again
        self.counters.plans_received += 1
        self.pending = plan

    def release(self, order_id: str, order_update_id: int, released_index: int) -> None:
        """The coordinator released more of an order (the current one, or one not started yet)."""
        key = (order_id, order_update_id)
        self._releases[key] = max(self._releases.get(key, -1), released_index)
        if self.plan is not None and (self.plan.order_id, self.plan.order_update_id) == key:
            self.released = max(self.released, released_index)

    def restart(self) -> None:
        """The coordinator's clock changed (it restarted and forgot the fleet): forget the plans
        and start a new track, since steps of the old clock cannot be compared with the new."""
        self.plan, self.pending, self.error, self.cursor = None, None, "", 0
        self._commanded = None
        self.track = ExecutedTrack()

    def freeze(self) -> None:
        """The robot's software hangs: no more commands, no more reports (the driver is stopped)."""
        self.frozen = True
        self.driver.stop()

    # -- one step -------------------------------------------------------------------------
    def step(self, step: int) -> StepReport | None:
        """Read the driver, move the plan on, command the next entry; None once frozen."""
        position, heading = self.driver.position()
        self.track.add(step, position)
        if self.frozen:
            return None
        self._settle(position)
        self._maybe_start(step, position)
        self._note_arrival(step)
        self._command_next(step)
        return StepReport(step=step, node=self._last_node(position), position=position, heading=heading,
                          state=self.state(), order_id=self.plan.order_id if self.plan else None,
                          plan_index=self.cursor if self.plan else None,
                          released_index=self.released if self.plan else None)

    def state(self) -> str:
        if self.error:
            return "error"
        if self.plan is None:
            return "idle"
        if self.cursor >= len(self.plan.path) - 1:
            return "arrived"
        return "driving" if self.plan.path[self.cursor + 1] != self.plan.path[self.cursor] else "waiting"

    def lag(self, step: int) -> int:
        """Steps the robot is behind its active plan now (0 when on time, or with no plan)."""
        if self.plan is None:
            return 0
        due = min(step - self.plan.start_step, len(self.plan.path) - 1)
        return max(0, due - self.cursor)

    # -- internals ------------------------------------------------------------------------
    def _settle(self, position: str) -> None:
        """Count the commanded entry as done if the robot is there."""
        if self._commanded is not None and self.plan is not None and position == self.plan.path[self._commanded]:
            self.cursor = self._commanded
        self._commanded = None

    def _maybe_start(self, step: int, position: str) -> None:
        plan = self.pending
        if plan is not None and self._is_update_of_current(plan):
            # the coordinator re-planned the rest of this order (around a lost robot): keep going
            key = (plan.order_id, plan.order_update_id)
            self.plan, self.pending = plan, None
            self.released = max(plan.released_index, self._releases.pop(key, -1), self.released)
            self.counters.plan_updates += 1
            return
        if plan is None or step < plan.start_step:
            return
        first = plan.path[0]
        if not is_edge_position(position) and position == first:
            self._activate(plan, step)
        elif self.plan is not None and not self.error and self.cursor < len(self.plan.path) - 1 \
                and self.plan.path[-1] == first:
            return  # it follows on from the current plan: start it on arrival
        else:
            self.pending = None
            self.counters.plans_refused += 1
            self.error = (f"plan {plan.order_id}/{plan.order_update_id} starts at {first} "
                          f"but robot {self.robot_id} is at {position}")
            self.driver.stop()

    def _is_update_of_current(self, plan: RobotPlan) -> bool:
        """A newer version of the order being driven that agrees with everything driven so far
        (VDA 5050: an order update continues from the released base)."""
        current = self.plan
        return (current is not None and plan.order_id == current.order_id
                and plan.order_update_id > current.order_update_id and plan.start_step == current.start_step
                and plan.path[: self.cursor + 1] == current.path[: self.cursor + 1]
                and plan.path[: self.released + 1] == current.path[: self.released + 1])

    def _activate(self, plan: RobotPlan, step: int) -> None:
        first = plan.path[0]
        leading = 0
        while leading + 1 < len(plan.path) and plan.path[leading + 1] == first:
            leading += 1
        due = step - plan.start_step
        self.plan, self.pending, self.error = plan, None, ""
        key = (plan.order_id, plan.order_update_id)
        whole = len(plan.path) - 1
        self.released = whole if plan.released_index < 0 else max(plan.released_index, self._releases.pop(key, -1))
        self._releases = {k: v for k, v in self._releases.items() if k[0] == plan.order_id and k[1] > plan.order_update_id}
        self.cursor = min(due, leading, self.released)
        self._arrived_counted = False
        self.counters.plans_started += 1
        if due > self.cursor:
            self.counters.late_starts += 1
        self._note_lag(step)

    def _note_arrival(self, step: int) -> None:
        self._note_lag(step)
        if self.plan is not None and not self._arrived_counted and self.cursor >= len(self.plan.path) - 1:
            self._arrived_counted = True
            self.counters.arrivals += 1
            self.counters.arrival_delay_steps += max(0, step - (self.plan.start_step + len(self.plan.path) - 1))

    def _note_lag(self, step: int) -> None:
        self.counters.max_lag = max(self.counters.max_lag, self.lag(step))

    def retry(self, step: int, last: bool = True) -> None:
        """Within the same step: command the next entry if it was held back and is released now.

        A robot may look several times a step; only the ``last`` look counts a robot still held
        back as having waited the step (``held_steps``)."""
        if not self.frozen and self._commanded is None:
            self._command_next(step, count_held=last)

    def _command_next(self, step: int, count_held: bool = False) -> None:
        if self.plan is None or self.error or self.cursor >= len(self.plan.path) - 1:
            return
        target = self._catch_up(self.cursor + 1, step)
        if target > self.released:
            if count_held:
                self.counters.held_steps += 1  # a whole step waiting for robots that must pass first
            return
        if self.plan.start_step + target > step + 1:
            return  # never ahead of the plan: the entry is due at the next step at the earliest
        try:
            self.driver.move_to(self.plan.path[target])
        except DriverError as exc:
            self.counters.driver_errors += 1
            self.error = f"driver refused {self.plan.path[target]}: {exc}"
            self.driver.stop()
            return
        self._commanded = target

    def _catch_up(self, target: int, step: int) -> int:
        """The entry to command next: ``target``, or, for a robot that is late and whose plan
        waits there, the first entry after the wait that is released and due by the next step.

        A planned wait is there to let other robots pass first; a late robot is let in only
        after them anyway (the release gate orders robots, not steps), so it may drive on as
        soon as it is released, and the wait takes up its delay instead of passing it on.
        It never gets ahead of its plan's steps.
        """
        path, start = self.plan.path, self.plan.start_step  # type: ignore[union-attr]
        here = path[self.cursor]
        if is_edge_position(here):
            return target  # on a lane every entry is a step of driving it, not a wait
        while target + 1 < len(path) and path[target] == here and target + 1 <= self.released \
                and start + target + 1 <= step + 1:
            target += 1
        return target

    @staticmethod
    def _last_node(position: str) -> str:
        """The node a robot on a lane last left (VDA 5050's lastNodeId); a node is itself."""
        return split_edge_position(position)[0] if is_edge_position(position) else position
