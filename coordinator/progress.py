"""Progress of long work, shown while it runs: ``dispatch`` following its tasks, ``render`` writing frames.

A command that works for minutes and prints nothing looks hung, and a person stops it just before
it would have finished.  So long work reports how far it is, in the form that suits where its
output goes:

* on a terminal, rich's progress display: a bar, "done of total", a detail line (tasks per state)
  and the time elapsed, redrawn in place a few times a second;
* anywhere else (a pipe, a log file, a test), a plain line every few seconds, since redrawn
  lines would only be escape codes there.

The work itself does not call into the display: :class:`ProgressReport` asks a ``snapshot``
function from its own thread, so the work keeps its own loop (sending tasks at a rate, waiting for
statuses, drawing frames) and only keeps the numbers current.  Progress goes to stderr, which
leaves stdout to the command's results.
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass
from typing import Callable, TextIO

INTERACTIVE_REFRESH_S = 0.25
PLAIN_EVERY_S = 5.0
"""Seconds between two plain progress lines: often enough to show life, rare enough for a log."""


@dataclass(frozen=True)
class Snapshot:
    """How far the work is: ``done`` of ``total`` units and a detail for a person (may be empty)."""

    done: int
    total: int
    detail: str = ""


class ProgressReport:
    """Shows ``snapshot()`` while the ``with`` block runs, and once more, final, when it ends.

    ``interactive``: rich's live display (default: when ``stream`` is a terminal); otherwise a
    line ``WHAT: DONE/TOTAL DETAIL (N s)`` every ``every_s`` seconds.  ``show_after_s``: show
    nothing at all, not even the final line, for work done sooner (a plan that takes half a
    second needs no progress bar; one that takes a minute does).
    """

    def __init__(self, what: str, snapshot: Callable[[], Snapshot], *, stream: TextIO | None = None,
                 interactive: bool | None = None, every_s: float = PLAIN_EVERY_S, show_after_s: float = 0.0):
        self.what = what
        self.snapshot = snapshot
        self.stream = stream if stream is not None else sys.stderr
        self.interactive = _is_terminal(self.stream) if interactive is None else interactive
        self.every_s = every_s
        self.show_after_s = show_after_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._began = 0.0
        self._shown = threading.Event()
        self._progress = None
        self._task = None
        self._last_line: Snapshot | None = None

    def __enter__(self) -> ProgressReport:
        self._began = time.monotonic()
        if self.show_after_s <= 0:
            self._start_showing()
        self._thread = threading.Thread(target=self._run, name=f"progress-{self.what}", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc_info) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        if self._shown.is_set():
            self._show(self.snapshot(), final=True)
        if self._progress is not None:
            self._progress.stop()

    def _start_showing(self) -> None:
        if self.interactive:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self._progress = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                      TextColumn("{task.fields[detail]}"), TimeElapsedColumn(),
                                      console=Console(file=self.stream), transient=False)
            first = self.snapshot()
            self._task = self._progress.add_task(self.what, total=first.total, completed=first.done,
                                                 detail=first.detail)
            self._progress.start()
        self._shown.set()

    def _run(self) -> None:
        if not self._shown.is_set():
            if self._stop.wait(self.show_after_s):
                return  # done before anything was due
            self._start_showing()
            self._show(self.snapshot())
        wait = INTERACTIVE_REFRESH_S if self.interactive else self.every_s
        while not self._stop.wait(wait):
            self._show(self.snapshot())

    def _show(self, now: Snapshot, final: bool = False) -> None:
        if self._progress is not None:
            self._progress.update(self._task, total=now.total, completed=now.done, detail=now.detail)
            return
        if final and now == self._last_line:  # the last line already said it all
            return
        self._last_line = now
        detail = f" {now.detail}" if now.detail else ""
        elapsed = time.monotonic() - self._began
        self.stream.write(f"{self.what}: {now.done}/{now.total}{detail} ({elapsed:.0f} s)\n")
        self.stream.flush()


def _is_terminal(stream: TextIO) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False
