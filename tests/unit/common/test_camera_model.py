import math

import numpy as np
import pytest

from common.camera_model import (
    OPENGL_FROM_OPENCV,
    PinholeIntrinsics,
    back_project,
    back_project_many,
    depth_to_points,
    intrinsics_from_fovy,
    project,
    world_from_camera_cv,
)

INTR = PinholeIntrinsics(width=640, height=480, fx=500.0, fy=510.0, cx=319.5, cy=239.5)


def test_K_and_contains() -> None:
    assert np.allclose(INTR.K, [[500, 0, 319.5], [0, 510, 239.5], [0, 0, 1]])
    assert INTR.contains(0, 0) and INTR.contains(639.4, 479.4) and INTR.contains(-0.5, -0.5)
    assert not INTR.contains(639.5, 10) and not INTR.contains(10, -0.6)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(width=0),
        dict(height=-1),
        dict(width=640.0),
        dict(fx=0.0),
        dict(fy=-1.0),
        dict(cx=math.nan),
        dict(fx=math.inf),
        dict(cy="1"),
    ],
)
def test_intrinsics_validation(kwargs: dict) -> None:
    base = dict(width=640, height=480, fx=500.0, fy=500.0, cx=319.5, cy=239.5)
    with pytest.raises(ValueError):
        PinholeIntrinsics(**{**base, **kwargs})


def test_project_back_project_round_trip() -> None:
    rng = np.random.default_rng(0)
    points = np.column_stack((rng.uniform(-1, 1, 100), rng.uniform(-1, 1, 100), rng.uniform(0.3, 5, 100)))
    uv = project(INTR, points)
    assert np.allclose(back_project_many(INTR, uv, points[:, 2]), points)
    assert np.allclose(back_project(INTR, *uv[7], points[7, 2]), points[7])


def test_project_known_and_behind() -> None:
    uv = project(INTR, np.array([[0.0, 0.0, 2.0], [1.0, -0.5, 2.0], [0.0, 0.0, -1.0]]))
    assert np.allclose(uv[0], [319.5, 239.5])
    assert np.allclose(uv[1], [319.5 + 250.0, 239.5 - 127.5])  # x right, y down
    assert np.isnan(uv[2]).all()


def test_depth_to_points_skips_invalid_and_strides() -> None:
    depth = np.full((480, 640), 2.0, dtype=np.float32)
    depth[0, 0] = 0.0
    depth[1, 1] = np.nan
    points = depth_to_points(INTR, depth)
    assert points.shape == (480 * 640 - 2, 3)
    assert np.allclose(points[:, 2], 2.0)  # depth is z, not ray length
    strided = depth_to_points(INTR, depth, stride=4)
    assert strided.shape == (120 * 160 - 1, 3)  # (0, 0) is sampled and invalid
    with pytest.raises(ValueError):
        depth_to_points(INTR, depth[:10])


def test_intrinsics_from_fovy() -> None:
    intr = intrinsics_from_fovy(640, 480, 90.0)
    assert intr.fx == pytest.approx(240.0) and intr.fy == pytest.approx(240.0)
    assert (intr.cx, intr.cy) == (319.5, 239.5)
    with pytest.raises(ValueError):
        intrinsics_from_fovy(640, 480, 0.0)


def test_world_from_camera_cv_known_pose() -> None:
    # A MuJoCo camera at (1, 2, 3) looking along world +x with world +z up:
    # its OpenGL axes in world are x = -y_world, y = +z_world, -z (view) = +x_world.
    cam_xmat = np.column_stack(([0, -1, 0], [0, 0, 1], [-1, 0, 0])).reshape(9)
    w_from_c = world_from_camera_cv(np.array([1.0, 2.0, 3.0]), cam_xmat)
    # OpenCV: z forward -> world +x, x right -> world -y, y down -> world -z.
    assert np.allclose(w_from_c[:3, :3], np.column_stack(([0, -1, 0], [0, 0, -1], [1, 0, 0])))
    assert np.allclose(w_from_c @ [0, 0, 2, 1], [3, 2, 3, 1])  # 2 m ahead
    assert np.allclose(OPENGL_FROM_OPENCV @ OPENGL_FROM_OPENCV, np.eye(3))
