"""Robots moving together one step at a time: what each robot may do next, and which joint steps are safe.

Sequential planners place whole timed paths in a reservation table.  Configuration-based planners
(PIBT, LaCAM) instead build the plan step by step: from the *configuration* at step t (where
every robot is) they choose where every robot is at step t + 1.  This module is the model those
planners share, written against the same :class:`~chronofleet.shared.search_space.SearchSpace` and the same
reservation rules (shared/reservations.py), so that a plan made of such steps is exactly what the
table and the audit accept.

A robot's *situation* at a step, coded as one integer (:meth:`JointSteps.situation`), is

* on a node: its search-space state (node and heading), and how many steps it has stood there
  since it arrived (only when turning takes time, ``rotation_steps > 0``: a move that needs r
  steps of rotation may start once it has stood r steps);
* inside a lane of an edge that takes tau > 1 steps, ``p`` steps after leaving (1 <= p < tau):
  it cannot stop there, its only next step is further along the lane.

A *step* (:class:`Step`) is one robot's option from a situation: stand still, set off along an
out-edge, or go on along the lane.  It records what the robot holds during and after the step:

* ``node``: the node it holds at the next step.  A robot inside a lane holds (*claims*) the
  node at the lane's end, from the step after it sets off until it arrives;
* ``lane``: the lane it holds during the step (-1 when standing): one robot per lane per step
  rules out swaps, on unit and long edges alike;
* ``departing``: it sets off onto ``lane`` now, so nobody else may be inside that lane now.

These are the reservation rules with ``gap=0``: a robot may follow another onto the node it
leaves.  With ``rings=False`` robots may still follow each other in a chain, but not in a closed
ring where each one moves onto the node the next one leaves; such plans can be stretched in time
into ``gap=1`` plans where nobody follows anybody (:mod:`chronofleet.shared.planners.retiming`).

**Claims are this model's one restriction of the reservation rules.**  The table only asks that
nobody else holds the end node at the arrival step.
Claiming it for the whole traversal is stricter, and it is what makes configuration search work
with lanes a robot cannot stop on: without it a robot could set off towards a node that turns out
to be blocked when it gets there, a configuration with no valid successor at all, and LaCAM would
have to try every combination of the other robots' moves to find that out.  With claims, "every
robot on a node stands still, every robot in a lane goes on" is always a valid joint step.  On
maps without long edges (grids) nothing is restricted.

:meth:`JointSteps.valid` states when a joint step is safe; the planners' fast paths are checked
against it in the tests.  Costs are the composite objective of :mod:`chronofleet.shared.costs`: a move costs
``wd * d + wp * P(turn)`` when the robot sets off, every step standing on a node costs
``w_wait`` (rotation steps included, as in the single-robot searches), and standing on the goal
is free for the configuration search (the plan's cost is recomputed from the finished paths).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from chronofleet.shared.bucket_dijkstra import QuantizedGraph
from chronofleet.shared.search_space import SearchSpace

NONE = -1


@dataclass(frozen=True, slots=True)
class Step:
    """One robot's option for the next step (see the module docstring for the fields)."""

    situation: int
    """The robot's situation at the next step."""
    position: int
    """Where it is at the next step: a node index, or ``V + i`` for the i-th place inside a lane."""
    state: int
    """Its search-space state at the next step (inside a lane: the state it will arrive in)."""
    node: int
    lane: int
    departing: bool
    cost: float
    """What the step adds to the robot's cost (a stand on its goal is priced by the planner)."""
    edge: int = NONE
    """The edge it is on during this step (-1 when standing)."""

    @property
    def moves(self) -> bool:
        return self.lane != NONE


class JointSteps:
    """The step model of one search space (see the module docstring)."""

    def __init__(self, space: SearchSpace, rings: bool = True):
        self.space = space
        self.rings = rings
        """Whether robots may move in a closed ring, each onto the node the next one leaves."""
        graph = space.graph
        self.node_count = V = graph.node_count
        self.state_count = space.state_count
        self.wait_cost = space.cost_model.wait_cost
        # places inside long lanes: edge e with tau > 1 has tau - 1 of them
        self.inside_edge: list[int] = []
        self.inside_progress: list[int] = []
        self.first_inside: dict[int, int] = {}
        for e in range(graph.edge_count):
            tau = int(graph.edge_tau[e])
            if tau > 1:
                self.first_inside[e] = len(self.inside_edge)
                for p in range(1, tau):
                    self.inside_edge.append(e)
                    self.inside_progress.append(p)
        self.has_long_lanes = bool(self.inside_edge)
        self.max_rotation = space.max_rotation
        self.tracks_standing = self.max_rotation > 0
        self.lane_count = max(graph.lane_count, 1)
        self.free_states = np.array([space.state(v) for v in range(V)], dtype=np.int64)
        """The state of every node with no heading (a robot before its first move)."""
        self.position_count = V + len(self.inside_edge)
        # situation codes: node situations first, then places inside lanes
        self._standing_span = self.max_rotation + 1
        self._node_codes = self.state_count * self._standing_span
        self._steps: dict[int, tuple[Step, ...]] = {}
        self._reverse_steps: csr_matrix | None = None
        self._bucket_steps: QuantizedGraph | None = None

    # -- situations -----------------------------------------------------------------------
    @property
    def exact_keys(self) -> bool:
        """True if a configuration search must tell situations apart by more than the position.

        With instant turns, what a robot may do next depends only on where it is, so
        configurations that differ only in headings are the same node of the search (headings
        still price the moves).  With rotation time the whole situation counts.
        """
        return self.tracks_standing

    def situation(self, state: int, standing: int = 0) -> int:
        """The code of a robot on a node in ``state`` that has stood there ``standing`` steps."""
        standing = min(standing, self.max_rotation) if self.tracks_standing else 0
        return state + self.state_count * standing

    def inside(self, edge: int, progress: int) -> int:
        """The code of a robot ``progress`` steps into ``edge`` (1 <= progress < tau)."""
        return self._node_codes + self.first_inside[edge] + progress - 1

    def is_inside(self, code: int) -> bool:
        return code >= self._node_codes

    def inside_place(self, code: int) -> tuple[int, int]:
        """``(edge, progress)`` of a robot inside a lane."""
        i = code - self._node_codes
        return self.inside_edge[i], self.inside_progress[i]

    def steps_to_go(self, goal: int) -> np.ndarray:
        """Least steps from every node to ``goal`` (a lane counts its tau; inf if unreachable)."""
        if self._reverse_steps is None:
            graph = self.space.graph
            V = graph.node_count
            self._reverse_steps = csr_matrix((graph.edge_tau.astype(np.float64), (graph.edge_target, graph.edge_source)),
                                             shape=(V, V))
            self._bucket_steps = QuantizedGraph.of(self._reverse_steps.indptr, self._reverse_steps.indices,
                                                   self._reverse_steps.data)
        found = None if self._bucket_steps is None else self._bucket_steps.distances([goal])
        if found is not None:  # whole steps: Dial's buckets, no heap
            return found
        return dijkstra(self._reverse_steps, directed=True, indices=goal)

    def decode(self, code: int) -> tuple[int, int]:
        """``(state, standing)`` of a node situation."""
        return code % self.state_count, code // self.state_count

    def position(self, code: int) -> int:
        """Node index, or ``V + i`` for the i-th place inside a lane."""
        if code >= self._node_codes:
            return self.node_count + code - self._node_codes
        return self.space.state_node[code % self.state_count]

    def state(self, code: int) -> int:
        """Search-space state; inside a lane, the state the robot will arrive in."""
        if code >= self._node_codes:
            e = self.inside_edge[code - self._node_codes]
            graph = self.space.graph
            return self.space.state(int(graph.edge_target[e]), int(graph.edge_exit[e]))
        return code % self.state_count

    def occupied_node(self, code: int) -> int:
        """The node the robot holds at this step: where it stands, or the end of its lane (a claim)."""
        if code < self._node_codes:
            return self.space.state_node[code % self.state_count]
        return int(self.space.graph.edge_target[self.inside_edge[code - self._node_codes]])

    def held_lane(self, code: int) -> int:
        """The lane the robot is inside (nobody else may set off onto it), or -1."""
        if code >= self._node_codes:
            return int(self.space.graph.edge_lane[self.inside_edge[code - self._node_codes]])
        return NONE

    def path_position(self, position: int) -> int:
        """A position as :class:`~chronofleet.shared.reservations.TimedPath` stores it: node, or ``V + edge``."""
        if position < self.node_count:
            return position
        return self.node_count + self.inside_edge[position - self.node_count]

    # -- steps ----------------------------------------------------------------------------
    def steps(self, code: int) -> tuple[Step, ...]:
        """Every option of a robot in situation ``code``; standing still first if it may stand."""
        found = self._steps.get(code)
        if found is None:
            found = self._steps[code] = tuple(self._build_steps(code))
        return found

    def _build_steps(self, code: int):
        space, graph = self.space, self.space.graph
        if code >= self._node_codes:  # inside a lane: on along it, nothing else
            i = code - self._node_codes
            e, p = self.inside_edge[i], self.inside_progress[i]
            tau = int(graph.edge_tau[e])
            lane = int(graph.edge_lane[e])
            if p + 1 < tau:
                nxt = self.inside(e, p + 1)
                yield Step(nxt, self.position(nxt), self.state(code), self.occupied_node(nxt), lane, False, 0.0, e)
            else:
                arrive = self.state(code)
                yield Step(self.situation(arrive), int(graph.edge_target[e]), arrive, int(graph.edge_target[e]), lane,
                           False, 0.0, e)
            return
        state, standing = self.decode(code)
        node = space.state_node[state]
        stand = self.situation(state, standing + 1)
        yield Step(stand, node, state, node, NONE, False, self.wait_cost)
        for m in space.moves[state]:
            if m.rotation > standing:
                continue  # it has not turned far enough yet: standing longer gets it there
            cost = m.cost - self.wait_cost * m.rotation  # the rotation steps were paid as stands
            if m.tau == 1:
                nxt = self.situation(m.next_state, 0)
                yield Step(nxt, m.target, m.next_state, m.target, m.lane, True, cost, m.edge)
            else:
                nxt = self.inside(m.edge, 1)
                yield Step(nxt, self.position(nxt), m.next_state, self.occupied_node(nxt), m.lane, True, cost, m.edge)

    def step_to(self, code: int, position: int) -> Step | None:
        """The option of a robot in ``code`` that puts it on ``position`` at the next step."""
        for step in self.steps(code):
            if step.position == position:
                return step
        return None

    # -- joint steps ----------------------------------------------------------------------
    def valid(self, before: list[int], steps: list[Step]) -> str:
        """Why the joint step from situations ``before`` by ``steps`` is unsafe ("" if it is safe).

        The readable statement of the rules (the planners check the same incrementally):
        distinct nodes held at the next step, one robot per lane during the step, nobody setting
        off onto a lane another is inside of, and, with ``rings=False``, no closed ring of robots
        each moving onto the node the next one leaves.
        """
        holder_now: dict[int, int] = {}
        lane_now: dict[int, int] = {}
        for i, code in enumerate(before):
            holder_now[self.occupied_node(code)] = i
            lane = self.held_lane(code)
            if lane != NONE:
                lane_now[lane] = i
        holder_next: dict[int, int] = {}
        lane_next: dict[int, int] = {}
        for i, step in enumerate(steps):
            if step not in self.steps(before[i]):
                return f"robot {i}: not an option from its situation"
            if step.node in holder_next:
                return f"robots {holder_next[step.node]} and {i} on node {step.node}"
            holder_next[step.node] = i
            if step.lane != NONE:
                if step.lane in lane_next:
                    return f"robots {lane_next[step.lane]} and {i} on lane {step.lane}"
                lane_next[step.lane] = i
                if step.departing and lane_now.get(step.lane, i) != i:
                    return f"robot {i} sets off onto lane {step.lane} held by robot {lane_now[step.lane]}"
        if not self.rings:
            # who follows whom: i moves onto the node j holds now and leaves
            follows = {}
            for i, step in enumerate(steps):
                j = holder_now.get(step.node, i)
                if j != i and steps[j].node != step.node:
                    follows[i] = j
            for i in follows:
                seen, j = {i}, follows[i]
                while j in follows:
                    j = follows[j]
                    if j in seen:
                        return f"robots {sorted(seen)} move in a closed ring"
                    seen.add(j)
        return ""
