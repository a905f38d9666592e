"""The reservation table's node-steps and lane-steps as sorted arrays, kept up to date as it changes.

:class:`~chronofleet.shared.reservations.ReservationTable` keeps who holds what in dicts keyed by
``step * V + node``: the readable model, and quick for "is this node free at this step?".  The
compiled safe-interval search (:mod:`chronofleet.shared.planners.compiled_search`) asks other questions:
"which steps is this node held at, in order?" (its safe intervals) and "when is this lane next
free?".  Answering them from the dicts means sorting a node's steps in Python for every robot
planned, which is what made the readable search slow.  This index answers them from arrays that
compiled code can read:

* every node (and every lane) owns a *slot* of a shared pool: ``offset[n]``, ``count[n]`` and
  ``capacity[n]``; the slot holds the node's held steps in ascending order (``steps``) and, at the
  same places, who holds them (``holders``, robots numbered by :meth:`robot_number`);
* a slot that is full moves to the end of the pool with twice the room (the pool itself doubles
  when needed), so an insertion costs a shift within one node's few steps, never a rebuild.

The table calls :meth:`add` and :meth:`remove` with whole paths, from the same three places that
change its dicts (writing a path, releasing one, forgetting the past), so the arrays always say
exactly what the dicts say.  Parked nodes are not kept here: there is at most one per robot, and
the search reads them from the table directly.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from chronofleet.shared.compiled import CompiledGraph

_FIRST_CAPACITY = 4
"""Room a node's slot starts with; most nodes are held at a handful of steps."""


class StepPool:
    """Sorted held steps, and their holders, of ``size`` keys (nodes or lanes) in one pool."""

    def __init__(self, size: int):
        self.offset = np.arange(size, dtype=np.int64) * _FIRST_CAPACITY
        self.count = np.zeros(size, dtype=np.int64)
        self.capacity = np.full(size, _FIRST_CAPACITY, dtype=np.int64)
        self.steps = np.zeros(max(size, 1) * _FIRST_CAPACITY, dtype=np.int64)
        self.holders = np.full(max(size, 1) * _FIRST_CAPACITY, -1, dtype=np.int64)
        self.used = np.array([size * _FIRST_CAPACITY], dtype=np.int64)

    def add(self, keys: np.ndarray, steps: np.ndarray, holder: int) -> None:
        """Record ``holder`` at ``(keys[i], steps[i])`` for every i (replacing any other holder)."""
        done = 0
        while done < len(keys):
            done = _insert(self.offset, self.count, self.capacity, self.steps, self.holders, self.used,
                           keys, steps, holder, done)
            if done < len(keys):  # the pool is full: double it and go on where it stopped
                self.steps = np.concatenate([self.steps, np.zeros_like(self.steps)])
                self.holders = np.concatenate([self.holders, np.full_like(self.holders, -1)])

    def remove(self, keys: np.ndarray, steps: np.ndarray, holder: int) -> None:
        """Forget ``(keys[i], steps[i])`` where ``holder`` holds it (another holder's stays)."""
        _delete(self.offset, self.count, self.steps, self.holders, keys, steps, holder)


class ReservationIndex:
    """Sorted arrays of a table's node-steps and lane-steps (see the module docstring)."""

    def __init__(self, graph: CompiledGraph, lane_count: int):
        self.nodes = StepPool(graph.node_count)
        self.lanes = StepPool(lane_count)
        self._robot_numbers: dict[str, int] = {}
        self._node_count = graph.node_count
        self._edge_lane = np.ascontiguousarray(graph.edge_lane, dtype=np.int64)
        # the out-edges of every node as CSR, to find the edge between two consecutive nodes
        order = np.argsort(graph.edge_source, kind="stable")
        self._edge_ptr = np.searchsorted(graph.edge_source[order], np.arange(graph.node_count + 1)).astype(np.int64)
        self._edge_by_source = order.astype(np.int64)
        self._edge_target = np.ascontiguousarray(graph.edge_target, dtype=np.int64)

    @classmethod
    def from_table(cls, table) -> "ReservationIndex":
        """The index of what ``table`` (a :class:`~chronofleet.shared.reservations.ReservationTable`) holds now."""
        index = cls(table.graph, table.lane_count)
        for holder_of, pool, size in ((table.node_holder, index.nodes, table.graph.node_count),
                                      (table.lane_holder, index.lanes, table.lane_count)):
            by_robot: dict[int, list[int]] = {}
            for key, robot in holder_of.items():
                by_robot.setdefault(index.robot_number(robot), []).append(key)
            for number, keys in by_robot.items():
                step, key = np.divmod(np.array(keys, dtype=np.int64), size)
                pool.add(key, step, number)
        return index

    def robot_number(self, robot: str) -> int:
        """The integer that stands for ``robot`` in :attr:`StepPool.holders` (assigned on first use)."""
        number = self._robot_numbers.get(robot)
        if number is None:
            number = self._robot_numbers[robot] = len(self._robot_numbers)
        return number

    def known_number(self, robot: str) -> int:
        """``robot``'s number, or -1 if it never held anything (so it matches no holder)."""
        return self._robot_numbers.get(robot, -1)

    def _occupancy(self, first_step: int, positions: list[int]) -> tuple[np.ndarray, ...]:
        pos = np.asarray(positions, dtype=np.int64)
        return _occupancy_arrays(pos, first_step, self._node_count, self._edge_lane, self._edge_ptr,
                                 self._edge_by_source, self._edge_target)

    def add(self, robot: str, first_step: int, positions: list[int]) -> None:
        """Enter a timed path's node-steps and lane-steps (as :meth:`ReservationTable.occupancy` has them)."""
        nodes, node_steps, lanes, lane_steps = self._occupancy(first_step, positions)
        holder = self.robot_number(robot)
        self.nodes.add(nodes, node_steps, holder)
        self.lanes.add(lanes, lane_steps, holder)

    def remove(self, robot: str, first_step: int, positions: list[int], before: int | None = None) -> None:
        """Drop what ``robot`` holds along a timed path (only the steps before ``before``, if given)."""
        nodes, node_steps, lanes, lane_steps = self._occupancy(first_step, positions)
        if before is not None:
            keep_n, keep_l = node_steps < before, lane_steps < before
            nodes, node_steps, lanes, lane_steps = nodes[keep_n], node_steps[keep_n], lanes[keep_l], lane_steps[keep_l]
        holder = self.robot_number(robot)
        self.nodes.remove(nodes, node_steps, holder)
        self.lanes.remove(lanes, lane_steps, holder)


@njit(cache=True)
def _occupancy_arrays(pos, first_step, V, edge_lane, edge_ptr, edge_by_source, edge_target):
    """Node-steps and lane-steps of a path: the rules of ``ReservationTable.occupancy``, on arrays."""
    n = len(pos)
    nodes = np.empty(n, dtype=np.int64)
    node_steps = np.empty(n, dtype=np.int64)
    lanes = np.empty(n, dtype=np.int64)
    lane_steps = np.empty(n, dtype=np.int64)
    nn = 0
    nl = 0
    for i in range(n):
        p = pos[i]
        t = first_step + i
        if p < V:
            nodes[nn] = p
            node_steps[nn] = t
            nn += 1
            if i + 1 < n:
                nxt = pos[i + 1]
                if nxt >= V:
                    lanes[nl] = edge_lane[nxt - V]
                    lane_steps[nl] = t
                    nl += 1
                elif nxt != p:
                    for k in range(edge_ptr[p], edge_ptr[p + 1]):
                        e = edge_by_source[k]
                        if edge_target[e] == nxt:  # the last such edge, as CompiledGraph.edge_index has it
                            lanes[nl] = edge_lane[e]
                            lane_steps[nl] = t
                    nl += 1
        else:
            lanes[nl] = edge_lane[p - V]
            lane_steps[nl] = t
            nl += 1
    return nodes[:nn], node_steps[:nn], lanes[:nl], lane_steps[:nl]


@njit(cache=True, inline="always")
def first_at_or_after(steps, o, c, t):
    """Index (from ``o``) of the first of ``steps[o:o+c]`` that is ``>= t`` (a sorted run): where
    ``t`` goes.  Inlined into its callers, here and in the compiled search."""
    lo = 0
    hi = c
    while lo < hi:
        mid = (lo + hi) >> 1
        if steps[o + mid] < t:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True)
def _insert(offset, count, capacity, steps, holders, used, keys, at, holder, first):
    """Insert items ``first..`` in sorted place; returns how far it got (all, or where the pool filled)."""
    for i in range(first, len(keys)):
        k = keys[i]
        t = at[i]
        o = offset[k]
        c = count[k]
        lo = first_at_or_after(steps, o, c, t)
        if lo < c and steps[o + lo] == t:
            holders[o + lo] = holder  # the dicts overwrite the holder too
            continue
        if c == capacity[k]:
            room = 2 * capacity[k]
            if used[0] + room > len(steps):
                return i
            no = used[0]
            for j in range(c):
                steps[no + j] = steps[o + j]
                holders[no + j] = holders[o + j]
            offset[k] = no
            capacity[k] = room
            used[0] += room
            o = no
        for j in range(c, lo, -1):
            steps[o + j] = steps[o + j - 1]
            holders[o + j] = holders[o + j - 1]
        steps[o + lo] = t
        holders[o + lo] = holder
        count[k] = c + 1
    return len(keys)


@njit(cache=True)
def _delete(offset, count, steps, holders, keys, at, holder):
    for i in range(len(keys)):
        k = keys[i]
        t = at[i]
        o = offset[k]
        c = count[k]
        lo = first_at_or_after(steps, o, c, t)
        if lo < c and steps[o + lo] == t and holders[o + lo] == holder:
            for j in range(lo, c - 1):
                steps[o + j] = steps[o + j + 1]
                holders[o + j] = holders[o + j + 1]
            count[k] = c - 1
