"""chronofleet: a traffic coordinator for fleets of warehouse robots.

This file makes the checkout's root the package ``chronofleet`` (pyproject.toml maps it), so the
installed distribution holds one package and its folders keep their places:

* :mod:`chronofleet.shared` -- the pure core: graph, maps, costs, reservations, planners, the fleet
  model, the audit, the protocol.  No I/O, no Zenoh.
* :mod:`chronofleet.files` -- map, plan and log files; :mod:`chronofleet.connection` -- Zenoh sessions
  and deployment.  Both sides import these; they import neither side.
* :mod:`chronofleet.coordinator` -- the daemon, the dispatcher and the command line;
  :mod:`chronofleet.robot_client` -- the robot's plan follower and the swarm.  Neither imports the other.
* :mod:`chronofleet.bench` -- the benchmarks; ``maps/`` -- the maps the commands use by default.
"""
