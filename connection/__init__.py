"""How every chronofleet process joins the Zenoh network, and who may do what once it is in.

This package sits beside ``coordinator`` and ``robot_client`` rather than inside either: the
coordinator, the robots and every tool open sessions the same way, and a robot that embeds
:class:`chronofleet.robot_client.RobotClient` must not drag in the daemon's package (nor the daemon the
robot's).  ``shared`` is no place for it either: the core there is pure and holds no Zenoh code.
So both sides import this package, and it imports neither of them.

Joining (every command):

* :mod:`chronofleet.connection.settings` -- one definition of ``--config FILE``, ``--connect``, ``--listen``
  and ``--zenoh-log`` for every command, and :class:`ConnectionSettings`, what they say.
* :mod:`chronofleet.connection.config` -- the Zenoh config those settings make: a file's endpoints are kept
  unless the command line names others; safe loopback defaults without a file.
* :mod:`chronofleet.connection.opening` -- :func:`open_session`: a session, or one line naming the endpoint,
  the identity (user or certificate CN) and what to check.
* :mod:`chronofleet.connection.zenoh_log` -- Zenoh's own log, switched on by ``--zenoh-log``, where refused
  sessions and denied messages show.
* :mod:`chronofleet.connection.router` -- ``chronofleet router``: a plain Zenoh router, e.g. for another site.

Securing (``chronofleet deploy``):

* :mod:`chronofleet.connection.fleet_description` -- the fleet YAML: coordinator, routers, robots,
  dispatchers, observers and their endpoints.
* :mod:`chronofleet.connection.access_control` -- the default-deny access-control list of each router.
* :mod:`chronofleet.connection.certificates` -- a CA and one certificate per session (``cryptography``).
* :mod:`chronofleet.connection.deployment` -- writes one folder per host: its Zenoh config, certificates or
  password, and the router's ACL.
"""

from chronofleet.connection.config import session_config
from chronofleet.connection.opening import SessionError, open_session
from chronofleet.connection.settings import DEFAULT_ENDPOINT, ConnectionSettings, Role, add_connection_options

__all__ = ["DEFAULT_ENDPOINT", "ConnectionSettings", "Role", "SessionError", "add_connection_options",
           "open_session", "session_config"]
