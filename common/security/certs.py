"""``farside certs DIR``: a small certificate authority and one certificate per identity.

Identities are certificate common names, which the routers' access control matches
(``common.security.acl``): the remote site, the local site, a monitoring identity that may
only read, and the relay both sites may dial. Keys are ECDSA P-256 in PKCS#8 PEM (what rustls, under
Zenoh's TLS, accepts), made with the ``cryptography`` package.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

# identity name -> certificate common name
IDENTITIES = {
    "remote": "farside-remote",
    "local": "farside-local",
    "monitor": "farside-monitor",
    "console": "farside-console",  # the console's HTTPS server certificate; no Zenoh rights
    "relay": "farside-relay",  # `farside relay --secure`: forwards between the two sites only
}
CA_NAME = "farside-ca"
DEFAULT_HOSTS = ("localhost", "127.0.0.1")  # the remote router's names for one-host runs
VALID_DAYS = 365


@dataclass(frozen=True)
class Identity:
    """Where one identity's certificate and key live."""

    name: str
    certificate: Path
    private_key: Path

    @property
    def common_name(self) -> str:
        return IDENTITIES[self.name]


@dataclass(frozen=True)
class CertDir:
    """A directory made by ``farside certs`` (on a host: the CA certificate and that host's
    identity only); a missing file is a ValueError naming it."""

    path: Path

    def __post_init__(self) -> None:
        _require_file(self.ca_certificate, self.path)

    @property
    def ca_certificate(self) -> Path:
        return self.path / "ca.pem"

    def identity(self, name: str) -> Identity:
        if name not in IDENTITIES:
            raise ValueError(f"identity must be one of {sorted(IDENTITIES)}, not {name!r}")
        ident = Identity(name, self.path / f"{name}.pem", self.path / f"{name}.key")
        _require_file(ident.certificate, self.path)
        _require_file(ident.private_key, self.path)
        return ident


def _require_file(path: Path, directory: Path) -> None:
    if not path.is_file():
        raise ValueError(
            f"{path} is missing: make the certificates with `farside certs {directory}` "
            "and copy the CA certificate and this host's identity there"
        )


def _name(common_name: str) -> x509.Name:
    return x509.Name(
        [x509.NameAttribute(NameOID.ORGANIZATION_NAME, "farside"), x509.NameAttribute(NameOID.COMMON_NAME, common_name)]
    )


def _san(hosts: tuple[str, ...]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    return x509.SubjectAlternativeName(names)


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    data = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)  # private keys: owner only
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _sign(
    subject: x509.Name,
    public_key: ec.EllipticCurvePublicKey,
    issuer: x509.Name,
    issuer_key: ec.EllipticCurvePrivateKey,
    *,
    ca: bool,
    hosts: tuple[str, ...] = (),
    server_only: bool = False,
) -> x509.Certificate:
    now = datetime.datetime.now(datetime.timezone.utc)
    builder = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(issuer)
        .public_key(public_key)
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))  # tolerate small clock skew between hosts
        .not_valid_after(now + datetime.timedelta(days=VALID_DAYS))
        .add_extension(x509.BasicConstraints(ca=ca, path_length=0 if ca else None), critical=True)
    )
    if ca:
        builder = builder.add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=True,
                crl_sign=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
    else:
        # Every site is a TLS server or client depending on which side connects: allow both.
        # The console only ever serves browsers: it cannot log in to a router as a client.
        usages = (
            [ExtendedKeyUsageOID.SERVER_AUTH]
            if server_only
            else [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
        )
        builder = builder.add_extension(x509.ExtendedKeyUsage(usages), critical=False)
        builder = builder.add_extension(_san(hosts), critical=False)
    return builder.sign(issuer_key, hashes.SHA256())


def make_certs(
    directory: Path, *, hosts: tuple[str, ...] = (), console_hosts: tuple[str, ...] = (), ca_name: str = CA_NAME
) -> CertDir:
    """Write a new CA and a certificate + key per identity into ``directory``.

    ``hosts`` are the names or addresses the local site uses to reach the remote router
    (its TLS name is checked against them), added to localhost and 127.0.0.1;
    ``console_hosts`` those the operator's browsers use to reach the console.
    """
    directory.mkdir(parents=True, exist_ok=True)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_cert = _sign(_name(ca_name), ca_key.public_key(), _name(ca_name), ca_key, ca=True)
    (directory / "ca.pem").write_bytes(ca_cert.public_bytes(serialization.Encoding.PEM))
    _write_key(directory / "ca.key", ca_key)  # kept to issue more identities; keep it off the robot
    all_hosts = tuple(dict.fromkeys((*DEFAULT_HOSTS, *hosts)))
    console = tuple(dict.fromkeys((*DEFAULT_HOSTS, *console_hosts)))
    for name, common_name in IDENTITIES.items():
        key = ec.generate_private_key(ec.SECP256R1())
        cert = _sign(
            _name(common_name),
            key.public_key(),
            ca_cert.subject,
            ca_key,
            ca=False,
            hosts=console if name == "console" else all_hosts,
            server_only=name == "console",
        )
        (directory / f"{name}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        _write_key(directory / f"{name}.key", key)
    return CertDir(directory)


def host_names(certificate: Path) -> tuple[str, ...]:
    """The DNS names and addresses a certificate is valid for (its subject alternative names)."""
    cert = x509.load_pem_x509_certificate(certificate.read_bytes())
    names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    return (*names.get_values_for_type(x509.DNSName), *(str(a) for a in names.get_values_for_type(x509.IPAddress)))
