"""Exact integer costs for CBS: every move and wait priced once in units of ``1 / SCALE``.

CBS decides by comparing costs: which node of the constraint tree is cheapest, whether a
replanned path costs what the old one did (a bypass), whether a conflict raises a robot's cost
(cardinal).  With floats, ``0.1 + 0.2`` against ``0.3`` could decide any of these by rounding.
Rounded once to integers, every sum and every comparison is exact and ties are real ties.  The
cost-to-go tables built here are the low level's heuristic, consistent with the moves to the
last unit, and :meth:`IntegerCosts.steps_bound` is the exact low-level horizon (see
:mod:`chronofleet.shared.planners.cbs.low_level`).
"""

from __future__ import annotations

import math
import weakref
from typing import Callable

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from chronofleet.shared.search_space import INF, Move, SearchSpace

SCALE = 10**9
"""Costs are searched as integers in units of ``1 / SCALE``: exact sums, exact ties."""

Arc = tuple[int, int, int, int, int, int, Move]
"""A move as the hot loops read it: (next_state, target, lane, rotation, tau, cost, move)."""


class IntegerCosts:
    """A SearchSpace's move and wait costs as integers, and exact integer cost-to-go tables.

    Each cost is rounded once to a multiple of ``1 / SCALE``; from then on every sum and every
    comparison is exact, and the cost-to-go (a backward Dijkstra over integer weights, exact in
    floating point far beyond any real path cost) is consistent with the moves to the last unit.
    Built once per search space and kept with it, like the space's own reverse graph.
    """

    def __init__(self, space: SearchSpace):
        self.space = space
        self.wait = round(space.cost_model.wait_cost * SCALE)
        self.arcs: list[tuple[Arc, ...]] = [
            tuple((m.next_state, m.target, m.lane, m.rotation, m.tau, round(m.cost * SCALE), m) for m in moves)
            for moves in space.moves]
        every = [a for arcs in self.arcs for a in arcs]
        self.min_step = min([self.wait] + [a[5] // (a[3] + a[4]) for a in every])
        """The least any single step costs before arrival (waiting, turning or moving)."""
        self.longest_move = max((a[3] + a[4] for a in every), default=1)
        self.quantum = math.gcd(self.wait, *(a[5] for a in every))
        """Every path cost is a multiple of this, so two different costs differ by at least it."""
        self._reverse = self._reverse_matrix(lambda a: a[5])
        self._reverse_excess = self._reverse_matrix(lambda a: a[5] - self.min_step * (a[3] + a[4]))

    def _reverse_matrix(self, weight: Callable[[Arc], int]) -> csr_matrix:
        best: dict[tuple[int, int], int] = {}
        for s, arcs in enumerate(self.arcs):
            for a in arcs:
                key = (a[0], s)
                w = weight(a)
                if w < best.get(key, INF):
                    best[key] = w
        n = self.space.state_count
        rows = np.fromiter((r for r, _ in best), dtype=np.int64, count=len(best))
        cols = np.fromiter((c for _, c in best), dtype=np.int64, count=len(best))
        data = np.fromiter(best.values(), dtype=np.float64, count=len(best))
        # explicit zeros stay edges of a sparse csgraph, so zero-cost moves need no stand-in weight
        return csr_matrix((data, (rows, cols)), shape=(n, n))

    def cost_to_go(self, goal: int) -> list[float]:
        """Least integer cost from every state to node ``goal`` (``INF`` where unreachable)."""
        return self._backward(goal, self._reverse)

    def excess_to_go(self, goal: int) -> list[float]:
        """Least cost above ``min_step`` per step from every state to ``goal`` (as in SearchSpace)."""
        return self._backward(goal, self._reverse_excess)

    def _backward(self, goal: int, matrix: csr_matrix) -> list[float]:
        dist = dijkstra(matrix, directed=True, indices=self.space.states_at[goal], min_only=True)
        return [int(d) if d < INF else INF for d in dist.tolist()]

    def steps_bound(self, h: list[float]) -> int:
        """Most steps a free optimal path can take, from any state (the horizon; see ``low_level``)."""
        finite = [x for x in h if x < INF]
        if self.min_step > 0 and finite:
            return -(-int(max(finite)) // self.min_step) + self.longest_move + 1
        return self.space.state_count * self.longest_move + 1


_INTEGER_COSTS: "weakref.WeakKeyDictionary[SearchSpace, IntegerCosts]" = weakref.WeakKeyDictionary()


def integer_costs(space: SearchSpace) -> IntegerCosts:
    """The space's integer costs, built on first use and kept as long as the space lives."""
    costs = _INTEGER_COSTS.get(space)
    if costs is None:
        costs = _INTEGER_COSTS[space] = IntegerCosts(space)
    return costs

