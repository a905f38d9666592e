"""``chronofleet watch``: a live terminal view of a running fleet.

It asks the coordinator's ``status`` queryable a few times a second and redraws one table: the
step, tasks by state, planning latency, rejected inputs, and a row per robot (node, task, idle,
alive, silent, last progress).  Read-only; it runs until Ctrl-C, or for ``--duration`` seconds;
with ``--once`` it prints one snapshot and exits (for scripts and for a quick look).  Its lines fit
80 columns.
"""

from __future__ import annotations

import signal
import threading
import time
from typing import Any

from chronofleet.coordinator.dispatcher import Dispatcher
from chronofleet.connection import ConnectionSettings, Role, add_connection_options
from chronofleet.shared.protocol import Keys


def add_arguments(parser) -> None:
    add_connection_options(parser, Role.CLIENT)
    parser.add_argument("--fleet", default="default", help="fleet name (default: default)")
    parser.add_argument("--duration", type=float, default=None, metavar="SECONDS",
                        help="stop after this many seconds (default: run until Ctrl-C)")
    parser.add_argument("--interval", type=float, default=0.5, help="seconds between refreshes (default 0.5)")
    parser.add_argument("--robots", type=int, default=30, help="show at most this many robots (default 30)")
    parser.add_argument("--once", action="store_true", help="print one snapshot and exit")


def _ms(value: Any) -> str:
    return "-" if value is None else f"{float(value):.1f} ms"


def header_lines(status: dict[str, Any]) -> list[str]:
    """The fleet's state in three short lines (rich markup), each well inside 80 columns.

    One long row wrapped into four lines at 80 columns; short lines, one topic each, do not.
    """
    from chronofleet.coordinator.dispatcher import counts_line

    latency = status.get("planning_latency", {})
    tasks = counts_line(status.get("tasks", {})) or "none"
    rejected = sum(status.get("rejected", {}).values())
    return [f"fleet [b]{status['fleet']}[/b] on [b]{status['map']}[/b], step [b]{status['step']}[/b], "
            f"{len(status.get('robots', {}))} robots",
            f"tasks: {tasks}; queued {status.get('queued', 0)}",
            f"planning p50 {_ms(latency.get('p50_ms'))}, p99 {_ms(latency.get('p99_ms'))}; rejected inputs {rejected}"]


def status_table(status: dict[str, Any], max_robots: int):
    """The rich renderable for one status document: the header, then a row per robot."""
    from rich.console import Group
    from rich.table import Table

    robots = Table(show_edge=False, pad_edge=False)
    for column in ("robot", "node", "task", "state", "last progress"):
        robots.add_column(column, overflow="ellipsis", no_wrap=True, max_width=24)
    items = sorted(status.get("robots", {}).items())
    for rid, r in items[:max_robots]:
        state = "lost" if not r.get("alive", True) else "silent" if r.get("silent") else "idle" if r.get("idle") else "busy"
        colour = {"lost": "red", "silent": "yellow", "idle": "dim", "busy": "green"}[state]
        robots.add_row(rid, str(r.get("node")), str(r.get("task") or "-"), f"[{colour}]{state}[/{colour}]",
                       f"step {r.get('last_progress_step')}")
    more = f"... and {len(items) - max_robots} more robots" if len(items) > max_robots else ""
    return Group(*header_lines(status), robots, more)


def stop_on_ctrl_c() -> threading.Event:
    """An event Ctrl-C sets, in place of a KeyboardInterrupt.

    A KeyboardInterrupt is raised wherever the main thread happens to be: inside a Zenoh query, or
    while the session is being closed, and a session left half-closed keeps the process alive
    (a loaded machine showed it).  With the event the view ends at its next refresh and closes
    its session on the normal path.  A second Ctrl-C interrupts at once, for a view that waits
    on a coordinator that stopped answering."""
    stop = threading.Event()

    def first_ctrl_c(_signum, _frame) -> None:
        stop.set()
        signal.signal(signal.SIGINT, signal.default_int_handler)

    signal.signal(signal.SIGINT, first_ctrl_c)
    return stop


def run_from_args(args) -> int:
    from rich.console import Console
    from rich.live import Live

    keys = Keys(args.fleet)
    console = Console()
    connection = ConnectionSettings.from_args(args, Role.CLIENT)
    stop = stop_on_ctrl_c() if not args.once else threading.Event()
    with connection.open() as session:
        reader = Dispatcher(session, keys, where=", ".join(connection.endpoints()))
        try:
            if args.once:
                console.print(status_table(reader.query(keys.status), args.robots))
                return 0
            first = reader.query(keys.status)  # no coordinator: one line on how to start one, before the display
            deadline = None if args.duration is None else time.monotonic() + args.duration
            with Live(status_table(first, args.robots), console=console, refresh_per_second=4, transient=False) as live:
                while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
                    if stop.wait(args.interval):
                        break
                    live.update(status_table(reader.query_with_retries(keys.status), args.robots))
        except KeyboardInterrupt:
            pass
        finally:
            reader.close()
    return 0
