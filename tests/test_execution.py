"""Execution under faults, end to end: daemon, swarm and dispatcher as real processes on loopback.

Robots stall at random (``--delay-prob``); what they actually did, recorded from their own
positions step by step, must still pass the independent audit with zero conflicts.
"""

from __future__ import annotations

import json
import os
import subprocess
import time
from pathlib import Path

import pytest

from chronofleet.coordinator.local_fleet import LocalFleet, chronofleet_command as cli
from chronofleet.files.maps import load_map
from chronofleet.shared.audit import audit_plan

pytestmark = pytest.mark.slow  # every test here starts real processes (the `slow` marker, pyproject.toml)

REPO = Path(__file__).resolve().parent.parent
MAP = REPO / "maps" / "warehouse-small.yaml"


def test_delayed_robots_execute_without_conflicts(tmp_path):
    record, report = tmp_path / "executed.json", tmp_path / "swarm.json"
    with LocalFleet(MAP, tmp_path, step_seconds=0.1) as fleet:
        fleet.start_coordinator("--log-level", "warning")
        fleet.session().close()  # it answers
        swarm = fleet.start_swarm(16, "--duration", "18", "--delay-prob", "0.25", "--seed", "5", "--nice", "3",
                                  "--record", str(record), "--report", str(report))
        time.sleep(3.0)
        endpoint = fleet.endpoint
        watch = subprocess.run(cli("watch", "--connect", endpoint, "--once"), cwd=REPO, capture_output=True,
                               text=True, timeout=30)
        assert watch.returncode == 0 and "r0" in watch.stdout and "step" in watch.stdout, watch.stdout + watch.stderr
        dispatch = subprocess.run(cli("dispatch", "--connect", endpoint, "--random", "40", "--seed", "7",
                                      "--rate", "8", "--timeout", "12", "--quiet"),
                                  cwd=REPO, capture_output=True, text=True, timeout=60)
        assert "timeline audit: OK" in dispatch.stdout, dispatch.stdout + dispatch.stderr
        assert swarm.wait(timeout=60) == 0, fleet.log(swarm)
    numbers = json.loads(report.read_text())
    assert numbers["counters"]["arrivals"] >= 10, numbers   # the fleet kept working
    assert numbers["counters"]["stalls"] > 20, numbers      # and the faults really happened
    assert numbers["resources"]["worker_niceness"] == min(19, os.nice(0) + 3)  # the robots gave way (--nice)
    executed = json.loads(record.read_text())
    result = audit_plan(load_map(MAP), executed)
    assert result.ok, [f.message for f in result.findings[:10]]


def test_a_robot_that_hangs_mid_task_is_routed_around(tmp_path):
    """A robot hangs while driving (its token stays): after the timeout the coordinator holds it
    where it may be, re-routes whoever needed to pass, fails its task, and nobody collides."""

    from chronofleet.coordinator.dispatcher import Dispatcher, random_tasks
    from chronofleet.shared.instances import hop_distances
    from chronofleet.shared.protocol import Keys, TaskRequest

    record = tmp_path / "executed.json"
    graph = load_map(MAP)
    keys = Keys("default")
    with LocalFleet(MAP, tmp_path, fleet=keys.fleet, step_seconds=0.1) as fleet:
        daemon = fleet.start_coordinator("--progress-timeout", "10", "--strand-after", "1.5")
        swarm = fleet.start_swarm(6, "--duration", "20", "--seed", "2", "--hang", "r0", "--hang-after", "2.5",
                                  "--record", str(record))
        with fleet.session() as session:
            dispatcher = Dispatcher(session, keys)
            try:
                assert dispatcher.wait_for_robots(6, timeout=20.0) == 6
                where = dispatcher.query(keys.status)["robots"]["r0"]["node"]
                far = max(hop_distances(graph, where).items(), key=lambda kv: kv[1])[0]
                dispatcher.send([TaskRequest(id="hung-task", goal=far, robot="r0")], None)
                time.sleep(1.0)
                dispatcher.send(random_tasks(graph, 10, 3, "other-"), 2.0)
                dispatcher.wait(timeout=25.0)
                watches = dispatcher.watches
            finally:
                dispatcher.close()
        swarm.wait(timeout=60)
        fleet.stop()
        log = fleet.log(daemon)
    assert '"robot-stranded"' in log and '"robot": "r0"' in log, log[-2000:]
    assert watches["hung-task"].final == "failed" and "lost" in watches["hung-task"].reason
    assert sum(1 for w in watches.values() if w.final == "done") >= 8
    result = audit_plan(graph, json.loads(record.read_text()))
    assert result.ok, [f.message for f in result.findings[:10]]
