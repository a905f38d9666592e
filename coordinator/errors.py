"""The errors a command ends in when what it was given cannot work, and the words for them.

``chronofleet``'s main (:mod:`chronofleet.coordinator.cli`) prints such an error as one line after the
command's name and exits with code 2.  The message says what is wrong and what to do about it.
Anything else that escapes a command is a bug and keeps its traceback, so that it is reported
rather than mistaken for bad input.  Why a Zenoh session could not be opened is said by
:class:`chronofleet.connection.SessionError`, which the CLI reports the same way.

This lives apart from :mod:`chronofleet.coordinator.cli` because the commands raise these errors and the CLI
imports the commands: run as ``python -m chronofleet.coordinator.cli``, a command importing the CLI back would
get a second copy of the module whose classes the running main does not catch.
"""

from __future__ import annotations

from chronofleet.shared.errors import UsageError

__all__ = ["NoCoordinatorError", "UsageError", "no_coordinator_message"]


class NoCoordinatorError(UsageError, TimeoutError):
    """A query that no coordinator answered: a Zenoh router is there, but no coordinator of this
    fleet behind it (not started, still starting, or another ``--fleet``).

    A TimeoutError too, so that the callers that wait and ask again (a coordinator restarting)
    keep catching it as the time-out it is.
    """


def no_coordinator_message(key: str, timeout: float, fleet: str, where: str) -> str:
    """What to do when nothing answers on ``key``: start a coordinator there, or point at the right one."""
    at = f" at {where}" if where else ""
    listen = f" --listen {where.split(', ')[0]}" if where.startswith("tcp/") else ""
    return (f"no coordinator of fleet {fleet!r} answered{at} (nothing replied on {key} within {timeout:g} s); "
            f"start one with `chronofleet coordinator --map MAP{listen}`, or name the running one's "
            f"endpoint with --connect and its fleet with --fleet")
