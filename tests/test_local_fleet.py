"""The local fleet harness (coordinator/local_fleet.py) that the demo, the benchmarks and the
end-to-end tests start their processes with: ready means answering, a process that cannot start
says why, stopping leaves nothing running, and a process is killed, started again, paused and
resumed (with its process group) as the crash tests need."""

from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path

import pytest

from chronofleet.coordinator.local_fleet import FleetProcess, FleetProcessError, LocalFleet

REPO = Path(__file__).resolve().parent.parent
MAP = REPO / "maps" / "warehouse-small.yaml"


def test_a_coordinator_answers_once_ready_and_stops_cleanly_on_sigterm(tmp_path):
    with LocalFleet(MAP, tmp_path, fleet="harness", step_seconds=0.1) as fleet:
        daemon = fleet.start_coordinator("--log-level", "info")
        with fleet.session(timeout=30) as session:
            status = fleet.wait_ready(session)
        assert status["robots"] == {} and status["step"] >= 0
    assert daemon.returncode == 0, fleet.log(daemon)  # SIGTERM is a clean shutdown, not a kill
    assert (tmp_path / "coordinator.log").read_text() == fleet.log(daemon) != ""


def test_a_coordinator_that_cannot_start_is_reported_with_its_own_words(tmp_path):
    with LocalFleet(tmp_path / "no-such-map.yaml", tmp_path) as fleet:
        fleet.start_coordinator()
        with pytest.raises(FleetProcessError, match="the coordinator exited with status 2") as failure:
            fleet.session(timeout=30)
    assert "no-such-map.yaml: no such file" in str(failure.value)


def test_a_killed_coordinator_starts_again_with_the_same_command_and_a_log_of_its_own(tmp_path):
    with LocalFleet(MAP, tmp_path, fleet="harness", step_seconds=0.1) as fleet:
        daemon = fleet.start_coordinator("--data", str(tmp_path / "data"))
        assert daemon.wait_event("serving")["listening_on"] == fleet.endpoint
        first_pid = daemon.pid
        assert daemon.kill() == -signal.SIGKILL
        daemon.start()
        restored = daemon.wait_event("restored")  # only a second start on the same data folder says so
        assert restored["tasks"] == 0 and daemon.pid != first_pid
        assert daemon.wait_event("serving")["ts"] >= restored["ts"]  # this start's serving, not the first's
        assert daemon.log_path == tmp_path / "coordinator-1.log"
        assert daemon.stop(sig=signal.SIGINT) == 0, daemon.output()
    assert [(i.number, i.log, i.ended_by, i.exit_code) for i in daemon.incarnations] == [
        (0, "coordinator.log", "killed", -signal.SIGKILL), (1, "coordinator-1.log", "stopped", 0)]
    assert "restored" not in (tmp_path / "coordinator.log").read_text()


def process_state(pid: int) -> str:
    """The kernel's one-letter state of ``pid`` (``T``: stopped by a signal)."""
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]


CHILD_AND_GRANDCHILD = """
import json, subprocess, sys, time
grandchild = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
print("not an event")
print(json.dumps({"event": "up", "grandchild": grandchild.pid}), flush=True)
time.sleep(60)
"""


def test_pause_and_kill_reach_the_whole_process_group(tmp_path):
    proc = FleetProcess("pair", [sys.executable, "-c", CHILD_AND_GRANDCHILD], tmp_path, "pair.log",
                        dict(os.environ), start_new_session=True).start()
    try:
        grandchild = proc.wait_event("up", timeout=20)["grandchild"]
        assert [e["event"] for e in proc.events()] == ["unstructured", "up"]
        assert proc.events()[0]["text"] == "not an event"
        proc.pause()
        deadline = time.monotonic() + 5
        while {process_state(proc.pid), process_state(grandchild)} != {"T"} and time.monotonic() < deadline:
            time.sleep(0.01)
        assert (process_state(proc.pid), process_state(grandchild)) == ("T", "T")
        proc.resume()
        deadline = time.monotonic() + 5
        while "T" in {process_state(proc.pid), process_state(grandchild)} and time.monotonic() < deadline:
            time.sleep(0.01)
        assert "T" not in (process_state(proc.pid), process_state(grandchild))
        assert proc.kill() == -signal.SIGKILL
        deadline = time.monotonic() + 5
        while Path(f"/proc/{grandchild}").exists() and process_state(grandchild) != "Z" \
                and time.monotonic() < deadline:  # a zombie until init reaps it
            time.sleep(0.01)
        assert not Path(f"/proc/{grandchild}").exists() or process_state(grandchild) == "Z"
    finally:
        proc.stop(timeout=5)


def test_a_process_that_ends_by_itself_is_noticed_once_and_fails_a_wait_at_once(tmp_path):
    proc = FleetProcess("short", [sys.executable, "-c", "print('bye'); raise SystemExit(3)"], tmp_path,
                        "short-{n:02d}.log", dict(os.environ)).start()
    began = time.monotonic()
    with pytest.raises(FleetProcessError, match=r"short exited with status 3 before it logged serving") as failure:
        proc.wait_event("serving", timeout=30)
    assert time.monotonic() - began < 10 and "bye" in str(failure.value)
    assert proc.noticed_exit() and not proc.noticed_exit()
    assert proc.stop() == 3
    proc.start()
    assert proc.wait(timeout=30) == 3
    assert proc.stop() == 3  # ended before it was asked to: it exited, nobody stopped it
    assert [(i.log, i.ended_by, i.exit_code) for i in proc.incarnations] == [
        ("short-00.log", "exited", 3), ("short-01.log", "exited", 3)]
