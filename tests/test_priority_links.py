"""Router to router, one link per priority range: a command never rides behind video (issue 12)."""

from __future__ import annotations

import pytest

from common.impairment import parse_profile
from common.impairment.proxy import ImpairmentProxy
from common.node import wait_for
from common.processes import free_port
from common.zenoh_session import PRIORITY_LINKS, UDP_LINK_OPTIONS, ZenohConfig, open_session, priority_links


@pytest.mark.parametrize(("endpoint", "expected"), [
    ("tcp/10.0.0.2:7447", ("tcp/10.0.0.2:7447?prio=1-4", "tcp/10.0.0.2:7447?prio=5-7")),
    ("tls/robot.example:7447?so_sndbuf=65536", ("tls/robot.example:7447?so_sndbuf=65536;prio=1-4",
                                                "tls/robot.example:7447?so_sndbuf=65536;prio=5-7")),
    ("tcp/[::1]:7447#iface=lo", ("tcp/[::1]:7447?prio=1-4#iface=lo", "tcp/[::1]:7447?prio=5-7#iface=lo")),
    ("tcp/10.0.0.2:7447?prio=1-7", ("tcp/10.0.0.2:7447?prio=1-7",)),  # the caller's own choice stands
    # Streams per priority already, but one congestion window per link: split too.
    (f"udp/10.0.0.2:7447?{UDP_LINK_OPTIONS}", (f"udp/10.0.0.2:7447?{UDP_LINK_OPTIONS};prio=1-4",
                                               f"udp/10.0.0.2:7447?{UDP_LINK_OPTIONS};prio=5-7")),
    ("quic/10.0.0.2:7447", ("quic/10.0.0.2:7447?prio=1-4", "quic/10.0.0.2:7447?prio=5-7")),
    ("ws/10.0.0.2:7447", ("ws/10.0.0.2:7447",)),  # other links as given
])
def test_a_stream_endpoint_becomes_one_link_per_priority_range(endpoint: str, expected: tuple[str, ...]) -> None:
    assert priority_links(endpoint) == expected


def test_only_a_router_dials_priority_links() -> None:
    router = ZenohConfig(mode="router", connect=("tcp/10.0.0.2:7447",)).to_zenoh()
    client = ZenohConfig(mode="client", connect=("tcp/127.0.0.1:7448",)).to_zenoh()
    assert "prio=1-4" in router.get_json("connect/endpoints") and "prio=5-7" in router.get_json("connect/endpoints")
    assert "prio" not in client.get_json("connect/endpoints")


def test_two_routers_hold_one_connection_per_priority_range_through_the_link() -> None:
    port = free_port()
    with open_session(ZenohConfig(mode="router", listen=(f"tcp/127.0.0.1:{port}",))), \
            ImpairmentProxy(listen=("127.0.0.1", 0), upstream=("127.0.0.1", port), profile=parse_profile("none")) as proxy, \
            open_session(ZenohConfig(mode="router", connect=(proxy.endpoint,))):
        assert proxy.wait_connections(len(PRIORITY_LINKS), timeout_s=10.0)
        assert not wait_for(lambda: proxy.active_connections != len(PRIORITY_LINKS), 1.0)  # and they stay
