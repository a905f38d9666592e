"""The graph compiled into integers, once, for the planners' hot loops.

The readable model is :class:`chronofleet.shared.graph.Graph` (``graph[u][v] -> Edge``).  Searching it directly
would hash strings at every step; this module numbers nodes, edges, headings and lanes instead:

* nodes ``0..V-1`` in the graph's insertion order (``node_ids[i]`` is the string id);
* directed edges ``0..E-1`` with source, target, distance, tau, entry and exit heading;
* headings: every distinct entry/exit angle gets an index ``0..H-1``; index ``H`` (:data:`FREE`
  relative to the graph) stands for "heading unknown", the state of a robot before its first move;
* lanes ("corridors"): a two-way pair ``u->v`` / ``v->u`` shares one lane id, so that reserving a
  lane at a step blocks both a second robot on the same edge and a swap in the opposite direction.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from chronofleet.shared.graph import Graph


@dataclass
class CompiledGraph:
    """Integer-indexed arrays for one :class:`Graph` (see module docstring)."""

    node_ids: list[str]
    node_index: dict[str, int]
    headings: list[float]
    edge_source: np.ndarray
    edge_target: np.ndarray
    edge_distance: np.ndarray
    edge_tau: np.ndarray
    edge_entry: np.ndarray
    edge_exit: np.ndarray
    edge_lane: np.ndarray
    edge_index: dict[tuple[int, int], int]
    out_edges: list[list[int]]
    lane_count: int
    edge_names: list[str]
    _spaces: dict = field(default_factory=dict, repr=False)

    @property
    def node_count(self) -> int:
        return len(self.node_ids)

    @property
    def edge_count(self) -> int:
        return len(self.edge_names)

    @property
    def free_heading(self) -> int:
        """The heading index that means "unknown" (a robot that has not moved yet)."""
        return len(self.headings)

    @classmethod
    def from_graph(cls, graph: Graph) -> "CompiledGraph":
        node_ids = list(graph.nodes)
        node_index = {n: i for i, n in enumerate(node_ids)}
        edges = list(graph.edges())
        angles = sorted({e.entry_angle for e in edges} | {e.exit_angle for e in edges})
        heading_index = {a: i for i, a in enumerate(angles)}
        lanes: dict[frozenset[int], int] = {}
        src, dst, lane = [], [], []
        for e in edges:
            u, v = node_index[e.source], node_index[e.target]
            src.append(u)
            dst.append(v)
            lane.append(lanes.setdefault(frozenset((u, v)), len(lanes)))
        out_edges: list[list[int]] = [[] for _ in node_ids]
        for i, u in enumerate(src):
            out_edges[u].append(i)
        return cls(
            node_ids=node_ids,
            node_index=node_index,
            headings=angles,
            edge_source=np.array(src, dtype=np.int64),
            edge_target=np.array(dst, dtype=np.int64),
            edge_distance=np.array([e.distance for e in edges], dtype=np.float64),
            edge_tau=np.array([e.steps for e in edges], dtype=np.int64),
            edge_entry=np.array([heading_index[e.entry_angle] for e in edges], dtype=np.int64),
            edge_exit=np.array([heading_index[e.exit_angle] for e in edges], dtype=np.int64),
            edge_lane=np.array(lane, dtype=np.int64),
            edge_index={(u, v): i for i, (u, v) in enumerate(zip(src, dst))},
            out_edges=out_edges,
            lane_count=len(lanes),
            edge_names=[e.name for e in edges],
        )

    def search_space(self, cost_model):
        """The (node, heading) state space priced by ``cost_model``; cached per model."""
        space = self._spaces.get(cost_model)
        if space is None:
            from chronofleet.shared.search_space import SearchSpace

            space = self._spaces[cost_model] = SearchSpace(self, cost_model)
        return space
