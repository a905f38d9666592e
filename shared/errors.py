"""The error every part raises for what a user can fix, so the command line can say it in one line.

``chronofleet``'s main (:mod:`chronofleet.coordinator.cli`) prints a :class:`UsageError` as one line after the
command's name and exits with code 2; anything else that escapes a command is a bug and keeps its
traceback.  It lives here, in the code both sides share, so that the robots' package
(``robot_client``: the swarm's options, its state files) can raise it without importing the
coordinator's package, and the command line can catch it without importing the robots'.
"""

from __future__ import annotations


class UsageError(Exception):
    """Something the user can fix: reported in one line, exit code 2."""
