"""Zenoh settings for TLS with mutual authentication between the sites' routers.

The remote router listens on TLS for the other site (and monitors) and on a loopback
plain-TCP endpoint for its own services; access control applies per identity
(``common.security.acl``). The local router connects over TLS with the local identity.
Both check the peer's certificate against the farside CA (``enable_mtls``), and the
local router checks the remote's name against the endpoint it dialled.
"""

from __future__ import annotations

import json
from pathlib import Path

from common.keys import Keys
from common.security.acl import remote_acl
from common.security.certs import CertDir
from common.zenoh_session import TCP_SNDBUF_BYTES

TLS = "transport/link/tls"


def _tls(certs: CertDir, identity: str, *, side: str) -> dict[str, object]:
    """TLS settings presenting ``identity`` on the ``side`` ("listen" or "connect") of links."""
    ident = certs.identity(identity)
    return {
        "root_ca_certificate": str(certs.ca_certificate.resolve()),
        f"{side}_certificate": str(ident.certificate.resolve()),
        f"{side}_private_key": str(ident.private_key.resolve()),
        "enable_mtls": True,
        "verify_name_on_connect": True,
        "so_sndbuf": TCP_SNDBUF_BYTES,  # the same small send buffer as plain TCP (zenoh_session)
    }


def remote_router_settings(certs: CertDir, keys: Keys) -> dict[str, object]:
    """``ZenohConfig.extra`` for the remote router: its TLS identity, mTLS, the ACL."""
    return {TLS: _tls(certs, "remote", side="listen"), "access_control": remote_acl(keys)}


def local_router_settings(certs: CertDir) -> dict[str, object]:
    """``ZenohConfig.extra`` for the local router: connects with the local identity."""
    return {TLS: _tls(certs, "local", side="connect")}


def client_settings(certs: CertDir, identity: str) -> dict[str, object]:
    """``ZenohConfig.extra`` for a client dialling the remote router as ``identity`` (e.g. monitor)."""
    return {TLS: _tls(certs, identity, side="connect")}


def write_configs(certs: CertDir, keys: Keys) -> list[Path]:
    """Write Zenoh JSON5 fragments next to the certificates, for zenohd or other clients."""
    out = []
    for name, settings in (
        ("remote_router", remote_router_settings(certs, keys)),
        ("local_router", local_router_settings(certs)),
        ("monitor_client", client_settings(certs, "monitor")),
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
