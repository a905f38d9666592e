"""The connection options every chronofleet command shares, defined once.

``--config FILE`` (a Zenoh json5 file, e.g. one that ``chronofleet deploy`` wrote), ``--connect
ENDPOINT`` and, for the commands that can be a router, ``--listen ENDPOINT``; ``--zenoh-log
LEVEL`` on all of them (zenoh-python's examples give every example the same options from one
``add_config_arguments``).  The rules are the same everywhere:

* an endpoint on the command line replaces the file's endpoints of that kind; without one the
  file's are kept; with neither, ``tcp/127.0.0.1:7447`` (loopback only);
* a tool is a client whatever mode the file names; the coordinator is the router, or a client
  with ``--connect`` (or with a file that says ``mode: "client"`` and no ``--listen``);
  ``chronofleet router`` is always a router, listening and connecting at once.
"""

from __future__ import annotations

import argparse
import enum
from dataclasses import dataclass, replace

import zenoh

from chronofleet.connection.config import DEFAULT_ENDPOINT, config_value, endpoints_of, load_file, session_config
from chronofleet.connection.opening import SessionError, open_session, zenoh_reason
from chronofleet.connection.zenoh_log import check_zenoh_log_spec, enable_zenoh_log

__all__ = ["DEFAULT_ENDPOINT", "ConnectionSettings", "Role", "add_connection_options"]


class Role(enum.Enum):
    """What a command is on the Zenoh network, which decides its options and its mode."""

    CLIENT = "client"            # swarm, dispatch, watch, audit --live: connect to a router
    COORDINATOR = "coordinator"  # the router itself, or a client of another router with --connect
    ROUTER = "router"            # chronofleet router: listens for clients and connects to routers


@dataclass(frozen=True)
class ConnectionSettings:
    """Where and as whom a command joins the network: what its connection options said.

    Plain data, so it pickles into a spawned swarm worker.
    """

    role: Role = Role.CLIENT
    config_file: str | None = None
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    zenoh_log: str | None = None

    @classmethod
    def from_args(cls, args: argparse.Namespace, role: Role) -> ConnectionSettings:
        settings = cls(role=role, config_file=getattr(args, "config", None),
                       connect=tuple(getattr(args, "connect", None) or ()),
                       listen=tuple(getattr(args, "listen", None) or ()),
                       zenoh_log=getattr(args, "zenoh_log", None))
        if settings.zenoh_log is not None:
            problem = check_zenoh_log_spec(settings.zenoh_log)
            if problem:
                raise SessionError(f"--zenoh-log {settings.zenoh_log}: {problem}")
        return settings

    @property
    def per_robot(self) -> bool:
        """Whether the config path is a pattern with ``{robot}``: each robot its own file and session.

        That is how a simulator runs robots under an access-control list, which pins every
        session to one robot's keys (``chronofleet deploy`` writes ``robots/<id>/robot.json5``).
        """
        return self.config_file is not None and "{robot}" in self.config_file

    def for_robot(self, robot_id: str) -> ConnectionSettings:
        """The settings of one robot: a ``{robot}`` in the config path becomes its id."""
        if not self.per_robot:
            return self
        assert self.config_file is not None
        return replace(self, config_file=self.config_file.replace("{robot}", robot_id))

    def described(self) -> str:
        """The options as given (``--config F --connect E``), for messages about them."""
        given = [f"--config {self.config_file}"] if self.config_file else []
        given += [f"--connect {e}" for e in self.connect] + [f"--listen {e}" for e in self.listen]
        return " ".join(given) or "Zenoh configuration"

    def config(self) -> zenoh.Config:
        """The Zenoh config these settings make; :class:`SessionError` for a bad file or endpoint."""
        try:
            base = load_file(self.config_file) if self.config_file else None
            mode = self.mode(base)
            listen = list(self.listen) or (endpoints_of(base, "listen/endpoints", mode) if base else [])
            connect = list(self.connect) or (endpoints_of(base, "connect/endpoints", mode) if base else [])
            if mode == "router" and not listen:
                listen = [DEFAULT_ENDPOINT]
            if mode == "client" and not connect:
                connect = [DEFAULT_ENDPOINT]
            return session_config(mode=mode, listen=listen, connect=connect, base=base)
        except zenoh.ZError as exc:  # an unreadable file, an endpoint that is no endpoint
            raise SessionError(f"{self.described()}: {zenoh_reason(exc)}") from None

    def mode(self, base: zenoh.Config | None) -> str:
        if self.role is Role.CLIENT:
            return "client"
        if self.role is Role.ROUTER or self.listen:
            return "router"
        if self.connect or (base is not None and config_value(base, "mode") == "client"):
            return "client"
        return "router"

    def endpoints(self) -> list[str]:
        """Where this session connects (a client) or listens (a router), for log lines."""
        config = self.config()
        mode = config_value(config, "mode")
        return endpoints_of(config, "connect/endpoints" if mode == "client" else "listen/endpoints", mode)

    def open(self, connect_timeout_s: float | None = None) -> zenoh.Session:
        """Switch on Zenoh's log if asked, then open the session (or raise :class:`SessionError`).

        ``connect_timeout_s``: how long a client keeps trying to reach its router (one that is
        still starting); by default Zenoh tries once.
        """
        if self.zenoh_log is not None:
            enable_zenoh_log(self.zenoh_log)
        config = self.config()
        if connect_timeout_s is not None:
            config.insert_json5("connect/timeout_ms", str(max(1, int(connect_timeout_s * 1000))))
        return open_session(config)


def add_connection_options(parser: argparse.ArgumentParser, role: Role, *, per_robot: bool = False) -> None:
    """Add ``--config``, ``--connect``, ``--listen`` (router roles) and ``--zenoh-log`` to ``parser``.

    ``per_robot``: the command hosts robots and takes a ``{robot}`` pattern in ``--config``.
    """
    group = parser.add_argument_group("connection (deploy/README.md)")
    group.add_argument("--config", metavar="FILE",
                       help="Zenoh config file (json5), e.g. written by `chronofleet deploy`; its endpoints "
                            "are kept unless " + ("--connect names others" if role is Role.CLIENT
                                                  else "--listen or --connect name others")
                            + ("; with {robot} in the path (robots/{robot}/robot.json5) each robot has its own "
                               "file and session" if per_robot else ""))
    where = group.add_mutually_exclusive_group() if role is Role.COORDINATOR else group
    if role is not Role.CLIENT:
        where.add_argument("--listen", action="append", metavar="ENDPOINT",
                           help=f"be the Zenoh router listening here (default: the file's, else {DEFAULT_ENDPOINT}); "
                                "repeatable")
    connect_help = {
        Role.CLIENT: f"the coordinator's (or a router's) Zenoh endpoint (default: the file's, else {DEFAULT_ENDPOINT}); "
                     "repeatable",
        Role.COORDINATOR: "join an existing Zenoh network as a client of the router here instead; repeatable",
        Role.ROUTER: "connect to this router as well (e.g. the coordinator's, from another site); repeatable",
    }[role]
    where.add_argument("--connect", action="append", metavar="ENDPOINT", help=connect_help)
    group.add_argument("--zenoh-log", metavar="LEVEL",
                       help="print Zenoh's own log on stdout: 'refusals' (why sessions were refused), 'access' "
                            "(that and every access-control decision), a level (error, warn, info, debug, trace) "
                            "or a RUST_LOG filter (deploy/README.md, reading refusals)")
