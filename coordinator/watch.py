"""``chronofleet watch``: a live terminal view of a running fleet.

It asks the coordinator's ``status`` queryable a few times a second and redraws one table: the
step, tasks by state, planning latency, rejected inputs, and a row per robot (node, task, idle,
alive, silent, last progress).  Read-only, bounded by ``--duration``; with ``--once`` it prints
one snapshot and exits (for scripts and for a quick look).
"""

from __future__ import annotations

import time
from typing import Any

from coordinator.dispatcher import Dispatcher
from connection import ConnectionSettings, Role, add_connection_options
from shared.protocol import Keys


def add_arguments(parser) -> None:
    add_connection_options(parser, Role.CLIENT)
    parser.add_argument("--fleet", default="default", help="fleet name (default: default)")
    parser.add_argument("--duration", type=float, default=60.0, help="stop after this many seconds (default 60)")
    parser.add_argument("--interval", type=float, default=0.5, help="seconds between refreshes (default 0.5)")
    parser.add_argument("--robots", type=int, default=30, help="show at most this many robots (default 30)")
    parser.add_argument("--once", action="store_true", help="print one snapshot and exit")


def status_table(status: dict[str, Any], max_robots: int):
    """The rich renderable for one status document."""
    from rich.console import Group
    from rich.table import Table

    latency = status.get("planning_latency", {})
    head = Table.grid(padding=(0, 2))
    head.add_row(f"fleet [b]{status['fleet']}[/b] on [b]{status['map']}[/b]", f"step [b]{status['step']}[/b]",
                 "tasks " + ", ".join(f"{n} {s}" for s, n in sorted(status.get("tasks", {}).items())) or "no tasks",
                 f"queued {status.get('queued', 0)}",
                 f"planning p50 {latency.get('p50_ms')} ms, p99 {latency.get('p99_ms')} ms",
                 f"rejected {sum(status.get('rejected', {}).values())}")
    robots = Table(show_edge=False)
    for column in ("robot", "node", "task", "state", "last progress"):
        robots.add_column(column)
    items = sorted(status.get("robots", {}).items())
    for rid, r in items[:max_robots]:
        state = "lost" if not r.get("alive", True) else "silent" if r.get("silent") else "idle" if r.get("idle") else "busy"
        colour = {"lost": "red", "silent": "yellow", "idle": "dim", "busy": "green"}[state]
        robots.add_row(rid, str(r.get("node")), str(r.get("task") or "-"), f"[{colour}]{state}[/{colour}]",
                       str(r.get("last_progress_step")))
    more = f"... and {len(items) - max_robots} more robots" if len(items) > max_robots else ""
    return Group(head, robots, more)


def run_from_args(args) -> int:
    from rich.console import Console
    from rich.live import Live

    keys = Keys(args.fleet)
    console = Console()
    with ConnectionSettings.from_args(args, Role.CLIENT).open() as session:
        reader = Dispatcher(session, keys)
        try:
            if args.once:
                console.print(status_table(reader.query(keys.status), args.robots))
                return 0
            deadline = time.monotonic() + args.duration
            with Live(console=console, refresh_per_second=4, transient=False) as live:
                while time.monotonic() < deadline:
                    live.update(status_table(reader.query(keys.status), args.robots))
                    time.sleep(args.interval)
        except KeyboardInterrupt:
            pass
        finally:
            reader.close()
    return 0
