"""What chronofleet's processes read and write outside the network: its files and its log lines.

This package sits beside ``coordinator`` and ``robot_client``, as :mod:`connection` does, and
imports neither: the coordinator reads maps and writes plans, and so does a robot simulator
(``chronofleet swarm`` loads the map and records what its robots did as a plan file), and both
log the same way.  ``shared`` is no place for it: the core there is pure, text in and objects
out, so that it is tested without a file system.  So this is the thin I/O layer over it:

* :mod:`chronofleet.files.maps` -- map, scenario and task files (the parsers are :mod:`chronofleet.shared.mapformats`).
* :mod:`chronofleet.files.plans` -- plan, timeline and recorded-run files, JSON or msgpack.
* :mod:`chronofleet.files.logs` -- :class:`~chronofleet.files.logs.EventLog`, one structured line per event on stderr.
"""
