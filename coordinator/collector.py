"""Python's cyclic garbage collector in a daemon with a large, long-lived heap: watched and tuned.

Why this matters: CPython 3.11's collector stops the interpreter while it walks a generation.
The oldest generation holds everything the daemon keeps for its lifetime (the map's search
space, the reservation table's dictionaries, every robot's record and plan): with 1,000 robots
on the League of Robot Runners' warehouse a full collection walked about a million objects in
260 ms, and with 5,000 robots 340 ms three times in two minutes, while the event loop, and every
robot standing at the release gate, waited.  The same collections found almost nothing to free
(45 objects in one, measured with ``collected`` below): the daemon's data holds few reference
cycles, so walking it that often buys nothing.

What the daemon does about it (``--collector``; every mode times every pause):

* ``frozen``, the default: once start-up has built its long-lived state (the map, its search
  space and arrays, the state restored from disk: 880,000 objects on the LoRR warehouse, 405,000
  of them the search space's moves), that state is swept once and moved out of the collector's
  sight for good (:meth:`CollectorWatch.freeze_start_up`: ``gc.collect``, ``gc.freeze``; objects
  in the permanent generation are never walked, and are still freed by reference counting as
  usual).  Full collections still come when Python's thresholds say, but walk only what came
  since: on the pure fleet model with 5,000 robots a full collection took 0.34 s before and
  0.10 s after; in the daemon at 5,000 robots (``python -m chronofleet.bench.execution_lorr
  --runs L5K``, 2026-12-22, one run each) 53 ms at the median and 136 ms at the 90th percentile
  against 346 ms, the loop's longest hold 110 against 382 ms, put -> planned p99 929 against
  1,021 ms; at 1,000 robots none came in the two minutes measured.  The sweep itself (250 ms)
  runs before the daemon serves.
* ``settled``: frozen, and the collector no longer starts full collections on its own; instead
  one runs once an hour (:data:`SWEEP_EVERY_S`, :meth:`sweep_if_due`, called once a step), for
  the few cycles the daemon does leave: one known pause an hour instead of one every minute or
  so.  Not the default: at 1,000 robots it took the longest hold of the loop from 262 ms (a full
  collection) to 60 ms, but progress -> releases p99 stayed 22 ms either way; at 5,000 robots,
  where the swarm's eight processes and the daemon share two cores, a settled run did 10,009
  tasks in 120 steps (an earlier variant, which froze what survived each full collection
  instead: 10,271) against 11,177 and 13,130 with Python's own collector, and its young
  collections' pauses were longer (gen0 p99 13 ms against 2 ms), for reasons not found yet
  (the frozen mode's were not: 2.8 ms).
* ``python``: the collector as it comes (a full collection walks the whole heap).

The young generations keep CPython's thresholds: their pauses grow with the threshold (20,000
instead of 700 made gen0's p99 0.8 -> 10.8 ms at 1,000 robots).  Every collection's pause is
timed (:meth:`install`) and reported per generation in the status document (``collector``).
"""

from __future__ import annotations

import gc
import time
from typing import Any, Callable

SWEEP_EVERY_S = 3600.0
"""A full collection this often, for the reference cycles the daemon leaves."""

NO_AUTOMATIC_FULL = 1 << 30
"""The oldest generation's threshold once settled: never reached, so no full collection starts
on its own (CPython counts young collections against it)."""


class CollectorWatch:
    """Times every collection of the cyclic collector and hands each pause to ``record``.

    ``record(generation, seconds)`` is called from inside the collector's callback, on whatever
    thread triggered the collection; it must only append (the daemon's latency logs do).
    """

    def __init__(self, record: Callable[[int, float], None], *, clock: Callable[[], float] = time.monotonic):
        self._record = record
        self._clock = clock
        self._began: float | None = None
        self._swept_at: float | None = None  # when the last full sweep ran; None: not settled
        self.frozen = 0  # objects frozen out of collections at start-up
        self.sweeps = 0  # full sweeps: start-up's and the hourly ones
        self.collected = [0, 0, 0]  # unreachable objects found (and freed), per generation

    def install(self) -> None:
        """Start timing collections."""
        if self._callback not in gc.callbacks:
            gc.callbacks.append(self._callback)

    def remove(self) -> None:
        """Stop timing collections (the callback must not outlive the daemon in tests)."""
        if self._callback in gc.callbacks:
            gc.callbacks.remove(self._callback)

    def freeze_start_up(self) -> None:
        """Start-up is over: sweep once and freeze what survives; the thresholds stay Python's,
        so full collections still come as often, but walk only what was made since."""
        self._sweep()
        gc.freeze()
        self.frozen = gc.get_freeze_count()

    def settle(self) -> None:
        """Start-up is over: sweep once, freeze what survives, stop automatic full collections."""
        self.freeze_start_up()
        young, middle, _ = gc.get_threshold()
        gc.set_threshold(young, middle, NO_AUTOMATIC_FULL)

    def sweep_if_due(self) -> None:
        """Once settled, a full collection when the hour since the last is up (a comparison
        otherwise)."""
        if self._swept_at is not None and self._clock() - self._swept_at >= SWEEP_EVERY_S:
            self._sweep()

    def _sweep(self) -> None:
        gc.collect()
        self._swept_at = self._clock()
        self.sweeps += 1

    def _callback(self, phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            self._began = time.perf_counter()
        elif self._began is not None:
            generation = int(info.get("generation", 0))
            self.collected[generation] += int(info.get("collected", 0))
            self._record(generation, time.perf_counter() - self._began)
            self._began = None
