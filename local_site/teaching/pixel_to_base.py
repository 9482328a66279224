"""A click on a colour image -> a point in the robot base frame (seed 000 §3.2, eqs. 2-7).

Chain: colour pixel (u, v) -> its depth pixel (eq. 2, here by re-projecting the colour ray
into the depth camera) -> depth from a robust window median -> point in the depth camera
(eq. 4) -> colour camera (eq. 5, ``color_from_depth``) -> base (eq. 6, ``base_from_camera``).
When colour and depth share one pixel grid (the default) steps 2 and 5 are identities.

Robustness: the window around the click keeps only depths within ``outlier_m`` of its
median, and a plane through those gives the depth at the exact sub-pixel click. A window
that is mostly invalid, split across a depth edge, or whose clicked pixel disagrees with
its surroundings is refused with a ``ClickError`` saying why. Every point carries a
covariance (depth noise along the camera ray, click noise across it) so ``fuse_points``
can combine frames and cameras by information (seed 000 §3.4: fused depth, lower error).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from common.camera_model import PinholeIntrinsics, back_project, project
from common.transforms import invert, transform_points
from local_site.teaching.ik import REACH_M, shoulder_in_base

CLICK_REASONS = ("outside_image", "outside_depth_image", "no_depth", "depth_edge")


class ClickError(ValueError):
    """A click that gives no trustworthy 3-D point; ``reason`` is one of ``CLICK_REASONS``."""

    def __init__(self, message: str, *, reason: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class ClickConfig:
    window_px: int = 2  # half size: a (2w+1)^2 window
    outlier_m: float = 0.03  # window pixels further than this from the median are discarded
    step_m: float = 0.0015  # off-plane residuals below this are never dropped (depth is quantised to 1 mm)
    min_valid_fraction: float = 0.25  # of the window, else "no_depth"
    min_inlier_fraction: float = 0.7  # of the valid pixels, else "depth_edge"
    min_depth_sigma_m: float = 0.0005  # floor for the per-pixel depth noise estimate
    pixel_sigma_px: float = 0.3  # click / registration uncertainty across the ray

    def __post_init__(self) -> None:
        if self.window_px < 0 or self.outlier_m <= 0 or self.min_depth_sigma_m <= 0 or self.pixel_sigma_px <= 0:
            raise ValueError("window_px >= 0 and outlier_m, min_depth_sigma_m, pixel_sigma_px > 0 are required")
        if not (0 < self.min_valid_fraction <= 1 and 0 < self.min_inlier_fraction <= 1):
            raise ValueError("min_valid_fraction and min_inlier_fraction must be in (0, 1]")


@dataclass(frozen=True)
class ClickPoint:
    point_in_base_m: np.ndarray  # (3,)
    point_in_camera_m: np.ndarray  # (3,) in the colour camera (OpenCV axes)
    depth_m: float  # the depth reading used (window plane at the click), in the depth camera
    pixels_used: int  # inliers of the window
    depth_sigma_m: float  # std of the estimate of depth_m
    covariance_in_base_m2: np.ndarray  # (3, 3)
    camera: str = ""


@dataclass(frozen=True)
class FusedPoint:
    point_in_base_m: np.ndarray  # (3,)
    covariance_in_base_m2: np.ndarray  # (3, 3)
    count: int
    cameras: tuple[str, ...]


def _window_depth(depth_m: np.ndarray, u: float, v: float, cfg: ClickConfig) -> tuple[float, int, float]:
    """(depth at (u, v), inliers used, std of that depth) from the window around (u, v).

    Robust first (median, drop pixels beyond ``outlier_m``), then a least-squares plane
    through the inliers in inverse depth (exact for planar surfaces) evaluated at the
    sub-pixel (u, v): on a slanted surface the bare median would only be the centre
    pixel's depth and would average the noise over far fewer pixels.
    """
    cu, cv = int(np.floor(u + 0.5)), int(np.floor(v + 0.5))  # the pixel whose area holds (u, v)
    r = cfg.window_px
    rows, cols = slice(max(cv - r, 0), cv + r + 1), slice(max(cu - r, 0), cu + r + 1)
    window = depth_m[rows, cols].astype(float)
    dv, du = np.meshgrid(
        np.arange(rows.start, rows.start + window.shape[0]) - v,
        np.arange(cols.start, cols.start + window.shape[1]) - u,
        indexing="ij",
    )
    ok = np.isfinite(window) & (window > 0)
    if not ok.any() or ok.sum() < cfg.min_valid_fraction * window.size:
        raise ClickError(
            f"only {ok.sum()} of {window.size} pixels around ({u:.1f}, {v:.1f}) have a depth reading", reason="no_depth"
        )
    median = float(np.median(window[ok]))
    inlier = ok & (np.abs(np.where(ok, window, median) - median) <= cfg.outlier_m)
    if inlier.sum() < cfg.min_inlier_fraction * ok.sum():
        raise ClickError(
            f"({u:.1f}, {v:.1f}) is on a depth edge: only {inlier.sum()} of {ok.sum()} depths "
            f"agree within {100 * cfg.outlier_m:.0f} cm",
            reason="depth_edge",
        )
    centre = float(depth_m[cv, cu])
    if np.isfinite(centre) and centre > 0 and abs(centre - median) > cfg.outlier_m:
        raise ClickError(
            f"the clicked pixel's depth {centre:.3f} m differs from its surroundings ({median:.3f} m)",
            reason="depth_edge",
        )
    n = int(inlier.sum())
    design = np.column_stack([np.ones(n), du[inlier], dv[inlier]])
    if n < 6 or np.linalg.matrix_rank(design) < 3:  # too few for a plane: the median it is
        return median, n, cfg.min_depth_sigma_m * np.sqrt(np.pi / 2.0 / n)
    inverse = 1.0 / window[inlier]
    coef, *_ = np.linalg.lstsq(design, inverse, rcond=None)
    # Then a few rounds of residual tests against the fitted plane: a small step inside
    # the window (the few-mm edge of a part next to the click) passes the coarse gate, and
    # pulls the first fit, so the worst pixels go first and the fit is redone.
    for _ in range(4):
        residual_m = np.abs(inverse - design @ coef) / float(coef[0]) ** 2
        keep = residual_m <= max(3.0 * 1.4826 * float(np.median(residual_m)), cfg.step_m)
        if keep.all() or keep.sum() < 6 or np.linalg.matrix_rank(design[keep]) < 3:
            break
        design, inverse, n = design[keep], inverse[keep], int(keep.sum())
        coef, *_ = np.linalg.lstsq(design, inverse, rcond=None)
    depth = 1.0 / float(coef[0])
    if abs(depth - median) > cfg.outlier_m:  # a wild fit means the window is not one surface
        raise ClickError(f"the depths around ({u:.1f}, {v:.1f}) do not form one surface", reason="depth_edge")
    residual_inv = inverse - design @ coef
    pixel_sigma = max(float(np.sqrt(residual_inv @ residual_inv / (n - 3))) * depth**2, cfg.min_depth_sigma_m)
    var_coef0 = float(np.linalg.inv(design.T @ design)[0, 0])
    return depth, n, pixel_sigma * np.sqrt(var_coef0)


def point_from_click(
    frame_depth_m: np.ndarray,
    intrinsics: PinholeIntrinsics,
    base_from_camera: np.ndarray,
    u: float,
    v: float,
    *,
    window_px: int | None = None,
    config: ClickConfig | None = None,
    depth_intrinsics: PinholeIntrinsics | None = None,
    color_from_depth: np.ndarray | None = None,
    camera: str = "",
) -> ClickPoint:
    """The base-frame point under colour pixel (u, v); sub-pixel (u, v) are used as given.

    ``frame_depth_m`` is on the depth camera's grid (``depth_intrinsics``, default: the
    colour intrinsics, i.e. registered). ``base_from_camera`` is the colour camera's pose.
    """
    cfg = config if config is not None else ClickConfig()
    if window_px is not None:
        cfg = replace(cfg, window_px=window_px)
    d_intr = depth_intrinsics if depth_intrinsics is not None else intrinsics
    depth_img = np.asarray(frame_depth_m)
    if depth_img.shape != (d_intr.height, d_intr.width):
        raise ValueError(f"depth image shape {depth_img.shape} != {(d_intr.height, d_intr.width)}")
    if not (np.isfinite(u) and np.isfinite(v) and intrinsics.contains(u, v)):
        raise ClickError(
            f"pixel ({u}, {v}) is outside the {intrinsics.width}x{intrinsics.height} image", reason="outside_image"
        )
    ray = back_project(intrinsics, u, v, 1.0)  # colour camera, z = 1
    if color_from_depth is None:
        depth, used, sigma = _window_depth(depth_img, u, v, cfg)
        point_cam, along_ray = ray * depth, ray  # d(point)/d(depth)
    else:
        point_cam, depth, used, sigma, along_ray = _depth_from_other_camera(
            depth_img, d_intr, color_from_depth, ray, cfg
        )
    cov_cam = _ray_covariance(point_cam, along_ray, sigma, cfg.pixel_sigma_px * point_cam[2] / intrinsics.fx)
    rot = np.asarray(base_from_camera, dtype=float)[:3, :3]
    return ClickPoint(
        transform_points(base_from_camera, point_cam), point_cam, depth, used, sigma, rot @ cov_cam @ rot.T, camera
    )


def _depth_from_other_camera(
    depth_img: np.ndarray, d_intr: PinholeIntrinsics, color_from_depth: np.ndarray, ray: np.ndarray, cfg: ClickConfig
) -> tuple[np.ndarray, float, int, float, np.ndarray]:
    """Separate depth camera: find t so the colour-ray point t*ray reads its own depth there.

    Fixed-point iteration: put the point on the ray, project it into the depth image
    (eq. 2), read the window depth d, solve z_depth(t) = d for t. Converges in 2-3 steps
    on smooth surfaces; failing to settle means the ray grazes a depth edge.
    """
    depth_from_color = invert(color_from_depth)
    rot, trans = depth_from_color[:3, :3], depth_from_color[:3, 3]
    dz_dt = float(rot[2] @ ray)  # depth-camera z per unit of t along the colour ray
    if dz_dt <= 1e-6:
        raise ClickError("the colour ray does not enter the depth camera's view", reason="outside_depth_image")
    coarse = depth_img[::8, ::8]
    coarse = coarse[np.isfinite(coarse) & (coarse > 0)]
    t = (float(np.median(coarse)) if coarse.size else 1.0) / dz_dt  # start at the scene's typical depth
    for _ in range(8):
        uv = project(d_intr, (rot @ (t * ray) + trans)[None])[0]
        if not (np.all(np.isfinite(uv)) and d_intr.contains(*uv)):
            raise ClickError(
                f"the clicked point maps to depth pixel {uv.round(1)}, outside the depth image",
                reason="outside_depth_image",
            )
        depth, used, sigma = _window_depth(depth_img, float(uv[0]), float(uv[1]), cfg)
        t_new = (depth - float(trans[2])) / dz_dt
        if abs(t_new - t) < 1e-5:
            return t_new * ray, depth, used, sigma, ray / dz_dt
        t = t_new
    raise ClickError("the depth under the click does not settle between cameras (a depth edge)", reason="depth_edge")


def _ray_covariance(
    point_cam: np.ndarray, along_ray: np.ndarray, depth_sigma_m: float, lateral_sigma_m: float
) -> np.ndarray:
    """Covariance of a back-projected point: depth noise along the ray, pixel noise across."""
    direction = point_cam / np.linalg.norm(point_cam)
    along = np.outer(direction, direction)
    sigma_along = depth_sigma_m * float(np.linalg.norm(along_ray))
    return sigma_along**2 * along + lateral_sigma_m**2 * (np.eye(3) - along)


def point_from_frames(
    depth_frames_m: Sequence[np.ndarray],
    intrinsics: PinholeIntrinsics,
    base_from_camera: np.ndarray,
    u: float,
    v: float,
    *,
    combine: str = "median",
    window_px: int | None = None,
    config: ClickConfig | None = None,
    depth_intrinsics: PinholeIntrinsics | None = None,
    color_from_depth: np.ndarray | None = None,
    camera: str = "",
) -> ClickPoint:
    """``point_from_click`` on the per-pixel ``combine`` ("median" or "mean") of N depth frames.

    Invalid readings (0 / non-finite) are ignored per pixel, so dropout in one frame does
    not blank the pixel. The median also ignores a flickering edge pixel; the mean is ~25 %
    less noisy on clean gaussian noise. The window statistics then see the reduced noise.
    With registered depth only the click window is combined (a full 640x480 nanmedian of
    9 frames costs ~0.25 s); a separate depth camera needs the whole image.
    """
    if len(depth_frames_m) == 0:
        raise ValueError("need at least one depth frame")
    if combine not in ("median", "mean"):
        raise ValueError(f"combine must be 'median' or 'mean', got {combine!r}")
    cfg = config if config is not None else ClickConfig()
    cfg = cfg if window_px is None else replace(cfg, window_px=window_px)
    stack = np.stack([np.asarray(f, dtype=np.float64) for f in depth_frames_m])
    region = (slice(None), slice(None))
    if color_from_depth is None and np.isfinite(u) and np.isfinite(v):
        r = cfg.window_px + 1
        cu, cv = int(np.floor(u + 0.5)), int(np.floor(v + 0.5))
        region = (slice(max(cv - r, 0), max(cv + r + 1, 0)), slice(max(cu - r, 0), max(cu + r + 1, 0)))
    part = stack[(slice(None), *region)]
    part[~(np.isfinite(part) & (part > 0))] = np.nan
    combined = np.zeros(stack.shape[1:])
    valid_any = np.any(np.isfinite(part), axis=0)
    reduce = np.nanmedian if combine == "median" else np.nanmean
    combined[region][valid_any] = reduce(part[:, valid_any], axis=0)
    return point_from_click(
        combined,
        intrinsics,
        base_from_camera,
        u,
        v,
        config=cfg,
        depth_intrinsics=depth_intrinsics,
        color_from_depth=color_from_depth,
        camera=camera,
    )


def fuse_points(points: Sequence[ClickPoint] | np.ndarray, *, weights: np.ndarray | None = None) -> FusedPoint:
    """Combine estimates of one clicked point from several frames and/or cameras.

    ClickPoints are fused by information (inverse covariance): each camera's frames first,
    then the cameras — information adds, so that is the same as fusing all at once, and a
    second camera looking from another side pins down the first one's poor ray depth.
    Plain (N, 3) arrays are averaged with ``weights`` (default equal).
    """
    if isinstance(points, np.ndarray) or (len(points) and not isinstance(points[0], ClickPoint)):
        arr = np.asarray(points, dtype=float).reshape(-1, 3)
        w = np.ones(len(arr)) if weights is None else np.asarray(weights, dtype=float)
        if len(arr) == 0 or w.shape != (len(arr),) or np.any(w < 0) or w.sum() <= 0:
            raise ValueError("need >= 1 point and one non-negative weight per point (not all zero)")
        mean = (w[:, None] * arr).sum(axis=0) / w.sum()
        spread = np.cov(arr.T, aweights=w) if len(arr) > 1 else np.zeros((3, 3))
        return FusedPoint(mean, spread / len(arr), len(arr), ())
    if len(points) == 0:
        raise ValueError("need at least one point to fuse")
    information, weighted = np.zeros((3, 3)), np.zeros(3)
    for p in points:
        info = np.linalg.inv(p.covariance_in_base_m2)
        information += info
        weighted += info @ p.point_in_base_m
    covariance = np.linalg.inv(information)
    return FusedPoint(covariance @ weighted, covariance, len(points), tuple(sorted({p.camera for p in points})))


@dataclass(frozen=True)
class TableTop:
    """An axis-aligned work surface in the base frame."""

    x_range_m: tuple[float, float]
    y_range_m: tuple[float, float]
    top_z_m: float


DEFAULT_TABLE = TableTop((0.33, 0.73), (-0.35, 0.35), 0.11)  # remote_site/world/scene.xml, base at start


def reach_violation(
    point_in_base_m: np.ndarray,
    *,
    margin_m: float = 0.02,
    table: TableTop | None = DEFAULT_TABLE,
    floor_z_m: float = 0.0,
    below_tolerance_m: float = 0.01,
) -> str | None:
    """Quick, conservative reason a clicked point cannot be a target, or None.

    Checks the distance from the shoulder (joint 2, turned to face the point) against the
    stretched arm minus ``margin_m``, and that the point is not under the floor or inside
    the table. It knows nothing of attitudes or joint limits: ``ik`` decides those.
    """
    p = np.asarray(point_in_base_m, dtype=float).reshape(3)
    if not np.all(np.isfinite(p)):
        return "point is not finite"
    distance = float(np.linalg.norm(p - shoulder_in_base(p)))
    if distance > REACH_M - margin_m:
        return f"point {distance:.3f} m from the shoulder, reach {REACH_M - margin_m:.3f} m (with margin)"
    if p[2] < floor_z_m - below_tolerance_m:
        return f"point is {1000 * (floor_z_m - p[2]):.0f} mm below the floor"
    if (
        table is not None
        and table.x_range_m[0] <= p[0] <= table.x_range_m[1]
        and table.y_range_m[0] <= p[1] <= table.y_range_m[1]
        and p[2] < table.top_z_m - below_tolerance_m
    ):
        return f"point is {1000 * (table.top_z_m - p[2]):.0f} mm below the table top"
    return None
