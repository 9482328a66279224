"""A real pair of sites over each link type on loopback: tcp, reliable udp, and quic (UDP
with TLS, the site certificates and the remote's access control). Each run goes through the
proxy that fits the link (the TCP proxy or the datagram relay), so the test sees that the
traffic really took that link (issue 12)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from common.impairment import parse_profile
from common.impairment.datagram import DatagramProxy
from common.impairment.proxy import ImpairmentProxy
from common.keys import Keys
from common.linked_sites import linked_sites
from common.messages import ColorFrame
from common.node import Node
from common.security.certs import make_certs
from common.zenoh_session import ZenohConfig, open_session
from local_site.robot_client import RobotClient


LINKS = {"tcp": ("tcp", ImpairmentProxy), "udp": ("udp", DatagramProxy), "quic": ("quic", DatagramProxy)}


@pytest.mark.parametrize("link", list(LINKS))
def test_sites_stream_and_command_over_each_link(tmp_path, link):
    scheme, proxy_kind = LINKS[link]
    secure = make_certs(tmp_path / "certs", hosts=("127.0.0.1",)) if link == "quic" else None
    with linked_sites(
        impairment=parse_profile("none"), link=link, secure=secure, remote_args=("--set", "camera_main.fps=5")
    ) as sites:
        assert sites.remote_endpoint.startswith(f"{scheme}/") and isinstance(sites.proxy, proxy_kind)
        with (
            open_session(ZenohConfig(mode="client", connect=(sites.local_endpoint,))) as session,
            Node(session, keys=Keys(), site="local", name="link_test") as node,
        ):
            robot = RobotClient(node)
            colour = node.latest(node.keys.camera_color("main"), ColorFrame)
            assert robot.wait_arm_state(90.0) is not None, "no arm state came over the link"
            assert colour.take(timeout_s=30.0) is not None, "no colour frame came over the link"
            time.sleep(1.5)  # the operator's heartbeats reach the robot
            goal = robot.arm_state.position_rad + np.array([0.2, 0, 0, 0, 0])
            pid, reply = robot.run_program(np.array([0.5]), goal[None, :], timeout_s=3.0)
            assert reply.ok, reply.reason
            end = robot.wait_program(pid, 20.0)
            assert end is not None and end.state == "done", end
            stats = sites.proxy.stats()
    assert sites.stopped_cleanly
    # Both directions crossed the proxy of this link type: commands out, frames and state back.
    assert stats["to_remote"]["bytes"] > 0 and stats["to_local"]["bytes"] > stats["to_remote"]["bytes"]
