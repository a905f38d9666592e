"""The coordinator's data folder: real files, damaged for real, and what the store says of them.

The saved states are made by real processes: one that saves a fleet's records over a dozen commits
and then dies with ``os._exit`` (no close, no checkpoint: nearly everything is still in the WAL, as
after ``kill -9``), and one that closes cleanly (everything checkpointed into the database).  Each
test damages a copy as a disk, an operator or a bad backup would, and checks that the store
refuses it in one line naming the file and the way out, and leaves every file as it was.  The
last test does the same to a real coordinator killed with SIGKILL.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import typing
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable

import pytest

from chronofleet.coordinator.store import (DB_NAME, GENERATION_NAME, SHM_NAME, WAL_NAME, DamagedState, GenerationFile,
                               StateMismatch, Store, StoreError, check_record, conforms)
from chronofleet.files.maps import load_map
from chronofleet.shared.fleet import RobotRecord, TaskRecord
from tests.test_daemon import Client, local_fleet, wait_until

REPO = Path(__file__).resolve().parent.parent
MAP = REPO / "maps" / "figure1.yaml"
GRAPH = load_map(MAP)
STEP = 0.1
ROBOTS = {"r1": "B", "r2": "L"}
GOALS = ["P", "R", "G", "J", "E", "N"]
TASKS = 12

WRITER = """
import os, sys
from chronofleet.coordinator.store import Store
from chronofleet.files.maps import load_map
from chronofleet.shared.fleet import Fleet
from chronofleet.shared.protocol import TaskRequest

data, ending = sys.argv[1], sys.argv[2]
graph = load_map({map!r})
store = Store(data, graph, {step!r})
store.set_meta(epoch=1000.0, map=graph.name, step_seconds={step!r})
fleet = Fleet(graph)
for robot, node in {robots!r}.items():
    assert fleet.announce(robot, node, None, 0).ok
assert fleet.submit(TaskRequest(id="off-map", goal="nowhere"), 0)[0].state == "rejected"  # kept, goal and all
store.save(fleet)
for i in range({tasks!r}):
    fleet.submit(TaskRequest(id=f"t{{i}}", goal={goals!r}[i % {n_goals!r}]), i)
    fleet.assign(i, 1000.0, {step!r})
    store.save(fleet)
print(store.generation)
if ending == "crash":
    os._exit(0)  # as after kill -9: no close, no checkpoint
store.close()
""".format(map=str(MAP), step=STEP, robots=ROBOTS, tasks=TASKS, goals=GOALS, n_goals=len(GOALS))


def write_state(folder: Path, ending: str) -> int:
    """Save a fleet into ``folder`` in a process of its own; the number of its last commit."""
    result = subprocess.run([sys.executable, "-c", WRITER, str(folder), ending], cwd=REPO,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    return int(result.stdout)


@pytest.fixture(scope="module")
def saved_states(tmp_path_factory) -> dict[str, tuple[Path, int]]:
    """Two templates, made once: ``crashed`` (a WAL full of commits) and ``closed`` (no WAL)."""
    root = tmp_path_factory.mktemp("states")
    states = {}
    for ending in ("crash", "close"):
        folder = root / ending
        states[ending] = (folder, write_state(folder, ending))
    return states


@pytest.fixture
def crashed(saved_states, tmp_path) -> tuple[Path, int]:
    template, generation = saved_states["crash"]
    assert (template / WAL_NAME).stat().st_size > 0
    return Path(shutil.copytree(template, tmp_path / "data")), generation


@pytest.fixture
def closed(saved_states, tmp_path) -> tuple[Path, int]:
    template, generation = saved_states["close"]
    assert not (template / WAL_NAME).exists()
    return Path(shutil.copytree(template, tmp_path / "data")), generation


def fingerprint(folder: Path) -> dict[str, str]:
    """Every file's hash, the -shm aside (an index SQLite rebuilds from the WAL on every open)."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name != SHM_NAME}


def open_store(folder: Path, **kw: Any) -> Store:
    return Store(folder, GRAPH, STEP, **kw)


def refused(folder: Path, *fragments: str, names: Path | None = None) -> DamagedState:
    """The store refuses ``folder`` in one line with every fragment, and changes no file."""
    before = fingerprint(folder)
    with pytest.raises(DamagedState) as info:
        open_store(folder)
    message = str(info.value)
    assert "\n" not in message
    for fragment in fragments + ("--reset-state", "deletes nothing"):
        assert fragment in message, f"{fragment!r} not in {message!r}"
    if names is not None:
        assert message.startswith(f"{names}: ") and info.value.path == names
    assert fingerprint(folder) == before, "the refused folder was changed"
    return info.value


# -- what is saved comes back ---------------------------------------------------------------

def test_a_new_folder_gets_a_generation_file_first_and_counts_every_commit(tmp_path: Path):
    folder = tmp_path / "new" / "data"
    store = open_store(folder)
    try:
        assert store.generation == 0 and store.meta() == {} and store.load() == ([], [])
        assert GenerationFile.read(folder / GENERATION_NAME) == 0
        store.set_meta(epoch=5.0, map=GRAPH.name, step_seconds=STEP)
        assert store.generation == 1 == GenerationFile.read(folder / GENERATION_NAME)
    finally:
        store.close()
    again = open_store(folder)
    try:
        assert again.generation == 1 and again.meta() == {"epoch": 5.0, "map": GRAPH.name, "step_seconds": STEP}
    finally:
        again.close()


@pytest.mark.parametrize("ending", ["crash", "close"])
def test_every_record_comes_back_after_a_crash_or_a_clean_close(saved_states, tmp_path: Path, ending: str):
    template, generation = saved_states[ending]
    folder = Path(shutil.copytree(template, tmp_path / "data"))
    store = open_store(folder)
    try:
        assert store.generation == generation == 2 + TASKS  # the meta, the robots, one per task
        robots, tasks = store.load()
        assert {r["id"]: r["node"] for r in robots} == ROBOTS
        assert sorted(t["id"] for t in tasks) == sorted([f"t{i}" for i in range(TASKS)] + ["off-map"])
        assert any(r["plan"] for r in robots)  # plans were saved too, and checked against the map
        # a rejected task keeps the off-map goal it was rejected for: that is no damage
        assert next(t for t in tasks if t["id"] == "off-map")["goal"] == "nowhere"
        assert store.load() == ([], []), "the records are handed out once"
    finally:
        store.close()


def test_killed_between_the_commit_and_the_generation_file_is_not_damage(crashed):
    """The last commit is in the database but the generation file still names the one before:
    nothing of that commit was published yet, so the state is whole."""
    folder, generation = crashed
    with open(folder / GENERATION_NAME, "r+b") as f:  # the slot of the last commit, two commits back
        f.seek((generation % 2) * GenerationFile.LINE_BYTES)
        f.write(GenerationFile.line(generation - 2))
    assert GenerationFile.read(folder / GENERATION_NAME) == generation - 1
    store = open_store(folder)
    try:
        assert store.generation == generation
    finally:
        store.close()


def test_a_generation_line_torn_by_a_crash_leaves_the_other(crashed):
    folder, generation = crashed
    with open(folder / GENERATION_NAME, "r+b") as f:
        f.seek((generation % 2) * GenerationFile.LINE_BYTES + 30)
        f.write(b"\x00\x00\x00")
    assert GenerationFile.read(folder / GENERATION_NAME) == generation - 1
    open_store(folder).close()


# -- damaged files: refused in one line, every file kept ------------------------------------

def test_a_missing_wal_is_refused(crashed):
    folder, generation = crashed
    (folder / WAL_NAME).unlink()
    refused(folder, "missing", f"holds commit 0 of the {generation}", names=folder / WAL_NAME)


def test_a_wal_cut_in_half_is_refused(crashed):
    """SQLite alone would restore the older state the first half holds (finished tasks again)."""
    folder, generation = crashed
    wal = folder / WAL_NAME
    os.truncate(wal, wal.stat().st_size // 2)
    error = refused(folder, "ends before the last commits", names=wal)
    assert f"of the {generation} that {GENERATION_NAME} records" in error.problem


def test_a_wal_of_garbage_is_refused(crashed):
    folder, _ = crashed
    wal = folder / WAL_NAME
    wal.write_bytes(os.urandom(wal.stat().st_size))
    refused(folder, "not a SQLite WAL", names=wal)


def test_a_missing_generation_file_is_refused(crashed):
    folder, _ = crashed
    (folder / GENERATION_NAME).unlink()
    refused(folder, "missing", "cannot be checked for lost commits", names=folder / GENERATION_NAME)


def test_a_generation_file_of_garbage_is_refused(crashed):
    folder, _ = crashed
    (folder / GENERATION_NAME).write_bytes(os.urandom(2 * GenerationFile.LINE_BYTES))
    refused(folder, "neither of its two lines is intact", names=folder / GENERATION_NAME)


def test_a_generation_file_from_an_older_copy_is_refused(closed):
    folder, generation = closed
    (folder / GENERATION_NAME).write_bytes(GenerationFile.line(4) + GenerationFile.line(3))
    refused(folder, "records commit 4", f"holds commit {generation}", "older copy", names=folder / GENERATION_NAME)


def test_a_missing_database_is_refused(crashed):
    folder, generation = crashed
    (folder / DB_NAME).unlink()
    refused(folder, f"missing, while {GENERATION_NAME} records {generation}", names=folder / DB_NAME)


def test_an_empty_database_is_refused(closed):
    folder, _ = closed
    (folder / DB_NAME).write_bytes(b"")
    refused(folder, "empty", names=folder / DB_NAME)


def test_a_database_cut_in_half_is_refused(closed):
    folder, _ = closed
    db = folder / DB_NAME
    os.truncate(db, db.stat().st_size // 2)
    refused(folder, "malformed", names=db)


def test_a_database_of_garbage_is_refused(closed):
    folder, _ = closed
    db = folder / DB_NAME
    db.write_bytes(os.urandom(db.stat().st_size))
    refused(folder, "not a database", names=db)


# -- bad records: refused in one line naming the record -------------------------------------

def edit_record(folder: Path, table: str, key: str, change: Callable[[dict[str, Any]], None]) -> None:
    """Change one saved document with plain SQLite (the generation is left as it was)."""
    db = sqlite3.connect(folder / DB_NAME)
    try:
        (text,) = db.execute(f"SELECT doc FROM {table} WHERE id = ?", (key,)).fetchone()
        doc = json.loads(text)
        change(doc)
        db.execute(f"UPDATE {table} SET doc = ? WHERE id = ?", (json.dumps(doc), key))
        db.commit()
    finally:
        db.close()


@pytest.mark.parametrize("table, key, change, fragments", [
    ("robots", "r1", lambda d: d.update(node="Z9"), ["robot 'r1'", "node 'Z9' is not a node of map 'figure1'"]),
    ("robots", "r2", lambda d: d.update(colour="red"), ["robot 'r2'", "unknown field 'colour'"]),
    ("robots", "r1", lambda d: d.update(pace="fast"), ["robot 'r1'", "field 'pace' must be float, got 'fast'"]),
    ("robots", "r1", lambda d: d.update(alive=1), ["robot 'r1'", "field 'alive' must be bool"]),
    ("robots", "r1", lambda d: d.update(plan=["B", "B->R"]), ["robot 'r1'", "plan[1] 'B->R' is not a lane"]),
    ("robots", "r1", lambda d: d.update(plan=["B", 7]), ["robot 'r1'", "field 'plan' must be list[str]"]),
    ("robots", "r2", lambda d: d.update(id="r3"), ["robot 'r2'", "names itself 'r3'"]),
    ("tasks", "t3", lambda d: d.update(goal="nowhere"), ["task 't3'", "goal 'nowhere' is not a node"]),
    ("tasks", "t3", lambda d: d.pop("goal"), ["task 't3'", "missing field 'goal'"]),
    ("tasks", "t3", lambda d: d.update(state="lost"), ["task 't3'", "state 'lost' is none of"]),
    ("tasks", "t3", lambda d: d.update(priority=None), ["task 't3'", "field 'priority' must be int, got None"]),
    ("robots", "r1", lambda d: d["reservation"].update(path=["99,99"], first_step=0),
     ["robot 'r1'", "reservation: path[0] '99,99' is not a node or lane"]),
    ("robots", "r1", lambda d: d["reservation"].update(held=[["0,0"]]), ["robot 'r1'", "reservation: held must be"]),
    ("robots", "r1", lambda d: d.update(id="r*"), ["robot 'r1'", "id 'r*' is not a valid id"]),
])
def test_a_record_that_does_not_fit_is_refused_by_name(closed, table, key, change, fragments):
    folder, _ = closed
    edit_record(folder, table, key, change)
    refused(folder, *fragments, names=folder / DB_NAME)


def test_a_record_saved_before_a_field_with_a_default_existed_is_fine(closed):
    folder, _ = closed
    edit_record(folder, "tasks", "t3", lambda d: d.pop("waiting_for"))
    edit_record(folder, "robots", "r1", lambda d: (d.pop("pace"), d.pop("pace_step")))
    store = open_store(folder)
    try:
        robots, tasks = store.load()
        restored = {r["id"]: RobotRecord(**{k: v for k, v in r.items() if k != "reservation"}) for r in robots}
        assert restored["r1"].pace == 1.0 and "waiting_for" not in next(t for t in tasks if t["id"] == "t3")
    finally:
        store.close()


def test_a_record_that_is_not_json_is_refused(closed):
    folder, _ = closed
    db = sqlite3.connect(folder / DB_NAME)
    db.execute("UPDATE tasks SET doc = '{\"id\": \"t1\", ' WHERE id = 't1'")
    db.commit()
    db.close()
    refused(folder, "task 't1': not JSON")


def test_a_meta_value_of_the_wrong_type_is_refused(closed):
    folder, _ = closed
    db = sqlite3.connect(folder / DB_NAME)
    db.execute("UPDATE meta SET value = '\"yesterday\"' WHERE key = 'epoch'")
    db.commit()
    db.close()
    refused(folder, "meta 'epoch' must be float, got 'yesterday'")


def test_every_field_of_the_records_can_be_checked():
    """The fields are read from the dataclasses: a field added with a type the store cannot
    check fails here, not on a user's restart."""
    robot = RobotRecord(id="r1", node="A", heading=90, plan=["A", "C"], task="t1")
    task = TaskRecord(id="t1", goal="C", robot="r1", priority=2, state="planned", planned_arrival=4)
    for cls, record in ((RobotRecord, robot), (TaskRecord, task)):
        doc = json.loads(json.dumps(asdict(record)))
        assert check_record(cls, record.id, json.dumps(doc), GRAPH, Path("x")) == doc
        for name, hint in typing.get_type_hints(cls).items():
            assert conforms(doc[name], hint), name


@pytest.mark.parametrize("value, hint, fits", [
    (1, float, True), (1.5, int, False), (True, int, False), (True, float, False), (None, int | None, True),
    ("a", str | None, True), (["a", "b"], list[str], True), (["a", 1], list[str], False),
    ({"a": 1}, dict[str, int], True), ([1, "x"], tuple[int, str], True), ([1, 2], tuple[int, str], False),
])
def test_conforms(value, hint, fits):
    assert conforms(value, hint) is fits


# -- the folder and the coordinator it belongs to -------------------------------------------

def test_a_folder_of_another_map_or_step_length_is_refused_untouched(closed):
    folder, _ = closed
    before = fingerprint(folder)
    other = load_map(REPO / "maps" / "warehouse-small.yaml")
    with pytest.raises(StateMismatch, match="holds the state of a coordinator on map 'figure1'"):
        Store(folder, other, STEP)
    with pytest.raises(StateMismatch, match="with steps of 0.1 s; this one serves 'figure1' with 0.2 s"):
        Store(folder, GRAPH, 0.2)
    assert fingerprint(folder) == before


def test_a_folder_in_use_by_another_coordinator_is_refused(tmp_path: Path):
    first = open_store(tmp_path / "data")
    try:
        with pytest.raises(StoreError, match="in use by another running coordinator"):
            open_store(tmp_path / "data")
    finally:
        first.close()
    open_store(tmp_path / "data").close()  # free again once the first is closed


def test_a_data_folder_that_is_a_file_or_under_one_is_refused(tmp_path: Path):
    plain = tmp_path / "plain"
    plain.write_text("not a folder")
    with pytest.raises(StoreError, match="is a file, not a folder"):
        open_store(plain)
    with pytest.raises(StoreError, match="cannot create or reach it .Not a directory"):
        open_store(plain / "data")
    assert plain.read_text() == "not a folder"


def test_reset_state_moves_the_damaged_files_aside_and_starts_afresh(crashed):
    folder, generation = crashed
    wal = folder / WAL_NAME
    os.truncate(wal, wal.stat().st_size // 2)
    before = fingerprint(folder)
    store = open_store(folder, reset_state=True)
    try:
        aside = store.moved_aside
        assert aside is not None and aside.parent == folder and aside.name.startswith("aside-")
        assert fingerprint(aside) == before, "the old files, byte for byte"
        assert store.generation == 0 and store.meta() == {} and store.load() == ([], [])
        store.set_meta(epoch=1.0, map=GRAPH.name, step_seconds=STEP)
    finally:
        store.close()
    assert sorted(p.name for p in folder.iterdir()) == sorted([aside.name, DB_NAME, GENERATION_NAME])
    second = open_store(folder, reset_state=True)  # a second reset keeps the first one's folder
    try:
        assert second.moved_aside not in (None, aside) and fingerprint(aside) == before
    finally:
        second.close()


# -- a real coordinator, killed ---------------------------------------------------------------

@pytest.mark.slow
def test_a_coordinator_killed_and_its_wal_cut_refuses_to_start_until_reset(tmp_path: Path):
    """Tasks accepted over Zenoh, SIGKILL, half the WAL lost: the restart exits 2 with one line
    naming the WAL; ``--reset-state`` starts afresh with the old files kept aside."""
    data = tmp_path / "data"
    with local_fleet(MAP, tmp_path) as fleet:
        daemon = fleet.start_coordinator("--data", str(data))
        daemon.wait_event("serving")
        with Client(fleet.endpoint) as client:
            for i in range(8):
                client.put_task({"id": f"k{i}", "goal": GOALS[i % len(GOALS)]})
            for i in range(8):
                client.wait_state(f"k{i}", "accepted")
            daemon.kill()
    wal = data / WAL_NAME
    os.truncate(wal, wal.stat().st_size // 2)
    before = fingerprint(data)

    with local_fleet(MAP, tmp_path / "after-the-cut") as fleet:
        refused_start = subprocess.run(fleet.coordinator_command("--data", str(data)), cwd=REPO,
                                       capture_output=True, text=True, timeout=60)  # its stderr alone
        assert refused_start.returncode == 2
        lines = refused_start.stderr.strip().splitlines()
        assert len(lines) == 1, refused_start.stderr
        assert lines[0].startswith(f"chronofleet coordinator: error: {wal}: ends before the last commits")
        assert "--reset-state" in lines[0]
        assert fingerprint(data) == before

        daemon = fleet.start_coordinator("--data", str(data), "--reset-state")
        reset = daemon.wait_event("state-reset")
        daemon.wait_event("serving")
        assert fingerprint(Path(reset["moved_to"])) == before
        with Client(fleet.endpoint) as client:
            status = wait_until(lambda: client.status(), what="the status of the fresh coordinator")
            assert status["tasks"] == {}
            assert daemon.stop(timeout=5, sig=signal.SIGTERM) == 0


@pytest.mark.slow
def test_the_store_benchmark_measures_every_variant(tmp_path: Path):
    from chronofleet.bench import store as bench_store

    out = tmp_path / "store.md"
    assert bench_store.main(["--saves", "20", "--tasks", "50", "--dir", str(tmp_path), "--out", str(out)]) == 0
    report = out.read_text()
    for variant in bench_store.VARIANTS:
        assert f"| {variant} | 20 |" in report
    assert "| 50 |" in report
    assert [p.name for p in tmp_path.iterdir()] == ["store.md"], "the benchmark's folders are removed"
