"""What ``--secure DIR`` changes for a site: TLS on the link between the sites, the
routers' TLS identities, and the remote router's access control."""

from __future__ import annotations

import ipaddress
from pathlib import Path

from common.keys import Keys
from common.security.certs import IDENTITIES, CertDir, make_certs
from common.security.zenoh_tls import local_router_settings, remote_router_settings, write_configs

_LINK_SCHEMES = ("tcp/", "tls/")


def tls_endpoint(endpoint: str) -> str:
    """The TLS form of a link endpoint (``tcp/H:P`` -> ``tls/H:P``); other schemes are refused."""
    if not endpoint.startswith(_LINK_SCHEMES):
        raise ValueError(f"--secure needs tcp/ or tls/ endpoints between the sites, not {endpoint!r}")
    return "tls/" + endpoint.split("/", 1)[1]


def beyond_loopback(endpoints: tuple[str, ...]) -> tuple[str, ...]:
    """The listen endpoints (any link scheme) that other hosts can reach: not on loopback."""
    return tuple(e for e in endpoints if not _is_loopback(e))


def _is_loopback(endpoint: str) -> bool:
    address = endpoint.split("/", 1)[-1].split("?", 1)[0].split("#", 1)[0]  # tcp/HOST:PORT?opts#cfg
    host = address.rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback  # all of 127.0.0.0/8 and ::1
    except ValueError:
        return False  # a name or an interface: assume it reaches the network


def host_port(endpoint: str) -> str:
    """``HOST:PORT`` of a ``tcp/`` or ``tls/`` endpoint (for the impairment proxy, which relays bytes)."""
    return endpoint.split("/", 1)[1] if endpoint.startswith(_LINK_SCHEMES) else endpoint


def router_settings(site: str, certs: CertDir, keys: Keys) -> dict[str, object]:
    """``ZenohConfig.extra`` of a site's router in secure mode."""
    return remote_router_settings(certs, keys) if site == "remote" else local_router_settings(certs)


def make_secure_dir(
    directory: Path,
    *,
    keys: Keys,
    hosts: tuple[str, ...] = (),
    console_hosts: tuple[str, ...] = (),
    force: bool = False,
) -> list[Path]:
    """``farside certs DIR``: the CA, the identities and the Zenoh config fragments; the files written."""
    if (directory / "ca.pem").exists() and not force:
        raise ValueError(
            f"{directory} already holds certificates; use --force to replace them (every site then needs the new ones)"
        )
    certs = make_certs(directory, hosts=hosts, console_hosts=console_hosts)
    written = [certs.ca_certificate, directory / "ca.key"]
    for name in IDENTITIES:
        ident = certs.identity(name)
        written += [ident.certificate, ident.private_key]
    return written + write_configs(certs, keys)
