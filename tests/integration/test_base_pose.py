"""The base's pose from the overhead camera, and the odometry correction built on it: the
rectangle fit on real MuJoCo renders of a pick-place world (known base poses, depth
noise, the camera calibrated from the floor markers), its refusals (hidden, absent, the
wrong size), the yaw ambiguity, the filtered and gated world_from_odom, pairing fits with
the odometry at the frame's time, routes re-expressed in the odometry frame, and the
simulated odometry's configurable drift."""

from __future__ import annotations

import math
import os
from collections.abc import Iterator

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from common.camera_model import PinholeIntrinsics, depth_to_points  # noqa: E402
from common.keys import Keys  # noqa: E402
from common.messages import BasePose, Odometry, WheelState  # noqa: E402
from common.node import Node  # noqa: E402
from common.transforms import compose_planar, invert_planar, transform_points  # noqa: E402
from common.zenoh_session import ZenohConfig, open_session  # noqa: E402
from local_site.perception.base_pose import (
    BasePoseConfig,
    fit_base_pose,
    resolve_yaw,  # noqa: E402
    update_world_from_odom,
    world_from_odom_of,
)
from local_site.perception.calibration import calibrate  # noqa: E402
from local_site.perception.service import MARKER_HSV, MARKERS_XY_M  # noqa: E402
from local_site.planning.pose_correction import PoseCorrection, route_in_odom  # noqa: E402
from remote_site import scenario_world as sw  # noqa: E402
from remote_site.base import BaseConfig, BaseService, integrate_odometry  # noqa: E402
from remote_site.depth_noise import DepthNoise, DepthNoiseConfig  # noqa: E402
from remote_site.rendering import RgbdRenderer  # noqa: E402
from remote_site.world import load_scene  # noqa: E402


def _err(a: np.ndarray, b: tuple[float, float, float]) -> tuple[float, float]:
    return float(np.hypot(a[0] - b[0], a[1] - b[1])), abs(math.remainder(float(a[2]) - b[2], math.tau))


class Overhead:
    """The overhead camera of a pick-place world; the base put at any planar pose."""

    def __init__(self) -> None:
        self.model = load_scene(world=sw.WorldSpec("easy", 3, 2).text())
        self.data = mujoco.MjData(self.model)
        self.qpos = [self.model.joint(n).qposadr[0] for n in ("base_x", "base_y", "base_yaw")]
        self.renderer = RgbdRenderer(self.model, camera_name="overhead", width=1280, height=960)
        k = self.renderer.intrinsics
        self.intrinsics = PinholeIntrinsics(k.width, k.height, k.fx, k.fy, k.cx, k.cy)
        mujoco.mj_forward(self.model, self.data)
        rgb, _ = self.renderer.render(self.data)
        self.world_from_camera = calibrate(rgb, self.intrinsics, MARKERS_XY_M, MARKER_HSV).world_from_camera

    def points(self, pose: tuple[float, float, float], seed: int = 1) -> np.ndarray:
        """World points of one noisy depth frame with the base at ``pose``."""
        self.data.qpos[self.qpos] = pose
        mujoco.mj_forward(self.model, self.data)
        _, depth = self.renderer.render(self.data)
        depth = DepthNoise(DepthNoiseConfig(enabled=True), seed=seed).apply(depth)
        return transform_points(self.world_from_camera, depth_to_points(self.intrinsics, depth, 2))


@pytest.fixture(scope="module")
def overhead() -> Iterator[Overhead]:
    cam = Overhead()
    yield cam
    cam.renderer.close()


POSES = [(0.0, 0.0, 0.0), (1.0, 0.4, 0.7), (2.0, -0.5, -2.5), (0.3, 0.8, 1.57)]


@pytest.mark.parametrize("pose", POSES)
def test_the_base_is_located_to_2_cm_and_2_degrees(overhead: Overhead, pose: tuple[float, float, float]) -> None:
    predicted = (pose[0] + 0.1, pose[1] - 0.08, pose[2] + 0.15)  # odometry that drifted
    fit = fit_base_pose(overhead.points(pose), predicted)
    assert fit.ok, fit.reason
    dist, yaw = _err(fit.pose, pose)
    assert dist < 0.02 and yaw < math.radians(2.0), (fit, dist, math.degrees(yaw))
    assert abs(fit.length_m - 0.58) < 0.03 and abs(fit.width_m - 0.38) < 0.03


def test_the_yaw_ambiguity_is_resolved_by_the_predicted_yaw(overhead: Overhead) -> None:
    pose = (1.0, 0.4, 0.7)
    points = overhead.points(pose)
    backwards = fit_base_pose(points, (1.0, 0.4, 0.7 + math.pi - 0.4))  # a prediction nearer the other end
    assert backwards.ok and _err(backwards.pose, (pose[0], pose[1], pose[2] + math.pi))[1] < math.radians(2.0)
    across = fit_base_pose(points, (1.0, 0.4, 0.7 + math.pi / 2 - 0.3))  # never the short side: the footprint decides
    assert across.ok and _err(across.pose, pose)[1] < math.radians(2.0)
    # OpenCV's angle is that of the rectangle's first side; the long side gives the yaw
    assert resolve_yaw(10.0, 0.58, 0.38, 0.0) == pytest.approx(math.radians(10.0))
    assert resolve_yaw(10.0, 0.38, 0.58, 0.0) == pytest.approx(math.radians(100.0) - math.pi)
    assert resolve_yaw(10.0, 0.38, 0.58, 2.0) == pytest.approx(math.radians(100.0))


def test_a_hidden_or_absent_base_is_refused_with_the_reason(overhead: Overhead) -> None:
    pose = (1.0, 0.4, 0.7)
    points = overhead.points(pose)
    absent = fit_base_pose(points, (0.2, -0.9, 0.0))  # nothing of the robot's height there
    assert not absent.ok and "hidden or not there" in absent.reason
    covered = points.copy()  # a sheet 1 m up over the whole base: the camera sees only it
    near = np.linalg.norm(covered[:, :2] - pose[:2], axis=1) < 0.5
    covered[near, 2] = 1.0
    hidden = fit_base_pose(covered, pose)
    assert not hidden.ok and "hidden or not there" in hidden.reason
    half = points.copy()  # half of it under the sheet: the blob is not the footprint
    ahead = ((half[:, :2] - pose[:2]) @ np.array([math.cos(pose[2]), math.sin(pose[2])])) > 0.0
    half[ahead & near, 2] = 1.0
    halved = fit_base_pose(half, pose)
    assert not halved.ok and "not the 0.58 x 0.38 m footprint" in halved.reason


def test_a_blob_of_the_wrong_size_is_refused() -> None:
    rng = np.random.default_rng(0)
    square = np.column_stack((rng.uniform(-0.2, 0.2, 4000), rng.uniform(-0.2, 0.2, 4000), np.full(4000, 0.09)))
    fit = fit_base_pose(square, (0.0, 0.0, 0.0))
    assert not fit.ok and "not the 0.58 x 0.38 m footprint" in fit.reason
    base = np.column_stack((rng.uniform(-0.29, 0.29, 8000), rng.uniform(-0.19, 0.19, 8000), np.full(8000, 0.09)))
    assert fit_base_pose(base, (0.0, 0.0, 0.0), BasePoseConfig()).ok


def test_the_correction_converges_and_ignores_jumps() -> None:
    true = np.array([0.06, -0.04, math.radians(3.0)])  # world_from_odom the camera reveals
    c = np.zeros(3)
    for k in range(30):
        odom = np.array([0.05 * k, 0.02 * k, 0.01 * k])
        c, why = update_world_from_odom(c, compose_planar(true, odom), odom)
        assert why == ""
    np.testing.assert_allclose(c, true, atol=1e-3)
    odom = np.array([1.0, 0.0, 0.0])
    jumped = compose_planar(true, odom) + np.array([0.2, 0.0, 0.0])
    kept, why = update_world_from_odom(c, jumped, odom)
    assert "from the prediction" in why and np.array_equal(kept, c)
    turned = compose_planar(true, odom) + np.array([0.0, 0.0, math.radians(15.0)])
    assert "gate" in update_world_from_odom(c, turned, odom)[1]
    np.testing.assert_allclose(world_from_odom_of(compose_planar(true, odom), odom), true, atol=1e-12)
    np.testing.assert_allclose(compose_planar(invert_planar(true), true), np.zeros(3), atol=1e-12)


def _odom(t: float, x: float, y: float = 0.0, yaw: float = 0.0) -> Odometry:
    return Odometry(
        sim_time_s=t, x_m=x, y_m=y, yaw_rad=yaw, vx_m_s=0.5, vy_m_s=0.0, wz_rad_s=0.0, commanded=np.zeros(3)
    )


def test_fits_pair_with_the_odometry_at_their_frame_time() -> None:
    pc = PoseCorrection()
    for i in range(200):  # 2 s at 100 Hz, driving along x at 0.5 m/s
        pc.on_odom(_odom(0.01 * i, 0.005 * i))
    np.testing.assert_allclose(pc.odom_at(1.0), [0.5, 0.0, 0.0], atol=1e-9)
    assert pc.odom_at(5.0) is None
    np.testing.assert_allclose(pc.world_pose(np.array([1.0, 0.0, 0.0])), [1.0, 0.0, 0.0])  # identity without fits
    assert "refused by perception" in pc.on_fit(BasePose(camera="overhead", sim_time_s=1.0, ok=False, reason="hidden"))
    assert "no odometry" in pc.on_fit(BasePose(camera="overhead", sim_time_s=9.0, ok=True, x_m=4.5))
    assert np.array_equal(pc.world_from_odom, np.zeros(3))
    for _ in range(20):  # the camera sees the base 3 cm further than odometry at t = 1 s (x 0.5)
        assert pc.on_fit(BasePose(camera="overhead", sim_time_s=1.0, ok=True, x_m=0.53, y_m=0.0, yaw_rad=0.0)) == ""
    np.testing.assert_allclose(pc.world_pose(np.array([0.995, 0.0, 0.0])), [1.025, 0.0, 0.0], atol=1e-3)
    assert pc.counts["used"] == 20 and pc.counts["unpaired"] == 1 and pc.counts["refused"] == 1
    assert pc.needs_resend(np.zeros(3), np.array([1.0, 0.0, 0.0]))
    assert not pc.needs_resend(pc.world_from_odom, np.array([1.0, 0.0, 0.0]))


def test_fits_that_agree_with_each_other_replace_a_wrong_correction() -> None:
    pc = PoseCorrection()
    for i in range(100):
        pc.on_odom(_odom(0.01 * i, 0.0))
    offset = BasePose(
        camera="overhead", sim_time_s=0.5, ok=True, x_m=0.4, y_m=0.1, yaw_rad=0.3
    )  # odometry started elsewhere
    assert "gate" in pc.on_fit(offset) and "gate" in pc.on_fit(offset)  # one or two such fits are outliers
    assert np.array_equal(pc.world_from_odom, np.zeros(3))
    assert pc.on_fit(offset) == ""  # the third in a row that agrees: the correction was wrong
    np.testing.assert_allclose(pc.world_from_odom, [0.4, 0.1, 0.3], atol=1e-9)
    assert pc.counts["resets"] == 1
    pc2 = PoseCorrection()
    for i in range(100):
        pc2.on_odom(_odom(0.01 * i, 0.0))
    for k in range(6):  # outliers that disagree with each other never reset it
        assert "gate" in pc2.on_fit(BasePose(camera="overhead", sim_time_s=0.5, ok=True, x_m=0.5 * (-1) ** k, y_m=0.3))
    assert np.array_equal(pc2.world_from_odom, np.zeros(3)) and pc2.counts["resets"] == 0


def test_routes_are_sent_in_the_odometry_frame() -> None:
    world_from_odom = np.array([0.1, -0.05, 0.2])
    world = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    headings, goal = np.array([0.0, math.pi / 2]), math.pi
    pts, hd, yaw = route_in_odom(invert_planar(world_from_odom), world, headings, goal)
    for p, h, q in zip(pts, np.append(hd, yaw), np.vstack((world, [[1.0, 1.0]]))):  # back to the world: the same
        back = compose_planar(world_from_odom, (p[0], p[1], h))
        np.testing.assert_allclose(back[:2], q, atol=1e-12)
    np.testing.assert_allclose(hd, headings - 0.2)
    assert yaw == pytest.approx(math.remainder(goal - 0.2, math.tau))


def test_odometry_drifts_with_the_configured_scale_error_and_not_by_default() -> None:
    forward = np.array([0.5, 0.0, 0.0])
    exact, scaled, biased = np.zeros(3), np.zeros(3), np.zeros(3)
    for _ in range(200):  # 2 s at 0.5 m/s
        exact = integrate_odometry(exact, forward, 0.01)
        scaled = integrate_odometry(scaled, forward, 0.01, scale_error=0.03)
        biased = integrate_odometry(biased, forward, 0.01, yaw_bias_rad_s=0.01)
    np.testing.assert_allclose(exact, [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(scaled, [1.03, 0.0, 0.0], atol=1e-12)
    assert biased[2] == pytest.approx(0.02) and biased[1] > 0
    assert np.array_equal(integrate_odometry(np.zeros(3), np.zeros(3), 1.0, yaw_bias_rad_s=0.01), np.zeros(3))
    with pytest.raises(ValueError):
        BaseConfig(odometry_scale_error=0.7)


def test_the_base_service_integrates_its_wheels_with_the_error() -> None:
    with (
        open_session(ZenohConfig(mode="peer")) as session,
        Node(session, keys=Keys("driftbot"), site="remote", name="drift") as node,
    ):
        drifting = BaseService(node, BaseConfig(odometry_scale_error=0.03))
        wheels = drifting.config.geometry.wheel_speeds(0.5, 0.0, 0.0)
        for i in range(101):  # 1 s of encoder readings at 100 Hz
            drifting.on_wheel_state(WheelState(sim_time_s=0.01 * i, wheel_rad_s=np.asarray(wheels, float)))
        assert drifting._odom[0] == pytest.approx(0.515, abs=1e-6)
        np.testing.assert_allclose(drifting._measured, [0.5, 0.0, 0.0], atol=1e-9)  # the measured twist is not scaled
