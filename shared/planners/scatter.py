"""Routes that cross as few other robots as possible, for lacam to follow (LaCAM3's "scatter").

lacam's PIBT ranks a robot's moves by the steps still to go, so robots bound the same way all
pick the same shortest aisles and then push each other about.  LaCAM3 (Okumura, AAMAS 2024:
"Engineering LaCAM*", its "space utilization optimization", ``lacam3/src/scatter.cpp``) first
chooses every robot a route and has PIBT try the route's next node first.  Measured with LaCAM3
itself, that is most of its lead in sum of costs over a plain LaCAM (docs/planning.md).

The routes, as LaCAM3 makes them: each robot in turn (a random order, sweep after sweep) takes
the route from its start to its goal, at most :data:`MARGIN` steps longer than its shortest, that
meets the fewest other robots' routes, counted by time along the routes (a robot t steps along
its route is on that node at step t; a node another robot has arrived at and parks on counts for
every step after), fewest steps among those; a node is visited at most once and the start never
again.  Sweeps go on while the count of meetings falls (at least :data:`MIN_SWEEPS`) and the time
budget lasts.  A meeting is two robots on one node at one step, a robot on a node another has
parked on, or two robots swapping along one edge (one goes from u to v as the other goes from v
to u), as LaCAM3 counts them.  The swaps matter most: without them the routes of robots bound
opposite ways down one aisle met on no node yet ran head-on, and lacam following them did far
worse (MovingAI warehouse-10-20-10-2-1, 600 robots, scen 1, lacam's first solution, SOC in steps
over the lower bound: 1.76 without, 1.52 with; LaCAM3's 1.44).  To count swaps the robots on each
node at each step are kept as linked lists (``head``, ``link``) beside the counts.

Routes only change what PIBT tries first, so lacam stays complete whatever they are.
"""

from __future__ import annotations

import random
import time

import numpy as np

from chronofleet.shared import numba_cache

numba_cache.settle(__file__)  # before numba is imported: it reads NUMBA_CACHE_DIR on import

from numba import njit  # noqa: E402

MARGIN = 10
"""Steps a route may be longer than the robot's shortest (LaCAM3's ``--scatter-margin``)."""
MIN_SWEEPS = 2
MAX_SWEEPS = 8
UNREACHED = 1 << 40
FIELD = 1 << 20
"""Keys of the open list pack (meetings, steps + steps to go, node) into one integer, FIELD apart."""


@njit(cache=True, inline="always")
def _meetings(v: int, t: int, counts, goal_time) -> int:
    """Other robots on node v at step t by their routes, plus one if a robot parks there by then."""
    found = 0
    if t < counts.shape[1]:
        found = counts[v, t]
    if goal_time[v] >= 0 and t > goal_time[v]:
        found += 1
    return found


@njit(cache=True, inline="always")
def _swaps(v: int, u: int, t: int, head, link, paths, lengths) -> int:
    """Other robots that, by their routes, go from u to v while this one goes from v to u (steps t
    to t + 1): they would swap along the edge."""
    found = 0
    if t < head.shape[1]:
        j = head[u, t]
        while j != -1:
            if lengths[j] > t + 1 and paths[j, t + 1] == v:
                found += 1
            j = link[j, t]
    return found


@njit(cache=True)
def _enroll(i: int, paths, lengths, counts, goal_time, goals, head, link, sign: int) -> int:
    """Add (sign 1) or take away (-1) robot i's route in the counts (and in the lists of robots on
    each node at each step); the meetings it has."""
    n = lengths[i]
    if n == 0:
        return 0
    met = 0
    if sign < 0:
        goal_time[goals[i]] = -1
    for t in range(n):
        v = paths[i, t]
        if sign < 0 and t < counts.shape[1]:
            counts[v, t] -= 1
            if head[v, t] == i:  # out of the list of robots on v at step t
                head[v, t] = link[i, t]
            else:
                j = head[v, t]
                while link[j, t] != i:
                    j = link[j, t]
                link[j, t] = link[i, t]
        if t > 0:
            met += _meetings(v, t, counts, goal_time) + _swaps(paths[i, t - 1], v, t - 1, head, link, paths, lengths)
        if sign > 0 and t < counts.shape[1]:
            counts[v, t] += 1
            link[i, t] = head[v, t]
            head[v, t] = i
    last = paths[i, n - 1]
    for t in range(n, counts.shape[1]):
        met += counts[last, t]  # robots that drive over its goal after it has parked there
    if sign > 0:
        goal_time[goals[i]] = n - 1
    return met


@njit(cache=True)
def _route(i: int, start: int, goal: int, bound: int, nbr_ptr, nbr, dist, counts, goal_time, head, link, paths,
           lengths, parent, closed_list, heap_key, heap_g, heap_v, heap_parent, out) -> int:
    """Robot i's route of fewest meetings within ``bound`` steps into ``out``; its length (0: none)."""
    size = 0
    heap_key[0] = dist[i, start]
    heap_g[0] = 0
    heap_v[0] = start
    heap_parent[0] = -1
    size = 1
    closed = 0
    found = False
    while size > 0:
        key = heap_key[0]
        g = heap_g[0]
        v = heap_v[0]
        par = heap_parent[0]
        size -= 1
        if size > 0:  # pop: move the last entry to the root and sift it down
            k = 0
            lk, lg, lv, lp = heap_key[size], heap_g[size], heap_v[size], heap_parent[size]
            while True:
                c = 2 * k + 1
                if c >= size:
                    break
                if c + 1 < size and heap_key[c + 1] < heap_key[c]:
                    c += 1
                if heap_key[c] >= lk:
                    break
                heap_key[k], heap_g[k], heap_v[k], heap_parent[k] = heap_key[c], heap_g[c], heap_v[c], heap_parent[c]
                k = c
            heap_key[k], heap_g[k], heap_v[k], heap_parent[k] = lk, lg, lv, lp
        if parent[v] != -2:
            continue  # closed already
        parent[v] = par
        closed_list[closed] = v
        closed += 1
        if v == goal:
            found = True
            break
        met_here = key // (FIELD * FIELD)
        for k2 in range(nbr_ptr[v], nbr_ptr[v + 1]):
            u = nbr[k2]
            if u == start or parent[u] != -2:
                continue
            d_u = dist[i, u]
            if d_u + g + 1 > bound:
                continue
            met = met_here + _meetings(u, g + 1, counts, goal_time) + _swaps(v, u, g, head, link, paths, lengths)
            if size == heap_key.shape[0]:
                continue  # full (never with room for every arc): drop the entry
            # push
            nk = met * FIELD * FIELD + (g + 1 + d_u) * FIELD + u
            k = size
            size += 1
            while k > 0:
                p = (k - 1) // 2
                if heap_key[p] <= nk:
                    break
                heap_key[k], heap_g[k], heap_v[k], heap_parent[k] = heap_key[p], heap_g[p], heap_v[p], heap_parent[p]
                k = p
            heap_key[k], heap_g[k], heap_v[k], heap_parent[k] = nk, g + 1, u, v
    n = 0
    if found:
        v = goal
        while v != -1:
            out[n] = v
            n += 1
            v = parent[v]
        for a in range(n // 2):
            out[a], out[n - 1 - a] = out[n - 1 - a], out[a]
    for c in range(closed):
        parent[closed_list[c]] = -2
    return n


@njit(cache=True)
def sweep(order, starts, goals, margin: int, nbr_ptr, nbr, dist, paths, lengths, counts, goal_time, head, link,
          parent, closed_list, heap_key, heap_g, heap_v, heap_parent, out) -> int:
    """One sweep over the robots in ``order``: each re-routed against the others; the change in
    the count of meetings."""
    change = 0
    for i in order:
        change -= _enroll(i, paths, lengths, counts, goal_time, goals, head, link, -1)
        n = _route(i, starts[i], goals[i], dist[i, starts[i]] + margin, nbr_ptr, nbr, dist, counts, goal_time,
                   head, link, paths, lengths, parent, closed_list, heap_key, heap_g, heap_v, heap_parent, out)
        if n > 0:
            lengths[i] = n
            for t in range(n):
                paths[i, t] = out[t]
        change += _enroll(i, paths, lengths, counts, goal_time, goals, head, link, 1)
    return change


def scatter_routes(neighbours: list[list[int]], steps_to_go: list[np.ndarray], starts: list[int], goals: list[int],
                   *, seed: int = 0, budget_s: float = 1.0, margin: int = MARGIN) -> tuple[list[list[int]], dict]:
    """Every robot's route (node indices from start to goal; empty where the goal is out of reach)
    and what was done (sweeps, meetings left, seconds)."""
    began = time.perf_counter()
    K = len(starts)
    V = len(neighbours)
    nbr_ptr = np.zeros(V + 1, dtype=np.int64)
    nbr_ptr[1:] = np.cumsum([len(n) for n in neighbours])
    nbr = np.array([u for n in neighbours for u in n], dtype=np.int64)
    dist = np.empty((K, V), dtype=np.int64)
    for i, d in enumerate(steps_to_go):
        dist[i] = np.where(np.isfinite(d), d, UNREACHED).astype(np.int64)
    s = np.array(starts, dtype=np.int64)
    g = np.array(goals, dtype=np.int64)
    reachable = dist[np.arange(K), s] < UNREACHED
    longest = int(dist[np.arange(K), s][reachable].max(initial=0)) + margin + 1
    if V >= FIELD or longest >= FIELD:  # the open list's packed keys would overflow: no routes
        return [[] for _ in range(K)], {"sweeps": 0, "meetings": 0, "seconds": 0.0, "skipped": "map too large"}
    paths = np.zeros((K, longest + 1), dtype=np.int64)
    lengths = np.zeros(K, dtype=np.int64)
    counts = np.zeros((V, longest + 1), dtype=np.int32)
    goal_time = np.full(V, -1, dtype=np.int64)
    head = np.full((V, longest + 1), -1, dtype=np.int32)
    link = np.full((K, longest + 1), -1, dtype=np.int32)
    parent = np.full(V, -2, dtype=np.int64)
    closed_list = np.zeros(V, dtype=np.int64)
    room = max(16, len(nbr) + 1)
    heap_key = np.zeros(room, dtype=np.int64)
    heap_g = np.zeros(room, dtype=np.int64)
    heap_v = np.zeros(room, dtype=np.int64)
    heap_parent = np.zeros(room, dtype=np.int64)
    out = np.zeros(V, dtype=np.int64)
    rng = random.Random(seed)
    robots = [i for i in range(K) if reachable[i]]
    meetings = 0
    sweeps = 0
    best: tuple[np.ndarray | None, np.ndarray | None] = (None, None)
    best_meetings = None
    while sweeps < MAX_SWEEPS:
        rng.shuffle(robots)
        meetings += sweep(np.array(robots, dtype=np.int64), s, g, margin, nbr_ptr, nbr, dist, paths, lengths,
                          counts, goal_time, head, link, parent, closed_list, heap_key, heap_g, heap_v, heap_parent, out)
        sweeps += 1
        if best_meetings is not None and meetings >= best_meetings and sweeps > MIN_SWEEPS:
            break
        best_meetings = meetings
        best = (paths.copy(), lengths.copy())
        if time.perf_counter() - began > budget_s or meetings == 0:
            break
    kept_paths, kept_lengths = best
    assert kept_paths is not None and kept_lengths is not None
    routes = [kept_paths[i, : kept_lengths[i]].tolist() for i in range(K)]
    return routes, {"sweeps": sweeps, "meetings": int(best_meetings or 0),
                    "seconds": round(time.perf_counter() - began, 6)}
