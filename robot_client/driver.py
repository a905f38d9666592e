"""The seam between the robot client and a robot's motion control, plus a simulated robot.

A real robot integrates chronofleet by implementing :class:`Driver`: three calls, so the
vendor's motion stack stays its own.  The client (:mod:`chronofleet.robot_client.client`) calls them at the
start of every coordinator step:

1. ``position()`` -- where the robot is now: a node id, or ``"u->v"`` while it is on a lane that
   takes several steps (the plan-file notation, docs/formats.md), and its heading in degrees
   (``None`` if unknown).  This is the truth the client reports and records.
2. ``move_to(next_position)`` -- the plan's entry for the next step: start driving to that node
   or along that lane, to be there when the next step starts.  Giving the current position
   means "hold here".
3. ``stop()`` -- halt as soon as possible and hold (the plan was refused, the client hangs or
   shuts down).

The client never assumes a command succeeded: it reads ``position()`` at the next step and
only then counts the entry as done, so a robot that is late stays late in the reports instead
of being pretended on time.

:class:`SimulatedDriver` is that robot in software, with the faults the coordinator must one day
survive (:class:`Faults`), and :class:`StoppingPoint` says where it would stand if it stopped
now (what ``chronofleet swarm --state`` keeps on disk).  Delay and slowness are physical, so the driver does them; hanging
and dying are failures of the robot's computer, so the client (:meth:`RobotClient.hang`) and the
swarm process (exit) do them, scheduled from the same :class:`Faults` record.
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

from chronofleet.shared.graph import Graph
from chronofleet.shared.mapformats.lorr import DelayConfig
from chronofleet.shared.plan import is_edge_position, split_edge_position

DIE_EXIT_CODE = 17
"""Exit status of a swarm process that dies on purpose (the ``die`` fault), so it is told apart
from a crash."""


class DriverError(RuntimeError):
    """A command the robot cannot physically carry out (a jump to a node that is not adjacent)."""


@runtime_checkable
class Driver(Protocol):
    """What a robot must offer the client (see the module docstring for the calling pattern)."""

    def position(self) -> tuple[str, float | None]:
        """The robot's position now (node id or ``"u->v"``) and heading in degrees (or None)."""
        ...

    def move_to(self, next_position: str) -> None:
        """Start driving so as to be at ``next_position`` when the next step starts."""
        ...

    def stop(self) -> None:
        """Halt and hold the current position until told otherwise."""
        ...


@dataclass
class Faults:
    """Faults to inject into one simulated robot.

    * ``delay_prob`` -- on each step the robot is told to change position, with this probability
      it stalls: it stays put for the step and everything after shifts one step later.  (A step
      it is told to hold cannot be delayed: it is standing still anyway.)  This breaks the
      plan's timing on purpose.
    * ``delay_model`` -- the League of Robot Runners' ``delayConfig`` instead: a stall starts with
      its ``pDelay`` per move (``poisson`` is read as the same mean per robot) and lasts a number
      of moves drawn as LoRR draws durations (uniform, or a rounded Gaussian, clipped to
      ``minDelay..maxDelay``).
    * ``slow`` -- the robot moves only every other step it is told to move (half speed).
    * ``hang_after`` -- seconds after the robot starts, its software freezes: no more progress,
      no more driving, but its liveliness token stays (as with a deadlocked process).
    * ``die_after`` -- seconds after start, its process exits without cleaning up.
    """

    delay_prob: float = 0.0
    delay_model: DelayConfig | None = None
    slow: bool = False
    hang_after: float | None = None
    die_after: float | None = None

    def __post_init__(self) -> None:
        if self.delay_model is not None:
            self.delay_prob = self.delay_model.p_delay
        if not 0.0 <= self.delay_prob <= 1.0:
            raise ValueError(f"delay probability must be in [0, 1], got {self.delay_prob}")
        for name in ("hang_after", "die_after"):
            value = getattr(self, name)
            if value is not None and value < 0:
                raise ValueError(f"{name} must be >= 0 seconds, got {value}")

    @property
    def any(self) -> bool:
        return bool(self.delay_prob or self.slow or self.hang_after is not None or self.die_after is not None)


@dataclass
class DriverCounters:
    """What the simulated robot did differently from what it was told, for the reports."""

    moves: int = 0
    stalls: int = 0
    slow_skips: int = 0
    stops: int = 0


@dataclass(frozen=True)
class StoppingPoint:
    """Where a robot stands once it has stopped: a node, never a lane.

    A robot cannot stop between nodes and rejoin the fleet there (announces are on nodes), so a
    robot whose computer fails mid-move finishes that move, and one on a lane drives it to its
    end.  ``lane`` names the lane it finishes on the way (None if it is on a node or stepping to
    one); ``node`` is then that lane's end.
    """

    node: str
    heading: float | None
    lane: str | None = None


@dataclass
class SimulatedDriver:
    """A robot that carries out each command at the start of the next step, unless a fault says no.

    Time is discrete, as in the reservation table: a robot stands at ``path[s]`` for the whole of
    step ``s`` and is at ``path[s + 1]`` from the start of step ``s + 1``.  So ``move_to`` during a
    step only puts the move *under way*; the robot is still where it stood until the move is
    completed, which happens the next time anyone asks for its ``position()`` (the client does
    that first thing every step) -- or never, if ``stop()`` comes first.  Keeping the move under
    way until then is what lets ``chronofleet swarm`` record where every robot is going durably
    *before* any of them gets there (robot_client/swarm_state.py): a swarm killed at any moment
    leaves each robot on a node its state file names.

    It knows the map only to refuse impossible moves (a robot cannot jump) and to turn its
    heading as the lanes say.  With no faults, driven by the client, its position at step ``s``
    is exactly ``plan.path[s - plan.start_step]`` and it parks after the end.
    """

    graph: Graph
    node: str
    heading: float | None = None
    faults: Faults = field(default_factory=Faults)
    seed: int | str = 0
    counters: DriverCounters = field(default_factory=DriverCounters)
    held: bool = False
    """Held up from outside (a simulator's execution-delay model, LoRR's ``delayConfig``): while
    set, no move is made; counted as a stall."""

    def __post_init__(self) -> None:
        if self.node not in self.graph:
            raise DriverError(f"start node {self.node!r} is not on map {self.graph.name!r}")
        self._position = self.node
        self._under_way: str | None = None
        self._rng = random.Random(str(self.seed))
        self._slow_phase = False
        self._stall_left = 0  # moves still to be held back by a stall of several (delay_model)
        self.stopped = False

    def position(self) -> tuple[str, float | None]:
        self._complete_move()
        return self._position, self.heading

    def stop(self) -> None:
        """Halt: a move still under way is not made (the robot has not left yet)."""
        self._under_way = None
        if not self.stopped:
            self.counters.stops += 1
        self.stopped = True

    def move_to(self, next_position: str) -> None:
        self._complete_move()
        self.stopped = False
        if next_position == self._position:
            return  # holding still cannot be delayed
        self._check_reachable(next_position)
        if self.held:
            self.counters.stalls += 1
            return
        if self._skips_this_move():
            return
        self._under_way = next_position

    def stopping_point(self) -> StoppingPoint:
        """Where the robot would stand if it stopped now: the end of the move under way (it is
        made), and for a robot on a lane, the lane's end (it drives on to it)."""
        position, heading = (self._under_way, self._heading_at(self._under_way)) if self._under_way is not None \
            else (self._position, self.heading)
        if not is_edge_position(position):
            return StoppingPoint(position, heading)
        u, v = split_edge_position(position)
        return StoppingPoint(v, self.graph.edge(u, v).exit_angle, lane=position)

    # -- internals ------------------------------------------------------------------------
    def _complete_move(self) -> None:
        """The step the move was commanded in is over: the robot is there now."""
        target, self._under_way = self._under_way, None
        if target is not None:
            self.heading = self._heading_at(target)
            if not is_edge_position(target):
                self.node = target
            self._position = target
            self.counters.moves += 1

    def _heading_at(self, target: str) -> float | None:
        """The heading after moving from the current position to ``target`` (one step away)."""
        if is_edge_position(target):  # setting off along a long lane
            u, v = split_edge_position(target)
            return self.graph.edge(u, v).entry_angle
        here = self._position
        source = split_edge_position(here)[0] if is_edge_position(here) else here
        return self.graph.edge(source, target).exit_angle

    def _skips_this_move(self) -> bool:
        """Apply the delay and slow faults: True if the robot does not move this step."""
        if self.faults.slow:
            self._slow_phase = not self._slow_phase
            if self._slow_phase:
                self.counters.slow_skips += 1
                return True
        if self._stall_left > 0:
            self._stall_left -= 1
            self.counters.stalls += 1
            return True
        if self.faults.delay_prob and self._rng.random() < self.faults.delay_prob:
            self.counters.stalls += 1
            if self.faults.delay_model is not None:
                self._stall_left = self._stall_length(self.faults.delay_model) - 1
            return True
        return False

    def _stall_length(self, model: DelayConfig) -> int:
        """Moves a stall holds back, drawn as LoRR's DelayGenerator draws a delay's duration."""
        low, high = model.min_delay, model.max_delay
        if low == high:
            return low
        if model.duration_model == "uniform":
            return self._rng.randint(low, high)
        span = high - low
        drawn = self._rng.gauss(low + span * model.gauss_mean_ratio, span * model.gauss_std_ratio)
        return int(min(high, max(low, round(drawn))))

    def _check_reachable(self, target: str) -> None:
        """Refuse a target that is not one step away: the next entry of some lane from here."""
        here = self._position
        if is_edge_position(here):
            u, v = split_edge_position(here)
            if target != v:
                raise DriverError(f"robot on lane {here} can only go on to {v}, not {target}")
            return
        if is_edge_position(target):
            u, v = split_edge_position(target)
            if u != here or not self.graph.has_edge(u, v) or self.graph.edge(u, v).steps < 2:
                raise DriverError(f"robot at {here} cannot enter lane {target}")
            return
        if target not in self.graph or not self.graph.has_edge(here, target) or self.graph.edge(here, target).steps != 1:
            raise DriverError(f"robot at {here} cannot reach {target} in one step")
