"""The daemon's watch over Python's garbage collector (coordinator/collector.py): every pause is
timed per generation; settling freezes the heap built so far out of later collections and stops
automatic full collections, and the hourly sweep collects the cycles left since.

Settling changes the interpreter's collector for good, so those tests run in a subprocess."""

from __future__ import annotations

import gc
import json
import subprocess
import sys

from chronofleet.coordinator.collector import CollectorWatch


def test_every_collection_is_timed_with_its_generation_and_the_watch_comes_off():
    pauses: list[tuple[int, float]] = []
    watch = CollectorWatch(lambda generation, seconds: pauses.append((generation, seconds)))
    watch.install()
    watch.install()  # installing twice times each collection once
    try:
        gc.collect(0)
        gc.collect(2)
    finally:
        watch.remove()
    assert [g for g, _ in pauses[-2:]] == [0, 2]
    assert all(seconds >= 0 for _, seconds in pauses)
    seen = len(pauses)
    gc.collect()
    assert len(pauses) == seen and watch._callback not in gc.callbacks
    watch.sweep_if_due()  # never settled: no sweep
    assert watch.sweeps == 0


LIFE = """
import gc, json, weakref
from chronofleet.coordinator.collector import SWEEP_EVERY_S, CollectorWatch
now = [0.0]
pauses = []
watch = CollectorWatch(lambda g, s: pauses.append(g), clock=lambda: now[0])
watch.install()
start_up = [[i] for i in range(50_000)]          # start-up's state
watch.settle()
settled_at = len(pauses)
report = {"frozen": watch.frozen, "walked_after_settle": len(gc.get_objects())}
class Node: pass
a, b = Node(), Node(); a.other, b.other = b, a   # a reference cycle ...
alive = weakref.ref(a)
gc.collect(1)                                    # ... that grew old (young collections promote it) ...
del a, b                                         # ... and then became garbage
churn = [[[i] for i in range(1_000)] for _ in range(300)]  # young collections, many
del churn
report["full_collections_on_their_own"] = pauses[settled_at:].count(2)
report["cycle_left_for_the_sweep"] = alive() is not None
now[0] += SWEEP_EVERY_S - 1
watch.sweep_if_due()
report["cycle_left_before_the_hour"] = alive() is not None
now[0] += 1                                      # the hour is up
watch.sweep_if_due()
report["sweeps"] = watch.sweeps
report["cycle_left_after_the_sweep"] = alive() is not None
report["start_up_still_frozen"] = gc.get_freeze_count() >= 50_000
print(json.dumps(report))
"""


def test_settled_no_full_collection_on_its_own_and_the_hourly_sweep_frees_cycles():
    out = subprocess.run([sys.executable, "-c", LIFE], capture_output=True, text=True, check=True, timeout=60)
    report = json.loads(out.stdout)
    assert report["frozen"] >= 50_000
    assert report["walked_after_settle"] < 50_000  # the frozen heap is out of the collector's walks
    assert report["full_collections_on_their_own"] == 0
    assert report["cycle_left_for_the_sweep"] and report["cycle_left_before_the_hour"]
    assert report["sweeps"] == 2 and not report["cycle_left_after_the_sweep"]  # start-up's and the hour's
    assert report["start_up_still_frozen"]
