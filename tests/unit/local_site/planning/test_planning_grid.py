"""Floor grids: boxes, inflation, distance map, depth points, overhead camera homography, HSV."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from common.camera_model import intrinsics_from_fovy, project
from common.transforms import invert, matrix_from_quat, planar_pose, pose, transform_points
from local_site.planning.homography import floor_homography, floor_to_image, hsv_obstacle_mask, image_to_floor
from local_site.planning.occupancy import OccupancyGrid, footprint_free

EXTENT = (0.0, 0.0, 2.0, 1.0)


def brute_force_distance(grid: OccupancyGrid) -> np.ndarray:
    h, w = grid.shape
    rows, cols = np.mgrid[0:h, 0:w]
    centres = grid.center_of(np.stack((rows.ravel(), cols.ravel()), axis=1))
    occ = centres[grid.cells.ravel()]
    return np.min(np.linalg.norm(centres[:, None] - occ[None], axis=2), axis=1).reshape(h, w)


def test_geometry_and_box_cells_are_exact_for_axis_aligned_boxes() -> None:
    grid = OccupancyGrid.from_boxes([("b", (0.5, 0.5), (0.2, 0.1), 0.0)], EXTENT, 0.05)
    assert grid.shape == (20, 40) and grid.extent_m == pytest.approx(EXTENT)
    rows, cols = np.nonzero(grid.cells)
    assert (cols.min(), cols.max(), rows.min(), rows.max()) == (6, 13, 8, 11)  # x 0.3..0.7, y 0.4..0.6
    assert grid.occupied_at(np.array([[0.5, 0.5], [1.5, 0.5], [-0.1, 0.5]])).tolist() == [True, False, True]
    np.testing.assert_allclose(grid.center_of(grid.cell_of(np.array([0.51, 0.26]))), [[0.525, 0.275]])
    with pytest.raises(ValueError):
        grid.cells[0, 0] = True  # grids are values


def test_rotated_box_covers_its_footprint_conservatively() -> None:
    yaw = np.radians(30.0)
    grid = OccupancyGrid.from_boxes([("r", (1.0, 0.5), (0.3, 0.1), yaw)], EXTENT, 0.02)
    rng = np.random.default_rng(0)
    local = rng.uniform([-0.3, -0.1], [0.3, 0.1], size=(500, 2))
    rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    assert grid.occupied_at(local @ rot.T + [1.0, 0.5]).all()
    assert grid.cells.sum() * 0.02**2 < 0.6 * 0.2 * 1.6  # not wildly fat


def test_inflation_is_the_exact_disc_and_distance_map_matches_brute_force() -> None:
    rng = np.random.default_rng(3)
    grid = OccupancyGrid((0.0, 0.0), 0.05, rng.random((24, 30)) < 0.03)
    dist = grid.distance_m()
    np.testing.assert_allclose(dist, brute_force_distance(grid), atol=1e-3 * 0.05)
    for radius in (0.05, 0.12, 0.2):
        inflated = grid.inflate(radius)
        np.testing.assert_array_equal(inflated.cells, dist <= radius + 1e-6)
    single = OccupancyGrid((0.0, 0.0), 0.05, np.pad([[True]], 5))
    assert single.inflate(0.1).cells.sum() == 13  # dx^2 + dy^2 <= 2^2
    assert single.inflate(0.0).cells.sum() == 1
    assert np.isinf(OccupancyGrid.empty(EXTENT, 0.1).distance_m()).all()


def test_edge_of_the_grid_can_count_as_an_obstacle() -> None:
    grid = OccupancyGrid.empty(EXTENT, 0.05)
    assert not grid.inflate(0.1).cells.any()
    edged = grid.inflate(0.1, edge_occupied=True).cells
    assert edged[:2].all() and edged[-2:].all() and edged[:, :2].all() and not edged[2:-2, 2:-2].any()
    dist = grid.distance_m(edge_occupied=True)
    assert dist[0, 0] == pytest.approx(0.05) and dist[10, 20] == pytest.approx(0.5)


def test_merge_is_logical_or_and_refuses_other_geometry() -> None:
    a = OccupancyGrid.from_boxes([("a", (0.5, 0.5), (0.1, 0.1), 0.0)], EXTENT, 0.05)
    b = OccupancyGrid.from_boxes([("b", (1.5, 0.5), (0.1, 0.1), 0.0)], EXTENT, 0.05)
    np.testing.assert_array_equal(a.merge(b).cells, a.cells | b.cells)
    with pytest.raises(ValueError, match="same origin"):
        a.merge(OccupancyGrid.empty(EXTENT, 0.1))


def test_floor_points_in_the_height_band_are_obstacles() -> None:
    points = np.array(
        [
            [0.52, 0.52, 0.00],  # floor
            [0.52, 0.52, 0.01],  # floor noise, below the band
            [1.02, 0.52, 0.20],  # obstacle
            [1.52, 0.52, 1.80],  # above the robot (a table top, a lamp)
            [0.25, 0.75, np.nan],
            [5.00, 0.50, 0.20],  # outside the grid
        ]
    )
    grid = OccupancyGrid.from_floor_points(points, EXTENT, 0.05, min_height_m=0.03, max_height_m=1.0)
    assert grid.cells.sum() == 1 and grid.occupied_at(np.array([1.02, 0.52]))[0]
    dense = OccupancyGrid.from_floor_points(np.repeat(points[2:3], 3, axis=0), EXTENT, 0.05, min_points_per_cell=4)
    assert not dense.cells.any()  # too few points: noise, not an obstacle


def overhead_camera() -> tuple[object, np.ndarray]:
    """A 640x480 camera 2.5 m above the floor, tilted 20 degrees; OpenCV frame."""
    down = np.diag([1.0, -1.0, -1.0])  # camera z along world -z
    tilt = matrix_from_quat([np.cos(np.radians(10)), np.sin(np.radians(10)), 0.0, 0.0])
    return intrinsics_from_fovy(640, 480, 60.0), pose(down @ tilt, [1.0, 0.3, 2.5])


def pixels_of(floor_xy: np.ndarray) -> np.ndarray:
    intr, world_from_camera = overhead_camera()
    p = np.hstack((floor_xy, np.zeros((len(floor_xy), 1))))
    return project(intr, transform_points(invert(world_from_camera), p))


def test_homography_from_four_points_matches_the_pinhole_camera() -> None:
    floor = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 1.0], [0.0, 1.0]])
    h = floor_homography(pixels_of(floor), floor)
    probe = np.random.default_rng(1).uniform([0.0, 0.0], [2.0, 1.0], size=(50, 2))
    np.testing.assert_allclose(image_to_floor(h, pixels_of(probe)), probe, atol=1e-6)
    np.testing.assert_allclose(floor_to_image(h, probe[0]), pixels_of(probe[:1])[0], atol=1e-4)
    more = np.vstack((floor, probe[:4]))
    np.testing.assert_allclose(floor_homography(pixels_of(more), more), h, atol=1e-6)


@pytest.mark.parametrize(
    "floor, match",
    [
        ([[0, 0], [1, 0], [2, 0], [0, 1]], "collinear"),
        ([[0, 0], [1, 0], [1, 0], [0, 1]], "collinear"),  # a repeated point
        ([[0, 0], [1, 0], [0, 1], [1, 1]], "order"),  # two corners swapped: the quad folds
        ([[0, 0], [1, 0], [1, np.nan], [0, 1]], "NaN"),
        ([[0, 0], [1, 0], [1, 1]], "N>=4"),
    ],
)
def test_homography_refuses_degenerate_correspondences(floor: list, match: str) -> None:
    image = np.array([[100, 100], [500, 100], [500, 400], [100, 400]], float)[: len(floor)]
    with pytest.raises(ValueError, match=match):
        floor_homography(image, np.array(floor, float))


def test_overhead_mask_maps_onto_the_grid() -> None:
    intr, _ = overhead_camera()
    floor = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 1.0], [0.0, 1.0]])
    h = floor_homography(pixels_of(floor), floor)
    mask = np.zeros((intr.height, intr.width), np.uint8)
    box = np.array([[0.6, 0.3], [1.0, 0.3], [1.0, 0.6], [0.6, 0.6]])  # a 0.4 x 0.3 m obstacle base
    cv2.fillPoly(mask, [np.rint(pixels_of(box)).astype(np.int32)], 1)
    grid = OccupancyGrid.from_floor_image(mask > 0, h, EXTENT, 0.05)
    truth = OccupancyGrid.from_boxes([("o", (0.8, 0.45), (0.2, 0.15), 0.0)], EXTENT, 0.05)
    assert (grid.cells & truth.cells).sum() == truth.cells.sum()  # all covered
    assert (grid.cells & ~truth.inflate(0.075).cells).sum() == 0  # nothing beyond the 8 neighbours
    unseen = OccupancyGrid.from_floor_image(mask > 0, h, (-3.0, 0.0, 2.0, 1.0), 0.05, unseen_occupied=True)
    assert unseen.occupied_at(np.array([-2.9, 0.5]))[0]


def test_hsv_mask_finds_coloured_obstacles_and_drops_speckle() -> None:
    rgb = np.full((120, 160, 3), 90, np.uint8)  # grey floor
    rgb[20:60, 20:70] = (220, 20, 20)  # red block (hue near 0)
    rgb[70:110, 100:150] = (200, 10, 60)  # crimson: hue wraps to ~170
    rng = np.random.default_rng(2)
    speckle = rng.integers(0, [120, 160], size=(40, 2))
    rgb[speckle[:, 0], speckle[:, 1]] = (220, 20, 20)
    red = [((0, 120, 70), (10, 255, 255)), ((165, 120, 70), (179, 255, 255))]
    mask = hsv_obstacle_mask(rgb, red)
    assert mask[20:60, 20:70].all() and mask[70:110, 100:150].all()
    outside = np.ones_like(mask)
    outside[20:60, 20:70] = outside[70:110, 100:150] = False
    assert not (mask & outside).any()
    with pytest.raises(ValueError):
        hsv_obstacle_mask(rgb.astype(float), red)
    with pytest.raises(ValueError):
        hsv_obstacle_mask(rgb, [((10, 0, 0), (0, 255, 255))])


def test_footprint_check_uses_the_rotated_rectangle() -> None:
    grid = OccupancyGrid.from_boxes([("post", (1.0, 0.75), (0.05, 0.05), 0.0)], EXTENT, 0.02)
    kwargs = {"length_m": 0.58, "width_m": 0.38}
    assert footprint_free(grid, (1.0, 0.45), 0.0, **kwargs)  # long side along x: 0.06 m below the post
    assert not footprint_free(grid, (1.0, 0.45), np.pi / 2, **kwargs)  # turned: its front hits the post
    assert not footprint_free(grid, (1.0, 0.45), 0.0, margin_m=0.1, **kwargs)
    assert not footprint_free(grid, (0.1, 0.5), 0.0, **kwargs)  # hangs off the grid


def test_footprint_check_never_misses_what_dense_sampling_sees() -> None:
    rng = np.random.default_rng(4)
    grid = OccupancyGrid((0.0, 0.0), 0.05, rng.random((40, 40)) < 0.02)
    gx, gy = np.meshgrid(np.linspace(-0.29, 0.29, 59), np.linspace(-0.19, 0.19, 39))
    local = np.stack((gx.ravel(), gy.ravel(), np.zeros(gx.size)), axis=1)
    for x, y, yaw in rng.uniform([0.4, 0.4, -np.pi], [1.6, 1.6, np.pi], size=(300, 3)):
        if grid.occupied_at(transform_points(planar_pose(x, y, yaw), local)[:, :2]).any():
            assert not footprint_free(grid, (x, y), yaw, length_m=0.58, width_m=0.38)
