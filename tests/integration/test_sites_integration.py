"""Both sites as real processes over Zenoh on loopback: state, frames, commands, bad input."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from common import wiring
from common.image_codec import decode_depth
from common.keys import Keys
from common.messages import (
    ArmState,
    CameraInfo,
    ColorFrame,
    DepthFrame,
    GripperCommand,
    JointTarget,
    JointTrajectory,
    Odometry,
    StopRequest,
    Twist,
    encode,
)
from common.node import wait_for
from local_site.rgbd_stream import RgbdStream
from local_site.robot_client import RobotClient
from tests.sites import running_sites


@pytest.fixture(scope="module")
def sites():
    with running_sites() as s:
        yield s


@pytest.fixture(scope="module")
def robot(sites):
    client = RobotClient(sites.node)
    assert client.wait_arm_state(10.0) is not None
    return client


def test_arm_state_streams_at_100_hz_or_more(sites, robot):
    n0, t0 = robot.arm_state_count, time.monotonic()
    time.sleep(1.0)
    rate = (robot.arm_state_count - n0) / (time.monotonic() - t0)
    assert rate >= 95.0
    s = robot.arm_state
    assert s.position_rad.shape == (5,) and s.mode in ("hold", "streaming", "program")


def test_rgbd_frames_arrive_decode_and_match_camera_info(sites):
    keys, node = sites.node.keys, sites.node
    color, depth = (
        node.latest(keys.camera_color("main"), ColorFrame),
        node.latest(keys.camera_depth("main"), DepthFrame),
    )
    infos: list[CameraInfo] = []
    node.subscribe(keys.camera_info("main"), CameraInfo, infos.append)
    assert wait_for(lambda: infos, 5.0), "no camera info"
    c, d = color.take(timeout_s=5.0), depth.take(timeout_s=5.0)
    assert c is not None and d is not None
    assert c.codec == "h264" and c.data  # the main camera's colour, as deployed
    # In blocks (DepthFrame.scale) when the camera found the link or the CPU short: the same checks hold.
    depth_mm = decode_depth(d.data, d.codec, (infos[0].height // d.scale, infos[0].width // d.scale))
    valid = depth_mm[depth_mm > 0]
    assert valid.size > 0.5 * depth_mm.size  # the floor and the robot fill most of the view
    assert 300 < np.median(valid) < 6000  # millimetres, within the sensor's range
    assert c.sim_time_s > 0 and c.capture_ns > 0


def test_h264_colour_reaches_the_local_site_decoded(sites):
    """A receiver joining the running H.264 stream gets whole pictures (from the first
    keyframe: its own request's, or another receiver's, or the periodic one); the local
    site's monitor decodes the colour too."""
    stream = RgbdStream(sites.node, "main")
    try:
        frame = stream.next_color(timeout_s=10.0)
        assert frame is not None and frame.rgb.shape == (480, 640, 3)
        assert 20 < float(frame.rgb.mean()) < 235  # a rendered scene, not a blank or grey concealment
        assert stream.h264 is not None and stream.h264.decoded >= 1
        rgbd = stream.next(timeout_s=10.0)
        assert rgbd is not None and rgbd.rgb.shape == (480, 640, 3) and rgbd.depth_m.shape == (480, 640)
    finally:
        stream.close()
    assert wait_for(
        lambda: (
            sites.health.get("local/monitor") is not None
            and sites.health["local/monitor"].stats.get("camera/main/color/frames", 0) > 0
        ),
        10.0,
    )


def test_program_runs_and_reports_done(robot):
    goal = np.array([0.3, 0.2, 0.3, 0.2, 0.3])
    pid, reply = robot.run_program(np.array([1.0, 1.5]), np.vstack([goal * 0.5, goal]))
    assert reply.ok, reply.reason
    status = robot.wait_program(pid, 6.0)
    assert status is not None and status.state == "done"
    assert robot.wait_settled(goal, tolerance_rad=0.01, timeout_s=3.0)


def test_a_program_replaced_by_a_newer_one_ends_aborted_and_says_by_which(robot):
    """The newest program wins; the one it replaced gets an end of its own, never silence
    (a client waiting on it would wait forever; the bench counted it as never run)."""
    here = robot.arm_state.position_rad
    first, reply = robot.run_program(np.array([3.0]), (here + np.array([0.3, 0, 0, 0, 0]))[None, :])
    assert reply.ok, reply.reason
    second, reply = robot.run_program(np.array([0.5]), here[None, :])
    assert reply.ok, reply.reason
    ended = robot.wait_program(first, 3.0)
    assert ended is not None and ended.state == "aborted" and f"replaced by program {second}" in ended.reason, ended
    done = robot.wait_program(second, 6.0)
    assert done is not None and done.state == "done"


def test_same_program_id_is_never_run_twice(robot):
    here = robot.arm_state.position_rad
    pid, first = robot.run_program(np.array([0.3]), here[None, :])
    _, again = robot.run_program(np.array([0.3]), here[None, :], program_id=pid)
    assert first.ok and again.ok and again.reason == first.reason


@pytest.mark.parametrize(
    "times, positions, why",
    [
        ([1.0], [[0.0, 0.0, 9.0, 0.0, 0.0]], "outside its limits"),
        ([0.05], [[1.5, 0.0, 0.0, 0.0, 0.0]], "rad/s"),
        ([1.0, 0.5], [[0.0] * 5, [0.1] * 5], "increase"),
    ],
)
def test_bad_programs_are_refused_with_a_reason_and_nothing_moves(robot, times, positions, why):
    before = robot.arm_state.position_rad.copy()
    _, reply = robot.run_program(np.array(times), np.array(positions))
    assert not reply.ok and why in reply.reason
    time.sleep(0.2)
    assert np.max(np.abs(robot.arm_state.position_rad - before)) < 1e-3


def test_streaming_targets_are_followed_and_the_deadman_holds(robot):
    start = robot.arm_state.position_rad.copy()
    target = start + np.array([0.2, 0.0, 0.0, 0.0, 0.0])
    for _ in range(50):
        robot.stream_target(target)
        time.sleep(0.02)
    assert robot.arm_state.mode == "streaming"
    stopped_at = time.monotonic()
    assert wait_for(lambda: robot.arm_state.mode == "hold", 1.0)
    assert time.monotonic() - stopped_at < 0.5  # deadman is 200 ms
    assert robot.wait_settled(target, tolerance_rad=0.01, timeout_s=2.0)


def test_nan_and_out_of_limit_targets_are_refused(sites, robot):
    before = robot.arm_state.position_rad.copy()
    robot.stream_target(np.array([math.nan, 0, 0, 0, 0]))
    robot.stream_target(np.array([0.0, 0.0, 9.0, 0.0, 0.0]))
    assert wait_for(lambda: any("arm/target" in k for k in sites.rejected("remote/driver")), 3.0)
    assert np.max(np.abs(robot.arm_state.position_rad - before)) < 1e-3


def test_gripper_closes_and_opens(robot):
    assert robot.gripper("close").ok
    assert wait_for(lambda: robot.arm_state.gripper_width_m < 0.002, 3.0)
    assert robot.gripper("open").ok
    assert wait_for(lambda: robot.arm_state.gripper_width_m > 0.045, 3.0)


def test_base_drives_then_stops_when_cmd_vel_goes_stale(robot):
    x0 = robot.odom.x_m
    t0 = time.monotonic()
    while time.monotonic() - t0 < 1.5:
        robot.cmd_vel(-0.3, 0.0, 0.0)
        time.sleep(0.03)
    assert robot.odom.vx_m_s < -0.2
    # No more commands: within the timeout plus the deceleration ramp the base is at rest.
    assert wait_for(lambda: abs(robot.odom.vx_m_s) < 0.01, 0.25 + 0.3 / 0.5 + 0.5)
    assert robot.odom.x_m < x0 - 0.2
    robot.cmd_vel(0.0, 0.0, 0.0)


def test_over_limit_cmd_vel_is_clamped_to_the_limits_and_counted(sites, robot):
    # A real base drives at its limit and says so (it used to refuse, leaving the previous
    # command in force until its timeout): the base moves, never beyond its limit.
    fastest, t0 = 0.0, time.monotonic()
    while time.monotonic() - t0 < 1.0:
        robot.cmd_vel(-2.0, 0.0, 0.0)  # backwards: the table is in front
        fastest = max(fastest, abs(robot.odom.vx_m_s))
        time.sleep(0.03)
    assert robot.odom.vx_m_s < -0.1 and fastest <= 0.8 + 1e-3, (robot.odom.vx_m_s, fastest)
    assert wait_for(
        lambda: (
            sites.health.get("remote/base") is not None
            and sites.health["remote/base"].stats.get("cmd_vel_clamped", 0) > 0
        ),
        3.0,
    )
    assert not any("cmd_vel" in k for k in sites.rejected("remote/base"))  # not refused
    robot.cmd_vel(0.0, 0.0, 0.0)
    assert wait_for(lambda: abs(robot.odom.vx_m_s) < 0.01, 5.0)


def test_stop_is_answered_by_arm_and_base_and_aborts_a_program(robot):
    goal = robot.arm_state.position_rad + np.array([0.5, 0, 0, 0, 0])
    pid, reply = robot.run_program(np.array([3.0]), goal[None, :])
    assert reply.ok
    time.sleep(0.3)
    replies = robot.stop("test")
    assert len(replies) == 2 and all(r.ok for r in replies)
    status = robot.wait_program(pid, 2.0)
    assert status is not None and status.state == "aborted"
    assert wait_for(lambda: robot.arm_state.mode == "hold", 0.2)


def _garbage() -> list[bytes]:
    ok_target = encode(JointTarget(position_rad=np.zeros(5)))
    return [
        b"",
        b"\x00",
        b"\xff" * 64,
        b"not msgpack at all",
        ok_target[: len(ok_target) // 2],
        encode(Twist(vx_m_s=0.0, vy_m_s=0.0, wz_rad_s=0.0)),  # a valid message of the wrong schema
        encode(
            JointTrajectory(program_id="x", time_from_start_s=np.array([1.0]), position_rad=np.full((1, 5), np.inf))
        ),
        encode(GripperCommand(command="explode")),
        encode(StopRequest(reason="x" * 10_000)),
        bytes(range(256)) * 100,
    ]


def test_malformed_bytes_on_every_command_key_leave_services_alive_and_the_arm_still(sites, robot):
    node, keys = sites.node, Keys()
    robot.stop("before garbage")
    assert robot.wait_settled(robot.arm_state.position_rad, tolerance_rad=0.01, timeout_s=3.0)
    before = robot.arm_state.position_rad.copy()
    odom_before = (robot.odom.x_m, robot.odom.y_m)
    replies = []
    for key in keys.command_keys().values():
        key = key.replace("*", "main")  # a camera's keys: the main camera's
        request = wiring.key_entry(key.removeprefix(keys.root + "/")).kind == "request"
        for payload in _garbage():
            if request:  # each is answered
                for reply in node.session.get(key, payload=payload, timeout=2.0):
                    replies.append(reply)
            else:
                node.session.put(key, payload)
    # Requests with garbage are answered with a reason (stop is served by two services).
    # A StopRequest with an oversized reason is still malformed, so no stop happens either.
    assert len(replies) >= 3 * len(_garbage())
    time.sleep(1.5)
    assert {"remote/driver", "remote/base", "remote/camera_main", "local/monitor"} <= sites.alive
    for service in ("remote/driver", "remote/base"):
        assert sum(sites.rejected(service).values()) > 0
    assert np.max(np.abs(robot.arm_state.position_rad - before)) < 1e-3
    assert math.hypot(robot.odom.x_m - odom_before[0], robot.odom.y_m - odom_before[1]) < 0.01
    # ...and the robot still obeys a good command afterwards.
    pid, reply = robot.run_program(np.array([0.5]), before[None, :] + 0.05)
    assert reply.ok, reply.reason
    status = robot.wait_program(pid, 10.0)  # done before the next test looks at a still arm
    assert status is not None and status.state == "done", status


def test_no_service_subscribes_to_ground_truth(sites):
    """Only scoring and scenario operators may read sim/truth; this test declares none."""
    publisher = sites.node.session.declare_publisher(Keys().sim_truth + "/probe")
    sub_matcher = sites.node.session.declare_publisher(Keys().sim_truth)
    try:
        time.sleep(0.5)  # let subscriber declarations from every service propagate
        assert not sub_matcher.matching_status.matching
    finally:
        publisher.undeclare()
        sub_matcher.undeclare()


def test_odometry_and_state_carry_sim_time(robot):
    s1, o1 = robot.arm_state, robot.odom
    time.sleep(0.3)
    s2, o2 = robot.arm_state, robot.odom
    assert isinstance(o2, Odometry) and isinstance(s2, ArmState)
    assert 0.2 < s2.sim_time_s - s1.sim_time_s < 0.45
    assert o2.sim_time_s > o1.sim_time_s


def test_commands_older_than_their_ttl_are_discarded_and_requests_told_why(sites, robot):
    assert wait_for(lambda: np.max(np.abs(robot.arm_state.velocity_rad_s)) < 1e-3, 5.0)  # still, to begin with
    before = robot.arm_state.position_rad.copy()
    late = JointTarget(position_rad=before + 0.2, ttl_ms=200.0)
    late.stamp_ns = time.time_ns() - 1_000_000_000  # sent a second ago: queued behind a dead link
    sites.node.session.put(sites.node.keys.arm_target, encode(late))
    assert wait_for(lambda: any("arm/target: expired" in k for k in sites.rejected("remote/driver")), 3.0)
    old_program = JointTrajectory(
        program_id="late-1", time_from_start_s=np.array([1.0]), position_rad=before[None, :] + 0.1, ttl_ms=500.0
    )
    old_program.stamp_ns = time.time_ns() - 2_000_000_000
    (reply,) = [
        r for r in sites.node.session.get(sites.node.keys.arm_program, payload=encode(old_program), timeout=2.0)
    ]
    assert "time to live" in reply.ok.payload.to_bytes().decode(errors="replace")
    time.sleep(0.3)
    assert np.max(np.abs(robot.arm_state.position_rad - before)) < 1e-3
