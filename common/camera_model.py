"""Pinhole camera model shared by both sites.

Convention, stated once: camera frames are **OpenCV** frames (x right, y down, z forward
along the optical axis). Depth is the z coordinate in that frame (distance along the optical
axis), not the length of the ray. Pixel centres sit at integer (u, v): u is the column, v
the row, and the image covers [-0.5, width - 0.5) x [-0.5, height - 0.5).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# MuJoCo (OpenGL) cameras look along -z with y up; OpenCV looks along +z with y down.
# This rotation maps OpenCV camera axes to OpenGL camera axes (it is its own inverse).
OPENGL_FROM_OPENCV: np.ndarray = np.diag([1.0, -1.0, -1.0])
OPENGL_FROM_OPENCV.setflags(write=False)


@dataclass(frozen=True)
class PinholeIntrinsics:
    """Intrinsics of an undistorted pinhole camera, in pixels."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if not isinstance(value, (int, float, np.number)) or not math.isfinite(value):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the standard name
        """The 3x3 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def contains(self, u: float, v: float) -> bool:
        """Whether pixel coordinate (u, v) falls inside the image."""
        return bool(-0.5 <= u < self.width - 0.5 and -0.5 <= v < self.height - 0.5)


def intrinsics_from_fovy(width: int, height: int, fovy_deg: float) -> PinholeIntrinsics:
    """Intrinsics of a MuJoCo-style camera: square pixels, vertical field of view, centred."""
    if not 0.0 < fovy_deg < 180.0:
        raise ValueError(f"fovy_deg must be in (0, 180), got {fovy_deg}")
    f = (height / 2.0) / math.tan(math.radians(fovy_deg) / 2.0)
    return PinholeIntrinsics(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0)


def project(intr: PinholeIntrinsics, points_in_camera: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points -> (N, 2) pixels (u, v). Points with z <= 0 give NaN."""
    p = np.asarray(points_in_camera, dtype=float).reshape(-1, 3)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack((intr.fx * p[:, 0] / z + intr.cx, intr.fy * p[:, 1] / z + intr.cy), axis=1)
    uv[z <= 0] = np.nan  # behind the camera: no image point
    return uv


def back_project(intr: PinholeIntrinsics, u: float, v: float, depth_m: float) -> np.ndarray:
    """Pixel (u, v) at depth ``depth_m`` (along z) -> (3,) point in the camera frame."""
    return back_project_many(intr, np.array([[u, v]], dtype=float), np.array([depth_m]))[0]


def back_project_many(intr: PinholeIntrinsics, uv: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
    """(N, 2) pixels with (N,) depths along z -> (N, 3) points in the camera frame."""
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    z = np.asarray(depth_m, dtype=float).reshape(-1)
    if z.shape[0] != uv.shape[0]:
        raise ValueError(f"got {uv.shape[0]} pixels but {z.shape[0]} depths")
    x = (uv[:, 0] - intr.cx) / intr.fx * z
    y = (uv[:, 1] - intr.cy) / intr.fy * z
    return np.stack((x, y, z), axis=1)


def depth_to_points(intr: PinholeIntrinsics, depth_m: np.ndarray, stride: int = 1) -> np.ndarray:
    """(H, W) depth image -> (M, 3) camera-frame points, every ``stride``-th pixel.

    Pixels with zero, negative or non-finite depth are invalid and skipped.
    """
    depth = np.asarray(depth_m)
    if depth.shape != (intr.height, intr.width):
        raise ValueError(f"depth shape {depth.shape} != {(intr.height, intr.width)}")
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    z = depth[::stride, ::stride].astype(np.float64)
    v, u = np.mgrid[0 : intr.height : stride, 0 : intr.width : stride]
    valid = np.isfinite(z) & (z > 0)
    uv = np.stack((u[valid], v[valid]), axis=1)
    return back_project_many(intr, uv, z[valid])


def world_from_camera_cv(cam_xpos: np.ndarray, cam_xmat: np.ndarray) -> np.ndarray:
    """4x4 world_from_camera in the OpenCV convention from MuJoCo ``cam_xpos``/``cam_xmat``.

    MuJoCo's ``cam_xmat`` (row-major 3x3) has the OpenGL camera axes as columns.
    """
    out = np.eye(4)
    out[:3, :3] = np.asarray(cam_xmat, dtype=float).reshape(3, 3) @ OPENGL_FROM_OPENCV
    out[:3, 3] = np.asarray(cam_xpos, dtype=float).reshape(3)
    return out
