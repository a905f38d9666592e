"""Stretching a plan in time so that nobody follows anybody (``gap=1``).

With ``gap=0`` a robot may drive onto a node at the very step another robot leaves it; the
coordinator's release protocol needs plans where it never does (``gap=1``, docs/planning.md,
"Executing plans with delays").  Planning with ``gap=1`` directly is hard for configuration
search: a queue of robots in a corridor can only move one robot a step, and two robots that
meet head-on cannot back off together.  So ``lacam`` plans with ``gap=0`` rules, without closed
rings of robots following each other (``JointSteps(rings=False)``), and this module then delays
moves until nobody follows:

* every robot keeps its route and the steps it stood before each move (rotation included);
* every node is visited by the same robots in the same order as in the plan, and a robot
  arrives at a node at least two steps after the one before it left (it is gone for a whole
  step in between); likewise every lane is driven in the same order, a step apart;
* each move is set off as early as these rules allow, in an order that respects them.

The rules link each move to moves that come no later in the plan, except within one step, where
a robot follows another that leaves at the same step; without rings those links cannot go round
in a circle, so an order exists and the stretched plan always exists.  It keeps the plan's order
on every node and lane, so it is exactly as collision-free, and nobody follows anybody.  A plan
with a ring is refused (:class:`RetimingError`).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

from chronofleet.shared.compiled import CompiledGraph
from chronofleet.shared.reservations import TimedPath


class RetimingError(ValueError):
    """The plan has robots moving in a ring: it cannot be stretched into a no-following plan."""


@dataclass
class Move:
    """One robot's move in the plan: it sets off from ``source`` along ``edge`` at step ``depart``."""

    robot: int
    index: int
    source: int
    target: int
    edge: int
    lane: int
    tau: int
    depart: int
    stood: int
    """Steps it stood on ``source`` before setting off (since arriving there, or since step 0)."""


def moves_of(graph: CompiledGraph, robot: int, path: TimedPath) -> list[Move]:
    """The moves of a path starting at step 0 (positions: node, or ``V + edge`` inside a lane)."""
    V = graph.node_count
    pos = path.positions
    moves: list[Move] = []
    t = 0
    arrived = 0
    while t < len(pos) - 1:
        here, there = pos[t], pos[t + 1]
        if there == here:
            t += 1
            continue
        e = there - V if there >= V else graph.edge_index[(here, there)]
        tau = int(graph.edge_tau[e])
        moves.append(Move(robot, len(moves), here, int(graph.edge_target[e]), e, int(graph.edge_lane[e]), tau, t,
                          t - arrived))
        t += tau
        arrived = t
    return moves


def retime(graph: CompiledGraph, paths: list[TimedPath]) -> list[TimedPath]:
    """The ``gap=1`` version of a collision-free ``gap=0`` plan (see the module docstring).

    ``paths`` all start at step 0 and end on their robots' goals, where the robots park.
    """
    moves = [moves_of(graph, r, p) for r, p in enumerate(paths)]
    after: dict[tuple[int, int], list[tuple[tuple[int, int], int]]] = {}
    """move -> the moves it must come before, with the least gap between their set-offs."""
    waiting_for: dict[tuple[int, int], int] = {}

    def link(first: Move, then: Move, least: int) -> None:
        after.setdefault((first.robot, first.index), []).append(((then.robot, then.index), least))
        waiting_for[(then.robot, then.index)] = waiting_for.get((then.robot, then.index), 0) + 1

    # a robot's own moves, in order, with the standing in between
    for robot_moves in moves:
        for a, b in zip(robot_moves, robot_moves[1:]):
            link(a, b, a.tau + b.stood)
    # every node: its visitors in the plan's order; the next one arrives two steps after the
    # one before it has left (arrival = set-off + tau)
    visits: dict[int, list[tuple[int, Move | None, Move | None]]] = {}
    for r, robot_moves in enumerate(moves):
        start = paths[r].positions[0]
        visits.setdefault(start, []).append((0, None, robot_moves[0] if robot_moves else None))
        for k, m in enumerate(robot_moves):
            leave = robot_moves[k + 1] if k + 1 < len(robot_moves) else None
            visits.setdefault(m.target, []).append((m.depart + m.tau, m, leave))
    for node_visits in visits.values():
        node_visits.sort(key=lambda v: v[0])
        for (_, _, left), (_, came, _) in zip(node_visits, node_visits[1:]):
            if left is None:
                raise RetimingError("a robot arrives on a node where another has parked")
            if came is not None and came.robot != left.robot:
                link(left, came, 2 - came.tau)
    # every lane: driven in the plan's order, one step apart
    drives: dict[int, list[Move]] = {}
    for robot_moves in moves:
        for m in robot_moves:
            drives.setdefault(m.lane, []).append(m)
    for lane_moves in drives.values():
        lane_moves.sort(key=lambda m: m.depart)
        for a, b in zip(lane_moves, lane_moves[1:]):
            if a.robot != b.robot:
                link(a, b, a.tau + 1)
    # the earliest set-off of every move, in an order that respects the links (Kahn)
    depart: dict[tuple[int, int], int] = {}
    ready = deque((m.robot, m.index) for robot_moves in moves for m in robot_moves
                  if waiting_for.get((m.robot, m.index), 0) == 0)
    for key in ready:
        depart[key] = moves[key[0]][key[1]].stood  # a first move with nothing to wait for
    done = 0
    while ready:
        key = ready.popleft()
        done += 1
        for later, least in after.get(key, ()):
            depart[later] = max(depart.get(later, moves[later[0]][later[1]].stood), depart[key] + least)
            waiting_for[later] -= 1
            if waiting_for[later] == 0:
                ready.append(later)
    if done < sum(len(m) for m in moves):
        raise RetimingError("robots move in a ring (each onto the node the next one leaves): "
                            "this plan cannot be stretched into one where nobody follows")
    V = graph.node_count
    out = []
    for r, robot_moves in enumerate(moves):
        positions = [paths[r].positions[0]]
        for m in robot_moves:
            t = depart[(m.robot, m.index)]
            positions.extend([m.source] * (t - (len(positions) - 1)))
            positions.extend([V + m.edge] * (m.tau - 1))
            positions.append(m.target)
        out.append(TimedPath(0, positions))
    return out
