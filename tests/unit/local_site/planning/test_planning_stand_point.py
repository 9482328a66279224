"""Stand point for the selected objects (seed 003 eqs. 19-21): nearest the start, within
reach of every object, collision-free and reachable; clear reasons when infeasible."""

from __future__ import annotations

import numpy as np
import pytest

from local_site.planning.occupancy import OccupancyGrid, footprint_free
from local_site.planning.stand_point import (
    StandPointConfig,
    StandPointError,
    find_stand_point,
    reach_limits_m,
)

ROOM = (0.0, 0.0, 4.0, 3.0)
CONFIG = StandPointConfig()
S_M, D_M = reach_limits_m()


def empty_room() -> OccupancyGrid:
    return OccupancyGrid.empty(ROOM, 0.05)


def assert_valid(point, objects: np.ndarray, grid: OccupancyGrid, config: StandPointConfig = CONFIG) -> None:
    d = np.linalg.norm(objects - point.xy_m, axis=1)
    np.testing.assert_allclose(point.distances_m, d)
    assert np.all(d >= config.min_distance_m - 1e-9) and np.all(d <= config.max_distance_m + 1e-9)
    facing = np.array([np.cos(point.heading_rad), np.sin(point.heading_rad)])
    mount = point.xy_m + config.arm_mount_forward_m * facing
    assert np.all(np.linalg.norm(objects - mount, axis=1) <= config.arm_reach_m + 1e-9)
    assert footprint_free(
        grid, point.xy_m, point.heading_rad, length_m=0.58, width_m=0.38, margin_m=config.footprint_margin_m
    )


def test_reach_limits_come_from_the_robot() -> None:
    assert S_M == pytest.approx(0.29 + 0.04 + 0.05)  # front edge + bottle radius + margin
    assert D_M == pytest.approx(0.143 + 0.5)  # mount offset + arm reach
    with pytest.raises(ValueError):
        StandPointConfig(min_distance_m=0.7, max_distance_m=0.6)


def test_single_object_stand_point_is_on_the_way_from_the_start() -> None:
    objects = np.array([[2.5, 1.5]])
    point = find_stand_point(objects, (0.5, 1.5), empty_room())
    np.testing.assert_allclose(point.xy_m, [2.5 - D_M, 1.5], atol=0.02)  # as far out as reach allows
    assert abs(point.heading_rad) < 0.05  # arm side towards the object
    assert_valid(point, objects, empty_room())


def test_three_bottles_nearest_feasible_point_to_the_start() -> None:
    objects = np.array([[2.0, 1.4], [2.1, 1.6], [2.25, 1.45]])
    start = np.array([0.5, 0.5])
    grid = empty_room()
    point = find_stand_point(objects, start, grid)
    assert_valid(point, objects, grid)
    # Independent check: no point of a fine random sample meets eq. 21 (and the arm reach)
    # closer to the start than the answer, beyond the sampling resolution.
    rng = np.random.default_rng(0)
    probe = objects.mean(axis=0) + rng.uniform(-D_M, D_M, size=(40000, 2))
    d = np.linalg.norm(probe[:, None] - objects[None], axis=2)
    facing = objects.mean(axis=0) - probe
    facing /= np.linalg.norm(facing, axis=1, keepdims=True)
    mount = probe + 0.143 * facing
    reach = np.linalg.norm(mount[:, None] - objects[None], axis=2) <= 0.5
    ok = np.all((d >= S_M) & (d <= D_M), axis=1) & np.all(reach, axis=1)
    best = np.min(np.linalg.norm(probe[ok] - start, axis=1))
    assert np.linalg.norm(point.xy_m - start) <= best + 0.02


def test_a_base_already_in_place_stays() -> None:
    objects = np.array([[2.0, 1.5], [2.1, 1.7]])
    start = np.array([1.5, 1.6])
    point = find_stand_point(objects, start, empty_room())
    np.testing.assert_allclose(point.xy_m, start)
    assert_valid(point, objects, empty_room())


def test_obstacle_at_the_best_spot_moves_the_stand_point() -> None:
    objects = np.array([[2.5, 1.5]])
    free = find_stand_point(objects, (0.5, 1.5), empty_room())
    grid = OccupancyGrid.from_boxes([("crate", (1.75, 1.5), (0.15, 0.15), 0.0)], ROOM, 0.05)
    point = find_stand_point(objects, (0.5, 1.5), grid)
    assert_valid(point, objects, grid)
    assert np.linalg.norm(point.xy_m - (0.5, 1.5)) > np.linalg.norm(free.xy_m - (0.5, 1.5))


def test_objects_too_far_apart_say_so() -> None:
    with pytest.raises(StandPointError, match=r"1\.40 m apart: no stand point within 0\.64 m of both") as err:
        find_stand_point(np.array([[1.3, 1.5], [2.7, 1.5]]), (0.5, 0.5), empty_room())
    assert err.value.cause == "too_far_apart"


def test_spread_objects_out_of_reach() -> None:
    side = 1.2  # pairwise 1.2 m < 2 D, but the circumradius 0.69 m > D
    tri = np.array([[2.0, 1.0], [2.0 + side, 1.0], [2.0 + side / 2, 1.0 + side * np.sqrt(3) / 2]])
    with pytest.raises(StandPointError, match="between 0.38 and 0.64 m from all 3 objects") as err:
        find_stand_point(tri, (0.5, 0.5), OccupancyGrid.empty((0.0, 0.0, 5.0, 4.0), 0.05))
    assert err.value.cause == "out_of_reach"


def test_arm_mount_check_is_stricter_than_eq_21_alone() -> None:
    pair = np.array([[1.4, 1.5], [2.6, 1.5]])  # 0.6 m from the midpoint: inside D, beyond the arm
    with pytest.raises(StandPointError) as err:
        find_stand_point(pair, (0.5, 0.5), empty_room())
    assert err.value.cause == "out_of_reach"
    loose = StandPointConfig(arm_reach_m=None)
    point = find_stand_point(pair, (0.5, 0.5), empty_room(), loose)
    assert np.all(point.distances_m <= D_M + 1e-9)


def test_no_room_for_the_footprint_is_blocked() -> None:
    grid = OccupancyGrid.empty(ROOM, 0.05)
    centres = grid.center_of(np.argwhere(np.ones(grid.shape, bool)))
    around = np.linalg.norm(centres - (2.0, 1.5), axis=1) > 0.45  # a pit just big enough for the bottle
    grid = grid.with_cells(around.reshape(grid.shape))
    with pytest.raises(StandPointError, match="footprint") as err:
        find_stand_point(np.array([[2.0, 1.5]]), (2.0, 1.5), grid, StandPointConfig(route_robot_radius_m=None))
    assert err.value.cause == "blocked"


def test_walled_in_objects_are_unreachable_and_blocked_starts_refused() -> None:
    walls = [
        ("s", (2.0, 0.45), (1.1, 0.05), 0.0),
        ("n", (2.0, 2.55), (1.1, 0.05), 0.0),
        ("w", (0.95, 1.5), (0.05, 1.1), 0.0),
        ("e", (3.05, 1.5), (0.05, 1.1), 0.0),
    ]
    grid = OccupancyGrid.from_boxes(walls, (-1.0, -1.0, 5.0, 4.0), 0.05)
    with pytest.raises(StandPointError, match="none is reachable from the start") as err:
        find_stand_point(np.array([[2.0, 1.5]]), (-0.3, -0.3), grid)
    assert err.value.cause == "unreachable"
    inside = find_stand_point(np.array([[2.0, 1.5]]), (1.4, 1.5), grid)  # from inside the pen it is fine
    assert_valid(inside, np.array([[2.0, 1.5]]), grid)
    with pytest.raises(StandPointError) as err:
        find_stand_point(np.array([[2.0, 1.5]]), (0.95, 1.5), grid)  # start inside a wall
    assert err.value.cause == "start_blocked"


def test_route_to_the_stand_point_ends_facing_the_objects() -> None:
    from local_site.planning.route import footprint_collision, plan_route

    grid = OccupancyGrid.from_boxes([("crate", (1.75, 1.5), (0.15, 0.15), 0.0)], ROOM, 0.05)
    objects = np.array([[2.5, 1.4], [2.6, 1.6]])
    point = find_stand_point(objects, (0.5, 1.5), grid)
    route = plan_route(grid, (0.5, 1.5), point.xy_m, start_yaw_rad=0.0, goal_yaw_rad=point.heading_rad)
    np.testing.assert_allclose(route.waypoints_xy[-1], point.xy_m)
    assert (
        footprint_collision(
            grid,
            route.waypoints_xy,
            route.headings_rad,
            margin_m=0.05,
            start_yaw_rad=0.0,
            goal_yaw_rad=point.heading_rad,
        )
        is None
    )


def test_a_callers_check_can_refuse_candidates() -> None:
    objects = np.array([[2.5, 1.5]])
    first = find_stand_point(objects, (0.5, 1.5), empty_room())
    offered = []

    def not_the_first(point) -> bool:
        offered.append(point.xy_m)
        return len(offered) > 1

    second = find_stand_point(objects, (0.5, 1.5), empty_room(), accept=not_the_first)
    np.testing.assert_allclose(offered[0], first.xy_m)
    assert np.linalg.norm(second.xy_m - first.xy_m) >= 0.1
    assert_valid(second, objects, empty_room())
    with pytest.raises(StandPointError, match="refused") as err:
        find_stand_point(objects, (0.5, 1.5), empty_room(), accept=lambda point: False, max_accept_tries=3)
    assert err.value.cause == "refused"
