"""The impairment proxy that fits a link: the TCP proxy for ``tcp/``/``tls/``, the datagram
relay for ``udp/``/``quic/`` (the proxies relay bytes or datagrams, TLS passes through)."""

from __future__ import annotations

from common.impairment.datagram import DatagramProxy
from common.impairment.profile import ImpairmentProfile
from common.impairment.proxy import ImpairmentProxy, parse_hostport
from common.zenoh_session import link_of, readdress, split_endpoint

LinkProxy = ImpairmentProxy | DatagramProxy


def link_proxy(upstream: str, *, listen: tuple[str, int], profile: ImpairmentProfile) -> LinkProxy:
    """A proxy (not started) on ``listen`` in front of the router at endpoint ``upstream``."""
    _scheme, host, port, _tail = split_endpoint(upstream)
    target = parse_hostport(f"{host}:{port}")
    kind = DatagramProxy if link_of(upstream) == "udp" else ImpairmentProxy
    return kind(listen=listen, upstream=target, profile=profile)


def through(proxy: LinkProxy, endpoint: str) -> str:
    """``endpoint`` (scheme and options kept) addressed to ``proxy`` instead, as a router dials it."""
    host = {"": "127.0.0.1", "0.0.0.0": "127.0.0.1", "::": "::1"}.get(proxy.listen[0], proxy.listen[0])
    return readdress(endpoint, f"[{host}]" if ":" in host else host, proxy.port)
