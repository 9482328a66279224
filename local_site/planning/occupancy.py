"""A boolean occupancy grid of the floor, from boxes, depth points or an overhead camera.

Geometry, stated once: ``origin_xy_m`` is the world (x, y) of the outer corner of cell
(0, 0); cell (row, col) covers x in [x0 + col*res, x0 + (col+1)*res) and y likewise with
row. ``cells[row, col]`` is True where the floor is occupied. Outside the grid is unknown:
point and footprint queries treat it as occupied (fail closed); ``inflate`` and
``distance_m`` do when asked (``edge_occupied``), as the route planner does.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from common.transforms import invert, planar_pose, transform_points
from local_site.planning.homography import image_to_floor

# (name, centre (x, y[, z]) m, half sizes (hx, hy[, hz]) m, yaw rad) in the world frame.
Box = tuple[str, Sequence[float], Sequence[float], float]
Extent = tuple[float, float, float, float]  # x_min, y_min, x_max, y_max in metres


@dataclass(frozen=True, eq=False)
class OccupancyGrid:
    origin_xy_m: tuple[float, float]
    resolution_m: float
    cells: np.ndarray  # (H, W) bool, True = occupied

    def __post_init__(self) -> None:
        cells = np.array(self.cells, dtype=bool)  # own, read-only copy: grids are values
        if cells.ndim != 2 or min(cells.shape) < 1:
            raise ValueError(f"cells must be a non-empty (H, W) array, got shape {cells.shape}")
        if not (math.isfinite(self.resolution_m) and self.resolution_m > 0):
            raise ValueError(f"resolution_m must be positive, got {self.resolution_m}")
        if len(self.origin_xy_m) != 2 or not all(math.isfinite(v) for v in self.origin_xy_m):
            raise ValueError(f"origin_xy_m must be two finite numbers, got {self.origin_xy_m!r}")
        cells.setflags(write=False)
        object.__setattr__(self, "cells", cells)
        object.__setattr__(self, "origin_xy_m", (float(self.origin_xy_m[0]), float(self.origin_xy_m[1])))

    @classmethod
    def empty(cls, extent_m: Extent, resolution_m: float) -> OccupancyGrid:
        x_min, y_min, x_max, y_max = (float(v) for v in extent_m)
        if not (x_max > x_min and y_max > y_min):
            raise ValueError(f"extent_m must be (x_min, y_min, x_max, y_max) with max > min, got {extent_m!r}")
        if not resolution_m > 0:
            raise ValueError(f"resolution_m must be positive, got {resolution_m}")
        width = max(1, math.ceil((x_max - x_min) / resolution_m - 1e-9))
        height = max(1, math.ceil((y_max - y_min) / resolution_m - 1e-9))
        return cls((x_min, y_min), resolution_m, np.zeros((height, width), bool))

    def with_cells(self, cells: np.ndarray) -> OccupancyGrid:
        """The same geometry with other cells."""
        return OccupancyGrid(self.origin_xy_m, self.resolution_m, cells)

    @property
    def shape(self) -> tuple[int, int]:
        return self.cells.shape

    @property
    def extent_m(self) -> Extent:
        h, w = self.cells.shape
        x0, y0 = self.origin_xy_m
        return (x0, y0, x0 + w * self.resolution_m, y0 + h * self.resolution_m)

    def cell_of(self, xy_m: np.ndarray) -> np.ndarray:
        """(N, 2) world points -> (N, 2) int (row, col); may be out of range."""
        p = np.asarray(xy_m, float).reshape(-1, 2)
        col = np.floor((p[:, 0] - self.origin_xy_m[0]) / self.resolution_m)
        row = np.floor((p[:, 1] - self.origin_xy_m[1]) / self.resolution_m)
        return np.stack((row, col), axis=1).astype(np.int64)

    def center_of(self, rows_cols: np.ndarray) -> np.ndarray:
        """(N, 2) (row, col) -> (N, 2) world (x, y) of the cell centres."""
        rc = np.asarray(rows_cols, float).reshape(-1, 2)
        x = self.origin_xy_m[0] + (rc[:, 1] + 0.5) * self.resolution_m
        y = self.origin_xy_m[1] + (rc[:, 0] + 0.5) * self.resolution_m
        return np.stack((x, y), axis=1)

    def in_bounds(self, rows_cols: np.ndarray) -> np.ndarray:
        rc = np.asarray(rows_cols).reshape(-1, 2)
        h, w = self.cells.shape
        return (rc[:, 0] >= 0) & (rc[:, 0] < h) & (rc[:, 1] >= 0) & (rc[:, 1] < w)

    def occupied_at(self, xy_m: np.ndarray) -> np.ndarray:
        """(N,) bool: occupied or outside the grid."""
        rc = self.cell_of(xy_m)
        inside = self.in_bounds(rc)
        out = np.ones(len(rc), bool)
        out[inside] = self.cells[rc[inside, 0], rc[inside, 1]]
        return out

    def _padded(self, pad: int, edge_occupied: bool) -> np.ndarray:
        return np.pad(self.cells, pad, constant_values=edge_occupied).astype(np.uint8)

    def inflate(self, radius_m: float, *, edge_occupied: bool = False) -> OccupancyGrid:
        """Occupied wherever a cell centre is within ``radius_m`` of an occupied cell centre
        (and of the cells just outside the grid, if ``edge_occupied``: unknown beyond).

        The disc kernel is built exactly (OpenCV's MORPH_ELLIPSE of the same size is a few
        cells fatter), so inflation by r never blocks more than r needs.
        """
        if not radius_m >= 0:
            raise ValueError(f"radius_m must be >= 0, got {radius_m}")
        r_cells = radius_m / self.resolution_m
        k = int(math.floor(r_cells + 1e-9))
        if k == 0:
            return self
        dy, dx = np.mgrid[-k : k + 1, -k : k + 1]
        kernel = (dx * dx + dy * dy <= r_cells * r_cells + 1e-9).astype(np.uint8)
        grown = cv2.dilate(self._padded(k, edge_occupied), kernel)[k:-k, k:-k]
        return self.with_cells(grown > 0)

    def distance_m(self, *, edge_occupied: bool = False) -> np.ndarray:
        """(H, W) float: distance from each cell centre to the nearest occupied cell centre
        (0 on occupied cells; inf everywhere if nothing is occupied). With
        ``edge_occupied`` the cells just outside the grid count as occupied."""
        if not edge_occupied and not self.cells.any():
            return np.full(self.cells.shape, np.inf)
        pad = 1 if edge_occupied else 0
        free = np.where(self._padded(pad, edge_occupied) > 0, 0, 255).astype(np.uint8)
        dist = cv2.distanceTransform(free, cv2.DIST_L2, cv2.DIST_MASK_PRECISE).astype(float)
        return dist[pad : dist.shape[0] - pad, pad : dist.shape[1] - pad] * self.resolution_m

    def merge(self, *others: OccupancyGrid) -> OccupancyGrid:
        """Logical or with grids of the same geometry (e.g. overhead camera + depth points)."""
        cells = self.cells.copy()
        for other in others:
            if (
                other.shape != self.shape
                or other.resolution_m != self.resolution_m
                or not np.allclose(other.origin_xy_m, self.origin_xy_m)
            ):
                raise ValueError("merge needs grids with the same origin, resolution and shape")
            cells |= other.cells
        return self.with_cells(cells)

    @classmethod
    def from_boxes(cls, boxes: Iterable[Box], extent_m: Extent, resolution_m: float) -> OccupancyGrid:
        """Cells overlapping any box footprint (yawed rectangles), for tests and known worlds.

        Overlap is tested on the box's own axes (a cell's half extent projected onto them),
        which is exact for axis-aligned boxes and slightly conservative otherwise.
        """
        grid = cls.empty(extent_m, resolution_m)
        h, w = grid.shape
        rows, cols = np.mgrid[0:h, 0:w]
        centres = grid.center_of(np.stack((rows.ravel(), cols.ravel()), axis=1))
        centres3 = np.hstack((centres, np.zeros((len(centres), 1))))
        cells = np.zeros(h * w, bool)
        for name, centre, half, yaw_rad in boxes:
            if len(centre) < 2 or len(half) < 2 or min(half[:2]) <= 0:
                raise ValueError(f"box {name!r}: need a centre (x, y) and positive half sizes")
            local = transform_points(invert(planar_pose(centre[0], centre[1], yaw_rad)), centres3)
            # minus a hair: cells that only touch the box edge are free
            grow = 0.5 * resolution_m * (abs(math.cos(yaw_rad)) + abs(math.sin(yaw_rad))) - 1e-9
            cells |= (np.abs(local[:, 0]) < half[0] + grow) & (np.abs(local[:, 1]) < half[1] + grow)
        return grid.with_cells(cells.reshape(h, w))

    @classmethod
    def from_floor_points(
        cls,
        points_in_world: np.ndarray,
        extent_m: Extent,
        resolution_m: float,
        *,
        min_height_m: float = 0.03,
        max_height_m: float = 1.0,
        min_points_per_cell: int = 1,
    ) -> OccupancyGrid:
        """Obstacles from a depth point cloud: cells holding at least ``min_points_per_cell``
        points with min_height_m <= z <= max_height_m (the floor itself and anything above
        the robot are not obstacles)."""
        p = np.asarray(points_in_world, float).reshape(-1, 3)
        p = p[np.all(np.isfinite(p), axis=1)]
        p = p[(p[:, 2] >= min_height_m) & (p[:, 2] <= max_height_m)]
        grid = cls.empty(extent_m, resolution_m)
        rc = grid.cell_of(p[:, :2])
        rc = rc[grid.in_bounds(rc)]
        h, w = grid.shape
        counts = np.bincount(rc[:, 0] * w + rc[:, 1], minlength=h * w)
        return grid.with_cells((counts >= min_points_per_cell).reshape(h, w))

    @classmethod
    def from_floor_image(
        cls,
        mask: np.ndarray,
        floor_from_image: np.ndarray,
        extent_m: Extent,
        resolution_m: float,
        *,
        unseen_occupied: bool = False,
    ) -> OccupancyGrid:
        """Obstacles from an overhead camera's (H, W) bool mask through its floor homography.

        A cell is occupied if a masked pixel centre maps into it (catches obstacles smaller
        than a cell) or if its centre maps onto a masked pixel (catches cells smaller than a
        pixel). Cells whose centre the camera does not see are occupied only if
        ``unseen_occupied``.
        """
        m = np.asarray(mask, dtype=bool)
        if m.ndim != 2:
            raise ValueError(f"mask must be (H, W), got shape {m.shape}")
        grid = cls.empty(extent_m, resolution_m)
        h, w = grid.shape
        cells = np.zeros((h, w), bool)
        v, u = np.nonzero(m)
        if len(u):
            rc = grid.cell_of(image_to_floor(floor_from_image, np.stack((u, v), axis=1).astype(float)))
            rc = rc[grid.in_bounds(rc)]
            cells[rc[:, 0], rc[:, 1]] = True
        rows, cols = np.mgrid[0:h, 0:w]
        centres = grid.center_of(np.stack((rows.ravel(), cols.ravel()), axis=1))
        image_from_floor = np.linalg.inv(np.asarray(floor_from_image, float))
        uv = cv2.perspectiveTransform(centres[None], image_from_floor)[0]
        px = np.rint(uv).astype(np.int64)
        seen = (px[:, 0] >= 0) & (px[:, 0] < m.shape[1]) & (px[:, 1] >= 0) & (px[:, 1] < m.shape[0])
        hit = np.full(len(px), unseen_occupied)
        hit[seen] = m[px[seen, 1], px[seen, 0]]
        return grid.with_cells(cells | hit.reshape(h, w))


def _corners(poses: np.ndarray, half_l: float, half_w: float) -> np.ndarray:
    """(P, 4, 2) world corners of rectangles at (x, y, yaw) poses, x along the heading."""
    local = np.array([[half_l, half_w, 0.0], [-half_l, half_w, 0.0], [-half_l, -half_w, 0.0], [half_l, -half_w, 0.0]])
    return np.stack([transform_points(planar_pose(x, y, yaw), local)[:, :2] for x, y, yaw in poses])


def _polygon_hits(grid: OccupancyGrid, polygon_xy: np.ndarray) -> bool:
    """Whether the convex hull of ``polygon_xy`` covers an occupied cell or leaves the grid.
    OpenCV rasterises it (cells whose centre it covers) in a small window of the grid."""
    pix = (polygon_xy - np.asarray(grid.origin_xy_m)) / grid.resolution_m - 0.5  # cell-centre (col, row)
    h, w = grid.shape
    lo, hi = np.floor(pix.min(axis=0)).astype(int), np.ceil(pix.max(axis=0)).astype(int)
    if lo[0] < 0 or lo[1] < 0 or hi[0] > w - 1 or hi[1] > h - 1:
        return True  # off the grid is unknown
    hull = cv2.convexHull((pix - lo).astype(np.float32)).reshape(-1, 2)
    mask = np.zeros((hi[1] - lo[1] + 1, hi[0] - lo[0] + 1), np.uint8)
    cv2.fillConvexPoly(mask, np.rint(hull * 256).astype(np.int32), 1, lineType=cv2.LINE_8, shift=8)
    return bool(grid.cells[lo[1] : hi[1] + 1, lo[0] : hi[0] + 1][mask > 0].any())


def sweep_free(
    grid: OccupancyGrid, poses: np.ndarray, *, length_m: float, width_m: float, margin_m: float = 0.0
) -> np.ndarray:
    """(max(P-1, 1),) bool: whether the (length x width + margin) rectangle moving from each
    (x, y, yaw) pose to the next (the hull of both; for one pose, just it) touches no occupied
    or unknown cell. Translations are exact; keep yaw steps small (2.5 degrees bulges the
    corners' arcs by 0.1 mm). OpenCV rasterises by cell centres, so the rectangle is grown
    by half a cell: a cell it covers by more than a corner sliver still counts."""
    p = np.asarray(poses, float).reshape(-1, 3)
    grow = margin_m + 0.5 * grid.resolution_m
    corners = _corners(p, 0.5 * length_m + grow, 0.5 * width_m + grow)
    if len(p) == 1:
        return np.array([not _polygon_hits(grid, corners[0])])
    return np.array([not _polygon_hits(grid, np.vstack((a, b))) for a, b in zip(corners[:-1], corners[1:])])


def footprint_free(
    grid: OccupancyGrid,
    xy_m: Sequence[float],
    yaw_rad: float,
    *,
    length_m: float,
    width_m: float,
    margin_m: float = 0.0,
) -> bool:
    """Whether the rectangle at (x, y, yaw) touches no occupied or unknown cell."""
    pose = np.array([[xy_m[0], xy_m[1], yaw_rad]], float)
    return bool(sweep_free(grid, pose, length_m=length_m, width_m=width_m, margin_m=margin_m)[0])
