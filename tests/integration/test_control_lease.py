"""The robot's control lease, checked on the remote site: real ``farside remote`` processes
(driver, base) and two clients of the test's own. While one holds control the other's
cmd_vel, arm targets, programs and gripper requests are refused with who holds it, and
counted; STOP is accepted from both; a silent holder's lease lapses; an over-limit cmd_vel
is clamped to the limits (and counted), not refused. Also the lease's pure rules.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest

from common.control_lease import ControlLease, Named, command_refusal
from common.messages import ControlRequest, ControlState
from common.node import wait_for
from local_site.robot_client import RobotClient
from remote_site.base_limits import BaseLimits, step_towards
from tests.sites import Sites, running_sites

LEASE_TIMEOUT_S = 2.0  # remote_site/driver.py DriverConfig.control_timeout_ms


# --- pure rules ---------------------------------------------------------------------------


def test_command_refusal_names_the_holder() -> None:
    assert command_refusal("", "") is None and command_refusal("", "cli:b") is None  # free: anyone authorised
    assert command_refusal("cli:a", "cli:a") is None
    assert "'cli:a'" in command_refusal("cli:a", "cli:b") and "'cli:b'" in command_refusal("cli:a", "cli:b")
    assert "did not claim" in command_refusal("cli:a", "")


def test_named_holders_lapse_when_silent() -> None:
    now = [0.0]
    lease: ControlLease[Named] = ControlLease(timeout_s=2.0, clock=lambda: now[0])
    assert lease.claim(Named("cli:a")) is None and lease.current() == "cli:a"
    assert "held by cli:a" in lease.claim(Named("cli:b"))
    now[0] = 2.5
    assert lease.current() is None and lease.expire() == "cli:a"
    assert lease.claim(Named("cli:b")) is None


def test_clamp_keeps_direction_and_says_why() -> None:
    limits = BaseLimits()
    twist, why = limits.clamp(np.array([1.6, 1.2, -3.0]))
    assert np.isclose(np.hypot(twist[0], twist[1]), limits.max_linear_m_s) and np.isclose(
        twist[0] / twist[1], 1.6 / 1.2
    )
    assert twist[2] == -limits.max_angular_rad_s and "exceeds" in why
    inside, none = limits.clamp(np.array([0.3, 0.0, 0.2]))
    assert none is None and np.allclose(inside, [0.3, 0.0, 0.2])
    step = step_towards(np.zeros(3), np.array([5.0, 0.0, 0.0]), 0.01, limits)  # the acceleration limit still holds
    assert np.isclose(step[0], limits.max_linear_accel_m_s2 * 0.01)


# --- against the remote site --------------------------------------------------------------


@pytest.fixture(scope="module")
def sites() -> Iterator[Sites]:
    with running_sites(local=False, test_name="test_control_lease") as s:
        yield s


def _state(sites: Sites) -> list[ControlState]:
    seen: list[ControlState] = []
    sites.node.subscribe(sites.node.keys.control_state, ControlState, seen.append)
    return seen


def _count(sites: Sites, service: str, tag: str) -> int:
    return sites.rejected(service).get(tag, 0)


def test_only_the_holder_moves_the_robot(sites: Sites) -> None:
    keys, node = sites.node.keys, sites.node
    a, b = RobotClient(node), RobotClient(node)
    try:
        assert b.wait_arm_state(30.0) is not None
        assert wait_for(lambda: b.odom is not None, 10.0)
        reply = a.control.claim("script:a")
        assert reply.ok, reply.reason
        assert wait_for(lambda: b.control.robot_holder == "script:a", 5.0)

        # The other client's commands: refused, with who holds control, and counted.
        start_pose = (b.odom.x_m, b.odom.y_m)
        until = time.monotonic() + 1.0
        while time.monotonic() < until:
            b.cmd_vel(0.3, 0.0, 0.0)
            b.stream_target(b.arm_state.position_rad + 0.2)
            time.sleep(0.05)
        assert not np.any(np.abs(b.odom.commanded) > 1e-9) and b.arm_state.mode != "streaming"
        assert np.hypot(b.odom.x_m - start_pose[0], b.odom.y_m - start_pose[1]) < 0.01
        grip = b.gripper("close")
        assert not grip.ok and "script:a" in grip.reason
        q = b.arm_state.position_rad
        _pid, program = b.run_program(np.array([1.0]), (q + 0.1)[None, :])
        assert not program.ok and "script:a" in program.reason
        assert wait_for(
            lambda: (
                _count(sites, "remote/base", f"{keys.base_cmd_vel}: control") > 0
                and _count(sites, "remote/driver", f"{keys.arm_target}: control") > 0
            ),
            5.0,
        ), sites.rejected("remote/base")

        # The holder: an over-limit cmd_vel is clamped to the limits and applied (it was refused
        # before, and the previous command stayed in force).
        limit = BaseLimits().max_linear_m_s
        seen: list[float] = []
        until = time.monotonic() + 20.0
        while time.monotonic() < until and (not seen or seen[-1] < 0.5):
            a.cmd_vel(2.0, 0.0, 0.0)
            seen.append(float(np.hypot(*a.odom.commanded[:2])))
            time.sleep(0.05)
        assert seen[-1] >= 0.5 and max(seen) <= limit + 1e-6, seen[-5:]
        assert wait_for(lambda: sites.health["remote/base"].stats.get("cmd_vel_clamped", 0) > 0, 5.0)

        # STOP from the one without control is obeyed.
        replies = b.stop("test: stop from the watcher")
        assert replies and all(r.ok for r in replies), [r.reason for r in replies]
        assert wait_for(lambda: not np.any(np.abs(b.odom.commanded) > 1e-9), 5.0)

        # Released: the other may take over.
        a.control.drop()
        assert wait_for(lambda: b.control.robot_holder == "", 5.0)
        assert b.control.claim("script:b").ok
        b.cmd_vel(0.1, 0.0, 0.0)
        assert wait_for(lambda: np.any(np.abs(b.odom.commanded) > 1e-9), 5.0)
        b.cmd_vel(0.0, 0.0, 0.0)
    finally:
        a.close()
        b.close()


def test_a_silent_holder_loses_control(sites: Sites) -> None:
    node = sites.node
    states = _state(sites)
    assert wait_for(
        lambda: states and states[-1].holder == "", LEASE_TIMEOUT_S + 5.0
    )  # free (the last test's released)
    # A claim that nobody renews: the holder went silent.
    assert node.request(node.keys.control_lease, ControlRequest(op="claim", holder="script:silent")).ok
    claimed_s = time.monotonic()
    assert wait_for(lambda: states and states[-1].holder == "script:silent", 5.0)
    assert wait_for(lambda: states[-1].holder == "", LEASE_TIMEOUT_S + 5.0)
    assert time.monotonic() - claimed_s >= LEASE_TIMEOUT_S * 0.9  # not before its timeout
    other = node.request(node.keys.control_lease, ControlRequest(op="claim", holder="script:next"))
    assert other.ok, other.reason
    assert node.request(node.keys.control_lease, ControlRequest(op="release", holder="script:next")).ok
