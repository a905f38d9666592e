"""A newcomer's first commands: one line for every mistake, progress on long work, endings that explain.

Real subprocesses, real Zenoh sessions on free loopback ports, real files.  Each case is one a
new user met (issue 14): no coordinator at the endpoint, a router with no coordinator behind it,
an unreadable file, the wrong map, a task that did not finish.
"""

from __future__ import annotations

import io
import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from chronofleet.connection import session_config
from chronofleet.coordinator import cli
from chronofleet.coordinator.dispatcher import Patience, TaskWatch, counts_line, unfinished_lines
from chronofleet.coordinator.local_fleet import LocalFleet, free_endpoint, stop_process
from chronofleet.shared.protocol import TaskRequest

pytestmark = pytest.mark.slow  # every test here starts real processes (the `slow` marker, pyproject.toml)

REPO = Path(__file__).resolve().parent.parent
MAPS = REPO / "maps"
SMALL = str(MAPS / "warehouse-small.yaml")
OFFICE = str(MAPS / "office-narrow.yaml")


def chronofleet(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "chronofleet.coordinator.cli", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout)


def one_line_error(result: subprocess.CompletedProcess, command: str, *fragments: str) -> str:
    """Exit code 2, one line on stderr, no traceback, and every fragment in that line."""
    assert result.returncode == 2, result.stdout + result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith(f"chronofleet {command}: error: "), lines[0]
    for fragment in fragments:
        assert fragment in lines[0], f"{fragment!r} not in {lines[0]!r}"
    return lines[0]


@pytest.fixture(scope="module")
def coordinator_endpoint(tmp_path_factory):
    """A coordinator with no robots, on 0.2 s steps: tasks it accepts wait for a robot forever."""
    with LocalFleet(SMALL, tmp_path_factory.mktemp("coordinator"), step_seconds=0.2) as fleet:
        fleet.start_coordinator("--log-level", "warning")
        fleet.session(timeout=30.0).close()  # it answers its status query
        yield fleet.endpoint


# -- 1. one line, saying what to do ----------------------------------------------------------

@pytest.mark.parametrize("command", [("dispatch", "--random", "3"), ("watch", "--once"), ("watch",),
                                     ("audit", "--live", "--duration", "1")])
def test_tools_with_nothing_at_the_endpoint(command):
    nobody = free_endpoint()
    one_line_error(chronofleet(*command, "--connect", nobody), command[0],
                   f"cannot reach a Zenoh router at {nobody}", "start the coordinator")


def test_tools_with_a_router_but_no_coordinator_say_how_to_start_one():
    endpoint = free_endpoint()
    router = zenoh.open(session_config(mode="router", listen=[endpoint]))
    try:
        for command in (("dispatch", "--random", "3"), ("watch", "--once"), ("watch",),
                        ("audit", "--live", "--duration", "1")):
            one_line_error(chronofleet(*command, "--connect", endpoint), command[0],
                           f"no coordinator of fleet 'default' answered at {endpoint}",
                           f"start one with `chronofleet coordinator --map MAP --listen {endpoint}`", "--fleet")
    finally:
        router.close()


def test_a_folder_where_a_file_is_due_is_one_line(tmp_path):
    one_line_error(chronofleet("audit", str(tmp_path), "--map", SMALL), "audit", f"{tmp_path}: Is a directory",
                   "give a file, not a folder")
    one_line_error(chronofleet("render", str(MAPS / "figure1.yaml"), "--map", str(MAPS), "-o", str(tmp_path / "x.png")),
                   "render", f"{MAPS}: is a folder")


def test_os_and_zenoh_errors_are_one_line(monkeypatch, capsys):
    """What the operating system or Zenoh refuses ends in one line, naming the file or the reason."""
    from chronofleet.coordinator import render

    def denied(args):
        raise PermissionError(13, "Permission denied", "/srv/fleet/plan.json")

    monkeypatch.setattr(render, "run_from_args", denied)
    assert cli.main(["render", "p.json", "--map", SMALL, "-o", "x.png"]) == 2
    assert capsys.readouterr().err == ("chronofleet render: error: /srv/fleet/plan.json: Permission denied; "
                                       "give this user access to it, or choose another path\n")

    def zenoh_fails(args):
        raise zenoh.ZError("Timeout at /cargo/zenoh/src/net/routing.rs:42.")

    monkeypatch.setattr(render, "run_from_args", zenoh_fails)
    assert cli.main(["render", "p.json", "--map", SMALL, "-o", "x.png"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("chronofleet render: error: Zenoh: Timeout; check the connection options"), err
    assert ".rs" not in err and err.count("\n") == 1


@pytest.mark.parametrize("command", [["dispatch", "--random", "3"], ["watch"], ["render", "p.json", "--map", "m",
                                                                               "-o", "x.png"], ["demo"],
                                     ["swarm", "--count", "1", "--map", "m"]])
def test_a_bug_in_a_tool_keeps_its_traceback(monkeypatch, command):
    """A plain ValueError is a bug in every command (the bench modules aside): not a usage line."""
    import importlib

    module = {"dispatch": "chronofleet.coordinator.dispatcher", "watch": "chronofleet.coordinator.watch", "render": "chronofleet.coordinator.render",
              "demo": "chronofleet.coordinator.demo", "swarm": "chronofleet.robot_client.swarm"}[command[0]]

    def bug(args):
        raise ValueError("a bug, not the user's input")

    monkeypatch.setattr(importlib.import_module(module), "run_from_args", bug)
    with pytest.raises(ValueError, match="a bug"):
        cli.main(command)


def test_scen_with_no_agents_and_goals_on_walls_or_off_the_map(tmp_path):
    line = one_line_error(chronofleet("plan", "--map", str(MAPS / "room-32-32-4.map"),
                                      "--scen", str(MAPS / "room-32-32-4-random-1.scen"), "--agents", "0"),
                          "plan", "--agents must be at least 1")
    assert "None" not in line
    wall, off = tmp_path / "wall.yaml", tmp_path / "off.yaml"
    wall.write_text("- {id: r1, start: '1,1', goal: '0,0'}\n")  # office-narrow's border is wall
    off.write_text("- {id: r1, start: '1,1', goal: '99,99'}\n")
    one_line_error(chronofleet("plan", "--map", OFFICE, "--tasks", str(wall)), "plan",
                   "robot r1: goal '0,0' is a wall (a blocked cell) of map 'office-narrow'")
    one_line_error(chronofleet("plan", "--map", OFFICE, "--tasks", str(off)), "plan",
                   "robot r1: goal '99,99' is off map 'office-narrow', which is 30 x 30 cells "
                   "(x from 0 to 29, y from 0 to 29)")


def test_swarm_niceness_out_of_range_is_one_line():
    one_line_error(chronofleet("swarm", "--count", "1", "--map", SMALL, "--nice", "25"), "swarm",
                   "--nice must be 0..19 (a lower CPU priority), got 25")


def test_audit_against_the_wrong_map_is_one_line(tmp_path):
    plan = tmp_path / "plan.json"
    assert chronofleet("plan", "--map", SMALL, "--random", "5", "--out", str(plan)).returncode == 0
    one_line_error(chronofleet("audit", str(plan), "--map", OFFICE), "audit",
                   f"{plan} was made on map 'warehouse-small', not on 'office-narrow'",
                   "give --map the map it was made on")
    assert chronofleet("audit", str(plan), "--map", SMALL).returncode == 0


# -- 2. long work explains itself --------------------------------------------------------------

@pytest.mark.parametrize("log_format", ["text", None])
def test_coordinator_log_is_text_or_json_and_names_its_endpoint(log_format, tmp_path):
    options = ("--log-format", log_format) if log_format else ()
    with LocalFleet(SMALL, tmp_path) as fleet:
        endpoint = fleet.endpoint
        serving = fleet.start_coordinator(*options).wait_line("serving", timeout=30)
    if log_format == "text":  # HH:MM:SS.mmm info    serving  fleet=default ...
        assert not serving.startswith("{"), serving
        assert " info    serving  fleet=default map=warehouse-small" in serving
        assert f"listening_on={endpoint}" in serving
    else:  # stderr is a file here, not a terminal: JSON by default
        record = json.loads(serving)
        assert record["event"] == "serving" and record["listening_on"] == endpoint


def test_dispatch_names_what_did_not_finish_and_why(coordinator_endpoint):
    result = chronofleet("dispatch", "--connect", coordinator_endpoint, "--random", "3", "--timeout", "2",
                         "--id-prefix", "wait-")
    assert result.returncode == 3, result.stdout + result.stderr
    out = result.stdout
    assert "following them at most 2 s (--timeout)" in out
    assert "stopped waiting after 2 s (--timeout 2 s passed)" in out, out
    assert "3 unfinished accepted, waiting for a free robot (or for a path to its goal): wait-0, wait-1, wait-2" \
        in out, out
    assert "the coordinator knows 0 robot(s): 0 present and reporting" in out, out
    # not a terminal: progress as plain lines on stderr, the last one when waiting ended
    assert result.stderr.strip().splitlines()[-1].startswith("tasks: 0/3 3 accepted ("), result.stderr


def test_dispatch_refuses_options_that_cannot_work(coordinator_endpoint):
    one_line_error(chronofleet("dispatch", "--connect", coordinator_endpoint, "--random", "3", "--timeout", "0"),
                   "dispatch", "--timeout must be a positive number of seconds")
    one_line_error(chronofleet("dispatch", "--connect", coordinator_endpoint, "--random", "0"),
                   "dispatch", "--random must be at least 1 task")


def watch(request: str, **fields) -> TaskWatch:
    return TaskWatch(TaskRequest(id=request, goal="1,1"), **fields)


def test_patience_follows_planned_arrivals_and_the_flow_of_statuses():
    patience = Patience(epoch=1000.0, step_seconds=0.5, late_steps=50, idle_steps=60, idle_at_least_s=30.0)
    assert patience.idle_s() == 30.0  # 60 steps of 0.5 s, but at least 30 s
    waiting = [watch("a", state="accepted")]
    assert patience.deadline(waiting, last_change=2000.0) == 2030.0
    driving = waiting + [watch("b", state="active", planned_arrival_step=4000, robot="r1")]
    assert patience.deadline(driving, last_change=2000.0) == 1000.0 + (4000 + 50) * 0.5
    done = [watch("c", state="done", planned_arrival_step=9000, seen={"done": 1.0})]
    assert patience.deadline(done, last_change=2000.0) == 2030.0  # a task that ended is due no more
    assert Patience(epoch=0.0, step_seconds=1.0).idle_s() == 60.0


def test_unfinished_lines_say_state_robot_and_planned_arrival():
    watches = [watch("late", state="active", robot="r3", planned_arrival_step=177),
               watch("early", state="planned", robot="r4", planned_arrival_step=161),
               watch("new", state="sent"),
               watch("finished", state="done", seen={"done": 1.0})]
    assert unfinished_lines(watches, now_step=160) == [
        "  1 unfinished sent, no status heard from the coordinator: new",
        "  unfinished late (goal 1,1): active on robot r3, planned to arrive at step 177 (17 steps from now)",
        "  unfinished early (goal 1,1): planned on robot r4, planned to arrive at step 161 (1 step from now)"]
    many = [watch(f"t{i}", state="accepted") for i in range(25)]
    many += [watch(f"d{i}", state="active", robot="r1", planned_arrival_step=100) for i in range(22)]
    lines = unfinished_lines(many, now_step=None)
    assert lines[0] == ("  25 unfinished accepted, waiting for a free robot (or for a path to its goal): "
                        "t0, t1, t2, t3, t4, t5, t6, t7 and 17 more")
    assert len(lines) == 22 and lines[-1] == "  ... and 2 more unfinished on robots"
    assert counts_line({"done": 3, "accepted": 1, "to send": 2}) == "1 accepted, 3 done, 2 to send"


# -- the live view -------------------------------------------------------------------------------

def test_watch_fits_80_columns_and_runs_until_told(coordinator_endpoint):
    from rich.console import Console

    from chronofleet.coordinator.watch import status_table

    status = {"fleet": "default", "map": "warehouse-10-20-10-2-1", "step": 123456,
              "robots": {f"robot-{i:03d}": {"node": "123,45", "idle": False, "alive": True, "silent": False,
                                            "task": f"task-1797365153-{i}", "last_progress_step": 123450}
                         for i in range(3)},
              "tasks": {"accepted": 120, "planned": 30, "active": 200, "done": 4000, "failed": 2},
              "queued": 120, "planning_latency": {"p50_ms": 2.234, "p99_ms": 2954.957}, "rejected": {"too-large": 1}}
    out = io.StringIO()
    Console(file=out, width=80, color_system=None).print(status_table(status, 30))
    lines = out.getvalue().splitlines()
    assert all(len(line) <= 80 for line in lines), lines
    assert lines[0] == "fleet default on warehouse-10-20-10-2-1, step 123456, 3 robots"
    assert lines[1] == "tasks: 120 accepted, 30 planned, 200 active, 4000 done, 2 failed; queued 120"
    assert lines[2] == "planning p50 2.2 ms, p99 2955.0 ms; rejected inputs 1"
    assert cli.build_parser().parse_args(["watch"]).duration is None  # until Ctrl-C
    bounded = chronofleet("watch", "--connect", coordinator_endpoint, "--duration", "1")
    assert bounded.returncode == 0, bounded.stderr
    assert "fleet default on warehouse-small" in bounded.stdout


def test_watch_ends_quietly_on_ctrl_c(coordinator_endpoint):
    """Not a terminal, so rich draws only when the view ends: the drawing says it ran."""
    proc = subprocess.Popen([sys.executable, "-m", "chronofleet.coordinator.cli", "watch", "--connect", coordinator_endpoint],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        try:
            proc.wait(timeout=4.0)  # it must not end by itself; this is the time it gets to start
        except subprocess.TimeoutExpired:
            pass
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
    finally:
        stop_process(proc)
    assert "Traceback" not in err, err
    assert proc.returncode in (0, 130), err  # 130: Ctrl-C came while it was still importing
    if proc.returncode == 0:
        assert "fleet default on warehouse-small" in out
