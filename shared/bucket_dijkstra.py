"""Shortest distances to a goal when every arc costs a whole number of one quantum: Dial's buckets.

The planners need one cost-to-go table per robot goal (:meth:`SearchSpace.cost_to_go`,
:meth:`SearchSpace.excess_to_go`, lacam's steps to go).  Once the search itself was compiled,
those tables were most of a first pass: one SciPy Dijkstra per goal and table, 3-7 ms each on
the MovingAI warehouse (23,255 states), 63 % of planning 200 robots there (issue 11).  A
compiled binary-heap Dijkstra measured only 1.35 times faster than SciPy's: the heap is the cost.
These buckets measured 2.3-3.5 times faster than SciPy there, with the same tables bit for bit.

But the default cost model prices every arc in whole multiples of one small quantum (0.2 for a
step, 0.8 for a quarter turn, 0 for the excess of a straight step), and the lanes' steps are
integers.  Then Dial's algorithm needs no heap at all: a ring of ``max weight + 1`` buckets, one
per distance modulo its size, each a linked list of the states waiting at that distance; states
are settled bucket after bucket in O(states + arcs + largest distance).  Zero-cost arcs push onto
the bucket being emptied, which is still correct.

The tables must not only be right but the same, bit for bit, as SciPy's: the searches break ties
on them, and the fleet's behaviour (which robot waits, which one turns) follows the ties (a
table of exact multiples of the quantum, off by 1e-16 here and there, changed a fleet test's
run).  So among the paths of least quanta each node keeps the least float sum of the weights,
added up from the goal outward as a heap Dijkstra adds them; ``tests/test_bucket_dijkstra.py``
checks equality with SciPy on random maps and on a MovingAI warehouse.

:func:`quantize` finds the quantum (or says there is none, e.g. an Open-RMF graph with real
distances); the callers then keep SciPy's Dijkstra.  The tests also check both against the
readable backward Dijkstra of :meth:`SearchSpace.cost_to_go_reference`.
"""

from __future__ import annotations

import numpy as np

from chronofleet.shared import numba_cache

numba_cache.settle(__file__)  # before numba is imported: it reads NUMBA_CACHE_DIR on import

from numba import njit  # noqa: E402

MAX_DENOMINATOR = 20
"""The quantum is tried as the smallest positive weight divided by 1 .. this."""
MAX_UNITS = 10_000
"""More quanta than this in one arc would make the ring of buckets long: SciPy does better there."""
TOLERANCE = 1e-9
ENTRIES_PER_ARC = 4
"""Room for bucket entries, per arc: a node gets one entry per cheaper float sum at its least
quanta (about one; growing the arrays inside the loop made it four times slower)."""


def quantize(weights: np.ndarray) -> tuple[float, np.ndarray] | None:
    """``(quantum, whole quanta per arc)`` if every weight is a whole multiple of one quantum.

    Weights at or below ``TOLERANCE`` count as zero.  None when no quantum of the form
    (smallest positive weight) / n, n <= :data:`MAX_DENOMINATOR`, fits every weight.
    """
    w = np.asarray(weights, dtype=np.float64)
    if w.size == 0:
        return 1.0, np.zeros(0, dtype=np.int64)
    if not np.all(np.isfinite(w)) or w.min() < -TOLERANCE:
        return None
    positive = w[w > TOLERANCE]
    if positive.size == 0:
        return 1.0, np.zeros(w.size, dtype=np.int64)
    smallest = float(positive.min())
    for n in range(1, MAX_DENOMINATOR + 1):
        quantum = smallest / n
        units = w / quantum
        whole = np.rint(units)
        if np.all(np.abs(units - whole) <= TOLERANCE * np.maximum(1.0, units)) and whole.max() <= MAX_UNITS:
            out = whole.astype(np.int64)
            out[w <= TOLERANCE] = 0
            return quantum, out
    return None


@njit(cache=True, nogil=True)  # nogil: the daemon makes tables in a worker thread
def distances_in_quanta(indptr: np.ndarray, indices: np.ndarray, units: np.ndarray, weights: np.ndarray,
                        sources: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least whole quanta, and the float sums a heap Dijkstra would give, from ``sources`` to every
    node of a CSR graph (-1 and inf: unreachable; sums of one NaN: out of room, ask SciPy).

    Arc ``k`` of row ``u`` (``indptr[u] <= k < indptr[u+1]``) goes to ``indices[k]`` and costs
    ``units[k]`` quanta, ``weights[k]`` as a float.  A ring of ``max(units) + 1`` buckets (a
    linked list each) holds the nodes waiting at each distance.  Among the paths of least quanta
    a node keeps the least float sum of ``weights``, each sum added up from the source outward
    as a heap Dijkstra adds them, so the float distances equal SciPy's bit for bit (its ties are
    the planners' ties).  An entry whose node has since been reached more cheaply (in quanta, or
    at the same quanta with a smaller sum) is stale and skipped when its bucket comes up.
    """
    n = indptr.shape[0] - 1
    far = np.int64(1) << 62
    dist = np.full(n, far, dtype=np.int64)
    sums = np.full(n, np.inf, dtype=np.float64)
    ring = 1
    for k in range(units.shape[0]):
        if units[k] + 1 > ring:
            ring = units[k] + 1
    head = np.full(ring, -1, dtype=np.int64)
    capacity = ENTRIES_PER_ARC * units.shape[0] + sources.shape[0] + 16
    following = np.empty(capacity, dtype=np.int64)
    entry_node = np.empty(capacity, dtype=np.int64)
    entry_sum = np.empty(capacity, dtype=np.float64)
    entries = 0
    waiting = 0
    for s in sources:
        if dist[s] != 0:
            dist[s] = 0
            sums[s] = 0.0
            entry_node[entries] = s
            entry_sum[entries] = 0.0
            following[entries] = head[0]
            head[0] = entries
            entries += 1
            waiting += 1
    current = 0
    while waiting > 0:
        slot = current % ring
        while head[slot] != -1:
            entry = head[slot]
            head[slot] = following[entry]
            waiting -= 1
            u = entry_node[entry]
            if dist[u] != current or entry_sum[entry] != sums[u]:
                continue  # stale: reached more cheaply since this entry was made
            here = sums[u]
            for k in range(indptr[u], indptr[u + 1]):
                v = indices[k]
                d = current + units[k]
                f = here + weights[k]
                if d < dist[v] or (d == dist[v] and f < sums[v]):
                    dist[v] = d
                    sums[v] = f
                    if entries == capacity:  # never seen; the caller then asks SciPy
                        return dist, np.full(1, np.nan)
                    target = d % ring
                    entry_node[entries] = v
                    entry_sum[entries] = f
                    following[entries] = head[target]
                    head[target] = entries
                    entries += 1
                    waiting += 1
        current += 1
    for v in range(n):
        if dist[v] == far:
            dist[v] = -1
    return dist, sums


class QuantizedGraph:
    """A CSR graph whose arc weights are whole quanta, searched backward from goals."""

    def __init__(self, indptr: np.ndarray, indices: np.ndarray, quantum: float, units: np.ndarray,
                 weights: np.ndarray | None = None):
        self.indptr = np.ascontiguousarray(indptr, dtype=np.int64)
        self.indices = np.ascontiguousarray(indices, dtype=np.int64)
        self.quantum = quantum
        self.units = np.ascontiguousarray(units, dtype=np.int64)
        self.weights = np.ascontiguousarray(self.units * quantum if weights is None else weights, dtype=np.float64)

    @classmethod
    def of(cls, indptr: np.ndarray, indices: np.ndarray, weights: np.ndarray) -> "QuantizedGraph | None":
        """None when the weights have no common quantum (the caller keeps SciPy's Dijkstra)."""
        found = quantize(weights)
        if found is None:
            return None
        return cls(indptr, indices, found[0], found[1], weights)

    def distances(self, sources: list[int] | np.ndarray) -> np.ndarray | None:
        """Least cost from ``sources`` to every node (``inf`` where unreachable): the float sums of
        the weights along the least paths, as SciPy's Dijkstra gives them (None: out of room)."""
        _, sums = distances_in_quanta(self.indptr, self.indices, self.units, self.weights,
                                      np.asarray(sources, dtype=np.int64))
        if sums.shape[0] != self.indptr.shape[0] - 1:
            return None
        return sums
