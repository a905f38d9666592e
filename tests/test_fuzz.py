"""The bounded fuzz benchmark (``python -m chronofleet.bench.fuzz --quick``) as a test: real daemon, real swarm
of 20 robots, 2,000 hostile messages on every input, the recording audited.

It takes about 40 s: the only test that needs the whole system under attack for that long.
Each verdict is its own assertion, so a failure says which promise broke.
"""

from __future__ import annotations

import random

import pytest

from chronofleet.bench.fuzz import DoneEvent, FuzzSettings, early_dones, phantom_nodes, run
from chronofleet.shared.graph import grid_from_passable


# -- the benchmark's own judgement, on hand-made data ---------------------------------------

def test_a_done_before_the_robot_reached_its_goal_is_early_and_a_genuine_one_is_not():
    # recorded from step 10: r1 drives a -> b -> c and reaches c at step 12
    tracks = {"r1": ["a", "b", "c", "c", "c"]}
    genuine = DoneEvent("t1", "r1", "c", done_step=12, planned_step=9)
    late_status = DoneEvent("t2", "r1", "c", done_step=14, planned_step=9)
    forged = DoneEvent("t3", "r1", "c", done_step=11, planned_step=9)
    never = DoneEvent("t4", "r1", "z", done_step=13, planned_step=9)
    phantom = DoneEvent("t5", "ghost", "c", done_step=13, planned_step=9)
    assert early_dones([genuine, late_status, forged, never, phantom], tracks, start_step=10) == [
        (forged, 12), (never, None), (phantom, None)]


def test_arrival_counts_from_just_before_the_plan():
    # r1 stood on b at steps 10-11, long before this task was planned (step 14); it is back on b at 16
    tracks = {"r1": ["b", "b", "a", "a", "a", "a", "b"]}
    early = DoneEvent("t", "r1", "b", done_step=15, planned_step=14)
    assert early_dones([early], tracks, start_step=10) == [(early, 16)]
    # planned while standing on its goal: done at once is not early
    assert early_dones([DoneEvent("t", "r1", "b", done_step=11, planned_step=11)], tracks, 10) == []


def test_phantom_spots_leave_the_map_connected():
    graph = grid_from_passable([[True] * 5 for _ in range(5)], name="open5")
    spots = phantom_nodes(graph, 4, avoid={"2,2"}, rng=random.Random(0))
    assert len(spots) == 4 and "2,2" not in spots
    corridor = grid_from_passable([[True] * 6], name="corridor")  # every inner node is a cut vertex
    assert phantom_nodes(corridor, 2, avoid=set(), rng=random.Random(0)) == []


# -- the bounded benchmark ------------------------------------------------------------------

@pytest.fixture(scope="module")
def fuzzed(tmp_path_factory):
    return run(FuzzSettings.quick_run(seed=3, workdir=tmp_path_factory.mktemp("fuzz")))


@pytest.mark.slow
def test_the_run_itself_worked(fuzzed):
    assert not fuzzed.error, fuzzed.error
    assert fuzzed.announced == 20
    assert fuzzed.hostile_sent >= 2_000
    categories = {kind.split(":")[0] for kind in fuzzed.hostile_by_kind}
    assert categories == {"task", "progress", "stranger", "announce", "query"}
    assert fuzzed.forgeries > 0 and fuzzed.valid_put > 0


@pytest.mark.slow
def test_every_input_problem_is_an_ordinary_rejection(fuzzed):
    assert fuzzed.daemon_alive and fuzzed.daemon_exit == 0
    assert fuzzed.internal_errors == 0, fuzzed.rejected
    # the decoder's limits, seen from outside: huge integers, deep nesting and wildcard ids are refused
    for code in ("out-of-range", "too-deep", "too-large", "bad-id", "undecodable"):
        assert fuzzed.rejected.get(code, 0) > 0, code
    assert not fuzzed.plans_on_wildcard_keys
    assert not fuzzed.accepted_hostile


@pytest.mark.slow
def test_no_error_in_the_daemons_log(fuzzed):
    assert not fuzzed.tracebacks, fuzzed.tracebacks[:3]
    assert not [k for k in fuzzed.log_events if k.startswith("error ")], fuzzed.log_errors[:3]


@pytest.mark.slow
def test_zero_executed_conflicts(fuzzed):
    assert fuzzed.executed_conflicts == 0, fuzzed.conflicts[:5]


@pytest.mark.slow
def test_no_task_is_done_early_but_by_a_forgery_the_robot_then_made_true(fuzzed):
    """What plausibility promises (docs/protocol.md, "Progress"): a lie can claim no more than
    the robot could have driven since its last report.  So a forged completion can only finish
    a task whose robot is no further from its goal than that (one move, for a robot that reports
    every step), when the lie reaches the coordinator before the robot's own report of the step
    (on a loaded machine, now and then; without the access-control list nothing tells the two
    apart).  Every early ``done`` must be such a forgery, of a robot
    that then reached its goal; none may come from the coordinator's own mistake."""
    assert fuzzed.executed_conflicts is not None  # the recording was audited
    not_forged = [d for d in fuzzed.done_early if not d["forged"]]
    never_arrived = [d for d in fuzzed.done_early if d["arrived_step"] is None]
    assert not not_forged, not_forged[:5]
    assert not never_arrived, never_arrived[:5]
    assert len(fuzzed.done_early) <= max(1, fuzzed.done_checked // 10), fuzzed.done_early[:5]
    assert not fuzzed.done_by_robots_without_track


@pytest.mark.slow
def test_every_valid_task_done(fuzzed):
    assert fuzzed.valid_done == fuzzed.valid_put, fuzzed.valid_not_done[:5]
