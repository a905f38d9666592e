"""MDDs for CBS: what *every* optimal path of a robot holds, step by step.

A robot's MDD (multi-valued decision diagram) is the set of all its optimal paths under its
constraints.  The high level needs one question answered from it: does every optimal path hold
this node or lane at this step?  If so, a conflict there is *cardinal* for the robot: forbidding
the resource raises its cost.  Cardinal conflicts are split first (conflict prioritization,
Boyarski et al., IJCAI 2015) and give the CG heuristic (Felner et al., ICAPS 2018); see
:mod:`chronofleet.shared.planners.cbs.high_level`.  Only the intersection is kept
(:class:`OptimalPaths`), not the diagram itself.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from chronofleet.shared.planners.cbs.low_level import DEADLINE_CHECK_EVERY, OutOfTime, Robot, RobotConstraints
from chronofleet.shared.search_space import INF


@dataclass
class OptimalPaths:
    """What *every* optimal path of a robot (under its constraints) holds, step by step.

    Resources are node indices ``n`` and lanes as ``V + lane``.  ``common[t]`` is the set of
    resources held at step ``t`` by all optimal paths; from ``all_parked`` on, every optimal path
    has ended and holds only the goal.
    """

    common: dict[int, set[int]]
    all_parked: int
    goal: int

    def always_holds(self, resource: int, step: int) -> bool:
        if step >= self.all_parked:
            return resource == self.goal
        held = self.common.get(step)
        return held is not None and resource in held


def optimal_paths(robot: Robot, rc: RobotConstraints, cost: int, deadline: float) -> OptimalPaths:
    """The robot's MDD under ``rc``, summarized as :class:`OptimalPaths`; ``cost`` is its optimum.

    Forward, the exact least cost ``g`` of every ``(state, step)`` with ``g + bound <= cost``, in
    order of steps (every move takes at least one, so this is a DAG); every state on an optimal
    path is among them, since the bound is admissible.  Backward, from the goal states where the
    robot may stop with ``g == cost``: a state is on an optimal path if some move from it reaches
    one with ``g`` exactly the move's cost higher.  Each optimal path is, at each step, inside one
    of those moves or parked, so intersecting what they hold gives :attr:`OptimalPaths.common`.
    """
    costs = robot.costs
    space = costs.space
    V, L = space.graph.node_count, max(space.graph.lane_count, 1)
    goal, horizon = robot.goal, rc.last_step + 1 + robot.free_steps
    vertex, lane_c, goal_from = rc.vertex, rc.lane, rc.goal_from
    wait_cost, state_node, arcs = costs.wait, space.state_node, costs.arcs
    bound = robot.bound_fn(rc)

    # forward: layers[t][state] = least g; into[(state, t)] = the moves reaching it, with their g
    layers: dict[int, dict[int, int]] = {0: {robot.start: 0}}
    into: dict[tuple[int, int], list[tuple[int, int, int, int, int]]] = {}
    terminals: list[tuple[int, int]] = []
    done: dict[int, dict[int, int]] = {}
    work = 0

    def reach(ns: int, arrive: int, ng: int, edge: tuple[int, int, int, int, int]) -> None:
        if ng + bound(ns, arrive) > cost:
            return
        nxt = layers.get(arrive)
        if nxt is None:
            nxt = layers[arrive] = {}
        if ng < nxt.get(ns, INF):
            nxt[ns] = ng
        into.setdefault((ns, arrive), []).append(edge)

    while layers:
        t = min(layers)
        layer = done[t] = layers.pop(t)
        t1 = t + 1
        for s, g in layer.items():
            u = state_node[s]
            if u == goal and t >= goal_from and g == cost:
                terminals.append((s, t))
            if t1 <= horizon and t1 * V + u not in vertex:
                reach(s, t1, g + wait_cost, (s, t, g + wait_cost, t1, -1))
            for ns, target, lane, rotation, tau, c, _ in arcs[s]:
                depart = t + rotation
                arrive = depart + tau
                if arrive > horizon or arrive * V + target in vertex:
                    continue
                if rotation or tau > 1:
                    if (any(tr * V + u in vertex for tr in range(t1, depart + 1))
                            or any(tl * L + lane in lane_c for tl in range(depart, arrive))):
                        continue
                elif t * L + lane in lane_c:
                    continue
                reach(ns, arrive, g + c, (s, t, g + c, depart, lane))
        work += len(layer)
        if work > DEADLINE_CHECK_EVERY:
            work = 0
            if time.perf_counter() > deadline:
                raise OutOfTime

    # backward: from the terminals along the moves that are tight (g exactly the move's cost higher)
    held: dict[int, set[int]] = {}

    def hold(step: int, resources: set[int]) -> None:
        here = held.get(step)
        held[step] = set(resources) if here is None else here & resources

    on_path = set(terminals)
    stack = list(terminals)
    while stack:
        ns, arrive = stack.pop()
        g_here = done[arrive][ns]
        for s, t, ng, depart, lane in into.get((ns, arrive), ()):
            if ng != g_here:
                continue
            u = state_node[s]
            if lane < 0:
                hold(t, {u})
            else:
                for tr in range(t, depart):
                    hold(tr, {u})
                hold(depart, {u, V + lane})
                for tl in range(depart + 1, arrive):
                    hold(tl, {V + lane})
            if (s, t) not in on_path:
                on_path.add((s, t))
                stack.append((s, t))
    all_parked = max(t for _, t in terminals)
    for step in range(min(t for _, t in terminals), all_parked):
        hold(step, {goal})  # some optimal path has ended by then and is parked on the goal
    return OptimalPaths({t: r for t, r in held.items() if t < all_parked}, all_parked, goal)

