"""A site's router restarts (its supervisor dies and comes back): the sites find each other again.

Each site's router lives in its supervisor process, so restarting a router restarts that
site. The other site never needs an operator's hand: its router keeps dialling, clients
keep dialling their router, and the robot's side judges the operator only by heartbeats.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import time
from collections import Counter

import numpy as np
import pytest

from common.keys import Keys
from common.messages import OperatorHeartbeat, ProgramStatus
from common.node import Node, wait_for
from common.zenoh_session import ZenohConfig, open_session
from local_site.robot_client import RobotClient
from tests.sites import farside, free_port, stop_process


RECONNECT_S = 3.0


def port_open(endpoint: str) -> bool:
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
    try:
        socket.create_connection((host, int(port)), timeout=0.2).close()
        return True
    except OSError:
        return False


def wait_port(endpoint: str, timeout_s: float) -> float:
    """Monotonic time at which ``endpoint`` first accepted a connection."""
    assert wait_for(lambda: port_open(endpoint), timeout_s, period_s=0.02), f"{endpoint} never came up"
    return time.monotonic()


@pytest.fixture
def sites():
    remote_ep, local_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    remote_cmd = farside("remote", "--listen", remote_ep, "--set", "camera_main.fps=5")
    local_cmd = farside("local", "--connect", remote_ep, "--listen", local_ep)
    procs = {"remote": subprocess.Popen(remote_cmd, env=env), "local": subprocess.Popen(local_cmd, env=env)}

    def restart(site: str) -> None:
        procs[site].send_signal(signal.SIGKILL)  # no goodbye: its services die with it (PDEATHSIG)
        procs[site].wait(10)
        procs[site] = subprocess.Popen(remote_cmd if site == "remote" else local_cmd, env=env)

    try:
        yield remote_ep, local_ep, restart
    finally:
        for p in procs.values():
            if p.poll() is None:
                stop_process(p)


def test_remote_router_restart_the_local_site_reconnects_and_streams_resume(sites):
    remote_ep, local_ep, restart = sites
    with (
        open_session(ZenohConfig(mode="client", connect=(local_ep,))) as session,
        Node(session, keys=Keys(), site="local", name="test_operator") as node,
    ):
        here = RobotClient(node)
        probes: list[float] = []
        node.session.declare_subscriber("farside/test/probe", lambda _s: probes.append(time.monotonic()))
        assert wait_for(lambda: here.arm_state is not None, 90.0)
        restart("remote")
        up_at = wait_port(remote_ep, 60.0)
        # A publisher on the new remote router: its samples reach the local site once the link is back.
        with open_session(ZenohConfig(mode="client", connect=(remote_ep,))) as remote_side:
            deadline = time.monotonic() + RECONNECT_S + 5
            while not probes and time.monotonic() < deadline:
                remote_side.put("farside/test/probe", b"x")
                time.sleep(0.05)
        assert probes, "the local site never reconnected to the restarted remote router"
        reconnect_s = probes[0] - up_at
        seen = here.arm_state_count
        assert wait_for(lambda: here.arm_state_count > seen + 10, 60.0), "arm state did not flow again"
    assert reconnect_s < RECONNECT_S, f"reconnected {reconnect_s:.2f} s after the router was back"


def test_local_router_restart_the_robot_waits_for_its_operator_and_runs_nothing_twice(sites):
    remote_ep, local_ep, restart = sites
    with (
        open_session(ZenohConfig(mode="client", connect=(remote_ep,))) as session,
        Node(session, keys=Keys(), site="remote", name="test_robot_side") as node,
    ):
        robot = RobotClient(node)
        ends: set[tuple[str, int, str]] = set()  # (id, stamp, state): the driver repeats an end with its stamp
        node.subscribe(
            node.keys.arm_program_status,
            ProgramStatus,
            lambda s: ends.add((s.program_id, s.stamp_ns, s.state)) if s.state in ("done", "aborted") else None,
        )
        heartbeats: list[float] = []
        node.subscribe(node.keys.operator_heartbeat, OperatorHeartbeat, lambda _h: heartbeats.append(time.monotonic()))
        local_alive: set[str] = set()
        node.watch_liveliness(
            node.keys.alive_pattern("local"), lambda k, up: (local_alive.add if up else local_alive.discard)(k)
        )
        assert wait_for(lambda: robot.arm_state is not None and local_alive, 90.0)
        time.sleep(1.0)  # the operator's heartbeats are flowing
        goal = robot.arm_state.position_rad + np.array([0.6, 0, 0, 0, 0])
        pid, reply = robot.run_program(np.array([3.0]), goal[None, :])
        assert reply.ok, reply.reason
        assert wait_for(lambda: robot.arm_state.mode == "program", 2.0)
        restart("local")
        assert wait_for(lambda: robot.arm_state.mode == "paused", 2.0)  # no operator: the arm holds
        up_at = wait_port(local_ep, 60.0)
        # The new local site's heartbeats and services reach the robot without anyone's help.
        assert wait_for(lambda: heartbeats and heartbeats[-1] > up_at, RECONNECT_S + 5.0), "no heartbeat came back"
        reconnect_s = min(t for t in heartbeats if t > up_at) - up_at
        assert wait_for(lambda: any(k.endswith("/local/monitor") for k in local_alive), 60.0)
        first = robot.wait_program(pid, 10.0)
        assert first is not None and first.state in ("done", "aborted"), first
        # A new program from the new operator's side runs, once.
        with (
            open_session(ZenohConfig(mode="client", connect=(local_ep,))) as local_session,
            Node(local_session, keys=Keys(), site="local", name="test_operator") as operator,
        ):
            here = RobotClient(operator)
            assert wait_for(lambda: here.arm_state is not None, 30.0)
            back = here.arm_state.position_rad - np.array([0.3, 0, 0, 0, 0])
            pid2, reply = here.run_program(np.array([1.5]), back[None, :])
            assert reply.ok, reply.reason
            assert robot.wait_program(pid2, 10.0).state == "done"
        time.sleep(1.5)  # an end is repeated each second: give a replayed run the time to show
    per_id = Counter(program_id for program_id, _stamp, _state in ends)
    assert per_id[pid] == 1 and per_id[pid2] == 1, ends  # each program ended exactly once
    assert reconnect_s < RECONNECT_S, f"heartbeats back {reconnect_s:.2f} s after the local router"
