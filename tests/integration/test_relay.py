"""``farside relay``: a plain router both sites dial (issue 12). The lab test
(tests/integration/test_lab_netns.py) runs the real sites through it; here, the router and its refusals."""

from __future__ import annotations

import subprocess
import threading
from pathlib import Path

import pytest

from common.node import wait_for
from common.processes import free_port
from common.relay import RelayConfig, run_relay
from common.zenoh_session import UDP_LINK_OPTIONS, ZenohConfig, open_session
from tests.sites import farside


def test_a_plain_relay_beyond_loopback_is_refused_without_insecure():
    out = subprocess.run(farside("relay", "--listen", "tcp/0.0.0.0:0"), capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "refusing to listen on tcp/0.0.0.0:0" in out.stderr


def test_the_relay_refuses_what_it_cannot_be():
    with pytest.raises(ValueError, match="at least one --listen"):
        RelayConfig(listen=())
    with pytest.raises(ValueError, match="needs the site certificates"):
        RelayConfig(listen=("tcp/127.0.0.1:7447",), link="quic")  # UDP with TLS: only with --secure
    with pytest.raises(ValueError, match="is missing"):
        RelayConfig(listen=("tcp/127.0.0.1:7447",), secure=Path("/nonexistent")).zenoh()
    assert RelayConfig(listen=("tcp/127.0.0.1:7447",), link="udp").zenoh().listen == (
        f"udp/127.0.0.1:7447?{UDP_LINK_OPTIONS}",
    )


@pytest.mark.parametrize("link", ["tcp", "udp"])
def test_two_site_routers_that_both_dial_the_relay_reach_each_other(link):
    relay_ep = RelayConfig(listen=(f"tcp/127.0.0.1:{free_port()}",), link=link).zenoh().listen[0]
    stop = threading.Event()
    relay = threading.Thread(target=run_relay, args=(RelayConfig(listen=(relay_ep,)), stop), daemon=True)
    relay.start()
    try:
        with (
            open_session(
                ZenohConfig(mode="router", connect=(relay_ep,), listen=(f"tcp/127.0.0.1:{free_port()}",))
            ) as robot,
            open_session(
                ZenohConfig(mode="router", connect=(relay_ep,), listen=(f"tcp/127.0.0.1:{free_port()}",))
            ) as operator,
        ):
            got: list[bytes] = []
            robot.declare_subscriber("farside/relay_test", lambda s: got.append(s.payload.to_bytes()))
            assert wait_for(lambda: (operator.put("farside/relay_test", b"hello"), bool(got))[1], 15.0, period_s=0.2)
    finally:
        stop.set()
        relay.join(10.0)
    assert not relay.is_alive()
