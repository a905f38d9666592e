"""The command line as a user runs it: real subprocesses, real files, exit codes and messages."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import msgpack
import pytest

REPO = Path(__file__).resolve().parent.parent
MAPS = REPO / "maps"


def chronofleet(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "coordinator.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("command", ["plan", "audit", "coordinator", "swarm", "dispatch", "watch", "render", "demo", "bench"])
def test_every_subcommand_has_help(command):
    result = chronofleet(command, "--help")
    assert result.returncode == 0
    assert "usage: chronofleet" in result.stdout


def test_plan_then_audit_the_scen_acceptance_case(tmp_path):
    out = tmp_path / "plan.json"
    result = chronofleet("plan", "--map", str(MAPS / "warehouse-10-20-10-2-1.map"),
                         "--scen", str(MAPS / "warehouse-10-20-10-2-1-random-1.scen"), "--agents", "50",
                         "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert "solved 50/50 robots" in result.stdout
    doc = json.loads(out.read_text())
    assert [r["id"] for r in doc["robots"]] == [str(i) for i in range(50)]
    audit = chronofleet("audit", str(out), "--map", str(MAPS / "warehouse-10-20-10-2-1.map"))
    assert audit.returncode == 0, audit.stdout
    assert "audit: OK" in audit.stdout


def test_audit_finds_a_planted_conflict_and_exits_1(tmp_path):
    out = tmp_path / "plan.msgpack"
    result = chronofleet("plan", "--map", str(MAPS / "figure1.yaml"), "--random", "3", "--min-distance", "2",
                         "--seed", "4", "--out", str(out))
    assert result.returncode == 0, result.stderr
    doc = msgpack.unpackb(out.read_bytes())
    # plant robot 1 on robot 0's node at step 1 by giving it robot 0's path prefix
    doc["robots"][1]["path"] = doc["robots"][0]["path"][:2] + doc["robots"][1]["path"][2:]
    doc["robots"][1]["start"] = doc["robots"][0]["path"][0]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    audit = chronofleet("audit", str(bad), "--map", str(MAPS / "figure1.yaml"))
    assert audit.returncode == 1
    assert "vertex" in audit.stdout and "robots 0 and 1" in audit.stdout


def test_malformed_map_is_one_clear_line_and_exit_2(tmp_path):
    bad = tmp_path / "broken.map"
    bad.write_text("type octile\nheight 2\nwidth 3\nmap\n...\n.X.\n")
    result = chronofleet("plan", "--map", str(bad), "--random", "1")
    assert result.returncode == 2
    assert "broken.map" in result.stderr and "line 6" in result.stderr
    assert "Traceback" not in result.stderr


def test_unknown_node_in_tasks_file_is_refused(tmp_path):
    tasks = tmp_path / "tasks.yaml"
    tasks.write_text("- {id: r1, start: '0,0', goal: '99,99'}\n")
    result = chronofleet("plan", "--map", str(MAPS / "warehouse-small.yaml"), "--tasks", str(tasks))
    assert result.returncode == 2
    assert "99,99" in result.stderr and "not a node" in result.stderr


def test_offline_demo_plans_and_audits_ten_robots(tmp_path):
    result = chronofleet("demo", "--offline", "--robots", "10", "--out", str(tmp_path))
    assert result.returncode == 0, result.stdout + result.stderr
    assert "solved 10/10 robots" in result.stdout
    assert "audit: OK" in result.stdout
    assert (tmp_path / "plan.json").exists()


def test_live_demo_runs_coordinator_robots_and_dispatcher(tmp_path):
    """What `make demo` runs: real processes on loopback; both audits must find nothing."""
    result = chronofleet("demo", "--robots", "6", "--tasks", "12", "--rate", "6", "--step-seconds", "0.1",
                         "--timeout", "60", "--out", str(tmp_path))
    assert result.returncode == 0, result.stdout + result.stderr
    assert "12 of 12" in result.stdout
    assert "conflicts in what robots did (run audit)" in result.stdout
    run = json.loads((tmp_path / "run.json").read_text())
    assert len(run["robots"]) == 6
