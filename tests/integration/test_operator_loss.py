"""The operator disappears (the local site is killed): the remote arm holds, the base stops."""

from __future__ import annotations

import signal
import time

import numpy as np

from common.keys import Keys
from common.messages import ServiceHealth
from common.node import Node, wait_for
from common.zenoh_session import ZenohConfig, open_session
from local_site.robot_client import RobotClient
from tests.sites import start_sites, stop_process


def test_killing_the_local_site_makes_the_arm_hold_and_the_base_stop():
    remote_ep, _local_ep, procs = start_sites(local=True)
    try:
        # Watch from the robot's side: this client sits on the remote router.
        with (
            open_session(ZenohConfig(mode="client", connect=(remote_ep,))) as session,
            Node(session, keys=Keys(), site="remote", name="test_watch") as node,
        ):
            robot = RobotClient(node)
            alive: set[str] = set()
            node.watch_liveliness(
                node.keys.alive_pattern("local"), lambda k, up: (alive.add if up else alive.discard)(k)
            )
            driver: dict[str, float] = {}
            node.subscribe(node.keys.health("remote", "driver"), ServiceHealth, lambda h: driver.update(h.stats))
            assert wait_for(lambda: robot.arm_state is not None and robot.odom is not None and alive, 60.0)
            assert wait_for(lambda: driver.get("operator_services", 0) >= 1, 10.0), driver
            time.sleep(1.0)  # heartbeats flowing
            goal = robot.arm_state.position_rad + np.array([0.8, 0, 0, 0, 0])
            pid, reply = robot.run_program(np.array([4.0]), goal[None, :])
            assert reply.ok, reply.reason
            t0 = time.monotonic()
            while time.monotonic() - t0 < 1.0:  # the base moving too, commanded from this side
                robot.cmd_vel(-0.2, 0.0, 0.0)
                time.sleep(0.03)
            procs["local"].send_signal(signal.SIGKILL)  # the operator's site dies at once
            killed = time.monotonic()
            assert wait_for(lambda: robot.arm_state.mode == "paused", 1.0)  # holding at once
            held_after_s = time.monotonic() - killed
            status = robot.wait_program(pid, 6.0)  # then, gone beyond the grace period: aborted
            assert status is not None and status.state == "aborted" and "operator" in status.reason
            # Fresh cmd_vel keeps coming from this client, yet the base comes to rest.
            t1 = time.monotonic()
            while time.monotonic() - t1 < 2.0:
                robot.cmd_vel(-0.2, 0.0, 0.0)
                time.sleep(0.03)
            assert abs(robot.odom.vx_m_s) < 0.01
            assert wait_for(lambda: robot.arm_state.mode == "hold", 0.5)
            assert held_after_s < 0.25 + 0.2, f"held {held_after_s * 1000:.0f} ms after"  # 250 ms + CI slack
            # The robot's side also saw the operator's services leave (liveliness), and says so.
            assert wait_for(lambda: driver.get("operator_services") == 0, 5.0), driver
    finally:
        for p in procs.values():
            if p.poll() is None:
                stop_process(p)
