"""The spatio-temporal reservation table: who holds which node and which lane at which step.

Rules (the paper's reservation semantics, made exact):

* A robot on node ``v`` at step ``t`` holds ``(v, t)``.
* A robot that leaves ``u`` at step ``t`` along edge ``e`` holds the edge's *lane* for every step
  of the traversal, ``t .. t + tau(e) - 1``, and holds the target node at ``t + tau(e)``.  A lane is
  the pair of opposite edges ``u->v`` / ``v->u``: one robot at a time, so two robots on one edge at
  once and swaps (also on long edges) are both impossible.
* A robot that has arrived *parks*: it holds its node from its arrival step on, with no end, until
  it gets its next task (:meth:`ReservationTable.unpark`).
* With ``gap=1`` ("no following") a robot may not hold a node or lane at a step next to one at
  which another robot holds it: nobody drives into a node or onto a lane the step after someone
  else left it.  Plans then stay safe to execute in order when robots run late, because every
  robot that must wait for another waits for something planned strictly earlier (see
  docs/planning.md, "Executing plans with delays").

Robots are named by string ids; nodes and lanes by the integer indices of a
:class:`~chronofleet.shared.compiled.CompiledGraph`.  A timed path is stored as a list of *positions*, one per
step from its first step: a node index ``n`` (``0 <= n < V``) or ``V + e`` for "on edge ``e``".
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import numpy as np

from chronofleet.shared.compiled import CompiledGraph

if TYPE_CHECKING:
    from chronofleet.shared.reservation_index import ReservationIndex


class ReservationConflict(RuntimeError):
    """A reservation was asked for something another robot already holds."""


@dataclass
class TimedPath:
    """A robot's positions from ``first_step`` on (see the module docstring for the encoding)."""

    first_step: int
    positions: list[int]

    @property
    def last_step(self) -> int:
        return self.first_step + len(self.positions) - 1


class ParkedNodes(dict[int, tuple[int, str]]):
    """node -> (from_step, robot), the parked nodes, with the steps also kept as an array.

    The compiled search needs, per node, the step from which another robot parks there
    (``since``; :data:`NOT_PARKED` where nobody does).  Made from the dict for every search, that
    was a Python loop over every parked robot: 2.5 ms a search with 5,000 robots, more than the
    search.  Every change of the dict goes through ``__setitem__``, ``__delitem__`` or ``pop``,
    which keep the array the same.
    """

    def __init__(self, node_count: int):
        super().__init__()
        self.since = np.full(node_count, NOT_PARKED, dtype=np.int64)

    def __setitem__(self, node: int, value: tuple[int, str]) -> None:
        super().__setitem__(node, value)
        self.since[node] = value[0]

    def __delitem__(self, node: int) -> None:
        super().__delitem__(node)
        self.since[node] = NOT_PARKED

    def pop(self, node: int, *default):  # type: ignore[override]
        value = super().pop(node, *default)
        self.since[node] = NOT_PARKED
        return value

    def clear(self) -> None:
        super().clear()
        self.since[:] = NOT_PARKED

    def setdefault(self, *args, **kwargs):  # type: ignore[override]
        raise NotImplementedError("ParkedNodes keeps an array beside the dict: use parked[node] = ...")

    update = popitem = setdefault  # type: ignore[assignment]


NOT_PARKED = 1 << 60
"""``ParkedNodes.since`` of a node nobody parks on (the searches' "for ever")."""


class ReservationTable:
    """Node-steps, lane-steps and parked nodes, each with the robot that holds it."""

    def __init__(self, graph: CompiledGraph, gap: int = 0):
        if gap not in (0, 1):
            raise ValueError("gap must be 0 (the paper's rules) or 1 (no following)")
        self.graph = graph
        self.gap = gap
        self._nodes_n = graph.node_count
        self.lane_count = max(graph.lane_count, 1)
        # key t * V + node  -> robot;  key t * L + lane -> robot
        self.node_holder: dict[int, str] = {}
        self.lane_holder: dict[int, str] = {}
        # node -> (from_step, robot): held from that step on, for ever
        self.parked = ParkedNodes(graph.node_count)
        self._paths: dict[str, TimedPath] = {}
        self._parked_node: dict[str, int] = {}
        self._held_nodes: dict[str, set[int]] = {}
        self.node_steps: dict[int, dict[int, str]] = {}
        self.lane_steps: dict[int, dict[int, str]] = {}
        self._last_step: int | None = -1  # see last_step; None: to be found again
        self._last_steps: dict[int, int] = {}  # a path's last step -> how many paths end there
        self._index: ReservationIndex | None = None  # the same node-steps and lane-steps as arrays, once asked for
        # The journal of frees, for the fleet's retry gate (shared/fleet/assignment.py): a search that
        # failed can only succeed once something it ran into is let go, so the table notes, per node,
        # the number of the last release that freed anything on it (a parking spot, a held node, or
        # a node-step or lane-step from ``journal_from`` on: the past cannot change a new plan).
        self.journal_from = 0
        self.free_events = 0
        self.freed_at = np.zeros(graph.node_count, dtype=np.int64)
        self.moving_freed = 0  # the number of the last free of node-steps or lane-steps (not of parks)
        self._quiet = 0

    def index(self) -> ReservationIndex:
        """This table's node-steps and lane-steps as sorted arrays (:mod:`chronofleet.shared.reservation_index`).

        Built from the dicts on first call, then kept up to date by every change that goes through
        this class (:meth:`reserve`, :meth:`release`, :meth:`forget_before`, :meth:`put_back`, ...);
        code that writes into the dicts directly must not ask for it.  Only the compiled search
        asks, so a table searched by the readable one never pays for it.
        """
        if self._index is None:
            from chronofleet.shared.reservation_index import ReservationIndex

            self._index = ReservationIndex.from_table(self)
        return self._index

    # -- queries --------------------------------------------------------------------------
    def node_free(self, node: int, step: int, robot: str) -> bool:
        """True if ``robot`` may be on ``node`` at ``step`` (with ``gap``, also at the steps beside it)."""
        for t in range(step - self.gap, step + self.gap + 1):
            holder = self.node_holder.get(t * self._nodes_n + node)
            if holder is not None and holder != robot:
                return False
        park = self.parked.get(node)
        return park is None or park[1] == robot or step < park[0] - self.gap

    def lane_free(self, lane: int, step: int, robot: str) -> bool:
        for t in range(step - self.gap, step + self.gap + 1):
            holder = self.lane_holder.get(t * self.lane_count + lane)
            if holder is not None and holder != robot:
                return False
        return True

    def node_holder_at(self, node: int, step: int) -> str | None:
        """Who holds ``node`` at ``step`` (a moving robot or one parked there), if anyone."""
        holder = self.node_holder.get(step * self._nodes_n + node)
        if holder is not None:
            return holder
        park = self.parked.get(node)
        if park is not None and step >= park[0]:
            return park[1]
        return None

    def lane_holder_at(self, lane: int, step: int) -> str | None:
        return self.lane_holder.get(step * self.lane_count + lane)

    def last_step_held_by_others(self, node: int, robot: str) -> int:
        """The last step another robot holds ``node`` while moving (-1 if none).

        A robot may only park on a node after this step.
        """
        steps = self.node_steps.get(node)
        if not steps:
            return -1
        return max((t for t, r in steps.items() if r != robot), default=-1)

    def parked_by_other(self, node: int, robot: str) -> tuple[int, str] | None:
        park = self.parked.get(node)
        if park is None or park[1] == robot:
            return None
        return park

    @property
    def robots(self) -> list[str]:
        return list(self._paths)

    def path_of(self, robot: str) -> TimedPath | None:
        return self._paths.get(robot)

    @property
    def last_step(self) -> int:
        """The last step any moving reservation covers (-1 for an empty table).

        Every search asks for it (its default horizon), so it is kept: raised as paths are
        written; after the path that ended last was dropped or cut, found again among the
        distinct last steps (a few hundred), not among the paths (thousands: with 5,000 robots
        the pass over every path before every search was a fifth of the daemon's time).
        """
        if self._last_step is None:
            self._last_step = max(self._last_steps, default=-1)
        return self._last_step

    def _count_path(self, path: TimedPath, by: int) -> None:
        """Count ``path``'s last step in (``by`` = 1) or out (-1) of :meth:`last_step`'s counts."""
        end = path.last_step
        n = self._last_steps.get(end, 0) + by
        if n > 0:
            self._last_steps[end] = n
        else:
            self._last_steps.pop(end, None)
            if end == self._last_step:
                self._last_step = None  # the path that ended last is gone: found again on demand
        if by > 0 and self._last_step is not None:
            self._last_step = max(self._last_step, end)

    # -- changes --------------------------------------------------------------------------
    def occupancy(self, path: TimedPath):
        """Yield ``("node", node, step)`` and ``("lane", lane, step)`` for everything a path holds."""
        V = self._nodes_n
        g = self.graph
        pos = path.positions
        for i, p in enumerate(pos):
            t = path.first_step + i
            if p < V:
                yield ("node", p, t)
                if i + 1 < len(pos):
                    nxt = pos[i + 1]
                    if nxt >= V:
                        yield ("lane", int(g.edge_lane[nxt - V]), t)
                    elif nxt != p:
                        yield ("lane", int(g.edge_lane[g.edge_index[(p, nxt)]]), t)
            else:
                yield ("lane", int(g.edge_lane[p - V]), t)

    def reserve(self, robot: str, path: TimedPath, park: bool = True) -> None:
        """Reserve every node-step and lane-step of ``path`` for ``robot``, then park it.

        Raises :class:`ReservationConflict` (and changes nothing) if anything is held by
        another robot: a planner bug must never turn into a collision.
        """
        if robot in self._paths:
            raise ReservationConflict(f"robot {robot!r} already has reservations; release them first")
        items = list(self.occupancy(path))
        for kind, idx, t in items:
            free = self.node_free(idx, t, robot) if kind == "node" else self.lane_free(idx, t, robot)
            if not free:
                other = self.node_holder_at(idx, t) if kind == "node" else self.lane_holder_at(idx, t)
                name = self.graph.node_ids[idx] if kind == "node" else f"lane {idx}"
                raise ReservationConflict(
                    f"robot {robot!r} cannot hold {kind} {name} at step {t}: robot {other!r} holds it")
        final = path.positions[-1]
        if park:
            if final >= self._nodes_n:
                raise ReservationConflict(f"robot {robot!r} would park on an edge")
            after = self.last_step_held_by_others(final, robot)
            if after + self.gap >= path.last_step and after >= 0:
                raise ReservationConflict(
                    f"robot {robot!r} cannot park on {self.graph.node_ids[final]} from step "
                    f"{path.last_step}: robot {self.node_holder_at(final, after)!r} passes at step {after}")
            other_park = self.parked_by_other(final, robot)
            if other_park is not None:
                raise ReservationConflict(
                    f"robot {robot!r} cannot park on {self.graph.node_ids[final]}: robot {other_park[1]!r} is parked there")
        self._write(robot, path, items)
        if park:
            self.unpark(robot)
            self.parked[final] = (path.last_step, robot)
            self._parked_node[robot] = final

    def _write(self, robot: str, path: TimedPath, items: list[tuple[str, int, int]]) -> None:
        """Enter ``path``'s node-steps and lane-steps (``items``, from :meth:`occupancy`) for ``robot``."""
        V, L = self._nodes_n, self.lane_count
        for kind, idx, t in items:
            if kind == "node":
                self.node_holder[t * V + idx] = robot
                self.node_steps.setdefault(idx, {})[t] = robot
            else:
                self.lane_holder[t * L + idx] = robot
                self.lane_steps.setdefault(idx, {})[t] = robot
        self._paths[robot] = path
        self._count_path(path, 1)
        if self._index is not None:
            self._index.add(robot, path.first_step, path.positions)

    # -- the journal of frees ------------------------------------------------------------
    def journal(self, nodes: Iterable[int], moving: bool = False) -> None:
        """Note that something on ``nodes`` was let go (one event, numbered ``free_events``):
        node-steps or lane-steps of a path (``moving``), or parking spots and held nodes."""
        if self._quiet:
            return
        marked = np.fromiter(nodes, dtype=np.int64)
        if len(marked):
            self.free_events += 1
            self.freed_at[marked] = self.free_events
            if moving:
                self.moving_freed = self.free_events

    def freed_since(self, nodes: np.ndarray | None, event: int) -> bool:
        """Was anything on ``nodes`` (None: anywhere) let go after free event number ``event``?"""
        if nodes is None:
            return self.free_events > event
        return bool(len(nodes)) and int(self.freed_at[nodes].max()) > event

    @contextmanager
    def quietly(self) -> Iterator[None]:
        """Changes that are not frees (a release put back at once) leave the journal alone."""
        self._quiet += 1
        try:
            yield
        finally:
            self._quiet -= 1

    def _path_nodes_from(self, path: TimedPath, step: int) -> Iterator[int]:
        """The nodes ``path`` holds from ``step`` on (a lane counts for both its ends)."""
        V, g = self._nodes_n, self.graph
        for p in path.positions[max(0, step - path.first_step):]:
            if p < V:
                yield p
            else:
                yield int(g.edge_source[p - V])
                yield int(g.edge_target[p - V])

    def release(self, robot: str) -> None:
        """Drop every reservation of ``robot``, its parking spot included."""
        path = self._paths.pop(robot, None)
        if path is not None:
            self._count_path(path, -1)
            if not self._quiet and path.last_step >= self.journal_from:
                self.journal(self._path_nodes_from(path, self.journal_from), moving=True)
            if self._index is not None:
                self._index.remove(robot, path.first_step, path.positions)
            V, L = self._nodes_n, self.lane_count
            for kind, idx, t in self.occupancy(path):
                if kind == "node":
                    if self.node_holder.get(t * V + idx) == robot:
                        del self.node_holder[t * V + idx]
                        steps = self.node_steps.get(idx)
                        if steps is not None:
                            steps.pop(t, None)
                elif self.lane_holder.get(t * L + idx) == robot:
                    del self.lane_holder[t * L + idx]
                    self.lane_steps.get(idx, {}).pop(t, None)
        self.unpark(robot)

    def unpark(self, robot: str) -> None:
        freed = []
        node = self._parked_node.pop(robot, None)
        if node is not None and self.parked.get(node, (0, None))[1] == robot:
            del self.parked[node]
            freed.append(node)
        for held in self._held_nodes.pop(robot, ()):
            if self.parked.get(held, (0, None))[1] == robot:
                del self.parked[held]
                freed.append(held)
        self.journal(freed)

    def hold(self, robot: str, node: int, from_step: int) -> None:
        """Block ``node`` for ``robot`` from ``from_step`` on, like parking, besides its parking spot.

        For a robot that stopped answering: it may be anywhere on the stretch it was released
        for, so every node of that stretch stays its own until it speaks again.
        """
        other = self.parked_by_other(node, robot)
        if other is not None:
            raise ReservationConflict(
                f"robot {robot!r} cannot hold {self.graph.node_ids[node]}: robot {other[1]!r} is parked there")
        steps = self.node_steps.get(node, {})
        later = [t for t, r in steps.items() if r != robot and t + self.gap >= from_step]
        if later:
            raise ReservationConflict(
                f"robot {robot!r} cannot hold {self.graph.node_ids[node]} from step {from_step}: "
                f"robot {steps[min(later)]!r} passes at step {min(later)}")
        self.parked[node] = (from_step, robot)
        self._held_nodes.setdefault(robot, set()).add(node)

    def truncate(self, robot: str, last_step: int) -> TimedPath | None:
        """Keep ``robot``'s reservations up to step ``last_step`` only (no parking): its plan is
        about to be cut there and continued.  Returns what is kept."""
        path = self._paths.get(robot)
        if path is None:
            return None
        kept = TimedPath(path.first_step, path.positions[: max(0, last_step - path.first_step) + 1])
        self.release(robot)
        self.reserve(robot, kept, park=False)
        return kept

    def parked_node_of(self, robot: str) -> int | None:
        return self._parked_node.get(robot)

    def held_nodes_of(self, robot: str) -> list[tuple[int, int]]:
        """``(node, from_step)`` of every node :meth:`hold` keeps for ``robot`` (its parking spot aside)."""
        return sorted((n, self.parked[n][0]) for n in self._held_nodes.get(robot, ())
                      if self.parked.get(n, (0, None))[1] == robot)

    def claim(self, robot: str, node: int, from_step: int) -> None:
        """Park ``robot`` on ``node`` from ``from_step`` on, whoever is planned through it.

        For a robot that *says* it stands there (an announce, a restore): that is a fact, not a
        request, so nothing is checked against other robots' moving reservations; the caller
        routes those robots around the node (and the release gate holds them back until then).
        A node parked or held by another robot must be freed first (:meth:`free_node`): two
        robots are never parked on one node.
        """
        other = self.parked_by_other(node, robot)
        if other is not None:
            raise ReservationConflict(
                f"robot {robot!r} cannot claim {self.graph.node_ids[node]}: robot {other[1]!r} is parked there")
        self.unpark(robot)
        self.parked[node] = (from_step, robot)
        self._parked_node[robot] = node

    def free_node(self, node: int) -> str | None:
        """Drop whatever parks on or holds ``node`` (its robot is known not to be there); return who."""
        park = self.parked.pop(node, None)
        if park is None:
            return None
        self.journal([node])
        robot = park[1]
        if self._parked_node.get(robot) == node:
            del self._parked_node[robot]
        self._held_nodes.get(robot, set()).discard(node)
        return robot

    def put_back(self, robot: str, path: TimedPath | None, parked: tuple[int, int] | None = None,
                 held: Sequence[tuple[int, int]] = ()) -> None:
        """Write ``robot``'s reservations back exactly as they were taken from this table, unchecked.

        Only for undoing a change to the table (the state before it was consistent by
        construction).  Anything the robot holds now is dropped first.
        """
        self.release(robot)
        if path is not None:
            self._write(robot, path, list(self.occupancy(path)))
        if parked is not None:
            self.parked[parked[0]] = (parked[1], robot)
            self._parked_node[robot] = parked[0]
        for node, from_step in held:
            self.parked[node] = (from_step, robot)
            self._held_nodes.setdefault(robot, set()).add(node)

    def snapshot(self, robot: str) -> tuple[TimedPath | None, tuple[int, int] | None, list[tuple[int, int]]]:
        """What ``robot`` holds, for :meth:`put_back`: its path, its parking spot, its held nodes."""
        node = self._parked_node.get(robot)
        parked = (node, self.parked[node][0]) if node is not None and self.parked.get(node, (0, None))[1] == robot \
            else None
        path = self._paths.get(robot)
        return (TimedPath(path.first_step, list(path.positions)) if path else None), parked, self.held_nodes_of(robot)

    def forget_before(self, step: int, robot: str | None = None) -> int:
        """Drop every node-step and lane-step before ``step`` (of one robot, or all); return how many.

        A coordinator that runs for days calls this as time passes, so the table only holds the
        present and the future.  Parking spots are kept.
        """
        V, L = self._nodes_n, self.lane_count
        dropped = 0
        chosen = self._paths.items() if robot is None else [(robot, self._paths[robot])] if robot in self._paths else []
        for robot, path in list(chosen):
            if path.first_step >= step:
                continue
            keep_from = min(step - path.first_step, len(path.positions) - 1)
            past = TimedPath(path.first_step, path.positions[: keep_from + 1])
            if self._index is not None:
                self._index.remove(robot, past.first_step, past.positions, before=step)
            for kind, idx, t in self.occupancy(past):
                if t >= step:
                    continue
                if kind == "node":
                    if self.node_holder.get(t * V + idx) == robot:
                        del self.node_holder[t * V + idx]
                        self.node_steps.get(idx, {}).pop(t, None)
                        dropped += 1
                elif self.lane_holder.get(t * L + idx) == robot:
                    del self.lane_holder[t * L + idx]
                    self.lane_steps.get(idx, {}).pop(t, None)
                    dropped += 1
            self._paths[robot] = TimedPath(path.first_step + keep_from, path.positions[keep_from:])  # (same last step)
        return dropped

    def park(self, robot: str, node: int, from_step: int) -> None:
        """Hold ``node`` for ``robot`` from ``from_step`` on (a robot standing still, unplanned)."""
        other = self.parked_by_other(node, robot)
        if other is not None:
            raise ReservationConflict(
                f"robot {robot!r} cannot park on {self.graph.node_ids[node]}: robot {other[1]!r} is parked there")
        after = self.last_step_held_by_others(node, robot)
        if after >= 0 and after + self.gap >= from_step:
            raise ReservationConflict(
                f"robot {robot!r} cannot park on {self.graph.node_ids[node]} from step {from_step}: "
                f"robot {self.node_holder_at(node, after)!r} passes at step {after}")
        self.unpark(robot)
        self.parked[node] = (from_step, robot)
        self._parked_node[robot] = node

    # -- export ---------------------------------------------------------------------------
    def position_name(self, position: int) -> str:
        """A stored position as it is written in plan files: node id, or ``"u->v"``."""
        V = self._nodes_n
        if position < V:
            return self.graph.node_ids[position]
        return self.graph.edge_names[position - V]

    def timeline(self) -> dict[str, tuple[int, list[str]]]:
        """Every robot's reserved positions, as ``robot -> (first_step, [position names])``."""
        return {r: (p.first_step, [self.position_name(x) for x in p.positions])
                for r, p in self._paths.items()}
