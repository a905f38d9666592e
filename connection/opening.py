"""Open a Zenoh session, or say in one line why it could not be opened and what to check.

A refused session is the first thing a misconfigured robot meets, and Zenoh says little about
it: whether nothing listens at the endpoint, the password is wrong or the certificate comes
from another CA, the client gets the same ``Unable to connect to any of [...]``.  The listening
side knows more and logs it (``--zenoh-log refusals`` there, :mod:`chronofleet.connection.zenoh_log`).  So the
line :func:`open_session` raises is built from what the client can tell by itself:

* whether anything accepts TCP connections at the endpoint at all (one plain connect, to that
  endpoint only): nothing there is a router not started or a wrong address, not a refusal;
* who it tried to be: the user of ``transport/auth/usrpwd`` and the common name (and issuer)
  of ``transport/link/tls/connect_certificate``;
* the mistakes its own config shows: a certificate that is never presented because
  ``enable_mtls`` is not true (the deploy guide's old robot.json5 locked every robot out that
  way), no CA to check the router with, a ``tcp/`` endpoint where the router may want ``tls/``.
"""

from __future__ import annotations

import re
import socket
from pathlib import Path

import zenoh

from chronofleet.connection.config import config_value, endpoints_of


class SessionError(Exception):
    """A session that could not be configured or opened: one line saying why and what to check."""


_RUST_LOCATION = re.compile(r"\s+at \S+\.rs:\d+\.?")
_WRAPPED_MESSAGE = re.compile(r'msg: "(.*?)"')
PROBE_TIMEOUT_S = 2.0


def zenoh_reason(exc: zenoh.ZError) -> str:
    """A Zenoh error's text without the Rust source locations it carries (``at .../tcp.rs:61``).

    A configuration error wraps its message in Rust debug output (``Json5Err(Message { msg: "..."
    ...})``): only the message is kept.
    """
    text = _RUST_LOCATION.sub("", str(exc))
    wrapped = _WRAPPED_MESSAGE.search(text)
    return (wrapped.group(1) if wrapped else text).strip().rstrip(".!").strip()


def open_session(config: zenoh.Config) -> zenoh.Session:
    """``zenoh.open(config)``, raising :class:`SessionError` with the reason in one line."""
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        raise open_failure(config, exc) from None


def open_failure(config: zenoh.Config, exc: zenoh.ZError) -> SessionError:
    """Why ``zenoh.open(config)`` failed, naming the endpoints, the identity and what to check."""
    mode = config_value(config, "mode") or "peer"
    reason = zenoh_reason(exc)
    if mode == "client":
        return _client_failure(config, reason)
    endpoints = endpoints_of(config, "listen/endpoints", mode)
    where = ", ".join(endpoints) or "the configured endpoints"
    if "Address already in use" in reason:
        return SessionError(f"cannot listen on {where}: the address is already in use (another coordinator or "
                            f"Zenoh router?); choose another endpoint with --listen{_next_port(endpoints)}")
    return SessionError(f"cannot listen on {where}: {reason}; choose another endpoint with --listen")


def _client_failure(config: zenoh.Config, reason: str) -> SessionError:
    endpoints = endpoints_of(config, "connect/endpoints", "client")
    where = ", ".join(endpoints) or "(no --connect endpoint)"
    generic = reason.startswith("Unable to connect")
    answering = [e for e in endpoints if accepts_connections(e)]
    if not answering:
        why = " (nothing accepts connections there)" if generic else f" ({reason})"
        return SessionError(f"cannot reach a Zenoh router at {where}{why}; start the coordinator (or a router) "
                            "there, or name another endpoint with --connect or in the --config file")
    checks = "; ".join(what_to_check(config, answering))
    why = "" if generic else f" ({reason})"
    return SessionError(f"the Zenoh router at {', '.join(answering)} refused the session of {identity(config)}{why}: "
                        f"{checks}; the router logs the reason when started with --zenoh-log refusals")


def identity(config: zenoh.Config) -> str:
    """Who a client config says it is: ``user r1``, ``certificate CN r1 (issued by fleet CA)``."""
    parts = []
    user = config_value(config, "transport/auth/usrpwd/user")
    if user:
        parts.append(f"user {user}")
    certificate = config_value(config, "transport/link/tls/connect_certificate")
    if certificate:
        parts.append(_certificate_identity(certificate))
    return " and ".join(parts) or "an anonymous client (no user/password, no client certificate)"


def _certificate_identity(path: str) -> str:
    names = certificate_names(path)
    if names is None:
        return f"certificate {path} (unreadable)"
    subject, issuer = names
    return f"certificate CN {subject} (issued by {issuer})"


def certificate_names(path: str) -> tuple[str, str] | None:
    """The subject's and the issuer's common names of a PEM certificate, or None if unreadable."""
    try:
        from cryptography import x509
        from cryptography.x509.oid import NameOID

        cert = x509.load_pem_x509_certificate(Path(path).read_bytes())
    except (OSError, ValueError, ImportError):
        return None

    def common_name(name) -> str:
        found = name.get_attributes_for_oid(NameOID.COMMON_NAME)
        return str(found[0].value) if found else name.rfc4514_string()

    return common_name(cert.subject), common_name(cert.issuer)


def what_to_check(config: zenoh.Config, endpoints: list[str]) -> list[str]:
    """The likely causes a client config shows for a router that answers but refuses it."""
    tls = "transport/link/tls/"
    checks: list[str] = []
    user = config_value(config, "transport/auth/usrpwd/user")
    if user:
        checks.append(f"check user {user}'s password and that {user} is in the router's dictionary_file")
    if any(e.startswith("tcp/") for e in endpoints):
        checks.append("if the router listens with TLS, the endpoint must start with tls/, not tcp/")
    if any(e.startswith(("tls/", "quic/")) for e in endpoints):
        certificate = config_value(config, tls + "connect_certificate")
        if not config_value(config, tls + "root_ca_certificate"):
            checks.append(f"no {tls}root_ca_certificate: give the fleet CA that issued the router's certificate")
        if not certificate and not user:
            checks.append(f"no client certificate ({tls}connect_certificate and connect_private_key): "
                          "a router with mutual TLS refuses the session")
        elif certificate and config_value(config, tls + "enable_mtls") is not True:
            checks.append(f"{tls}enable_mtls is not true, so the client certificate is never presented")
        elif certificate:
            checks.append("check that the router trusts the CA that issued this certificate and that "
                          "the router's certificate names the endpoint's host")
    if not user and not config_value(config, tls + "connect_certificate"):
        checks.append("the router may require a user/password or a certificate: pass the --config file "
                      "made for this session (chronofleet deploy)")
    return checks


def accepts_connections(endpoint: str) -> bool:
    """Whether a TCP connection to a ``tcp/`` or ``tls/`` endpoint's address succeeds.

    Other protocols are not probed and count as answering, so the refusal is explained rather
    than taken for an absent router.
    """
    found = re.fullmatch(r"(tcp|tls)/\[?([^\]]+?)\]?:(\d+)(?:[#?].*)?", endpoint)
    if found is None:
        return True
    try:
        with socket.create_connection((found.group(2), int(found.group(3))), timeout=PROBE_TIMEOUT_S):
            return True
    except OSError:
        return False


def _next_port(endpoints: list[str]) -> str:
    """An example for the hint: the first endpoint with the next port (``, e.g. tcp/host:7448``)."""
    found = re.fullmatch(r"(\w+/.+:)(\d+)", endpoints[0]) if endpoints else None
    return f", e.g. --listen {found.group(1)}{int(found.group(2)) + 1}" if found else ""
