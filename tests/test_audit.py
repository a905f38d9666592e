"""Tests for shared/audit.py: the independent plan audit.

Hand-written plans on a small map with a long lane (distance 2.5, tau 3) and a one-way lane
check each kind of finding; hypothesis walks random robots over random small grids and compares
the audit with a brute-force, pairwise re-derivation of the conflicts.
"""

from __future__ import annotations

import ast
import random
import sys
from pathlib import Path

import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st


from chronofleet.shared.audit import (  # noqa: E402
    CONFLICT_KINDS,
    MOVEMENT_KINDS,
    AuditReport,
    Finding,
    audit_plan,
    format_report,
)
from chronofleet.shared.graph import Graph, grid_from_passable  # noqa: E402

HYPOTHESIS = settings(deadline=None, max_examples=100)


# -- fixtures -------------------------------------------------------------------------------
@pytest.fixture
def graph() -> Graph:
    """A -1- B =2.5= C -1-> D, with E hanging off B, F off C and an isolated G.

    B-C takes tau = 3 steps (two "B->C" entries between the nodes); C->D is one-way.
    """
    g = Graph(name="audit-test")
    for i, name in enumerate("ABCDEFG"):
        g.add_node(name, i, 0)
    g.add_edge("A", "B", 1.0)
    g.add_edge("B", "C", 2.5)
    g.add_edge("C", "D", 1.0, two_way=False)
    g.add_edge("B", "E", 1.0)
    g.add_edge("C", "F", 1.0)
    return g


def robot(rid: str, path: list[str], start: str | None = None, goal: str | None = None) -> dict:
    return {"id": rid, "start": path[0] if start is None else start,
            "goal": path[-1] if goal is None else goal, "path": path, "cost": 0.0}


def unplanned(rid: str, start: str, goal: str = "A") -> dict:
    return {"id": rid, "start": start, "goal": goal, "reason": "no path"}


def plan(*robots: dict, unplanned_robots: tuple[dict, ...] = ()) -> dict:
    return {"format": "chronofleet-plan", "version": 1, "map": "audit-test", "planner": "hand",
            "start_step": 0, "cost_model": {}, "stats": {},
            "robots": list(robots), "unplanned": list(unplanned_robots)}


def kinds(report: AuditReport) -> set[str]:
    return {f.kind for f in report.findings}


def only(report: AuditReport, kind: str) -> Finding:
    """The single finding of the report, which must be of ``kind``."""
    assert [f.kind for f in report.findings] == [kind], format_report(report)
    return report.findings[0]


# -- valid plans ----------------------------------------------------------------------------
def test_valid_plan_with_long_edge_waits_and_parking(graph):
    doc = plan(
        robot("1", ["A", "B", "B->C", "B->C", "C", "D"]),   # unit lane, long lane, one-way lane
        robot("2", ["E", "E", "E"]),                        # waits, then parks on E (1 passes B)
        robot("3", ["F", "F", "C", "F"]),                   # visits C while 1 is still on B->C
        unplanned_robots=(unplanned("u", "G"),),
    )
    report = audit_plan(graph, doc)
    assert report.ok, format_report(report)
    assert (report.robots, report.unplanned, report.horizon) == (3, 1, 6)
    assert report.steps_checked == 6
    assert format_report(report).splitlines()[0].startswith("audit: OK")


def test_reverse_of_two_way_long_lane_is_fine(graph):
    doc = plan(robot("1", ["C", "C->B", "C->B", "B", "A"]))
    assert audit_plan(graph, doc).ok


def test_integer_ids_are_accepted(graph):
    doc = plan({"id": 7, "start": "A", "goal": "B", "path": ["A", "B"]})
    assert audit_plan(graph, doc).ok


# -- conflicts ------------------------------------------------------------------------------
def test_vertex_conflict(graph):
    report = audit_plan(graph, plan(robot("3", ["A", "B"]), robot("7", ["E", "B"])))
    f = only(report, "vertex")
    assert (f.robots, f.step, f.where) == (("3", "7"), 1, "B")
    assert f.message == "vertex conflict: robots 3 and 7 both at node 'B' at step 1"


def test_vertex_conflict_with_parked_robot(graph):
    doc = plan(
        robot("parker", ["E", "E", "E", "B"]),                                 # parks on B at step 3
        robot("passer", ["A"] * 7 + ["B", "B->C", "B->C", "C"]),               # on B at step 7
    )
    f = only(audit_plan(graph, doc), "vertex")
    assert (f.robots, f.step, f.until, f.where) == (("parker", "passer"), 7, None, "B")


def test_parked_robot_against_late_arrival_at_the_horizon(graph):
    doc = plan(robot("early", ["E", "B"]), robot("late", ["A", "A", "A", "A", "B"]))
    f = only(audit_plan(graph, doc), "vertex")
    assert (f.step, f.where) == (4, "B")


def test_two_robots_parked_together_is_one_finding(graph):
    doc = plan(robot("1", ["E", "B"]), robot("2", ["A", "B"]), robot("3", ["F"] * 9))
    f = only(audit_plan(graph, doc), "vertex")
    assert (f.step, f.until) == (1, 8)
    assert "from step 1 to the end of the plan (step 8)" in f.message


def test_vertex_conflict_with_unplanned_start(graph):
    doc = plan(robot("1", ["A", "B", "B->C", "B->C", "C"]), unplanned_robots=(unplanned("u", "B"),))
    f = only(audit_plan(graph, doc), "vertex")
    assert (f.robots, f.step, f.where) == (("1", "u"), 1, "B")


def test_edge_conflict_following_on_long_lane(graph):
    doc = plan(
        robot("lead", ["B", "B->C", "B->C", "C", "D"]),     # on B->C at steps 0..2
        robot("follow", ["A", "B", "B->C", "B->C", "C"]),   # on B->C at steps 1..3
    )
    f = only(audit_plan(graph, doc), "edge")
    assert (f.robots, f.step, f.until, f.where) == (("lead", "follow"), 1, 2, "B->C")


def test_swap_on_unit_lane(graph):
    f = only(audit_plan(graph, plan(robot("1", ["A", "B"]), robot("2", ["B", "A"]))), "swap")
    assert (f.robots, f.step, f.where) == (("1", "2"), 0, "A->B")
    assert "'B->A'" in f.message


def test_swap_on_long_lane(graph):
    doc = plan(
        robot("1", ["B", "B->C", "B->C", "C"]),             # on B->C at steps 0..2
        robot("2", ["C", "C", "C->B", "C->B", "B"]),        # on C->B at steps 1..3
    )
    f = only(audit_plan(graph, doc), "swap")
    assert (f.robots, f.step, f.until, f.where) == (("1", "2"), 1, 2, "B->C")


# -- movement -------------------------------------------------------------------------------
@pytest.mark.parametrize("path", [["A", "C"], ["A", "A->C", "C"]])
def test_not_an_edge(graph, path):
    f = only(audit_plan(graph, plan(robot("1", path))), "not-an-edge")
    assert (f.robots, f.where) == (("1",), "A->C")


@pytest.mark.parametrize("path, departure, lane", [
    (["B", "C"], 0, "B->C"),                            # long lane in one step
    (["A", "B", "B->C", "C"], 1, "B->C"),               # one intermediate step too few
    (["B", "B->C", "B->C", "B->C", "C"], 0, "B->C"),    # one too many
    (["A", "A->B", "B"], 0, "A->B"),                    # a unit lane has no intermediate entry
])
def test_wrong_duration(graph, path, departure, lane):
    f = only(audit_plan(graph, plan(robot("1", path))), "wrong-duration")
    assert (f.step, f.where) == (departure, lane)


def test_one_way_lane_backwards(graph):
    f = only(audit_plan(graph, plan(robot("1", ["D", "C"]))), "not-an-edge")
    assert (f.step, f.where) == (0, "D->C")


def test_unknown_node(graph):
    report = audit_plan(graph, plan(robot("1", ["A", "Z", "Z"])))
    f = only(report, "unknown-node")
    assert (f.step, f.where) == (1, "Z")      # reported once, at its first step


def test_unknown_node_in_edge_entry(graph):
    report = audit_plan(graph, plan(robot("1", ["A", "A->Z", "Z"])))
    found = [(f.kind, f.where) for f in report.findings]
    assert found == [("unknown-node", "A->Z"), ("unknown-node", "Z")]


def test_unplanned_robot_on_unknown_node(graph):
    f = only(audit_plan(graph, plan(unplanned_robots=(unplanned("u", "nowhere"),))), "unknown-node")
    assert f.robots == ("u",)


def test_wrong_start_and_goal(graph):
    assert only(audit_plan(graph, plan(robot("1", ["A", "B"], start="E"))), "wrong-start").where == "A"
    f = only(audit_plan(graph, plan(robot("1", ["A", "B"], goal="E"))), "wrong-goal")
    assert (f.step, f.where) == (1, "B")


@pytest.mark.parametrize("path", [
    ["B->C", "B->C", "C"],            # starts mid-lane
    ["B", "B->C", "B->C"],            # ends mid-lane
    ["A", "B->C", "B->C", "C"],       # lane entry after the wrong node
])
def test_misplaced_edge_entry(graph, path):
    report = audit_plan(graph, plan(robot("1", path, start=path[0], goal=path[-1])))
    assert "misplaced-edge-entry" in kinds(report)
    assert kinds(report) <= {"misplaced-edge-entry"}


def executed(*robots: dict) -> dict:
    """Recorded trajectories: what robots did, not a plan (the audit relaxes two rules)."""
    return {**plan(*robots), "planner": "executed"}


def test_a_recorded_robot_may_be_slower_on_a_lane_but_not_faster(graph):
    held_up = robot("1", ["A", "B", "B->C", "B->C", "B->C", "B->C", "C"])  # 5 steps on a tau=3 lane
    assert audit_plan(graph, executed(held_up)).ok
    assert only(audit_plan(graph, plan(held_up)), "wrong-duration")  # in a plan it is wrong
    too_fast = robot("1", ["A", "B", "B->C", "C"])
    assert only(audit_plan(graph, executed(too_fast)), "wrong-duration").where == "B->C"


@pytest.mark.parametrize("path", [["B->C", "B->C", "C"], ["B", "B->C", "B->C"]])
def test_a_recording_may_begin_or_end_on_a_lane(graph, path):
    assert audit_plan(graph, executed(robot("1", path))).ok
    jump = robot("1", ["A", "B->C", "B->C", "C"])  # still wrong: onto a lane from the wrong node
    assert "misplaced-edge-entry" in kinds(audit_plan(graph, executed(jump)))


def test_a_robot_held_up_on_a_lane_still_holds_it(graph):
    doc = executed(
        robot("slow", ["B", "B->C", "B->C", "B->C", "B->C", "C", "D"]),  # on B->C at steps 0..4
        robot("next", ["A", "A", "A", "B", "B->C", "B->C", "C"]),   # onto it at step 3
    )
    f = only(audit_plan(graph, doc), "edge")
    assert (f.robots, f.step, f.until, f.where) == (("slow", "next"), 3, 4, "B->C")


def test_empty_path(graph):
    doc = plan({"id": "1", "start": "A", "goal": "B", "path": []})
    f = only(audit_plan(graph, doc), "empty-path")
    assert f.robots == ("1",)


# -- document -------------------------------------------------------------------------------
def test_duplicate_id(graph):
    doc = plan(robot("1", ["A"]), robot("1", ["E"]), unplanned_robots=(unplanned("1", "G"),))
    f = only(audit_plan(graph, doc), "duplicate-id")
    assert f.robots == ("1", "1", "1")


def test_duplicate_ids_do_not_hide_conflicts(graph):
    report = audit_plan(graph, plan(robot("1", ["A", "B"]), robot("1", ["E", "B"])))
    assert kinds(report) == {"duplicate-id", "vertex"}


@pytest.mark.parametrize("doc", [None, [], "plan", 42])
def test_not_a_dict(graph, doc):
    report = audit_plan(graph, doc)
    f = only(report, "malformed")
    assert "must be an object" in f.message
    assert report.robots == 0 and not report.ok
    format_report(report)


@pytest.mark.parametrize("entry, problem", [
    ({"id": "1", "start": "A", "goal": "B"}, "missing path"),
    ({"id": "1", "start": "A", "goal": "B", "path": "A B"}, "path must be a list"),
    ({"id": "1", "start": "A", "goal": "B", "path": ["A", 3]}, "path[1] must be a string"),
    ({"start": "A", "goal": "B", "path": ["A"]}, "missing id"),
    ({"id": "1", "goal": "B", "path": ["A"]}, "missing start"),
    ({"id": "1", "start": "A", "goal": "B", "path": ["A"], "cost": "cheap"}, "cost must be a number"),
    ("robot 1", "expected an object"),
])
def test_malformed_robot_entry(graph, entry, problem):
    report = audit_plan(graph, plan(entry, robot("2", ["E"])))
    f = only(report, "malformed")
    assert problem in f.message and "robots[0]" in f.message
    assert report.robots == 1                  # the good robot is still audited


@pytest.mark.parametrize("change, problem", [
    ({"format": "something-else"}, "format is"),
    ({"version": 2}, "version is"),
    ({"robots": {"1": {}}}, "'robots' must be a list"),
    ({"unplanned": "none"}, "'unplanned' must be a list"),
    ({"start_step": -1}, "start_step"),
])
def test_malformed_document(graph, change, problem):
    f = only(audit_plan(graph, plan(robot("1", ["A"])) | change), "malformed")
    assert problem in f.message


def test_missing_robots_list(graph):
    doc = plan()
    del doc["robots"]
    assert "missing 'robots'" in only(audit_plan(graph, doc), "malformed").message


def test_malformed_unplanned_entry(graph):
    doc = plan(unplanned_robots=({"id": "u", "start": "A", "goal": "B"},))
    assert "missing reason" in only(audit_plan(graph, doc), "malformed").message


def test_audit_shares_no_code_with_the_planners():
    """The audit may only lean on the map model: anything else would let a bug check itself."""
    source = (Path(__file__).resolve().parents[1] / "shared" / "audit.py").read_text()
    imported = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            imported.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            imported.add(node.module or "")
    assert {m for m in imported if m.startswith("chronofleet.")} == {"chronofleet.shared.graph"}


# -- the report -----------------------------------------------------------------------------
def test_format_report_groups_and_caps(graph):
    crowd = tuple(unplanned(f"u{i}", "G") for i in range(12))     # 66 pairs on node G
    doc = plan(robot("1", ["A", "C"]), unplanned_robots=crowd)
    report = audit_plan(graph, doc)
    assert report.count("vertex") == 66 and report.count("not-an-edge") == 1
    text = format_report(report)
    lines = text.splitlines()
    assert lines[0].startswith("audit: 67 finding(s) -- 1 planned robot(s), 12 unplanned")
    assert "not-an-edge (1):" in lines and "vertex (66):" in lines
    assert lines.index("not-an-edge (1):") < lines.index("vertex (66):")
    assert "  ... and 16 more" in lines
    assert sum(1 for line in lines if line.startswith("  vertex conflict")) == 50


def shuttles(robots: int, shuttles_each: int) -> tuple[Graph, dict]:
    """``robots`` robots, each on its own lane of tau 3, driving there and back ``shuttles_each``
    times (6 steps a shuttle): a conflict-free plan of ``robots`` x ``6 * shuttles_each + 2`` steps."""
    g = Graph(name="lanes")
    paths = []
    for i in range(robots):
        a, b = f"a{i}", f"b{i}"
        g.add_node(a, i, 0)
        g.add_node(b, i, 3)
        g.add_edge(a, b, 2.5)
        there_and_back = [a, f"{a}->{b}", f"{a}->{b}", b, f"{b}->{a}", f"{b}->{a}"]
        paths.append(robot(str(i), there_and_back * shuttles_each + [a, a]))
    return g, plan(*paths)


def audit_lines_executed(g: Graph, doc: dict) -> tuple[AuditReport, int]:
    """The audit's report, and how many lines of shared/audit.py it executed (a count of work
    done, the same on every run, unlike a time)."""
    audit_file = sys.modules[audit_plan.__module__].__file__
    executed = 0

    def trace(frame, event, arg):
        nonlocal executed
        if frame.f_code.co_filename != audit_file:
            return None  # no line events from other modules' frames
        if event == "line":
            executed += 1
        return trace

    previous = sys.gettrace()
    sys.settrace(trace)
    try:
        report = audit_plan(g, doc)
    finally:
        sys.settrace(previous)
    return report, executed


def test_audit_work_grows_linearly_with_robots_and_steps():
    """The audit keys occupancies by (step, place) instead of comparing robots pairwise, so its
    work is linear in robots x steps: a fixed part plus a part per robot-step, so doubling either
    at most doubles the lines it executes (a pairwise check would quadruple them when the robots
    double).  Each plan is conflict-free.  Lines executed are counted, not timed: the same on every
    run, on any machine."""
    base_robots, base_shuttles = 40, 8
    counts = {}
    for robots, shuttles_each in ((base_robots, base_shuttles), (2 * base_robots, base_shuttles),
                                  (base_robots, 2 * base_shuttles)):
        g, doc = shuttles(robots, shuttles_each)
        report, counts[robots, shuttles_each] = audit_lines_executed(g, doc)
        assert report.ok, format_report(report)[:2000]
        assert report.horizon == 6 * shuttles_each + 2
    base = counts[base_robots, base_shuttles]
    assert base > 0
    for doubled in ((2 * base_robots, base_shuttles), (base_robots, 2 * base_shuttles)):
        assert 1.5 * base < counts[doubled] <= 2.0 * base, (doubled, counts)


# -- properties -----------------------------------------------------------------------------
@st.composite
def small_maps(draw, one_way: bool = True) -> Graph:
    """A random grid of 2..5 x 2..5 cells with lanes of tau 1, 2 or 3, some one-way."""
    width, height = draw(st.integers(2, 5)), draw(st.integers(2, 5))
    passable = draw(st.lists(st.lists(st.booleans(), min_size=width, max_size=width),
                             min_size=height, max_size=height))
    passable[0][0] = True
    grid = grid_from_passable(passable)
    rng = draw(st.randoms(use_true_random=False))
    g = Graph(name="random")
    for node in grid.nodes.values():
        g.add_node(node.id, node.x, node.y)
    for edge in grid.edges():
        if edge.source < edge.target:
            g.add_edge(edge.source, edge.target, rng.choice([1.0, 1.5, 2.5]),
                       two_way=not (one_way and rng.random() < 0.3))
    return g


Walk = tuple[list[str], list[tuple[int, str, int]]]


def random_walk(g: Graph, rng: random.Random, start: str, length: int) -> Walk:
    """A valid path of exactly ``length`` entries from ``start`` with random waits and moves.

    Also returns the moves as (departure step, lane, tau), the audit-independent record of
    which lanes the robot occupies when.
    """
    path, moves = [start], []
    while len(path) < length:
        here = path[-1]
        room = length - len(path)
        options = [e for e in g[here].values() if e.steps <= room]
        if not options or rng.random() < 0.3:
            path.append(here)
            continue
        edge = rng.choice(options)
        moves.append((len(path) - 1, edge.name, edge.steps))
        path += [edge.name] * (edge.steps - 1) + [edge.target]
    return path, moves


def reverse_walk(path: list[str]) -> list[str]:
    """The same walk driven backwards (valid when every lane is two-way)."""
    def back(entry: str) -> str:
        source, sep, target = entry.partition("->")
        return f"{target}->{source}" if sep else entry
    return [back(entry) for entry in reversed(path)]


def brute_force_conflicts(g: Graph, walks: dict[str, Walk], horizon: int) -> set:
    """Every (kind, robot a, robot b, step, where) by comparing all pairs at all steps."""
    def nodes_at(path: list[str], t: int) -> str | None:
        entry = path[min(t, len(path) - 1)]
        return None if "->" in entry else entry

    def lanes_at(moves: list, t: int) -> set[str]:
        return {lane for depart, lane, tau in moves if depart <= t < depart + tau}

    found = set()
    ids = list(walks)
    for i, a in enumerate(ids):
        for b in ids[i + 1:]:
            (pa, ma), (pb, mb) = walks[a], walks[b]
            for t in range(horizon):
                if nodes_at(pa, t) is not None and nodes_at(pa, t) == nodes_at(pb, t):
                    found.add(("vertex", a, b, t, nodes_at(pa, t)))
                la, lb = lanes_at(ma, t), lanes_at(mb, t)
                for lane in la & lb:
                    found.add(("edge", a, b, t, lane))
                for lane in la:
                    if reverse_walk([lane])[0] in lb:
                        found.add(("swap", a, b, t, lane))
    return found


def expand(report: AuditReport) -> set:
    """The report's conflicts, one per step (undoing the grouping of consecutive steps)."""
    out = set()
    for f in report.findings:
        if f.kind in CONFLICT_KINDS:
            last = f.step if f.until is None else f.until
            out.update((f.kind, *f.robots, t, f.where) for t in range(f.step, last + 1))
    return out


@HYPOTHESIS
@given(g=small_maps(), rng=st.randoms(use_true_random=False), count=st.integers(1, 5),
       data=st.data())
def test_random_walks_pass_movement_checks_and_match_brute_force(g, rng, count, data):
    nodes = sorted(g.nodes)
    walks = {}
    for i in range(count):
        length = data.draw(st.integers(1, 20))
        walks[f"r{i}"] = random_walk(g, rng, rng.choice(nodes), length)
    doc = plan(*(robot(rid, path) for rid, (path, _) in walks.items()))
    report = audit_plan(g, doc)
    unexpected = set(MOVEMENT_KINDS) | {"malformed", "duplicate-id"}
    assert not kinds(report) & unexpected, format_report(report)
    assert report.horizon == max(len(p) for p, _ in walks.values())
    expected = brute_force_conflicts(g, walks, report.horizon)
    event(f"conflict kinds: {sorted({c[0] for c in expected})}")
    assert expand(report) == expected


@HYPOTHESIS
@given(g=small_maps(one_way=False), rng=st.randoms(use_true_random=False),
       length=st.integers(1, 15), meet=st.integers(0, 14), extra=st.integers(0, 10))
def test_two_robots_on_one_node_at_one_step_is_a_vertex_conflict(g, rng, length, meet, extra):
    nodes = sorted(g.nodes)
    first, _ = random_walk(g, rng, rng.choice(nodes), length)
    meet = min(meet, length - 1)
    while "->" in first[meet]:
        meet -= 1                                   # the walk starts on a node, so this stops
    place = first[meet]
    # The second robot reaches `place` at step `meet` (a walk from it, driven backwards), then
    # carries on from there.
    arrive, _ = random_walk(g, rng, place, meet + 1)
    leave, _ = random_walk(g, rng, place, extra + 1)
    second = reverse_walk(arrive) + leave[1:]
    report = audit_plan(g, plan(robot("a", first), robot("b", second)))
    assert not kinds(report) & set(MOVEMENT_KINDS), format_report(report)
    assert any(f.kind == "vertex" and f.robots == ("a", "b") and f.where == place
               and f.step <= meet <= (f.until if f.until is not None else f.step)
               for f in report.findings), format_report(report)
