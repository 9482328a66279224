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
itself, not an obstacle.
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


def _without_robot(grid: OccupancyGrid, base_xy: Sequence[float], radius_m: float) -> OccupancyGrid:
    h, w = grid.shape
    rows, cols = np.mgrid[0:h, 0:w]
    centres = grid.center_of(np.stack((rows.ravel(), cols.ravel()), axis=1)).reshape(h, w, 2)
    near = np.linalg.norm(centres - np.asarray(base_xy, float)[:2], axis=2) <= radius_m
    return grid.with_cells(grid.cells & ~near)


def floor_grid(rgb: np.ndarray, depth_m: np.ndarray, intrinsics: PinholeIntrinsics, calibration: OverheadCalibration,
               base_xy: Sequence[float], config: FloorMapConfig) -> OccupancyGrid:
    grids = []
    if config.source in ("depth", "both"):
        points = transform_points(calibration.world_from_camera, depth_to_points(intrinsics, depth_m, config.depth_stride))
        grids.append(OccupancyGrid.from_floor_points(points, config.extent_m, config.resolution_m,
                                                     min_height_m=config.min_height_m, max_height_m=config.max_height_m,
                                                     min_points_per_cell=config.min_points_per_cell))
    if config.source in ("hsv", "both"):
        mask = hsv_obstacle_mask(rgb, config.obstacle_hsv)
        grids.append(OccupancyGrid.from_floor_image(mask, calibration.floor_from_image, config.extent_m, config.resolution_m))
    grid = grids[0].merge(*grids[1:]).inflate(config.grow_m)
    return _without_robot(grid, base_xy, config.robot_radius_m)
