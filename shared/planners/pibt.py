"""PIBT, Priority Inheritance with Backtracking (Okumura et al., AIJ 2022), as a configuration generator.

Given where every robot is now, PIBT picks where every robot is at the next step, robot by
robot in priority order.  Each robot tries its options best first (:class:`RobotGuide`): a robot
that wants a node another robot stands on *lends it its priority*, and that robot must then find
a place of its own first; if it cannot, the first robot tries its next option (backtracking).  A
robot whose options are all taken stands still.  One call costs a few operations per robot, so
PIBT alone runs fleets of thousands; it is not complete (it can go round in circles), which is
what LaCAM's search on top of it is for (:mod:`chronofleet.shared.planners.lacam`).

Options, what they hold and the safety rules come from :mod:`chronofleet.shared.planners.joint_steps`; the
checks here are those rules applied as robots are placed, so every joint step returned is valid.
LaCAM asks for configurations under *constraints*: some robots' next steps are fixed beforehand.

**The swap rule** (the "swap" technique of Okumura's LaCAM3, AAMAS 2024).  Plain PIBT cannot
solve two robots meeting head-on in a corridor: each pushes the other back.  Before a robot i
tries its options, it checks whether the robot j on its preferred node is in that situation with
it (walking down the corridor from j, i keeps getting closer to its goal while j would rather be
where i is, and there is no side way to step into), and whether the swap can be done (behind i
the corridor reaches a node with two free ways).  If so, i tries its options in reverse order,
backing off towards that junction, and pulls j along behind it; at the junction they pass.

What this project adds, each measured on the MovingAI maps (docs/planning.md, "lacam"):

* **Options are ranked by the steps still to go, ties at random on every call** (as LaCAM3 does),
  not by their price with turn penalties.  Ranked by price, every robot takes the same
  fewest-turn aisles and a robot pushed down a corridor runs on ahead of its pusher rather than
  turn into a side aisle: on the warehouse map with 600 robots LaCAM then searched 34,000
  configurations without a plan, against 361 and 2 s ranked by steps.  The price still decides
  LaCAM*'s costs and every plan's cost; ``order="cost"`` ranks by it.
* **Rings can be ruled out** (``JointSteps(rings=False)``): a robot then does not move onto the
  node a robot leaves if that closes a ring of robots each following the next, so that the plan
  can be stretched in time into one where nobody follows anybody (``gap=1``).
"""

from __future__ import annotations

import sys
from typing import Sequence

import numpy as np

from chronofleet.shared.planners.joint_steps import NONE, JointSteps, Step
from chronofleet.shared.search_space import INF

NOBODY = -1
TIE = 1e-6
"""Options whose keys differ by less than this are equally good."""


class TieBreaker:
    """The random stream that breaks ties between equally good options: a 32-bit xorshift.

    PIBT needs its ties broken at random (a fixed order can make robots repeat the same dance for
    ever), and the compiled PIBT (:mod:`chronofleet.shared.planners.compiled_pibt`) must break them
    exactly as this readable one does to return the same joint steps; so both draw from this
    small generator, whose arithmetic is the same on Python's integers and numba's, rather than
    from Python's Mersenne Twister.
    """

    __slots__ = ("state",)

    def __init__(self, seed: int = 0):
        self.state = (seed * 2654435761 + 0x9E3779B9) & 0xFFFFFFFF or 1

    def below(self, n: int) -> int:
        """A number in 0 .. n-1."""
        x = self.state
        x ^= (x << 13) & 0xFFFFFFFF
        x ^= x >> 17
        x ^= (x << 5) & 0xFFFFFFFF
        self.state = x
        return x % n

    def shuffle(self, items: list, first: int = 0, last: int | None = None) -> None:
        """Fisher-Yates on ``items[first:last]`` in place."""
        last = len(items) if last is None else last
        for a in range(last - first - 1, 0, -1):
            b = self.below(a + 1)
            items[first + a], items[first + b] = items[first + b], items[first + a]


ORDERS = ("steps", "cost")
"""How a robot ranks its options: by the steps still to go from where each one leads (PIBT's
rule; ties at random) or by the move's price plus the heading-aware cost-to-go."""


class RobotGuide:
    """One robot's goal and distances to it, and its options from each situation in the order to try them.

    Two distances are kept: ``steps_to_go`` (node -> least steps to the goal, lanes counting
    their tau) ranks options and drives the swap rule; the heading-aware ``cost_to_go`` of the
    search space (state -> least composite cost) is worked out only when asked for, by LaCAM*'s
    refinement or by the ``"cost"`` order: it is a Dijkstra over all (node, heading) states,
    seven times the work of the steps, and measured, ranking options by it makes PIBT send every
    robot down the same fewest-turn aisles (docs/planning.md, "lacam").
    """

    def __init__(self, model: JointSteps, goal: int, steps_to_go: np.ndarray, ties: TieBreaker,
                 order: str = "steps", route: list[int] | None = None):
        if order not in ORDERS:
            raise ValueError(f"order must be one of {', '.join(ORDERS)}, got {order!r}")
        self.model = model
        self.goal = goal
        self.steps_to_go = steps_to_go
        self.node_distance = steps_to_go
        """What the swap rule compares: how far each node is from the goal."""
        self.ties = ties
        """Breaks ties between equally good options (shared by all robots of one search)."""
        self.order = order
        self._h: np.ndarray | None = None
        self._ordered: dict[int, tuple] = {}
        self._costs: dict[int, float] = {}
        self._steps_left: dict[int, float] = {}
        self.suggested: dict[int, int] = {}
        """node -> the node this robot's suggested route goes to next from there (LaCAM3's
        "scatter" data): that move is tried first, before the ranked options."""
        if route:
            self.suggest(route)

    def suggest(self, route: list[int]) -> None:
        """Try the moves of ``route`` (node indices) first, from each of its nodes but the goal.

        The route's loops are cut first (a node it comes back to continues as it last left it):
        followed from any of its nodes, a suggestion then ends, at the route's last node, instead
        of sending the robot round a loop for ever, which the search could only undo with a
        constraint per robot per configuration (measured: 23 s instead of 2 ms on an 8 x 6 grid).
        """
        self.suggested = {}
        nodes: list[int] = []
        seen: dict[int, int] = {}  # node -> its place in ``nodes``
        for v in route:
            if v in seen:  # back where it was: forget the loop in between
                for dropped in nodes[seen[v] + 1:]:
                    del seen[dropped]
                del nodes[seen[v] + 1:]
            else:
                seen[v] = len(nodes)
                nodes.append(v)
        for here, there in zip(nodes, nodes[1:]):
            if here != self.goal:  # on its goal a robot parks, whatever the route did before
                self.suggested[here] = there

    @property
    def h(self) -> np.ndarray:
        """The heading-aware cost-to-go of every state (computed on first use)."""
        if self._h is None:
            self._h = self.model.space.cost_to_go(self.goal)
        return self._h

    def steps_left(self, code: int) -> float:
        """Least steps from situation ``code`` to the goal."""
        found = self._steps_left.get(code)
        if found is None:
            model = self.model
            if model.is_inside(code):
                e, p = model.inside_place(code)
                graph = model.space.graph
                found = float(graph.edge_tau[e] - p + self.steps_to_go[graph.edge_target[e]])
            else:
                found = float(self.steps_to_go[model.space.state_node[code % model.state_count]])
            self._steps_left[code] = found
        return found

    def cost_to_go(self, code: int) -> float:
        """Least composite cost from situation ``code`` to the goal (steps already stood count
        towards a rotation the best move may need)."""
        found = self._costs.get(code)
        if found is None:
            model = self.model
            h = float(self.h[model.state(code)])
            if h != INF and model.tracks_standing and not model.is_inside(code):
                h = max(0.0, h - model.wait_cost * model.decode(code)[1])
            found = self._costs[code] = h
        return found

    def options(self, code: int) -> list[Step] | tuple[Step, ...]:
        """The options of situation ``code`` best first; options that are equally good come in a
        new random order each time (PIBT breaks ties at random: a fixed order can make robots
        repeat the same dance for ever)."""
        entry = self._ordered.get(code) or self.entry(code)
        ties = entry[1]
        if self.suggested:
            there = self.suggested.get(self.model.position(code), -1)
            if there != -1:
                options = self._shuffled(entry) if ties else list(entry[0])
                for k, step in enumerate(options):
                    if step.moves and step.node == there:
                        if k:
                            options.insert(0, options.pop(k))
                        break
                return options
        if not ties:
            return entry[0]
        return self._shuffled(entry)

    def _shuffled(self, entry: tuple[tuple[Step, ...], tuple[tuple[int, int], ...]]) -> list[Step]:
        """The options of ``entry`` with each run of equally good ones in a new random order."""
        options = list(entry[0])
        shuffle = self.ties.shuffle
        for first, last in entry[1]:
            shuffle(options, first, last)
        return options

    def entry(self, code: int) -> tuple[tuple[Step, ...], tuple[tuple[int, int], ...]]:
        """``(options best first, runs of equally good options)`` of situation ``code``."""
        found = self._ordered.get(code)
        if found is not None:
            return found
        keyed = []
        for step in self.model.steps(code):
            if not step.moves and step.node == self.goal:
                key = 0.0  # parking on the goal is as good as it gets
            elif self.order == "steps":
                key = self.steps_left(step.situation)
            else:
                key = step.cost + self.cost_to_go(step.situation)
            keyed.append((key, step))
        keyed.sort(key=lambda k: k[0])
        ties = []
        first = 0
        for k in range(1, len(keyed) + 1):
            if k == len(keyed) or keyed[k][0] > keyed[first][0] + TIE:
                if k - first > 1:
                    ties.append((first, k))
                first = k
        found = self._ordered[code] = (tuple(k[1] for k in keyed), tuple(ties))
        return found


class PIBT:
    """The configuration generator: one :meth:`next_steps` call per step (see the module docstring)."""

    def __init__(self, model: JointSteps, guides: list[RobotGuide], swap: bool = True):
        self.model = model
        self.guides = guides
        self.swap = swap
        self.occupant_now = [NOBODY] * model.node_count
        self.occupant_next = [NOBODY] * model.node_count
        self.lane_now = [NOBODY] * model.lane_count
        self.lane_next = [NOBODY] * model.lane_count
        graph = model.space.graph
        self.neighbours: list[list[int]] = [sorted({int(graph.edge_target[e]) for e in graph.out_edges[v]})
                                            for v in range(model.node_count)]
        self._held: dict[int, tuple[int, int]] = {}
        self.codes: list[int] = []
        self.next: list[Step | None] = []
        self.broken = False
        needed = 4 * len(guides) + 1000
        if sys.getrecursionlimit() < needed:  # priority inheritance recurses along chains of robots
            sys.setrecursionlimit(needed)

    def held(self, code: int) -> tuple[int, int]:
        """``(node, lane)`` a robot in ``code`` holds now (see JointSteps.occupied_node/held_lane)."""
        found = self._held.get(code)
        if found is None:
            found = self._held[code] = (self.model.occupied_node(code), self.model.held_lane(code))
        return found

    # -- one joint step --------------------------------------------------------------------
    def next_steps(self, codes: list[int], order: list[int],
                   fixed: Sequence[tuple[int, Step]] = ()) -> list[Step] | None:
        """Every robot's next step from situations ``codes``, or None if none fits ``fixed``.

        ``order`` is the priority order (highest first); ``fixed`` are (robot, step) pairs
        decided beforehand.
        """
        self.codes = codes
        nxt: list[Step | None] = [None] * len(codes)
        self.next = nxt
        self.broken = False
        occupant_now, occupant_next = self.occupant_now, self.occupant_next
        lane_now, lane_next = self.lane_now, self.lane_next
        held = [self.held(c) for c in codes]
        for i, (node, lane) in enumerate(held):
            if node != NONE:
                occupant_now[node] = i
            if lane != NONE:
                lane_now[lane] = i
        ok = True
        for i, step in fixed:
            if not self._fits(i, step):
                ok = False
                break
            self._take(i, step)
        if ok:
            for i in order:
                if nxt[i] is None and not self._place(i):
                    ok = False
                    break
            ok = ok and not self.broken
        for i, (node, lane) in enumerate(held):
            if node != NONE:
                occupant_now[node] = NOBODY
            if lane != NONE:
                lane_now[lane] = NOBODY
        for placed in nxt:
            if placed is not None:
                if placed.node != NONE:
                    occupant_next[placed.node] = NOBODY
                if placed.lane != NONE:
                    lane_next[placed.lane] = NOBODY
        return nxt if ok else None  # type: ignore[return-value]

    def _fits(self, i: int, step: Step) -> bool:
        """The rules of JointSteps.valid for one more robot, against those already placed."""
        v = step.node
        if self.occupant_next[v] != NOBODY:
            return False
        if not self.model.rings and self._closes_ring(i, v):
            return False
        lane = step.lane
        if lane != NONE:
            if self.lane_next[lane] != NOBODY:
                return False
            if step.departing and self.lane_now[lane] not in (NOBODY, i):
                return False
        return True

    def _take(self, i: int, step: Step) -> None:
        self.next[i] = step
        if step.node != NONE:
            self.occupant_next[step.node] = i
        if step.lane != NONE:
            self.lane_next[step.lane] = i

    def _place(self, i: int) -> bool:
        """Give robot i a next step (PIBT's recursive function); False if it had to stand still."""
        occupant_now, occupant_next = self.occupant_now, self.occupant_next
        lane_now, lane_next = self.lane_now, self.lane_next
        nxt = self.next
        options = self.guides[i].options(self.codes[i])
        rings = self.model.rings
        partner = NOBODY
        if self.swap and len(options) > 1:
            partner = self._swap_partner(i, options[0])
            if partner != NOBODY:
                options = options[::-1]
        for k, step in enumerate(options):
            v = step.node
            j = NOBODY
            if v != NONE:
                if occupant_next[v] != NOBODY:
                    continue
                j = occupant_now[v]
                if not rings and j != NOBODY and j != i and nxt[j] is not None and self._closes_ring(i, v):
                    continue
            lane = step.lane
            if lane != NONE:
                if lane_next[lane] != NOBODY:
                    continue
                if step.departing and lane_now[lane] != NOBODY and lane_now[lane] != i:
                    continue
                lane_next[lane] = i
            nxt[i] = step
            if v != NONE:
                occupant_next[v] = i
            if j != NOBODY and j != i and nxt[j] is None and not self._place(j):
                # j could not get out of the way and keeps its node; try the next option
                if lane != NONE:
                    lane_next[lane] = NOBODY
                nxt[i] = None
                if self.broken:
                    return False
                continue
            if partner != NOBODY and k == 0:
                self._pull(partner, i)
            return True
        # nothing fits: stand still, or, inside a lane where that is impossible, give up
        options = self.model.steps(self.codes[i])
        stand = options[0]
        if stand.moves:
            self.broken = True
            return False
        nxt[i] = stand
        occupant_next[stand.node] = i
        return False

    def _closes_ring(self, i: int, v: int) -> bool:
        """Would robot i moving onto node v close a ring of robots each following the next?

        Walk the chain of those already placed: the robot on v leaves for some node, the robot
        there leaves for another, ...; a ring closes if the chain comes back to i.
        """
        occupant_now, nxt = self.occupant_now, self.next
        j = occupant_now[v]
        if j == i:
            return False  # standing still
        for _ in range(len(nxt)):
            if j == NOBODY:
                return False
            if j == i:
                return True
            step = nxt[j]
            if step is None or step.node == v:
                return False  # not placed yet, or keeping its node: the chain ends here
            v = step.node
            j = occupant_now[v]
        return False

    # -- the swap rule ---------------------------------------------------------------------
    def _swap_partner(self, i: int, best: Step) -> int:
        """The robot i should pull behind it to swap with (see the module docstring), or NOBODY."""
        if best.node == NONE or best.edge == NONE or self.model.space.graph.edge_tau[best.edge] != 1:
            return NOBODY
        here = self.held(self.codes[i])[0]
        if here == NONE or self.model.is_inside(self.codes[i]):
            return NOBODY
        j = self.occupant_now[best.node]
        if (j != NOBODY and j != i and self.next[j] is None and not self.model.is_inside(self.codes[j])
                and self._swap_needed(i, j, here, best.node) and self._swap_possible(best.node, here)):
            return j
        # the same from one step ahead: a robot behind i that i would otherwise block
        for u in self.neighbours[here]:
            k = self.occupant_now[u]
            if (k != NOBODY and u != best.node and not self.model.is_inside(self.codes[k])
                    and self._swap_needed(k, i, here, best.node) and self._swap_possible(best.node, here)):
                return k
        return NOBODY

    def _ways_on(self, node: int, came_from: int) -> list[int]:
        """Neighbours of ``node`` other than ``came_from``, leaving out dead ends a robot has parked in."""
        ways = []
        for u in self.neighbours[node]:
            if u == came_from:
                continue
            r = self.occupant_now[u]
            if len(self.neighbours[u]) == 1 and r != NOBODY and self.guides[r].goal == u:
                continue
            ways.append(u)
        return ways

    def _swap_needed(self, pusher: int, puller: int, pusher_at: int, puller_at: int) -> bool:
        """Walking on from ``puller_at`` away from ``pusher_at``, is there no room to let the pusher by?"""
        d = self.guides[pusher].node_distance
        behind, ahead = pusher_at, puller_at
        while d[ahead] < d[behind]:
            ways = self._ways_on(ahead, behind)
            if len(ways) >= 2:
                return False  # a junction: the puller can step aside there
            if not ways:
                break
            behind, ahead = ahead, ways[0]
        dp = self.guides[puller].node_distance
        return bool(dp[behind] < dp[ahead] and (d[behind] == 0 or d[ahead] < d[behind]))

    def _swap_possible(self, pusher_at: int, puller_at: int) -> bool:
        """Pulling back from ``puller_at``, away from ``pusher_at``: is there a junction to swap at?"""
        behind, ahead = pusher_at, puller_at
        while ahead != pusher_at:
            ways = self._ways_on(ahead, behind)
            if len(ways) >= 2:
                return True
            if not ways:
                return False
            behind, ahead = ahead, ways[0]
        return False

    def _pull(self, partner: int, i: int) -> None:
        """Move ``partner`` onto the node i has just left, if it is still free."""
        if self.next[partner] is not None:
            return
        here = self.held(self.codes[i])[0]
        if self.occupant_next[here] != NOBODY:
            return
        step = self.model.step_to(self.codes[partner], here)
        if step is not None and step.edge != NONE and self.model.space.graph.edge_tau[step.edge] == 1 \
                and self._fits(partner, step):
            self._take(partner, step)
