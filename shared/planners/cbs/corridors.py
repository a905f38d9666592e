"""Corridor reasoning for CBS (Li, Harabor, Stuckey, Ma, Gange & Koenig, AIJ 2021).

Two robots meeting head-on in a corridor (a chain of nodes with two neighbours each) cannot pass
each other inside, so one of them is through before the other enters.  Split one step at a
time, plain CBS needs a constraint-tree node for every step one robot could wait: the tree grows
with the corridor's length, exponentially in the worst case.  :func:`corridor_split` instead
forbids, in each child, one robot the far end of the corridor for a whole range of steps, chosen
so that no solution is lost (the proof is in its docstring); one split then settles who goes
first.  :class:`Corridors` finds the corridors of a map on demand and the free step distances
the ranges are computed from.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

from chronofleet.shared.compiled import CompiledGraph
from chronofleet.shared.planners.cbs.conflicts import Conflict, Constraint
from chronofleet.shared.reservations import TimedPath
from chronofleet.shared.search_space import INF


@dataclass(frozen=True)
class Corridor:
    """A chain of nodes with exactly two neighbours each (``inside``) between two other ``ends``."""

    inside: frozenset[int]
    chain: tuple[int, ...]
    """end, inside nodes in order, other end."""

    def holds(self, position: int, graph: CompiledGraph) -> bool:
        """Is a robot at this path position (node, or ``V + edge``) inside the corridor?"""
        V = graph.node_count
        if position < V:
            return position in self.inside
        e = position - V
        return int(graph.edge_source[e]) in self.inside or int(graph.edge_target[e]) in self.inside

    def steps_through(self, entry: int, graph: CompiledGraph) -> int | None:
        """Least steps from ``entry`` (an end) to the other end along the chain; None if one-way."""
        chain = self.chain if entry == self.chain[0] else self.chain[::-1]
        total = 0
        for u, v in zip(chain, chain[1:]):
            e = graph.edge_index.get((u, v))
            if e is None:
                return None
            total += int(graph.edge_tau[e])
        return total


class Corridors:
    """The corridors of a graph, found on demand, and free step distances (lower bounds on time)."""

    def __init__(self, graph: CompiledGraph):
        self.graph = graph
        V = graph.node_count
        self.neighbours: list[set[int]] = [set() for _ in range(V)]
        self.lane_ends: dict[int, tuple[int, int]] = {}
        for e in range(graph.edge_count):
            u, v = int(graph.edge_source[e]), int(graph.edge_target[e])
            self.neighbours[u].add(v)
            self.neighbours[v].add(u)
            self.lane_ends[int(graph.edge_lane[e])] = (u, v)
        self._of: dict[int, Corridor | None] = {}
        self._steps: dict[tuple[int, frozenset[int]], list[float]] = {}

    def of_conflict(self, c: Conflict) -> Corridor | None:
        nodes = (c.index,) if c.kind == "node" else self.lane_ends[c.index]
        for n in nodes:
            corridor = self.of_node(n)
            if corridor is not None:
                return corridor
        return None

    def of_node(self, n: int) -> Corridor | None:
        if n not in self._of:
            self._of[n] = self._walk(n)
        return self._of[n]

    def _walk(self, n: int) -> Corridor | None:
        nb = self.neighbours
        if len(nb[n]) != 2:
            return None
        halves = []
        for first in sorted(nb[n]):
            prev, cur, half = n, first, []
            while len(nb[cur]) == 2 and cur != n:
                half.append(cur)
                prev, cur = cur, next(x for x in nb[cur] if x != prev)
            if cur == n:
                return None  # a cycle of corridor nodes: no ends
            halves.append((half, cur))
        (left, end_l), (right, end_r) = halves
        if end_l == end_r:
            return None
        chain = (end_l, *reversed(left), n, *right, end_r)
        return Corridor(frozenset(chain[1:-1]), chain)

    def steps_from(self, source: int, avoid: frozenset[int]) -> list[float]:
        """Least steps from node ``source`` to every node (edges take tau steps), avoiding ``avoid``."""
        key = (source, avoid)
        if key not in self._steps:
            g = self.graph
            dist = [INF] * g.node_count
            dist[source] = 0
            heap = [(0, source)]
            while heap:
                d, u = heapq.heappop(heap)
                if d > dist[u]:
                    continue
                for e in g.out_edges[u]:
                    v = int(g.edge_target[e])
                    nd = d + int(g.edge_tau[e])
                    if v not in avoid and nd < dist[v]:
                        dist[v] = nd
                        heapq.heappush(heap, (nd, v))
            self._steps[key] = dist
        return self._steps[key]


def _traversal(corridor: Corridor, path: TimedPath, step: int, graph: CompiledGraph) -> tuple[int, int] | None:
    """(entry end, exit end) of the robot's pass through the corridor at ``step`` (or ``step + 1``,
    for a robot about to enter); None unless it enters from one end and leaves by the other."""
    pos = path.positions
    probe = next((i for i in (step, step + 1) if i < len(pos) and corridor.holds(pos[i], graph)), None)
    if probe is None:
        return None
    first = last = probe
    while first > 0 and corridor.holds(pos[first - 1], graph):
        first -= 1
    while last + 1 < len(pos) and corridor.holds(pos[last + 1], graph):
        last += 1
    if first == 0 or last + 1 == len(pos) or pos[first - 1] == pos[last + 1]:
        return None  # starts or ends inside, or turns back
    return pos[first - 1], pos[last + 1]


def corridor_split(corridors: Corridors, c: Conflict, path_a: TimedPath,
                   path_b: TimedPath) -> list[tuple[int, tuple[Constraint, ...]]] | None:
    """Corridor reasoning (Li et al., AIJ 2021): the two children for robots meeting head-on in a
    corridor, or None if the conflict is not such a meeting (then it is split one step at a time).
    ``path_a`` and ``path_b`` are the current paths of robots ``c.a`` and ``c.b``.

    Robot ``a`` passes from end ``x`` to end ``y``, robot ``b`` from ``y`` to ``x``, and neither
    starts inside.  With lower bounds from the free map (edges take ``tau`` steps): ``T_r(n)``
    on the first step robot ``r`` can be on ``n``, ``T'_r(n)`` the same avoiding the corridor,
    ``k_r`` on the steps through it, the children forbid ``y`` to ``a`` at steps ``0..X_a`` and
    ``x`` to ``b`` at ``0..X_b``, with ``X_a = min(T'_a(y) - 1, T_b(x) + k_a)`` and
    ``X_b = min(T'_b(x) - 1, T_a(y) + k_b)``.  No solution breaks both.  If one did, ``a`` would
    first reach ``y`` at some ``A <= X_a < T'_a(y)``, so through the corridor: on ``x`` at some
    step ``s_a``, inside until ``A``.  Likewise ``b``: on ``y`` at ``s_b``, inside until it first
    reaches ``x`` at ``B <= X_b``.  If ``A < s_b``, then ``B >= s_b + k_b > T_a(y) + k_b >= X_b``;
    if ``B < s_a``, then ``A > T_b(x) + k_a >= X_a``; otherwise both are inside at once, in
    opposite order at the start and at the end of that time, and robots on a chain can only
    change order by holding one node or one lane at one step: a conflict.  Used only when the
    current paths break their child's rule, so that both children change something.
    """
    corridor = corridors.of_conflict(c)
    if corridor is None:
        return None
    graph = corridors.graph
    ra, rb = path_a, path_b
    pass_a = _traversal(corridor, ra, c.step, graph)
    pass_b = _traversal(corridor, rb, c.step, graph)
    if pass_a is None or pass_b is None or pass_a != pass_b[::-1]:
        return None
    x, y = pass_a
    k_a, k_b = corridor.steps_through(x, graph), corridor.steps_through(y, graph)
    if k_a is None or k_b is None:
        return None
    start_a, start_b = ra.positions[0], rb.positions[0]
    if start_a in corridor.inside or start_b in corridor.inside:
        return None
    free_a, free_b = corridors.steps_from(start_a, frozenset()), corridors.steps_from(start_b, frozenset())
    avoid_a, avoid_b = corridors.steps_from(start_a, corridor.inside), corridors.steps_from(start_b, corridor.inside)
    limit_a = min(avoid_a[y] - 1, free_b[x] + k_a)
    limit_b = min(avoid_b[x] - 1, free_a[y] + k_b)
    if not (limit_a < INF and limit_b < INF):
        return None
    limit_a, limit_b = int(limit_a), int(limit_b)
    if ra.positions.index(y) > limit_a or rb.positions.index(x) > limit_b:
        return None
    return [(c.a, tuple(Constraint(c.a, "node", y, t) for t in range(limit_a + 1))),
            (c.b, tuple(Constraint(c.b, "node", x, t) for t in range(limit_b + 1)))]
