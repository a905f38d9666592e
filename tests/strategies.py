"""Hypothesis strategies for random maps and robots, shared by the property tests."""

from __future__ import annotations

from hypothesis import strategies as st

from chronofleet.shared.graph import Graph, grid_from_passable


@st.composite
def grids(draw, min_side: int = 3, max_side: int = 7, max_block: float = 0.3) -> Graph:
    """A random grid with some blocked cells (possibly disconnected)."""
    w = draw(st.integers(min_side, max_side))
    h = draw(st.integers(min_side, max_side))
    density = draw(st.floats(0.0, max_block))
    cells = draw(st.lists(st.floats(0, 1), min_size=w * h, max_size=w * h))
    passable = [[cells[y * w + x] >= density for x in range(w)] for y in range(h)]
    passable[0][0] = True
    return grid_from_passable(passable, name=f"grid{w}x{h}")


@st.composite
def weighted_graphs(draw, min_nodes: int = 4, max_nodes: int = 9) -> Graph:
    """A random planar-ish graph with long edges (tau 1..3) and some one-way lanes."""
    n = draw(st.integers(min_nodes, max_nodes))
    g = Graph(name="random-graph")
    for i in range(n):
        g.add_node(f"n{i}", draw(st.integers(0, 6)), draw(st.integers(0, 6)))
    # a spanning path keeps most of it connected, then random extra lanes
    pairs = [(i, i + 1) for i in range(n - 1)]
    pairs += draw(st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)), max_size=2 * n))
    for a, b in pairs:
        if a == b or g.has_edge(f"n{a}", f"n{b}") or g.has_edge(f"n{b}", f"n{a}"):
            continue
        weight = draw(st.sampled_from([1.0, 1.0, 1.5, 2.0, 2.5]))
        one_way = draw(st.booleans()) and draw(st.booleans())
        g.add_edge(f"n{a}", f"n{b}", weight, two_way=not one_way)
    return g


def maps():
    return st.one_of(grids(), weighted_graphs())
