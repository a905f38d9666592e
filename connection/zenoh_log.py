"""Zenoh's own log, switched on by ``--zenoh-log LEVEL``: where refusals become visible.

A session Zenoh refuses (a wrong password, a certificate from another CA, plain TCP to a TLS
port) and a message the access-control list drops are silent by default: the client only learns
"Unable to connect", and a denied put simply never arrives.  Zenoh logs the reason on the side
that refused it, through its Rust ``tracing`` log, which zenoh-python switches on with
``zenoh.init_log_from_env_or``.  Its lines go to standard output, so they stay apart from
chronofleet's own JSON lines on standard error.  What the levels show (eclipse-zenoh 1.10):

* ``warn``: TLS refusals on the listening side (``peer sent no certificates``, ``invalid peer
  certificate: UnknownIssuer``, ``received corrupt message`` for plain TCP on a TLS port) and,
  on a client, why it could not connect.
* ``zenoh::net::routing::interceptor::access_control=trace``: every access-control decision
  (``... Username(r1) ... is unauthorized to Put (ingress) on chronofleet/f/robots/r2/progress``).

``RUST_LOG``, when set, wins over the option (that is zenoh-python's rule).
"""

from __future__ import annotations

import os
import sys

import zenoh

LEVELS = ("error", "warn", "info", "debug", "trace")


def enable_zenoh_log(spec: str) -> None:
    """Send Zenoh's log to standard output at ``spec`` (a level, or a ``RUST_LOG`` filter).

    Colours only on a terminal: a journal or a file gets plain text.  Zenoh keeps the first
    setting of a process; calling this again changes nothing.
    """
    if not sys.stdout.isatty():
        os.environ.setdefault("NO_COLOR", "1")
    zenoh.init_log_from_env_or(spec)


def check_zenoh_log_spec(spec: str) -> str | None:
    """Why ``spec`` is no log filter Zenoh takes, or None.

    Zenoh only prints a warning and logs nothing for a bad filter; an option deserves better.
    A filter is a comma-separated list of ``LEVEL`` or ``TARGET=LEVEL``.
    """
    for part in spec.split(","):
        level = part.rpartition("=")[2].strip().lower()
        if level not in LEVELS and level != "off":
            return f"{part.strip()!r} is not LEVEL or TARGET=LEVEL with a level from {', '.join(LEVELS)} or off"
    return None
