"""``cbs``: Conflict-Based Search (Sharon, Stern, Felner & Sturtevant, AIJ 2015), the paper's optimal baseline.

CBS finds a set of conflict-free timed paths of least *sum of costs*, where a robot's cost is the
composite objective every chronofleet planner pays: its move costs (distance, turn penalty and
rotation time) plus ``w_wait`` for every step it stands still before its final arrival.  Parking
on the goal afterwards is free.  The semantics are those of :mod:`chronofleet.shared.reservations`, so a CBS
plan is exactly as strict as a reservation-table plan:

* a robot on node ``v`` at step ``t`` holds ``(v, t)``; a robot leaving along edge ``e`` at ``t``
  holds e's *lane* (the pair ``u->v`` / ``v->u``) at ``t .. t+tau-1``;
* an arrived robot holds its goal at every later step.

Two levels (as in the paper that introduced it), with improvements from the ICBS literature on
top: conflict prioritization and bypass (Boyarski et al., IJCAI 2015), the CG heuristic (Felner
et al., ICAPS 2018) and corridor reasoning (Li et al., AIJ 2021).  One module per part, in the
order they build on each other:

* :mod:`~chronofleet.shared.planners.cbs.integer_costs`: every cost an exact integer (units of ``1 /
  SCALE``), so ties are real ties and no rounding decides anything;
* :mod:`~chronofleet.shared.planners.cbs.conflicts`: what two robots' routes collide on, and the
  constraints a split adds;
* :mod:`~chronofleet.shared.planners.cbs.low_level`: one robot's best path under its constraints (a
  time-expanded A* with an exact horizon);
* :mod:`~chronofleet.shared.planners.cbs.mdd`: what every optimal path of a robot holds (cardinal
  conflicts);
* :mod:`~chronofleet.shared.planners.cbs.corridors`: corridor reasoning, one split for a head-on meeting;
* :mod:`~chronofleet.shared.planners.cbs.high_level`: the constraint tree, the improvements and
  :func:`plan`.

A timeout is a failure, as in the paper (Table 4 counts CBS time-outs as failures): when
``time_limit`` seconds or ``max_nodes`` high-level expansions are used up, the plan lists *every*
robot as unplanned, with the reason.  CBS plans all robots jointly or none.
"""

from chronofleet.shared.planners.cbs.conflicts import Conflict, Constraint, Route, find_conflicts
from chronofleet.shared.planners.cbs.corridors import Corridor, Corridors, corridor_split
from chronofleet.shared.planners.cbs.high_level import DEFAULT_TIME_LIMIT, NAME, min_vertex_cover, plan
from chronofleet.shared.planners.cbs.integer_costs import SCALE, IntegerCosts, integer_costs
from chronofleet.shared.planners.cbs.low_level import Robot, RobotConstraints, low_level
from chronofleet.shared.planners.cbs.mdd import OptimalPaths, optimal_paths

__all__ = [
    "DEFAULT_TIME_LIMIT", "NAME", "SCALE", "Conflict", "Constraint", "Corridor", "Corridors", "IntegerCosts",
    "OptimalPaths", "Robot", "RobotConstraints", "Route", "corridor_split", "find_conflicts", "integer_costs",
    "low_level", "min_vertex_cover", "optimal_paths", "plan",
]
