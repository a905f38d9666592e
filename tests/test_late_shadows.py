"""Late robots' shadows (shared/fleet/lateness.py): while the fleet plans, a robot behind its plan
also holds its remaining nodes for as long as it is late, so a new plan does not slot in between
where the late robot's plan says it is and where it really is (the release gate would hold the
new robot there until the late one has passed, and it would start out late too).

The scene, built by hand: a corridor (row 0, 0,0 .. 20,0); a side cell under 10,0 and one under
19,0, which a longer way round also joins (rows 1 and 2 under them, row 3 from 10,3 to 19,3).  A
driver is planned along the whole corridor at step 0 and reports standing at its start for 20
steps (19 late).  Then a robot in the side cell under 10,0 gets the side cell under 19,0: on the
corridor it would enter 10,0 long after the driver's plan passed there and long before the
driver does.
"""

from __future__ import annotations

from chronofleet.shared.fleet import Fleet
from chronofleet.shared.graph import grid_from_passable
from chronofleet.shared.protocol import TaskRequest
from chronofleet.shared.reservation_index import ReservationIndex

EPOCH, DT = 1000.0, 1.0
LATE_UNTIL = 20


def late_driver_scene(shadow_late: bool) -> Fleet:
    passable = [[True] * 21] + [[x in (10, 19) for x in range(21)] for _ in range(2)] \
        + [[10 <= x <= 19 for x in range(21)]]
    fleet = Fleet(grid_from_passable(passable, name="corridor-and-way-round"))  # no re-timing: it stays late
    fleet.assignment.shadow_late = shadow_late
    fleet.announce("driver", "0,0", None, 0)
    fleet.announce("side", "10,1", None, 0)
    fleet.submit(TaskRequest(id="drive", goal="20,0", robot="driver"), 0)
    for step in range(LATE_UNTIL):
        fleet.tick(step, EPOCH, DT)
        driver = fleet.robots["driver"]
        fleet.progress("driver", step, "0,0", None, "drive", plan_index=0,
                       released_index=driver.released_index, now=step)
    assert fleet.tasks["drive"].state in ("planned", "active") and fleet.robots["driver"].progress_index == 0
    fleet.submit(TaskRequest(id="cross", goal="19,1", robot="side"), LATE_UNTIL)
    fleet.tick(LATE_UNTIL, EPOCH, DT)
    assert fleet.tasks["cross"].state == "planned"
    return fleet


def test_without_shadows_the_new_plan_slots_in_behind_the_late_robots_plan():
    fleet = late_driver_scene(shadow_late=False)
    side = fleet.robots["side"]
    assert "15,0" in side.plan  # the corridor: it will wait at the gate until the driver has passed
    entry = side.plan_start + side.plan.index("10,0")
    assert entry < LATE_UNTIL + 10  # while the driver, 19 steps late, is still on its way there


def test_a_late_robots_shadow_steers_a_new_plan_off_where_it_still_has_to_drive():
    fleet = late_driver_scene(shadow_late=True)
    side = fleet.robots["side"]
    assert "15,3" in side.plan and not any(p.endswith(",0") for p in side.plan)  # the way round


def test_the_shadows_never_reach_the_table_and_go_from_the_searches_view_with_the_step():
    fleet = late_driver_scene(shadow_late=True)
    table = fleet.table
    node = table.graph.node_index["5,0"]
    assert list(table.node_steps[node].values()) == ["driver"]  # the table: its plan's step there, no more
    index = table.index()
    exact = ReservationIndex.from_table(table)
    held = set(index.nodes.steps[index.nodes.offset[node]:index.nodes.offset[node] + index.nodes.count[node]])
    assert held - set(table.node_steps[node]), "the driver's shadow is in the search's view"
    fleet.late_shadows.clear(fleet.state)
    for pool, truth in ((index.nodes, exact.nodes), (index.lanes, exact.lanes)):
        for key in range(len(pool.count)):
            mine = pool.steps[pool.offset[key]:pool.offset[key] + pool.count[key]]
            theirs = truth.steps[truth.offset[key]:truth.offset[key] + truth.count[key]]
            assert list(mine) == list(theirs)


def test_making_the_shadows_counts_against_the_planning_budget(monkeypatch):
    """With thousands of robots the shadows take tens of milliseconds a step; a step's planning
    must still end within its budget.  Here making them takes longer than the whole budget, so
    the call runs only the try that always runs; with no time taken by them, both tasks fit."""
    import time

    from chronofleet.shared.fleet.lateness import LateShadows

    def planned_in_one_call(shadow_seconds: float) -> int:
        fleet = Fleet(grid_from_passable([[True] * 12 for _ in range(3)], name="open"))
        for robot, node in (("a", "0,0"), ("b", "0,2")):
            fleet.announce(robot, node, None, 0)
            fleet.progress(robot, 0, node, None, None, now=0)
        fleet.submit(TaskRequest(id="ta", goal="11,0"), 0)
        fleet.submit(TaskRequest(id="tb", goal="11,2"), 0)
        real_update = LateShadows.update

        def slow_update(self, state, step):
            time.sleep(shadow_seconds)
            real_update(self, state, step)

        monkeypatch.setattr(LateShadows, "update", slow_update)
        fleet.assign(1, EPOCH, DT, budget_s=0.5)
        monkeypatch.setattr(LateShadows, "update", real_update)
        return sum(fleet.tasks[t].state == "planned" for t in ("ta", "tb"))

    assert planned_in_one_call(0.0) == 2
    assert planned_in_one_call(0.6) == 1
