"""The goal-wait deferral: a task whose goal robots planned earlier drive through until long after
its robot could be there is not planned yet (shared/fleet/assignment.py); its robot stays free.

The scene, built by hand: a corridor (row 0, 0,0 .. 30,0) with two side cells under 25,0 and 26,0 (a dead end).
A robot drives the whole corridor and passes 25,0 about 25 steps from now; a robot standing in
the side cell is given 25,0, one step away: it could be there in 3 steps, but may park there only
after the other has passed.
"""

from __future__ import annotations

from chronofleet.shared.fleet import Fleet
from chronofleet.shared.fleet import assignment
from chronofleet.shared.fleet.records import GOAL_WAIT_DEFER_STEPS
from chronofleet.shared.audit import audit_plan
from chronofleet.shared.graph import grid_from_passable
from chronofleet.shared.protocol import DEFERRED_REASON, TaskRequest, TaskStatus

EPOCH, DT = 1000.0, 1.0
GOAL = "25,0"


def corridor_scene(deferral: bool = True, cells: tuple[int, ...] = (25, 26)) -> Fleet:
    """The corridor, the driver planned through it (step 0), the robot in the side cell idle."""
    passable = [[True] * 31, [x in cells for x in range(31)]]
    fleet = Fleet(grid_from_passable(passable, name="corridor-with-side-cell"))
    fleet.assignment.deferral = deferral
    # nobody reports progress in this scene: to the late robots' shadows (shared/fleet/lateness.py)
    # the driver would fall further behind its plan every step
    fleet.assignment.shadow_late = False
    fleet.announce("driver", "0,0", None, 0)
    fleet.announce("side", "25,1", None, 0)
    fleet.submit(TaskRequest(id="drive", goal="30,0", robot="driver"), 0)
    fleet.tick(0, EPOCH, DT)
    assert fleet.tasks["drive"].state == "planned"
    return fleet


def planned_at(messages: list, task: str) -> bool:
    return any(isinstance(m, TaskStatus) and m.task_id == task and m.state == "planned" for m in messages)


def passes_goal_at(fleet: Fleet) -> int:
    record = fleet.robots["driver"]
    return record.plan_start + max(i for i, p in enumerate(record.plan) if p == GOAL)


def test_without_the_deferral_the_wait_is_planned_into_the_path_at_once():
    fleet = corridor_scene(deferral=False)
    fleet.submit(TaskRequest(id="park", goal=GOAL), 1)
    out = fleet.tick(1, EPOCH, DT)
    assert planned_at(out, "park")
    side = fleet.robots["side"]
    assert side.plan.count("25,1") > GOAL_WAIT_DEFER_STEPS  # it stands for most of the corridor's drive
    assert fleet.tasks["park"].planned_arrival == passes_goal_at(fleet) + 2


def test_a_task_whose_goal_is_driven_through_later_waits_queued_and_its_robot_stays_free():
    fleet = corridor_scene()
    fleet.submit(TaskRequest(id="park", goal=GOAL), 1)
    fleet.tick(1, EPOCH, DT)
    assert fleet.tasks["park"].state == "accepted" and fleet.robots["side"].idle
    assert fleet.counters.tasks_deferred == 1
    assert fleet.counters.searches == 1  # only the driver's: the deferral needs no search
    # the driver's task was planned at its first try, this one not (it waits for a later round)
    assert (fleet.counters.first_tries, fleet.counters.first_tries_planned) == (2, 1)
    # meanwhile the free robot takes another task: a goal nobody drives through
    fleet.submit(TaskRequest(id="other", goal="26,1"), 2)
    out = fleet.tick(2, EPOCH, DT)
    assert planned_at(out, "other") and fleet.tasks["other"].assigned == "side"
    assert (fleet.counters.first_tries, fleet.counters.first_tries_planned) == (3, 2)


def test_a_deferred_task_is_planned_once_its_wait_is_short_and_arrives_as_early():
    transit = passes_goal_at(corridor_scene(deferral=False))
    fleet = corridor_scene()
    fleet.submit(TaskRequest(id="park", goal=GOAL), 1)
    planned_step = None
    for step in range(1, 40):
        if planned_at(fleet.tick(step, EPOCH, DT), "park"):
            planned_step = step
            break
    assert planned_step is not None
    arrival = fleet.tasks["park"].planned_arrival
    assert arrival == transit + 2  # as early as the plan made at once
    # planned only when at most GOAL_WAIT_DEFER_STEPS of waiting were left (lead 2, one move)
    assert arrival - (planned_step + fleet.lead_steps + 1) <= GOAL_WAIT_DEFER_STEPS
    assert planned_step > 1 and fleet.counters.tasks_deferred >= 1
    # tried again and again, then planned: one first try, not planned at it
    assert (fleet.counters.first_tries, fleet.counters.first_tries_planned) == (2, 1)
    assert fleet.tasks["park"].attempts == 0  # deferrals are not failed tries


def deferred_again_scene() -> tuple[Fleet, int]:
    """The corridor scene, with a second robot (in a side cell under 5,0) sent at step 5 to 29,0:
    it drives through the goal behind the first, after the side robot's task was put off once."""
    fleet = corridor_scene(cells=(5, 25, 26))
    fleet.announce("second", "5,1", None, 0)
    fleet.submit(TaskRequest(id="park", goal=GOAL), 1)
    for step in range(1, 5):
        fleet.tick(step, EPOCH, DT)
    assert fleet.tasks["park"].state == "accepted" and fleet.counters.tasks_deferred == 1
    fleet.submit(TaskRequest(id="behind", goal="29,0", robot="second"), 5)
    fleet.tick(5, EPOCH, DT)
    second = fleet.robots["second"]
    assert fleet.tasks["behind"].state == "planned"
    return fleet, second.plan_start + max(i for i, p in enumerate(second.plan) if p == GOAL)


def first_planned(fleet: Fleet, steps: range) -> int | None:
    return next((step for step in steps if planned_at(fleet.tick(step, EPOCH, DT), "park")), None)


def test_a_task_put_off_again_by_robots_planned_through_its_goal_is_planned_within_the_cap(monkeypatch):
    fleet, transit = deferred_again_scene()
    # when it is looked at again the second robot is planned through the goal: put off again
    uncapped = first_planned(fleet, range(6, 60))
    assert uncapped is not None and fleet.counters.tasks_deferred >= 2
    assert fleet.tasks["park"].planned_arrival == transit + 2
    # a cap shorter than that: the second look plans it, with its wait
    monkeypatch.setattr(assignment, "GOAL_DEFER_MAX_STEPS", 3)
    fleet, transit = deferred_again_scene()
    capped = first_planned(fleet, range(6, 60))
    assert capped is not None and capped < uncapped and fleet.counters.tasks_deferred == 1
    assert fleet.tasks["park"].planned_arrival == transit + 2


def test_the_first_deferral_says_why_in_the_tasks_status_and_the_plan_clears_it():
    fleet = corridor_scene()
    fleet.submit(TaskRequest(id="park", goal=GOAL), 1)
    statuses: list[TaskStatus] = []
    for step in range(1, 40):
        statuses += [m for m in fleet.tick(step, EPOCH, DT) if isinstance(m, TaskStatus) and m.task_id == "park"]
        if fleet.tasks["park"].state == "planned":
            break
    deferred = [s for s in statuses if s.state == "accepted"]
    assert len(deferred) == 1 and fleet.counters.tasks_deferred >= 1  # said once, however often put off
    note = deferred[0].reason
    assert note.startswith(DEFERRED_REASON) and GOAL in note
    assert f"until step {passes_goal_at(fleet)}" in note  # the driver's last step on the goal
    assert statuses[-1].state == "planned" and statuses[-1].reason == ""
    assert fleet.tasks["park"].reason == "" and fleet.task_status("park").reason == ""


def test_a_task_planned_at_once_says_nothing_of_a_deferral():
    fleet = corridor_scene(deferral=False)
    fleet.submit(TaskRequest(id="park", goal=GOAL), 1)
    statuses = [m for m in fleet.tick(1, EPOCH, DT) if isinstance(m, TaskStatus) and m.task_id == "park"]
    assert [s.state for s in statuses] == ["planned"] and statuses[0].reason == ""


def test_a_task_put_off_for_long_passes_through_its_goal_and_its_robot_parks_beyond(monkeypatch):
    """A visit (VISIT_AFTER_STEPS): the side robot drives on to its goal before the driver comes,
    the task is done there, and the robot drives on to park off the corridor."""
    monkeypatch.setattr(assignment, "VISIT_AFTER_STEPS", 0)
    fleet = corridor_scene()
    fleet.submit(TaskRequest(id="park", goal=GOAL), 1)
    assert planned_at(fleet.tick(1, EPOCH, DT), "park") and fleet.counters.visits_planned == 1
    side = fleet.robots["side"]
    assert side.visiting == GOAL and GOAL in side.plan and side.plan[-1] != GOAL
    assert fleet.tasks["park"].planned_arrival < passes_goal_at(fleet)  # before the driver, not after it
    done_at = None
    for step in range(2, 30):
        out = fleet.tick(step, EPOCH, DT)
        if side.task == "park":
            i = min(side.released_index, step - side.plan_start, len(side.plan) - 1)
            out += fleet.progress("side", step, side.plan[i].split("->")[0], None, "park", plan_index=i, now=step)
        if done_at is None and any(isinstance(m, TaskStatus) and m.state == "done" for m in out):
            done_at = step
            assert side.node == GOAL and not side.idle  # done on the goal, still driving on to park
    assert done_at == fleet.tasks["park"].planned_arrival
    assert side.idle and side.node != GOAL and fleet.counters.tasks_done == 1
    assert fleet.table.parked_node_of("side") == fleet.compiled.node_index[side.node]


def test_within_the_detour_limit_robots_in_the_way_make_way_and_without_it_the_robot_goes_round():
    """Two idle robots stand in a corridor between a robot and its goal: the only free way is round
    the block (12 moves for a trip of 8).  With the limit (shared/fleet/records.py DETOUR_FACTOR)
    that path is not taken: the two are moved aside, off the corridor, and the robot drives
    straight; without it the robot goes round."""
    passable = [[True] * 9, [True, False, False, False, False, False, False, False, True], [True] * 9]
    for factor in (1.1, 0.0):
        fleet = Fleet(grid_from_passable(passable, name="block"), detour_factor=factor)
        fleet.assignment.shadow_late = False
        for robot, node in (("a", "3,0"), ("b", "5,0"), ("worker", "0,0")):
            fleet.announce(robot, node, None, 0)
        fleet.submit(TaskRequest(id="go", goal="8,0", robot="worker"), 1)
        out = fleet.tick(1, EPOCH, DT)
        assert planned_at(out, "go")
        worker = fleet.robots["worker"].plan
        if factor:
            assert fleet.counters.detours_refused == 1 and fleet.counters.aside_moves == 2
            assert all(p.endswith(",0") for p in worker)  # straight along the corridor
            assert all(fleet.robots[r].plan[-1].endswith(",2") or fleet.robots[r].plan[-1] == "8,1" for r in "ab")
        else:
            assert fleet.counters.detours_refused == 0 and fleet.counters.aside_moves == 0
            assert "4,2" in worker  # round the block
        assert audit_plan(fleet.graph, fleet.timeline_document("block", 0)).ok
