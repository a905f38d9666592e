"""What a robot really did, step by step: the record both sides keep of an execution.

A robot records its own positions as it follows its plans (:class:`chronofleet.robot_client.follower.PlanFollower`
keeps one, and ``chronofleet swarm --record`` writes them out), and the live audit
(:mod:`chronofleet.coordinator.live_audit`) rebuilds the same record from the progress reports it hears.  It
is plain data with no I/O, so it lives in the core, where both may import it without importing
each other; :func:`chronofleet.shared.audit.audit_plan` then checks the positions like any plan.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class ExecutedTrack:
    """Where the robot was at each step, run-length encoded (a parked robot costs nothing).

    ``runs`` holds ``(step, position)`` for every step at which the position changed.
    """

    first_step: int | None = None
    last_step: int | None = None
    runs: list[tuple[int, str]] = field(default_factory=list)
    gaps: int = 0

    def add(self, step: int, position: str) -> None:
        if self.last_step is not None and step <= self.last_step:
            return  # already recorded (the clock never runs backwards within one track)
        if self.last_step is not None and step > self.last_step + 1:
            self.gaps += step - self.last_step - 1  # unobserved steps: it stood where it was last seen
        if self.first_step is None:
            self.first_step = step
        if not self.runs or self.runs[-1][1] != position:
            self.runs.append((step, position))
        self.last_step = step

    def path(self, from_step: int | None = None, to_step: int | None = None) -> list[str]:
        """Positions for every step ``from_step .. to_step`` (default: the recorded span).

        Before the first record the robot stood where it was first seen (robots record from the
        moment they are accepted, standing on the node they announced); after the last it
        stays where it was last seen.
        """
        if self.first_step is None or self.last_step is None:
            return []
        lo = self.first_step if from_step is None else from_step
        hi = self.last_step if to_step is None else to_step
        out: list[str] = []
        index = 0
        current = self.runs[0][1]
        for step in range(lo, hi + 1):
            while index < len(self.runs) and self.runs[index][0] <= step:
                current = self.runs[index][1]
                index += 1
            out.append(current)
        return out
