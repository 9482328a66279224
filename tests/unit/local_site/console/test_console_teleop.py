"""Direct teleoperation's pure parts: the page's drive/jog/control input, the control lease,
and the jog steps at the joint limits and the edge of the reach (no sites, no browser)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from common.robot_model import ARM_LIMITS_RAD, ARM_VELOCITY_LIMIT_RAD_S
from local_site.console.inbound import BadRequest, Control, Drive, ServiceRequest, parse
from local_site.console.jog import ArmJog
from local_site.console.lease import ControlLease, Holder

BENT = np.array([0.0, 0.6, 1.0, 0.8, 0.0])  # a working pose, tool in front of the base


def _parse(**request: object):
    return parse(json.dumps(request), cameras=("main",), max_bytes=16_384)


# --- input ------------------------------------------------------------------------------


def test_drive_jog_and_control_parse() -> None:
    assert _parse(type="drive", vx=0.2, vy=-0.1, wz=0.5) == Drive("", 0.2, -0.1, 0.5)
    assert not _parse(type="drive", vx=0, vy=0, wz=0).moving
    assert _parse(type="jog", frame="joint", velocity=[0, 0, -1, 0, 0.5]).velocity == (0, 0, -1, 0, 0.5)
    assert _parse(type="jog", frame="base", velocity=[0, 0, 0]).moving is False
    assert _parse(type="control", op="heartbeat", sent_ms=12.5) == Control("", "heartbeat", 12.5)
    gripper = _parse(type="gripper", command="close")
    assert isinstance(gripper, ServiceRequest) and gripper.message.command == "close"


@pytest.mark.parametrize(
    "request_, why",
    [
        ({"type": "drive", "vx": "fast"}, "expected a number"),
        ({"type": "drive", "vx": 1e400}, "not finite"),
        ({"type": "jog", "frame": "world", "velocity": [0, 0, 1]}, "not one of"),
        ({"type": "jog", "frame": "joint", "velocity": [0, 0, 1]}, "expected 5 numbers"),
        ({"type": "jog", "frame": "tool", "velocity": [0, 0, 1, 0]}, "expected 3 or 5 numbers"),
        ({"type": "jog", "frame": "base", "velocity": [0, 2, 0]}, "in [-1, 1]"),
        ({"type": "jog", "frame": "base", "velocity": [0, True, 0]}, "finite numbers"),
        ({"type": "control", "op": "steal"}, "not one of"),
        ({"type": "gripper", "command": "crush"}, "not one of"),
    ],
)
def test_bad_teleop_input_is_refused_with_the_reason(request_: dict, why: str) -> None:
    with pytest.raises(BadRequest, match=why.replace("[", r"\[")):
        parse(json.dumps(request_).replace("Infinity", "1e400"), cameras=("main",), max_bytes=16_384)


# --- the lease --------------------------------------------------------------------------


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_one_page_holds_control_the_others_are_told_who() -> None:
    clock = Clock()
    lease, a, b = ControlLease(timeout_s=1.0, clock=clock), Holder("operator-1", 1), Holder("operator-2", 2)
    assert lease.claim(a) is None  # free: the first motion takes it
    reason = lease.claim(b)
    assert reason and "operator-1 (page 1)" in reason
    assert lease.status(b) == {"holder": "operator-1 (page 1)", "mine": False, "held_s": 0.0, "timeout_s": 1.0}
    assert lease.status(a)["mine"] is True
    assert not lease.release(b) and lease.holder == a  # only the holder releases
    assert lease.release(a) and lease.claim(b) is None  # after a release the other takes over
    assert lease.claim(Holder("operator-2", 3)) is not None  # another tab of the same login is another page


def test_a_silent_holder_loses_control_heartbeats_keep_it() -> None:
    clock = Clock()
    lease, a, b = ControlLease(timeout_s=1.0, clock=clock), Holder("operator-1", 1), Holder("operator-2", 2)
    lease.claim(a)
    for _ in range(5):  # 2.5 s of heartbeats every 0.5 s
        clock.t += 0.5
        assert lease.touch(a)
        assert lease.expire() is None
    assert not lease.touch(b)  # a heartbeat never takes the lease
    clock.t += 1.01
    assert lease.expired() and lease.status(b)["holder"] is None
    assert not lease.touch(a)  # too late: it lapsed
    assert lease.expire() == a and lease.holder is None
    assert lease.claim(b) is None


def test_expiry_lets_another_page_claim_before_the_tick() -> None:
    clock = Clock()
    lease, a, b = ControlLease(timeout_s=1.0, clock=clock), Holder("operator-1", 1), Holder("operator-2", 2)
    lease.claim(a)
    clock.t += 1.5
    assert lease.claim(b) is None and lease.holder == b
    assert lease.expire() is None  # b is fresh


# --- jog steps --------------------------------------------------------------------------


def test_joint_jog_moves_at_its_speed_and_stops_at_the_limit() -> None:
    step = ArmJog.joint(BENT, np.array([0, 0, 0.5, 0, 0]), 0.1)
    assert np.allclose(step.q_rad - BENT, [0, 0, 0.05, 0, 0]) and step.reason == ""
    near = BENT.copy()
    near[1] = ARM_LIMITS_RAD[1, 0] + 0.01
    step = ArmJog.joint(near, np.array([0, -0.5, 0, 0, 0]), 0.1)
    assert step.q_rad[1] == ARM_LIMITS_RAD[1, 0]  # at the boundary, not past it
    assert step.reason == f"joint 2 at its lower limit ({ARM_LIMITS_RAD[1, 0]:.3f} rad)"
    again = ArmJog.joint(step.q_rad, np.array([0, -0.5, 0, 0, 0]), 0.1)
    assert np.array_equal(again.q_rad, step.q_rad) and "joint 2" in again.reason
    away = ArmJog.joint(step.q_rad, np.array([0, 0.5, 0, 0, 0]), 0.1)  # away from the limit is fine
    assert away.reason == "" and away.q_rad[1] > ARM_LIMITS_RAD[1, 0]


@pytest.fixture(scope="module")
def jog() -> ArmJog:
    return ArmJog()


@pytest.mark.parametrize("axis", range(3))
def test_tool_jog_moves_the_tool_point_along_the_base_axis(jog: ArmJog, axis: int) -> None:
    velocity = np.zeros(3)
    velocity[axis] = 0.05
    kin = jog.ik.kinematics
    q, start = BENT.copy(), kin.frame_in_base(BENT, "ee")[:3, 3]
    for _ in range(10):  # 0.5 s at 5 cm/s
        step = jog.tool(q, velocity, 0.05)
        assert step.reason == "", step.reason
        assert np.all(np.abs(step.q_rad - q) <= ARM_VELOCITY_LIMIT_RAD_S * 0.05 + 1e-9)
        q = step.q_rad
    moved = kin.frame_in_base(q, "ee")[:3, 3] - start
    assert np.allclose(moved, velocity * 0.5, atol=1e-3), moved


def test_tool_frame_jog_moves_along_the_tools_own_axes(jog: ArmJog) -> None:
    """z of the tool frame is the approach (out of the gripper): a jog along it moves the tool
    point along the approach axis, wherever the tool points, and keeps its attitude."""
    kin = jog.ik.kinematics
    q, start = BENT.copy(), kin.frame_in_base(BENT, "ee")
    for _ in range(10):  # 0.5 s at 2 cm/s
        step = jog.tool(q, np.array([0.0, 0.0, 0.02]), 0.05, frame="tool")
        assert step.reason == "", step.reason
        q = step.q_rad
    end = kin.frame_in_base(q, "ee")
    assert np.allclose(end[:3, 3] - start[:3, 3], 0.01 * start[:3, 2], atol=1e-3)  # along the approach
    assert np.allclose(end[:3, :3], start[:3, :3], atol=1e-3)
    with pytest.raises(ValueError, match="not one of"):
        jog.tool(q, np.zeros(3), 0.05, frame="world")


def test_tool_tilt_and_roll_turn_the_attitude_the_arm_can_hold(jog: ArmJog) -> None:
    """Tilt turns the approach axis in the arm plane (joints 2-4), roll turns about it (joint 5);
    the tool point stays."""
    kin = jog.ik.kinematics
    for angular, moves in (((0.2, 0.0), (1, 2, 3)), ((0.0, 0.2), (4,))):
        q, start = BENT.copy(), kin.frame_in_base(BENT, "ee")
        for _ in range(10):  # 0.5 s at 0.2 rad/s: 0.1 rad
            step = jog.tool(q, np.zeros(3), 0.05, angular_rad_s=angular)
            assert step.reason == "", step.reason
            q = step.q_rad
        end = kin.frame_in_base(q, "ee")
        assert np.allclose(end[:3, 3], start[:3, 3], atol=1e-3)
        turned = np.degrees(np.arccos(np.clip((np.trace(start[:3, :3].T @ end[:3, :3]) - 1) / 2, -1, 1)))
        assert turned == pytest.approx(np.degrees(0.1), abs=0.5)
        moved = np.flatnonzero(np.abs(q - BENT) > 1e-3)
        assert set(moved) <= set(moves), (angular, q - BENT)


def test_tool_jog_out_of_reach_stops_at_the_boundary_and_says_why(jog: ArmJog) -> None:
    q, reason = BENT.copy(), ""
    for _ in range(400):  # forward at 5 cm/s for up to 20 s: far beyond the 0.5 m reach
        step = jog.tool(q, np.array([0.05, 0.0, 0.0]), 0.05)
        if step.reason:
            reason = step.reason
            assert np.array_equal(step.q_rad, q)  # it stays where it got to
            break
        q = step.q_rad
    assert reason.startswith("tool jog stopped:"), reason
    assert np.all(q >= ARM_LIMITS_RAD[:, 0]) and np.all(q <= ARM_LIMITS_RAD[:, 1])
