"""Zenoh settings for TLS with mutual authentication between the sites' routers.

The remote router listens on TLS for the other site (and monitors) and on a loopback
plain-TCP endpoint for its own services; access control applies per identity
(``common.security.acl``). The local router connects over TLS with the local identity, or
listens with it for a robot that dials out; a relay listens with its own. Every side checks
the peer's certificate against the farside CA (``enable_mtls``), and the side that dials
checks the name of the router it dialled.
"""

from __future__ import annotations

import json
from pathlib import Path

from common.keys import Keys
from common.security.acl import peers_acl, remote_acl
from common.security.certs import CertDir
from common.zenoh_session import TCP_SNDBUF_BYTES

TLS = "transport/link/tls"


def _tls(certs: CertDir, identity: str, *, sides: tuple[str, ...]) -> dict[str, object]:
    """TLS settings presenting ``identity`` on the ``sides`` ("listen", "connect") of links."""
    ident = certs.identity(identity)
    settings: dict[str, object] = {"root_ca_certificate": str(certs.ca_certificate.resolve())}
    for side in sides:
        settings[f"{side}_certificate"] = str(ident.certificate.resolve())
        settings[f"{side}_private_key"] = str(ident.private_key.resolve())
    return {
        **settings,
        "enable_mtls": True,
        "verify_name_on_connect": True,
        "so_sndbuf": TCP_SNDBUF_BYTES,  # the same small send buffer as plain TCP (zenoh_session)
    }


# A site router presents its identity on both sides: it listens (dial-in to the robot, or a
# robot dialling out to the operator) or dials (the operator, a robot dialling out, either to
# a relay), and the other side checks the name and the CA either way.
ROUTER_SIDES = ("listen", "connect")


def remote_router_settings(certs: CertDir, keys: Keys) -> dict[str, object]:
    """``ZenohConfig.extra`` for the remote router: its TLS identity, mTLS, the ACL."""
    return {TLS: _tls(certs, "remote", sides=ROUTER_SIDES), "access_control": remote_acl(keys)}


def local_router_settings(certs: CertDir) -> dict[str, object]:
    """``ZenohConfig.extra`` for the local router: the local identity, mTLS, and access control
    that admits only the robot (or the relay that forwards for it) and its own services."""
    return {TLS: _tls(certs, "local", sides=ROUTER_SIDES), "access_control": peers_acl(("remote", "relay"))}


def relay_router_settings(certs: CertDir) -> dict[str, object]:
    """``ZenohConfig.extra`` for ``farside relay --secure``: the relay identity and access
    control admitting the two sites only."""
    return {TLS: _tls(certs, "relay", sides=("listen",)), "access_control": peers_acl(("remote", "local"))}


def client_settings(certs: CertDir, identity: str) -> dict[str, object]:
    """``ZenohConfig.extra`` for a client dialling the remote router as ``identity`` (e.g. monitor)."""
    return {TLS: _tls(certs, identity, sides=("connect",))}


def write_configs(certs: CertDir, keys: Keys) -> list[Path]:
    """Write Zenoh JSON5 fragments next to the certificates, for zenohd or other clients."""
    out = []
    for name, settings in (
        ("remote_router", remote_router_settings(certs, keys)),
        ("local_router", local_router_settings(certs)),
        ("monitor_client", client_settings(certs, "monitor")),
        ("relay_router", relay_router_settings(certs)),
    ):
        path = certs.path / f"{name}.json5"
        path.write_text(
            f"// farside {name.replace('_', ' ')}: TLS with mutual authentication\n"
            + json.dumps(_nest(settings), indent=2)
            + "\n"
        )
        out.append(path)
    return out


def _nest(settings: dict[str, object]) -> dict[str, object]:
    """{"a/b/c": v} -> {"a": {"b": {"c": v}}}: the shape of a Zenoh config file."""
    tree: dict[str, object] = {}
    for path, value in settings.items():
        node = tree
        *parents, leaf = path.split("/")
        for p in parents:
            node = node.setdefault(p, {})  # type: ignore[assignment]
        node[leaf] = value
    return tree
