"""What every planner is asked: a map, robots with start and goal, and the cost weights.

A planner is a pure function ``plan(problem, **options) -> Plan`` (in the spirit of Kei18/pypibt):
no I/O, no globals, the same answer for the same input.  :class:`Problem` checks the input once,
with messages a person can act on, so that planners can assume it is well formed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from chronofleet.shared.costs import CostModel
from chronofleet.shared.graph import Graph
from chronofleet.shared.search_space import SearchSpace


class ProblemError(ValueError):
    """The robots or tasks do not fit the map (unknown node, duplicate id, shared start...)."""


@dataclass(frozen=True)
class Agent:
    """One robot: its id, the node it starts on, the node it must reach, and its heading if known."""

    id: str
    start: str
    goal: str
    heading: float | None = None


@dataclass
class Problem:
    graph: Graph
    agents: list[Agent]
    cost_model: CostModel = field(default_factory=CostModel)

    def __post_init__(self) -> None:
        seen_ids: set[str] = set()
        starts: dict[str, str] = {}
        goals: dict[str, str] = {}
        for a in self.agents:
            if a.id in seen_ids:
                raise ProblemError(f"duplicate robot id {a.id!r}")
            seen_ids.add(a.id)
            for role, node in (("start", a.start), ("goal", a.goal)):
                if node not in self.graph:
                    raise ProblemError(f"robot {a.id}: {role} {self.graph.why_not_a_node(node)}")
            if a.start in starts:
                raise ProblemError(f"robots {starts[a.start]} and {a.id} both start on {a.start}")
            starts[a.start] = a.id
            if a.goal in goals:
                raise ProblemError(f"robots {goals[a.goal]} and {a.id} both have goal {a.goal}: "
                                   "an arrived robot parks on its goal, so goals must differ")
            goals[a.goal] = a.id

    @property
    def space(self) -> SearchSpace:
        return self.graph.compile().search_space(self.cost_model)

    def start_index(self, agent: Agent) -> int:
        return self.graph.compile().node_index[agent.start]

    def goal_index(self, agent: Agent) -> int:
        return self.graph.compile().node_index[agent.goal]
