"""Execution under faults, end to end: daemon, swarm and dispatcher as real processes on loopback.

Robots stall at random (``--delay-prob``); what they actually did, recorded from their own
positions step by step, must still pass the independent audit with zero conflicts.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from pathlib import Path

from coordinator.mapfiles import load_map
from shared.audit import audit_plan

REPO = Path(__file__).resolve().parent.parent
MAP = REPO / "maps" / "warehouse-small.yaml"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "coordinator.cli", *args]


def test_delayed_robots_execute_without_conflicts(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    record, report = tmp_path / "executed.json", tmp_path / "swarm.json"
    daemon = subprocess.Popen(cli("coordinator", "--map", str(MAP), "--listen", endpoint, "--step-seconds", "0.1",
                                  "--log-level", "warning"), cwd=REPO, stderr=subprocess.PIPE, text=True)
    swarm = None
    try:
        time.sleep(1.0)
        swarm = subprocess.Popen(cli("swarm", "--count", "16", "--map", str(MAP), "--connect", endpoint,
                                     "--duration", "18", "--delay-prob", "0.25", "--seed", "5",
                                     "--record", str(record), "--report", str(report)),
                                 cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        time.sleep(3.0)
        watch = subprocess.run(cli("watch", "--connect", endpoint, "--once"), cwd=REPO, capture_output=True,
                               text=True, timeout=30)
        assert watch.returncode == 0 and "r0" in watch.stdout and "step" in watch.stdout, watch.stdout + watch.stderr
        dispatch = subprocess.run(cli("dispatch", "--connect", endpoint, "--random", "40", "--seed", "7",
                                      "--rate", "8", "--timeout", "12", "--quiet"),
                                  cwd=REPO, capture_output=True, text=True, timeout=60)
        assert "timeline audit: OK" in dispatch.stdout, dispatch.stdout + dispatch.stderr
        out, _ = swarm.communicate(timeout=60)
        assert swarm.returncode == 0, out
    finally:
        for proc in (swarm, daemon):
            if proc is not None and proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
    numbers = json.loads(report.read_text())
    assert numbers["counters"]["arrivals"] >= 10, numbers   # the fleet kept working
    assert numbers["counters"]["stalls"] > 20, numbers      # and the faults really happened
    executed = json.loads(record.read_text())
    result = audit_plan(load_map(MAP), executed)
    assert result.ok, [f.message for f in result.findings[:10]]
