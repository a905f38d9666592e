"""Zenoh configs for chronofleet sessions, and reading values back out of them.

Facts this follows (shared/notes/zenoh.md, measured on eclipse-zenoh 1.10):

* A Python session can be the router itself (``mode: router`` + ``listen``), so the coordinator
  needs nothing else installed; others join as clients (``connect``).
* Without a config file: shared memory off (with it on, one router takes only ~350 same-host
  clients), multicast scouting off and ``scouting/delay`` 0 (a router then opens in ms, not
  0.5 s), so nothing leaves the endpoints we name.  A file is taken as written: the files
  ``chronofleet deploy`` writes say all of this themselves.
"""

from __future__ import annotations

import json
from typing import Any

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where a coordinator listens, and tools connect, when nothing else is said: loopback only."""


def session_config(*, mode: str = "client", listen: list[str] | None = None, connect: list[str] | None = None,
                   base: zenoh.Config | None = None) -> zenoh.Config:
    """A Zenoh config for chronofleet: ``base`` (a loaded file) if given, else our safe defaults.

    ``mode`` and the endpoint lists given replace the base's; an empty or missing list keeps
    what the base says.
    """
    config = base if base is not None else zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(connect))
    if base is None:
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("scouting/delay", "0")
        config.insert_json5("transport/shared_memory/enabled", "false")
        if mode == "router":
            config.insert_json5("transport/unicast/max_sessions", "2000")
    return config


def load_file(path: str) -> zenoh.Config:
    """A Zenoh config file (json5) as Zenoh reads it; raises ``zenoh.ZError`` if it cannot."""
    return zenoh.Config.from_file(path)


def config_value(config: zenoh.Config, key: str) -> Any:
    """The value at ``key`` (``transport/auth/usrpwd/user``), or None where unset or unknown."""
    try:
        return json.loads(config.get_json(key))
    except (zenoh.ZError, ValueError):
        return None


def endpoints_of(config: zenoh.Config, key: str, mode: str) -> list[str]:
    """The endpoints at ``key``: a list, or a mapping from mode to list (Zenoh takes both)."""
    value = config_value(config, key)
    if isinstance(value, dict):
        value = value.get(mode)
    return [str(e) for e in value] if isinstance(value, list) else []
