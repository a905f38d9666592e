"""What one fleet knows, held in one place: the map, the reservation table, robots, tasks, claims.

Every component of the package (presence, progress, the release gate, planning, the fault
policy, assignment, restore) works on one shared :class:`FleetState` that it is given, and keeps
no fleet state of its own beyond its own pacing: so what a restart must save is exactly what is
here, and a rule in one module sees what another module changed at once.  This is
rmf_traffic's cut: one database (this object and its reservation table), components that each
read and write it for one purpose.

``FleetState`` carries no rules.  Its few methods answer "where is that" in the table's terms
(node and lane indices, the step a robot has reached, whether it claims a node) because every
component asks them.
"""

from __future__ import annotations

import itertools
from typing import Any, Callable

from chronofleet.shared.compiled import CompiledGraph
from chronofleet.shared.costs import CostModel
from chronofleet.shared.grid_bound import GRID_BOUND_STATES, grid_bound
from chronofleet.shared.fleet.records import FleetCounters, RobotRecord, TaskRecord
from chronofleet.shared.graph import Graph
from chronofleet.shared.protocol import Message
from chronofleet.shared.reservations import ReservationTable
from chronofleet.shared.search_space import INF, SearchSpace


class FleetState:
    """Robots, tasks and the reservation table of one fleet on one map, and the fleet's settings."""

    def __init__(self, graph: Graph, cost_model: CostModel | None = None, *, lead_steps: int = 2,
                 history_steps: int = 32, max_plan_attempts: int = 100, gap: int = 1,
                 expansion_budget: int = 30_000, strand_after_steps: int = 100, replan_delay_steps: int = 0,
                 retry_backoff_steps: int = 1, require_presence: bool = False, heuristic: str = "auto",
                 heuristic_weight: float = 1.0):
        self.graph = graph
        self.compiled: CompiledGraph = graph.compile()
        self.space: SearchSpace = self.compiled.search_space(cost_model or CostModel())
        self.heuristic = "exact"
        """What the searches' cost-to-go tables are: ``"exact"`` (a Dijkstra over every state per
        goal) or ``"grid-bound"`` (:mod:`chronofleet.shared.grid_bound`)."""
        if heuristic not in ("auto", "exact", "grid-bound"):
            raise ValueError(f"heuristic must be auto, exact or grid-bound, got {heuristic!r}")
        if not heuristic_weight >= 1.0:
            raise ValueError(f"heuristic_weight must be >= 1, got {heuristic_weight}")
        if heuristic == "grid-bound" or heuristic == "auto" and self.space.state_count >= GRID_BOUND_STATES:
            bound = grid_bound(graph, self.space, weight=heuristic_weight)
            if bound is not None:
                self.space = self.space.with_lower_bound(bound)
                self.heuristic = "grid-bound"
            elif heuristic == "grid-bound":
                raise ValueError(f"map {graph.name!r} is not a grid of unit moves in four directions: "
                                 "no grid bound (use the exact heuristic)")
        self.table = ReservationTable(self.compiled, gap=gap)
        self.lead_steps = lead_steps
        self.history_steps = history_steps
        self.max_plan_attempts = max_plan_attempts
        # a live coordinator retries a failed search every step, so each try is kept short:
        # a failing search must not hold up everything else on the event loop for long
        self.expansion_budget = expansion_budget
        self.strand_after_steps = strand_after_steps
        self.replan_delay_steps = replan_delay_steps  # 0: never
        # a failed search is tried again after 1, 2, 4, ... steps, at most this many: searches
        # that fail (each a full expansion budget) must not crowd out those that would succeed
        self.retry_backoff_steps = retry_backoff_steps
        self.robots: dict[str, RobotRecord] = {}
        self.tasks: dict[str, TaskRecord] = {}
        self.queue: list[str] = []
        self.counters = FleetCounters()
        self.sequence = itertools.count()  # the order tasks arrived in (ties of priority)
        self.aside_ids = itertools.count(1)  # numbers of move-aside orders
        self.dirty_tasks: set[str] = set()
        self.dirty_robots: set[str] = set()
        self.position_cache: dict[str, tuple[tuple[int, int], list[int]]] = {}
        self.more_to_assign = False
        self.last_failure = ""
        self.last_failure_of: dict[str, tuple[str, str]] = {}  # queued task -> (robot, why) of its last failed try
        self.restore_problems: list[str] = []
        self.recent: dict[str, dict[int, str]] = {}  # robot -> step -> position, of replaced plans
        self.newly_stranded: list[str] = []  # for the shell to log; it empties the list
        self.outbox: list[Message] = []  # messages of calls that answer something else (announce); the shell sends them
        self.events: list[tuple[str, dict[str, Any]]] = []  # (event, fields) for the shell to log; it empties it
        # presence, as the daemon sees it (tests of the pure logic may leave it off): an announce
        # counts only from a robot whose liveliness token is there, and a robot gets a task only
        # once it has reported progress since it announced (no phantoms, no robot that never reports)
        self.require_presence = require_presence
        self.tokens: set[str] = set()  # robots whose liveliness token is present now
        # node -> (robot, step): the robot said it stands there, others are not yet routed off it
        self.claims: dict[int, tuple[str, int]] = {}
        # (epoch, step seconds) of the last tick: the clock of messages sent between ticks
        self.clock: tuple[float, float] | None = None
        # set by a shell that computes goals' cost-to-go tables elsewhere (the daemon: in a worker
        # thread): assignment then passes over a task whose goal's table is not ready yet, rather
        # than compute it in the middle of its own work; None (the pure model): computed when asked
        self.heuristic_ready: Callable[[int], bool] | None = None
        self._rank: dict[str, int] | None = None

    def index(self, node: str) -> int:
        """A node id as the table's node index."""
        return self.compiled.node_index[node]

    def position(self, name: str) -> int:
        """A plan entry (node id or ``"u->v"``) as a table position."""
        if "->" in name:
            u, v = name.split("->")
            return self.compiled.node_count + self.compiled.edge_index[(self.index(u), self.index(v))]
        return self.index(name)

    def positions(self, record: RobotRecord) -> list[int]:
        """``record``'s plan as table positions, cached per order update."""
        cached = self.position_cache.get(record.id)
        if cached is None or cached[0] != (record.plan_start, record.order_update):
            cached = self.position_cache[record.id] = (
                (record.plan_start, record.order_update), [self.position(p) for p in record.plan])
        return cached[1]

    def progress_step(self, robot: str) -> float:
        """The plan step a robot has reached; infinite once it has finished its plan."""
        record = self.robots.get(robot)
        if record is None or record.task is None:
            return INF
        return record.plan_start + record.progress_index

    def robot_rank(self) -> dict[str, int]:
        """Each robot's place in :attr:`robots` (the order robots were first heard of), cached
        while no robot is added or removed."""
        if self._rank is None or len(self._rank) != len(self.robots):
            self._rank = {rid: i for i, rid in enumerate(self.robots)}
        return self._rank

    def claiming(self, robot: str) -> bool:
        """Does ``robot`` stand on a node it claimed that others are still planned through?"""
        return any(claimer == robot for claimer, _ in self.claims.values())
