"""``chronofleet router``: a plain Zenoh router, e.g. for the robots of another site.

The coordinator is a router itself; a site whose robots cannot reach it directly (another
hall, another network) gets a router of its own that its robots connect to and that connects
to the coordinator's, with its own identity and access-control list (``chronofleet deploy``
writes ``routers/<name>/router.json5``).  zenoh-python runs a router as well as ``zenohd``
does, so nothing else needs installing.  It runs until SIGTERM or Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time

from chronofleet.connection.config import config_value, endpoints_of
from chronofleet.connection.settings import ConnectionSettings, Role, add_connection_options


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_connection_options(parser, Role.ROUTER)


def run_from_args(args: argparse.Namespace) -> int:
    settings = ConnectionSettings.from_args(args, Role.ROUTER)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        with settings.open() as session:
            config = settings.config()
            print(json.dumps({"ts": round(time.time(), 3), "level": "info", "event": "routing",
                              "component": "router", "zid": str(session.info.zid()),
                              "listen": endpoints_of(config, "listen/endpoints", "router"),
                              "connect": endpoints_of(config, "connect/endpoints", "router"),
                              "access_control": bool(config_value(config, "access_control/enabled"))}),
                  file=sys.stderr, flush=True)
            while not stop.wait(0.5):  # a bounded wait, so a signal is seen at once on every platform
                pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0
