"""The default-deny access-control list of each router, from the fleet description.

Zenoh's access control filters messages on a router, per remote session (a *subject*: a
certificate's common name or a user name), per direction (``ingress``: from that session,
``egress``: to it), per message kind and key expression; whatever no rule allows is dropped
(``default_permission: "deny"``).  Zenoh refuses ``${username}`` templates in key expressions
(shared/notes/zenoh.md), so every robot gets rules, a subject and a policy of its own.

What each kind of session may do, with the keys of :class:`chronofleet.shared.protocol.Keys`:

* **a robot** ``r``: put its own ``robots/r/progress``; subscribe to its own ``robots/r/plan``
  and ``robots/r/release``; hold its own token ``robots/r/alive``; ask ``robots/r/announce``;
  and what every robot needs: subscribe to the clock, ask for the map.  It receives only its own
  plans and releases, the clock and the replies to its own queries.  So robot ``r1`` cannot
  publish ``r2``'s progress, hold ``r2``'s token, announce as ``r2``, read ``r2``'s plans, read
  the timeline (everyone's plans) or put tasks.
* **a dispatcher**: put tasks, follow ``tasks/*/status`` and ask for a task's status, ask for the
  map, status and timeline.
* **an observer** (``watch``, ``audit --live``): only reads -- subscribes to progress, plans,
  releases, task statuses and the clock, asks for the map, status, timeline and a task's status,
  watches tokens.
* **a router at another site**, seen from the coordinator: all that its robots may do (it
  forwards for them); its own list pins each of its robots to its keys.  Seen from that site
  router, the coordinator (known by its certificate) may do anything under the fleet's prefix.

Every session also receives the coordinator's *declarations* on the keys it uses (the
subscriber on ``robots/*/progress``, the queryables on announce, map, clock, ...): a client
sends its puts and queries to its router regardless, but a router between sites forwards only
towards declarations it has heard of.

The coordinator's own session is the router's local session, which access control does not
filter.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from chronofleet.connection.fleet_description import FleetDescription, Site
from chronofleet.shared.protocol import Keys

INGRESS, EGRESS = "ingress", "egress"


@dataclass(frozen=True)
class Grant:
    """Allow ``messages`` on ``keys`` in one direction: one Zenoh ACL rule."""

    flow: str
    messages: tuple[str, ...]
    keys: tuple[str, ...]


def robot_grants(keys: Keys, robot: str) -> list[Grant]:
    """What robot ``robot`` may do on its own keys (with :func:`every_robot_grants`)."""
    own = lambda leaf: keys.robot(robot, leaf)  # noqa: E731 -- a short local spelling
    return [
        Grant(INGRESS, ("put",), (own("progress"),)),
        Grant(INGRESS, ("declare_subscriber",), (own("plan"), own("release"))),
        Grant(INGRESS, ("liveliness_token",), (own("alive"),)),
        Grant(INGRESS, ("query",), (own("announce"),)),
        Grant(EGRESS, ("put",), (own("plan"), own("release"))),
        Grant(EGRESS, ("reply",), (own("announce"),)),
    ]


def every_robot_grants(keys: Keys) -> list[Grant]:
    """What every robot needs besides its own keys: the clock, the map, the coordinator's declarations."""
    return [
        Grant(INGRESS, ("declare_subscriber",), (keys.clock,)),
        Grant(INGRESS, ("query",), (keys.map,)),
        Grant(EGRESS, ("put",), (keys.clock,)),
        Grant(EGRESS, ("reply",), (keys.map,)),
        Grant(EGRESS, ("declare_subscriber",), (keys.all_robots("progress"),)),
        Grant(EGRESS, ("declare_queryable",), (keys.all_robots("announce"), keys.map, keys.clock)),
        Grant(EGRESS, ("declare_liveliness_subscriber",), (keys.all_robots("alive"),)),
    ]


def dispatcher_grants(keys: Keys) -> list[Grant]:
    documents = (keys.map, keys.status, keys.timeline, keys.all_task_status)
    return [
        Grant(INGRESS, ("put",), (keys.tasks,)),
        Grant(INGRESS, ("declare_subscriber",), (keys.all_task_status,)),
        Grant(INGRESS, ("query",), documents),
        Grant(EGRESS, ("put",), (keys.all_task_status,)),
        Grant(EGRESS, ("reply",), documents),
        Grant(EGRESS, ("declare_subscriber",), (keys.tasks,)),
        Grant(EGRESS, ("declare_queryable",), documents),
    ]


def observer_grants(keys: Keys) -> list[Grant]:
    documents = (keys.map, keys.status, keys.timeline, keys.all_task_status)
    streams = (keys.all_robots("progress"), keys.all_robots("plan"), keys.all_robots("release"),
               keys.all_task_status, keys.clock)
    alive = keys.all_robots("alive")
    return [
        Grant(INGRESS, ("declare_subscriber",), streams),
        Grant(INGRESS, ("query",), documents),
        Grant(INGRESS, ("declare_liveliness_subscriber", "liveliness_query"), (alive,)),
        Grant(EGRESS, ("put",), streams),
        Grant(EGRESS, ("reply",), documents + (alive,)),
        Grant(EGRESS, ("liveliness_token",), (alive,)),
        Grant(EGRESS, ("declare_queryable",), documents),
    ]


ALL_MESSAGES = ("put", "delete", "declare_subscriber", "declare_queryable", "query", "reply",
                "liveliness_token", "liveliness_query", "declare_liveliness_subscriber")


def upstream_grants(keys: Keys) -> list[Grant]:
    """A site router's trust in the coordinator it connects to: anything under the fleet's prefix."""
    everything = (f"{keys.prefix}/**",)
    return [Grant(INGRESS, ALL_MESSAGES, everything), Grant(EGRESS, ALL_MESSAGES, everything)]


class AccessControlList:
    """Rules, subjects and policies of one router, built subject by subject."""

    def __init__(self, auth: str):
        self.auth = auth
        self.rules: dict[str, dict[str, Any]] = {}
        self.subjects: list[dict[str, Any]] = []
        self.policies: list[dict[str, Any]] = []

    def rule_ids(self, name: str, grants: list[Grant]) -> list[str]:
        """Define the rules of ``grants`` (once, under ``name``) and return their ids."""
        ids = []
        for i, grant in enumerate(grants):
            rule_id = f"{name}-{i}"
            self.rules.setdefault(rule_id, {"id": rule_id, "permission": "allow", "flows": [grant.flow],
                                            "messages": list(grant.messages), "key_exprs": list(grant.keys)})
            ids.append(rule_id)
        return ids

    def allow(self, subject_id: str, names: list[str], rule_ids: list[str], *, by_certificate: bool = False) -> None:
        """Give the sessions called ``names`` the rules ``rule_ids``.

        They are matched by certificate CN under mutual TLS (or when ``by_certificate``: a router
        whose server certificate a site router checked), by user name otherwise.
        """
        field = "cert_common_names" if by_certificate or self.auth == "mtls" else "usernames"
        self.subjects.append({"id": subject_id, field: names})
        self.policies.append({"id": subject_id, "rules": rule_ids, "subjects": [subject_id]})

    def document(self) -> dict[str, Any]:
        """The ``access_control`` section of a Zenoh config."""
        return {"enabled": True, "default_permission": "deny", "rules": list(self.rules.values()),
                "subjects": self.subjects, "policies": self.policies}


def router_access_control(description: FleetDescription, site: Site) -> dict[str, Any]:
    """The access-control section for ``site``'s router (the coordinator's, or another site's)."""
    keys = Keys(description.fleet)
    acl = AccessControlList(description.auth)
    every_robot = acl.rule_ids("every-robot", every_robot_grants(keys))
    for robot in site.robots:
        acl.allow(f"robot-{robot}", [robot], acl.rule_ids(f"robot-{robot}", robot_grants(keys, robot)) + every_robot)
    if site is description.coordinator:
        if description.dispatchers:
            acl.allow("dispatchers", list(description.dispatchers), acl.rule_ids("dispatcher", dispatcher_grants(keys)))
        if description.observers:
            acl.allow("observers", list(description.observers), acl.rule_ids("observer", observer_grants(keys)))
        for other in description.routers:
            forwarded = [rule for robot in other.robots
                         for rule in acl.rule_ids(f"robot-{robot}", robot_grants(keys, robot))]
            acl.allow(f"router-{other.name}", [other.name], forwarded + every_robot)
    else:
        acl.allow("coordinator", [description.coordinator.name], acl.rule_ids("upstream", upstream_grants(keys)),
                  by_certificate=True)
    return acl.document()
