"""Plans and timelines: what planners hand out and what the audit, files and robots read.

A plan lists, for every robot in input order, where it is at every step ``t = 0..T``: a node id,
or, on an edge that takes more than one step, the edge as ``"u->v"`` for the steps strictly
between leaving ``u`` and reaching ``v``.  After its last entry a robot stays parked on its goal.
Robots that could not be planned are listed with the reason and stay where they are.

This module only converts between these dataclasses and plain dicts (the JSON / msgpack document
described in docs/formats.md); reading and writing files happens in the shells.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

PLAN_FORMAT = "chronofleet-plan"
PLAN_VERSION = 1

EDGE_MARK = "->"


def is_edge_position(position: str) -> bool:
    """True if a path entry says the robot is on an edge (``"u->v"``), not on a node."""
    return EDGE_MARK in position


def edge_position(source: str, target: str) -> str:
    return f"{source}{EDGE_MARK}{target}"


def split_edge_position(position: str) -> tuple[str, str]:
    source, _, target = position.partition(EDGE_MARK)
    return source, target


@dataclass
class RobotPlan:
    """One robot's timed path.  ``path[t]`` is its position at step ``t``."""

    id: str
    start: str
    goal: str
    path: list[str]
    cost: float = 0.0

    @property
    def arrival_step(self) -> int:
        """The step at which the robot reaches its goal for good (len(path) - 1)."""
        return len(self.path) - 1

    def position(self, step: int) -> str:
        """Where the robot is at ``step``; after the path ends it is parked on its last node."""
        if step < 0:
            raise ValueError("steps start at 0")
        return self.path[min(step, len(self.path) - 1)]


@dataclass
class Unplanned:
    """A robot the planner could not route, and why.  It stays on its start."""

    id: str
    start: str
    goal: str
    reason: str


@dataclass
class Plan:
    """A set of timed paths on one map, with the settings that produced it."""

    map: str
    planner: str
    robots: list[RobotPlan]
    unplanned: list[Unplanned] = field(default_factory=list)
    cost_model: dict[str, Any] = field(default_factory=dict)
    stats: dict[str, Any] = field(default_factory=dict)
    start_step: int = 0

    @property
    def makespan(self) -> int:
        return max((r.arrival_step for r in self.robots), default=0)

    @property
    def sum_of_costs(self) -> float:
        return sum(r.cost for r in self.robots)

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": PLAN_FORMAT,
            "version": PLAN_VERSION,
            "map": self.map,
            "planner": self.planner,
            "start_step": self.start_step,
            "cost_model": dict(self.cost_model),
            "stats": dict(self.stats),
            "robots": [asdict(r) for r in self.robots],
            "unplanned": [asdict(u) for u in self.unplanned],
        }

    @classmethod
    def from_dict(cls, doc: Any) -> "Plan":
        """Rebuild a plan from its document, with a clear message for what is malformed."""
        if not isinstance(doc, dict):
            raise ValueError(f"a plan must be a mapping, got {type(doc).__name__}")
        if doc.get("format") != PLAN_FORMAT:
            raise ValueError(f"not a chronofleet plan: format is {doc.get('format')!r}, expected {PLAN_FORMAT!r}")
        if doc.get("version") != PLAN_VERSION:
            raise ValueError(f"unsupported plan version {doc.get('version')!r} (this build reads {PLAN_VERSION})")
        robots = []
        for i, r in enumerate(doc.get("robots", [])):
            try:
                path = [str(p) for p in r["path"]]
                if not path:
                    raise ValueError("empty path")
                robots.append(RobotPlan(str(r["id"]), str(r["start"]), str(r["goal"]), path,
                                        float(r.get("cost", 0.0))))
            except (KeyError, TypeError, ValueError) as exc:
                raise ValueError(f"robots[{i}]: malformed entry ({exc})") from None
        unplanned = []
        for i, u in enumerate(doc.get("unplanned", [])):
            try:
                unplanned.append(Unplanned(str(u["id"]), str(u["start"]), str(u["goal"]), str(u["reason"])))
            except (KeyError, TypeError) as exc:
                raise ValueError(f"unplanned[{i}]: malformed entry ({exc})") from None
        return cls(
            map=str(doc.get("map", "")),
            planner=str(doc.get("planner", "")),
            robots=robots,
            unplanned=unplanned,
            cost_model=dict(doc.get("cost_model", {})),
            stats=dict(doc.get("stats", {})),
            start_step=int(doc.get("start_step", 0)),
        )
