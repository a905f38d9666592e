"""The coordinator's logic driven through faults, with the robots' real plan follower.

Random fleets on small maps, with everything issue 10's crash soak threw at the live system:
coordinator restarts from its saved records (sometimes with the last batch of messages never
published, as after a SIGKILL between commit and publish), robots that restart and announce where
they physically stand, robots that hang (token gone after a lease, then back, catching up),
forged progress naming a robot's order at its last index, and tasks all along.  Each robot is a
:class:`~chronofleet.robot_client.follower.PlanFollower` on a :class:`~chronofleet.robot_client.driver.SimulatedDriver`,
the code real robots run.

The judge is what the robots physically did: their positions step by step go through the
independent audit (:func:`chronofleet.shared.audit.audit_plan`, ``planner: executed``); a task is done only
when the robot it was given to stands on its goal; nothing is done twice; and once the faults are
over, every accepted task gets done (no deadlock, no lost message, no task given up).
"""

from __future__ import annotations

import json
import os
import random
from dataclasses import asdict, dataclass, field

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from chronofleet.robot_client.driver import Faults, SimulatedDriver
from chronofleet.robot_client.follower import PlanFollower
from chronofleet.shared.audit import audit_plan
from chronofleet.shared.fleet import Fleet
from chronofleet.shared.graph import Graph, grid_from_passable
from chronofleet.shared.plan import is_edge_position
from chronofleet.shared.protocol import Message, Release, RobotPlan, TaskRequest, TaskStatus

EPOCH, DT = 1000.0, 1.0


def small_map(rng: random.Random) -> Graph:
    """A 7 x 5 grid with a few walls (connected: walls never cut a row off)."""
    rows = [[True] * 7 for _ in range(5)]
    for _ in range(rng.randint(0, 4)):
        x, y = rng.randrange(1, 6), rng.randrange(1, 4, 2)
        rows[y][x] = False
    return grid_from_passable(rows, name="faults")


@dataclass
class SimRobot:
    """One robot: its body (the driver), its software (the follower), and what is wrong with it."""

    id: str
    driver: SimulatedDriver
    follower: PlanFollower
    down_until: int = -1       # its software is not running before this step (killed, restarting)
    hung_until: int = -1       # its software is frozen before this step (SIGSTOP)
    token: bool = True
    track: list[str] = field(default_factory=list)
    inbox: list[Message] | None = None  # while announcing: what arrives waits here, as in the client's ring


class FaultyFleet:
    """The coordinator (a :class:`Fleet`, restarted from its records now and then) and its robots."""

    LEASE = 3        # steps until a hung robot's token vanishes
    RESTART_AFTER = 2

    def __init__(self, seed: int, robots: int = 6, stall: float = 0.1, strand_after: int = 6):
        self.rng = random.Random(seed)
        self.graph = small_map(self.rng)
        self.strand_after = strand_after
        self.fleet = self._new_fleet()
        nodes = list(self.graph.nodes)
        self.rng.shuffle(nodes)
        self.robots: dict[str, SimRobot] = {}
        for i in range(robots):
            rid = f"r{i}"
            driver = SimulatedDriver(self.graph, nodes[i], faults=Faults(delay_prob=stall), seed=f"{seed}-{i}")
            self.robots[rid] = SimRobot(rid, driver, PlanFollower(rid, driver))
            self.fleet.set_alive(rid, True, 0)
            assert self.fleet.announce(rid, nodes[i], None, 0).ok
        self.nodes = nodes
        self.done: dict[str, list[tuple[int, str]]] = {}  # task -> (step, robot) of each 'done'
        self.done_early: list[str] = []
        self.forged = 0
        self.restarts = 0
        self.implausible_before = 0  # implausible reports counted by coordinators that were restarted

    def _new_fleet(self) -> Fleet:
        return Fleet(self.graph, lead_steps=2, strand_after_steps=self.strand_after, require_presence=True)

    # -- the coordinator's side ---------------------------------------------------------
    def deliver(self, step: int, messages: list[Message]) -> None:
        for m in messages:
            if isinstance(m, (RobotPlan, Release)) and self.robots[m.robot].inbox is not None:
                self.robots[m.robot].inbox.append(m)
                continue
            if isinstance(m, RobotPlan):
                robot = self.robots[m.robot]
                if self._running(robot, step):
                    robot.follower.offer(m)
            elif isinstance(m, Release):
                robot = self.robots[m.robot]
                if self._running(robot, step):
                    robot.follower.release(m.order_id, m.order_update_id, m.released_index)
            elif isinstance(m, TaskStatus) and m.state == "done":
                self.done.setdefault(m.task_id, []).append((step, m.robot))
                robot = self.robots[m.robot]
                goal = self.fleet.tasks[m.task_id].goal
                if robot.driver.position()[0] != goal:
                    self.done_early.append(f"{m.task_id} done at step {step} while {m.robot} is on "
                                           f"{robot.driver.position()[0]}, not {goal}")

    def restart_coordinator(self, step: int) -> None:
        """Kill the coordinator and start it from its records (JSON, as the store keeps them)."""
        self.implausible_before += self.fleet.counters.rejected.get("implausible-progress", 0)
        robots = json.loads(json.dumps([self.fleet.robot_document(r) for r in self.fleet.robots]))
        tasks = json.loads(json.dumps([asdict(t) for t in self.fleet.tasks.values()]))
        self.fleet = self._new_fleet()
        self.fleet.restore(robots, tasks, step)
        for rid in self.fleet.robots:
            self.fleet.set_alive(rid, False, step)
        self.restarts += 1
        for robot in self.robots.values():
            if robot.token:  # the liveliness subscriber sees every token that is there
                self.coordinator_sees_token(robot, step)

    def coordinator_sees_token(self, robot: SimRobot, step: int) -> None:
        """What the daemon does when a token appears: mark alive, send the current plan again."""
        self.fleet.set_alive(robot.id, True, step)
        record = self.fleet.robots.get(robot.id)
        if record is not None and record.task is not None and record.plan:
            self.deliver(step, [RobotPlan.from_path(record.id, record.task, record.order_update, record.plan_start,
                                                    record.plan, EPOCH, DT, released_index=record.released_index),
                                Release(robot=record.id, order_id=record.task, order_update_id=record.order_update,
                                        released_index=record.released_index)])

    # -- the robots' side ----------------------------------------------------------------
    @staticmethod
    def _running(robot: SimRobot, step: int) -> bool:
        return step >= robot.down_until and step >= robot.hung_until

    def robot_step(self, robot: SimRobot, step: int) -> None:
        if step < robot.down_until:
            return
        if step == robot.down_until:  # its process is back: token first, then it announces where it is
            robot.follower = PlanFollower(robot.id, robot.driver)
            robot.token = True
            robot.inbox = []
            self.coordinator_sees_token(robot, step)  # which sends its old order again, before the announce
            reply = self.fleet.announce(robot.id, robot.driver.position()[0], robot.driver.heading, step)
            assert reply.ok or "two robots" in reply.reason, reply
            robot.follower.announced(step)
            waiting, robot.inbox = robot.inbox, None
            self.deliver(step, waiting + self.fleet.outbox)
            self.fleet.outbox = []
        if step < robot.hung_until:
            if step - robot.hung_since == self.LEASE and robot.token:
                robot.token = False
                self.fleet.set_alive(robot.id, False, step)
            return
        if step == robot.hung_until and not robot.token:
            robot.token = True
            self.coordinator_sees_token(robot, step)
        report = robot.follower.step(step)
        if report is not None:
            self.deliver(step, self.fleet.progress(robot.id, report.step, report.node, report.heading,
                                                   report.order_id, report.plan_index, report.released_index,
                                                   now=step))

    def forge(self, step: int) -> None:
        """A well-formed lie about a working robot, after its own report of the step: its current
        order at its last index, on its goal.

        (Of a robot that does not report, a lie that claims no more than it could have driven
        since its last report cannot be told from the truth: only the access-control list keeps
        others from speaking for it.)
        """
        rid = self.rng.choice(sorted(self.fleet.robots))
        record = self.fleet.robots[rid]
        if record.task is None or not record.plan or not self._running(self.robots[rid], step):
            return
        self.forged += 1
        self.deliver(step, self.fleet.progress(rid, step, record.plan[-1], None, record.task,
                                               plan_index=len(record.plan) - 1, released_index=record.released_index,
                                               now=step))

    # -- the run -------------------------------------------------------------------------
    def run(self, steps: int) -> None:
        rng = self.rng
        for step in range(steps):
            for robot in self.robots.values():
                robot.track.append(robot.driver.position()[0])
            if rng.random() < 0.5:
                goal = rng.choice(self.nodes)
                self.deliver(step, self.fleet.submit(TaskRequest(id=f"t{step}", goal=goal), step))
            for robot in self.robots.values():
                self.robot_step(robot, step)
            if rng.random() < 0.15:
                self.forge(step)
            out = self.fleet.tick(step, EPOCH, DT)
            if rng.random() < 0.05:
                # SIGKILL between the commit and the publish: the records have it, nobody heard it
                self.restart_coordinator(step + 1)
            else:
                self.deliver(step, out)
            self._inject_robot_faults(step)

    def calm(self, start: int, steps: int) -> None:
        """The faults are over: every robot's software runs again (hung ones resume when their
        hang ends), nobody lies, no new tasks; the fleet goes on for ``steps`` steps."""
        for step in range(start, start + steps):
            for robot in self.robots.values():
                robot.track.append(robot.driver.position()[0])
            for robot in self.robots.values():
                self.robot_step(robot, step)
            self.deliver(step, self.fleet.tick(step, EPOCH, DT))

    def unfinished(self) -> dict[str, str]:
        """Accepted tasks that are not done, with their state (a failed task says why)."""
        return {t.id: f"{t.state} {t.reason}".strip() for t in self.fleet.tasks.values() if t.state != "done"}

    def _inject_robot_faults(self, step: int) -> None:
        rng = self.rng
        for robot in self.robots.values():
            if not self._running(robot, step + 1) or is_edge_position(robot.driver.position()[0]):
                continue  # (a robot killed on a lane would have to announce on a lane: not modelled)
            roll = rng.random()
            if roll < 0.01:  # its process is killed, and started again a moment later
                robot.down_until = step + 1 + self.RESTART_AFTER + rng.randrange(8)
                robot.token = False
                self.fleet.set_alive(robot.id, False, step + 1)
            elif roll < 0.02:  # SIGSTOP, then SIGCONT
                robot.hung_since = step + 1
                robot.hung_until = step + 1 + rng.randrange(2, 12)

    def trajectories(self) -> dict:
        return {"format": "chronofleet-plan", "version": 1, "planner": "executed", "start_step": 0, "unplanned": [],
                "robots": [{"id": r.id, "start": r.track[0], "goal": r.track[-1], "path": r.track}
                           for r in self.robots.values()]}


SimRobot.hung_since = -1  # type: ignore[attr-defined]  (set when a hang is injected)


CALM_STEPS = 200
"""Steps without faults after the faulty ones: enough for 6 robots to finish the ~60 tasks of a
run (a deadlock, a lost message or a task given up would leave some undone)."""


@settings(max_examples=int(os.environ.get("CHRONOFLEET_FAULT_EXAMPLES", "40")), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10**6))
def test_faults_never_make_robots_collide_lies_finish_nothing_and_every_task_gets_done(seed: int):
    run = FaultyFleet(seed)
    run.run(steps=120)
    run.calm(120, CALM_STEPS)
    assert run.unfinished() == {}, "accepted tasks left undone after the faults were over"
    report = audit_plan(run.graph, run.trajectories())
    assert report.ok, [f.message for f in report.findings[:5]]
    assert run.done_early == []
    assert all(len(v) == 1 for v in run.done.values()), {k: v for k, v in run.done.items() if len(v) > 1}


def test_the_fault_run_does_something():
    """The random fleet above is not idle: tasks get done, coordinators restart, lies are told."""
    done = restarts = forged = implausible = 0
    for seed in range(5):
        run = FaultyFleet(seed)
        run.run(steps=120)
        done += len(run.done)
        restarts += run.restarts
        forged += run.forged
        implausible += run.implausible_before + run.fleet.counters.rejected.get("implausible-progress", 0)
    assert done >= 20 and restarts >= 5 and forged >= 20 and implausible >= 10, (done, restarts, forged, implausible)
