"""PIBT compiled: the same configuration generator as :mod:`chronofleet.shared.planners.pibt`, on arrays, under numba.

At 1,000 robots on the MovingAI warehouse, lacam spent four fifths of its time in PIBT's Python
(issue 11: 32 ms a configuration, 470 configurations for one plan; ``_place``, the swap rule's
corridor walks and the options' tie-breaking were most of it).  This module does what the
readable :class:`~chronofleet.shared.planners.pibt.PIBT` does, step for step, on integer arrays,
so that it returns the same joint step for the same call: the same options in the same order
(each robot's steps to go, ties broken by the same :class:`~chronofleet.shared.planners.pibt.TieBreaker`
stream, a suggested route's move first), the same priority inheritance and backtracking, the same
swap rule and ring rule.  ``tests/test_compiled_pibt.py`` checks that on random maps, random
configurations and random constraints, and that lacam finds the same plan with either.

It covers the step model of grids and most maps: every lane one step long and instant turns
(:func:`fits`).  Long lanes (a robot inside a lane that claims its end) and rotation time keep the
readable PIBT; so does ``order="cost"``.  Set ``CHRONOFLEET_PIBT=readable`` to make lacam use the
readable PIBT everywhere, e.g. to check a result against the model.

The options of a robot on state ``s`` are option 0, standing still, then option ``1 + m`` for the
m-th move of ``s`` in :meth:`SearchSpace.move_arrays` order, which is the order of
:meth:`JointSteps.steps`; a chosen option is handed back as that index, and the caller turns it
into the model's :class:`~chronofleet.shared.planners.joint_steps.Step`.
"""

from __future__ import annotations

import os
import sys
from typing import Sequence

import numpy as np

from chronofleet.shared import numba_cache

numba_cache.settle(__file__)  # before numba is imported: it reads NUMBA_CACHE_DIR on import

from numba import njit  # noqa: E402

from chronofleet.shared.planners.joint_steps import JointSteps, Step  # noqa: E402
from chronofleet.shared.planners.pibt import RobotGuide, TieBreaker  # noqa: E402

NOBODY = -1
NONE = -1
UNPLACED = -1


def fits(model: JointSteps, guides: Sequence[RobotGuide]) -> bool:
    """Whether this compiled PIBT covers ``model`` and ``guides`` (else the readable one runs)."""
    if os.environ.get("CHRONOFLEET_PIBT", "") == "readable":
        return False
    return not model.has_long_lanes and not model.tracks_standing and all(g.order == "steps" for g in guides)


# -- the kernel ----------------------------------------------------------------------------
# Every function below mirrors the method of pibt.PIBT / RobotGuide of the same name.

@njit(cache=True, inline="always")
def _next_tie(rng: np.ndarray, n: int) -> int:
    """TieBreaker.below: a 32-bit xorshift, the same arithmetic as the readable one."""
    x = rng[0]
    x ^= (x << 13) & 0xFFFFFFFF
    x ^= x >> 17
    x ^= (x << 5) & 0xFFFFFFFF
    rng[0] = x
    return x % n


@njit(cache=True, inline="always")
def _option_node(ptr: np.ndarray, target: np.ndarray, state_node: np.ndarray, code: int, o: int) -> int:
    if o == 0:
        return state_node[code]
    return target[ptr[code] + o - 1]


@njit(cache=True, inline="always")
def _option_lane(ptr: np.ndarray, lane: np.ndarray, code: int, o: int) -> int:
    if o == 0:
        return NONE
    return lane[ptr[code] + o - 1]


@njit(cache=True)
def _options(i: int, code: int, ptr, target, state_node, dist, goal, suggest, rng, out, keys) -> int:
    """RobotGuide.options: robot i's options from state ``code`` into ``out``, best first; their count.
    ``keys`` is scratch room for their keys (one buffer for all robots: used only in here)."""
    count = ptr[code + 1] - ptr[code] + 1
    for o in range(count):
        v = _option_node(ptr, target, state_node, code, o)
        if o == 0 and v == goal[i]:
            keys[o] = 0.0  # parking on the goal is as good as it gets
        else:
            keys[o] = dist[i, v]
        out[o] = o
    # a stable insertion sort by key, as Python's sort keeps the model's order among equals
    for a in range(1, count):
        o = out[a]
        k = keys[o]
        b = a - 1
        while b >= 0 and keys[out[b]] > k:
            out[b + 1] = out[b]
            b -= 1
        out[b + 1] = o
    # runs of equally good options (within TIE of the run's first), each in a new random order
    first = 0
    for k in range(1, count + 1):
        if k == count or keys[out[k]] > keys[out[first]] + 1e-6:
            if k - first > 1:
                for a in range(k - first - 1, 0, -1):
                    b = _next_tie(rng, a + 1)
                    tmp = out[first + a]
                    out[first + a] = out[first + b]
                    out[first + b] = tmp
            first = k
    if suggest.shape[0] > 0:
        there = suggest[i, state_node[code]]
        if there != -1:
            for k in range(count):
                o = out[k]
                if o != 0 and target[ptr[code] + o - 1] == there:
                    for b in range(k, 0, -1):
                        out[b] = out[b - 1]
                    out[0] = o
                    break
    return count


@njit(cache=True)
def _closes_ring(i: int, v: int, codes, nxt, occupant_now, ptr, target, state_node) -> bool:
    j = occupant_now[v]
    if j == i:
        return False
    for _ in range(nxt.shape[0]):
        if j == NOBODY:
            return False
        if j == i:
            return True
        o = nxt[j]
        if o == UNPLACED:
            return False
        w = _option_node(ptr, target, state_node, codes[j], o)
        if w == v:
            return False
        v = w
        j = occupant_now[v]
    return False


@njit(cache=True)
def _ways_on(node: int, came_from: int, nbr_ptr, nbr, occupant_now, goal) -> tuple[int, int]:
    """(how many ways on, the first) from ``node`` other than ``came_from`` (see PIBT._ways_on)."""
    count = 0
    first = -1
    for k in range(nbr_ptr[node], nbr_ptr[node + 1]):
        u = nbr[k]
        if u == came_from:
            continue
        r = occupant_now[u]
        if nbr_ptr[u + 1] - nbr_ptr[u] == 1 and r != NOBODY and goal[r] == u:
            continue
        if count == 0:
            first = u
        count += 1
    return count, first


@njit(cache=True)
def _swap_needed(pusher: int, puller: int, pusher_at: int, puller_at: int, dist, nbr_ptr, nbr,
                 occupant_now, goal) -> bool:
    behind = pusher_at
    ahead = puller_at
    while dist[pusher, ahead] < dist[pusher, behind]:
        count, first = _ways_on(ahead, behind, nbr_ptr, nbr, occupant_now, goal)
        if count >= 2:
            return False
        if count == 0:
            break
        behind = ahead
        ahead = first
    return dist[puller, behind] < dist[puller, ahead] and (
        dist[pusher, behind] == 0 or dist[pusher, ahead] < dist[pusher, behind])


@njit(cache=True)
def _swap_possible(pusher_at: int, puller_at: int, nbr_ptr, nbr, occupant_now, goal) -> bool:
    behind = pusher_at
    ahead = puller_at
    for _ in range(nbr.shape[0] + 2):  # the walk is a simple corridor; the bound only guards
        if ahead == pusher_at:
            return False
        count, first = _ways_on(ahead, behind, nbr_ptr, nbr, occupant_now, goal)
        if count >= 2:
            return True
        if count == 0:
            return False
        behind = ahead
        ahead = first
    return False


@njit(cache=True)
def _swap_partner(i: int, best: int, codes, nxt, occupant_now, ptr, target, state_node, dist, goal,
                  nbr_ptr, nbr) -> int:
    if best == 0:
        return NOBODY  # standing still: not a move
    code = codes[i]
    best_node = target[ptr[code] + best - 1]
    here = state_node[code]
    j = occupant_now[best_node]
    if (j != NOBODY and j != i and nxt[j] == UNPLACED
            and _swap_needed(i, j, here, best_node, dist, nbr_ptr, nbr, occupant_now, goal)
            and _swap_possible(best_node, here, nbr_ptr, nbr, occupant_now, goal)):
        return j
    for k in range(nbr_ptr[here], nbr_ptr[here + 1]):
        u = nbr[k]
        r = occupant_now[u]
        if (r != NOBODY and u != best_node
                and _swap_needed(r, i, here, best_node, dist, nbr_ptr, nbr, occupant_now, goal)
                and _swap_possible(best_node, here, nbr_ptr, nbr, occupant_now, goal)):
            return r
    return NOBODY


@njit(cache=True)
def _fits(i: int, code: int, o: int, rings: bool, codes, nxt, occupant_now, occupant_next, lane_now, lane_next,
          ptr, target, lane, state_node) -> bool:
    v = _option_node(ptr, target, state_node, code, o)
    if occupant_next[v] != NOBODY:
        return False
    if not rings and _closes_ring(i, v, codes, nxt, occupant_now, ptr, target, state_node):
        return False
    ln = _option_lane(ptr, lane, code, o)
    if ln != NONE:
        if lane_next[ln] != NOBODY:
            return False
        if o != 0 and lane_now[ln] != NOBODY and lane_now[ln] != i:
            return False
    return True


@njit(cache=True)
def _take(i: int, code: int, o: int, nxt, occupant_next, lane_next, ptr, target, lane, state_node) -> None:
    nxt[i] = o
    occupant_next[_option_node(ptr, target, state_node, code, o)] = i
    ln = _option_lane(ptr, lane, code, o)
    if ln != NONE:
        lane_next[ln] = i


@njit(cache=True)
def _pull(partner: int, i: int, rings: bool, codes, nxt, occupant_now, occupant_next, lane_now, lane_next,
          ptr, target, lane, state_node) -> None:
    if nxt[partner] != UNPLACED:
        return
    here = state_node[codes[i]]
    if occupant_next[here] != NOBODY:
        return
    code = codes[partner]
    if state_node[code] == here:
        return  # step_to finds standing still: not a move
    for m in range(ptr[code], ptr[code + 1]):
        if target[m] == here:
            o = m - ptr[code] + 1
            if _fits(partner, code, o, rings, codes, nxt, occupant_now, occupant_next, lane_now, lane_next,
                     ptr, target, lane, state_node):
                _take(partner, code, o, nxt, occupant_next, lane_next, ptr, target, lane, state_node)
            return


@njit(cache=True)
def _place(i: int, rings: bool, swap: bool, codes, nxt, occupant_now, occupant_next, lane_now, lane_next,
           ptr, target, lane, state_node, dist, goal, suggest, nbr_ptr, nbr, rng, buffers, keys, broken) -> bool:
    """PIBT._place: give robot i a next step; False if it had to stand still."""
    code = codes[i]
    options = buffers[i]
    count = _options(i, code, ptr, target, state_node, dist, goal, suggest, rng, options, keys)
    partner = NOBODY
    if swap and count > 1:
        partner = _swap_partner(i, options[0], codes, nxt, occupant_now, ptr, target, state_node, dist, goal,
                                nbr_ptr, nbr)
        if partner != NOBODY:
            for a in range(count // 2):
                tmp = options[a]
                options[a] = options[count - 1 - a]
                options[count - 1 - a] = tmp
    for k in range(count):
        o = options[k]
        v = _option_node(ptr, target, state_node, code, o)
        if occupant_next[v] != NOBODY:
            continue
        j = occupant_now[v]
        if (not rings and j != NOBODY and j != i and nxt[j] != UNPLACED
                and _closes_ring(i, v, codes, nxt, occupant_now, ptr, target, state_node)):
            continue
        ln = _option_lane(ptr, lane, code, o)
        if ln != NONE:
            if lane_next[ln] != NOBODY:
                continue
            if o != 0 and lane_now[ln] != NOBODY and lane_now[ln] != i:
                continue
            lane_next[ln] = i
        nxt[i] = o
        occupant_next[v] = i
        if j != NOBODY and j != i and nxt[j] == UNPLACED and not _place(
                j, rings, swap, codes, nxt, occupant_now, occupant_next, lane_now, lane_next, ptr, target, lane,
                state_node, dist, goal, suggest, nbr_ptr, nbr, rng, buffers, keys, broken):
            if ln != NONE:
                lane_next[ln] = NOBODY
            nxt[i] = UNPLACED
            if broken[0]:
                return False
            continue
        if partner != NOBODY and k == 0:
            _pull(partner, i, rings, codes, nxt, occupant_now, occupant_next, lane_now, lane_next,
                  ptr, target, lane, state_node)
        return True
    # nothing fits: stand still (every robot of this model is on a node, so it may)
    nxt[i] = 0
    occupant_next[state_node[code]] = i
    return False


@njit(cache=True)
def next_options(codes, order, fixed_robots, fixed_options, rings: bool, swap: bool, ptr, target, lane, state_node,
                 dist, goal, suggest, nbr_ptr, nbr, rng, buffers, keys, occupant_now, occupant_next, lane_now,
                 lane_next, nxt) -> bool:
    """PIBT.next_steps: every robot's option index into ``nxt``; False if none fits the fixed ones."""
    n = codes.shape[0]
    for i in range(n):
        nxt[i] = UNPLACED
    broken = np.zeros(1, dtype=np.bool_)
    for i in range(n):
        occupant_now[state_node[codes[i]]] = i
    ok = True
    for f in range(fixed_robots.shape[0]):
        i = fixed_robots[f]
        o = fixed_options[f]
        if not _fits(i, codes[i], o, rings, codes, nxt, occupant_now, occupant_next, lane_now, lane_next,
                     ptr, target, lane, state_node):
            ok = False
            break
        _take(i, codes[i], o, nxt, occupant_next, lane_next, ptr, target, lane, state_node)
    if ok:
        for i in order:
            if nxt[i] == UNPLACED and not _place(i, rings, swap, codes, nxt, occupant_now, occupant_next, lane_now,
                                                 lane_next, ptr, target, lane, state_node, dist, goal, suggest,
                                                 nbr_ptr, nbr, rng, buffers, keys, broken):
                ok = False
                break
        ok = ok and not broken[0]
    for i in range(n):
        occupant_now[state_node[codes[i]]] = NOBODY
        o = nxt[i]
        if o != UNPLACED:
            occupant_next[_option_node(ptr, target, state_node, codes[i], o)] = NOBODY
            ln = _option_lane(ptr, lane, codes[i], o)
            if ln != NONE:
                lane_next[ln] = NOBODY
    return ok


@njit(cache=True)
def path_cost(ptr, target, next_state, move_cost, wait: float, code: int, positions) -> float:
    """LaCAM._cost_of on this model: a path's composite cost replayed from state ``code`` (a stand
    costs ``wait``, a move its price from the heading it has then), added up step by step."""
    cost = 0.0
    for k in range(1, positions.shape[0]):
        v = positions[k]
        if v == positions[k - 1]:
            cost += wait
            continue
        for m in range(ptr[code], ptr[code + 1]):
            if target[m] == v:
                cost += move_cost[m]
                code = next_state[m]
                break
        else:
            return np.inf  # not a move of the model: cannot happen for a plan of valid steps
    return cost


@njit(cache=True)
def transition_cost(ptr, target, move_cost, wait: float, codes, before, after, goal) -> float:
    """LaCAM._transition_cost on this model: the search's price of the joint step from situations
    ``codes`` (on nodes ``before``) to nodes ``after``, added robot by robot as LaCAM._step_cost
    adds it (standing on the goal free, standing ``wait``, a move its price from the robot's
    heading); inf if a robot cannot make its step (never between linked configurations)."""
    cost = 0.0
    for i in range(codes.shape[0]):
        if after[i] == before[i]:
            if before[i] != goal[i]:
                cost += wait
            continue
        code = codes[i]
        for m in range(ptr[code], ptr[code + 1]):
            if target[m] == after[i]:
                cost += move_cost[m]
                break
        else:
            return np.inf
    return cost


# -- the Python side -----------------------------------------------------------------------

class CompiledPIBT:
    """The readable PIBT's interface (:meth:`next_steps`) over the compiled kernel above.

    The per-robot tables (steps to go, suggested next nodes) are stacked into arrays once; the
    tie-breaking stream is the guides' :class:`TieBreaker`, read before and written back after
    every call, so that compiled and readable calls can be mixed and stay in step.
    """

    def __init__(self, model: JointSteps, guides: list[RobotGuide], swap: bool = True):
        if not fits(model, guides):
            raise ValueError("the compiled PIBT covers unit lanes, instant turns and order='steps' only")
        self.model = model
        self.guides = guides
        self.swap = swap
        space = model.space
        arrays = space.move_arrays()
        self.ptr, self.target, self.lane = arrays.ptr, arrays.target, arrays.lane
        self.state_node = arrays.state_node
        graph = space.graph
        V = model.node_count
        K = len(guides)
        neighbours = [sorted({int(graph.edge_target[e]) for e in graph.out_edges[v]}) for v in range(V)]
        self.nbr_ptr = np.zeros(V + 1, dtype=np.int64)
        self.nbr_ptr[1:] = np.cumsum([len(n) for n in neighbours])
        self.nbr = np.array([u for n in neighbours for u in n], dtype=np.int64)
        self.dist = np.empty((K, V), dtype=np.float64)
        for i, guide in enumerate(guides):
            self.dist[i] = guide.steps_to_go
        self.goal = np.array([g.goal for g in guides], dtype=np.int64)
        if any(g.suggested for g in guides):
            self.suggest = np.full((K, V), -1, dtype=np.int64)
            for i, guide in enumerate(guides):
                for here, there in guide.suggested.items():
                    self.suggest[i, here] = there
        else:
            self.suggest = np.full((0, 0), -1, dtype=np.int64)
        self.ties: TieBreaker = guides[0].ties if guides else TieBreaker(0)
        widest = int(np.max(np.diff(self.ptr))) + 1 if len(self.ptr) > 1 else 1
        self.buffers = np.zeros((K, widest), dtype=np.int64)
        self.keys = np.zeros(widest, dtype=np.float64)
        self.occupant_now = np.full(V, NOBODY, dtype=np.int64)
        self.occupant_next = np.full(V, NOBODY, dtype=np.int64)
        self.lane_now = np.full(model.lane_count, NOBODY, dtype=np.int64)
        self.lane_next = np.full(model.lane_count, NOBODY, dtype=np.int64)
        self.nxt = np.full(K, UNPLACED, dtype=np.int64)
        self._rng = np.zeros(1, dtype=np.int64)
        needed = 4 * K + 1000
        if sys.getrecursionlimit() < needed:  # as the readable PIBT; the kernel recurses in C
            sys.setrecursionlimit(needed)

    def next_options(self, codes: np.ndarray, order: np.ndarray,
                     fixed: Sequence[tuple[int, int]] = ()) -> np.ndarray | None:
        """Every robot's option index (into ``model.steps(code)``), or None if none fits ``fixed``."""
        if fixed:
            robots = np.fromiter((f[0] for f in fixed), dtype=np.int64, count=len(fixed))
            options = np.fromiter((f[1] for f in fixed), dtype=np.int64, count=len(fixed))
        else:
            robots = options = np.zeros(0, dtype=np.int64)
        self._rng[0] = self.ties.state
        ok = next_options(codes, order, robots, options, self.model.rings, self.swap, self.ptr, self.target,
                          self.lane, self.state_node, self.dist, self.goal, self.suggest, self.nbr_ptr, self.nbr,
                          self._rng, self.buffers, self.keys, self.occupant_now, self.occupant_next, self.lane_now,
                          self.lane_next, self.nxt)
        self.ties.state = int(self._rng[0])
        return self.nxt if ok else None

    def next_steps(self, codes: list[int], order: list[int],
                   fixed: Sequence[tuple[int, Step]] = ()) -> list[Step] | None:
        """The readable PIBT's :meth:`~chronofleet.shared.planners.pibt.PIBT.next_steps`, compiled."""
        steps_of = self.model.steps
        indexed = [(i, steps_of(codes[i]).index(step)) for i, step in fixed]
        chosen = self.next_options(np.asarray(codes, dtype=np.int64), np.asarray(order, dtype=np.int64), indexed)
        if chosen is None:
            return None
        return [steps_of(code)[o] for code, o in zip(codes, chosen.tolist())]
