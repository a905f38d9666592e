"""A cheap lower bound on the cost-to-go on large grids: no exact table per goal.

Used by the fleet (``Fleet(heuristic="auto")``) and by ``reservation-dijkstra`` with its
completion (``heuristic="auto"``), both from :data:`GRID_BOUND_STATES` states on.

Every search needs, for its goal, a lower bound on the cost still to pay from each (node,
heading) state.  The planners' default is the exact single-robot cost-to-go on the empty map, one
backward Dijkstra over all states per goal (:meth:`SearchSpace.cost_to_go`).  On the League of
Robot Runners' 500 x 140 warehouses that is 141,000 states and 25-35 ms a goal on this machine,
and a lifelong fleet needs one for nearly every errand: with 1,000 robots on warehouse_large it
was 43 of 60 s of planning (the searches themselves: 2.6 s), and with 5,000 robots step 0 alone
would be 5,000 tables, minutes.  Errands name some 15,000 distinct cells, so no cache helps.

On a grid of unit moves in four directions (every LoRR and MovingAI map) a bound of nearly the
same strength costs a breadth-first walk over the *nodes* (a quarter of the states) and one pass
over the states, about a millisecond, compiled:

    h(state) = C0 * steps(node -> goal) + turns(heading, goal - node)

* ``steps`` is the least number of moves from the node to the goal around the walls (a
  breadth-first walk back from the goal over the map's directed edges); every move costs at
  least ``C0`` (the cheapest straight move or first move, ``wd`` by default);
* ``turns`` is what the turns still to make cost at least, from where the goal lies relative to
  the robot and its heading, whatever the walls: nothing if the goal is straight ahead (or the
  robot stands on it); one quarter turn if it lies to a side, ahead or level; a reversal (two
  quarter turns or a U-turn, whichever is cheaper) if it lies behind.  A robot that has not
  moved yet (heading unknown) needs one quarter turn unless the goal is on its row or column.

Both parts are lower bounds of separate parts of a path's cost (its number of moves, the turns
among them), so their sum is one (admissible), and no move lowers it by more than the move
costs (consistent: a straight move never brings the goal onto the robot's ray from off it, a
quarter turn lowers ``turns`` by at most a quarter turn, a U-turn by at most a reversal).  A*
with a consistent bound returns the optimum, the same cost as with the exact table; it only
looks at more states where walls force detours and turns the bound does not see (on
warehouse_large, measured in ``bench/results/lifelong.md``).  The same holds for the *excess*
bound (cost above the cheapest step per step, for goals that free up late): the moves' excess
classes in place of their costs.

The per-move constants are read off the search space's own moves (each move classed by the
angle between the robot's heading vector and the move's vector: straight, quarter, reversal),
so a cost model with other penalties or rotation time is bounded correctly.  A map that is not
such a grid (diagonals, long lanes, an Open-RMF graph) gets None from :func:`grid_bound`, and
the exact tables stay.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from chronofleet.shared import numba_cache
from chronofleet.shared.graph import Graph
from chronofleet.shared.search_space import SearchSpace

numba_cache.settle(__file__)  # before numba is imported: it reads NUMBA_CACHE_DIR on import

from numba import njit  # noqa: E402

STRAIGHT, QUARTER, REVERSE = 0, 1, 2
GRID_BOUND_STATES = 40_000
"""From this many states on, a fleet on a grid uses the bound (``Fleet(heuristic="auto")``);
below, exact tables are cheap (the MovingAI warehouse's 23,000 states: 3-4 ms a table) and
the searches they guide look at the fewest states."""
TOLERANCE = 1e-9


@dataclass(frozen=True)
class GridBound:
    """The bound of the module's doc on one grid: what :meth:`tables` needs, as arrays."""

    space: SearchSpace
    reverse_ptr: np.ndarray
    """CSR over nodes: the sources of the edges into node ``v`` are ``reverse_src[ptr[v]:ptr[v+1]]``."""
    reverse_src: np.ndarray
    node_x: np.ndarray
    node_y: np.ndarray
    heading_x: np.ndarray
    """Per heading index (the free heading last, as 0): the unit vector of a move with that exit heading."""
    heading_y: np.ndarray
    state_node: np.ndarray
    state_heading: np.ndarray
    free_heading: int
    step_cost: float
    """``C0``: the least a move costs."""
    quarter: float
    """The least a quarter turn adds to a move."""
    reverse: float
    """The least a reversal adds (a U-turn, or two quarter turns)."""
    step_excess: float
    quarter_excess: float
    reverse_excess: float
    weight: float = 1.0
    """The bound times this (weighted A*: a path within ``weight`` times the least cost; 1: the optimum)."""

    def cost_to_go(self, goal: int) -> np.ndarray:
        """The bound from every state to node ``goal`` (inf where the goal cannot be reached)."""
        w = self.weight
        return self._table(goal, w * self.step_cost, w * self.quarter, w * self.reverse)

    def excess_to_go(self, goal: int) -> np.ndarray:
        """The bound on the cost above the cheapest step per step (``SearchSpace.excess_to_go``)."""
        w = self.weight
        return self._table(goal, w * self.step_excess, w * self.quarter_excess, w * self.reverse_excess)

    def _table(self, goal: int, step: float, quarter: float, reverse: float) -> np.ndarray:
        out = np.empty(len(self.state_node), dtype=np.float64)
        _fill_bound(self.reverse_ptr, self.reverse_src, goal, self.node_x, self.node_y, self.heading_x,
                    self.heading_y, self.state_node, self.state_heading, self.free_heading, step, quarter,
                    reverse, out)
        out.setflags(write=False)  # like the exact tables: one compiled variant of the search serves both
        return out


def grid_bound(graph: Graph, space: SearchSpace, *, weight: float = 1.0) -> GridBound | None:
    """The bound for ``space`` on ``graph`` if it is a grid of unit moves in four directions, else None.

    A grid here: every edge has distance 1 and takes one step, enters and leaves with the same
    angle, and goes one unit along x or y (by the nodes' coordinates); every heading index is
    always the same one of the four vectors, and headings' angles differ as their vectors do.
    """
    compiled = space.graph
    if compiled.edge_count == 0:
        return None
    if not (np.all(compiled.edge_tau == 1) and np.allclose(compiled.edge_distance, 1.0)
            and np.array_equal(compiled.edge_entry, compiled.edge_exit)):
        return None
    node_x = np.array([graph.nodes[n].x for n in compiled.node_ids], dtype=np.float64)
    node_y = np.array([graph.nodes[n].y for n in compiled.node_ids], dtype=np.float64)
    src, dst = compiled.edge_source, compiled.edge_target
    dx, dy = node_x[dst] - node_x[src], node_y[dst] - node_y[src]
    if not np.all(np.isclose(np.abs(dx) + np.abs(dy), 1.0) & (np.isclose(dx, 0.0) | np.isclose(dy, 0.0))):
        return None
    free = compiled.free_heading
    hx, hy = np.zeros(free + 1), np.zeros(free + 1)
    for h in range(free):
        mine = compiled.edge_exit == h
        if mine.any():
            vx, vy = np.rint(dx[mine]), np.rint(dy[mine])
            if not (np.all(vx == vx[0]) and np.all(vy == vy[0])):
                return None  # one heading, several directions: not a grid in this sense
            hx[h], hy[h] = vx[0], vy[0]
    # the cost model prices turns by angle: those angles must agree with the vectors' angles
    for a in range(free):
        for b in range(free):
            if (hx[a] or hy[a]) and (hx[b] or hy[b]):
                dot = hx[a] * hx[b] + hy[a] * hy[b]
                vector_turn = 0.0 if dot > 0.5 else 180.0 if dot < -0.5 else 90.0
                d = (compiled.headings[a] - compiled.headings[b]) % 360.0
                if abs(min(d, 360.0 - d) - vector_turn) > 1e-6:
                    return None
    # the least each class of move costs (and adds as excess), from the space's own moves
    # (over the space's move arrays, which its compiled search uses anyway: a loop over the
    # move objects took 1.1 s on MovingAI's Berlin_1_256, 229,752 states)
    arrays = space.move_arrays()
    heading = np.repeat(np.asarray(space.state_heading, dtype=np.int64), np.diff(arrays.ptr))
    e = arrays.edge
    dot = hx[heading] * dx[e] + hy[heading] * dy[e]
    kind = np.where(dot > 0.5, STRAIGHT, np.where(dot < -0.5, REVERSE, QUARTER))
    excess = np.maximum(0.0, arrays.cost - space.min_step_cost * (arrays.rotation + arrays.tau))
    least: dict[str | int, float] = {}
    least_excess: dict[str | int, float] = {}
    for key, mine in (("free", heading == free), (STRAIGHT, (heading != free) & (kind == STRAIGHT)),
                      (QUARTER, (heading != free) & (kind == QUARTER)), (REVERSE, (heading != free) & (kind == REVERSE))):
        least[key] = float(arrays.cost[mine].min()) if mine.any() else math.inf
        least_excess[key] = float(excess[mine].min()) if mine.any() else math.inf
    step = min(least["free"], least[STRAIGHT])
    step_excess = min(least_excess["free"], least_excess[STRAIGHT])
    if not math.isfinite(step):
        return None
    quarter = max(0.0, least[QUARTER] - step) if math.isfinite(least[QUARTER]) else 0.0
    reverse = max(0.0, min(least[REVERSE] - step, 2 * quarter)) if math.isfinite(least[REVERSE]) else 2 * quarter
    quarter_e = max(0.0, least_excess[QUARTER] - step_excess) if math.isfinite(least_excess[QUARTER]) else 0.0
    reverse_e = max(0.0, min(least_excess[REVERSE] - step_excess, 2 * quarter_e)) \
        if math.isfinite(least_excess[REVERSE]) else 2 * quarter_e
    # a map without some class of move (no U-turns anywhere) bounds its turns by the quarters only
    order = np.argsort(dst, kind="stable")
    ptr = np.zeros(compiled.node_count + 1, dtype=np.int64)
    np.add.at(ptr, dst + 1, 1)
    ptr = np.cumsum(ptr)
    return GridBound(
        space=space, reverse_ptr=ptr, reverse_src=np.ascontiguousarray(src[order], dtype=np.int64),
        node_x=node_x, node_y=node_y, heading_x=hx, heading_y=hy,
        state_node=np.asarray(space.state_node, dtype=np.int64),
        state_heading=np.asarray(space.state_heading, dtype=np.int64), free_heading=free,
        step_cost=step, quarter=quarter, reverse=reverse,
        step_excess=step_excess, quarter_excess=quarter_e, reverse_excess=reverse_e, weight=weight)


@njit(cache=True, nogil=True)  # nogil: the daemon makes tables in a worker thread
def _fill_bound(ptr, src, goal, node_x, node_y, hx, hy, state_node, state_heading, free, step, quarter, reverse,
                out):  # pragma: no cover - compiled
    """The bound of the module's doc into ``out``: a breadth-first walk back from ``goal``, then
    one pass over the states."""
    n = node_x.shape[0]
    steps = np.full(n, -1, dtype=np.int64)
    queue = np.empty(n, dtype=np.int64)
    steps[goal] = 0
    queue[0] = goal
    head = 0
    tail = 1
    while head < tail:
        v = queue[head]
        head += 1
        for k in range(ptr[v], ptr[v + 1]):
            u = src[k]
            if steps[u] < 0:
                steps[u] = steps[v] + 1
                queue[tail] = u
                tail += 1
    gx = node_x[goal]
    gy = node_y[goal]
    for s in range(state_node.shape[0]):
        node = state_node[s]
        if steps[node] < 0:
            out[s] = np.inf
            continue
        ox = gx - node_x[node]
        oy = gy - node_y[node]
        on_x = abs(ox) < 1e-9
        on_y = abs(oy) < 1e-9
        turns = 0.0
        h = state_heading[s]
        if on_x and on_y:
            turns = 0.0
        elif h == free:
            turns = 0.0 if (on_x or on_y) else quarter
        else:
            ahead = ox * hx[h] + oy * hy[h]
            side = ox * hy[h] - oy * hx[h]
            if abs(side) < 1e-9:
                turns = 0.0 if ahead > 0 else reverse
            else:
                turns = quarter if ahead > -1e-9 else reverse
        out[s] = step * steps[node] + turns
