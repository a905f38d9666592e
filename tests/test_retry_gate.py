"""The retry gate: a task whose search failed is searched again only when something that could
change the answer has changed (shared/fleet/assignment.py), and then at once.

The scenes are built by hand on a small grid: a corridor (row 0) whose only way in is from the
open row 2 through the gap at x = 0, so a robot parked in the corridor walls off everything
behind it.  A robot whose token is gone cannot be moved aside, so what it walls off stays walled
off until it is taken off its node (it announces somewhere else).
"""

from __future__ import annotations

from chronofleet.shared.fleet import Fleet
from chronofleet.shared.fleet.records import RETRY_FALLBACK_STEPS
from chronofleet.shared.graph import grid_from_passable
from chronofleet.shared.protocol import RobotPlan, TaskRequest, TaskStatus

EPOCH, DT = 1000.0, 1.0


def corridor_fleet() -> Fleet:
    """Row 0: a dead-end corridor 0,0 .. 7,0; row 1: wall but for 0,1; row 2: open."""
    passable = [[True] * 8, [True] + [False] * 7, [True] * 8]
    return Fleet(grid_from_passable(passable, name="corridor"))


def failed_tries(fleet: Fleet) -> int:
    """Tries that planned and failed: searches that found no path, and walls seen without one."""
    return fleet.counters.searches_failed + fleet.counters.searches_skipped


def planned(messages: list, task: str) -> bool:
    return any(isinstance(m, TaskStatus) and m.task_id == task and m.state == "planned" for m in messages)


def wall_in_the_corridor(fleet: Fleet) -> None:
    """A lost robot on 4,0: the corridor beyond it (5,0 .. 7,0) is walled off for everyone."""
    fleet.announce("lost", "4,0", None, 0)
    fleet.set_alive("lost", False, 0)


def test_a_walled_off_task_is_not_searched_again_until_the_wall_is_let_go():
    fleet = corridor_fleet()
    wall_in_the_corridor(fleet)
    fleet.announce("worker", "0,2", None, 0)
    fleet.announce("other", "7,2", None, 0)
    fleet.submit(TaskRequest(id="t", goal="7,0", robot="worker"), 0)
    fleet.tick(0, EPOCH, DT)
    assert failed_tries(fleet) == 1 and fleet.tasks["t"].state == "accepted"
    # elsewhere, another robot drives off and parks: nothing the failed search ran into
    fleet.submit(TaskRequest(id="elsewhere", goal="3,2", robot="other"), 1)
    out = []
    for step in range(1, 10):
        out += fleet.tick(step, EPOCH, DT)
    assert planned(out, "elsewhere")
    assert failed_tries(fleet) == 1, "searched again although nothing it ran into changed"
    assert fleet.counters.retries_skipped == 9
    assert fleet.tasks["t"].attempts == 10  # each step's try counts, answered or searched
    # the wall goes: the lost robot is back, somewhere else
    fleet.set_alive("lost", True, 10)
    assert fleet.announce("lost", "6,2", None, 10).ok
    out = fleet.tick(10, EPOCH, DT)
    assert planned(out, "t") and failed_tries(fleet) == 1
    assert fleet.counters.retries_skipped == 9


def test_a_task_that_failed_is_tried_again_in_the_same_step_once_its_wall_is_let_go():
    """The daemon plans in many rounds a step (``retry_within_step``): a task whose first try
    failed is tried again in a later round of the same step if its wall was let go meanwhile,
    instead of waiting for the next step (a whole second at 1 s steps); once, not again and again.
    The pure model (one round a step) waits for the next step."""
    for within in (True, False):
        fleet = corridor_fleet()
        fleet.assignment.retry_within_step = within
        wall_in_the_corridor(fleet)
        fleet.announce("worker", "0,2", None, 0)
        fleet.submit(TaskRequest(id="t", goal="7,0", robot="worker"), 0)
        assert not planned(fleet.assign(0, EPOCH, DT), "t") and fleet.tasks["t"].attempts == 1
        assert not planned(fleet.assign(0, EPOCH, DT), "t")  # nothing changed: not searched again
        assert failed_tries(fleet) == 1
        fleet.set_alive("lost", True, 0)
        assert fleet.announce("lost", "6,2", None, 0).ok  # the wall goes, still in step 0
        assert planned(fleet.assign(0, EPOCH, DT), "t") is within
        if not within:
            assert planned(fleet.tick(1, EPOCH, DT), "t")


def test_a_task_tried_again_in_its_step_waits_for_the_next_after_a_second_failure():
    fleet = corridor_fleet()
    fleet.assignment.retry_within_step = True
    wall_in_the_corridor(fleet)
    fleet.announce("worker", "0,2", None, 0)
    fleet.announce("parked", "2,0", None, 0)  # a second wall, nearer, that stays
    fleet.set_alive("parked", False, 0)
    fleet.submit(TaskRequest(id="t", goal="7,0", robot="worker"), 0)
    fleet.assign(0, EPOCH, DT)
    fleet.set_alive("parked", True, 0)
    assert fleet.announce("parked", "5,2", None, 0).ok  # the nearer wall goes: worth a second try
    assert not planned(fleet.assign(0, EPOCH, DT), "t") and fleet.tasks["t"].attempts == 2  # the far one
    fleet.set_alive("lost", True, 0)
    assert fleet.announce("lost", "6,2", None, 0).ok  # that goes too, in the same step
    assert not planned(fleet.assign(0, EPOCH, DT), "t")  # two failures this step: the next step
    assert fleet.tasks["t"].attempts == 2 and failed_tries(fleet) == 2
    assert planned(fleet.tick(1, EPOCH, DT), "t")


def test_a_goal_held_by_a_lost_robot_is_tried_again_when_it_is_freed():
    fleet = corridor_fleet()
    fleet.announce("lost", "5,2", None, 0)
    fleet.set_alive("lost", False, 0)
    fleet.announce("worker", "0,2", None, 0)
    fleet.submit(TaskRequest(id="t", goal="5,2"), 0)
    for step in range(6):
        fleet.tick(step, EPOCH, DT)
    assert fleet.counters.retries_skipped == 5  # tried at step 0 only
    fleet.set_alive("lost", True, 6)
    assert fleet.announce("lost", "2,0", None, 6).ok  # it was somewhere else all along
    assert planned(fleet.tick(6, EPOCH, DT), "t")


def test_a_failed_task_is_tried_at_once_with_a_robot_that_became_idle_elsewhere():
    """The robot that failed is walled in; a robot that finishes a task elsewhere is a new question."""
    fleet = corridor_fleet()
    wall_in_the_corridor(fleet)
    fleet.announce("boxed", "6,0", None, 0)  # behind the wall
    fleet.announce("busy", "7,2", None, 0)
    fleet.submit(TaskRequest(id="errand", goal="3,2", robot="busy"), 0)
    fleet.submit(TaskRequest(id="t", goal="1,2"), 0)
    out = fleet.tick(0, EPOCH, DT)
    plan = next(m for m in out if isinstance(m, RobotPlan) and m.robot == "busy")
    assert fleet.tasks["t"].tried == ["boxed"] and failed_tries(fleet) == 1
    for i, position in enumerate(plan.path[1:], start=1):
        step = plan.start_step + i
        out = fleet.tick(step, EPOCH, DT)
        if planned(out, "t"):
            break
        fleet.progress("busy", step, position.split("->")[0], None, plan.order_id, plan_index=i)
    else:
        out = fleet.tick(plan.start_step + len(plan.path), EPOCH, DT)
    assert planned(out, "t") and fleet.tasks["t"].assigned == "busy"
    assert failed_tries(fleet) == 1  # "boxed" was not searched again meanwhile
    assert fleet.counters.retries_skipped > 0


def test_a_gated_task_is_tried_anyway_after_the_fallback():
    """Nothing changes at all: it is still planned now and then (a search's answer can also change
    with time); every step's try counts towards the task's attempts."""
    fleet = corridor_fleet()
    wall_in_the_corridor(fleet)
    fleet.announce("worker", "0,2", None, 0)
    fleet.submit(TaskRequest(id="t", goal="7,0", robot="worker"), 0)
    steps = 2 * RETRY_FALLBACK_STEPS + 1
    for step in range(steps):
        fleet.tick(step, EPOCH, DT)
    assert failed_tries(fleet) == 3  # steps 0, F and 2F
    assert fleet.counters.retries_skipped == steps - 3
    assert fleet.tasks["t"].attempts == steps
    assert fleet.counters.searches_skipped == 2  # the later tries see the wall without a search


def test_a_new_task_is_tried_before_a_failed_one_whose_gate_opened():
    """With planning in slices (the daemon's 5 ms), a round may get to one task only: a task never
    tried goes first, not the retry of a task that failed (which mostly fails again, at the
    search's full cost), so new tasks do not wait behind every retry the gates let through."""
    fleet = corridor_fleet()
    wall_in_the_corridor(fleet)
    fleet.announce("worker", "0,2", None, 0)
    fleet.announce("other", "7,2", None, 0)
    fleet.submit(TaskRequest(id="t", goal="7,0", robot="worker"), 0)
    for step in range(RETRY_FALLBACK_STEPS):
        fleet.tick(step, EPOCH, DT)
    attempts = fleet.tasks["t"].attempts
    step = RETRY_FALLBACK_STEPS  # t's gate opens now: it may be tried again
    fleet.submit(TaskRequest(id="new", goal="4,2", robot="other"), step)
    out = fleet.assign(step, EPOCH, DT, budget_s=0.0)  # one try, then the slice is over
    assert planned(out, "new")
    assert fleet.tasks["t"].attempts == attempts  # not tried in this slice
    assert fleet.more_to_assign
    fleet.assign(step, EPOCH, DT, budget_s=0.0)  # the next slice tries it
    assert fleet.tasks["t"].attempts == attempts + 1


# -- the batched assignment ------------------------------------------------------------------

def assigned_robots(method: str) -> dict[str, str]:
    """Three rows of cells 0..9 (room to pass), robots on 3,0 and 9,0; tasks to 5,0 (first) and 1,0."""
    fleet = Fleet(grid_from_passable([[True] * 10] * 3, name="rows"))
    fleet.assignment.method = method
    fleet.announce("near", "3,0", None, 0)
    fleet.announce("far", "9,0", None, 0)
    fleet.submit(TaskRequest(id="first", goal="5,0"), 0)
    fleet.submit(TaskRequest(id="second", goal="1,0"), 0)
    fleet.tick(0, EPOCH, DT)
    return {t: fleet.tasks[t].assigned or "" for t in ("first", "second")}


def test_idle_robots_are_matched_to_tasks_for_the_least_driving_in_all():
    """Taking the tasks one by one, the first takes the robot nearest to it (2 steps) and leaves
    the second the far one (8 steps); matched together, 4 + 2 steps."""
    assert assigned_robots("in-order") == {"first": "near", "second": "far"}
    assert assigned_robots("min-cost") == {"first": "far", "second": "near"}


def test_a_gated_task_still_fails_after_its_attempts_with_the_last_searchs_reason():
    fleet = Fleet(grid_from_passable([[True] * 8, [True] + [False] * 7, [True] * 8], name="corridor"),
                  max_plan_attempts=20)
    wall_in_the_corridor(fleet)
    fleet.announce("worker", "0,2", None, 0)
    fleet.submit(TaskRequest(id="t", goal="7,0", robot="worker"), 0)
    out = []
    for step in range(20):
        out += fleet.tick(step, EPOCH, DT)
    (status,) = [m for m in out if isinstance(m, TaskStatus) and m.task_id == "t"]
    assert status.state == "failed" and fleet.queue == []
    assert status.reason.startswith("no conflict-free path for robot worker to 7,0 after 20 attempts (last search: ")
    assert failed_tries(fleet) == 2  # planned at steps 0 and 16; the others were known to fail
