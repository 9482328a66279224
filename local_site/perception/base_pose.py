"""The base's planar pose (x, y, yaw) in the world, seen by the overhead RGB-D camera.

Odometry drifts (wheel slip, a wheel radius off by a percent); the overhead camera is
calibrated to the world from the floor markers, so a fit of the base in its depth image
gives a pose that does not drift. No marker is needed on the robot: the depth image is
lifted to the world (as the floor map does), the points in the height band of the base's
platform (common/robot/youbot.xml: a 0.58 x 0.38 m box, z 0.06..0.10) near the predicted
pose are rasterised on the floor, and OpenCV's least-area rectangle is fitted to the blob
there. The arm rises above the band (its mount is on the platform top), the bottles and the
box stay below it, and the clutter keeps its distance from the base, so the blob is the
platform. A rectangle is symmetric: its long side gives the yaw mod pi, and the predicted
(odometry) yaw picks which way the base faces. A fit whose size is not the footprint
(the base hidden under something, half out of view, merged with another thing) is refused
with the reason: a wrong pose is worse than none.

``world_from_odom_of`` and ``update_world_from_odom`` turn such fits into the correction
the planner applies to the odometry (planar, filtered, gated).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from common.camera_model import PinholeIntrinsics, back_project_many, project
from common.transforms import compose_planar, invert, invert_planar, transform_points, wrap_angle


@dataclass(frozen=True)
class BasePoseConfig:
    footprint_m: tuple[float, float] = (0.58, 0.38)  # the platform (length along x, width)
    min_height_m: float = 0.065  # platform z 0.06..0.10; the bottles' tops are at 0.06
    max_height_m: float = 0.13  # the arm mount plate ends at 0.11; the arm links are higher
    search_radius_m: float = 0.6  # around the predicted pose
    resolution_m: float = 0.01  # of the floor raster
    min_points_per_cell: int = 2  # a lone noisy reading is not the base
    size_tolerance_m: float = 0.04  # on each side of the rectangle
    min_fill: float = 0.6  # blob cells / rectangle cells (the arm hides part of the top)
    depth_stride: int = 2

    def __post_init__(self) -> None:
        if self.min_height_m >= self.max_height_m or self.resolution_m <= 0 or self.depth_stride < 1:
            raise ValueError("need min_height_m < max_height_m, resolution_m > 0 and depth_stride >= 1")


@dataclass(frozen=True)
class BasePoseFit:
    """One frame's fit; ``ok`` False (with ``reason``) when refused, the numbers then as far as they got."""

    ok: bool
    reason: str
    x_m: float = 0.0
    y_m: float = 0.0
    yaw_rad: float = 0.0
    length_m: float = 0.0  # the fitted rectangle's long side
    width_m: float = 0.0
    fill: float = 0.0  # blob cells / rectangle cells

    @property
    def pose(self) -> np.ndarray:
        return np.array([self.x_m, self.y_m, self.yaw_rad])


def resolve_yaw(rect_angle_deg: float, rect_w: float, rect_h: float, predicted_yaw_rad: float) -> float:
    """The base's yaw from an OpenCV rotated rectangle: the direction of its long side
    (``cv2.minAreaRect``'s angle is that of its ``w`` side), the one of the two opposite
    directions nearer the predicted yaw."""
    long_axis = math.radians(rect_angle_deg) + (0.0 if rect_w >= rect_h else math.pi / 2)
    return min(
        (wrap_angle(long_axis), wrap_angle(long_axis + math.pi)), key=lambda a: abs(wrap_angle(a - predicted_yaw_rad))
    )


def fit_base_pose(
    points_world: np.ndarray, predicted: Sequence[float], config: BasePoseConfig = BasePoseConfig()
) -> BasePoseFit:
    """Fit the base's rectangle to world points (N, 3) near the predicted pose (x, y, yaw)."""
    cfg = config
    p = np.asarray(points_world, float).reshape(-1, 3)
    centre = np.asarray(predicted[:2], float)
    band = (p[:, 2] >= cfg.min_height_m) & (p[:, 2] <= cfg.max_height_m)
    xy = p[band, :2]
    xy = xy[np.linalg.norm(xy - centre, axis=1) <= cfg.search_radius_m]
    if len(xy) < 20:
        return BasePoseFit(
            False,
            f"only {len(xy)} points at the platform's height within {cfg.search_radius_m} m "
            "of the predicted pose: the base is hidden or not there",
        )
    r = cfg.search_radius_m
    n = int(math.ceil(2 * r / cfg.resolution_m))
    idx = np.floor((xy - (centre - r)) / cfg.resolution_m).astype(int)
    idx = idx[np.all((idx >= 0) & (idx < n), axis=1)]
    counts = np.zeros((n, n), np.int32)  # rows = y, cols = x
    np.add.at(counts, (idx[:, 1], idx[:, 0]), 1)
    cells = (counts >= cfg.min_points_per_cell).astype(np.uint8)
    cells = cv2.morphologyEx(cells, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))  # the depth stride leaves gaps
    count, labels, stats, _ = cv2.connectedComponentsWithStats(cells, connectivity=8)
    if count < 2:
        return BasePoseFit(False, "no blob at the platform's height near the predicted pose")
    biggest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    rows, cols = np.nonzero(labels == biggest)
    blob_xy = (np.stack((cols, rows), axis=1) + 0.5) * cfg.resolution_m + (centre - r)
    (cx, cy), (w, h), angle = cv2.minAreaRect(blob_xy.astype(np.float32))
    w, h = w + cfg.resolution_m, h + cfg.resolution_m  # cell centres to cell edges
    length, width = max(w, h), min(w, h)
    fill = float(len(blob_xy) * cfg.resolution_m**2 / max(length * width, 1e-9))
    yaw = resolve_yaw(angle, w, h, float(predicted[2]))
    fit = BasePoseFit(True, "", float(cx), float(cy), yaw, float(length), float(width), fill)
    want_l, want_w = cfg.footprint_m
    if abs(length - want_l) > cfg.size_tolerance_m or abs(width - want_w) > cfg.size_tolerance_m:
        return _refused(
            fit,
            f"the blob is {length:.2f} x {width:.2f} m, not the {want_l:.2f} x {want_w:.2f} m footprint "
            f"(within {cfg.size_tolerance_m:.2f} m)",
        )
    if fill < cfg.min_fill:
        return _refused(fit, f"the blob fills {fill:.0%} of its rectangle (< {cfg.min_fill:.0%}): not the platform")
    return fit


def _refused(fit: BasePoseFit, reason: str) -> BasePoseFit:
    return BasePoseFit(False, reason, fit.x_m, fit.y_m, fit.yaw_rad, fit.length_m, fit.width_m, fit.fill)


def search_window(
    intrinsics: PinholeIntrinsics, world_from_camera: np.ndarray, predicted: Sequence[float], config: BasePoseConfig
) -> tuple[int, int, int, int]:
    """(u0, v0, u1, v1): the pixels that can see the search disc around the predicted pose
    (the disc's bounding square at the floor and at the band's top, projected), so only
    they are lifted: a tenth of the image, on a machine short of CPU."""
    r, (x, y) = config.search_radius_m, (float(predicted[0]), float(predicted[1]))
    corners = np.array([[x + dx, y + dy, z] for dx in (-r, r) for dy in (-r, r) for z in (0.0, config.max_height_m)])
    in_camera = transform_points(invert(world_from_camera), corners)
    if np.any(in_camera[:, 2] <= 0):  # behind the camera: no window, the whole image
        return 0, 0, intrinsics.width, intrinsics.height
    uv = project(intrinsics, in_camera)
    u0, v0 = np.clip(np.floor(uv.min(axis=0)).astype(int), 0, [intrinsics.width, intrinsics.height])
    u1, v1 = np.clip(np.ceil(uv.max(axis=0)).astype(int) + 1, 0, [intrinsics.width, intrinsics.height])
    return int(u0), int(v0), int(u1), int(v1)


def base_pose_from_depth(
    depth_m: np.ndarray,
    intrinsics: PinholeIntrinsics,
    world_from_camera: np.ndarray,
    predicted: Sequence[float],
    config: BasePoseConfig = BasePoseConfig(),
) -> BasePoseFit:
    """``fit_base_pose`` on one overhead depth image, lifted through the calibrated camera pose
    (only the pixels of the search window)."""
    u0, v0, u1, v1 = search_window(intrinsics, world_from_camera, predicted, config)
    s = config.depth_stride
    v, u = np.mgrid[v0:v1:s, u0:u1:s]
    z = np.asarray(depth_m)[v0:v1:s, u0:u1:s].astype(float)
    ok = np.isfinite(z) & (z > 0)
    uv = np.stack((u[ok], v[ok]), axis=1)
    points = transform_points(world_from_camera, back_project_many(intrinsics, uv, z[ok]))
    return fit_base_pose(points, predicted, config)


# --- the odometry correction -----------------------------------------------------------


def world_from_odom_of(world_base: Sequence[float], odom_base: Sequence[float]) -> np.ndarray:
    """The correction one fit implies: world_from_base (camera) @ inverse(odom_from_base) (odometry)."""
    return compose_planar(world_base, invert_planar(odom_base))


@dataclass(frozen=True)
class CorrectionConfig:
    gate_m: float = 0.15  # a fit farther than this from the corrected odometry is ignored
    gate_rad: float = math.radians(10.0)
    gain: float = 0.5  # low-pass: the share of each fit's correction taken at once (fits are good to ~5 mm;
    # a drifting odometry makes the filter lag by (1 - gain) / gain frames of drift)


def update_world_from_odom(
    world_from_odom: Sequence[float],
    fit_world_base: Sequence[float],
    odom_base: Sequence[float],
    config: CorrectionConfig = CorrectionConfig(),
) -> tuple[np.ndarray, str]:
    """The filtered correction after one camera fit, and "" or why the fit was ignored.

    ``odom_base`` is the odometry pose at the fit's frame time. The prediction is
    world_from_odom @ odom_base; a fit jumping from it by more than the gate is an outlier
    (a bad frame, the wrong blob) and changes nothing. Otherwise the correction moves
    ``gain`` of the way to the one this fit implies (translation and yaw separately, the
    yaw the short way round)."""
    current = np.asarray(world_from_odom, float)
    predicted = compose_planar(current, odom_base)
    jump = np.asarray(fit_world_base, float) - predicted
    jump_m, jump_rad = float(np.hypot(jump[0], jump[1])), abs(wrap_angle(float(jump[2])))
    if jump_m > config.gate_m or jump_rad > config.gate_rad:
        return current.copy(), (
            f"the camera pose is {jump_m:.3f} m / {math.degrees(jump_rad):.1f} deg from the "
            f"prediction (gate {config.gate_m:.2f} m / {math.degrees(config.gate_rad):.0f} deg)"
        )
    target = world_from_odom_of(fit_world_base, odom_base)
    out = current + config.gain * (target - current)
    out[2] = wrap_angle(float(current[2] + config.gain * wrap_angle(float(target[2] - current[2]))))
    return out, ""
