"""Multi-robot planners, each a pure function ``plan(problem, **options) -> Plan``.

``PLANNERS`` maps the names used on the command line and in benchmarks to those functions; each
entry is a :class:`Planner`, which the type checker verifies for every one of them.
"""

from __future__ import annotations

from typing import Any, Protocol

from chronofleet.shared.plan import Plan
from chronofleet.shared.planners import cbs, lacam, prioritized, reservation_dijkstra, whca
from chronofleet.shared.planners.problem import Agent, Problem, ProblemError


class Planner(Protocol):
    """What every planner is: a Problem in, a Plan out, with the planner's own options by keyword.

    ``*args: Any, **options: Any`` after the problem is how typing spells "whatever options the
    planner has" (mypy reads it as ``...``), so a planner with a wrong first parameter or a
    wrong result is an error, whatever its options.  The options themselves are keyword-only,
    each with a default, so that ``plan(problem)`` always works and the command line can offer
    a planner's options by name (``tests/test_baselines.py`` checks both for every planner).
    """

    def __call__(self, problem: Problem, /, *args: Any, **options: Any) -> Plan: ...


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
