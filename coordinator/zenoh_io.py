"""The daemon's bridge from Zenoh's threads into its asyncio loop, and query replies.

Sessions and their configs are :mod:`connection`'s (robots and tools open them the same way).
Facts this follows (shared/notes/zenoh.md, measured on eclipse-zenoh 1.10):

* Zenoh calls back on its own threads.  Callbacks here only append to a thread-safe queue; one
  bridge thread hands batches to the event loop with ``call_soon_threadsafe``.  A callback never
  blocks, so one slow consumer cannot stall the session.
"""

from __future__ import annotations

import asyncio
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

import zenoh

@dataclass
class Incoming:
    """One thing Zenoh handed us: a sample or a query, tagged with what it is for."""

    kind: str
    key: str
    payload: bytes
    query: Any = None
    sample_kind: str = "PUT"
    received: float = field(default_factory=time.perf_counter)  # when Zenoh's thread handed it over


class FastLane:
    """Messages that must not wait in line behind the loop's other work.

    The loop owns the table, so it handles every message; but a message in the bridge's batches
    waits until the loop is free to take the batch, and then behind every message before it.  A
    message whose key is in :attr:`keys` (the daemon: the progress keys of the robots that others
    wait for at the release gate) goes into :attr:`items` instead, which the loop empties at
    every pause in its work: between chunks of messages, planning slices and the tick's parts.

    Thread safety: the bridge thread only reads :attr:`keys` (the loop replaces the whole
    frozenset, never changes it) and appends to the deque; the loop only pops from its left.
    """

    def __init__(self) -> None:
        self.keys: frozenset[str] = frozenset()
        self.items: deque[Incoming] = deque()

    def offer(self, item: Incoming) -> bool:
        """Take ``item`` if its key is one of :attr:`keys`; True if taken."""
        if item.key in self.keys:
            self.items.append(item)
            return True
        return False

    def take(self) -> list[Incoming]:
        """Everything in the lane now, in the order it came."""
        taken: list[Incoming] = []
        while self.items:
            taken.append(self.items.popleft())
        return taken


class LoopBridge:
    """Move samples and queries from Zenoh's threads into an asyncio loop, in batches (and the
    messages a :class:`FastLane` wants into it)."""

    def __init__(self, loop: asyncio.AbstractEventLoop, deliver: Callable[[list[Incoming]], None],
                 max_batch: int = 512, fast_lane: FastLane | None = None):
        self._loop = loop
        self._deliver = deliver
        self._fast_lane = fast_lane
        self._queue: queue.SimpleQueue[Incoming | None] = queue.SimpleQueue()
        self._max_batch = max_batch
        self._thread = threading.Thread(target=self._run, name="zenoh-bridge", daemon=True)
        self._thread.start()

    def sample_callback(self, kind: str) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            self._queue.put(Incoming(kind, str(sample.key_expr), sample.payload.to_bytes(),
                                     sample_kind=sample.kind.name if hasattr(sample.kind, "name") else str(sample.kind)))
        return on_sample

    def query_callback(self, kind: str) -> Callable[[zenoh.Query], None]:
        def on_query(query: zenoh.Query) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            self._queue.put(Incoming(kind, str(query.key_expr), payload, query=query))
        return on_query

    def _run(self) -> None:
        lane = self._fast_lane
        while True:
            item = self._queue.get()
            if item is None:
                return
            batch = [] if lane is not None and lane.offer(item) else [item]
            while len(batch) < self._max_batch:
                try:
                    nxt = self._queue.get_nowait()
                except queue.Empty:
                    break
                if nxt is None:
                    self._post(batch)
                    return
                if lane is None or not lane.offer(nxt):
                    batch.append(nxt)
            self._post(batch)  # even if empty: it wakes an idle loop for the fast lane

    def _post(self, batch: list[Incoming]) -> None:
        try:
            self._loop.call_soon_threadsafe(self._deliver, batch)
        except RuntimeError:  # the loop is closed: we are shutting down
            for item in batch:
                if item.query is not None:
                    item.query.drop()

    def close(self) -> None:
        """Stop the bridge thread (after the session's callbacks can no longer fire)."""
        self._queue.put(None)
        self._thread.join(timeout=5)


def reply(query: Any, key: str, payload: bytes) -> None:
    """Answer a query and finalize it (an unfinalized query makes the caller wait its timeout)."""
    with query:
        query.reply(key, payload)


def reply_error(query: Any, payload: bytes) -> None:
    with query:
        query.reply_err(payload)
