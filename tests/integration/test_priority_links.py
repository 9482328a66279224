"""Router to router, one link per priority range: a command never rides behind video (issue 12)."""

from __future__ import annotations

import pytest

from common.impairment import parse_profile
from common.impairment.proxy import ImpairmentProxy
from common.node import wait_for
from common.processes import free_port
from common.zenoh_session import (
    PRIORITY_LINKS,
    UDP_LINK_OPTIONS,
    UDP_OPEN_TIMEOUT_MS,
    ZenohConfig,
    link_endpoint,
    open_session,
    priority_links,
    readdress,
)


@pytest.mark.parametrize(
    ("endpoint", "expected"),
    [
        ("tcp/10.0.0.2:7447", ("tcp/10.0.0.2:7447?prio=1-4", "tcp/10.0.0.2:7447?prio=5-7")),
        (
            "tls/robot.example:7447?so_sndbuf=65536",
            ("tls/robot.example:7447?so_sndbuf=65536;prio=1-4", "tls/robot.example:7447?so_sndbuf=65536;prio=5-7"),
        ),
        ("tcp/[::1]:7447#iface=lo", ("tcp/[::1]:7447?prio=1-4#iface=lo", "tcp/[::1]:7447?prio=5-7#iface=lo")),
        ("tcp/10.0.0.2:7447?prio=1-7", ("tcp/10.0.0.2:7447?prio=1-7",)),  # the caller's own choice stands
        # Streams per priority already, but one congestion window per link: split too.
        (
            f"udp/10.0.0.2:7447?{UDP_LINK_OPTIONS}",
            (f"udp/10.0.0.2:7447?{UDP_LINK_OPTIONS};prio=1-4", f"udp/10.0.0.2:7447?{UDP_LINK_OPTIONS};prio=5-7"),
        ),
        ("quic/10.0.0.2:7447", ("quic/10.0.0.2:7447?prio=1-4", "quic/10.0.0.2:7447?prio=5-7")),
        ("ws/10.0.0.2:7447", ("ws/10.0.0.2:7447",)),  # other links as given
    ],
)
def test_a_stream_endpoint_becomes_one_link_per_priority_range(endpoint: str, expected: tuple[str, ...]) -> None:
    assert priority_links(endpoint) == expected


def test_only_a_router_dials_priority_links() -> None:
    router = ZenohConfig(mode="router", connect=("tcp/10.0.0.2:7447",)).to_zenoh()
    client = ZenohConfig(mode="client", connect=("tcp/127.0.0.1:7448",)).to_zenoh()
    assert "prio=1-4" in router.get_json("connect/endpoints") and "prio=5-7" in router.get_json("connect/endpoints")
    assert "prio" not in client.get_json("connect/endpoints")


def test_a_router_dialling_udp_gives_up_a_stuck_open_sooner() -> None:
    # QUIC retransmits its first packet after 1 s, 2 s, 4 s: an attempt made while the path was
    # down would hold the next one back for up to Zenoh's 10 s default (zenoh_session.UDP_OPEN_TIMEOUT_MS).
    udp = ZenohConfig(mode="router", connect=(link_endpoint("tcp/10.0.0.2:7447", "udp"),)).to_zenoh()
    tcp = ZenohConfig(mode="router", connect=("tcp/10.0.0.2:7447",)).to_zenoh()
    assert udp.get_json("transport/unicast/open_timeout") == str(UDP_OPEN_TIMEOUT_MS)
    assert tcp.get_json("transport/unicast/open_timeout") == "10000"  # Zenoh's default: TCP fails at once


def test_two_routers_hold_one_connection_per_priority_range_through_the_link() -> None:
    port = free_port()
    with (
        open_session(ZenohConfig(mode="router", listen=(f"tcp/127.0.0.1:{port}",))),
        ImpairmentProxy(listen=("127.0.0.1", 0), upstream=("127.0.0.1", port), profile=parse_profile("none")) as proxy,
        open_session(ZenohConfig(mode="router", connect=(proxy.endpoint,))),
    ):
        assert proxy.wait_connections(len(PRIORITY_LINKS), timeout_s=10.0)
        assert not wait_for(lambda: proxy.active_connections != len(PRIORITY_LINKS), 1.0)  # and they stay


@pytest.mark.parametrize(
    ("endpoint", "link", "secure", "expected"),
    [
        ("tcp/10.0.0.2:7447", None, False, "tcp/10.0.0.2:7447"),
        ("tcp/10.0.0.2:7447", None, True, "tls/10.0.0.2:7447"),
        ("tcp/10.0.0.2:7447", "udp", False, f"udp/10.0.0.2:7447?{UDP_LINK_OPTIONS}"),
        ("tcp/10.0.0.2:7447", "udp", True, f"quic/10.0.0.2:7447?{UDP_LINK_OPTIONS}"),
        ("tcp/10.0.0.2:7447", "quic", True, f"quic/10.0.0.2:7447?{UDP_LINK_OPTIONS}"),
        ("udp/10.0.0.2:7447", None, False, f"udp/10.0.0.2:7447?{UDP_LINK_OPTIONS}"),  # a bare udp/ is made reliable
        (f"udp/[::1]:7447?{UDP_LINK_OPTIONS};prio=1-7#iface=lo", "tcp", False, "tcp/[::1]:7447?prio=1-7#iface=lo"),
        ("tls/robot:7447", None, False, "tls/robot:7447"),  # TLS from the user's own Zenoh file: as given
        (
            "udp/robot:7447?mixed_rel=1",
            None,
            False,
            f"udp/robot:7447?{UDP_LINK_OPTIONS}",
        ),  # never datagrams (zenoh_session)
    ],
)
def test_the_link_between_the_sites_from_the_flag_or_the_scheme(endpoint, link, secure, expected) -> None:
    assert link_endpoint(endpoint, link, secure=secure) == expected
    assert link_endpoint(expected, link, secure=secure) == expected  # once is enough


@pytest.mark.parametrize(
    ("endpoint", "link", "secure", "why"),
    [
        ("tcp/10.0.0.2:7447", "quic", False, "needs the site certificates"),
        ("tcp/10.0.0.2:7447", "sctp", False, "--link must be one of"),
        ("ws/10.0.0.2:7447", None, False, "tcp/, tls/, udp/ or quic/"),
        ("tcp/10.0.0.2", None, False, "expected an endpoint like"),
    ],
)
def test_a_link_that_cannot_be_says_why(endpoint, link, secure, why) -> None:
    with pytest.raises(ValueError, match=why):
        link_endpoint(endpoint, link, secure=secure)


def test_readdress_keeps_scheme_and_options() -> None:
    assert (
        readdress(f"quic/10.0.0.2:7447?{UDP_LINK_OPTIONS}#iface=eth0", "127.0.0.1", 9)
        == f"quic/127.0.0.1:9?{UDP_LINK_OPTIONS}#iface=eth0"
    )
