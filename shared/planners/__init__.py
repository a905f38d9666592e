"""Multi-robot planners, each a pure function ``plan(problem, **options) -> Plan``.

``PLANNERS`` maps the names used on the command line and in benchmarks to those functions.
"""

from __future__ import annotations

from typing import Callable

from shared.plan import Plan
from shared.planners import cbs, lacam, prioritized, reservation_dijkstra, whca
from shared.planners.problem import Agent, Problem, ProblemError

Planner = Callable[..., Plan]

PLANNERS: dict[str, Planner] = {
    reservation_dijkstra.NAME: reservation_dijkstra.plan,
    prioritized.NAME: prioritized.plan,
    cbs.NAME: cbs.plan,
    whca.NAME: whca.plan,
    lacam.NAME: lacam.plan,
}


def get_planner(name: str) -> Planner:
    try:
        return PLANNERS[name]
    except KeyError:
        raise ValueError(f"unknown planner {name!r}; choose from {', '.join(sorted(PLANNERS))}") from None


__all__ = ["PLANNERS", "Agent", "Problem", "ProblemError", "get_planner", "Planner"]
