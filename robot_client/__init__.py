"""Robot client: the embeddable side a robot runs to join a chronofleet coordinator over Zenoh.

* :mod:`chronofleet.robot_client.driver` -- the :class:`Driver` seam to a robot's motion control
  (``position``, ``move_to``, ``stop``) and :class:`SimulatedDriver`, a robot in software with
  injectable :class:`Faults` (delay, slow, hang, die).
* :mod:`chronofleet.robot_client.follower` -- :class:`PlanFollower`, the pure rules for keeping to a timed
  plan on the coordinator's clock; what the robot really did is an
  :class:`~chronofleet.shared.executed_track.ExecutedTrack` (in the core: the live audit keeps the same record).
* :mod:`chronofleet.robot_client.client` -- :class:`RobotClient` (announce, liveliness token, plan
  subscriber, progress every step) and :class:`StepTicker`, one timer shared by every robot of
  a session, so hundreds of robots in one process cost one thread.
* :mod:`chronofleet.robot_client.swarm` -- ``chronofleet swarm``: N simulated robots in P spawned
  processes, with resource figures and a recording the audit can check.
* :mod:`chronofleet.robot_client.swarm_state` -- ``swarm --state DIR``: the simulated robots' positions on
  disk, so a restarted swarm brings them back where they stood.

Protocol: :mod:`chronofleet.shared.protocol` (keys and messages shared with the coordinator).  Sessions
come from :mod:`connection`, map and plan files and the event log from :mod:`files`; this
package imports nothing from :mod:`coordinator` (tests/test_packages.py checks it).
"""

from chronofleet.robot_client.client import AnnounceError, AnnounceRefused, RobotClient, StepTicker, announce_all, fetch_map
from chronofleet.robot_client.driver import Driver, DriverError, Faults, SimulatedDriver
from chronofleet.robot_client.follower import PlanFollower, StepReport
from chronofleet.shared.executed_track import ExecutedTrack

__all__ = [
    "AnnounceError", "AnnounceRefused", "Driver", "DriverError", "ExecutedTrack", "Faults", "PlanFollower",
    "RobotClient", "SimulatedDriver", "StepReport", "StepTicker", "announce_all", "fetch_map",
]
