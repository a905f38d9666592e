"""The reservation table's bookkeeping that searches lean on, against what it holds."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from chronofleet.shared.compiled import CompiledGraph
from chronofleet.shared.graph import grid_from_passable
from chronofleet.shared.reservations import ReservationTable, TimedPath

GRAPH = CompiledGraph.from_graph(grid_from_passable([[True] * 6 for _ in range(6)], name="open"))

# one robot per row, waiting on its row's first node for a while: paths never meet
_ops = st.lists(st.tuples(st.sampled_from(["reserve", "release", "forget", "truncate"]),
                          st.integers(0, 5), st.integers(0, 40), st.integers(1, 30)), max_size=60)


@given(_ops)
@settings(max_examples=150, deadline=None)
def test_last_step_is_always_the_end_of_the_path_that_ends_last(ops):
    # kept incrementally (with 5,000 robots a pass over every path before every search was a
    # fifth of the daemon's time), it must still say exactly what a pass would
    table = ReservationTable(GRAPH)
    for op, row, a, b in ops:
        robot, node = f"r{row}", int(GRAPH.node_index[f"0,{row}"])
        path = table.path_of(robot)
        if op == "reserve" and path is None:
            table.reserve(robot, TimedPath(a, [node] * b), park=False)
        elif op == "release":
            table.release(robot)
        elif op == "forget":
            table.forget_before(a)
        elif op == "truncate" and path is not None and path.first_step <= a:
            table.truncate(robot, a)
        ends = [table.path_of(r).last_step for r in table.robots]
        assert table.last_step == max(ends, default=-1)
