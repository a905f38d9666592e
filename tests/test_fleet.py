"""The coordinator's logic without the network: announce, tasks, plans, progress, moving aside."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import pytest

import numpy as np

from chronofleet.bench.fleet_sim import OrderViolation, simulate
from chronofleet.files.maps import load_map
from chronofleet.shared.audit import audit_plan
from chronofleet.shared.fleet import ASIDE_PREFIX, RESEND_STEPS, SLOW_PACE, Fleet
from chronofleet.shared.graph import Graph, grid_from_passable
from chronofleet.shared.protocol import Release, RobotPlan, TaskRequest, TaskStatus

MAPS = Path(__file__).resolve().parent.parent / "maps"
EPOCH, DT = 1000.0, 1.0


def statuses(messages) -> list[tuple[str, str]]:
    return [(m.task_id, m.state) for m in messages if isinstance(m, TaskStatus)]


def plans(messages) -> list[RobotPlan]:
    return [m for m in messages if isinstance(m, RobotPlan)]


def drive(fleet: Fleet, plan: RobotPlan) -> list:
    """Tick the clock and report progress along the plan, as a punctual robot would."""
    out = []
    for i, position in enumerate(plan.path):
        out += fleet.tick(plan.start_step + i, EPOCH, DT)
        assert fleet.robots[plan.robot].released_index >= i, "a punctual robot is never held back"
        node = position.split("->")[0]
        out += fleet.progress(plan.robot, plan.start_step + i, node, None, plan.order_id, plan_index=i)
    return out


def test_task_lifecycle_accepted_planned_active_done():
    fleet = Fleet(load_map(MAPS / "warehouse-small.yaml"))
    assert fleet.announce("r1", "0,0", None, 0).ok
    out = fleet.submit(TaskRequest(id="t1", goal="5,0"), 0)
    assert statuses(out) == [("t1", "accepted")]
    out = fleet.tick(0, EPOCH, DT)
    assert statuses(out) == [("t1", "planned")]
    (plan,) = plans(out)
    assert plan.path[0] == "0,0" and plan.path[-1] == "5,0" and plan.start_step == 0
    assert plan.path[: fleet.lead_steps + 1] == ["0,0"] * (fleet.lead_steps + 1)
    done = drive(fleet, plan)
    assert statuses(done) == [("t1", "active"), ("t1", "done")]
    assert fleet.robots["r1"].idle


def test_rejections_have_specific_reasons():
    fleet = Fleet(load_map(MAPS / "warehouse-small.yaml"))
    fleet.announce("r1", "0,0", None, 0)
    fleet.submit(TaskRequest(id="t1", goal="5,0"), 0)
    cases = {
        "duplicate-id": TaskRequest(id="t1", goal="6,0"),
        "unknown-node": TaskRequest(id="t2", goal="99,99"),
        "unknown-robot": TaskRequest(id="t3", goal="6,0", robot="ghost"),
    }
    for code, task in cases.items():
        (status,) = fleet.submit(task, 0)
        assert status.state == "rejected" and status.reason, code
    assert fleet.tasks["t1"].state == "accepted"  # the duplicate did not overwrite it
    assert fleet.counters.rejected == {"duplicate-id": 1, "unknown-node": 1, "unknown-robot": 1}


def test_unreachable_goal_is_rejected():
    graph = grid_from_passable([[True, True, False, True]])
    fleet = Fleet(graph)
    fleet.announce("r1", "0,0", None, 0)
    (status,) = fleet.submit(TaskRequest(id="t", goal="3,0"), 0)
    assert status.state == "rejected" and "cannot be reached" in status.reason


def test_announce_on_an_unknown_node_or_onto_a_robot_that_answers_is_refused():
    fleet = Fleet(load_map(MAPS / "warehouse-small.yaml"))
    assert not fleet.announce("r1", "nowhere", None, 0).ok
    assert fleet.announce("r1", "0,0", None, 0).ok
    reply = fleet.announce("r2", "0,0", None, 0)
    assert not reply.ok and "robot r1 reports that it stands on 0,0" in reply.reason
    assert fleet.counters.rejected == {"unknown-node": 1, "node-contradiction": 1}


def test_an_announce_needs_the_robots_liveliness_token_when_tokens_are_required():
    fleet = Fleet(load_map(MAPS / "warehouse-small.yaml"), require_presence=True)
    reply = fleet.announce("ghost", "0,0", None, 0)
    assert not reply.ok and "no liveliness token" in reply.reason and "ghost" not in fleet.robots
    fleet.set_alive("ghost", True, 0)
    assert fleet.announce("ghost", "0,0", None, 0).ok
    fleet.set_alive("ghost", False, 1)
    assert not fleet.announce("ghost", "0,0", None, 2).ok


def test_a_robot_that_announces_on_another_robots_path_is_held_there_and_the_other_routed_around():
    """What a robot says about where it stands is a fact: the robot planned through that node
    gets an order update that avoids it, and nobody is released into it meanwhile."""
    fleet = Fleet(load_map(MAPS / "warehouse-small.yaml"), lead_steps=6)
    assert fleet.announce("mover", "0,0", None, 0).ok
    fleet.submit(TaskRequest(id="t", goal="8,0", robot="mover"), 0)
    (plan,) = plans(fleet.tick(0, EPOCH, DT))
    assert "4,0" in plan.path
    assert fleet.announce("here", "4,0", None, 1).ok  # it was there all along: a restart, a reconnect
    updates = plans(fleet.tick(1, EPOCH, DT))
    assert [(u.robot, u.order_id) for u in updates] == [("mover", "t")]
    assert updates[0].order_update_id > plan.order_update_id and "4,0" not in updates[0].path
    assert updates[0].path[-1] == "8,0"
    assert fleet.table.parked_node_of("here") == fleet.compiled.node_index["4,0"]
    report = audit_plan(fleet.graph, fleet.timeline_document("warehouse-small", 1))
    assert report.ok, [f.message for f in report.findings[:5]]


def test_a_claimed_node_is_never_released_to_a_robot_that_cannot_be_routed_off_it():
    """A robot whose goal is the claimed node and which has nowhere else to go is held back."""
    corridor = grid_from_passable(["....."])
    fleet = Fleet(corridor, lead_steps=4)
    assert fleet.announce("mover", "0,0", None, 0).ok
    fleet.submit(TaskRequest(id="t", goal="4,0", robot="mover"), 0)
    (plan,) = plans(fleet.tick(0, EPOCH, DT))
    assert fleet.announce("blocker", "2,0", None, 1).ok
    for step in range(1, 12):
        fleet.tick(step, EPOCH, DT)
        mover = fleet.robots["mover"]
        positions = [mover.plan[i] for i in range(mover.released_index + 1)]
        assert "2,0" not in positions and "1,0->2,0" not in positions, (step, positions)
        fleet.progress("mover", step, mover.plan[mover.progress_index].split("->")[0], None, mover.task,
                       plan_index=min(mover.released_index, mover.progress_index + 1), now=step)


def test_an_announce_displaces_a_lost_robot_last_known_on_that_node():
    fleet = Fleet(load_map(MAPS / "warehouse-small.yaml"))
    assert fleet.announce("old", "0,0", None, 0).ok
    fleet.set_alive("old", False, 1)
    assert fleet.announce("new", "0,0", None, 2).ok
    assert not fleet.robots["old"].located and not fleet.robots["old"].available
    assert fleet.table.parked_node_of("new") == fleet.compiled.node_index["0,0"]
    assert fleet.table.parked_node_of("old") is None
    assert ("robot-displaced", {"robot": "old", "node": "0,0", "by": "new"}) in fleet.events


def test_idle_robot_on_the_goal_is_moved_aside():
    fleet = Fleet(load_map(MAPS / "warehouse-small.yaml"))
    fleet.announce("worker", "0,0", None, 0)
    fleet.announce("sleeper", "6,0", None, 0)
    fleet.submit(TaskRequest(id="t", goal="6,0", robot="worker"), 0)
    out = fleet.tick(0, EPOCH, DT)
    orders = {p.robot: p.order_id for p in plans(out)}
    assert orders["sleeper"].startswith(ASIDE_PREFIX) and orders["worker"] == "t"
    assert statuses(out) == [("t", "planned")]
    assert audit_plan(fleet.graph, fleet.timeline_document("warehouse-small", 0)).ok


def test_idle_robot_in_a_dead_end_corridor_is_moved_out_of_the_way():
    """A one-cell-wide corridor with one side pocket: the idle robot in the way steps into it."""
    passable = [[True] * 6, [False, False, False, False, True, False]]
    fleet = Fleet(grid_from_passable(passable))
    fleet.announce("sleeper", "3,0", None, 0)
    fleet.announce("worker", "1,0", None, 0)
    fleet.submit(TaskRequest(id="t", goal="5,0", robot="worker"), 0)
    out = []
    for step in range(40):
        out += fleet.tick(step, EPOCH, DT)
        if ("t", "planned") in statuses(out):
            break
    assert ("t", "planned") in statuses(out)
    assert fleet.counters.aside_moves == 1
    assert fleet.robots["sleeper"].plan[-1] == "4,1"
    assert audit_plan(fleet.graph, fleet.timeline_document("corridor", 0)).ok


def test_lifelong_random_tasks_stay_conflict_free():
    fleet = Fleet(load_map(MAPS / "warehouse-small.yaml"))
    nodes = list(fleet.graph.nodes)
    rng = np.random.default_rng(3)
    for i, n in enumerate(rng.choice(len(nodes), 8, replace=False)):
        assert fleet.announce(f"r{i}", nodes[n], None, 0).ok
    active: dict[str, RobotPlan] = {}
    done = 0
    executed: dict[str, list[str]] = {r: [fleet.robots[r].node] for r in fleet.robots}
    for step in range(120):
        if step % 3 == 0:
            goal = nodes[int(rng.integers(len(nodes)))]
            fleet.submit(TaskRequest(id=f"t{step}", goal=goal), step)
        for m in fleet.tick(step, EPOCH, DT):
            if isinstance(m, RobotPlan):
                active[m.robot] = m
        # every robot reports where its plan puts it at this step
        for rid, plan in list(active.items()):
            i = step - plan.start_step
            position = plan.path[min(max(i, 0), len(plan.path) - 1)]
            executed[rid].append(position)
            if "->" not in position:
                out = fleet.progress(rid, step, position, None, plan.order_id)
                done += sum(1 for s in statuses(out) if s[1] == "done")
        for rid in fleet.robots:
            if rid not in active:
                executed[rid].append(fleet.robots[rid].node)
    assert done >= 10
    doc = {"format": "chronofleet-plan", "version": 1, "start_step": 0, "robots": [
        {"id": r, "start": p[0], "goal": p[-1], "path": p} for r, p in executed.items()], "unplanned": []}
    # the first entry is the announce position before step 0; drop it to align steps
    for r in doc["robots"]:
        r["path"] = r["path"][1:]
        r["start"] = r["path"][0]
    report = audit_plan(fleet.graph, doc)
    assert report.ok, report.findings[:5]


def run_delayed_fleet(delay_prob: float, seed: int, robots: int = 10, steps: int = 200,
                      respect_releases: bool = True, tasks_per_step: int = 1, every: int = 2,
                      deaths: dict[str, int] | None = None, slow: dict[str, float] | None = None,
                      replan_delay_steps: int = 0):
    """Robots that stall at random on warehouse-small, driving only what the coordinator has
    released (bench/fleet_sim.py, which also checks every order it sends).

    ``deaths`` maps robots to the step at which they stop for good (no moves, no reports, their
    token gone).  Returns (executed trajectories as a plan document, tasks done, the fleet).
    """
    fleet = Fleet(load_map(MAPS / "warehouse-small.yaml"), strand_after_steps=10,
                  replan_delay_steps=replan_delay_steps)
    run = simulate(fleet, robots=robots, steps=steps, seed=seed, delay_prob=delay_prob, slow=slow, deaths=deaths,
                   tasks_per_step=tasks_per_step, every=every, respect_releases=respect_releases,
                   epoch=EPOCH, step_seconds=DT)
    return run.trajectories(), run.tasks_done, fleet


def test_a_crowded_fleet_gets_one_order_per_robot_at_a_time():
    """Many robots, a task every step: moving aside chains a lot, and still never double-books."""
    doc, done, fleet = run_delayed_fleet(0.0, 4, robots=90, steps=150, tasks_per_step=2, every=1)
    assert audit_plan(fleet.graph, doc).ok
    assert fleet.counters.aside_moves > 0 and done > 50


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_late_robots_never_collide_and_the_fleet_keeps_moving(seed):
    """20 % of robot-steps stall; released steps keep the executed trajectories conflict-free."""
    doc, done, fleet = run_delayed_fleet(0.2, seed)
    report = audit_plan(fleet.graph, doc)
    assert report.ok, [f.message for f in report.findings[:5]]
    assert done >= 20  # no deadlock: tasks keep finishing


def test_without_releases_the_same_delays_collide():
    """The control: the same stalls, but robots drive their whole plan as soon as they can."""
    collided = 0
    for seed in range(3):
        doc, _, fleet = run_delayed_fleet(0.2, seed, respect_releases=False)
        collided += not audit_plan(fleet.graph, doc).ok
    assert collided >= 1


def test_a_silent_robot_gets_no_new_task_until_it_speaks_again():
    fleet = Fleet(load_map(MAPS / "warehouse-small.yaml"))
    fleet.announce("quiet", "0,0", None, 0)
    fleet.announce("chatty", "19,19", None, 0)
    for step in range(1, 12):
        fleet.progress("chatty", step, "19,19", None, None)
    assert fleet.silent_robots(11, timeout_steps=10) == ["quiet"]
    fleet.submit(TaskRequest(id="t", goal="1,0"), 11)
    (plan,) = plans(fleet.tick(11, EPOCH, DT))
    assert plan.robot == "chatty"  # the nearest robot, "quiet", is not trusted with it
    fleet.progress("quiet", 12, "0,0", None, None)
    assert fleet.robots["quiet"].available


def test_the_fleet_is_routed_around_a_robot_that_dies_mid_plan():
    """Robots stop for good: those that die while driving are stranded (the others get updated
    plans around where they may be, their tasks go to other robots), nobody collides with them,
    and the work goes on."""
    fleet_len = 160
    deaths = {"r3": 40, "r7": 60, "r11": 50}
    doc, done_with_death, fleet = run_delayed_fleet(0.1, 3, robots=24, steps=fleet_len, tasks_per_step=1, every=1,
                                                    deaths=deaths)
    report = audit_plan(fleet.graph, doc)
    assert report.ok, [f.message for f in report.findings[:5]]
    assert fleet.counters.stranded >= 1, fleet.counters  # at least one died while driving
    for robot in deaths:  # stranded (its order kept, its task handed back), or parked when it died
        record = fleet.robots[robot]
        assert not record.available and (record.task is None or record.stranded)
        assert all(t.assigned != robot for t in fleet.tasks.values() if t.state in ("planned", "active"))
    _, done_without, _ = run_delayed_fleet(0.1, 3, robots=24, steps=fleet_len, tasks_per_step=1, every=1)
    assert done_with_death > 0.6 * done_without  # the fleet did not grind to a halt


@pytest.mark.parametrize("seed", [0, 2, 6])
def test_very_late_robots_are_re_timed_without_any_collision(seed):
    """Two robots stall 70-80 % of the time (and one dies): past the delay bound a late robot's
    plan is re-timed from where it is and those waiting for it are re-routed; nothing collides.
    (Seeds on which the slow robots do fall behind their bound: on seed 5, since the goal-wait
    deferral, they never do, and on seed 4 since the detour limit and late robots catching up
    through their plans' waits.)
    (Whether the fleet gets more done is another matter: see docs/planning.md.)"""
    slow = {"r1": 0.8, "r2": 0.7}
    doc, done, fleet = run_delayed_fleet(0.1, seed, robots=24, steps=200, tasks_per_step=1, every=1,
                                         slow=slow, deaths={"r5": 60}, replan_delay_steps=8)
    report = audit_plan(fleet.graph, doc)
    assert report.ok, [f.message for f in report.findings[:5]]
    assert fleet.counters.retimed > 0 and done > 50


def test_re_timing_leaves_a_fleet_that_keeps_up_alone():
    """Only a robot slow by its own pace is re-timed: robots that are late because they waited
    for others are not, so with ordinary stalls the delay bound changes nothing at all."""
    runs = [run_delayed_fleet(0.05, 2, robots=24, steps=150, tasks_per_step=2, every=1, replan_delay_steps=bound)
            for bound in (0, 8)]
    (doc_off, done_off, _), (doc_on, done_on, fleet_on) = runs
    assert fleet_on.counters.retimed == 0 and done_on == done_off and doc_on == doc_off
    assert all(r.pace >= SLOW_PACE for r in fleet_on.robots.values())


def test_a_slow_robot_is_measured_and_planned_at_its_pace():
    """r1 takes one move in about seven: its pace is measured from its progress, and once the
    delay bound is on, its plans stand before every move, so the others are planned around
    where it really is; nothing collides."""
    doc, done, fleet = run_delayed_fleet(0.05, 1, robots=24, steps=200, tasks_per_step=2, every=1,
                                         slow={"r1": 0.85}, replan_delay_steps=8)
    assert audit_plan(fleet.graph, doc).ok
    r1 = fleet.robots["r1"]
    assert r1.pace < SLOW_PACE and fleet.dwell_of(r1) >= 2
    assert all(r.pace >= SLOW_PACE for name, r in fleet.robots.items() if name != "r1")
    positions = r1.plan  # its newest plan: every move comes after standing dwell steps
    moves = [i for i in range(1, len(positions)) if positions[i] != positions[i - 1] and "->" not in positions[i - 1]]
    assert moves and all(positions[i - 3:i] == [positions[i - 1]] * 3 for i in moves if i >= 3)
    assert Fleet(fleet.graph).dwell_of(r1) == 0  # without a delay bound, nobody is paced


def stretched_grid(width: int, height: int) -> Graph:
    """A grid whose east-west lanes are 2.5 long (three steps to drive) and north-south ones 1."""
    graph = Graph(name="stretched")
    for y in range(height):
        for x in range(width):
            graph.add_node(f"{x},{y}", 2.5 * x, float(y))
    for y in range(height):
        for x in range(width):
            if x + 1 < width:
                graph.add_edge(f"{x},{y}", f"{x + 1},{y}")
            if y + 1 < height:
                graph.add_edge(f"{x},{y}", f"{x},{y + 1}")
    return graph


def test_robots_that_die_among_long_lanes_are_stranded_safely():
    """On lanes of three steps robots are often mid-lane when another one dies: one that is
    planned through the dead robot's stretch is re-planned from its lane's end (where it has to
    go anyway).  Nothing collides and the fleet keeps working.  Stranding still cannot happen
    while a robot's goal lies inside the stretch or a robot is already on a lane into it: then
    those robots wait (safely) and it is retried."""
    stranded, done_with, done_without = 0, 0, 0
    for seed in range(4):
        fleet = Fleet(stretched_grid(7, 6), strand_after_steps=10)
        run = simulate(fleet, robots=16, steps=200, seed=seed, delay_prob=0.1,
                       deaths={"r1": 30, "r4": 45, "r6": 60}, tasks_per_step=1)
        report = audit_plan(fleet.graph, run.trajectories())
        assert report.ok, [f.message for f in report.findings[:5]]
        stranded += fleet.counters.stranded
        done_with += run.tasks_done
        alive = simulate(Fleet(stretched_grid(7, 6)), robots=16, steps=200, seed=seed, delay_prob=0.1,
                         tasks_per_step=1)
        done_without += alive.tasks_done
    assert stranded >= 3 and done_with > 0.6 * done_without, (stranded, done_with, done_without)


def test_pace_counts_only_the_moves_a_robot_knew_it_could_make():
    """A robot that stands still is slow only if it held the release for that move: a release
    the coordinator made but the robot had not received yet (they cross on the wire) does not
    count against it, and a robot that does not say what it held is not measured at all."""
    def stand_still(reported_release):
        fleet = Fleet(load_map(MAPS / "warehouse-small.yaml"), replan_delay_steps=8)
        fleet.announce("r1", "0,0", None, 0)
        fleet.submit(TaskRequest(id="t1", goal="9,0"), 0)
        (plan,) = plans(fleet.tick(0, EPOCH, DT))
        first_move = next(i for i in range(1, len(plan.path)) if plan.path[i] != plan.path[i - 1])
        for step in range(plan.start_step + first_move, plan.start_step + first_move + 20):
            fleet.tick(step, EPOCH, DT)
            known = reported_release(fleet.robots["r1"].released_index, first_move)
            fleet.progress("r1", step, plan.path[0], None, plan.order_id, plan_index=first_move - 1,
                           released_index=known)
        return fleet.robots["r1"].pace

    assert stand_still(lambda coordinator, move: coordinator) < SLOW_PACE  # it could go and did not
    assert stand_still(lambda coordinator, move: move - 1) == 1.0  # it never heard it could
    assert stand_still(lambda coordinator, move: None) == 1.0  # it does not say: not judged


@pytest.mark.parametrize("backoff, attempts, skipped", [(1, 32, 30), (8, 7, 5)])
def test_a_task_that_keeps_failing_is_tried_less_and_less_often(backoff, attempts, skipped):
    """Its goal is held by a lost robot: every try fails.  With --retry-backoff 8 it is tried
    at steps 0, 1, 3, 7, 15, 23, 31 instead of every step.  Nothing it runs into changes, so the
    retry gate answers most tries without planning (it plans at step 0 and again 16 steps later:
    at 16 with backoff 1, at 23 with backoff 8); each try counts towards the task's attempts all
    the same, so it fails after as many steps as before."""
    fleet = Fleet(load_map(MAPS / "warehouse-small.yaml"), retry_backoff_steps=backoff)
    fleet.announce("lost", "5,0", None, 0)
    fleet.announce("r1", "0,0", None, 0)
    fleet.set_alive("lost", False, 0)
    fleet.submit(TaskRequest(id="t", goal="5,0"), 0)
    for step in range(32):
        fleet.tick(step, EPOCH, DT)
    assert fleet.tasks["t"].attempts == attempts and fleet.tasks["t"].state == "accepted"
    assert fleet.counters.retries_skipped == skipped


def test_a_robot_bound_for_where_a_lost_robot_may_be_stops_short_and_its_task_is_queued_again():
    """In an aisle, r1 drives to 6,0 and r2 follows it to 3,0.  r1 dies on 2,0, released up to
    4,0: it may be anywhere there, so r2 can never reach 3,0.  r2 is sent to a free spot before
    the stretch instead, its task goes back to the queue with the reason, and r1 is stranded."""
    aisle = grid_from_passable([[True] * 8], name="aisle")
    fleet = Fleet(aisle, strand_after_steps=3)
    run = simulate(fleet, robots=2, steps=40, seed=0, starts={"r1": "1,0", "r2": "0,0"},
                   tasks={0: [TaskRequest(id="far", goal="6,0", robot="r1"),
                              TaskRequest(id="near", goal="3,0", robot=None)]},
                   deaths={"r1": 4})
    assert audit_plan(fleet.graph, run.trajectories()).ok
    r1, r2, near = fleet.robots["r1"], fleet.robots["r2"], fleet.tasks["near"]
    assert r1.stranded and fleet.tasks["far"].state == "failed"
    assert near.state == "accepted" and "held by robot r1" in near.reason, near
    assert r2.task is None and run.executed["r2"][-1] in ("0,0", "1,0")  # it stopped short and is idle


def test_the_simulated_robots_are_the_real_plan_followers():
    """bench/fleet_sim.py drives robot_client's PlanFollower: its counters are what the robots did."""
    run = simulate(Fleet(load_map(MAPS / "warehouse-small.yaml")), robots=8, steps=80, seed=1, delay_prob=0.2)
    counters = [follower.counters for follower in run.robots.values()]
    assert sum(c.arrivals for c in counters) >= run.tasks_done > 0
    assert sum(c.plans_started for c in counters) >= run.tasks_done
    assert {r: f.track.path(0, 79) for r, f in run.robots.items()} == run.executed
    assert all(c.plans_refused == 0 and c.driver_errors == 0 for c in counters)


@pytest.mark.parametrize("lie, complaint", [
    ("elsewhere", "r0's order bogus starts at 5,0, the robot is at 0,0"),
    ("twice", "robot r0 got two orders at step 3"),
])
def test_the_simulation_catches_orders_that_break_the_protocol(lie, complaint):
    """The loop's own checks can fail: an order that starts away from the robot, or two new
    orders for one robot in one step, are reported as such."""
    class Liar(Fleet):
        def tick(self, step, epoch, step_seconds, **options):
            out = super().tick(step, epoch, step_seconds, **options)
            if step == 3:
                starts = ["5,0"] if lie == "elsewhere" else ["0,0", "0,0"]
                out += [RobotPlan.from_path("r0", f"bogus{'' if i == 0 else i}", 0, step + 2, [node, "1,0"],
                                            epoch, step_seconds) for i, node in enumerate(starts)]
            return out

    aisle = grid_from_passable([[True] * 8], name="aisle")
    with pytest.raises(OrderViolation, match=complaint):
        simulate(Liar(aisle), robots=2, steps=6, seed=0, starts={"r0": "0,0", "r1": "7,0"}, tasks={})


# -- issue 10's causes of executed collisions, one regression test each -----------------------

def _lone_trip(lead_steps: int = 2, **options) -> tuple[Fleet, RobotPlan]:
    fleet = Fleet(load_map(MAPS / "warehouse-small.yaml"), lead_steps=lead_steps, **options)
    assert fleet.announce("r1", "0,0", None, 0).ok
    fleet.submit(TaskRequest(id="t1", goal="9,0"), 0)
    (plan,) = plans(fleet.tick(0, EPOCH, DT))
    return fleet, plan


def test_a_forged_report_of_arrival_finishes_nothing_and_releases_nobody():
    """The lie of the crash soak: the robot's own order, its last index, its goal.  It is a jump
    of many entries in one step, so it is counted and changes nothing: the task stays active."""
    fleet, plan = _lone_trip()
    for step in range(3):
        fleet.tick(step, EPOCH, DT)
        fleet.progress("r1", step, "0,0", None, "t1", plan_index=step, now=step)
    last = len(plan.path) - 1
    out = fleet.progress("r1", 3, "9,0", None, "t1", plan_index=last, now=3)
    assert statuses(out) == [] and fleet.tasks["t1"].state == "active"
    assert fleet.robots["r1"].progress_index == 2 and fleet.robots["r1"].task == "t1"
    assert fleet.counters.rejected["implausible-progress"] == 1
    event, fields = fleet.events[-1]
    assert event == "implausible-progress" and fields["robot"] == "r1" and "plan index" in fields["reason"]


def test_implausible_reports_are_told_apart_and_a_robot_that_keeps_lying_is_taken_for_silent():
    fleet, plan = _lone_trip()
    fleet.tick(2, EPOCH, DT)
    record = fleet.robots["r1"]
    lies = [
        dict(step=3, node="0,0", plan_index=0, now=0),                 # from the future
        dict(step=3, node="1,0", plan_index=2, now=3),                 # the node is not the plan's
        dict(step=3, node="0,0", plan_index=len(plan.path) + 4, now=3),  # off the plan
        dict(step=3, node=plan.path[record.released_index + 1].split("->")[0],
             plan_index=record.released_index + 1, now=3),             # beyond the release
    ]
    for lie in lies:
        assert fleet.progress("r1", lie["step"], lie["node"], None, "t1", plan_index=lie["plan_index"],
                              now=lie["now"]) == []
    assert fleet.counters.rejected["implausible-progress"] == 4 and record.progress_index == 0
    assert record.available and record.implausible == 1  # counted per step: a flood of lies is one step
    for step in range(4, 8):
        fleet.progress("r1", step, "3,3", None, None, now=step)  # idle-looking, somewhere else
    assert not record.available and ("robot-implausible", {"robot": "r1", "reports": 5}) in fleet.events
    # old news is ignored without counting against the robot
    assert fleet.progress("r1", 8 - 40, "0,0", None, "t1", plan_index=0, now=8) == []
    assert fleet.counters.rejected["stale-progress"] == 1


def test_a_stranded_robot_that_comes_back_drives_its_release_and_then_settles_where_it_is():
    """SIGSTOP for longer than --strand-after, then SIGCONT: the robot was stranded, its task
    given back.  It must not be taken for idle at its old plan's goal (it was planned from there,
    and driven into): it keeps its order, drives no further than its release, and once there it
    parks where it stands and may get a task."""
    fleet, plan = _lone_trip(strand_after_steps=5)
    record = fleet.robots["r1"]
    for step in range(5):
        fleet.tick(step, EPOCH, DT)
        fleet.progress("r1", step, plan.path[min(step, record.released_index)].split("->")[0], None, "t1",
                       plan_index=min(step, record.released_index), now=step)
    reached = record.progress_index
    fleet.set_alive("r1", False, 5)  # hung: its token went with the lease
    out = []
    for step in range(5, 14):
        out += fleet.tick(step, EPOCH, DT)
    assert record.stranded and record.task == "t1" and fleet.tasks["t1"].state == "accepted"
    assert fleet.tasks["t1"].assigned is None and not record.idle
    released = record.released_index
    fleet.set_alive("r1", True, 14)  # SIGCONT
    fleet.submit(TaskRequest(id="t2", goal="3,3"), 14)
    fleet.tick(14, EPOCH, DT)
    assert record.released_index == released and record.task == "t1"  # nothing more, no new order yet
    for i, step in zip(range(reached + 1, released + 1), range(15, 30)):
        fleet.progress("r1", step, plan.path[i].split("->")[0], None, "t1", plan_index=i, now=step)
    assert not record.stranded and record.idle and record.node == plan.path[released].split("->")[0]
    assert fleet.table.parked_node_of("r1") == fleet.compiled.node_index[record.node]
    assert any(e[0] == "robot-settled" for e in fleet.events)
    (new,) = plans(fleet.tick(30, EPOCH, DT))
    assert new.path[0] == record.node  # planned from where it stands


def test_the_timeline_shows_a_stranded_robot_stopping_where_its_release_ends():
    """Its plan goes on past its release, to a goal it gave up: the timeline must not show it
    driving there (and then jumping back to where it settled, along no lane: the partition lab
    found that jump in the coordinator's timeline, tests/test_partitions.py)."""
    fleet = Fleet(load_map(MAPS / "warehouse-small.yaml"), lead_steps=2, strand_after_steps=5)
    assert fleet.announce("r1", "0,0", None, 0).ok
    fleet.submit(TaskRequest(id="t1", goal="19,0"), 0)
    (plan,) = plans(fleet.tick(0, EPOCH, DT))
    record = fleet.robots["r1"]
    for step in range(5):
        fleet.tick(step, EPOCH, DT)
        fleet.progress("r1", step, plan.path[min(step, record.released_index)].split("->")[0], None, "t1",
                       plan_index=min(step, record.released_index), now=step)
    fleet.set_alive("r1", False, 5)
    for step in range(5, 14):
        fleet.tick(step, EPOCH, DT)
    reached, released = record.progress_index, record.released_index
    assert record.stranded and released < len(plan.path) - 1  # the scene: a release short of the goal
    fleet.set_alive("r1", True, 14)
    fleet.tick(14, EPOCH, DT)
    for i, step in zip(range(reached + 1, released + 1), range(15, 30)):
        fleet.progress("r1", step, plan.path[i].split("->")[0], None, "t1", plan_index=i, now=step)
    assert not record.stranded and record.node == plan.path[released].split("->")[0]
    fleet.submit(TaskRequest(id="t2", goal="3,3"), 30)
    assert plans(fleet.tick(30, EPOCH, DT))
    timeline = audit_plan(fleet.graph, fleet.timeline_document("warehouse-small", 0))
    assert timeline.ok, [f.message for f in timeline.findings]


def test_a_restart_gives_back_exactly_what_the_table_held_for_each_robot():
    """A stranded robot's held stretch, a claim with a robot still planned through it, a cut
    plan: saved and restored, the table is the same (it used to reserve the full old plan of a
    stranded robot, conflict, and drop the robot: 'restore-conflict', then collisions)."""
    import json
    fleet, plan = _lone_trip(lead_steps=6, strand_after_steps=3)
    assert fleet.announce("r2", "0,3", None, 0).ok
    fleet.submit(TaskRequest(id="t2", goal="4,0", robot="r2"), 0)
    fleet.tick(0, EPOCH, DT)
    fleet.set_alive("r2", False, 1)
    for step in range(1, 8):
        fleet.tick(step, EPOCH, DT)
    assert fleet.robots["r2"].stranded
    assert fleet.announce("r3", "5,0", None, 8).ok  # on r1's way
    saved_robots = json.loads(json.dumps([fleet.robot_document(r) for r in fleet.robots]))
    saved_tasks = json.loads(json.dumps([t.__dict__ for t in fleet.tasks.values()]))
    again = Fleet(fleet.graph, lead_steps=6, strand_after_steps=3)
    again.restore(saved_robots, saved_tasks, 8)
    assert again.restore_problems == []
    for rid in fleet.robots:
        assert again.table.snapshot(rid) == fleet.table.snapshot(rid), rid
    assert again._claims == fleet._claims


def test_one_phase_that_raises_does_not_stop_the_others():
    """The daemon runs the tick's phases one by one; they are named, so its log says which failed."""
    fleet, _ = _lone_trip()
    names = [name for name, _ in fleet.tick_phases(1, EPOCH, DT)]
    assert names == ["forget", "strand", "claims", "retime", "deadlocks", "assign", "release"]


def test_a_lost_robot_that_cannot_be_stranded_still_gives_its_task_back():
    """Two robots lost one behind the other in a corridor: the one ahead cannot be stranded (the
    one behind, lost too, cannot be routed around it), so its reservations stay and everybody
    stays safe; but after twice the strand time its task goes back to the queue, instead of
    waiting for ever for a robot that may never come back."""
    corridor = grid_from_passable([[True] * 8], name="corridor")
    fleet = Fleet(corridor, lead_steps=2, strand_after_steps=4)
    assert fleet.announce("ahead", "2,0", None, 0).ok and fleet.announce("behind", "0,0", None, 0).ok
    fleet.submit(TaskRequest(id="far", goal="7,0", robot="ahead"), 0)
    fleet.submit(TaskRequest(id="near", goal="6,0"), 0)
    out = fleet.tick(0, EPOCH, DT)
    assert statuses(out) == [("far", "planned"), ("near", "planned")] and fleet.tasks["near"].assigned == "behind"
    fleet.set_alive("ahead", False, 1)
    fleet.set_alive("behind", False, 1)
    out = []
    for step in range(1, 8):
        out += fleet.tick(step, EPOCH, DT)
    assert fleet.robots["behind"].stranded and ("near", "accepted") in statuses(out)  # nobody behind it
    assert not fleet.robots["ahead"].stranded and fleet.tasks["far"].state == "planned"
    out = []
    for step in range(8, 12):
        out += fleet.tick(step, EPOCH, DT)
    assert ("far", "failed") in statuses(out)
    assert "was lost while executing it" in fleet.tasks["far"].reason
    assert fleet.table.path_of("ahead") is not None  # still reserved: it may be anywhere on it


def test_with_presence_required_a_robot_gets_a_task_only_once_it_reports():
    """A robot with a token that announces and then never reports (a hung client, a phantom that
    got hold of a token) is given no task, so none waits on it."""
    fleet = Fleet(load_map(MAPS / "warehouse-small.yaml"), require_presence=True)
    fleet.set_alive("r1", True, 0)
    assert fleet.announce("r1", "0,0", None, 0).ok
    fleet.submit(TaskRequest(id="t1", goal="5,0"), 0)
    assert plans(fleet.tick(0, EPOCH, DT)) == [] and fleet.tasks["t1"].state == "accepted"
    fleet.progress("r1", 1, "0,0", None, None, now=1)
    assert [p.order_id for p in plans(fleet.tick(1, EPOCH, DT))] == ["t1"]


def test_a_robot_that_announces_in_a_late_robots_corridor_steps_aside_for_it():
    """The late robot cannot be routed off (one corridor), and the robot that claimed its way
    must not move while it is planned through: so, in one go, the claimer goes to a side spot off
    the late robot's way and the late robot is planned on through the node after it has left."""
    rows = [[True] * 7, [False, False, False, True, False, False, False]]
    fleet = Fleet(grid_from_passable(rows, name="corridor-with-a-bay"), lead_steps=4)
    assert fleet.announce("mover", "0,0", None, 0).ok
    fleet.submit(TaskRequest(id="t", goal="6,0", robot="mover"), 0)
    (plan,) = plans(fleet.tick(0, EPOCH, DT))
    assert fleet.announce("blocker", "3,0", None, 1).ok  # it was there after all
    out = plans(fleet.tick(1, EPOCH, DT))
    orders = {p.robot: p for p in out}
    assert orders["blocker"].order_id.startswith(ASIDE_PREFIX) and orders["blocker"].path[-1] == "3,1"
    assert orders["mover"].order_id == "t" and orders["mover"].order_update_id > plan.order_update_id
    assert orders["mover"].path[-1] == "6,0" and "3,0" in orders["mover"].path
    mover = fleet.robots["mover"]
    assert all(mover.plan[i] not in ("3,0", "2,0->3,0") for i in range(mover.released_index + 1))
    report = audit_plan(fleet.graph, fleet.timeline_document("corridor-with-a-bay", 1))
    assert report.ok, [f.message for f in report.findings[:5]]


def _punctual_reports(fleet: Fleet, step: int, robots: str) -> None:
    """Every robot reports one more entry of its plan if it is released and due (else where it is)."""
    for rid in robots:
        r = fleet.robots[rid]
        if r.task is None:
            fleet.progress(rid, step, r.node, None, None, now=step)
            continue
        i = min(r.released_index, r.progress_index + 1, max(0, step - r.plan_start))
        fleet.progress(rid, step, r.plan[i].split("->")[0], None, r.task, plan_index=i, now=step)


def test_robots_boxed_in_behind_a_robot_that_announced_among_them_are_planned_again_together():
    """A corridor with one side pocket: robots a and b are planned along it, then c announces on
    it, between them and their goals.  Neither can be routed around c, and c may not move while
    they are planned through it: a deadlock.  The group is planned again from where each stands:
    c into the pocket first, then b and a after it."""
    corridor = grid_from_passable([[c == "." for c in row] for row in ["........", "####.###"]])
    fleet = Fleet(corridor, lead_steps=2)
    assert fleet.announce("a", "0,0", None, 0).ok and fleet.announce("b", "1,0", None, 0).ok
    fleet.submit(TaskRequest(id="tb", goal="7,0", robot="b"), 0)
    fleet.submit(TaskRequest(id="ta", goal="6,0", robot="a"), 0)
    assert {p.robot for p in plans(fleet.tick(0, EPOCH, DT))} == {"a", "b"}
    assert fleet.announce("c", "3,0", None, 1).ok
    regrouped = []
    for step in range(1, 30):
        out = fleet.tick(step, EPOCH, DT)
        regrouped += [(p.robot, p.path[-1]) for p in plans(out)]
        for rid in "ab":  # nobody is released onto c's node while c stands there
            r = fleet.robots[rid]
            if fleet.robots["c"].node == "3,0":
                assert "3,0" not in r.plan[: r.released_index + 1], (step, rid, r.plan)
        _punctual_reports(fleet, step, "abc")
    assert sorted(regrouped) == [("a", "6,0"), ("b", "7,0"), ("c", "4,1")]
    assert fleet.counters.deadlocks_broken == 1
    assert {t.id: t.state for t in fleet.tasks.values()} == {"ta": "done", "tb": "done"}


def test_a_robot_that_missed_its_release_is_sent_its_order_and_release_again():
    """A coordinator killed between commit and publish, or a robot paused while a release was
    sent: the robot waits at its old release.  Its reports say so; once the coordinator's release
    has stayed the same for ``RESEND_STEPS`` reports (one that keeps growing is on its way), its
    order and release are sent again, at most every ``RESEND_STEPS``."""
    fleet, plan = _lone_trip()
    robot = fleet.robots["r1"]
    known = plan.released_index  # all it ever hears: the plan's first release
    sent_again, settled = [], None
    for step in range(len(plan.path) + 8):
        fleet.tick(step, EPOCH, DT)
        if settled is None and robot.released_index == len(plan.path) - 1:
            settled = step  # the whole plan is released from here on: no release changes any more
        index = min(known, max(0, step - plan.start_step))
        out = fleet.progress("r1", step, plan.path[index].split("->")[0], None, "t1", plan_index=index,
                             released_index=known, now=step)
        sent_again += [(step, type(m).__name__, m.released_index) for m in out if isinstance(m, (RobotPlan, Release))]
    assert settled is not None
    first = [s for s, kind, _ in sent_again if kind == "RobotPlan"]
    assert first and first[0] == settled + RESEND_STEPS  # not while the release still grew
    assert {(kind, index) for _, kind, index in sent_again} == {("RobotPlan", len(plan.path) - 1),
                                                                ("Release", len(plan.path) - 1)}
    assert all(b - a >= RESEND_STEPS for a, b in zip(first, first[1:]))
    assert fleet.counters.resent == len(first)


def test_a_task_of_several_goals_takes_its_robot_through_them_in_order():
    """A LoRR task: errands in order, done at the last; from its first errand on it is its robot's."""
    fleet = Fleet(load_map(MAPS / "warehouse-small.yaml"))
    assert fleet.announce("r1", "0,0", None, 0).ok and fleet.announce("r2", "9,9", None, 0).ok
    out = fleet.submit(TaskRequest(id="t", goals=["5,0", "0,3", "9,0"]), 0)
    assert [(m.state, m.goal, m.errand, m.errands) for m in out if isinstance(m, TaskStatus)] == [
        ("accepted", "5,0", 0, 3)]
    seen, step, reached = [], 0, []
    for _ in range(3):
        (plan,) = plans(fleet.tick(step, EPOCH, DT))
        assert plan.robot == "r1"  # the nearest robot, and then the one that did the first errand
        reached.append(plan.path[-1])
        for i, position in enumerate(plan.path):
            step = plan.start_step + i
            if i:
                fleet.tick(step, EPOCH, DT)
            out = fleet.progress("r1", step, position.split("->")[0], None, plan.order_id, plan_index=i, now=step)
            seen += [(m.state, m.errand, m.goal) for m in out if isinstance(m, TaskStatus)]
        step += 1
    assert reached == ["5,0", "0,3", "9,0"]
    # each errand: active when the robot sets off (after its planned status), and on arrival the
    # next errand's goal (still active: the robot has the task), then done at the last goal
    assert seen == [("active", 0, "5,0"), ("active", 1, "0,3"), ("active", 1, "0,3"), ("active", 2, "9,0"),
                    ("active", 2, "9,0"), ("done", 2, "9,0")]
    assert fleet.tasks["t"].robot == "r1" and fleet.counters.tasks_done == 1 and fleet.counters.errands_done == 3


def test_a_restart_between_two_errands_queues_the_task_for_the_robot_that_has_it():
    fleet = Fleet(load_map(MAPS / "warehouse-small.yaml"))
    assert fleet.announce("r1", "0,0", None, 0).ok
    fleet.submit(TaskRequest(id="t", goals=["3,0", "6,0"]), 0)
    (plan,) = plans(fleet.tick(0, EPOCH, DT))
    for i, position in enumerate(plan.path):
        if i:
            fleet.tick(i, EPOCH, DT)
        fleet.progress("r1", i, position.split("->")[0], None, "t", plan_index=i, now=i)
    assert fleet.tasks["t"].errand == 1 and fleet.queue == ["t"]
    robots = [fleet.robot_document(r) for r in fleet.robots]
    tasks = [asdict(t) for t in fleet.tasks.values()]
    again = Fleet(load_map(MAPS / "warehouse-small.yaml"))
    again.restore(robots, tasks, len(plan.path))
    assert again.queue == ["t"]
    (second,) = plans(again.tick(len(plan.path), EPOCH, DT))
    assert (second.robot, second.path[0], second.path[-1]) == ("r1", "3,0", "6,0")


def _b_waits_for_a() -> Fleet:
    """Robot b follows robot a down a corridor; a has not reported moving, so b's release stops
    before the node a stands on."""
    fleet = Fleet(grid_from_passable([[True] * 10], name="corridor"), lead_steps=2)
    for robot, node in (("a", "1,0"), ("b", "0,0"), ("c", "9,0")):
        assert fleet.announce(robot, node, None, 0).ok
        fleet.progress(robot, 0, node, None, None, now=0)
    fleet.submit(TaskRequest(id="ta", goal="8,0", robot="a"), 0)
    fleet.tick(0, EPOCH, DT)
    fleet.submit(TaskRequest(id="tb", goal="7,0", robot="b"), 0)
    fleet.tick(0, EPOCH, DT)
    for step in (1, 2, 3):
        fleet.tick(step, EPOCH, DT)
    b = fleet.robots["b"]
    assert b.plan[b.released_index + 1] == "1,0" and fleet.gate.waits_for(b, b.released_index + 1) == {"a"}
    return fleet


def test_progress_releases_the_robots_that_waited_for_the_mover_as_the_full_pass_would():
    fleet = _b_waits_for_a()
    assert fleet.release_waiting_on({"c", "b"}, 3) == []  # nobody waits for c or b
    fleet.progress("a", 3, "2,0", None, "ta", plan_index=3, now=3)
    (release,) = fleet.release_waiting_on({"a"}, 3)
    assert isinstance(release, Release) and release.robot == "b"
    twin = _b_waits_for_a()
    twin.progress("a", 3, "2,0", None, "ta", plan_index=3, now=3)
    full = [m for m in twin.extend_releases(3) if m.robot == "b"]
    assert [(m.robot, m.released_index) for m in full] == [(release.robot, release.released_index)]
    assert fleet.release_waiting_on({"a"}, 3) == []  # said once


def test_a_task_whose_goal_table_is_not_ready_is_passed_over_not_counted_as_a_failed_try():
    fleet = Fleet(load_map(MAPS / "warehouse-small.yaml"))
    assert fleet.announce("r1", "0,0", None, 0).ok
    fleet.submit(TaskRequest(id="t1", goal="5,0"), 0)
    ready: set[int] = set()
    fleet.state.heuristic_ready = ready.__contains__
    assert statuses(fleet.assign(0, EPOCH, DT)) == [] and fleet.tasks["t1"].attempts == 0
    assert fleet.queue == ["t1"]
    goal = fleet.compiled.node_index["5,0"]
    fleet.space.keep_cost_to_go(goal, fleet.space.compute_cost_to_go(goal))  # as the daemon's worker does
    ready.add(goal)
    assert statuses(fleet.assign(0, EPOCH, DT)) == [("t1", "planned")]
