"""Turning what a planner found into a :class:`~chronofleet.shared.plan.Plan`, the same way for every planner."""

from __future__ import annotations

from typing import Any

from chronofleet.shared.plan import Plan, RobotPlan, Unplanned
from chronofleet.shared.planners.problem import Problem
from chronofleet.shared.reservations import TimedPath


def position_names(problem: Problem, path: TimedPath) -> list[str]:
    """Positions as written in plan files: node ids, and ``"u->v"`` while on a long edge."""
    compiled = problem.graph.compile()
    V = compiled.node_count
    return [compiled.node_ids[p] if p < V else compiled.edge_names[p - V] for p in path.positions]


def build_plan(
    problem: Problem,
    planner: str,
    found: dict[str, tuple[TimedPath, float]],
    failed: dict[str, str],
    stats: dict[str, Any],
) -> Plan:
    """A plan with robots in input order; robots in ``failed`` are listed as unplanned."""
    robots: list[RobotPlan] = []
    unplanned: list[Unplanned] = []
    for agent in problem.agents:
        if agent.id in found:
            path, cost = found[agent.id]
            robots.append(RobotPlan(agent.id, agent.start, agent.goal, position_names(problem, path), round(cost, 9)))
        else:
            unplanned.append(Unplanned(agent.id, agent.start, agent.goal,
                                       failed.get(agent.id, "not planned")))
    stats = dict(stats)
    stats.setdefault("robots", len(problem.agents))
    stats["solved"] = len(robots)
    return Plan(map=problem.graph.name, planner=planner, robots=robots, unplanned=unplanned,
                cost_model=problem.cost_model.to_dict(), stats=stats)

