"""Find the blue marker sphere in one registered RGB-D frame: its centre in the camera frame.

Steps: HSV colour filter -> largest connected blob -> holes filled (a specular highlight is
not the background) -> sub-pixel centroid from image moments -> the blob's pixels with
depth, back-projected -> a sphere of the known radius fitted to them -> its centre.

Why a sphere fit, not "back-project the centroid at the median depth, add the radius":
- the camera sees a cap of the sphere, so the median surface depth lies about r/sqrt(2)
  in front of the centre, not r: adding r would be ~6 mm off for a 2 cm ball;
- the colour image arrives as 4:2:0 JPEG: chroma is at half resolution and is re-attached
  to each pixel's own luma, so the dark grey arm links next to the ball turn saturated blue
  while the bright floor does not. The colour blob grows towards dark neighbours and its
  centroid moved by up to 0.6 px (1.7 mm at 1.2 m) in renders of the scene, which alone
  gave 5 mm / 0.3 deg registration errors.
Depth travels losslessly (16-bit PNG), so the centre comes from depth alone: a sphere of
the known radius is fitted to the blob's 3D points, first by distance to the sphere
(robust, converges from a rough start), then by range along each pixel's ray, which is
the direction depth noise acts in (distance residuals are biased by that noise near the
rim: 0.2 mm too close at 1.2 m). Every point lies on the sphere under perspective, so the
model is exact, and the sloped part of the cap fixes the lateral position. Colour only
says which pixels to use; points off the sphere (an arm link behind it, seen through the
bled blob) are dropped as outliers. On renders of the scene through JPEG and Kinect-like
depth noise: ~0.2 mm per frame, bias < 0.05 mm; 8 stops x 6 frames gave 0.2-0.3 mm and
0.015 deg for the whole registration.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from common.camera_model import PinholeIntrinsics, back_project_many


class MarkerError(ValueError):
    """The marker could not be measured in this frame; ``cause`` is a short stable tag
    (not_found, too_small, border, no_depth, bad_fit)."""

    def __init__(self, message: str, *, cause: str) -> None:
        super().__init__(message)
        self.cause = cause


@dataclass(frozen=True)
class MarkerConfig:
    # OpenCV HSV (H 0..179). The marker (rgba 0.1 0.2 0.9) renders at H ~116, S ~220.
    hsv_lower: tuple[int, int, int] = (100, 120, 40)
    hsv_upper: tuple[int, int, int] = (130, 255, 255)
    radius_m: float = 0.02
    min_area_px: int = 40
    border_margin_px: int = 2  # a blob this close to the image edge may be cut off
    dilate_px: int = 1  # take a ring around the blob too: rim pixels fix the lateral position
    min_depth_pixels: int = 20
    inlier_floor_m: float = 0.004  # sphere residuals below this are never outliers
    outlier_sigmas: float = 3.0
    fit_iterations: int = 15
    min_incidence_cos: float = 0.1  # rays grazing the ball more steeply are left out of the range fit
    max_sphere_to_plane_rms: float = 0.8  # 0.4..0.6 for the ball at 1.2..1.5 m with Kinect noise

    def __post_init__(self) -> None:
        if len(self.hsv_lower) != 3 or len(self.hsv_upper) != 3:
            raise ValueError("hsv_lower and hsv_upper need three values (H, S, V)")
        if any(lo > hi for lo, hi in zip(self.hsv_lower, self.hsv_upper)):
            raise ValueError(f"hsv_lower {self.hsv_lower} must not exceed hsv_upper {self.hsv_upper}")
        if self.radius_m <= 0 or self.min_area_px < 1 or self.min_depth_pixels < 4 or self.dilate_px < 0:
            raise ValueError("radius_m, min_area_px must be positive, min_depth_pixels >= 4, dilate_px >= 0")
        if self.inlier_floor_m <= 0 or self.outlier_sigmas <= 0 or self.fit_iterations < 1:
            raise ValueError("inlier_floor_m, outlier_sigmas and fit_iterations must be positive")
        if not 0 <= self.min_incidence_cos < 1 or self.max_sphere_to_plane_rms <= 0:
            raise ValueError("min_incidence_cos must be in [0, 1) and max_sphere_to_plane_rms positive")


@dataclass(frozen=True)
class MarkerDetection:
    centre_in_camera_m: np.ndarray  # (3,) sphere centre, OpenCV camera frame
    centroid_uv: tuple[float, float]  # colour blob centroid, pixels (for display)
    area_px: int
    depth_pixels: int  # points the sphere fit kept
    rms_m: float  # of the kept points' distances to the fitted sphere


def marker_mask(rgb: np.ndarray, config: MarkerConfig) -> np.ndarray:
    """uint8 mask (255 = marker colour) of an (H, W, 3) RGB image."""
    hsv = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)
    return cv2.inRange(hsv, np.array(config.hsv_lower, np.uint8), np.array(config.hsv_upper, np.uint8))


def largest_blob(mask: np.ndarray, config: MarkerConfig) -> np.ndarray:
    """0/1 uint8 image of the largest blob of ``mask``, holes filled; MarkerError if unfit."""
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if count <= 1:
        raise MarkerError("no marker-coloured pixels in the image", cause="not_found")
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    area = int(stats[best, cv2.CC_STAT_AREA])
    if area < config.min_area_px:
        raise MarkerError(
            f"largest marker-coloured blob has {area} px, fewer than {config.min_area_px}", cause="too_small"
        )
    x, y, w, h = (
        int(stats[best, i]) for i in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT)
    )
    m = config.border_margin_px
    if x < m or y < m or x + w > mask.shape[1] - m or y + h > mask.shape[0] - m:
        raise MarkerError(f"marker blob at x {x}..{x + w}, y {y}..{y + h} touches the image border", cause="border")
    blob = (labels == best).astype(np.uint8)
    contours, _ = cv2.findContours(blob, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    filled = np.zeros_like(blob)
    cv2.drawContours(filled, contours, -1, 1, thickness=cv2.FILLED)
    return filled


def _on_sphere(residual_m: np.ndarray, previous: np.ndarray, config: MarkerConfig) -> np.ndarray:
    """Points within ``outlier_sigmas`` robust stds (of the previous inliers) of the sphere."""
    kept = residual_m[previous]
    spread_m = 1.4826 * float(np.median(np.abs(kept - np.median(kept))))
    return np.abs(residual_m) <= max(config.outlier_sigmas * spread_m, config.inlier_floor_m)


def fit_sphere_known_radius(
    points_m: np.ndarray, centre_guess_m: np.ndarray, config: MarkerConfig
) -> tuple[np.ndarray, np.ndarray, float]:
    """Robust Gauss-Newton for the centre c of a sphere of radius r through ``points_m``.

    Returns (centre, inlier mask, rms of the inliers' residuals |p - c| - r).
    """
    centre = np.asarray(centre_guess_m, dtype=float).copy()
    keep = np.ones(len(points_m), dtype=bool)
    for _ in range(config.fit_iterations):
        offsets = points_m - centre
        dist = np.maximum(np.linalg.norm(offsets, axis=1), 1e-9)
        residual = dist - config.radius_m
        keep = _on_sphere(residual, keep, config)
        if keep.sum() < config.min_depth_pixels:
            break
        jac = -offsets[keep] / dist[keep, None]  # d(|p - c| - r)/dc
        step, *_ = np.linalg.lstsq(jac, -residual[keep], rcond=None)
        centre += step
        if np.linalg.norm(step) < 1e-6:
            break
    residual = np.linalg.norm(points_m - centre, axis=1) - config.radius_m
    keep = _on_sphere(residual, keep if keep.any() else np.ones_like(keep), config)
    return centre, keep, float(np.sqrt(np.mean(residual[keep] ** 2))) if keep.any() else float("inf")


def refine_along_rays(
    points_m: np.ndarray, centre_m: np.ndarray, config: MarkerConfig
) -> tuple[np.ndarray, np.ndarray, float]:
    """Refit the centre with residuals along each pixel's ray (measured minus predicted range).

    Depth noise moves a point along its ray, not towards the centre; near the rim that
    pushes points outside the sphere either way, so radial residuals are biased (the centre
    came out ~0.2 mm too close at 1.2 m). Range residuals are not. Rays that graze the
    predicted sphere (cos of the incidence angle below ``min_incidence_cos``) are left out:
    the range is too non-linear there. Returns (centre, used mask, rms range residual).
    """
    r = config.radius_m
    ranges = np.linalg.norm(points_m, axis=1)
    rays = points_m / ranges[:, None]
    centre = np.asarray(centre_m, dtype=float).copy()
    used = np.zeros(len(points_m), dtype=bool)
    residual = np.zeros(len(points_m))
    for _ in range(config.fit_iterations):
        along = rays @ centre
        disc = along**2 - centre @ centre + r * r  # (r cos(incidence))^2 where the ray hits
        hits = disc > (config.min_incidence_cos * r) ** 2
        root = np.sqrt(np.where(hits, disc, 1.0))
        residual = ranges - (along - root)
        used = hits & _on_sphere(residual, hits, config)
        if used.sum() < config.min_depth_pixels:
            break
        jac = rays - (along[:, None] * rays - centre) / root[:, None]  # d(predicted range)/dc
        step, *_ = np.linalg.lstsq(jac[used], residual[used], rcond=None)
        centre += step
        if np.linalg.norm(step) < 1e-7:
            break
    return centre, used, float(np.sqrt(np.mean(residual[used] ** 2))) if used.any() else float("inf")


def _plane_rms(points_m: np.ndarray) -> float:
    """Rms distance of the points to their least-squares plane."""
    singular = np.linalg.svd(points_m - points_m.mean(axis=0), compute_uv=False)
    return float(singular[-1] / np.sqrt(len(points_m)))


def find_marker(
    rgb: np.ndarray, depth_m: np.ndarray, intrinsics: PinholeIntrinsics, config: MarkerConfig = MarkerConfig()
) -> MarkerDetection:
    """The marker sphere's centre in the camera frame; raises MarkerError with the reason."""
    if rgb.shape[:2] != depth_m.shape or rgb.shape[:2] != (intrinsics.height, intrinsics.width):
        raise ValueError(
            f"rgb {rgb.shape}, depth {depth_m.shape} and intrinsics {intrinsics.width}x{intrinsics.height} disagree"
        )
    blob = largest_blob(marker_mask(rgb, config), config)
    moments = cv2.moments(blob, binaryImage=True)
    centroid = (moments["m10"] / moments["m00"], moments["m01"] / moments["m00"])

    region = blob
    if config.dilate_px > 0:
        region = cv2.dilate(blob, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * config.dilate_px + 1,) * 2))
    vs, us = np.nonzero(region)
    z = depth_m[vs, us].astype(np.float64)
    valid = np.isfinite(z) & (z > 0)
    if np.count_nonzero(valid) < config.min_depth_pixels:
        raise MarkerError(
            f"only {np.count_nonzero(valid)} marker pixels have depth, need {config.min_depth_pixels}", cause="no_depth"
        )
    points = back_project_many(intrinsics, np.stack((us[valid], vs[valid]), axis=1), z[valid])

    # Start on the centroid's ray, a little behind the median surface point.
    ray = np.array([(centroid[0] - intrinsics.cx) / intrinsics.fx, (centroid[1] - intrinsics.cy) / intrinsics.fy, 1.0])
    ray /= np.linalg.norm(ray)
    guess = ray * (float(np.median(points @ ray)) + 0.7 * config.radius_m)
    centre, keep, rms = fit_sphere_known_radius(points, guess, config)
    if keep.sum() >= config.min_depth_pixels:
        centre, keep, rms = refine_along_rays(points, centre, config)
    if keep.sum() < max(config.min_depth_pixels, len(points) // 2):
        raise MarkerError(
            f"only {int(keep.sum())} of {len(points)} depth pixels lie on a {config.radius_m} m sphere", cause="bad_fit"
        )
    # The centre must sit on the colour blob's ray, and the points must be curved like the
    # ball: a cap of radius r is ~r/4 rms away from its best plane, a flat blue patch is not.
    lateral_m = float(np.linalg.norm(centre - (centre @ ray) * ray))
    if lateral_m > config.radius_m:
        raise MarkerError(f"sphere fit is {1000 * lateral_m:.1f} mm off the colour blob's ray", cause="bad_fit")
    plane_rms_m = _plane_rms(points[keep])
    if rms > config.max_sphere_to_plane_rms * plane_rms_m:
        raise MarkerError(
            f"the marker pixels are flat (plane rms {1000 * plane_rms_m:.1f} mm, sphere rms "
            f"{1000 * rms:.1f} mm): not a {config.radius_m} m ball",
            cause="bad_fit",
        )
    return MarkerDetection(
        centre_in_camera_m=centre,
        centroid_uv=centroid,
        area_px=int(moments["m00"]),
        depth_pixels=int(keep.sum()),
        rms_m=rms,
    )
