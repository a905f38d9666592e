"""A certificate authority and one certificate per session, made with ``cryptography``.

For a test deployment or a first site: ``chronofleet deploy`` makes a fresh CA and signs every
router's and every client's certificate with it.  A site with its own PKI can replace the
files (same names) with certificates from it; the configs only name paths.

What the certificates say, and why:

* keys are ECDSA P-256 (small, fast handshakes, accepted by rustls, which Zenoh uses);
* the common name (CN) is the session's name: Zenoh's access control matches
  ``cert_common_names`` against it, so the CN *is* the identity a robot gets;
* routers' certificates carry their endpoints' hosts as subject alternative names (rustls
  checks the name a client connected to against those, not against the CN) and may serve and
  connect (a site router is a TLS client of the coordinator);
* clients' certificates may only be used by clients (extended key usage ``clientAuth``).
"""

from __future__ import annotations

import datetime
import ipaddress
from dataclasses import dataclass

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

BACKDATE = datetime.timedelta(minutes=5)
"""Certificates start a little in the past, so a host whose clock is slightly behind accepts them."""


@dataclass(frozen=True)
class Issued:
    """A certificate and its private key, as PEM bytes ready to write."""

    certificate_pem: bytes
    key_pem: bytes


class CertificateAuthority:
    """A self-signed CA that signs the fleet's certificates."""

    def __init__(self, name: str, days: int = 365):
        self.days = days
        self._key = ec.generate_private_key(ec.SECP256R1())
        subject = _name(name)
        now = _now()
        self._certificate = (
            x509.CertificateBuilder().subject_name(subject).issuer_name(subject)
            .public_key(self._key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - BACKDATE).not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(self._key.public_key()), critical=False)
            .sign(self._key, hashes.SHA256()))

    @property
    def issued(self) -> Issued:
        """The CA's own certificate and key (the key stays with whoever issues certificates)."""
        return Issued(self._certificate.public_bytes(serialization.Encoding.PEM), _key_pem(self._key))

    def router_certificate(self, name: str, hosts: tuple[str, ...]) -> Issued:
        """For a router: valid for ``hosts`` (DNS names or IP addresses), to serve and to connect."""
        return self._sign(name, hosts, [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH])

    def client_certificate(self, name: str) -> Issued:
        """For a robot, a dispatcher or an observer: a client identity, CN = ``name``."""
        return self._sign(name, (), [ExtendedKeyUsageOID.CLIENT_AUTH])

    def _sign(self, name: str, hosts: tuple[str, ...], usages: list) -> Issued:
        key = ec.generate_private_key(ec.SECP256R1())
        now = _now()
        builder = (
            x509.CertificateBuilder().subject_name(_name(name)).issuer_name(self._certificate.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - BACKDATE).not_valid_after(now + datetime.timedelta(days=self.days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(self._key.public_key()), critical=False))
        if hosts:
            builder = builder.add_extension(x509.SubjectAlternativeName([_alt_name(h) for h in hosts]), critical=False)
        certificate = builder.sign(self._key, hashes.SHA256())
        return Issued(certificate.public_bytes(serialization.Encoding.PEM), _key_pem(key))


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _alt_name(host: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _now() -> datetime.datetime:
    return datetime.datetime.now(datetime.timezone.utc)
