"""The environment every planner searches: states (node, heading), priced moves, and a heuristic.

Planners are written once against this interface (in the spirit of libMultiRobotPlanning's
environment classes), so every planner runs on every map type: grids, native graphs and Open-RMF
nav graphs all compile to the same states.

A *state* is a node together with the heading the robot has there: the exit angle of the edge it
arrived by, or "free" before its first move.  Only headings that can actually occur at a node are
states, so a grid node has at most five (four directions and free).  A *move* from state ``s``
follows one out-edge of its node and lands in the state (target, exit heading of the edge).  Its
price is ``wd * d + wp * P(turn) + w_wait * rotation_steps`` (see :mod:`chronofleet.shared.costs`).

The heuristic is the exact cost-to-go of a single robot on the empty map, from every state to a
goal node, found by one backward Dijkstra over the state graph.  It is admissible and consistent,
so a best-first search that adds it (A*) returns exactly the Dijkstra optimum while looking at far
fewer states.  The hot path uses a compiled Dijkstra (Dial's buckets where the costs are whole
quanta, :mod:`chronofleet.shared.bucket_dijkstra`); :meth:`SearchSpace.cost_to_go_reference`
is the same computation in plain Python, kept as the readable model and checked against it.
"""

from __future__ import annotations

import heapq
import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Protocol

import numpy as np

from chronofleet.shared.compiled import CompiledGraph
from chronofleet.shared.costs import CostModel

if TYPE_CHECKING:
    from scipy.sparse import csr_matrix

    from chronofleet.shared.bucket_dijkstra import QuantizedGraph

INF = math.inf
HEURISTIC_CACHE_BYTES = 192 * 2**20
"""What each per-goal cache of heuristic tables may hold (at least :data:`MIN_CACHED_TABLES`
tables): enough for every goal of 1,000 robots on the MovingAI warehouse, whose retries
otherwise computed every table again in each attempt (512 tables, 600 robots: 2,400 tables
for 600 goals)."""
MIN_CACHED_TABLES = 512
BOUND_CACHED_TABLES = 64
"""Tables kept per cache for a space with a lower bound (:meth:`SearchSpace.with_lower_bound`):
a bound is made again in about a millisecond, and every table kept is memory the process takes
afresh (page faults made the first 170 tables of a LoRR warehouse cost 5.7 ms each, against
1 ms once freed memory was reused)."""
_ZERO_WEIGHT = 1e-12  # SciPy treats stored zeros as missing edges; real zero costs become this


class LowerBound(Protocol):
    """Tables that bound a single robot's cost-to-go from below, made per goal on demand."""

    def cost_to_go(self, goal: int) -> np.ndarray:
        """A lower bound on the least cost from every state to node ``goal`` (inf: unreachable)."""
        ...

    def excess_to_go(self, goal: int) -> np.ndarray:
        """A lower bound on the least cost above the cheapest step per step (:meth:`SearchSpace.excess_to_go`)."""
        ...


@dataclass(frozen=True)
class Move:
    """One priced move out of a state (everything the time-expanded searches need, as ints)."""

    next_state: int
    target: int
    edge: int
    lane: int
    tau: int
    rotation: int
    cost: float


class SearchSpace:
    """States, moves and heuristics of one compiled graph under one cost model."""

    def __init__(self, graph: CompiledGraph, cost_model: CostModel, heuristic_cache: int | None = None):
        self.graph = graph
        self.cost_model = cost_model
        free = graph.free_heading
        headings_at: list[set[int]] = [{free} for _ in range(graph.node_count)]
        for e in range(graph.edge_count):
            headings_at[int(graph.edge_target[e])].add(int(graph.edge_exit[e]))
        self.state_node: list[int] = []
        self.state_heading: list[int] = []
        self._state_of: dict[tuple[int, int], int] = {}
        self.states_at: list[list[int]] = []
        for node, hs in enumerate(headings_at):
            ids = []
            for h in sorted(hs):
                self._state_of[(node, h)] = len(self.state_node)
                ids.append(len(self.state_node))
                self.state_node.append(node)
                self.state_heading.append(h)
            self.states_at.append(ids)
        self.moves: list[tuple[Move, ...]] = [self._build_moves(s) for s in range(len(self.state_node))]
        self.min_step_cost = self._min_step_cost()
        self.max_rotation = max((m.rotation for moves in self.moves for m in moves), default=0)
        """The most rotation steps any move needs (0: turns are instant)."""
        self._reverse = self._reverse_matrix(lambda m: m.cost)
        self._reverse_excess = self._reverse_matrix(
            lambda m: max(0.0, m.cost - self.min_step_cost * (m.rotation + m.tau)))
        self._cost_to_go: OrderedDict[int, np.ndarray] = OrderedDict()
        self._excess_to_go: OrderedDict[int, np.ndarray] = OrderedDict()
        self._cache_size = heuristic_cache if heuristic_cache is not None else max(
            MIN_CACHED_TABLES, HEURISTIC_CACHE_BYTES // (8 * max(1, self.state_count)))
        self._move_arrays: MoveArrays | None = None
        self._quantized: dict[int, "QuantizedGraph | None"] = {}
        self.lower_bound: LowerBound | None = None
        """Where :meth:`cost_to_go` and :meth:`excess_to_go` come from if not the exact Dijkstra
        (:meth:`with_lower_bound`)."""
        self.made_elsewhere: Callable[[int], np.ndarray | None] | None = None
        """Asked by :meth:`cost_to_go` for a goal's table before it makes one: a shell that makes
        tables ahead in another thread (the daemon) hands over the one it made (or None)."""

    def with_lower_bound(self, bound: "LowerBound") -> "SearchSpace":
        """This space with ``bound``'s tables in place of the exact cost-to-go and excess tables.

        The copy shares the states, moves and their arrays (nothing is built again) and has
        caches of its own, so other users of this space keep the exact tables.  ``bound`` must be
        admissible and consistent (then the searches still return the optimum; they may look at
        more states): the grid bound on large maps (:mod:`chronofleet.shared.grid_bound`), which the fleet and
        ``reservation-dijkstra``'s completion use.
        """
        import copy

        self.move_arrays()  # built once, shared
        other = copy.copy(self)
        other._cost_to_go = OrderedDict()
        other._excess_to_go = OrderedDict()
        other._cache_size = min(self._cache_size, BOUND_CACHED_TABLES)
        other.lower_bound = bound
        return other

    # -- states ---------------------------------------------------------------------------
    @property
    def state_count(self) -> int:
        return len(self.state_node)

    def state(self, node: int, heading: int | None = None) -> int:
        """The state id of ``node`` with ``heading`` (a heading index, or None for free)."""
        h = self.graph.free_heading if heading is None else heading
        try:
            return self._state_of[(node, h)]
        except KeyError:
            raise ValueError(f"heading index {h} never occurs at node {self.graph.node_ids[node]!r}") from None

    def heading_state(self, node: int, angle: float | None) -> int:
        """State for a robot on ``node`` facing ``angle`` degrees (None: unknown).

        A heading that no lane arrives with (a robot placed by hand) is treated as unknown.
        """
        if angle is None:
            return self.state(node)
        from chronofleet.shared.graph import normalize_angle

        a = normalize_angle(angle)
        for s in self.states_at[node]:
            h = self.state_heading[s]
            if h < len(self.graph.headings) and abs(self.graph.headings[h] - a) < 1e-6:
                return s
        return self.state(node)

    def _build_moves(self, state: int) -> tuple[Move, ...]:
        g, cm = self.graph, self.cost_model
        node, h = self.state_node[state], self.state_heading[state]
        heading = None if h == g.free_heading else g.headings[h]
        moves = []
        for e in g.out_edges[node]:
            entry = g.headings[int(g.edge_entry[e])]
            target = int(g.edge_target[e])
            moves.append(Move(
                next_state=self._state_of[(target, int(g.edge_exit[e]))],
                target=target,
                edge=e,
                lane=int(g.edge_lane[e]),
                tau=int(g.edge_tau[e]),
                rotation=cm.rotation_time(heading, entry),
                cost=cm.move_cost(heading, float(g.edge_distance[e]), entry),
            ))
        return tuple(moves)

    def _min_step_cost(self) -> float:
        """The least any single time step can cost before arrival (waiting or moving).

        It turns "the goal is still reserved for d more steps" into a lower bound on the cost
        still to pay, which keeps searches from exploring every way of waiting.
        """
        best = self.cost_model.wait_cost
        g = self.graph
        for e in range(g.edge_count):
            best = min(best, self.cost_model.wd * float(g.edge_distance[e]) / int(g.edge_tau[e]))
        return best

    def move_arrays(self) -> "MoveArrays":
        """The states and moves as flat arrays, for compiled searches (built once, then cached)."""
        if self._move_arrays is None:
            self._move_arrays = MoveArrays.of(self)
        return self._move_arrays

    # -- heuristic ------------------------------------------------------------------------
    def _reverse_matrix(self, weight) -> csr_matrix:
        """The state graph reversed (to search back from a goal), with ``weight(move)`` on arcs."""
        from scipy.sparse import csr_matrix  # here, not at import: half a second that `audit` or `swarm` never needs

        rows, cols, data = [], [], []
        best: dict[tuple[int, int], float] = {}
        for s, moves in enumerate(self.moves):
            for m in moves:
                key = (m.next_state, s)
                w = weight(m)
                if w < best.get(key, INF):
                    best[key] = w
        for (r, c), w in best.items():
            rows.append(r)
            cols.append(c)
            data.append(max(w, _ZERO_WEIGHT))
        n = self.state_count
        return csr_matrix((np.array(data), (np.array(rows), np.array(cols))), shape=(n, n))

    def cost_to_go(self, goal: int) -> np.ndarray:
        """Least cost from every state to node ``goal`` on the empty map (inf if unreachable)."""
        if self.made_elsewhere is not None and goal not in self._cost_to_go:
            made = self.made_elsewhere(goal)
            if made is not None:
                self.keep_cost_to_go(goal, made)
                return made
        return self._backward(goal, self._reverse, self._cost_to_go)

    def excess_to_go(self, goal: int) -> np.ndarray:
        """Least cost *above* ``min_step_cost`` per step from every state to ``goal``.

        Every step before arrival costs at least ``min_step_cost``; what a path pays beyond that
        (turns, rotation, distance not a whole number of steps) is its excess.  So a robot at
        state s at step t that may only stop on the goal from step G on still has to pay at
        least ``min_step_cost * (G - t) + excess_to_go[s]``: a much tighter bound than either
        term alone when the goal frees up late.
        """
        return self._backward(goal, self._reverse_excess, self._excess_to_go)

    def _backward(self, goal: int, matrix: csr_matrix, cache: OrderedDict) -> np.ndarray:
        cached = cache.get(goal)
        if cached is not None:
            cache.move_to_end(goal)
            return cached
        dist = self._least_costs_to(goal, matrix)
        self._keep(goal, dist, cache)
        return dist

    def _least_costs_to(self, goal: int, matrix: csr_matrix) -> np.ndarray:
        """Least costs from every state to ``goal`` over ``matrix`` (no cache, no shared state).

        Dial's buckets when the costs are whole quanta (the default cost model's are), else a
        compiled Dijkstra; both let go of the interpreter lock, and both give SciPy's values bit
        for bit (the searches' tie-breaks depend on them: tests/test_bucket_dijkstra.py).
        """
        if self.lower_bound is not None:
            return self.lower_bound.excess_to_go(goal) if matrix is self._reverse_excess \
                else self.lower_bound.cost_to_go(goal)
        fast = self._bucket_graph(matrix)
        dist = None if fast is None else fast.distances(self.states_at[goal])
        if dist is None:
            from chronofleet.shared.planners.compiled_search import least_costs_to  # numba: loaded by code that plans

            dist = least_costs_to(matrix.indptr, matrix.indices, matrix.data,
                                  np.asarray(self.states_at[goal], dtype=np.int64), self.state_count)
        # undo the tiny weight given to zero-cost moves (the buckets add it up as SciPy does, so
        # both give the searches the same values, bit for bit), staying admissible
        dist = np.maximum(dist - _ZERO_WEIGHT * self.state_count, 0.0)
        dist.setflags(write=False)
        return dist

    def _keep(self, goal: int, dist: np.ndarray, cache: OrderedDict) -> None:
        cache[goal] = dist
        if len(cache) > self._cache_size:
            cache.popitem(last=False)

    def has_cost_to_go(self, goal: int) -> bool:
        """Is ``goal``'s cost-to-go table at hand (no computing needed)?"""
        return goal in self._cost_to_go

    def compute_cost_to_go(self, goal: int) -> np.ndarray:
        """:meth:`cost_to_go` without the cache: safe to run in another thread (it reads only the
        fixed state graph, and lets go of the interpreter lock while it runs), for
        :meth:`keep_cost_to_go` to store in the owner's thread."""
        return self._least_costs_to(goal, self._reverse)

    def keep_cost_to_go(self, goal: int, dist: np.ndarray) -> None:
        """Store a table :meth:`compute_cost_to_go` made (in the thread that plans)."""
        if goal not in self._cost_to_go:
            self._keep(goal, dist, self._cost_to_go)

    def _bucket_graph(self, matrix: csr_matrix) -> "QuantizedGraph | None":
        """``matrix`` for Dial's buckets (:mod:`chronofleet.shared.bucket_dijkstra`) if its costs are whole
        quanta, as the default cost model's are; else None, and the compiled heap Dijkstra runs."""
        key = id(matrix)
        if key not in self._quantized:
            from chronofleet.shared.bucket_dijkstra import QuantizedGraph  # numba loads on first use only

            self._quantized[key] = QuantizedGraph.of(matrix.indptr, matrix.indices, matrix.data)
        return self._quantized[key]

    def forget_heuristics(self) -> None:
        """Empty the per-goal caches of :meth:`cost_to_go` and :meth:`excess_to_go` (benchmarks:
        so that every planner call pays for the tables it uses)."""
        self._cost_to_go.clear()
        self._excess_to_go.clear()

    def cost_to_go_reference(self, goal: int) -> list[float]:
        """The same as :meth:`cost_to_go`, as a plain backward Dijkstra (readable model)."""
        incoming: list[list[tuple[int, float]]] = [[] for _ in range(self.state_count)]
        for s, moves in enumerate(self.moves):
            for m in moves:
                incoming[m.next_state].append((s, m.cost))
        dist = [INF] * self.state_count
        heap = []
        for s in self.states_at[goal]:
            dist[s] = 0.0
            heap.append((0.0, s))
        heapq.heapify(heap)
        while heap:
            d, s = heapq.heappop(heap)
            if d > dist[s]:
                continue
            for prev, w in incoming[s]:
                if d + w < dist[prev]:
                    dist[prev] = d + w
                    heapq.heappush(heap, (d + w, prev))
        return dist

    def free_path_cost(self, start_state: int, goal: int) -> float:
        """A robot's own unconstrained optimum: what it would pay alone on the map."""
        return float(self.cost_to_go(goal)[start_state])


@dataclass(frozen=True)
class MoveArrays:
    """A :class:`SearchSpace` as integer and float arrays, in the same order as its objects.

    The moves of state ``s`` are ``ptr[s] .. ptr[s+1]-1`` (CSR), in the order of ``space.moves[s]``,
    so a compiled search that walks them meets the moves, and breaks ties, as the readable one
    does.  The states of node ``n`` are ``node_first_state[n] .. + node_state_count[n] - 1``
    (states are numbered node by node).
    """

    ptr: np.ndarray
    next_state: np.ndarray
    target: np.ndarray
    edge: np.ndarray
    lane: np.ndarray
    tau: np.ndarray
    rotation: np.ndarray
    cost: np.ndarray
    state_node: np.ndarray
    node_first_state: np.ndarray
    node_state_count: np.ndarray
    zeros: np.ndarray
    """One zero per state: the excess bound where a search needs none."""

    @classmethod
    def of(cls, space: SearchSpace) -> "MoveArrays":
        zeros = np.zeros(space.state_count, dtype=np.float64)
        zeros.setflags(write=False)  # read-only like the cost-to-go tables, so one compiled variant serves
        moves = [m for ms in space.moves for m in ms]
        ptr = np.zeros(space.state_count + 1, dtype=np.int64)
        ptr[1:] = np.cumsum([len(ms) for ms in space.moves])
        first = np.array([ids[0] for ids in space.states_at], dtype=np.int64)
        if any(ids != list(range(ids[0], ids[0] + len(ids))) for ids in space.states_at):
            raise ValueError("the states of a node must be numbered one after another")
        ints = np.array([(m.next_state, m.target, m.edge, m.lane, m.tau, m.rotation) for m in moves],
                        dtype=np.int64).reshape(-1, 6).T.copy()
        return cls(
            ptr=ptr,
            next_state=ints[0],
            target=ints[1],
            edge=ints[2],
            lane=ints[3],
            tau=ints[4],
            rotation=ints[5],
            cost=np.array([m.cost for m in moves], dtype=np.float64),
            state_node=np.array(space.state_node, dtype=np.int64),
            node_first_state=first,
            node_state_count=np.array([len(ids) for ids in space.states_at], dtype=np.int64),
            zeros=zeros,
        )
