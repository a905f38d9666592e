"""The cost of moving: distance, turning and waiting, weighted as in the paper.

The paper prices one move along edge ``e`` made with current heading ``theta`` as

    cost(e) = wd * d(e) + wp * P(delta_theta),  delta_theta = entry_angle(e) - theta

with ``wd = 0.2`` and ``wp = 0.8``.  It leaves two things open that a planner over time must
decide; chronofleet fixes them as follows (docs/planning.md has the whole objective):

* **Waiting costs** ``w_wait`` per step (default: ``wd``, the price of one unit of distance, since
  one step is the time to travel one unit).  Without it, a wait would be free and a planner could
  delay robots without limit at no cost.  Parking on the goal after arrival is free.
* **Rotation time**: a robot that must stop to turn spends ``rotation_steps`` steps per 90 degrees
  on its node before it sets off (default 0, as in the paper).  Those steps are priced as waits.

A robot's first move has no turn penalty unless its initial heading is known.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any


@dataclass(frozen=True)
class TurnPenalty:
    """P(delta_theta): 0 straight, ``quarter`` for 90 / 270 degrees, ``u_turn`` for 180.

    Other angles are interpolated linearly on the unsigned turn angle in [0, 180], so a 45-degree
    turn costs half a quarter turn by default.  Left and right turns cost the same.
    """

    straight: float = 0.0
    quarter: float = 1.0
    u_turn: float = 2.0

    def __call__(self, delta_degrees: float) -> float:
        turn = unsigned_turn(delta_degrees)
        if turn <= 90.0:
            return self.straight + (self.quarter - self.straight) * turn / 90.0
        return self.quarter + (self.u_turn - self.quarter) * (turn - 90.0) / 90.0


def unsigned_turn(delta_degrees: float) -> float:
    """Fold an angle difference into the unsigned turn in [0, 180] a robot actually makes."""
    d = delta_degrees % 360.0
    turn = min(d, 360.0 - d)
    return 0.0 if turn < 1e-9 else turn


@dataclass(frozen=True)
class CostModel:
    """Weights of the composite objective.  ``w_wait=None`` means "same as wd"."""

    wd: float = 0.2
    wp: float = 0.8
    w_wait: float | None = None
    rotation_steps: int = 0
    penalty: TurnPenalty = field(default_factory=TurnPenalty)

    def __post_init__(self) -> None:
        for name in ("wd", "wp"):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0:
                raise ValueError(f"{name} must be a non-negative number, got {value}")
        if self.wait_cost < 0 or not math.isfinite(self.wait_cost):
            raise ValueError(f"w_wait must be a non-negative number, got {self.w_wait}")
        if self.rotation_steps < 0:
            raise ValueError("rotation_steps must be >= 0")
        if self.wd == 0 and self.wait_cost == 0 and self.wp == 0:
            raise ValueError("all weights are zero: every path would cost nothing")

    @property
    def wait_cost(self) -> float:
        """Price of one step spent standing (waiting or rotating) before arrival."""
        return self.wd if self.w_wait is None else self.w_wait

    def turn_cost(self, heading: float | None, entry_angle: float) -> float:
        """wp * P(entry - heading); no penalty when the heading is unknown."""
        if heading is None:
            return 0.0
        return self.wp * self.penalty(entry_angle - heading)

    def rotation_time(self, heading: float | None, entry_angle: float) -> int:
        """Steps a robot stands on its node to turn from ``heading`` to ``entry_angle``."""
        if heading is None or self.rotation_steps == 0:
            return 0
        return int(round(self.rotation_steps * unsigned_turn(entry_angle - heading) / 90.0))

    def move_cost(self, heading: float | None, distance: float, entry_angle: float) -> float:
        """Cost of one move: distance, turn, and the rotation time priced as waiting."""
        return (self.wd * distance + self.turn_cost(heading, entry_angle)
                + self.wait_cost * self.rotation_time(heading, entry_angle))

    def to_dict(self) -> dict[str, Any]:
        doc = asdict(self)
        doc["w_wait"] = self.wait_cost
        return doc

    @classmethod
    def from_dict(cls, doc: dict[str, Any]) -> "CostModel":
        penalty = TurnPenalty(**doc.get("penalty", {}))
        return cls(wd=float(doc.get("wd", 0.2)), wp=float(doc.get("wp", 0.8)),
                   w_wait=None if doc.get("w_wait") is None else float(doc["w_wait"]),
                   rotation_steps=int(doc.get("rotation_steps", 0)), penalty=penalty)
