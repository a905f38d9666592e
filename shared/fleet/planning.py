"""Planning one robot against the table: a new order, a plan continued, a robot moved aside.

Every plan the fleet sends is made here, with the single-robot search of the paper's method
(:func:`chronofleet.shared.planners.safe_interval_search.default_search`: compiled, unless
``CHRONOFLEET_SEARCH=readable``) against everything else in the
reservation table, and reserved at once:

* :meth:`RobotPlanner.plan_idle_robot` plans an idle robot from where it is parked, ``lead_steps``
  after now (time for the plan to reach it); a busy robot is never planned this way, since
  replacing an order it may already be driving would free reservations it still needs.
* :meth:`RobotPlanner.continue_plan` keeps a busy robot's plan up to a node it has reached or
  been released to and plans the rest again (an update of the same order): what the fault
  policy and the claims use to route robots around a robot that stands in their way.
* :meth:`RobotPlanner.move_aside` and :meth:`RobotPlanner.clear_route` send idle robots that
  stand on a goal or a route to the nearest free node (:meth:`RobotPlanner.free_spot`).

A robot known to be slow is planned at its pace (:meth:`RobotPlanner.dwell_of`).  Which robot
takes which task is :mod:`chronofleet.shared.fleet.assignment`'s question, not this module's.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, fields
from collections.abc import Set as AbstractSet

import numpy as np
from scipy.sparse import csr_matrix  # type: ignore[import-untyped]
from scipy.sparse.csgraph import breadth_first_order  # type: ignore[import-untyped]

from chronofleet.shared.fleet.history import History
from chronofleet.shared.fleet.records import ASIDE_PREFIX, ASIDE_SPOTS, MAX_ASIDE_DEPTH, MAX_DWELL, SLOW_PACE, VISIT_SPOTS, RobotRecord
from chronofleet.shared.fleet.release_gate import ReleaseGate
from chronofleet.shared.fleet.state import FleetState
from chronofleet.shared.fleet.walk import NodeWalk
from chronofleet.shared.planners.safe_interval_search import default_search
from chronofleet.shared.protocol import Message, RobotPlan
from chronofleet.shared.reservations import ReservationConflict, TimedPath
from chronofleet.shared.search_space import INF

def _walk(V: int, heads: np.ndarray, tails: np.ndarray, keep: np.ndarray, source: int) -> np.ndarray:
    """The nodes a breadth-first walk from ``source`` reaches over the edges ``heads[i] -> tails[i]``
    for which ``keep[i]`` (SciPy's compiled walk)."""
    matrix = csr_matrix((np.ones(int(keep.sum()), dtype=np.int8), (heads[keep], tails[keep])), shape=(V, V))
    return breadth_first_order(matrix, source, directed=True, return_predecessors=False).astype(np.int64)


@dataclass
class FailureRegion:
    """What could change the answer of a failed search (:meth:`RobotPlanner.failure_region`)."""

    nodes: np.ndarray
    """A reservation let go on one of these nodes could make a path."""
    reach: np.ndarray | None
    """Walled off, for a task any robot may take: the nodes from which the goal can be reached
    (only a robot there is another question); None: a robot anywhere else is."""
    slips: bool
    """Some wall parks only later, so a path let go anywhere could let a robot slip through first."""


TableSnapshot = tuple[TimedPath | None, tuple[int, int] | None, list[tuple[int, int]]]
"""What :meth:`ReservationTable.snapshot` returns for one robot, and ``put_back`` takes."""


class RobotPlanner:
    """Plans single robots against the reservation table and reserves what it plans."""

    def __init__(self, state: FleetState, history: History, gate: ReleaseGate):
        self.state = state
        self.history = history
        self.gate = gate
        self.search = default_search()  # the compiled safe-interval search (or the readable one, by choice)
        self.walk = NodeWalk(state.compiled)
        self.queued_goals: set[int] | None = None
        """While a round of assignment runs: the queued tasks' goals when it began (tasks only
        leave the queue during the round, so it is the same set or a little more); else None,
        and :meth:`free_spot` reads the queue (with 7,500 queued tasks, reading it for every robot
        moved aside cost 13 ms a time, 4 s in 10 steps of 5,000 robots)."""

    def dwell_of(self, record: RobotRecord) -> int:
        """Steps to stand before each move when planning ``record``: 0 for a robot that keeps up,
        about ``1 / pace - 1`` for one that is known to be slow (only with re-timing on)."""
        if self.state.replan_delay_steps <= 0 or record.pace >= SLOW_PACE:
            return 0
        return min(MAX_DWELL, round(1.0 / max(record.pace, 1e-3)) - 1)

    def plan_idle_robot(self, robot: RobotRecord, order_id: str, goal: int, step: int, epoch: float,
                        step_seconds: float, *, check_walls: bool = False, visit: bool = False,
                        max_steps: int | None = None) -> RobotPlan | None:
        """Plan idle ``robot`` from its parked node to ``goal``; reserve and return the plan message.

        Only an idle robot is ever planned: replacing an order the robot may already be driving
        (or may not have received yet) would free reservations it still needs.  With
        ``check_walls`` (a task that failed before) a search that must fail is not run:
        :meth:`walled_off` first.

        With ``max_steps`` the plan takes at most that many steps from its departure, or none is
        made (the detour limit, :data:`chronofleet.shared.fleet.records.DETOUR_FACTOR`).

        With ``visit`` the robot does not park on ``goal``: it passes through it between the
        robots planned through it, and drives on to park on one of the free spots nearest to it
        (:meth:`_visit_then_park`); ``robot.visiting`` names the goal, and the robot's task is
        done when it reports being there (:mod:`chronofleet.shared.fleet.progress`).  For a goal that
        robots drive through until long after this robot could be there: parking on it would
        wait for the last of them.
        """
        if not robot.idle:
            self.state.last_failure = f"robot {robot.id} already has order {robot.task}"
            return None
        if self.state.claiming(robot.id):
            # a late robot is still planned through where it stands: the claim (and the release
            # gate it sets) must stay until that robot is routed off, so it stays put meanwhile
            self.state.last_failure = f"robot {robot.id} stands where another robot is still planned to pass"
            return None
        parked = self.state.table.parked_node_of(robot.id)  # where an idle robot stands
        here = parked if parked is not None else self.state.index(robot.plan[-1] if robot.plan else robot.node)
        depart = step + self.state.lead_steps
        if check_walls and self.walled_off(robot.id, here, goal, depart):
            self.state.counters.searches_skipped += 1
            self.state.last_failure = (f"every way to {self.state.compiled.node_ids[goal]} is walled off by "
                                       f"robots parked on it")
            return None
        table = self.state.table
        saved = table.snapshot(robot.id)
        with table.quietly():  # nothing is let go unless the search finds a way (see below)
            table.release(robot.id)
        if visit:
            found = self._visit_then_park(robot, here, goal, depart, step)
        else:  # within the step limit, if any: the best path that keeps to it, not the best path refused
            found = self._search(robot, here, goal, depart, robot.heading,
                                 horizon=None if max_steps is None else depart + max_steps)
        if max_steps is not None and (found is None or len(found.positions) - 1 > max_steps):
            self.state.counters.detours_refused += 1
            if found is not None:
                self.state.last_failure = (f"its way to {self.state.compiled.node_ids[goal]} takes "
                                           f"{len(found.positions) - 1} steps, more than {max_steps}")
            found = None
        if found is None:
            with table.quietly():
                table.put_back(robot.id, *saved)
            return None
        path = TimedPath(step, [here] * self.state.lead_steps + found.positions)
        try:
            self.state.table.reserve(robot.id, path)
        except ReservationConflict as exc:
            # the search starts at ``depart``; the steps before it, standing on ``here``, are only
            # checked here.  In a consistent table an idle robot's spot is its own: say so loudly
            with table.quietly():
                table.put_back(robot.id, *saved)
            self.state.last_failure = f"the reservation of the plan failed: {exc}"
            self.state.counters.reject("plan-reservation-failed")
            self.state.events.append(("plan-reservation-failed", {"robot": robot.id, "detail": str(exc)}))
            return None
        # it leaves its spot (and any node held for it): let go, for the tasks that wait for that
        table.journal([here] + ([saved[1][0]] if saved[1] else []) + [n for n, _ in saved[2]])
        names = [self.state.table.position_name(p) for p in path.positions]
        self.history.remember(robot, step)
        robot.task, robot.plan, robot.plan_start = order_id, names, step
        robot.order_update += 1
        robot.progress_index, robot.released_index = 0, -1
        robot.visiting = self.state.compiled.node_ids[goal] if visit else None
        robot.goal_reached = False
        robot.released_index = self.gate.release_limit(robot, step)
        robot.heading = self._final_heading(names, robot.heading)
        self.state.counters.plans_sent += 1
        self.state.dirty_robots.add(robot.id)
        return RobotPlan.from_path(robot.id, order_id, robot.order_update, step, names, epoch, step_seconds,
                                   released_index=robot.released_index)

    def _search(self, robot: RobotRecord, start: int, goal: int, depart: int, heading: float | None, *,
                park: bool = True, horizon: int | None = None) -> TimedPath | None:
        """The search for ``robot`` from ``start`` at step ``depart`` to ``goal`` (parking on it, or,
        without ``park``, reaching it at all; by step ``horizon`` if given), counted; None if it
        failed (its reason in ``state.last_failure``)."""
        result = self.search(self.state.space, self.state.table, robot.id, start, goal, start_step=depart,
                             start_heading=heading, expansion_budget=self.state.expansion_budget,
                             dwell=self.dwell_of(robot), park_at_goal=park, horizon=horizon)
        self.state.counters.searches += 1
        if result.path is None:  # the search failed (not result.ok)
            self.state.counters.searches_failed += 1
            self.state.last_failure = result.reason
            return None
        return result.path

    def _visit_then_park(self, robot: RobotRecord, start: int, goal: int, depart: int, step: int) -> TimedPath | None:
        """A path that reaches ``goal`` as early as it can (between the robots planned through it)
        and drives on to park on a free spot near it; None if there is no such path.

        Two searches, one after the other: to the goal without parking, then from there (at the
        step and heading it arrives with) to each of the :data:`VISIT_SPOTS` free spots nearest
        to the goal (:meth:`free_spots`) until one can be reached.  The first search takes the
        earliest arrival, which is not always one the robot can leave in time; the task is
        then put off as before (the caller's affair).
        """
        to_goal = self._search(robot, start, goal, depart, robot.heading, park=False)
        if to_goal is None:
            return None
        arrive = to_goal.first_step + len(to_goal.positions) - 1
        names = [self.state.table.position_name(p) for p in to_goal.positions]
        heading = self._final_heading(names, robot.heading)
        for spot in self.free_spots(goal, step, avoid={goal}, count=VISIT_SPOTS):
            on = self._search(robot, goal, spot, arrive, heading)
            if on is not None:
                self.state.counters.visits_planned += 1
                return TimedPath(to_goal.first_step, to_goal.positions + on.positions[1:])
        self.state.last_failure = f"no free spot near {self.state.compiled.node_ids[goal]} to park on after passing it"
        return None

    def walled_off(self, robot: str, start: int, goal: int, depart: int) -> bool:
        """True if every way from ``start`` to ``goal`` runs through a node parked (or held) by
        another robot since ``depart`` or before: then the timed search must fail.

        A failed search is the most expensive one (it runs to its expansion budget), and in a
        busy fleet most failures are of this kind: the goal, or the robot, is boxed in by parked
        robots, until one of them gets an order.  A breadth-first walk over the map says so in a
        fraction of the search's time.  (A node parked only from a later step is passable before
        it, so it is not a wall.)
        """
        if start == goal:
            return False
        passable = np.ones(self.state.compiled.node_count, dtype=bool)
        for node, (since, holder) in self.state.table.parked.items():
            if holder != robot and since <= depart:
                passable[node] = False
        return not self.walk.reaches(start, goal, passable)

    def walled_off_reference(self, robot: str, start: int, goal: int, depart: int) -> bool:
        """:meth:`walled_off` as a plain breadth-first walk (the readable model it is tested against)."""
        graph, parked = self.state.compiled, self.state.table.parked
        seen, frontier = {start}, deque([start])
        while frontier:
            n = frontier.popleft()
            if n == goal:
                return False
            for e in graph.out_edges[n]:
                v = int(graph.edge_target[e])
                if v in seen:
                    continue
                seen.add(v)
                park = parked.get(v)
                if park is None or park[1] == robot or park[0] > depart:
                    frontier.append(v)
        return True

    def failure_region(self, robot: str, start: int, goal: int, depart: int, *, any_robot: bool) -> FailureRegion:
        """Where a reservation let go could turn a failed search for ``robot`` from ``start`` to
        ``goal`` into a found path (the retry gate of :mod:`chronofleet.shared.fleet.assignment`).

        Parked nodes are walls (a node where a robot *will* park counts: a path can end beyond
        every reserved step, and then all parks hold).  Walk the map from ``start`` around them:
        if the walk reaches the goal, what stopped the search can be anywhere it reached, and any
        robot elsewhere is another question.  If it does not, the goal is walled off, and only
        the walls matter, with ``start`` and ``goal``: for a task that names its robot
        (``any_robot`` false) the walls the walk ran into that lead on to the goal without coming
        back to the robot's side (a wall let go that only widens the robot's side opens the gate
        once; the try then finds the new walls); for a task any robot may take, the walls around
        the goal's side (the nodes from which the goal can be reached, and those walls: ``reach``),
        since a robot from anywhere may be given it, and only a robot there is another question.
        If some of those walls park only later, a path may still slip through before they do,
        which a path let go anywhere could allow (``slips``).  Asked once per failed try, not per
        step: a few compiled breadth-first walks (SciPy), milliseconds on 40,000 nodes.
        """
        graph, parked = self.state.compiled, self.state.table.parked
        V, src, dst = graph.node_count, graph.edge_source, graph.edge_target
        wall = np.zeros(V, dtype=bool)
        later = np.zeros(V, dtype=bool)
        for node, (since, holder) in parked.items():
            if holder != robot:
                wall[node] = True
                later[node] = since > depart
        wall[start] = False
        reached = _walk(V, src, dst, ~wall[src], start)
        if bool((reached == goal).any()):
            return FailureRegion(reached, None, False)
        ends = np.array([start, goal], dtype=np.int64)
        if any_robot:
            # the goal's side: nodes from which it can be reached around the walls; its walls
            reach = np.zeros(V, dtype=bool)
            reach[_walk(V, dst, src, ~wall[src], goal)] = True
            walls = np.unique(src[wall[src] & reach[dst]])
            reach[walls] = True  # a robot parked on one of them can drive in
            return FailureRegion(np.union1d(walls, ends), reach, bool(later[walls].any()))
        walls = reached[wall[reached]]
        # of the walls, only those with a way on to the goal that does not come back matter: a robot
        # parked in the open, with the robot's side all around it, walls off nothing
        side = np.zeros(V, dtype=bool)
        side[reached[~wall[reached]]] = True
        to_goal = np.zeros(V, dtype=bool)
        to_goal[_walk(V, dst, src, ~side[src] & ~side[dst], goal)] = True
        walls = walls[to_goal[walls]]
        return FailureRegion(np.union1d(walls, ends), None, bool(later[walls].any()))

    def _final_heading(self, names: list[str], heading: float | None) -> float | None:
        """The exit angle of the last lane in ``names`` (the heading the robot will park with)."""
        for a, b in zip(reversed(names[:-1]), reversed(names[1:])):
            if a != b:
                return self.state.graph.edge(a.split("->")[0], b.split("->")[-1]).exit_angle
        return heading

    def node_frontier(self, r: RobotRecord) -> int:
        """The first index of ``r``'s plan, from what it has reached or been released for, that is
        on a node.

        A new plan can only start on a node.  A robot released onto a lane drives on to its end
        whatever happens, so its plan is kept up to there (those steps are reserved for it).
        """
        index = max(r.released_index, r.progress_index)
        positions, V = self.state.positions(r), self.state.compiled.node_count
        while positions[index] >= V:
            index += 1  # a plan never ends on a lane
        return index

    def continue_plan(self, r: RobotRecord, index: int, step: int, goal: int | None = None) -> list[str] | None:
        """Keep ``r``'s plan up to ``index``, wait there as needed, plan again to its goal (or to
        ``goal``); reserve it.

        Returns the new plan's positions (from the same first step as the old plan, so the indices
        the robot has reached and been released for stay the same), or None.
        """
        kept = self.state.table.path_of(r.id)
        assert kept is not None
        here, since = self.state.positions(r)[index], r.plan_start + index
        depart = max(since, step + self.state.lead_steps)
        waited = TimedPath(kept.first_step, kept.positions + [here] * (depart - since))
        self.state.table.release(r.id)
        self.state.table.reserve(r.id, waited, park=False)  # raises if it cannot wait there
        if goal is None:
            goal = self.state.index(self.visit_ahead(r, index) or r.plan[-1])
        result = self.search(self.state.space, self.state.table, r.id, here, goal, start_step=depart,
                            expansion_budget=self.state.expansion_budget, dwell=self.dwell_of(r))
        if result.path is None:  # the search failed (not result.ok)
            self.state.last_failure = result.reason
            return None
        self.state.table.release(r.id)
        self.state.table.reserve(r.id, TimedPath(kept.first_step, waited.positions + result.path.positions[1:]))
        tail = [self.state.table.position_name(p) for p in [here] * (depart - since) + result.path.positions[1:]]
        return r.plan[: index + 1] + tail

    @staticmethod
    def visit_ahead(r: RobotRecord, index: int) -> str | None:
        """``r``'s visit (its task's goal, passed through) if it is still ahead of its plan's
        ``index``, else None.  A plan continued from there must go back to that goal, and parks
        on it (to the spot beyond it would skip the goal: the task would be done where it never was)."""
        if r.visiting is None or r.goal_reached:
            return None
        driven = r.plan[r.progress_index: index + 1]
        return None if any(p.split("->")[0] == r.visiting for p in driven) else r.visiting

    def undo(self, saved: dict[str, TableSnapshot]) -> None:
        """Put every touched robot's reservations back exactly as they were (``table.snapshot``)."""
        for rid in saved:
            self.state.table.release(rid)
        for rid, snapshot in saved.items():
            self.state.table.put_back(rid, *snapshot)

    def undo_records(self, records: list[RobotRecord], saved: dict[str, RobotRecord]) -> None:
        """Put every record in ``records`` back as it was (``saved``: copies taken before a try).

        Its cached positions go too: the try may have left the plan it made under the order
        update the record returns to, and the next plan made under that number would read it.
        """
        for record in records:
            for f in fields(record):
                setattr(record, f.name, getattr(saved[record.id], f.name))
            self.state.position_cache.pop(record.id, None)

    def goals_of_queue(self) -> set[int]:
        """The goals of the queued tasks (nodes a robot moved aside should not park on)."""
        return {self.state.index(self.state.tasks[t].goal) for t in self.state.queue}

    def free_spot(self, start: int, step: int, avoid: AbstractSet[int],
                  blocked: AbstractSet[int] = frozenset()) -> int | None:
        """Nearest node (in hops) where a robot could park from now on without bothering anyone;
        not one of ``avoid``, and not reached through ``blocked`` (where a robot stands)."""
        return next(self.free_spots(start, step, avoid, blocked), None)

    def free_spots(self, start: int, step: int, avoid: AbstractSet[int], blocked: AbstractSet[int] = frozenset(),
                   count: int | None = None) -> Iterator[int]:
        """The nodes :meth:`free_spot` would pick, nearest first (at most ``count`` of them)."""
        goals = self.queued_goals if self.queued_goals is not None else self.goals_of_queue()
        seen = {start} | set(blocked)
        frontier = deque([start])
        found = 0
        while frontier and (count is None or found < count):
            n = frontier.popleft()
            if n != start and n not in avoid and n not in goals and self.state.table.parked.get(n) is None \
                    and self.state.table.last_step_held_by_others(n, "") < step + self.state.lead_steps:
                found += 1
                yield n
            for e in self.state.compiled.out_edges[n]:
                v = int(self.state.compiled.edge_target[e])
                if v not in seen:
                    seen.add(v)
                    frontier.append(v)
        return None

    def move_aside(self, robot: RobotRecord, step: int, epoch: float, step_seconds: float,
                   avoid: AbstractSet[int], keep: AbstractSet[str], depth: int = 0) -> list[Message] | None:
        """Send idle ``robot`` to the nearest free spot outside ``avoid`` it can reach (of :data:`ASIDE_SPOTS`).

        ``keep`` are robots that must not be moved on the way (the one being planned): a robot
        gets at most one new order per planning round, so no order ever replaces another one
        that the robot may not have received yet.
        """
        if not robot.available:
            return None
        # not through where the robots it makes way for stand: they do not move for it
        kept = {n for n in (self.state.table.parked_node_of(k) for k in keep) if n is not None}
        spots = list(self.free_spots(self.state.index(robot.node), step, avoid, kept, count=ASIDE_SPOTS))
        if not spots:
            return None
        order = f"{ASIDE_PREFIX}{next(self.state.aside_ids)}"
        plan = None
        for spot in spots:  # the nearest may be out of reach (behind robots planned through)
            plan = self.plan_idle_robot(robot, order, spot, step, epoch, step_seconds)
            if plan is not None:
                break
        out: list[Message] = []
        if plan is None and depth + 1 < MAX_ASIDE_DEPTH:
            # boxed in by other idle robots (a row of parked robots in an aisle): they go first
            nearest = spots[0]
            out = self.clear_route(robot, nearest, step, epoch, step_seconds, avoid=avoid, keep=keep,
                                   depth=depth + 1)
            plan = self.plan_idle_robot(robot, order, nearest, step, epoch, step_seconds) if out else None
        if plan is None:
            return out or None
        self.state.counters.aside_moves += 1
        return out + [plan]

    def clear_route(self, robot: RobotRecord, goal: int, step: int, epoch: float, step_seconds: float,
                    avoid: AbstractSet[int] = frozenset(), keep: AbstractSet[str] = frozenset(),
                    depth: int = 0) -> list[Message]:
        """Move aside the idle robots parked on ``robot``'s free-map route to ``goal``."""
        route = self.free_route(robot, goal)
        keep_clear = set(avoid) | route | {self.state.index(robot.node)}
        keep = set(keep) | {robot.id}
        out: list[Message] = []
        for other in self._idle_on(route):
            if other.id not in keep and other.idle and other.available and self.state.index(other.node) in route:
                moved = self.move_aside(other, step, epoch, step_seconds, avoid=keep_clear, keep=keep, depth=depth)
                if moved:
                    out += moved
        return out

    def _idle_on(self, route: set[int]) -> list[RobotRecord]:
        """The robots parked on ``route``'s nodes (every idle robot is parked where it stands), in
        the fleet's order of robots: the route's few nodes are looked up, not the whole fleet."""
        robots, parked = self.state.robots, self.state.table.parked
        found = {park[1] for park in (parked.get(n) for n in route) if park is not None and park[1] in robots}
        if not found:
            return []
        rank = self.state.robot_rank()
        return sorted((robots[rid] for rid in found), key=lambda r: rank[r.id])

    def free_route(self, robot: RobotRecord, goal: int) -> set[int]:
        """The nodes of ``robot``'s cheapest route to ``goal`` on the empty map (followed down the
        cost-to-go; with a lower bound in place of the exact table, until it would come back to a
        state it has been in)."""
        space = self.state.space
        h = space.cost_to_go(goal)
        at = space.heading_state(self.state.index(robot.node), robot.heading)
        route = {space.state_node[at]}
        visited = {at}
        for _ in range(self.state.compiled.node_count):
            node = space.state_node[at]
            if node == goal or not space.moves[at]:
                break
            move = min(space.moves[at], key=lambda m: m.cost + h[m.next_state])
            if h[move.next_state] == INF or move.next_state in visited:
                break
            at = move.next_state
            visited.add(at)
            route.add(move.target)
        return route
