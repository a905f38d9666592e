"""``chronofleet deploy``: a ready set of Zenoh configs, credentials and access-control lists.

From a fleet description (:mod:`chronofleet.connection.fleet_description`) it writes one folder per host,
each holding everything that host needs and nothing more::

    OUT/ca/                      ca.crt, ca.key          the CA; the key stays here, on no host
    OUT/coordinator/             coordinator.json5       router: TLS, the ACL, [credentials.txt]
    OUT/routers/<name>/          router.json5            a router at another site, its own ACL
    OUT/robots/<id>/             robot.json5             one per robot, its own identity
    OUT/dispatchers/<name>/      dispatcher.json5
    OUT/observers/<name>/        observer.json5

plus each session's certificate and key (``auth: mtls``) or its password in its config
(``auth: password``, the routers get ``credentials.txt``), and ``ca.crt`` everywhere.  The
configs name their files by absolute path: by default the folder itself (the deployment runs
in place, on this machine, as it is); with ``--install-dir /etc/chronofleet`` the path where a
host folder's files go once copied there.

Why the configs say what they say:

* every link is TLS and routers accept nothing else (``transport/link/protocols: ["tls"]``):
  plain ``tcp/`` to a router's port is refused;
* mutual TLS is switched on on **both** sides (``enable_mtls: true``): a client without it
  never presents its certificate and is refused (the old deploy/robot.json5 lacked it);
* no multicast or gossip scouting, shared memory off, no admin space: sessions go only where
  the endpoints say;
* robots hold a 2 s lease, so a hung robot drops off in about 2 s instead of 10.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from chronofleet.connection.access_control import router_access_control
from chronofleet.connection.certificates import CertificateAuthority, Issued
from chronofleet.connection.fleet_description import FleetDescription, FleetDescriptionError, Site, read_fleet_description

ROBOT_LEASE_MS = 2000
"""A robot's link lease: a hung robot (or a dead host) drops off after about this long."""
PRIVATE = 0o600


class DeploymentError(Exception):
    """The deployment cannot be written: one line saying why."""


@dataclass
class HostFolder:
    """One host's folder: where it is written, where its files will be, what goes in it."""

    folder: Path
    root: Path
    files: dict[str, bytes] = field(default_factory=dict)
    private: set[str] = field(default_factory=set)

    def path(self, name: str) -> str:
        """The path a config names for one of this folder's files (where it will be)."""
        return str(self.root / name)

    def add(self, name: str, content: bytes, private: bool = False) -> None:
        self.files[name] = content
        if private:
            self.private.add(name)


class Deployment:
    """Everything ``chronofleet deploy`` writes for one fleet description."""

    def __init__(self, description: FleetDescription, out: Path, install_dir: Path | None = None, days: int = 365):
        self.description = description
        self.out = out
        self.install_dir = install_dir
        self.ca = CertificateAuthority(f"chronofleet {description.fleet} fleet CA", days=days)
        self.passwords = {name: secrets.token_urlsafe(18) for name in self._client_names()}
        self.hosts: dict[str, HostFolder] = {}
        self._build()

    # -- layout -------------------------------------------------------------------------------
    def _client_names(self) -> list[str]:
        d = self.description
        return [*d.robots, *d.dispatchers, *d.observers, *(s.name for s in d.routers)]

    def _host(self, relative: str) -> HostFolder:
        folder = self.out / relative
        host = HostFolder(folder, self.install_dir if self.install_dir is not None else folder.resolve())
        host.add("ca.crt", self.ca.issued.certificate_pem)
        self.hosts[relative] = host
        return host

    def _build(self) -> None:
        d = self.description
        ca = HostFolder(self.out / "ca", (self.out / "ca").resolve())
        ca.add("ca.crt", self.ca.issued.certificate_pem)
        ca.add("ca.key", self.ca.issued.key_pem, private=True)
        self.hosts["ca"] = ca
        self._router("coordinator", "coordinator.json5", d.coordinator, upstream=None)
        for site in d.routers:
            self._router(f"routers/{site.name}", "router.json5", site, upstream=d.coordinator)
        for robot in d.robots:
            self._client(f"robots/{robot}", "robot.json5", robot, d.site_of(robot), lease_ms=ROBOT_LEASE_MS,
                         usage=f"chronofleet swarm --config {self._where('robots/{robot}')}/robot.json5 ... "
                               f"(or zenoh.Config.from_file in the robot's own program)")
        for name in d.dispatchers:
            self._client(f"dispatchers/{name}", "dispatcher.json5", name, d.coordinator,
                         usage=f"chronofleet dispatch --config {self._where(f'dispatchers/{name}')}/dispatcher.json5 ...")
        for name in d.observers:
            self._client(f"observers/{name}", "observer.json5", name, d.coordinator,
                         usage=f"chronofleet watch --config {self._where(f'observers/{name}')}/observer.json5 "
                               "(or audit --live --duration SECONDS --config ...)")

    def _where(self, relative: str) -> str:
        return str(self.install_dir) if self.install_dir is not None else str((self.out / relative).resolve())

    # -- routers ------------------------------------------------------------------------------
    def _router(self, relative: str, config_name: str, site: Site, upstream: Site | None) -> None:
        d = self.description
        host = self._host(relative)
        issued = self.ca.router_certificate(site.name, site.hosts)
        host.add(f"{site.name}.crt", issued.certificate_pem)
        host.add(f"{site.name}.key", issued.key_pem, private=True)
        mtls = d.auth == "mtls"
        tls: dict[str, Any] = {"root_ca_certificate": host.path("ca.crt"),
                               "listen_certificate": host.path(f"{site.name}.crt"),
                               "listen_private_key": host.path(f"{site.name}.key"),
                               "enable_mtls": mtls}
        config: dict[str, Any] = {
            "mode": "router",
            "listen": {"endpoints": list(site.endpoints)},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}, "delay": 0},
            "transport": {"unicast": {"max_sessions": 2000}, "shared_memory": {"enabled": False},
                          "link": {"protocols": ["tls"], "tls": tls}},
            "adminspace": {"enabled": False},
            "access_control": router_access_control(d, site),
        }
        if upstream is not None:  # a site router: it connects to the coordinator with its own identity
            config["connect"] = {"endpoints": list(upstream.endpoints)}
            if mtls:
                tls["connect_certificate"] = host.path(f"{site.name}.crt")
                tls["connect_private_key"] = host.path(f"{site.name}.key")
        attached = [*site.robots] + ([*d.dispatchers, *d.observers, *(s.name for s in d.routers)]
                                     if upstream is None else [])
        usrpwd: dict[str, Any] = {}
        if not mtls:
            host.add("credentials.txt", "".join(f"{n}:{self.passwords[n]}\n" for n in attached).encode(), private=True)
            usrpwd["dictionary_file"] = host.path("credentials.txt")
            if upstream is not None:
                usrpwd.update(user=site.name, password=self.passwords[site.name])
            config["transport"]["auth"] = {"usrpwd": usrpwd}
        usage = (f"chronofleet coordinator --map MAP --config {self._where(relative)}/{config_name}" if upstream is None
                 else f"chronofleet router --config {self._where(relative)}/{config_name}")
        who = ("the coordinator's router" if upstream is None
               else f"the router of site {site.name}, connected to the coordinator at {', '.join(upstream.endpoints)}")
        host.add(config_name, _json5(config, [f"Zenoh config of {who} (fleet {d.fleet}, auth {d.auth}),",
                                              "written by chronofleet deploy; see deploy/README.md.", "", usage]),
                 private=not mtls)

    # -- clients ------------------------------------------------------------------------------
    def _client(self, relative: str, config_name: str, name: str, site: Site, usage: str,
                lease_ms: int | None = None) -> None:
        d = self.description
        host = self._host(relative)
        tls: dict[str, Any] = {"root_ca_certificate": host.path("ca.crt")}
        link: dict[str, Any] = {"protocols": ["tls"], "tls": tls}
        if lease_ms is not None:
            link["tx"] = {"lease": lease_ms}
        transport: dict[str, Any] = {"link": link, "shared_memory": {"enabled": False}}
        if d.auth == "mtls":
            issued: Issued = self.ca.client_certificate(name)
            host.add(f"{name}.crt", issued.certificate_pem)
            host.add(f"{name}.key", issued.key_pem, private=True)
            tls.update(connect_certificate=host.path(f"{name}.crt"), connect_private_key=host.path(f"{name}.key"),
                       enable_mtls=True)
        else:
            transport["auth"] = {"usrpwd": {"user": name, "password": self.passwords[name]}}
        config = {"mode": "client", "connect": {"endpoints": list(site.endpoints)},
                  "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
                  "transport": transport}
        role = config_name.removesuffix(".json5")
        host.add(config_name, _json5(config, [f"Zenoh config of {role} {name} (fleet {d.fleet}, auth {d.auth}),",
                                              f"connecting to {site.name} at {', '.join(site.endpoints)};",
                                              "written by chronofleet deploy; see deploy/README.md.", "", usage]),
                 private=d.auth != "mtls")

    # -- writing ------------------------------------------------------------------------------
    def write(self) -> None:
        """Write every host folder; secrets (keys, passwords) are readable by their owner only."""
        for host in self.hosts.values():
            host.folder.mkdir(parents=True, exist_ok=True)
            for name, content in host.files.items():
                path = host.folder / name
                path.write_bytes(content)
                os.chmod(path, PRIVATE if name in host.private else 0o644)


def _json5(config: dict[str, Any], header: list[str]) -> bytes:
    """The config as JSON (which is json5), under a comment that says what it is and how to use it."""
    comment = "".join(f"// {line}".rstrip() + "\n" for line in header)
    return (comment + json.dumps(config, indent=2) + "\n").encode()


# -- command line ---------------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("description", metavar="FLEET.yaml",
                        help="the fleet description: fleet, auth (mtls or password), coordinator endpoints, "
                             "robots, dispatchers, observers, routers (deploy/README.md)")
    parser.add_argument("--out", required=True, metavar="DIR", help="write the deployment here (a new folder)")
    parser.add_argument("--install-dir", metavar="DIR",
                        help="the configs name their files under DIR (e.g. /etc/chronofleet), where each host "
                             "folder's files are copied; default: the folders themselves, to run in place")
    parser.add_argument("--days", type=int, default=365, help="certificates are valid this many days (default 365)")


def run_from_args(args: argparse.Namespace) -> int:
    description = read_fleet_description(args.description)
    out = Path(args.out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise DeploymentError(f"--out {out}: exists and is not an empty folder; a new deployment makes a new CA, "
                              "so choose a new folder (or remove the old one)")
    if args.days < 1:
        raise DeploymentError(f"--days must be at least 1, got {args.days}")
    install_dir = Path(args.install_dir) if args.install_dir else None
    if install_dir is not None and not install_dir.is_absolute():
        raise DeploymentError(f"--install-dir {install_dir}: give an absolute path (the configs name files by it)")
    deployment = Deployment(description, out, install_dir, days=args.days)
    try:
        deployment.write()
    except OSError as exc:
        raise DeploymentError(f"--out {out}: cannot write it ({exc.strerror or exc})") from None
    d = description
    print(f"deployment of fleet {d.fleet!r} ({d.auth}) written to {out}: the coordinator, {len(d.routers)} router(s), "
          f"{len(d.robots)} robot(s), {len(d.dispatchers)} dispatcher(s), {len(d.observers)} observer(s)")
    for relative, host in deployment.hosts.items():
        config = next((n for n in host.files if n.endswith(".json5")), None)
        if config is not None and not relative.startswith(("robots/", "dispatchers/", "observers/")):
            print(f"  {relative + '/':<28} {config}")
    print("  robots/<id>/ (one folder per robot), dispatchers/, observers/; ca/ keeps the CA's key: copy it to no host")
    return 0


__all__ = ["Deployment", "DeploymentError", "FleetDescriptionError", "add_arguments", "run_from_args"]
