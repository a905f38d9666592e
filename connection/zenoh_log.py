"""Zenoh's own log, switched on by ``--zenoh-log LEVEL``: where refusals become visible.

A session Zenoh refuses (a wrong password, a certificate from another CA, plain TCP to a TLS
port) and a message the access-control list drops are silent by default: the client only learns
"Unable to connect", and a denied put simply never arrives.  Zenoh logs the reason on the side
that refused it, through its Rust ``tracing`` log, which zenoh-python switches on with
``zenoh.init_log_from_env_or``.  Its lines go to standard output, so they stay apart from
chronofleet's own JSON lines on standard error.  What shows where (eclipse-zenoh 1.10):

* ``warn``: TLS refusals on the listening side (``peer sent no certificates``, ``invalid peer
  certificate: UnknownIssuer`` or ``BadSignature``, ``received corrupt message`` for plain TCP
  on a TLS port) and, on a client, why it could not connect.
* ``zenoh_transport::unicast::establishment=debug``: a wrong password (``UsrPwd extension -
  Recv OpenSyn. Invalid password.``), which ``warn`` does not show.
* ``zenoh::net::routing::interceptor::access_control=trace``: every access-control decision
  (``... Username(r1) ... is unauthorized to Put (ingress) on chronofleet/f/robots/r2/progress``),
  allowed ones too: grep ``unauthorized``.

Two presets name those: ``refusals`` (the first two) and ``access`` (all three).  ``RUST_LOG``,
when set, wins over the option (that is zenoh-python's rule).
"""

from __future__ import annotations

import os
import sys

import zenoh

LEVELS = ("error", "warn", "info", "debug", "trace")
REFUSALS = "warn,zenoh_transport::unicast::establishment=debug"
PRESETS = {
    "refusals": REFUSALS,
    "access": REFUSALS + ",zenoh::net::routing::interceptor::access_control=trace",
}
"""Named filters for ``--zenoh-log``: refused sessions, and refused sessions plus ACL decisions."""


def enable_zenoh_log(spec: str) -> None:
    """Send Zenoh's log to standard output at ``spec`` (a preset, a level, or a ``RUST_LOG`` filter).

    Colours only on a terminal: a journal or a file gets plain text.  Zenoh keeps the first
    setting of a process; calling this again changes nothing.
    """
    if not sys.stdout.isatty():
        os.environ.setdefault("NO_COLOR", "1")
    zenoh.init_log_from_env_or(PRESETS.get(spec, spec))


def check_zenoh_log_spec(spec: str) -> str | None:
    """Why ``spec`` is no log filter Zenoh takes, or None.

    Zenoh only prints a warning and logs nothing for a bad filter; an option deserves better.
    A filter is a comma-separated list of ``LEVEL`` or ``TARGET=LEVEL``, or one of :data:`PRESETS`.
    """
    if spec in PRESETS:
        return None
    for part in spec.split(","):
        level = part.rpartition("=")[2].strip().lower()
        if level not in LEVELS and level != "off":
            return (f"{part.strip()!r} is not LEVEL or TARGET=LEVEL with a level from {', '.join(LEVELS)} or off "
                    f"(or give a preset: {', '.join(PRESETS)})")
    return None
