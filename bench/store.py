"""``python -m chronofleet.bench.store``: what the coordinator's durable store costs per commit and per start.

The daemon commits once per batch of messages, before it publishes anything, so the cost of one
:meth:`chronofleet.coordinator.store.Store.save` is paid on every batch; and every start reads and checks the
whole folder.  Measured here, on a real folder (``--dir``, default the system's temporary folder:
put it on the disk the data folder will live on):

1. **commit**: ``--saves`` saves of ``--records`` robot records each, timed one by one, for
   * the store as shipped: WAL, ``synchronous=FULL``, then the generation file's line rewritten
     in place and ``fdatasync``'d;
   * the same without the generation file's write (the store before it had one; the generation
     row in ``meta`` is still written);
   * the generation file written the textbook way instead: a new file, ``fsync``, rename,
     ``fsync`` of the folder;
   * a rollback journal (``journal_mode=DELETE``) instead of the WAL, with the generation file.
   The variants reach into the store's private connection and generation file: they exist only
   to measure the design choices the store's docstring explains;
2. **open**: opening a folder of ``--tasks`` saved tasks (each size in the list), i.e. every check
   the store makes: ``PRAGMA integrity_check``, the generation against the generation file, and
   every record against its dataclass and the map.

Results go to stdout and to ``bench/results/store.md`` with the machine and the date.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from chronofleet.bench import MAPS_DIR, RESULTS_DIR, machine_description, markdown_table, parse_int_list, run_command
from chronofleet.coordinator.store import GENERATION_NAME, GenerationFile, Store
from chronofleet.files.maps import load_map
from chronofleet.shared.fleet import Fleet, TaskRecord

MAP = MAPS_DIR / "warehouse-large.yaml"
STEP_SECONDS = 1.0

VARIANTS = ("WAL + generation file (as shipped)", "WAL alone (before the generation file)",
            "WAL + generation file by new file and rename", "rollback journal (DELETE) + generation file")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--saves", type=int, default=2000, help="saves timed per variant (default 2000)")
    parser.add_argument("--records", type=int, default=10, help="robot records written per save (default 10)")
    parser.add_argument("--tasks", default="1000,10000,100000",
                        help="saved tasks in the folders whose opening is timed (default 1000,10000,100000)")
    parser.add_argument("--dir", type=Path, help="where to make the folders (default: the temporary folder)")
    parser.add_argument("--out", type=Path, default=RESULTS_DIR / "store.md", help="report (default %(default)s)")


def commit_times(folder: Path, variant: str, saves: int, records: int) -> list[float]:
    graph = load_map(MAP)
    fleet = Fleet(graph)
    nodes = list(graph.nodes)
    robots = [f"r{i}" for i in range(records)]
    for robot, node in zip(robots, nodes[::7]):
        fleet.announce(robot, node, None, 0)
    store = Store(folder, graph, STEP_SECONDS)
    try:
        if variant == VARIANTS[1]:
            store._generation_file.write = lambda generation: None  # noqa: SLF001 -- measuring the design
        elif variant == VARIANTS[2]:
            store._generation_file.write = write_by_rename(folder / GENERATION_NAME)  # noqa: SLF001
        elif variant == VARIANTS[3]:
            store._db.execute("PRAGMA journal_mode=DELETE")  # noqa: SLF001 -- measuring the design
        store.set_meta(epoch=time.time(), map=graph.name, step_seconds=STEP_SECONDS)
        times = []
        for i in range(saves):
            for robot in robots:
                fleet.robots[robot].last_progress_step = i
            fleet.dirty_robots.update(robots)
            began = time.perf_counter()
            store.save(fleet)
            times.append(time.perf_counter() - began)
        return times
    finally:
        store.close()


def write_by_rename(path: Path):
    """The usual atomic write, for comparison: the whole file anew, then renamed over the old one."""
    def write(generation: int) -> None:
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as f:
            f.write(GenerationFile.line(generation) * 2)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        folder = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(folder)
        finally:
            os.close(folder)
    return write


def open_time(folder: Path, tasks: int) -> tuple[float, int]:
    """Seconds to open (check) a folder of ``tasks`` saved tasks, and the database's size."""
    graph = load_map(MAP)
    nodes = list(graph.nodes)
    fleet = Fleet(graph)
    store = Store(folder, graph, STEP_SECONDS)
    store.set_meta(epoch=time.time(), map=graph.name, step_seconds=STEP_SECONDS)
    for start in range(0, tasks, 5000):
        for i in range(start, min(tasks, start + 5000)):
            task_id = f"task-{i:07d}"
            fleet.tasks[task_id] = TaskRecord(id=task_id, goal=nodes[i % len(nodes)], robot=None, priority=0,
                                              state="done", assigned=f"r{i % 50}", accepted_step=i, attempts=1)
            fleet.dirty_tasks.add(task_id)
        store.save(fleet)
    store.close()
    size = (folder / "coordinator.sqlite").stat().st_size
    began = time.perf_counter()
    opened = Store(folder, graph, STEP_SECONDS)
    robots, saved = opened.load()
    elapsed = time.perf_counter() - began
    opened.close()
    assert len(saved) == tasks
    return elapsed, size


def run(args: argparse.Namespace) -> int:
    sizes = parse_int_list(args.tasks, "--tasks")
    root = Path(tempfile.mkdtemp(prefix="chronofleet-store-bench-", dir=args.dir))
    try:
        commit_rows = []
        for n, variant in enumerate(VARIANTS):
            times = sorted(commit_times(root / f"commit-{n}", variant, args.saves, args.records))
            ms = [t * 1000 for t in times]
            commit_rows.append([variant, len(ms), f"{statistics.median(ms):.3f}", f"{ms[int(0.9 * len(ms))]:.3f}",
                                f"{ms[int(0.99 * len(ms))]:.3f}", f"{statistics.fmean(ms):.3f}"])
            print(f"commit, {variant}: p50 {commit_rows[-1][2]} ms, p99 {commit_rows[-1][4]} ms", flush=True)
        open_rows = []
        for tasks in sizes:
            elapsed, size = open_time(root / f"open-{tasks}", tasks)
            open_rows.append([tasks, f"{size / 1e6:.1f}", f"{elapsed:.3f}"])
            print(f"open with {tasks} tasks ({size / 1e6:.1f} MB): {elapsed:.3f} s", flush=True)
    finally:
        shutil.rmtree(root)
    machine = "\n".join(f"- **{k}**: {v}" for k, v in machine_description().items())
    report = f"""# Coordinator store: commit and start-up cost

Measured by `python -m chronofleet.bench.store` (bench/store.py explains the method) in folders under
`{args.dir or tempfile.gettempdir()}`.

## Machine

{machine}

## One commit ({args.records} robot records, `synchronous=FULL`)

{markdown_table(["variant", "saves", "p50 ms", "p90 ms", "p99 ms", "mean ms"], commit_rows)}

## Opening a folder (every check of the store, and handing out the records)

{markdown_table(["saved tasks", "database MB", "open s"], open_rows)}
"""
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(report)
    print(f"report written to {args.out}")
    return 0


def main(argv: list[str] | None = None, prog: str = "python -m chronofleet.bench.store") -> int:
    return run_command(argv, prog, __doc__, add_arguments, run)


if __name__ == "__main__":
    raise SystemExit(main())
