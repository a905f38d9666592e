"""What CBS splits on: conflicts between robots' routes, and the constraints that resolve them.

A *conflict* is two robots holding one resource (a node, or a lane: the pair ``u->v`` /
``v->u`` of one edge) at one step; a *constraint* forbids one robot one resource at one step.
Both are defined by :meth:`chronofleet.shared.reservations.ReservationTable.occupancy`, the one definition
of what a timed path holds, so a conflict-free CBS plan is exactly a plan the reservation table
accepts: robots following each other on one edge and head-on swaps are lane conflicts, on unit
edges and on long ones alike, and an arrived robot holds its goal at every later step.

:class:`Route` keeps a path's holdings as integer keys (``step * V + node``, ``step * L +
lane``) because the high level recomputes every conflict of every node it generates.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Iterator, Sequence

from chronofleet.shared.reservations import ReservationTable, TimedPath

if TYPE_CHECKING:
    from chronofleet.shared.planners.cbs.mdd import OptimalPaths


@dataclass(frozen=True)
class Conflict:
    """Robots ``a`` and ``b`` (indices) both hold ``kind`` resource ``index`` at ``step``."""

    kind: str  # "node" or "lane", as in ReservationTable.occupancy
    index: int
    step: int
    a: int
    b: int


@dataclass(frozen=True)
class Constraint:
    """Robot ``robot`` must not hold ``kind`` resource ``index`` at ``step``."""

    robot: int
    kind: str
    index: int
    step: int


@dataclass(eq=False)
class Route:
    """A robot's timed path and integer cost, with everything it holds as integer keys.

    ``node_keys`` are ``step * V + node`` and ``lane_keys`` ``step * L + lane``, derived with
    :meth:`ReservationTable.occupancy`, the one definition of what a path holds.  Parking after
    the path's end is not included (it lasts for ever); see :func:`find_conflicts`.  ``mdd`` is
    filled in when first needed: it depends on the robot's constraints only, so a route that
    replaces another under the same constraints (a bypass) takes it over.
    """

    path: TimedPath
    cost: int
    node_keys: tuple[int, ...]
    lane_keys: tuple[int, ...]
    mdd: "OptimalPaths | None" = None

    @classmethod
    def of(cls, table: ReservationTable, path: TimedPath, cost: int) -> "Route":
        V, L = table.graph.node_count, table.lane_count
        nodes, lanes = [], []
        for kind, idx, t in table.occupancy(path):
            if kind == "node":
                nodes.append(t * V + idx)
            else:
                lanes.append(t * L + idx)
        return cls(path, cost, tuple(nodes), tuple(lanes))

    @property
    def final(self) -> int:
        return self.path.positions[-1]


def find_conflicts(routes: Sequence[Route], V: int, L: int) -> list[Conflict]:
    """Every conflict among ``routes`` (parked robots included), earliest first.

    Each pair of robots holding one node or lane at one step is one conflict (three robots on
    one resource are three).  A robot holds its final node at every step after its path ends;
    only steps up to the last path's end need checking, since after that every robot is parked
    on its own goal and goals are distinct.
    """
    horizon = max((r.path.last_step for r in routes), default=0)
    found: list[Conflict] = []
    for kind, size, keys_of in (("node", V, _node_keys_parked), ("lane", L, _lane_keys)):
        holders: dict[int, list[int]] = {}
        for robot, route in enumerate(routes):
            for key in keys_of(route, horizon, V):
                others = holders.get(key)
                if others is None:
                    holders[key] = [robot]
                    continue
                step, index = divmod(key, size)
                found.extend(Conflict(kind, index, step, other, robot) for other in others)
                others.append(robot)
    found.sort(key=lambda c: c.step)
    return found


def _node_keys_parked(route: Route, horizon: int, V: int) -> Iterator[int]:
    yield from route.node_keys
    final = route.final
    for t in range(route.path.last_step + 1, horizon + 1):
        yield t * V + final


def _lane_keys(route: Route, horizon: int, V: int) -> Iterator[int]:
    return iter(route.lane_keys)

