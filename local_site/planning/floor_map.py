"""The floor occupancy grid from one overhead RGB-D frame (seed 004 III-C).

Two sources, selectable, merged with ``OccupancyGrid.merge`` when both are on:
- "depth": the depth image lifted to the world through the calibrated camera pose; cells
  holding points between ``min_height_m`` and ``max_height_m`` (the floor is not an
  obstacle). Box tops land exactly on their footprints.
- "hsv": the obstacle colour mask through the floor homography (seed 004). The homography
  describes the floor plane only, so an obstacle's top face lands beyond its base, away
  from the camera (parallax): safe, but it narrows passages far from the image centre.
The robot is removed from both: everything within ``robot_radius_m`` of the base (its world
pose when the frame was taken: odometry, corrected by the camera's fits) is the robot
itself, not an obstacle. ``FloorFusion`` fuses the frames' maps over time (issue 19).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from common.camera_model import PinholeIntrinsics, depth_to_points
from common.transforms import transform_points
from local_site.perception.calibration import OverheadCalibration
from local_site.planning.homography import hsv_obstacle_mask
from local_site.planning.occupancy import OccupancyGrid

SOURCES = ("depth", "hsv", "both")


@dataclass(frozen=True)
class FloorMapConfig:
    extent_m: tuple[float, float, float, float] = (-0.8, -1.45, 3.5, 1.45)
    resolution_m: float = 0.03
    source: str = "depth"
    min_height_m: float = 0.035  # depth noise at 3 m is ~1.5 cm: the floor must not show up
    max_height_m: float = 1.0
    min_points_per_cell: int = 4
    grow_m: float = 0.03  # one cell: edge cells only partly covered by an obstacle hold too few points
    depth_stride: int = 2
    robot_radius_m: float = 0.45  # the base's circumscribed radius (0.35 m) plus the stowed arm
    obstacle_hsv: tuple[tuple[tuple[int, int, int], tuple[int, int, int]], ...] = (((5, 150, 80), (22, 255, 255)),)

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise ValueError(f"source must be one of {SOURCES}, got {self.source!r}")
        if self.resolution_m <= 0 or self.depth_stride < 1:
            raise ValueError("resolution_m must be > 0 and depth_stride >= 1")


def robot_mask(grid: OccupancyGrid, base_xy: Sequence[float], radius_m: float) -> np.ndarray:
    """(H, W) bool: the cells whose centre is within ``radius_m`` of the base (the robot itself)."""
    h, w = grid.shape
    rows, cols = np.mgrid[0:h, 0:w]
    centres = grid.center_of(np.stack((rows.ravel(), cols.ravel()), axis=1)).reshape(h, w, 2)
    return np.linalg.norm(centres - np.asarray(base_xy, float)[:2], axis=2) <= radius_m


def raw_floor_grid(
    rgb: np.ndarray,
    depth_m: np.ndarray,
    intrinsics: PinholeIntrinsics,
    calibration: OverheadCalibration,
    config: FloorMapConfig,
) -> OccupancyGrid:
    """What one frame shows occupied, before growth and with the robot still in it."""
    grids = []
    if config.source in ("depth", "both"):
        points = transform_points(
            calibration.world_from_camera, depth_to_points(intrinsics, depth_m, config.depth_stride)
        )
        grids.append(
            OccupancyGrid.from_floor_points(
                points,
                config.extent_m,
                config.resolution_m,
                min_height_m=config.min_height_m,
                max_height_m=config.max_height_m,
                min_points_per_cell=config.min_points_per_cell,
            )
        )
    if config.source in ("hsv", "both"):
        mask = hsv_obstacle_mask(rgb, config.obstacle_hsv)
        grids.append(
            OccupancyGrid.from_floor_image(mask, calibration.floor_from_image, config.extent_m, config.resolution_m)
        )
    return grids[0].merge(*grids[1:])


def floor_grid(
    rgb: np.ndarray,
    depth_m: np.ndarray,
    intrinsics: PinholeIntrinsics,
    calibration: OverheadCalibration,
    base_xy: Sequence[float],
    config: FloorMapConfig,
) -> OccupancyGrid:
    """One frame's map: grown by ``grow_m``, the robot removed."""
    grid = raw_floor_grid(rgb, depth_m, intrinsics, calibration, config).inflate(config.grow_m)
    return grid.with_cells(grid.cells & ~robot_mask(grid, base_xy, config.robot_radius_m))


@dataclass
class FloorFusion:
    """The floor map fused over the frames seen so far, so one noisy frame can neither close
    a passage or a stand point nor open one. Per cell, the share of frames that showed it
    occupied: a running mean over its first frames, then an exponential average with weight
    ``weight`` (a new obstacle is on the map after two frames, a vanished one off after
    two); occupied above one half. Cells the robot hid in a frame keep what they had."""

    weight: float = 0.35
    _p: np.ndarray | None = None
    _n: np.ndarray | None = None
    frames: int = 0

    def update(self, raw: OccupancyGrid, hidden: np.ndarray, config: FloorMapConfig) -> OccupancyGrid:
        """Fold one frame's raw map in (``hidden``: cells not seen in it); the fused map, grown
        by ``config.grow_m``, with the hidden cells (the robot) free."""
        if self._p is None or self._p.shape != raw.shape:
            self._p, self._n = np.zeros(raw.shape), np.zeros(raw.shape, int)
        seen = ~hidden
        self._n[seen] += 1
        w = np.maximum(self.weight, 1.0 / np.maximum(self._n, 1))
        self._p[seen] += w[seen] * (raw.cells[seen] - self._p[seen])
        self.frames += 1
        grid = raw.with_cells(self._p > 0.5).inflate(config.grow_m)
        return grid.with_cells(grid.cells & ~hidden)
