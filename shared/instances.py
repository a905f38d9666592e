"""Random start/goal instances, as in the paper's protocol (Table 2).

Starts are distinct, goals are distinct, and each robot's goal is at least ``min_distance`` edges
(graph distance, counted in hops) from its start, so that paths are not trivial.  The same seed
gives the same instance.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from chronofleet.shared.graph import Graph
from chronofleet.shared.planners.problem import Agent


def hop_distances(graph: Graph, source: str) -> dict[str, int]:
    """Breadth-first hop counts from ``source`` along directed edges."""
    dist = {source: 0}
    queue = deque([source])
    while queue:
        u = queue.popleft()
        for v in graph[u]:
            if v not in dist:
                dist[v] = dist[u] + 1
                queue.append(v)
    return dist


def random_agents(graph: Graph, k: int, seed: int, min_distance: int = 15,
                  max_tries_per_robot: int = 200) -> list[Agent]:
    """``k`` robots with distinct starts and goals at least ``min_distance`` hops apart.

    Raises ValueError if the map is too small to place them (for example fewer than 2k nodes, or
    no pair that far apart).
    """
    nodes = list(graph.nodes)
    if 2 * k > len(nodes):
        raise ValueError(f"map {graph.name!r} has {len(nodes)} nodes: too few for {k} robots with distinct starts and goals")
    rng = np.random.default_rng(seed)
    used: set[str] = set()
    agents: list[Agent] = []
    for i in range(k):
        for _ in range(max_tries_per_robot):
            start = nodes[int(rng.integers(len(nodes)))]
            if start in used:
                continue
            far = [n for n, d in hop_distances(graph, start).items() if d >= min_distance and n not in used]
            if not far:
                continue
            goal = far[int(rng.integers(len(far)))]
            used.update((start, goal))
            agents.append(Agent(str(i), start, goal))
            break
        else:
            raise ValueError(f"could not place robot {i} on map {graph.name!r} with a goal "
                             f"{min_distance} hops from its start after {max_tries_per_robot} tries")
    return agents
