"""Dial's buckets (shared/bucket_dijkstra.py) give the readable backward Dijkstra's distances.

The heuristic tables of every planner come from them whenever the costs are whole quanta, so
they are checked against :meth:`SearchSpace.cost_to_go_reference` (a plain heap Dijkstra) on
random maps and cost models, and against SciPy where there is no quantum.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from chronofleet.shared.bucket_dijkstra import QuantizedGraph, distances_in_quanta, quantize
from chronofleet.shared.costs import CostModel, TurnPenalty
from chronofleet.shared.graph import grid_from_passable
from chronofleet.shared.planners.joint_steps import JointSteps
from tests.strategies import maps


def test_quantize_finds_the_common_quantum_and_refuses_real_numbers():
    quantum, units = quantize(np.array([0.2, 1.0, 1.8, 1e-12, 0.6]))
    assert math.isclose(quantum, 0.2)
    assert units.tolist() == [1, 5, 9, 0, 3]
    quantum, units = quantize(np.array([0.5, 0.75]))
    assert math.isclose(quantum, 0.25) and units.tolist() == [2, 3]
    assert quantize(np.array([1.0, math.sqrt(2)])) is None
    assert quantize(np.array([1.0, np.inf])) is None


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 30), arcs=st.lists(st.tuples(st.integers(0, 29), st.integers(0, 29), st.integers(0, 6)),
                                            max_size=120),
       sources=st.lists(st.integers(0, 29), min_size=1, max_size=3))
def test_buckets_equal_a_heap_dijkstra_on_random_graphs(n, arcs, sources):
    arcs = [(a % n, b % n, w) for a, b, w in arcs]
    sources = sorted({s % n for s in sources})
    order = sorted(range(len(arcs)), key=lambda k: arcs[k][0])
    indptr = np.zeros(n + 1, dtype=np.int64)
    for a, _, _ in arcs:
        indptr[a + 1] += 1
    indptr = np.cumsum(indptr)
    indices = np.array([arcs[k][1] for k in order], dtype=np.int64)
    units = np.array([arcs[k][2] for k in order], dtype=np.int64)
    got, sums = distances_in_quanta(indptr, indices, units, units * 0.5, np.array(sources, dtype=np.int64))
    assert np.array_equal(sums, np.where(got < 0, np.inf, got * 0.5))
    # the model: a plain heap Dijkstra (zero weights included, parallel arcs included)
    import heapq

    best = [math.inf] * n
    heap = [(0, s) for s in sources]
    for s in sources:
        best[s] = 0
    while heap:
        d, u = heapq.heappop(heap)
        if d > best[u]:
            continue
        for k in range(indptr[u], indptr[u + 1]):
            if d + units[k] < best[indices[k]]:
                best[indices[k]] = d + units[k]
                heapq.heappush(heap, (d + units[k], int(indices[k])))
    assert [(-1 if b == math.inf else b) for b in best] == got.tolist()


COST_MODELS = [CostModel(), CostModel(wd=1.0, wp=0.0), CostModel(wd=0.2, wp=0.8, rotation_steps=1),
               CostModel(wd=0.3, wp=0.5, w_wait=0.1, penalty=TurnPenalty(quarter=1.0, u_turn=3.0))]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(graph=maps(), model=st.sampled_from(COST_MODELS), data=st.data())
def test_heuristic_tables_equal_the_readable_backward_dijkstra(graph, model, data):
    compiled = graph.compile()
    space = compiled.search_space(model)
    goal = data.draw(st.integers(0, compiled.node_count - 1))
    fast = space.cost_to_go(goal)
    slow = np.array(space.cost_to_go_reference(goal))
    assert np.array_equal(np.isfinite(fast), np.isfinite(slow))
    assert np.allclose(fast[np.isfinite(fast)], slow[np.isfinite(slow)], atol=1e-9)
    excess = space.excess_to_go(goal)
    assert np.array_equal(np.isfinite(excess), np.isfinite(slow))
    assert (excess[np.isfinite(excess)] >= -1e-12).all()
    assert (excess[np.isfinite(excess)] <= fast[np.isfinite(fast)] + 1e-9).all()


def test_default_cost_model_on_a_grid_uses_the_buckets_and_a_sqrt2_graph_keeps_scipy():
    passable = [[True] * 6 for _ in range(5)]
    passable[2][1:5] = [False] * 4
    space = grid_from_passable(passable).compile().search_space(CostModel())
    assert space._bucket_graph(space._reverse) is not None
    from chronofleet.shared.graph import Graph

    g = Graph(name="diagonal")
    for name, x, y in (("a", 0, 0), ("b", 1, 1), ("c", 2, 1)):
        g.add_node(name, x, y)
    g.add_edge("a", "b", math.sqrt(2))
    g.add_edge("b", "c", 1.0)
    space = g.compile().search_space(CostModel(wd=1.0, wp=0.0))
    assert space._bucket_graph(space._reverse) is None  # no quantum: SciPy's Dijkstra
    table = space.cost_to_go(2)
    assert np.allclose(table, space.cost_to_go_reference(2))


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(graph=maps(), data=st.data())
def test_lacams_steps_to_go_equal_scipys(graph, data):
    compiled = graph.compile()
    model = JointSteps(compiled.search_space(CostModel()))
    goal = data.draw(st.integers(0, compiled.node_count - 1))
    V = compiled.node_count
    reverse = csr_matrix((compiled.edge_tau.astype(np.float64), (compiled.edge_target, compiled.edge_source)),
                         shape=(V, V))
    assert np.array_equal(model.steps_to_go(goal), dijkstra(reverse, directed=True, indices=goal))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(graph=maps(), model=st.sampled_from(COST_MODELS), data=st.data())
def test_heuristic_tables_equal_scipys_bit_for_bit(graph, model, data):
    """The searches break ties on these values: they must be SciPy's exactly, not just close."""
    from chronofleet.shared.search_space import _ZERO_WEIGHT

    compiled = graph.compile()
    space = compiled.search_space(model)
    goal = data.draw(st.integers(0, compiled.node_count - 1))
    for table, matrix in ((space.cost_to_go(goal), space._reverse), (space.excess_to_go(goal), space._reverse_excess)):
        scipy = dijkstra(matrix, directed=True, indices=space.states_at[goal], min_only=True)
        assert np.array_equal(table, np.maximum(scipy - _ZERO_WEIGHT * space.state_count, 0.0))


def test_warehouse_tables_equal_scipys_bit_for_bit():
    from pathlib import Path

    from chronofleet.files.maps import load_map
    from chronofleet.shared.search_space import _ZERO_WEIGHT

    path = Path(__file__).resolve().parent.parent / "maps" / "warehouse-10-20-10-2-1.map"
    space = load_map(path).compile().search_space(CostModel())
    assert space._bucket_graph(space._reverse) is not None
    for goal in range(0, space.graph.node_count, 397):
        for table, matrix in ((space.cost_to_go(goal), space._reverse),
                              (space.excess_to_go(goal), space._reverse_excess)):
            scipy = dijkstra(matrix, directed=True, indices=space.states_at[goal], min_only=True)
            assert np.array_equal(table, np.maximum(scipy - _ZERO_WEIGHT * space.state_count, 0.0))


def test_quantized_graph_marks_unreachable_nodes_inf():
    g = QuantizedGraph(np.array([0, 1, 1, 1]), np.array([1]), 0.5, np.array([3]))
    assert g.distances([0]).tolist() == [0.0, 1.5, math.inf]


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 30), arcs=st.lists(st.tuples(st.integers(0, 29), st.integers(0, 29),
                                                     st.floats(1e-3, 10.0, allow_nan=False)), max_size=120),
       sources=st.lists(st.integers(0, 29), min_size=1, max_size=3))
def test_the_compiled_fallback_dijkstra_equals_scipys_where_there_is_no_quantum(n, arcs, sources):
    """Costs that are not whole quanta (an Open-RMF graph's real distances) take the compiled
    Dijkstra of compiled_search, which, unlike SciPy's, lets the daemon's worker thread run
    beside the event loop; its distances are SciPy's."""
    from chronofleet.shared.planners.compiled_search import least_costs_to

    best: dict[tuple[int, int], float] = {}
    for a, b, w in arcs:
        best[(a % n, b % n)] = min(w, best.get((a % n, b % n), math.inf))
    rows = [a for a, _ in best]
    cols = [b for _, b in best]
    matrix = csr_matrix((np.array(list(best.values()), dtype=float), (rows, cols)), shape=(n, n))
    starts = np.array(sorted({s % n for s in sources}), dtype=np.int64)
    ours = least_costs_to(matrix.indptr, matrix.indices, matrix.data, starts, n)
    theirs = dijkstra(matrix, directed=True, indices=starts, min_only=True)
    assert np.array_equal(np.isfinite(ours), np.isfinite(theirs))
    assert np.allclose(ours[np.isfinite(ours)], theirs[np.isfinite(theirs)], rtol=0, atol=1e-9)
