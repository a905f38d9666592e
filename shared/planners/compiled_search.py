"""The safe-interval search compiled: the same search as the readable one, on arrays, under numba.

:mod:`chronofleet.shared.planners.safe_interval_search` is the model and the judge: this module does exactly
what it does, step for step, so that it returns the same path (the property tests in
tests/test_compiled_search.py check cost and conflict-freedom against it on random maps and
tables).  Only the data layout differs, because that is where the time went (issue 11: 95 % of
planning in the readable search's Python dicts, closures and tuples):

* the states and moves are CSR arrays (:meth:`SearchSpace.move_arrays`), the heuristic and the
  excess bound are the cost-to-go arrays :class:`SearchSpace` already has;
* the other robots' node-steps and lane-steps come from the table's sorted arrays
  (:meth:`ReservationTable.index`), kept up to date as robots reserve and release, so a node's
  safe intervals are one scan of its few held steps instead of a sort of a dict;
* safe intervals, the per-(state, interval) lists of arrivals that dominance looks at, the search
  entries and the open list (a binary heap ordered like the readable one's tuples, so ties break
  the same way) are growable arrays inside one compiled function.

The search runs under numba's ``@njit(cache=True)``: compiled to machine code on the first call
(a few seconds) and cached on disk next to this file, so later processes load it in well under a
second.  Set ``CHRONOFLEET_SEARCH=readable`` to make the planners use the readable search instead
(:func:`chronofleet.shared.planners.safe_interval_search.default_search`), e.g. to check a result against
the model.
"""

from __future__ import annotations

import threading
import weakref

import numpy as np

from chronofleet.shared import numba_cache

numba_cache.settle(__file__)  # before numba is imported: it reads NUMBA_CACHE_DIR on import

from numba import njit  # noqa: E402

from chronofleet.shared.planners.safe_interval_search import FOREVER, least_step_cost_at_pace
from chronofleet.shared.reservation_index import first_at_or_after
from chronofleet.shared.planners.space_time_search import DEFAULT_EXPANSION_BUDGET, SearchResult, prepare
from chronofleet.shared.reservations import ReservationTable, TimedPath
from chronofleet.shared.search_space import INF, SearchSpace

FOUND, BUDGET_EXHAUSTED, NO_PATH, OUT_OF_ROOM = 0, 1, 2, 3


def numba_version() -> str:
    """The numba this search is compiled with (for benchmark reports)."""
    import numba

    return numba.__version__


def plan_robot(
    space: SearchSpace,
    table: ReservationTable,
    robot: str,
    start: int,
    goal: int,
    *,
    start_step: int = 0,
    start_heading: float | None = None,
    horizon: int | None = None,
    expansion_budget: int = DEFAULT_EXPANSION_BUDGET,
    park_at_goal: bool = True,
    dwell: int = 0,
) -> SearchResult:
    """Least-cost timed path for ``robot``: the contract, and the answer, of the readable
    :func:`chronofleet.shared.planners.safe_interval_search.plan_robot`."""
    if dwell < 0:
        raise ValueError(f"dwell must be >= 0 steps, got {dwell}")
    setup = prepare(space, table, robot, start, goal, start_step, start_heading, horizon, park_at_goal)
    if isinstance(setup, SearchResult):
        return setup
    if dwell and horizon is None:  # the default horizon's route length, at this robot's pace
        base = max(table.last_step, start_step)
        horizon = base + (1 + dwell) * (setup.horizon - base)
    else:
        horizon = setup.horizon
    arrays = space.move_arrays()
    index = table.index()
    gap = table.gap
    park_from = _park_from(table, robot, gap)
    excess = arrays.zeros if setup.excess is None else setup.excess
    nodes, lanes = index.nodes, index.lanes
    work = _workspace(space)
    with work.lock:
        status = OUT_OF_ROOM
        while status == OUT_OF_ROOM:
            status, cost, expansions, last = _search(
                arrays.ptr, arrays.next_state, arrays.target, arrays.lane, arrays.tau, arrays.rotation, arrays.cost,
                arrays.state_node, arrays.node_first_state, arrays.node_state_count,
                setup.h_goal, excess, setup.goal_from, least_step_cost_at_pace(space, dwell),
                nodes.offset, nodes.count, nodes.steps, nodes.holders,
                lanes.offset, lanes.count, lanes.steps, lanes.holders,
                park_from, index.known_number(robot), gap, space.cost_model.wait_cost,
                setup.start_state, start_step, goal, horizon, expansion_budget, park_at_goal, dwell,
                *work.buffers)
            if status == OUT_OF_ROOM:
                work.grow()
        path = _rebuild(arrays, space.graph.node_count, last, work.entries) if status == FOUND else None
    node_ids = space.graph.node_ids
    if status == FOUND:
        return SearchResult(path, float(cost), "", int(expansions))
    if status == BUDGET_EXHAUSTED:
        return SearchResult(None, INF, f"search budget of {expansion_budget} expansions exhausted "
                            f"before reaching {node_ids[goal]} (horizon step {horizon})", int(expansions))
    return SearchResult(None, INF, f"no conflict-free path to {node_ids[goal]} within the horizon "
                        f"(step {horizon}); every way is held by other robots", int(expansions))


def _park_from(table: ReservationTable, robot: str, gap: int) -> np.ndarray:
    """Per node, the first step (less ``gap``) from which a robot other than ``robot`` is
    parked there (:data:`FOREVER`: nobody is).  Read off the table's array of parking steps
    (``ParkedNodes.since``) in one vector operation; a loop over the parked robots was 2.5 ms a
    search with 5,000 robots."""
    since = table.parked.since
    park_from = np.where(since < FOREVER, since - gap, FOREVER) if gap else since.copy()
    own = table.parked_node_of(robot)
    for node in ([] if own is None else [own]) + [n for n, _ in table.held_nodes_of(robot)]:
        if table.parked.get(node, (0, None))[1] == robot:
            park_from[node] = FOREVER
    return park_from


class _Workspace:
    """The search's arrays, kept between calls on one search space.

    Allocating them afresh for every robot measured slower than the search itself (fresh memory
    is paid for in page faults), so they are allocated once, grown when a search needs more, and
    left clean (every node "not seen", every arrival list empty) by the search when it returns.
    The lock keeps two threads from sharing them.
    """

    def __init__(self, node_count: int):
        cap = 1 << 14  # enough for most searches on a warehouse map; grown when not
        self.lock = threading.Lock()
        self.buffers = [
            np.full((3, node_count), -1, dtype=np.int64),  # per node: interval offset, count, arrival base
            np.zeros(node_count, dtype=np.int64),          # the nodes opened by the search
            np.zeros((2, cap), dtype=np.int64),            # safe intervals: starts, ends
            np.full(cap, -1, dtype=np.int64),              # per (state, interval): last arrival
            np.zeros((2, cap), dtype=np.int64),            # arrivals: step, previous arrival
            np.zeros(cap, dtype=np.float64),               # arrivals: cost
            np.zeros((6, cap), dtype=np.int64),            # entries: state, step, parent, move, departure, interval
            np.zeros((2, cap), dtype=np.float64),          # open list: f, g
            np.zeros(cap, dtype=np.int64),                 # open list: entry
        ]

    def grow(self) -> None:
        """Twice the room in every growing array (a search ran out of it and runs again)."""
        for i in range(2, len(self.buffers)):
            old = self.buffers[i]
            new = np.full(old.shape[:-1] + (2 * old.shape[-1],), -1 if i == 3 else 0, dtype=old.dtype)
            self.buffers[i] = new

    @property
    def entries(self) -> np.ndarray:
        return self.buffers[6]


_workspaces: "weakref.WeakKeyDictionary[SearchSpace, _Workspace]" = weakref.WeakKeyDictionary()


def _workspace(space: SearchSpace) -> _Workspace:
    work = _workspaces.get(space)
    if work is None:
        work = _workspaces[space] = _Workspace(space.graph.node_count)
    return work


def _rebuild(arrays, V: int, eid: int, entries: np.ndarray) -> TimedPath:
    """The found path, from the chain of search entries ending at ``eid``."""
    first_step, positions = _positions(eid, entries, arrays.state_node, arrays.edge, arrays.tau, arrays.target, V)
    return TimedPath(int(first_step), positions.tolist())


# -- the compiled search ------------------------------------------------------------------------

# ``_nrt=False`` compiles without numba's reference counting of arrays (an option its type hints
# do not list): the search allocates nothing, it only reads and writes the arrays it is given, and
# the atomic counter updates measured as half of its time on this machine.  Helpers are inlined
# into the search, where the same holds.  ``nogil``: the search touches no Python object, so it
# lets go of the interpreter lock while it runs, and the coordinator's Zenoh threads keep taking
# messages in meanwhile (a search of tens of milliseconds no longer holds up the session).
_compiled = njit(cache=True, _nrt=False, nogil=True)  # type: ignore[call-overload]
_inlined = njit(cache=True, inline="always", _nrt=False)  # type: ignore[call-overload]


@_inlined
def _first_end_at_or_after(intervals, o, c, t):
    """Index (from ``o``) of the first interval of ``intervals[:, o:o+c]`` that ends at ``>= t``."""
    lo = 0
    hi = c
    while lo < hi:
        mid = (lo + hi) >> 1
        if intervals[1, o + mid] < t:
            lo = mid + 1
        else:
            hi = mid
    return lo


@_inlined
def _lane_held_by_other(l_off, l_cnt, l_steps, l_holders, lane, x, robot):
    o = l_off[lane]
    c = l_cnt[lane]
    i = first_at_or_after(l_steps, o, c, x)
    return i < c and l_steps[o + i] == x and l_holders[o + i] != robot


@_inlined
def _first_free_departure(l_off, l_cnt, l_steps, l_holders, lane, depart, latest, tau, gap, robot):
    """Earliest d in [depart, latest] with the lane free for steps d .. d+tau-1 (-1 if none)."""
    d = depart
    while d <= latest:
        blocked = False
        for x in range(d + tau - 1 + gap, d - 1 - gap, -1):
            if _lane_held_by_other(l_off, l_cnt, l_steps, l_holders, lane, x, robot):
                d = x + 1 + gap
                blocked = True
                break
        if not blocked:
            return d
    return -1


@_inlined
def _heap_less(keys, he, i, j):
    """The readable heap's order on ``(f, -g, entry id)``."""
    if keys[0, i] != keys[0, j]:
        return keys[0, i] < keys[0, j]
    if keys[1, i] != keys[1, j]:
        return keys[1, i] > keys[1, j]
    return he[i] < he[j]


@_inlined
def _heap_swap(keys, he, i, j):
    keys[0, i], keys[0, j] = keys[0, j], keys[0, i]
    keys[1, i], keys[1, j] = keys[1, j], keys[1, i]
    he[i], he[j] = he[j], he[i]


@_inlined
def _sift_up(keys, he, i):
    while i > 0:
        parent = (i - 1) // 2
        if _heap_less(keys, he, i, parent):
            _heap_swap(keys, he, i, parent)
            i = parent
        else:
            break


@_inlined
def _sift_down(keys, he, size):
    i = 0
    while True:
        left = 2 * i + 1
        if left >= size:
            break
        best = left
        right = left + 1
        if right < size and _heap_less(keys, he, right, left):
            best = right
        if _heap_less(keys, he, best, i):
            _heap_swap(keys, he, best, i)
            i = best
        else:
            break


@_inlined
def _bound(h_goal, excess, goal_from, step_cost, state, t):
    """``SearchSetup.bound``: the cost-to-go, raised to the steps the goal is still held for."""
    h = h_goal[state]
    wait_left = goal_from - t
    if wait_left > 0:
        x = wait_left * step_cost + excess[state]
        return h if h >= x else x
    return h


@_inlined
def _open_node(n, n_off, n_cnt, n_steps, n_holders, park_from, robot, gap, node_state_count,
               per_node, opened, n_opened, intervals, iv_used, closed_head, closed_used):
    """Node ``n``'s safe intervals (``SafeIntervals.of``) and room for their arrival lists.

    Returns the new fill levels of the intervals, the arrival lists and the opened nodes, or
    ``iv_used = -1`` if the workspace has no room for them.
    """
    o = n_off[n]
    c = n_cnt[n]
    if iv_used + c + 1 > intervals.shape[1]:
        return -1, closed_used, n_opened
    per_node[0, n] = iv_used
    opened[n_opened] = n
    lo = 0
    pf = park_from[n]
    for i in range(c):
        if n_holders[o + i] == robot:
            continue
        t = n_steps[o + i]
        if t - gap >= pf:
            break
        if t - gap > lo:
            intervals[0, iv_used] = lo
            intervals[1, iv_used] = t - gap - 1
            iv_used += 1
        lo = max(lo, t + gap + 1)
    if pf > lo:
        intervals[0, iv_used] = lo
        intervals[1, iv_used] = pf - 1 if pf < FOREVER else FOREVER
        iv_used += 1
    per_node[1, n] = iv_used - per_node[0, n]
    per_node[2, n] = closed_used
    closed_used += per_node[1, n] * node_state_count[n]
    if closed_used > len(closed_head):
        return -1, closed_used, n_opened + 1
    return iv_used, closed_used, n_opened + 1


@njit(cache=True)
def _positions(eid, entries, state_node, m_edge, m_tau, m_target, V):
    """(first step, positions per step) along the entries' parent chain ending at ``eid``.

    The readable search's ``_rebuild``: wait on a node until the departure, then ``V + edge``
    for the steps inside a long edge, then the target.
    """
    length = 0
    e = eid
    while entries[2, e] != -1:
        e = entries[2, e]
    first = e
    first_step = entries[1, first]
    length = entries[1, eid] - first_step + 1
    positions = np.empty(length, dtype=np.int64)
    # walk back from the end, filling each move's steps right to left
    e = eid
    i = length - 1
    while e != first:
        k = entries[3, e]
        depart = entries[4, e]
        parent = entries[2, e]
        positions[i] = m_target[k]
        i -= 1
        for _ in range(m_tau[k] - 1):
            positions[i] = V + m_edge[k]
            i -= 1
        here = state_node[entries[0, parent]]
        for _ in range(depart - entries[1, parent]):
            positions[i] = here
            i -= 1
        e = parent
    positions[0] = state_node[entries[0, first]]
    return first_step, positions


@_compiled
def _search(ptr, m_next, m_target, m_lane, m_tau, m_rot, m_cost,
            state_node, node_first_state, node_state_count,
            h_goal, excess, goal_from, step_cost,
            n_off, n_cnt, n_steps, n_holders,
            l_off, l_cnt, l_steps, l_holders,
            park_from, robot, gap, wait_cost,
            start_state, start_step, goal, horizon, budget, park_at_goal, dwell,
            per_node, opened, intervals, closed_head, arrivals, arrival_g, entries, heap_keys, heap_entry):
    """The loop of ``safe_interval_search.plan_robot`` on arrays; see that function for the why.

    The last nine arguments are the workspace (:class:`_Workspace`), clean on entry and left clean.
    Returns (status, cost, expansions, last entry); status OUT_OF_ROOM asks for a bigger workspace.
    Nothing here assigns an array variable in the loop: that costs atomic reference counting,
    which measured as most of the search's time.
    """
    n_opened = 0
    iv_used = 0
    closed_used = 0
    a_used = 0
    e_used = 0
    h_size = 0
    expansions = 0
    status = NO_PATH
    cost = INF
    last = -1

    u = state_node[start_state]
    iv_used, closed_used, n_opened = _open_node(
        u, n_off, n_cnt, n_steps, n_holders, park_from, robot, gap, node_state_count,
        per_node, opened, n_opened, intervals, iv_used, closed_head, closed_used)
    if iv_used < 0:
        status = OUT_OF_ROOM
    p = per_node[0, u]
    i = _first_end_at_or_after(intervals, p, per_node[1, u], start_step)
    if status != OUT_OF_ROOM and i < per_node[1, u] and intervals[0, p + i] <= start_step:  # prepare() checked the start is free
        entries[0, 0] = start_state
        entries[1, 0] = start_step
        entries[2, 0] = -1
        entries[3, 0] = -1
        entries[4, 0] = start_step
        entries[5, 0] = i
        e_used = 1
        heap_keys[0, 0] = _bound(h_goal, excess, goal_from, step_cost, start_state, start_step)
        heap_keys[1, 0] = 0.0
        heap_entry[0] = 0
        h_size = 1

    while h_size > 0:
        eid = heap_entry[0]
        g = heap_keys[1, 0]
        h_size -= 1
        if h_size > 0:
            heap_keys[0, 0] = heap_keys[0, h_size]
            heap_keys[1, 0] = heap_keys[1, h_size]
            heap_entry[0] = heap_entry[h_size]
            _sift_down(heap_keys, heap_entry, h_size)
        s = entries[0, eid]
        t = entries[1, eid]
        iv = entries[5, eid]
        u = state_node[s]
        key = per_node[2, u] + iv * node_state_count[u] + (s - node_first_state[u])
        dominated = False
        a = closed_head[key]
        while a != -1:
            if arrivals[0, a] <= t and arrival_g[a] + wait_cost * (t - arrivals[0, a]) <= g + 1e-12:
                dominated = True
                break
            a = arrivals[1, a]
        if dominated:
            continue
        if a_used == len(arrival_g):
            status = OUT_OF_ROOM
            break
        arrivals[0, a_used] = t
        arrivals[1, a_used] = closed_head[key]
        arrival_g[a_used] = g
        closed_head[key] = a_used
        a_used += 1
        u_end = intervals[1, per_node[0, u] + iv]
        if u == goal and (u_end == FOREVER or not park_at_goal):
            status = FOUND
            cost = g
            last = eid
            break
        expansions += 1
        if expansions > budget:
            status = BUDGET_EXHAUSTED
            break
        for k in range(ptr[s], ptr[s + 1]):
            ns = m_next[k]
            if h_goal[ns] == INF:
                continue
            tau = m_tau[k]
            earliest = t + m_rot[k] + dwell
            latest_depart = min(u_end, horizon - tau)
            if earliest > latest_depart:
                continue
            v = m_target[k]
            if per_node[0, v] < 0:  # the target's safe intervals, on first sight
                iv_used, closed_used, n_opened = _open_node(
                    v, n_off, n_cnt, n_steps, n_holders, park_from, robot, gap, node_state_count,
                    per_node, opened, n_opened, intervals, iv_used, closed_head, closed_used)
                if iv_used < 0:
                    status = OUT_OF_ROOM
                    break
            p = per_node[0, v]
            nv = per_node[1, v]
            j = _first_end_at_or_after(intervals, p, nv, earliest + tau)
            while j < nv and intervals[0, p + j] <= latest_depart + tau:
                lo_d = max(earliest, intervals[0, p + j] - tau)
                hi_d = min(latest_depart, intervals[1, p + j] - tau)
                d = -1
                if lo_d <= hi_d:
                    d = _first_free_departure(l_off, l_cnt, l_steps, l_holders, m_lane[k], lo_d, hi_d, tau,
                                              gap, robot)
                if d >= 0:
                    arrive = d + tau
                    ng = g + m_cost[k] + wait_cost * (d - earliest)
                    nkey = per_node[2, v] + j * node_state_count[v] + (ns - node_first_state[v])
                    dominated = False
                    a = closed_head[nkey]
                    while a != -1:
                        if arrivals[0, a] <= arrive and arrival_g[a] + wait_cost * (arrive - arrivals[0, a]) <= ng + 1e-12:
                            dominated = True
                            break
                        a = arrivals[1, a]
                    if not dominated:
                        if e_used == entries.shape[1] or h_size == len(heap_entry):
                            status = OUT_OF_ROOM
                            break
                        entries[0, e_used] = ns
                        entries[1, e_used] = arrive
                        entries[2, e_used] = eid
                        entries[3, e_used] = k
                        entries[4, e_used] = d
                        entries[5, e_used] = j
                        heap_keys[0, h_size] = ng + _bound(h_goal, excess, goal_from, step_cost, ns, arrive)
                        heap_keys[1, h_size] = ng
                        heap_entry[h_size] = e_used
                        _sift_up(heap_keys, heap_entry, h_size)
                        h_size += 1
                        e_used += 1
                j += 1
            if status == OUT_OF_ROOM:
                break
        if status == OUT_OF_ROOM:
            break

    # leave the workspace clean for the next search
    for i in range(n_opened):
        per_node[0, opened[i]] = -1
    for i in range(min(closed_used, len(closed_head))):
        closed_head[i] = -1
    return status, cost, expansions, last


# -- the heuristic: least costs back from a goal ---------------------------------------------------

@njit(cache=True, nogil=True)
def least_costs_to(indptr, indices, weights, sources, n):  # pragma: no cover - compiled
    """Dijkstra from ``sources`` over a CSR graph (``indptr``, ``indices``, ``weights``): the least
    cost to reach every vertex (inf where none).  Run on the reversed state graph, that is the
    exact cost-to-go of the search's heuristic (:meth:`SearchSpace.cost_to_go`).

    Why here and compiled: on the League of Robot Runners' large warehouse (141,000 states) SciPy's
    Dijkstra took 65 ms a goal and held the interpreter lock all along; this takes a fraction of
    that and lets go of the lock (``nogil``), so a coordinator can compute a task's table in a
    worker thread while its event loop goes on.  A binary heap with lazy deletion.
    """
    dist = np.full(n, np.inf)
    size = len(indices) + len(sources) + 1
    heap_cost = np.empty(size)
    heap_vertex = np.empty(size, dtype=np.int64)
    count = 0
    for s in sources:
        if dist[s] > 0.0:
            dist[s] = 0.0
            # push (0, s): sift up
            i = count
            count += 1
            while i > 0:
                parent = (i - 1) >> 1
                if heap_cost[parent] <= 0.0:
                    break
                heap_cost[i] = heap_cost[parent]
                heap_vertex[i] = heap_vertex[parent]
                i = parent
            heap_cost[i] = 0.0
            heap_vertex[i] = s
    while count > 0:
        d = heap_cost[0]
        u = heap_vertex[0]
        # pop the root: move the last entry down from the top
        count -= 1
        last_cost = heap_cost[count]
        last_vertex = heap_vertex[count]
        i = 0
        while True:
            child = 2 * i + 1
            if child >= count:
                break
            if child + 1 < count and heap_cost[child + 1] < heap_cost[child]:
                child += 1
            if heap_cost[child] >= last_cost:
                break
            heap_cost[i] = heap_cost[child]
            heap_vertex[i] = heap_vertex[child]
            i = child
        heap_cost[i] = last_cost
        heap_vertex[i] = last_vertex
        if d > dist[u]:
            continue  # a stale entry: u was reached more cheaply since
        for k in range(indptr[u], indptr[u + 1]):
            v = indices[k]
            nd = d + weights[k]
            if nd < dist[v]:
                dist[v] = nd
                i = count
                count += 1
                while i > 0:
                    parent = (i - 1) >> 1
                    if heap_cost[parent] <= nd:
                        break
                    heap_cost[i] = heap_cost[parent]
                    heap_vertex[i] = heap_vertex[parent]
                    i = parent
                heap_cost[i] = nd
                heap_vertex[i] = v
    return dist
