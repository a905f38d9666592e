"""The errors a command ends in when what it was given cannot work, and the words for them.

``chronofleet``'s main (:mod:`coordinator.cli`) prints such an error as one line after the
command's name and exits with code 2.  The message says what is wrong and what to do about it.
Anything else that escapes a command is a bug and keeps its traceback, so that it is reported
rather than mistaken for bad input.

This lives apart from :mod:`coordinator.cli` because the commands raise these errors and the CLI
imports the commands: run as ``python -m coordinator.cli``, a command importing the CLI back would
get a second copy of the module whose classes the running main does not catch.
"""

from __future__ import annotations

import json
import re

import zenoh


class UsageError(Exception):
    """Something the user can fix: reported in one line, exit code 2."""


_RUST_LOCATION = re.compile(r"\s+at \S+\.rs:\d+\.?")
_WRAPPED_MESSAGE = re.compile(r'msg: "(.*?)"')


def zenoh_reason(exc: zenoh.ZError) -> str:
    """A Zenoh error's text without the Rust source locations it carries (``at .../tcp.rs:61``).

    A configuration error wraps its message in Rust debug output (``Json5Err(Message { msg: "..."
    ...})``): only the message is kept.
    """
    text = _RUST_LOCATION.sub("", str(exc))
    wrapped = _WRAPPED_MESSAGE.search(text)
    return (wrapped.group(1) if wrapped else text).strip().rstrip(".!").strip()


def session_open_error(config: zenoh.Config, exc: zenoh.ZError) -> UsageError:
    """Why ``zenoh.open(config)`` failed, naming the endpoints and the option that changes them.

    A router that cannot bind (the port is taken by another coordinator or router, or the address
    is not on this host) is told to pick another ``--listen`` endpoint; a client that reaches no
    router is told where it looked.
    """
    mode = _config_value(config, "mode") or "peer"
    reason = zenoh_reason(exc)
    if mode == "client":
        endpoints = _endpoints(config, "connect/endpoints", mode)
        why = "" if reason.startswith("Unable to connect") else f" ({reason})"
        return UsageError(f"cannot reach a Zenoh router at {', '.join(endpoints) or '(no --connect endpoint)'}{why}; "
                          "start the coordinator (or a router) there, or name another with --connect")
    endpoints = _endpoints(config, "listen/endpoints", mode)
    where = ", ".join(endpoints) or "the configured endpoints"
    if "Address already in use" in reason:
        return UsageError(f"cannot listen on {where}: the address is already in use (another coordinator or "
                          f"Zenoh router?); choose another endpoint with --listen{_next_port(endpoints)}")
    return UsageError(f"cannot listen on {where}: {reason}; choose another endpoint with --listen")


def _next_port(endpoints: list[str]) -> str:
    """An example for the hint: the first endpoint with the next port (``, e.g. tcp/host:7448``)."""
    found = re.fullmatch(r"(\w+/.+:)(\d+)", endpoints[0]) if endpoints else None
    return f", e.g. --listen {found.group(1)}{int(found.group(2)) + 1}" if found else ""


def _endpoints(config: zenoh.Config, key: str, mode: str) -> list[str]:
    """The endpoints at ``key``: a list, or a mapping from mode to list (Zenoh takes both)."""
    value = _config_value(config, key)
    if isinstance(value, dict):
        value = value.get(mode)
    return [str(e) for e in value] if isinstance(value, list) else []


def _config_value(config: zenoh.Config, key: str):
    try:
        return json.loads(config.get_json(key))
    except (zenoh.ZError, ValueError):
        return None
