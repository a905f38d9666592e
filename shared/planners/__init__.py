"""Multi-robot planners, each a pure function ``plan(problem, **options) -> Plan``.

``PLANNERS`` maps the names used on the command line and in benchmarks to those functions; each
entry is a :class:`Planner`, which the type checker verifies for every one of them.  A planner's
module is imported the first time it is looked up: the daemon uses none of these (only the
single-robot search), the command line one, and importing all of them (CBS, LaCAM, WHCA* ...)
would cost every process that touches ``chronofleet.shared.planners`` at start-up.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator, MutableMapping
from typing import TYPE_CHECKING, Any, Protocol

from chronofleet.shared.plan import Plan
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


PLANNER_MODULES: dict[str, str] = {
    "reservation-dijkstra": "reservation_dijkstra",
    "prioritized": "prioritized",
    "cbs": "cbs",
    "whca": "whca",
    "lacam": "lacam",
}
"""Each planner's name and the module here that defines it (its ``NAME`` and ``plan``)."""

if TYPE_CHECKING:  # the type checker sees every planner against the protocol, as if imported eagerly
    from chronofleet.shared.planners import cbs, lacam, prioritized, reservation_dijkstra, whca

    _CHECKED: list[Planner] = [reservation_dijkstra.plan, prioritized.plan, cbs.plan, whca.plan, lacam.plan]


class PlannerRegistry(MutableMapping[str, Planner]):
    """Planner name -> planner, importing a planner's module when it is first looked up.

    Iterating gives the names without importing anything (the command line's ``--planner``
    choices); ``registry[name]`` imports that one.  Entries can be set and deleted like a dict's
    (a test stands a planner in for another).
    """

    def __init__(self, modules: dict[str, str]):
        self._modules = dict(modules)
        self._loaded: dict[str, Planner] = {}

    def __getitem__(self, name: str) -> Planner:
        if name not in self._loaded:
            if name not in self._modules:
                raise KeyError(name)
            module = importlib.import_module(f"{__name__}.{self._modules[name]}")
            self._loaded[name] = module.plan
        return self._loaded[name]

    def __setitem__(self, name: str, planner: Planner) -> None:
        self._loaded[name] = planner
        self._modules.setdefault(name, "")

    def __delitem__(self, name: str) -> None:
        del self._modules[name]
        self._loaded.pop(name, None)

    def __iter__(self) -> Iterator[str]:
        return iter(self._modules)

    def __len__(self) -> int:
        return len(self._modules)


PLANNERS = PlannerRegistry(PLANNER_MODULES)


def get_planner(name: str) -> Planner:
    try:
        return PLANNERS[name]
    except KeyError:
        raise ValueError(f"unknown planner {name!r}; choose from {', '.join(sorted(PLANNERS))}") from None


__all__ = ["PLANNERS", "PLANNER_MODULES", "Agent", "Problem", "ProblemError", "get_planner", "Planner"]
