"""Compile every numba function chronofleet plans with, once, into numba's on-disk cache.

Why: the planners' hot loops are compiled by numba on their first call and cached on disk
(``@njit(cache=True)``; :mod:`chronofleet.shared.numba_cache` says where).  On a fresh install
nothing is cached yet, and the first ``chronofleet plan``, the first planning round of a new
coordinator or the first test that plans waits 30-60 s while numba compiles two dozen functions,
silently.  :func:`warm_up` pays that once, at install time (``make`` runs ``chronofleet
compile``), so that every later process loads the machine code in well under a second.

It compiles by running the real code paths on small maps, not by listing signatures: numba
compiles one variant per combination of argument types, and only the calls the planners really
make name the variants they will ask for.  Two maps cover them: a 4-connected grid, whose costs
are whole quanta (Dial's buckets) and whose unit lanes let lacam use the compiled PIBT and the
compiled grid bound apply; and an 8-connected grid, whose diagonal lanes of length sqrt(2)
make the cost-to-go tables take the compiled heap Dijkstra instead.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from chronofleet.shared.graph import Graph, grid_from_passable
from chronofleet.shared.planners.problem import Agent, Problem

SIDE = 9
"""The warm-up grids' side: small enough to plan in milliseconds once compiled."""


@dataclass(frozen=True)
class WarmedUp:
    """One code path that ran, and how long it took (compiling included)."""

    what: str
    seconds: float


def _grid(eight_connected: bool) -> Graph:
    """A SIDE x SIDE grid with a wall across the middle row that has two gaps, so that robots meet."""
    passable = [[not (y == SIDE // 2 and x not in (1, SIDE - 2)) for x in range(SIDE)] for y in range(SIDE)]
    return grid_from_passable(passable, name="warm-up", eight_connected=eight_connected)


def _crossing_robots(graph: Graph, count: int) -> Problem:
    """``count`` robots from the top rows to the bottom rows, each crossing the wall's gaps."""
    nodes = list(graph.nodes)
    top, bottom = nodes[: 2 * SIDE], nodes[-2 * SIDE:]
    agents = [Agent(f"r{i}", top[i], bottom[-1 - i]) for i in range(count)]
    return Problem(graph, agents)


def _paper_method(graph: Graph) -> None:
    """The paper's method: the compiled safe-interval search, the reservation index, the
    cost-to-go tables (Dial's buckets on the 4-connected grid, the heap Dijkstra on the 8-connected)."""
    from chronofleet.shared.planners import reservation_dijkstra

    reservation_dijkstra.plan(_crossing_robots(graph, 6), time_limit=60.0)


def _lacam(graph: Graph) -> None:
    """lacam with scatter's routes, refined for a moment (LaCAM*): the compiled PIBT, scatter and
    the compiled price of a re-linked transition."""
    from chronofleet.shared.planners import lacam

    lacam.plan(_crossing_robots(graph, 12), time_limit=60.0, refine_time=0.2, scatter=1.0)


def _fleet_parts(graph: Graph) -> None:
    """The live fleet's compiled parts: the grid bound (the cost-to-go of large grids), the walk
    that tells a walled-off goal, and the reservation index as paths are released and forgotten."""
    from chronofleet.shared.costs import CostModel
    from chronofleet.shared.grid_bound import grid_bound
    from chronofleet.shared.fleet.walk import NodeWalk
    from chronofleet.shared.reservations import ReservationTable, TimedPath

    space = graph.compile().search_space(CostModel())
    bound = grid_bound(graph, space)
    if bound is None:  # pragma: no cover - the warm-up grid is a grid
        raise AssertionError("the warm-up grid has no grid bound")
    bound.cost_to_go(0)
    bound.excess_to_go(0)
    passable = np.ones(space.graph.node_count, dtype=bool)
    NodeWalk(space.graph).reaches(0, space.graph.node_count - 1, passable)
    table = ReservationTable(space.graph, gap=1)
    table.index()
    table.reserve("a", TimedPath(0, [0, 1, 2]))
    table.reserve("b", TimedPath(0, [SIDE, SIDE + 1, SIDE + 2]))
    table.forget_before(1)
    table.release("a")


def warm_up(report: Callable[[WarmedUp], None] | None = None) -> list[WarmedUp]:
    """Run every compiled code path once (see the module docstring); ``report`` hears of each as it ends."""
    four, eight = _grid(eight_connected=False), _grid(eight_connected=True)
    steps: list[tuple[str, Callable[[], None]]] = [
        ("the paper's method on a 4-connected grid", lambda: _paper_method(four)),
        ("the paper's method on an 8-connected grid", lambda: _paper_method(eight)),
        ("lacam with scatter's routes", lambda: _lacam(four)),
        ("the fleet's grid bound, walk and reservation index", lambda: _fleet_parts(four)),
    ]
    done: list[WarmedUp] = []
    for what, run in steps:
        began = time.perf_counter()
        run()
        done.append(WarmedUp(what, time.perf_counter() - began))
        if report is not None:
            report(done[-1])
    return done
