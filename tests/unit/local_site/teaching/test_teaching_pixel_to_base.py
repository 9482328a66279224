"""The click chain (pixel -> depth -> camera point -> base point) against exact projections.

The scene is synthetic and analytic: a camera looking down at the table plane (z = 0.11 in
the base frame) with a raised box on it, so every depth is known exactly and each error
path (outside the image, no depth, a depth edge) can be hit on purpose.
"""

from __future__ import annotations

import numpy as np
import pytest

from common.camera_model import PinholeIntrinsics, back_project_many, project
from common.transforms import invert, pose, transform_points
from remote_site.world import SCENE_MJCF
from local_site.teaching.collision import scene_obstacles
from local_site.teaching.pixel_to_base import (
    DEFAULT_TABLE,
    ClickConfig,
    ClickError,
    fuse_points,
    point_from_click,
    point_from_frames,
    reach_violation,
)

TABLE_Z_M = 0.11
BOX_TOP_Z_M = 0.16  # a 5 cm box on the table, x 0.45..0.55, y -0.05..0.05
INTR = PinholeIntrinsics(640, 480, 500.0, 500.0, 319.5, 239.5)
SMALL = PinholeIntrinsics(160, 120, 125.0, 125.0, 79.5, 59.5)  # for the many noisy frames


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """base_from_camera for an OpenCV camera at ``eye`` looking at ``target`` (image x ~ base x)."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.array([0.0, 0.0, 1.0]))
    x /= np.linalg.norm(x)
    return pose(np.column_stack([x, np.cross(z, x), z]), eye)


def render_depth(intr: PinholeIntrinsics, base_from_camera: np.ndarray, *, box: bool = True) -> np.ndarray:
    """Exact depth of the table plane and the box top (ray/plane intersection per pixel)."""
    v, u = np.mgrid[0 : intr.height, 0 : intr.width]
    rays_cam = back_project_many(intr, np.stack([u.ravel(), v.ravel()], axis=1), np.ones(u.size))
    rot, eye = base_from_camera[:3, :3], base_from_camera[:3, 3]
    rays = rays_cam @ rot.T
    depth = (TABLE_Z_M - eye[2]) / rays[:, 2]
    if box:
        t_box = (BOX_TOP_Z_M - eye[2]) / rays[:, 2]
        hit = eye + t_box[:, None] * rays
        on_box = (np.abs(hit[:, 0] - 0.5) <= 0.05) & (np.abs(hit[:, 1]) <= 0.05)
        depth = np.where(on_box, t_box, depth)
    return depth.reshape(intr.height, intr.width)


@pytest.fixture(scope="module")
def camera() -> tuple[np.ndarray, np.ndarray]:
    base_from_camera = look_at(np.array([0.45, -0.6, 0.75]), np.array([0.45, 0.0, 0.11]))
    return base_from_camera, render_depth(INTR, base_from_camera)


def pixel_of(base_from_camera: np.ndarray, point_in_base: np.ndarray, intr: PinholeIntrinsics = INTR) -> np.ndarray:
    return project(intr, transform_points(invert(base_from_camera), point_in_base)[None])[0]


def test_integer_pixel_click_recovers_the_exact_point(camera) -> None:
    base_from_camera, depth = camera
    u, v = 300, 200
    click = point_from_click(depth, INTR, base_from_camera, u, v)
    expected_cam = back_project_many(INTR, np.array([[u, v]], float), np.array([depth[v, u]]))[0]
    np.testing.assert_allclose(click.point_in_camera_m, expected_cam, atol=1e-9)
    np.testing.assert_allclose(click.point_in_base_m, transform_points(base_from_camera, expected_cam), atol=1e-9)
    assert click.pixels_used == 25


def test_subpixel_clicks_land_on_the_known_points(camera) -> None:
    base_from_camera, depth = camera
    for point in ([0.38, -0.15, TABLE_Z_M], [0.6, 0.2, TABLE_Z_M], [0.5, 0.0, BOX_TOP_Z_M]):
        u, v = pixel_of(base_from_camera, np.array(point))
        assert u != round(u)  # really sub-pixel
        click = point_from_click(depth, INTR, base_from_camera, u, v)
        assert np.linalg.norm(click.point_in_base_m - point) < 1e-6  # the window plane is exact on planes


def test_separate_depth_camera_with_its_own_intrinsics_and_baseline(camera) -> None:
    base_from_color, _ = camera
    depth_intr = PinholeIntrinsics(320, 240, 260.0, 260.0, 159.5, 119.5)
    color_from_depth = pose(None, np.array([-0.051, 0.0, 0.0]))  # seed 000 eq. 5: 51 mm along x
    depth = render_depth(depth_intr, base_from_color @ color_from_depth)
    point = np.array([0.42, 0.1, TABLE_Z_M])
    u, v = pixel_of(base_from_color, point)
    click = point_from_click(
        depth, INTR, base_from_color, u, v, depth_intrinsics=depth_intr, color_from_depth=color_from_depth
    )
    assert np.linalg.norm(click.point_in_base_m - point) < 1e-5
    # the answer lies on the clicked colour ray whatever the depth camera's offset
    np.testing.assert_allclose(pixel_of(base_from_color, click.point_in_base_m), [u, v], atol=1e-6)


@pytest.mark.parametrize("u, v", [(-0.6, 100), (640, 100), (100, 480), (float("nan"), 3)])
def test_clicks_outside_the_image_are_refused(camera, u: float, v: float) -> None:
    base_from_camera, depth = camera
    with pytest.raises(ClickError) as err:
        point_from_click(depth, INTR, base_from_camera, u, v)
    assert err.value.reason == "outside_image"


def test_a_window_without_depth_is_refused(camera) -> None:
    base_from_camera, depth = camera
    holed = depth.copy()
    holed[190:211, 290:311] = 0.0
    with pytest.raises(ClickError) as err:
        point_from_click(holed, INTR, base_from_camera, 300, 200)
    assert err.value.reason == "no_depth"
    holed[200, 300] = depth[200, 300]  # one lone reading is still not enough
    with pytest.raises(ClickError):
        point_from_click(holed, INTR, base_from_camera, 300, 200)


def test_a_few_dropouts_are_tolerated(camera) -> None:
    base_from_camera, depth = camera
    spotty = depth.copy()
    spotty[199:202, 299] = 0.0
    click = point_from_click(spotty, INTR, base_from_camera, 300, 200)
    assert click.pixels_used == 22


def test_clicks_on_a_depth_edge_are_refused(camera) -> None:
    base_from_camera, depth = camera
    edge_u, edge_v = pixel_of(base_from_camera, np.array([0.5, -0.05, BOX_TOP_Z_M]))  # front edge of the box top
    with pytest.raises(ClickError) as err:
        point_from_click(depth, INTR, base_from_camera, edge_u, edge_v + 0.5)
    assert err.value.reason == "depth_edge"
    # a few pixels further onto the box the same click is fine and lands on the box top
    u, v = pixel_of(base_from_camera, np.array([0.5, -0.04, BOX_TOP_Z_M]))
    assert abs(point_from_click(depth, INTR, base_from_camera, u, v).point_in_base_m[2] - BOX_TOP_Z_M) < 2e-3


def test_an_isolated_outlier_pixel_under_the_click_is_refused(camera) -> None:
    base_from_camera, depth = camera
    spike = depth.copy()
    spike[200, 300] -= 0.2
    with pytest.raises(ClickError) as err:
        point_from_click(spike, INTR, base_from_camera, 300, 200)
    assert err.value.reason == "depth_edge"
    spike[200, 300], spike[198, 298] = depth[200, 300], depth[198, 298] - 0.2  # off-centre: discarded
    assert point_from_click(spike, INTR, base_from_camera, 300, 200).pixels_used == 24


def noisy(depth: np.ndarray, rng: np.random.Generator, sigma_m: float) -> np.ndarray:
    return depth + rng.normal(0.0, sigma_m, depth.shape)


def rms(errors: list[np.ndarray]) -> float:
    return float(np.sqrt(np.mean(np.sum(np.square(np.reshape(errors, (len(errors), -1))), axis=1))))


def test_fusing_n_frames_reduces_the_error_by_about_sqrt_n() -> None:
    base_from_camera = look_at(np.array([0.45, -0.6, 0.75]), np.array([0.45, 0.0, 0.11]))
    depth = render_depth(SMALL, base_from_camera)
    rng = np.random.default_rng(7)
    u, v = pixel_of(base_from_camera, np.array([0.4, 0.05, TABLE_Z_M]), SMALL)
    reference = np.array([0.4, 0.05, TABLE_Z_M])
    n, trials = 9, 100
    single, fused, stacked, averaged = [], [], [], []
    for _ in range(trials):
        frames = [noisy(depth, rng, 0.006) for _ in range(n)]
        clicks = [point_from_click(f, SMALL, base_from_camera, u, v) for f in frames]
        single.append(clicks[0].point_in_base_m - reference)
        fused.append(fuse_points(clicks).point_in_base_m - reference)
        stacked.append(point_from_frames(frames, SMALL, base_from_camera, u, v).point_in_base_m - reference)
        averaged.append(
            point_from_frames(frames, SMALL, base_from_camera, u, v, combine="mean").point_in_base_m - reference
        )
    ratio = rms(fused) / rms(single)
    assert 0.7 / np.sqrt(n) < ratio < 1.4 / np.sqrt(n), ratio
    assert rms(averaged) < 1.4 * rms(single) / np.sqrt(n)
    assert rms(stacked) < 1.8 * rms(single) / np.sqrt(n)  # a per-pixel median is ~25 % noisier than a mean
    # the reported uncertainty along the ray (where depth noise acts) is honest within ~2x
    ray = reference - base_from_camera[:3, 3]
    ray /= np.linalg.norm(ray)
    predicted = np.sqrt(ray @ clicks[0].covariance_in_base_m2 @ ray)
    assert 0.5 < predicted / rms([e @ ray for e in single]) < 2.0


def test_frames_with_dropouts_combine_per_pixel(camera) -> None:
    base_from_camera, depth = camera
    point = np.array([0.42, 0.1, TABLE_Z_M])
    u, v = pixel_of(base_from_camera, point)
    frames = [depth.copy() for _ in range(3)]
    frames[0][int(v) - 3 : int(v) + 4, int(u) - 3 : int(u) + 4] = 0.0  # one frame lost the whole window
    frames[1][int(v), int(u)] = np.nan
    for combine in ("median", "mean"):
        click = point_from_frames(frames, INTR, base_from_camera, u, v, combine=combine)
        assert np.linalg.norm(click.point_in_base_m - point) < 1e-6 and click.pixels_used == 25
    depth_intr = PinholeIntrinsics(320, 240, 260.0, 260.0, 159.5, 119.5)
    color_from_depth = pose(None, np.array([-0.051, 0.0, 0.0]))
    separate = render_depth(depth_intr, base_from_camera @ color_from_depth)
    click = point_from_frames(
        [separate, separate],
        INTR,
        base_from_camera,
        u,
        v,
        depth_intrinsics=depth_intr,
        color_from_depth=color_from_depth,
    )
    assert np.linalg.norm(click.point_in_base_m - point) < 1e-6
    with pytest.raises(ValueError):
        point_from_frames([], INTR, base_from_camera, u, v)


def test_fusing_two_cameras_beats_either() -> None:
    base_a = look_at(np.array([0.45, -0.6, 0.75]), np.array([0.45, 0.0, 0.11]))
    base_b = look_at(np.array([0.9, 0.5, 0.7]), np.array([0.45, 0.0, 0.11]))
    depth_a, depth_b = render_depth(SMALL, base_a), render_depth(SMALL, base_b)
    point = np.array([0.38, -0.15, TABLE_Z_M])
    rng = np.random.default_rng(3)
    precise = ClickConfig(pixel_sigma_px=0.05)  # the test clicks are exact: only depth is noisy
    errors: dict[str, list] = {"a": [], "b": [], "fused": []}
    for _ in range(100):
        a = point_from_click(
            noisy(depth_a, rng, 0.008), SMALL, base_a, *pixel_of(base_a, point, SMALL), camera="a", config=precise
        )
        b = point_from_click(
            noisy(depth_b, rng, 0.008), SMALL, base_b, *pixel_of(base_b, point, SMALL), camera="b", config=precise
        )
        fused = fuse_points([a, b])
        assert fused.cameras == ("a", "b")
        for key, p in (("a", a.point_in_base_m), ("b", b.point_in_base_m), ("fused", fused.point_in_base_m)):
            errors[key].append(p - point)
    result = {k: rms(e) for k, e in errors.items()}
    # the rays cross at ~80 deg: each camera's precise direction fixes the other's depth
    assert result["fused"] < 0.5 * min(result["a"], result["b"]), result


def test_plain_arrays_are_averaged_with_weights() -> None:
    pts = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(fuse_points(pts).point_in_base_m, [0.5, 0.0, 0.0])
    np.testing.assert_allclose(fuse_points(pts, weights=np.array([3.0, 1.0])).point_in_base_m, [0.25, 0.0, 0.0])
    with pytest.raises(ValueError):
        fuse_points(np.zeros((0, 3)))


def test_reach_violation_is_conservative_and_says_why() -> None:
    assert reach_violation(np.array([0.45, 0.0, 0.2])) is None
    far = reach_violation(np.array([0.9, 0.0, 0.2]))
    assert far is not None and "from the shoulder" in far
    assert "below the table top" in reach_violation(np.array([0.45, 0.0, 0.05]))
    assert "below the floor" in reach_violation(np.array([0.25, 0.3, -0.05]))
    assert reach_violation(np.array([0.45, 0.0, TABLE_Z_M - 0.005])) is None  # depth noise on the surface


def test_default_table_matches_the_scene() -> None:
    (table,) = [o for o in scene_obstacles(SCENE_MJCF) if o.name == "table_top"]
    half = np.asarray(table.geometry.halfSide)
    centre = table.base_from_obstacle[:3, 3]
    assert DEFAULT_TABLE.x_range_m == pytest.approx((centre[0] - half[0], centre[0] + half[0]))
    assert DEFAULT_TABLE.y_range_m == pytest.approx((centre[1] - half[1], centre[1] + half[1]))
    assert DEFAULT_TABLE.top_z_m == pytest.approx(centre[2] + half[2])
