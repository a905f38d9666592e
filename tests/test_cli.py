"""The command line as a user runs it: real subprocesses, real files, exit codes and messages."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import msgpack
import pytest

from chronofleet.coordinator.store import Store
from chronofleet.files.maps import load_map
from tests.test_daemon import free_endpoint

pytestmark = pytest.mark.slow  # every test here starts real processes (the `slow` marker, pyproject.toml)

REPO = Path(__file__).resolve().parent.parent
MAPS = REPO / "maps"


def chronofleet(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "chronofleet.coordinator.cli", *args], cwd=cwd,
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
    assert "99,99" in result.stderr and "is off map" in result.stderr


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


# -- the coordinator's command line: one line and exit 2 for every bad input ---------------

def coordinator(*args: str, prefix: tuple[str, ...] = ()) -> subprocess.CompletedProcess:
    """Start ``chronofleet coordinator`` on a free port; it must end by itself (here: refuse to start)."""
    argv = [*prefix, sys.executable, "-m", "chronofleet.coordinator.cli", "coordinator", *args]
    if "--listen" not in args and "--connect" not in args:
        argv += ["--listen", free_endpoint()]
    return subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=60)


def one_line_error(result: subprocess.CompletedProcess, *fragments: str) -> str:
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    line = lines[0]
    assert line.startswith("chronofleet coordinator: error: "), line
    for fragment in fragments:
        assert fragment in line, f"{fragment!r} not in {line!r}"
    return line


def test_coordinator_map_that_is_a_folder_or_missing(tmp_path):
    one_line_error(coordinator("--map", str(MAPS)), f"{MAPS}: is a folder")
    one_line_error(coordinator("--map", str(tmp_path / "nowhere.yaml")), "nowhere.yaml: no such file")


def test_coordinator_data_that_is_a_file_or_under_one(tmp_path):
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    one_line_error(coordinator("--map", str(MAPS / "figure1.yaml"), "--data", str(plain)),
                   f"data folder {plain}: is a file, not a folder")
    one_line_error(coordinator("--map", str(MAPS / "figure1.yaml"), "--data", str(plain / "data")),
                   "cannot create or reach it", "Not a directory")


def test_coordinator_data_folder_it_may_not_write(tmp_path):
    """Root writes anywhere whatever the mode bits, so as root the coordinator runs as nobody."""
    prefix: tuple[str, ...] = ()
    if os.geteuid() == 0:
        setpriv = shutil.which("setpriv")
        if setpriv is None:
            pytest.skip("running as root without setpriv to drop to nobody: root may write in any folder")
        prefix = (setpriv, "--reuid=65534", "--regid=65534", "--clear-groups", "--")
    root = Path(tempfile.mkdtemp(prefix="chronofleet-ro-"))  # not under pytest's folder, which nobody cannot enter
    try:
        readonly = root / "data"
        figure1 = str(MAPS / "figure1.yaml")
        store = Store(readonly, load_map(figure1), 1.0)  # a folder that holds state, made by its owner
        store.set_meta(epoch=1.0, map="figure1", step_seconds=1.0)
        store.close()
        saved = {p.name: p.read_bytes() for p in readonly.iterdir()}
        for folder in (root, readonly):
            folder.chmod(0o555)
        one_line_error(coordinator("--map", figure1, "--data", str(readonly), prefix=prefix),
                       f"data folder {readonly}: cannot write in it (Permission denied)")
        one_line_error(coordinator("--map", figure1, "--data", str(readonly / "new"), prefix=prefix),
                       "cannot create or reach it (Permission denied")
        assert {p.name: p.read_bytes() for p in readonly.iterdir()} == saved
    finally:
        for folder in (root, root / "data"):
            folder.chmod(0o755)
        shutil.rmtree(root)


def test_coordinator_endpoint_problems_write_nothing(tmp_path):
    """A port in use, or no router at --connect: one line naming the endpoint and the option that
    changes it, and the data folder is not even made (it is opened once the session is up)."""
    figure1 = str(MAPS / "figure1.yaml")
    data = tmp_path / "data"
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        endpoint = f"tcp/127.0.0.1:{taken.getsockname()[1]}"
        one_line_error(coordinator("--map", figure1, "--listen", endpoint, "--data", str(data)),
                       f"cannot listen on {endpoint}: the address is already in use", "choose another endpoint with --listen")
    nobody_there = free_endpoint()
    one_line_error(coordinator("--map", figure1, "--connect", nobody_there, "--data", str(data)),
                   f"cannot reach a Zenoh router at {nobody_there}", "--connect")
    assert not data.exists(), "a start that failed on its endpoint must not have made the data folder"


def test_coordinator_option_mistakes(tmp_path):
    figure1 = str(MAPS / "figure1.yaml")
    one_line_error(coordinator("--map", figure1, "--reset-state"), "--reset-state needs --data")
    one_line_error(coordinator("--map", figure1, "--step-seconds", "0"), "--step-seconds must be a positive")
    one_line_error(coordinator("--map", figure1, "--retry-backoff", "0"), "--retry-backoff must be at least 1, got 0")
    one_line_error(coordinator("--map", figure1, "--detour-limit", "0.5"), "--detour-limit must be 0 (no limit) or at least 1")
    one_line_error(coordinator("--map", figure1, "--detour-limit", "-1"), "--detour-limit must be at least 0, got -1")
    one_line_error(coordinator("--map", figure1, "--listen", "nowhere"), "--listen nowhere: Endpoints must be of the form")
    one_line_error(coordinator("--map", figure1, "--config", str(tmp_path / "none.json5")),
                   f"--config {tmp_path / 'none.json5'}", "No such file")


def test_an_internal_error_is_not_taken_for_bad_input(monkeypatch):
    """Only named errors are input problems: a ValueError from a bug in plan or coordinator keeps
    its traceback instead of passing for a one-line usage error."""
    from chronofleet.coordinator import cli, daemon

    def bug(args):
        raise ValueError("a bug, not the user's input")

    monkeypatch.setattr(daemon, "run_from_args", bug)
    with pytest.raises(ValueError, match="a bug"):
        cli.main(["coordinator", "--map", "x.yaml"])
    monkeypatch.setattr(cli, "cmd_plan", bug)
    with pytest.raises(ValueError, match="a bug"):
        cli.main(["plan", "--map", "x.yaml", "--random", "1"])


def pocket_files(tmp_path: Path) -> tuple[Path, Path]:
    """tests/test_reservation_dijkstra.pocket_problem as files: no robot order plans both."""
    grid_map = tmp_path / "pocket.map"
    grid_map.write_text("type octile\nheight 2\nwidth 4\nmap\n....\n.@.@\n")
    tasks = tmp_path / "tasks.json"
    tasks.write_text(json.dumps([{"id": "0", "start": "2,1", "goal": "0,0"}, {"id": "1", "start": "1,0", "goal": "2,0"}]))
    return grid_map, tasks


def test_plan_completes_what_the_papers_method_leaves_unless_told_not_to(tmp_path):
    grid_map, tasks = pocket_files(tmp_path)
    out = tmp_path / "plan.json"
    full = chronofleet("plan", "--map", str(grid_map), "--tasks", str(tasks), "--out", str(out))
    assert full.returncode == 0, full.stdout + full.stderr
    assert "solved 2/2 robots" in full.stdout
    assert chronofleet("audit", str(out), "--map", str(grid_map)).returncode == 0
    paper = chronofleet("plan", "--map", str(grid_map), "--tasks", str(tasks), "--no-completion")
    assert paper.returncode == 3
    assert "solved 1/2 robots" in paper.stdout and "unplanned robot" in paper.stdout


def test_plan_with_lacam_and_its_options(tmp_path):
    grid_map, tasks = pocket_files(tmp_path)
    out = tmp_path / "plan.json"
    result = chronofleet("plan", "--map", str(grid_map), "--tasks", str(tasks), "--planner", "lacam",
                         "--refine", "0", "--gap", "1", "--time-limit", "20", "--out", str(out))
    assert result.returncode == 0, result.stdout + result.stderr
    assert json.loads(out.read_text())["stats"]["gap"] == 1
    assert chronofleet("audit", str(out), "--map", str(grid_map)).returncode == 0


def test_robots_failing_for_one_reason_are_one_line(tmp_path):
    """Swapping the ends of a corridor has no joint plan: lacam says so once, for both robots."""
    line = tmp_path / "line.map"
    line.write_text("type octile\nheight 1\nwidth 3\nmap\n...\n")
    tasks = tmp_path / "tasks.json"
    tasks.write_text(json.dumps([{"id": "a", "start": "0,0", "goal": "2,0"}, {"id": "b", "start": "2,0", "goal": "0,0"}]))
    result = chronofleet("plan", "--map", str(line), "--tasks", str(tasks), "--planner", "lacam")
    assert result.returncode == 3
    lines = [x for x in result.stdout.splitlines() if "unplanned" in x]
    assert len(lines) == 1 and lines[0].startswith("  2 unplanned robots (a, b): no joint plan exists")


@pytest.mark.parametrize("options, message", [
    (["--planner", "cbs", "--refine", "2"], "--refine does not apply to planner cbs (only to lacam)"),
    (["--planner", "whca", "--no-completion"], "--no-completion does not apply to planner whca"),
    (["--planner", "prioritized", "--gap", "1"], "--gap does not apply to planner prioritized"),
    (["--time-limit", "0"], "--time-limit must be a positive number of seconds"),
    (["--planner", "lacam", "--refine", "-1"], "--refine must be >= 0 seconds"),
])
def test_plan_options_that_do_not_apply_are_one_line_and_exit_2(tmp_path, options, message):
    grid_map, tasks = pocket_files(tmp_path)
    result = chronofleet("plan", "--map", str(grid_map), "--tasks", str(tasks), *options)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [f"chronofleet plan: error: {result.stderr.split('error: ', 1)[1].strip()}"]
    assert message in result.stderr


def test_a_long_plan_shows_its_time_against_the_limit():
    """`plan --planner cbs` used to be a minute of silence: past a couple of seconds, the time
    spent of --time-limit is shown on stderr (lines here, a bar on a terminal); stdout keeps the result."""
    slow = chronofleet("plan", "--map", str(MAPS / "room-32-32-4.map"), "--random", "40", "--seed", "1",
                       "--planner", "cbs", "--time-limit", "3")
    lines = [line for line in slow.stderr.splitlines() if line.startswith("planning: ")]
    assert lines and lines[-1].startswith("planning: 3/3 s of --time-limit: 40 robot(s), cbs"), slow.stderr
    assert "planning:" not in slow.stdout and "planner cbs on room-32-32-4" in slow.stdout
    # that quick work shows nothing is tests/test_progress.py's (here it would depend on the machine's load)
