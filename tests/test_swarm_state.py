"""``chronofleet swarm --state DIR``: robots keep their physical positions across kills.

First the pieces without a network (the simulated driver's moves under way, the order of
recording and reporting, the files, the start-up layout at every point it can be interrupted),
then the command line on damaged folders, then the real thing: a coordinator and a swarm as
subprocesses on a free loopback port, the swarm killed with SIGKILL while its robots drive and
started again with the same command.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import pytest

import chronofleet.robot_client.swarm_state as swarm_state
from chronofleet.coordinator.local_fleet import FleetProcess, LocalFleet
from chronofleet.files.maps import load_map
from chronofleet.robot_client import PlanFollower, SimulatedDriver
from chronofleet.robot_client.driver import StoppingPoint
from chronofleet.robot_client.swarm import choose_starts, place_robots
from chronofleet.robot_client.swarm_state import (StateError, StateLock, StateRecorder, lay_out, read_state, read_state_file,
                                      state_document, worker_file, write_state_file)
from chronofleet.shared.graph import Graph
from chronofleet.shared.plan import is_edge_position, split_edge_position
from chronofleet.shared.protocol import Keys, RobotPlan
from tests.test_robot_client import corridor, wait_until

REPO = Path(__file__).resolve().parent.parent
SMALL = REPO / "maps" / "warehouse-small.yaml"


def with_a_long_lane() -> Graph:
    """a -> b is one step; b -> c is a lane of three steps."""
    g = Graph(name="lanes")
    for i, name in enumerate("abc"):
        g.add_node(name, float(i), 0.0)
    g.add_edge("a", "b", 1.0)
    g.add_edge("b", "c", 2.5)
    return g


def rest_of(position: str) -> str:
    """The node a robot reported at ``position`` stands on once stopped (a lane's end)."""
    return split_edge_position(position)[1] if is_edge_position(position) else position


# -- the simulated driver: a move is under way until the next step ------------------------

def test_a_commanded_move_is_under_way_until_the_position_is_next_read():
    driver = SimulatedDriver(corridor(), "0,0")
    driver.move_to("1,0")
    assert driver.stopping_point() == StoppingPoint("1,0", 0.0)  # where it is going ...
    assert driver._position == "0,0"                            # ... it has not left yet
    assert driver.position() == ("1,0", 0.0)                     # the next step: it is there
    driver.move_to("2,0")
    driver.stop()  # halted before the next step: that move is never made
    assert driver.position()[0] == "1,0" and driver.stopping_point().node == "1,0"


def test_a_robot_on_a_lane_stops_at_the_lanes_end_never_at_the_node_it_left():
    driver = SimulatedDriver(with_a_long_lane(), "b")
    driver.move_to("b->c")
    assert driver.stopping_point() == StoppingPoint("c", 0.0, lane="b->c")
    assert driver.position()[0] == "b->c"
    assert driver.stopping_point() == StoppingPoint("c", 0.0, lane="b->c")


@pytest.mark.parametrize("graph,start,path", [
    (corridor(), "0,0", ["0,0", "1,0", "1,0", "2,0", "3,0", "4,0"]),
    (with_a_long_lane(), "a", ["a", "b", "b->c", "b->c", "c"]),
])
def test_at_every_point_of_every_step_the_file_names_where_the_robot_stands(tmp_path, graph, start, path):
    """The worker's order -- record, then read, report and command -- checked at each moment a
    kill could fall: before the step's reports and after them (the command is under way)."""
    driver = SimulatedDriver(graph, start)
    follower = PlanFollower("r", driver)
    follower.offer(RobotPlan.from_path("r", "t1", 1, 10, path, epoch=0.0, step_seconds=0.1))
    recorder = StateRecorder(tmp_path / "worker-0.json", graph.name, 0, {"r": driver})
    stood = None
    for step in range(10, 10 + len(path) + 2):
        recorder.record(step)
        on_disk = read_state_file(recorder.path, graph)["r"].node
        if stood is not None:  # killed before this step's report: it stands where the file says
            assert on_disk in (stood, rest_of(path[min(step - 10, len(path) - 1)]))
        report = follower.step(step)
        assert report is not None
        stood = rest_of(report.position)
        assert on_disk == stood  # what it reported was on disk first; killed now, it is there
    assert stood == path[-1] and follower.track.path(10, 10 + len(path) - 1) == path


# -- the files ------------------------------------------------------------------------------

def test_a_write_that_fails_is_a_state_error_naming_the_file(tmp_path):
    recorder = StateRecorder(tmp_path / "gone" / "worker-0.json", "corridor", 0, {"r": SimulatedDriver(corridor(), "0,0")})
    with pytest.raises(StateError, match=r"cannot write state file .*worker-0.json: No such file or directory"):
        recorder.record(1)


def test_a_state_file_round_trips(tmp_path):
    graph = with_a_long_lane()
    robots = {"r1": StoppingPoint("a", 90.0), "r2": StoppingPoint("c", 0.0, lane="b->c"), "r3": StoppingPoint("b", None)}
    write_state_file(worker_file(tmp_path, 0), state_document(graph.name, robots, 0, 42))
    assert not list(tmp_path.glob("*.tmp"))
    state = read_state(tmp_path, graph)
    assert state.robots == robots
    doc = json.loads(worker_file(tmp_path, 0).read_text())
    assert doc["format"] == "chronofleet-swarm-state" and doc["step"] == 42 and doc["robots"]["r2"]["lane"] == "b->c"


@pytest.mark.parametrize("content,message", [
    ("{not json", "not valid JSON"),
    ("", "not valid JSON"),
    ('{"format": "chronofleet-plan", "version": 1}', "not a swarm state file"),
    ('{"format": "chronofleet-swarm-state", "version": 2, "map": "corridor", "robots": {}}', "version 2"),
    ('{"format": "chronofleet-swarm-state", "version": 1, "map": "other", "robots": {}}', "written for map 'other'"),
    ('{"format": "chronofleet-swarm-state", "version": 1, "map": "corridor", "robots": {"r1": {"node": "9,9"}}}',
     "robot r1: node '9,9' is not on map 'corridor'"),
    ('{"format": "chronofleet-swarm-state", "version": 1, "map": "corridor", "robots": {"r1": {"node": "0,0", '
     '"speed": 3}}}', "unknown field(s) speed"),
    ('{"format": "chronofleet-swarm-state", "version": 1, "map": "corridor", "robots": {"r*": {"node": "0,0"}}}',
     "robot id"),
    ('{"format": "chronofleet-swarm-state", "version": 1, "map": "corridor", "robots": {"r1": {"node": "0,0", '
     '"heading": "north"}}}', "heading 'north'"),
])
def test_a_damaged_state_file_is_refused_with_its_name_and_what_is_wrong(tmp_path, content, message):
    path = worker_file(tmp_path, 0)
    path.write_text(content)
    with pytest.raises(StateError) as err:
        read_state(tmp_path, corridor())
    assert str(path) in str(err.value) and message in str(err.value) and "--reset-state" in str(err.value)
    assert "\n" not in str(err.value)


def test_files_that_disagree_are_refused(tmp_path):
    graph = corridor()
    write_state_file(worker_file(tmp_path, 0), state_document(graph.name, {"r1": StoppingPoint("0,0", None)}, 0, 1))
    write_state_file(worker_file(tmp_path, 1), state_document(graph.name, {"r2": StoppingPoint("0,0", None)}, 1, 1))
    with pytest.raises(StateError, match="robots r1 and r2 are both on node 0,0"):
        read_state(tmp_path, graph)
    write_state_file(worker_file(tmp_path, 1), state_document(graph.name, {"r1": StoppingPoint("1,0", None)}, 1, 1))
    with pytest.raises(StateError, match="robot r1 is on 0,0 in worker-0.json but on 1,0 in worker-1.json"):
        read_state(tmp_path, graph)


def test_a_new_layout_loses_no_record_wherever_it_is_interrupted(tmp_path, monkeypatch):
    """Six robots in two files become r0..r4 and a new r6 in three processes: r2 and r4 move to
    another file, r5 is no longer run (parked).  Interrupted at any write or removal, every
    stored record is still in some file, and no robot is in two files at two places."""
    graph = corridor(8)
    at = {f"r{i}": StoppingPoint(f"{i},0", 0.0) for i in range(6)}
    old = [{r: at[r] for r in ("r0", "r1", "r2")}, {r: at[r] for r in ("r3", "r4", "r5")}]
    new = [{r: at[r] for r in ("r0", "r1")}, {r: at[r] for r in ("r2", "r3")},
           {"r4": at["r4"], "r6": StoppingPoint("7,0", None)}]
    everyone = {**at, "r6": new[2]["r6"]}

    def fresh_folder(name: str) -> Path:
        folder = tmp_path / name
        folder.mkdir()
        for i, part in enumerate(old):
            write_state_file(worker_file(folder, i), state_document(graph.name, part, i, 7))
        return folder

    real_write, real_unlink = swarm_state.write_state_file, Path.unlink
    interrupted_at = 0
    while True:
        folder = fresh_folder(f"try{interrupted_at}")
        done = [0]

        def counted(action):
            def wrapper(*args, **kwargs):
                if done[0] == interrupted_at:
                    raise KeyboardInterrupt  # the process dies here
                done[0] += 1
                return action(*args, **kwargs)
            return wrapper

        monkeypatch.setattr(swarm_state, "write_state_file", counted(real_write))
        monkeypatch.setattr(Path, "unlink", counted(real_unlink))
        try:
            lay_out(read_state(folder, graph), graph.name, new)
            finished = True
        except KeyboardInterrupt:
            finished = False
        monkeypatch.setattr(swarm_state, "write_state_file", real_write)
        monkeypatch.setattr(Path, "unlink", real_unlink)
        after = read_state(folder, graph).robots
        assert {rid: p for rid, p in after.items() if rid != "r6"} == at, interrupted_at
        if finished:
            break
        interrupted_at += 1
    assert interrupted_at == 5  # pass 1: worker-1, worker-2, parked.json; pass 2: worker-0, worker-1
    assert read_state(folder, graph).robots == everyone
    assert {p.name for p in folder.iterdir()} == {"worker-0.json", "worker-1.json", "worker-2.json", "parked.json"}
    assert [set(read_state_file(worker_file(folder, i), graph)) for i in range(3)] == [set(part) for part in new]
    assert set(read_state_file(folder / "parked.json", graph)) == {"r5"}


def test_stored_robots_start_where_they_stand_and_fresh_ones_avoid_them():
    graph = corridor(4)
    stored = {"r1": StoppingPoint("0,0", 90.0), "r3": StoppingPoint("2,0", None)}  # r3 is not in this swarm
    for seed in range(20):
        args = argparse.Namespace(starts="random", seed=seed)
        places = place_robots(graph, ["r0", "r1", "r2"], args, stored)
        assert places["r1"] == stored["r1"]
        assert {places["r0"].node, places["r2"].node} == {"1,0", "3,0"}  # the only free nodes
    assert place_robots(graph, ["r0"], argparse.Namespace(starts="random", seed=3), {}) == \
        {"r0": StoppingPoint(choose_starts(graph, 1, "random", 3)[0], None)}  # as without a state
    with pytest.raises(ValueError, match="has 2 free nodes: too few for 3 robots"):
        place_robots(graph, ["r0", "r2", "r4"], argparse.Namespace(starts="random", seed=0), stored)


def test_two_swarms_cannot_use_one_folder(tmp_path):
    running = StateLock(tmp_path / "state")
    running.shared()
    starting = StateLock(tmp_path / "state")
    try:
        with pytest.raises(StateError, match="in use by another chronofleet swarm"):
            starting.exclusive(wait=0.3)
        running.close()  # its processes ended
        starting.exclusive(wait=0.3)
    finally:
        starting.close()


# -- the command line on damaged folders (no coordinator needed: the state is read first) ----

def swarm_command(state: Path, *extra: str, endpoint: str = "tcp/127.0.0.1:9") -> list[str]:
    return [sys.executable, "-m", "chronofleet.coordinator.cli", "swarm", "--map", str(SMALL), "--count", "4",
            "--processes", "2", "--connect", endpoint, "--state", str(state), *extra]


@pytest.mark.slow
def test_a_corrupt_state_is_one_line_and_exit_2_and_reset_state_moves_it_aside(tmp_path):
    state = tmp_path / "state"
    state.mkdir()
    (state / "worker-1.json").write_text('{"format": "chronofleet-swarm-state", "version": 1, "map": "warehouse-sm')
    result = subprocess.run(swarm_command(state, "--announce-timeout", "1"), cwd=REPO, capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 2, result.stdout + result.stderr
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr
    assert result.stderr.startswith(f"chronofleet swarm: error: state file {state / 'worker-1.json'}: not valid JSON")
    assert not list(state.glob("worker-0.json"))  # nothing was started, nothing written

    result = subprocess.run(swarm_command(state, "--announce-timeout", "1", "--reset-state"), cwd=REPO,
                            capture_output=True, text=True, timeout=60)
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("state.reset-")]
    assert len(aside) == 1 and (aside[0] / "worker-1.json").read_text().endswith('"warehouse-sm')  # kept as it was
    assert f"state folder {state} moved aside to {aside[0]}" in result.stdout
    fresh = read_state(state, load_map(SMALL)).robots
    assert sorted(fresh) == ["r0", "r1", "r2", "r3"]  # placed, even though no coordinator answered
    assert result.returncode == 2 and "cannot reach a Zenoh router" in result.stderr  # port 9: nobody there

    (state / "worker-0.json").unlink()
    (state / "worker-0.json").mkdir()  # a file that cannot be read at all
    result = subprocess.run(swarm_command(state, "--announce-timeout", "1"), cwd=REPO, capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 2 and result.stderr.count("\n") == 1
    assert f"state file {state / 'worker-0.json'}: cannot be read: Is a directory" in result.stderr


# -- the real thing: kill -9 and restart ----------------------------------------------------

class ProgressLog:
    """The newest progress message of every robot, gathered by a callback that never blocks."""

    def __init__(self, session, keys: Keys):
        self.latest: dict[str, dict] = {}
        self.first_after: dict[str, dict] = {}
        self.since = float("inf")
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(keys.all_robots("progress"), self._on_sample)

    def _on_sample(self, sample) -> None:
        doc = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
        with self._lock:
            self.latest[doc["robot"]] = doc
            if time.time() > self.since:
                self.first_after.setdefault(doc["robot"], doc)

    def snapshot(self) -> dict[str, dict]:
        with self._lock:
            return dict(self.latest)

    def firsts(self) -> dict[str, dict]:
        with self._lock:
            return dict(self.first_after)

    def restart_watch(self) -> None:
        with self._lock:
            self.first_after.clear()
            self.since = time.time()

    def close(self) -> None:
        self._sub.undeclare()


def status_of(session, keys: Keys) -> dict | None:
    for reply in session.get(keys.status, timeout=1.0):
        if reply.ok is not None:
            return msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
    return None


@pytest.mark.slow
def test_a_swarm_killed_mid_run_comes_back_exactly_where_its_robots_stood(tmp_path):
    fleet, count, step = "state", 6, 0.2
    keys = Keys(fleet)
    graph = load_map(SMALL)
    state = tmp_path / "state"
    local = LocalFleet(SMALL, tmp_path, fleet=fleet, step_seconds=step)
    local.start_coordinator("--lead-steps", "3")
    session = swarm = progress = None
    logs = []

    def start_swarm() -> FleetProcess:
        started = local.start_swarm(count, "--processes", "2", "--state", str(state), "--seed", "5",
                                    "--log-level", "info",
                                    start_new_session=True)  # its own process group: one killpg kills all of it
        logs.append(local.folder / f"swarm-{len(logs)}.log")
        return started

    try:
        session = local.session(20)
        progress = ProgressLog(session, keys)
        swarm = start_swarm()
        robots = wait_until(lambda: (lambda s: s if s and len(s["robots"]) == count else None)(status_of(session, keys)),
                            30, "every robot to announce")["robots"]
        held = {r["node"] for r in robots.values()}
        goals = sorted(set(graph.nodes) - held)[::17][:count]
        for i, goal in enumerate(goals):
            session.put(keys.tasks, json.dumps({"id": f"t{i}", "goal": goal}))
        moving = lambda: sum(1 for p in progress.snapshot().values() if p["state"] == "driving") >= count // 2
        wait_until(moving, 20, "the robots to drive")
        time.sleep(0.6)  # a few steps under way

        for kill in ("the whole swarm", "only its parent"):
            clock = status_of(session, keys)
            epoch, seconds = clock["epoch"], clock["step_seconds"]

            def mid_step() -> dict[str, dict] | None:
                """Every robot has reported the same step, and its second half has not begun."""
                latest = progress.snapshot()
                steps = {p["step"] for p in latest.values()}
                if len(latest) == count and len(steps) == 1:
                    (s,) = steps
                    if time.time() < epoch + (s + 0.5) * seconds:
                        return latest
                return None

            wait_until(mid_step, 10, "a moment between two steps")
            if kill == "the whole swarm":
                swarm.kill()  # SIGKILL to its process group: parent and workers at once, as a crashed host
            else:
                swarm.send_signal(signal.SIGKILL)  # its workers notice within a step and stop the robots
            swarm.wait(timeout=10)
            gone = StateLock(state)
            gone.exclusive(wait=20)  # the killed swarm's processes have all ended
            stored = read_state(state, graph).robots
            gone.close()
            last = progress.snapshot()
            progress.restart_watch()
            # each robot is stored where it last said it was (a lane's end, had it been on one)
            assert {rid: p.node for rid, p in stored.items()} == \
                {rid: rest_of(p["position"]) for rid, p in last.items()}, (stored, last)
            assert any(p["state"] == "driving" for p in last.values())  # killed while moving
            status = status_of(session, keys)["robots"]
            assert {rid: r["node"] for rid, r in status.items()} == {rid: p.node for rid, p in stored.items()}
            # started again at once, before the coordinator strands anybody: a robot that says
            # where it stands is taken at its word, even on a node other robots' plans pass later
            swarm = start_swarm()  # the same command
            firsts = wait_until(lambda: (lambda f: f if len(f) == count else None)(progress.firsts()), 40,
                                "every robot to report again")
            # the first report after the restart is from the node it announced on: the stored one
            assert {rid: p["position"] for rid, p in firsts.items()} == {rid: p.node for rid, p in stored.items()}
            assert all(p["step"] > last[rid]["step"] for rid, p in firsts.items())
            log = logs[-1].read_text()
            for rid, p in stored.items():
                assert f'"event": "announced", "component": "swarm", "worker": {int(rid[1:]) // 3}, "robot": "{rid}", ' \
                       f'"node": "{p.node}"' in log, log
            assert f"state {state}: {count} robot(s) where they stood, 0 on fresh starts" in log
            if kill == "the whole swarm":
                wait_until(moving, 20, "the robots to drive again")
                time.sleep(0.6)

        # the folder goes away under the running swarm: its processes stop (robots where they
        # were last recorded) and it says why, rather than drive on with nothing on disk
        state.rename(tmp_path / "state-gone")
        held = {p["position"] for p in progress.snapshot().values()}
        for i, goal in enumerate(sorted(set(graph.nodes) - held)[5::23][:count]):
            session.put(keys.tasks, json.dumps({"id": f"u{i}", "goal": goal}))
        assert swarm.wait(timeout=30) == 2
        for i in (0, 1):
            assert f"chronofleet swarm: error: process {i}: cannot write state file {worker_file(state, i)}: " \
                   f"No such file or directory" in logs[-1].read_text()
    finally:
        if progress is not None:
            progress.close()
        if swarm is not None and swarm.poll() is None:
            os.killpg(swarm.pid, signal.SIGTERM)
            try:
                swarm.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(swarm.pid, signal.SIGKILL)
        if session is not None:
            session.close()
        local.stop()
