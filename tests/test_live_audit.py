"""``chronofleet audit --live`` end to end, and auditing the run it records.

Real processes on a free loopback port: the daemon, a swarm, the live audit and a dispatcher.
The audit must find nothing in a healthy run, the run file must hold every section, and the
same file audited offline must pass, until a conflict is planted in it.
"""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import pytest

from chronofleet.coordinator.dispatcher import Dispatcher
from chronofleet.coordinator.live_audit import RunRecorder
from chronofleet.coordinator.local_fleet import LocalFleet, chronofleet_command as cli, free_port, stop_process
from chronofleet.shared.audit import audit_plan
from chronofleet.shared.graph import Graph
from chronofleet.shared.protocol import Keys, Progress

REPO = Path(__file__).resolve().parent.parent
MAP = REPO / "maps" / "warehouse-small.yaml"
RUN_SECTIONS = ("format", "version", "fleet", "map", "plans", "task_statuses", "executed", "timeline")


def wait_for_robots(fleet: LocalFleet, count: int, timeout: float) -> int:
    """Robots the coordinator knows, once it answers (the daemon may still be starting)."""
    with fleet.session(timeout=timeout) as session:
        helper = Dispatcher(session, fleet.keys)
        try:
            return helper.wait_for_robots(count, timeout)
        finally:
            helper.close()


def plant_vertex_conflict(run: dict) -> tuple[str, str]:
    """Put the second robot on the first robot's node at some step; returns their ids."""
    first, second = run["executed"]["robots"][:2]
    step = next(t for t, pos in enumerate(first["path"]) if "->" not in pos)
    second["path"][step] = first["path"][step]
    return first["id"], second["id"]


@pytest.mark.slow
def test_live_audit_of_a_running_fleet_and_of_its_recording(tmp_path):
    record = tmp_path / "run.json"
    audit = None
    with LocalFleet(MAP, tmp_path, step_seconds=0.1) as fleet:
        try:
            fleet.start_coordinator("--log-level", "warning")
            fleet.start_swarm(6, "--duration", "15")
            assert wait_for_robots(fleet, 6, timeout=20.0) == 6
            audit = subprocess.Popen(cli("audit", "--live", "--connect", fleet.endpoint, "--duration", "10",
                                         "--record", str(record)),
                                     cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            time.sleep(1.5)  # let it subscribe before the first task
            dispatch = subprocess.run(cli("dispatch", "--connect", fleet.endpoint, "--random", "10", "--rate", "5",
                                          "--timeout", "10", "--quiet"),
                                      cwd=REPO, capture_output=True, text=True, timeout=30)
            assert dispatch.returncode == 0, dispatch.stdout + dispatch.stderr
            out, _ = audit.communicate(timeout=30)
            assert audit.returncode == 0, out
        finally:
            stop_process(audit, timeout=10)
    assert "executed audit: OK -- 6 planned robot(s)" in out, out
    assert "timeline audit: OK" in out, out

    run = json.loads(record.read_text())
    assert all(key in run for key in RUN_SECTIONS), sorted(run)
    assert run["format"] == "chronofleet-run" and run["version"] == 1
    assert len(run["task_statuses"]) >= 10 and run["plans"], (len(run["task_statuses"]), len(run["plans"]))
    moved = [r["id"] for r in run["executed"]["robots"] if len(set(r["path"])) > 1]
    assert moved, "no robot moved during the watch"

    offline = subprocess.run(cli("audit", str(record), "--map", str(MAP)), cwd=REPO, capture_output=True,
                             text=True, timeout=30)
    assert offline.returncode == 0, offline.stdout + offline.stderr

    replay = tmp_path / "replay.gif"
    rendered = subprocess.run(cli("render", str(record), "--map", str(MAP), "-o", str(replay), "--max-frames", "10"),
                              cwd=REPO, capture_output=True, text=True, timeout=60)
    assert rendered.returncode == 0 and replay.stat().st_size > 0, rendered.stdout + rendered.stderr

    a, b = plant_vertex_conflict(run)
    planted = tmp_path / "planted.json"
    planted.write_text(json.dumps(run))
    caught = subprocess.run(cli("audit", str(planted), "--map", str(MAP)), cwd=REPO, capture_output=True,
                            text=True, timeout=30)
    assert caught.returncode == 1, caught.stdout + caught.stderr
    assert f"vertex conflict: robots {a} and {b} both at node" in caught.stdout, caught.stdout


@pytest.mark.slow
def test_audit_without_a_file_or_live_says_what_it_needs():
    result = subprocess.run(cli("audit"), cwd=REPO, capture_output=True, text=True, timeout=30)
    assert result.returncode == 2
    assert "say what to audit" in result.stderr and "--live" in result.stderr


@pytest.mark.slow
def test_live_audit_needs_a_duration_and_a_reachable_coordinator():
    no_bound = subprocess.run(cli("audit", "--live"), cwd=REPO, capture_output=True, text=True, timeout=30)
    assert no_bound.returncode == 2 and "--duration" in no_bound.stderr
    nobody = subprocess.run(cli("audit", "--live", "--connect", f"tcp/127.0.0.1:{free_port()}", "--duration", "1"),
                            cwd=REPO, capture_output=True, text=True, timeout=30)
    assert nobody.returncode == 2 and "error" in nobody.stderr, nobody.stderr


def _small_graph() -> Graph:
    """a - b, b - c a three-step lane, e - d a two-step lane."""
    graph = Graph(name="small")
    for i, node in enumerate("abcde"):
        graph.add_node(node, float(i), 0.0)
    graph.add_edge("a", "b", 1.0, 0.0, 0.0, two_way=True)
    graph.add_edge("b", "c", 3.0, 0.0, 0.0, two_way=True)
    graph.add_edge("e", "d", 2.0, 0.0, 0.0, two_way=True)
    return graph


def test_executed_tracks_persist_between_reports_and_are_cut_to_nodes():
    recorder = RunRecorder(Keys())
    reports = {"r0": [(10, "a"), (11, "b"), (12, "b->c"), (13, "b->c"), (14, "c"), (15, "c")],
               "r1": [(12, "e->d"), (13, "d"), (15, "d")]}  # first seen mid-lane; step 14 not reported
    for robot, seen in reports.items():
        for step, position in seen:
            recorder.add_progress(Progress(robot=robot, step=step, node=position.split("->")[0], position=position))
    doc = recorder.executed_document("small")
    paths = {r["id"]: r["path"] for r in doc["robots"]}
    assert doc["start_step"] == 10
    assert paths == {"r0": ["a", "b", "b->c", "b->c", "c", "c"], "r1": ["d"] * 6}
    assert doc["stats"]["observed"]["r1"] == {"first_step": 13, "last_step": 15, "padded_steps": 3,
                                              "unreported_steps": 1}
    report = audit_plan(_small_graph(), doc)
    assert report.ok, [f.message for f in report.findings]


def test_a_track_ending_mid_lane_stops_at_its_last_node():
    recorder = RunRecorder(Keys())
    for step, position in [(0, "b"), (1, "b->c"), (2, "b->c")]:
        recorder.add_progress(Progress(robot="r0", step=step, node="b", position=position))
    doc = recorder.executed_document("small")
    assert doc["robots"][0]["path"] == ["b"]
    assert audit_plan(_small_graph(), doc).ok
