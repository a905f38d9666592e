"""Compiled breadth-first walks over the map's nodes, for questions a failed search raises.

"Can this robot reach its goal at all around the robots parked in the way?" is asked before a
search that already failed once is run again (:meth:`RobotPlanner.walled_off`): a search that
cannot succeed runs to its expansion budget, the most expensive search there is.  Walked in
Python over the 38,586 cells of a League of Robot Runners warehouse it took 100-130 ms, as
long as several searches; compiled, well under a millisecond.
"""

from __future__ import annotations

import numpy as np

from chronofleet.shared import numba_cache
from chronofleet.shared.compiled import CompiledGraph

numba_cache.settle(__file__)  # before numba is imported: it reads NUMBA_CACHE_DIR on import

from numba import njit  # noqa: E402


class NodeWalk:
    """The map's directed edges as CSR over nodes, for :meth:`reaches`."""

    def __init__(self, graph: CompiledGraph):
        order = np.argsort(graph.edge_source, kind="stable")
        counts = np.bincount(graph.edge_source, minlength=graph.node_count)
        self.ptr = np.zeros(graph.node_count + 1, dtype=np.int64)
        self.ptr[1:] = np.cumsum(counts)
        self.targets = np.ascontiguousarray(graph.edge_target[order], dtype=np.int64)
        self.node_count = graph.node_count

    def reaches(self, start: int, goal: int, passable: np.ndarray) -> bool:
        """Is there a way from ``start`` to ``goal`` (itself included) through nodes where
        ``passable`` is true (``start`` itself need not be)?"""
        return bool(_reaches(self.ptr, self.targets, start, goal, passable))


@njit(cache=True, nogil=True)
def _reaches(ptr, targets, start, goal, passable):  # pragma: no cover - compiled
    if start == goal:
        return True
    seen = np.zeros(ptr.shape[0] - 1, dtype=np.bool_)
    queue = np.empty(ptr.shape[0] - 1, dtype=np.int64)
    seen[start] = True
    queue[0] = start
    head = 0
    tail = 1
    while head < tail:
        n = queue[head]
        head += 1
        for k in range(ptr[n], ptr[n + 1]):
            v = targets[k]
            if seen[v]:
                continue
            seen[v] = True
            if passable[v]:
                if v == goal:
                    return True
                queue[tail] = v
                tail += 1
    return False
