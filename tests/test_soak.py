"""The bounded crash soak (``python -m chronofleet.bench.soak --quick``) end to end, and the pieces it rests on.

The soak itself runs the real daemon and two real swarms, kills and pauses them, and audits what
the robots reported.  Its promise -- no executed conflict, no accepted task lost -- is issue 10's
"Done when" (before its fixes the same soak found collisions: bench/results/soak.md keeps that run).

The other tests check the harness's own reasoning on small hand-made inputs, so that a conflict
the soak reports is one the robots really had.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from chronofleet.bench.soak import (SoakRecorder, SoakSpec, fault_schedule, merged_tracks, sat_where_it_reappeared,
                        task_outcomes, audit_executed, initial_starts, write_scen)
from chronofleet.files.maps import load_map, load_scen
from chronofleet.shared.protocol import Keys, Progress

REPO = Path(__file__).resolve().parent.parent
MAP = REPO / "maps" / "warehouse-small.yaml"


@pytest.mark.slow
def test_the_quick_soak_has_no_executed_conflict_and_loses_no_task(tmp_path):
    run = subprocess.run([sys.executable, "-m", "chronofleet.bench.soak", "--quick", "--out", str(tmp_path)],
                         cwd=REPO, capture_output=True, text=True, timeout=85)
    result = json.loads((tmp_path / "soak-quick.json").read_text())
    assert not result["error"], run.stdout[-3000:]
    assert result["tasks"]["accepted"] > 0, run.stdout[-3000:]
    assert result["executed"]["count"] == 0, (tmp_path / "soak-quick-run" / "conflicts.md").read_text()[:6000]
    assert result["tasks"]["lost"] == 0, (tmp_path / "soak-quick-run" / "lost.md").read_text()[:8000]
    assert result["tasks"]["done_twice"] == []
    assert run.returncode == 0, run.stdout[-3000:]


def test_faults_are_spread_and_a_swarm_is_never_killed_while_paused():
    import random

    spec = SoakSpec(coordinator_kills=20, swarm_kills=3, pauses=3)
    faults = fault_schedule(spec, random.Random(1))
    kills = [f.at for f in faults if f.kind == "coordinator-kill"]
    assert len(kills) == 20
    assert all(10.0 <= b - a <= 30.0 for a, b in zip(kills, kills[1:]))
    for swarm in ("a", "b"):
        own = [f for f in faults if f.target == swarm]
        busy_until = 0.0
        for f in own:  # each swarm fault starts after the one before on that swarm is over
            assert f.at >= busy_until
            busy_until = f.at + (spec.pause_seconds if f.kind == "swarm-pause" else spec.swarm_down_seconds)
    assert sorted(f.kind for f in faults if f.target != "coordinator") == ["swarm-kill"] * 3 + ["swarm-pause"] * 3


def test_the_two_swarms_start_on_distinct_nodes_written_as_scen_rows(tmp_path):
    graph = load_map(MAP)
    a, b = initial_starts(graph, [15, 15], seed=3)
    assert len(set(a) | set(b)) == 30
    rows = load_scen(write_scen(graph, a, tmp_path / "a.scen"))
    assert [r.start for r in rows] == a


def test_gaps_are_filled_from_the_swarm_record_and_otherwise_assumed():
    reported = {"r1": {10: "0,0", 13: "3,0"}, "r2": {11: "5,5"}}
    recorded = {"r1": {11: "1,0"}}
    start, tracks = merged_tracks(reported, recorded)
    assert start == 10
    assert tracks["r1"] == [("0,0", "reported"), ("1,0", "swarm-record"), ("1,0", "assumed"), ("3,0", "reported")]
    assert tracks["r2"] == [("5,5", "assumed"), ("5,5", "reported")]  # stood on its first node before


def test_a_conflict_says_where_its_positions_come_from_and_who_had_reappeared():
    graph = load_map(MAP)
    # r2 drives 0,2 -> 0,1 -> 0,0 into r1, which reappeared (jumped) on 0,0 at step 1
    tracks = {"r1": [("5,0", "reported"), ("0,0", "reported"), ("0,0", "reported"), ("0,0", "reported")],
              "r2": [("0,3", "reported"), ("0,2", "reported"), ("0,1", "reported"), ("0,0", "reported")]}
    audit = audit_executed(graph, 100, tracks)
    [conflict] = audit["conflicts"]
    assert (conflict["kind"], conflict["robots"], conflict["step"], conflict["where"]) == ("vertex", ["r1", "r2"], 103, "0,0")
    assert conflict["observed"] and conflict["after_jump"] == ["r1"]
    assert sat_where_it_reappeared(graph, tracks["r1"], 3)
    assert not sat_where_it_reappeared(graph, tracks["r2"], 3)


def test_task_outcomes_count_lost_and_twice_done_tasks_from_logs_and_what_was_heard():
    heard = [{"status": {"task_id": "t1", "state": "accepted"}}, {"status": {"task_id": "t1", "state": "done"}}]
    log = [{"event": "task-status", "task": "t1", "state": "accepted"},
           {"event": "task-status", "task": "t1", "state": "done"},
           {"event": "task-status", "task": "t2", "state": "accepted"},
           {"event": "task-status", "task": "t2", "state": "planned"},
           {"event": "task-status", "task": "t3", "state": "accepted"},
           {"event": "task-status", "task": "t3", "state": "failed", "reason": "no path"}]
    again = [{"event": "task-status", "task": "t1", "state": "planned"},
             {"event": "task-status", "task": "t1", "state": "done"}]
    out = task_outcomes(heard, [log, again], ["t1", "t2", "t3", "t4"])
    assert (out["accepted"], out["done"], out["failed"], out["lost"], out["unanswered"]) == (3, 1, 1, 1, 1)
    assert out["lost_tasks"] == {"t2": "planned"}
    assert out["failed_reasons"] == {"no path": 1}
    assert out["done_twice"] == ["t1"] and out["planned_again_after_done"] == ["t1"]
    assert out["statuses_missed_live"] == 6


def test_an_end_committed_but_never_published_counts_once_it_is_asked_for():
    """A coordinator killed between committing a task's end and publishing it: its log and the
    live statuses stop at "active"; the answer to the drain's question ends the task, once."""
    log = [{"event": "task-status", "task": "t1", "state": "accepted"},
           {"event": "task-status", "task": "t1", "state": "active", "robot": "a2"},
           {"event": "task-status", "task": "t2", "state": "accepted"},
           {"event": "task-status", "task": "t2", "state": "done"}]
    heard = [{"status": {"task_id": "t1", "state": "active"}},
             {"status": {"task_id": "t2", "state": "done"}},
             {"status": {"task_id": "t1", "state": "done"}, "asked": True}]
    out = task_outcomes(heard, [log], ["t1", "t2"])
    assert (out["done"], out["lost"]) == (2, 0)
    assert out["done_twice"] == [] and out["ended_by_an_answer"] == ["t1"]
    assert task_outcomes(heard[:2], [log], ["t1", "t2"])["lost_tasks"] == {"t1": "active"}


def test_the_recorder_replays_its_own_reports():
    recorder = SoakRecorder(Keys("soak"))
    recorder.add_progress(Progress(robot="r1", step=4, node="0,0", order_id="t1", plan_index=0), received_at=1.0)
    recorder.add_progress(Progress(robot="r1", step=5, node="0,0", position="0,0->0,1"), received_at=2.0)
    again = SoakRecorder(Keys("soak"))
    again.replay(json.loads(json.dumps(row)) for row in recorder.reports)
    assert again.reports == recorder.reports
    assert again.reported_positions() == {"r1": {4: "0,0", 5: "0,0->0,1"}}
    assert again.last_nodes() == {"r1": "0,0"}
