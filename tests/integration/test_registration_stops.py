"""Registration stops (IK, table clearance) and one stop's capture with scripted inputs."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from common.messages import ArmState
from common.robot_model import ARM_LIMITS_RAD, ArmKinematics
from local_site.registration.capture import ArmHistory, StopFailed, capture_stop
from local_site.registration.service import RegistrationConfig
from local_site.registration.stops import (
    MarkerIk,
    StopPlanningError,
    TableClearance,
    path_violation,
    plan_stops,
    square_corners,
)
from local_site.rgbd_stream import RgbdFrame
from tests.unit.local_site.registration.test_registration_marker import INTR, render_sphere


@pytest.fixture(scope="module")
def kin() -> ArmKinematics:
    return ArmKinematics()


def test_square_corners_walk_round_each_square() -> None:
    corners = square_corners(centre_xy_m=(0.3, 0.0), side_m=0.1, heights_m=(0.3, 0.45, 0.6))
    assert corners.shape == (12, 3)
    steps = np.linalg.norm(np.diff(corners, axis=0), axis=1)
    assert np.allclose(steps[[0, 1, 2, 4, 5, 6, 8, 9, 10]], 0.1)  # one side along each square
    assert np.allclose(steps[[3, 7]], 0.15)  # straight up to the next square
    assert set(np.round(corners[:, 2], 3)) == {0.3, 0.45, 0.6}


def test_default_stops_put_the_marker_on_the_corners(kin: ArmKinematics) -> None:
    cfg = RegistrationConfig()
    targets = square_corners(centre_xy_m=cfg.square_centre_m, side_m=cfg.square_side_m, heights_m=cfg.heights_m)
    stops = plan_stops(kin, targets, wrist_pitch_rad=cfg.wrist_pitch_rad, clearance=cfg.clearance)
    assert stops.shape == (8, 5)
    for q, target in zip(stops, targets):
        assert np.linalg.norm(kin.marker_in_base(q) - target) < 1e-5
        assert np.all(q >= ARM_LIMITS_RAD[:, 0]) and np.all(q <= ARM_LIMITS_RAD[:, 1])
        assert q[4] == 0.0
        assert q[1:4].sum() == pytest.approx(cfg.wrist_pitch_rad, abs=1e-3)
    # From the arm straight up, through all stops and back, nothing passes near the table.
    assert path_violation(kin, np.vstack([np.zeros(5), stops, np.zeros(5)]), cfg.clearance) is None


def test_unreachable_targets_are_refused(kin: ArmKinematics) -> None:
    with pytest.raises(StopPlanningError, match="out of reach"):
        MarkerIk(kin).solve(np.array([0.9, 0.0, 0.4]), wrist_pitch_rad=0.7, seed_rad=np.zeros(5))


def test_a_path_down_to_the_table_is_flagged(kin: ArmKinematics) -> None:
    reaching_down = np.array([0.0, 0.9, 1.2, 0.9, 0.0])  # tool tip ~6 cm above the floor, over the table
    reason = path_violation(kin, np.vstack([np.zeros(5), reaching_down]), TableClearance())
    assert reason is not None and "above the table top" in reason


# --- capture with scripted arm states and frames ----------------------------------------

STOP_Q = np.array([0.0, 0.4, 0.8, -0.45, 0.0])
CENTRE_IN_CAMERA_M = np.array([0.05, -0.1, 1.2])


class ScriptedArm:
    """Arm states every 10 ms of sim time: moving until ``settle_s``, then still at the stop."""

    def __init__(self, settle_s: float) -> None:
        self.history = ArmHistory()
        self.settle_s, self.sim_time_s = settle_s, 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def state(self, t_s: float) -> ArmState:
        moving = t_s < self.settle_s
        q = STOP_Q + (0.05 * (self.settle_s - t_s) if moving else 0.0)
        return ArmState(
            sim_time_s=t_s,
            position_rad=q,
            velocity_rad_s=np.full(5, 0.05 if moving else 0.0),
            target_rad=STOP_Q,
            gripper_width_m=0.0,
            gripper_target_m=0.0,
            ee_position_in_base_m=np.zeros(3),
            ee_quat_in_base_wxyz=np.array([1.0, 0, 0, 0]),
            mode="hold",
        )

    def _run(self) -> None:
        while not self._stop.wait(0.002):
            self.sim_time_s = round(self.sim_time_s + 0.01, 6)
            self.history.append(self.state(self.sim_time_s))

    def __enter__(self) -> ScriptedArm:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


class ScriptedCamera:
    """Frames of a ball at a known place, stamped with the arm's current sim time."""

    def __init__(self, arm: ScriptedArm, *, visible: bool = True) -> None:
        self.arm, self.visible, self.times_s = arm, visible, []
        rgb, depth = render_sphere(CENTRE_IN_CAMERA_M)
        self.rgb = rgb if visible else np.full_like(rgb, 150)
        self.depth = depth

    def next(self, timeout_s: float = 1.0) -> RgbdFrame | None:
        time.sleep(0.005)
        t = round(self.arm.sim_time_s, 6)
        self.times_s.append(t)
        return RgbdFrame("main", len(self.times_s), t, 0, 0, self.rgb, self.depth, INTR)


def test_capture_waits_for_stillness_and_pairs_frames_with_fk(kin: ArmKinematics) -> None:
    cfg = RegistrationConfig(frames_per_stop=3, min_frames_per_stop=2)
    with ScriptedArm(settle_s=0.3) as arm:
        camera = ScriptedCamera(arm)
        capture = capture_stop(
            0, STOP_Q, sources={"main": camera}, kin=kin, arm_history=arm.history, config=cfg, stop=threading.Event()
        )
    assert capture.failures == {}
    np.testing.assert_allclose(capture.in_camera_m["main"], CENTRE_IN_CAMERA_M, atol=1e-4)
    np.testing.assert_allclose(capture.in_base_m["main"], kin.marker_in_base(STOP_Q), atol=1e-9)
    # Only frames rendered once the arm had been still for settle_hold_s were asked for.
    assert min(camera.times_s) >= 0.3 + cfg.settle_hold_s


def test_capture_reports_why_the_marker_was_missed(kin: ArmKinematics) -> None:
    cfg = RegistrationConfig(frames_per_stop=3, min_frames_per_stop=2)
    with ScriptedArm(settle_s=0.05) as arm:
        capture = capture_stop(
            3,
            STOP_Q,
            sources={"main": ScriptedCamera(arm, visible=False)},
            kin=kin,
            arm_history=arm.history,
            config=cfg,
            stop=threading.Event(),
        )
    assert "main" not in capture.in_camera_m
    assert "not_found" in capture.failures["main"] and "0 of 3 frames" in capture.failures["main"]


def test_an_arm_that_never_settles_fails_the_stop(kin: ArmKinematics) -> None:
    cfg = RegistrationConfig(settle_timeout_s=0.3)
    with ScriptedArm(settle_s=1e9) as arm, pytest.raises(StopFailed, match="not still"):
        capture_stop(0, STOP_Q, sources={}, kin=kin, arm_history=arm.history, config=cfg, stop=threading.Event())
