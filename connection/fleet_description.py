"""The fleet description ``chronofleet deploy`` reads: who joins the network, where and how.

A small YAML file::

    fleet: warehouse                # key prefix chronofleet/<fleet>
    auth: mtls                      # mtls: a certificate per session; password: user/password
    coordinator:
      endpoints: [tls/192.168.10.5:7447]   # where it listens and everyone else connects
    robots: {prefix: r, count: 20}  # r00 .. r19, as `swarm --count 20` names them; or [r0, forklift-3]
    dispatchers: [wms]              # may put tasks and read their statuses
    observers: [ops]                # may only read (watch, audit --live)
    routers:                        # optional: a router per further site, with its own robots
      - name: site-b
        endpoints: [tls/10.20.0.1:7447]
        robots: {prefix: b, count: 10}

Every link is TLS (``tls/HOST:PORT`` endpoints): with ``auth: mtls`` each session shows a
certificate whose common name is its name, with ``auth: password`` a user and password, over
TLS so that neither the password nor the traffic crosses the network in the clear and so that
a site router can tell the coordinator by its certificate.  Every name (robot ids included)
is a user name, a certificate's common name and a file name at once, so it is limited to
letters, digits, ``.``, ``_`` and ``-`` and must be unique across the whole fleet.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from chronofleet.shared.protocol import ProtocolError, check_key_chunk, numbered_ids

AUTH_MODES = ("mtls", "password")
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,62}")
TLS_ENDPOINT = re.compile(r"tls/(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.-]+):(\d{1,5})")
COORDINATOR_NAME = "coordinator"


class FleetDescriptionError(Exception):
    """A fleet description that cannot be deployed: one line naming the file and the field."""


@dataclass(frozen=True)
class Site:
    """A router (the coordinator's own, or one at another site) and the robots that connect to it."""

    name: str
    endpoints: tuple[str, ...]
    robots: tuple[str, ...]

    @property
    def hosts(self) -> tuple[str, ...]:
        """The hosts its endpoints name: what its certificate must be valid for."""
        return tuple(dict.fromkeys(endpoint_host(e) for e in self.endpoints))


@dataclass(frozen=True)
class FleetDescription:
    fleet: str
    auth: str
    coordinator: Site
    routers: tuple[Site, ...]
    dispatchers: tuple[str, ...]
    observers: tuple[str, ...]

    @property
    def robots(self) -> tuple[str, ...]:
        """Every robot, the coordinator's first, then each site's."""
        return self.coordinator.robots + tuple(r for site in self.routers for r in site.robots)

    def site_of(self, robot: str) -> Site:
        return next(site for site in (self.coordinator, *self.routers) if robot in site.robots)


def endpoint_host(endpoint: str) -> str:
    found = TLS_ENDPOINT.fullmatch(endpoint)
    assert found is not None, endpoint
    return found.group(1).strip("[]")


def read_fleet_description(path: str | Path) -> FleetDescription:
    """Read and check a fleet description file; :class:`FleetDescriptionError` says what is wrong."""
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise FleetDescriptionError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise FleetDescriptionError(f"{path}: cannot read it ({exc})") from None
    except yaml.YAMLError as exc:
        raise FleetDescriptionError(f"{path}: not YAML ({str(exc).splitlines()[0]})") from None
    try:
        return fleet_description_from(doc)
    except FleetDescriptionError as exc:
        raise FleetDescriptionError(f"{path}: {exc}") from None


def fleet_description_from(doc: Any) -> FleetDescription:
    """Check a parsed fleet description document (the YAML's top-level mapping)."""
    if not isinstance(doc, dict):
        raise FleetDescriptionError("the description must be a mapping (fleet:, auth:, coordinator:, robots:, ...)")
    known = {"fleet", "auth", "coordinator", "robots", "dispatchers", "observers", "routers"}
    unknown = sorted(set(doc) - known)
    if unknown:
        raise FleetDescriptionError(f"unknown field(s) {', '.join(map(str, unknown))}; the fields are {', '.join(sorted(known))}")
    fleet = doc.get("fleet", "default")
    try:
        check_key_chunk(fleet, "fleet name")
    except ProtocolError as exc:
        raise FleetDescriptionError(f"fleet: {exc}") from None
    auth = doc.get("auth", "mtls")
    if auth not in AUTH_MODES:
        raise FleetDescriptionError(f"auth: {auth!r} is neither {' nor '.join(AUTH_MODES)}")
    coordinator_doc = doc.get("coordinator")
    if not isinstance(coordinator_doc, dict):
        raise FleetDescriptionError("coordinator: missing; give at least its endpoints: [tls/HOST:PORT]")
    coordinator = _site("coordinator", {"name": COORDINATOR_NAME, **coordinator_doc, "robots": doc.get("robots", [])},
                        robots_field="robots")
    routers_doc = doc.get("routers") or []
    if not isinstance(routers_doc, list):
        raise FleetDescriptionError("routers: must be a list of {name, endpoints, robots}")
    routers = tuple(_site(f"routers[{i}]", r) for i, r in enumerate(routers_doc))
    description = FleetDescription(fleet=fleet, auth=auth, coordinator=coordinator, routers=routers,
                                   dispatchers=_names("dispatchers", doc.get("dispatchers") or []),
                                   observers=_names("observers", doc.get("observers") or []))
    _check_unique(description)
    if not description.robots:
        raise FleetDescriptionError("robots: no robot in the fleet")
    return description


def _site(where: str, doc: Any, robots_field: str | None = None) -> Site:
    if not isinstance(doc, dict):
        raise FleetDescriptionError(f"{where}: must be a mapping with name, endpoints and robots")
    allowed = {"name", "endpoints", "robots"}
    unknown = sorted(set(doc) - allowed)
    if unknown:
        raise FleetDescriptionError(f"{where}: unknown field(s) {', '.join(map(str, unknown))}")
    name = _name(f"{where}.name", doc.get("name"))
    endpoints = doc.get("endpoints")
    if not isinstance(endpoints, list) or not endpoints:
        raise FleetDescriptionError(f"{where}.endpoints: give at least one, e.g. [tls/192.168.10.5:7447]")
    for endpoint in endpoints:
        found = TLS_ENDPOINT.fullmatch(str(endpoint))
        if found is None or not 0 < int(found.group(2)) < 65536:
            raise FleetDescriptionError(f"{where}.endpoints: {endpoint!r} is not tls/HOST:PORT (every link is TLS)")
    robots = _robots(robots_field or f"{where}.robots", doc.get("robots", []))
    return Site(name=name, endpoints=tuple(str(e) for e in endpoints), robots=robots)


def _robots(where: str, value: Any) -> tuple[str, ...]:
    if isinstance(value, dict):
        if set(value) != {"prefix", "count"} or not isinstance(value["count"], int) or value["count"] < 0:
            raise FleetDescriptionError(f"{where}: a list of ids, or {{prefix: r, count: N}} for r0 .. rN-1")
        value = numbered_ids(str(value["prefix"]), value["count"])  # the ids `swarm --count N` gives
    ids = _names(where, value)
    for rid in ids:
        try:
            check_key_chunk(rid, "robot id")
        except ProtocolError as exc:
            raise FleetDescriptionError(f"{where}: {exc}") from None
    return ids


def _names(where: str, value: Any) -> tuple[str, ...]:
    if not isinstance(value, list):
        raise FleetDescriptionError(f"{where}: must be a list of names")
    return tuple(_name(where, v) for v in value)


def _name(where: str, value: Any) -> str:
    if not isinstance(value, str) or NAME.fullmatch(value) is None:
        raise FleetDescriptionError(f"{where}: {value!r} is not a name (letters, digits, '.', '_', '-'; "
                                    "at most 63; it is a user name, a certificate name and a file name)")
    return value


def _check_unique(description: FleetDescription) -> None:
    seen: dict[str, str] = {}
    groups = [("the coordinator", (description.coordinator.name,)),
              ("routers", tuple(s.name for s in description.routers)), ("robots", description.robots),
              ("dispatchers", description.dispatchers), ("observers", description.observers)]
    for group, names in groups:
        for name in names:
            if name in seen:
                raise FleetDescriptionError(f"{name!r} is named twice ({seen[name]} and {group}): "
                                            "every session needs a name of its own")
            seen[name] = group
