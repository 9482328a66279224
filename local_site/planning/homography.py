"""Overhead-camera floor calibration and obstacle colour masks (seed 004 III-C).

``floor_from_image`` is a 3x3 homography mapping pixels (u, v, 1) to floor metres
(x, y, 1) up to scale; it is computed by OpenCV from >= 4 correspondences, never by hand.
It only describes the floor plane: anything standing on the floor maps to where its
pixels' rays hit the floor, which is why obstacle masks should be taken at their base.
"""

from __future__ import annotations

from collections.abc import Sequence
from itertools import combinations

import cv2
import numpy as np

# Three points spanning less than this fraction of the squared spread count as collinear.
_COLLINEAR_REL_AREA = 1e-3


def _as_points(points: np.ndarray, name: str, min_count: int = 1) -> np.ndarray:
    p = np.asarray(points, dtype=float)
    if p.ndim == 1 and p.shape[0] == 2:
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < min_count:
        raise ValueError(f"{name} must be (N>={min_count}, 2), got shape {np.shape(points)}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} contains NaN or inf")
    return p


def _check_spread(p: np.ndarray, name: str) -> None:
    """No three points collinear (which includes repeated points): a homography needs a quad."""
    spread = float(np.max(np.ptp(p, axis=0))) ** 2
    if spread <= 0.0:
        raise ValueError(f"{name}: all points coincide")
    for i, j, k in combinations(range(len(p)), 3):
        (ax, ay), (bx, by) = p[j] - p[i], p[k] - p[i]
        area = 0.5 * abs(ax * by - ay * bx)
        if area < _COLLINEAR_REL_AREA * spread:
            raise ValueError(f"{name}: points {i}, {j}, {k} are (nearly) collinear")


def floor_homography(image_points: np.ndarray, floor_points_m: np.ndarray) -> np.ndarray:
    """``floor_from_image`` from four (or more) pixel <-> floor correspondences, in order.

    Raises ValueError for wrong shapes, NaN, collinear or repeated points, and for
    correspondences whose order is inconsistent (the quad would fold over the horizon).
    """
    uv = _as_points(image_points, "image_points", 4)
    xy = _as_points(floor_points_m, "floor_points_m", 4)
    if len(uv) != len(xy):
        raise ValueError(f"{len(uv)} image points but {len(xy)} floor points")
    if len(uv) <= 6:  # the pairwise check is cheap for a handful of calibration points
        _check_spread(uv, "image_points")
        _check_spread(xy, "floor_points_m")
    if len(uv) == 4:
        h = cv2.getPerspectiveTransform(uv.astype(np.float32), xy.astype(np.float32))
    else:
        h, _ = cv2.findHomography(uv, xy, method=0)
    if h is None or not np.all(np.isfinite(h)) or abs(np.linalg.det(h)) < 1e-12:
        raise ValueError("the correspondences do not determine a homography")
    # All calibration pixels must lie on the same side of the horizon (same sign of w),
    # otherwise two points were given in the wrong order.
    w = np.hstack((uv, np.ones((len(uv), 1)))) @ h[2]
    if not (np.all(w > 0) or np.all(w < 0)):
        raise ValueError("inconsistent correspondences: the point order differs between image and floor")
    return h / h[2, 2] if abs(h[2, 2]) > 1e-12 else h


def image_to_floor(floor_from_image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N, 2) or (2,) pixels -> floor (x, y) metres, same leading shape."""
    p = _as_points(uv, "uv")
    out = cv2.perspectiveTransform(p[None].astype(np.float64), np.asarray(floor_from_image, float))[0]
    return out.reshape(np.shape(uv))


def floor_to_image(floor_from_image: np.ndarray, xy_m: np.ndarray) -> np.ndarray:
    """(N, 2) or (2,) floor points in metres -> pixels (u, v), same leading shape."""
    p = _as_points(xy_m, "xy_m")
    image_from_floor = np.linalg.inv(np.asarray(floor_from_image, float))
    return cv2.perspectiveTransform(p[None].astype(np.float64), image_from_floor)[0].reshape(np.shape(xy_m))


def hsv_obstacle_mask(
    rgb: np.ndarray, hsv_ranges: Sequence[tuple[Sequence[int], Sequence[int]]], *, open_px: int = 3, close_px: int = 5
) -> np.ndarray:
    """(H, W) bool mask of pixels inside any of the HSV ranges, cleaned up.

    ``rgb`` is (H, W, 3) uint8 in RGB order. Ranges are OpenCV HSV (H in 0..179, S and V in
    0..255), inclusive; red wraps around hue 0, so give it as two ranges. An opening with an
    ``open_px`` square removes speckle, then a closing with ``close_px`` fills small holes
    (0 disables either).
    """
    image = np.asarray(rgb)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"rgb must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
    if not hsv_ranges:
        raise ValueError("hsv_ranges is empty")
    hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV)
    mask = np.zeros(image.shape[:2], np.uint8)
    for lo, hi in hsv_ranges:
        lo_a, hi_a = np.asarray(lo, np.uint8), np.asarray(hi, np.uint8)
        if lo_a.shape != (3,) or hi_a.shape != (3,) or np.any(lo_a > hi_a):
            raise ValueError(f"HSV range must be two (3,) bounds with lo <= hi, got {lo!r}, {hi!r}")
        mask |= cv2.inRange(hsv, lo_a, hi_a)
    if open_px > 1:
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((open_px, open_px), np.uint8))
    if close_px > 1:
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((close_px, close_px), np.uint8))
    return mask > 0
