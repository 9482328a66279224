"""Grid routes: A* vs Dijkstra optimality, refusals, clearance cost, simplification, the
youBot through a 0.7 m gap, and re-planning through operator-edited via points."""

from __future__ import annotations

import math

import numpy as np
import pytest

from local_site.planning.occupancy import OccupancyGrid
from local_site.planning.route import (
    YOUBOT_INSCRIBED_RADIUS_M,
    YOUBOT_ROUTE_RADIUS_M,
    RouteEdit,
    RouteEditError,
    RouteError,
    delete_waypoint,
    footprint_collision,
    insert_waypoint,
    min_clearance_m,
    move_waypoint,
    plan_headings,
    plan_route,
    replan_through,
)

ROOM = (0.0, 0.0, 4.0, 3.0)


def segments_free(grid: OccupancyGrid, waypoints: np.ndarray, step_m: float) -> bool:
    for a, b in zip(waypoints[:-1], waypoints[1:]):
        n = max(2, math.ceil(np.linalg.norm(b - a) / step_m) + 1)
        if grid.occupied_at(a + np.linspace(0, 1, n)[:, None] * (b - a)).any():
            return False
    return True


def test_empty_grid_cost_is_the_octile_distance_for_both_algorithms() -> None:
    grid = OccupancyGrid.empty((0.0, 0.0, 10.0, 10.0), 1.0)
    routes = [
        plan_route(
            grid, (0.5, 0.5), (9.5, 5.5), algorithm=a, robot_radius_m=0.0, clearance_weight=0.0, footprint_m=None
        )
        for a in ("astar", "dijkstra")
    ]
    for route in routes:
        assert route.cost == pytest.approx(5 * math.sqrt(2) + 4)
        assert route.length_m == pytest.approx(math.hypot(9, 5))  # simplified to one straight segment
        assert len(route.waypoints_xy) == 2
    assert routes[0].expanded < routes[1].expanded  # the heuristic pays off


@pytest.mark.parametrize("seed", range(6))
def test_astar_and_dijkstra_find_equal_cost_routes_on_random_grids(seed: int) -> None:
    rng = np.random.default_rng(seed)
    cells = rng.random((30, 40)) < 0.25
    cells[0, 0] = cells[-1, -1] = False
    grid = OccupancyGrid((0.0, 0.0), 0.1, cells)
    kwargs = {
        "robot_radius_m": 0.0,
        "clearance_weight": 3.0,
        "clearance_falloff_m": 0.3,
        "simplify": False,
        "footprint_m": None,
    }
    try:
        astar = plan_route(grid, (0.05, 0.05), (3.95, 2.95), algorithm="astar", **kwargs)
    except RouteError as err:
        assert err.cause == "no_path"
        with pytest.raises(RouteError):
            plan_route(grid, (0.05, 0.05), (3.95, 2.95), algorithm="dijkstra", **kwargs)
        return
    dijkstra = plan_route(grid, (0.05, 0.05), (3.95, 2.95), algorithm="dijkstra", **kwargs)
    assert astar.cost == pytest.approx(dijkstra.cost, rel=1e-9)
    assert astar.expanded <= dijkstra.expanded
    assert not grid.occupied_at(astar.waypoints_xy).any()


def test_refusals_say_what_is_wrong() -> None:
    wall = OccupancyGrid.from_boxes([("wall", (2.0, 1.5), (0.1, 2.0), 0.0)], ROOM, 0.05)
    with pytest.raises(RouteError, match="no path") as err:
        plan_route(wall, (0.5, 1.5), (3.5, 1.5))
    assert err.value.cause == "no_path"
    post = OccupancyGrid.from_boxes([("post", (1.0, 1.0), (0.1, 0.1), 0.0)], ROOM, 0.05)
    for start, goal, cause in [
        ((1.0, 1.25), (3.0, 2.0), "start_blocked"),  # 0.15 m from the post
        ((3.0, 2.0), (1.2, 1.0), "goal_blocked"),
        ((5.0, 1.0), (3.0, 2.0), "outside_grid"),
    ]:
        with pytest.raises(RouteError) as err:
            plan_route(post, start, goal)
        assert err.value.cause == cause and "(" in err.value.reason
    with pytest.raises(ValueError):
        plan_route(post, (3.0, 2.0), (3.5, 2.0), algorithm="rrt")


def test_clearance_cost_keeps_the_route_away_from_obstacles() -> None:
    grid = OccupancyGrid.from_boxes([("block", (2.0, 1.2), (0.3, 0.6), 0.0)], ROOM, 0.05)
    disc = {"footprint_m": None}  # the cost alone, without heading plans or fatter retries
    hugging = plan_route(grid, (0.5, 1.2), (3.5, 1.2), clearance_weight=0.0, **disc)
    keeping = plan_route(grid, (0.5, 1.2), (3.5, 1.2), clearance_weight=3.0, clearance_falloff_m=0.4, **disc)
    dist = grid.distance_m()
    hug = min_clearance_m(grid, hugging.waypoints_xy, distance_map_m=dist)
    keep = min_clearance_m(grid, keeping.waypoints_xy)
    assert hug < YOUBOT_ROUTE_RADIUS_M + 0.03  # grazes the inflated boundary
    assert keep > hug + 0.15
    assert keeping.length_m > hugging.length_m  # the detour is the price of clearance


def test_simplified_route_is_short_and_stays_collision_free() -> None:
    boxes = [("a", (1.2, 0.9), (0.15, 0.9), 0.0), ("b", (2.6, 2.1), (0.15, 0.9), 0.0)]  # a slalom
    grid = OccupancyGrid.from_boxes(boxes, ROOM, 0.05)
    raw = plan_route(grid, (0.4, 0.4), (3.6, 2.6), simplify=False, footprint_m=None)
    simple = plan_route(grid, (0.4, 0.4), (3.6, 2.6))
    assert len(simple.waypoints_xy) <= 10 < 100 < len(raw.waypoints_xy)
    assert simple.length_m <= raw.length_m + 1e-9
    inflated = grid.inflate(YOUBOT_ROUTE_RADIUS_M)
    assert segments_free(inflated, simple.waypoints_xy, 0.01)
    assert min_clearance_m(grid, simple.waypoints_xy) >= YOUBOT_ROUTE_RADIUS_M - 0.05 * math.sqrt(2)
    np.testing.assert_allclose(simple.waypoints_xy[[0, -1]], [[0.4, 0.4], [3.6, 2.6]])
    assert footprint_collision(grid, simple.waypoints_xy, simple.headings_rad, margin_m=0.05) is None


def two_obstacles_0_7_m_apart() -> OccupancyGrid:
    # A wall across the room at x = 2 with one 0.7 m opening between y = 1.15 and 1.85.
    boxes = [("low", (2.0, 0.575), (0.15, 0.575), 0.0), ("high", (2.0, 2.425), (0.15, 0.575), 0.0)]
    return OccupancyGrid.from_boxes(boxes, ROOM, 0.05)


def test_youbot_passes_between_obstacles_0_7_m_apart() -> None:
    grid = two_obstacles_0_7_m_apart()
    route = plan_route(grid, (0.6, 0.5), (3.4, 2.5), start_yaw_rad=np.pi / 2, goal_yaw_rad=0.0)
    assert YOUBOT_ROUTE_RADIUS_M == pytest.approx(YOUBOT_INSCRIBED_RADIUS_M + 0.05)
    inflated = grid.inflate(YOUBOT_ROUTE_RADIUS_M)
    assert segments_free(inflated, route.waypoints_xy, 0.01)
    xs = np.linspace(0, 1, 200)[:, None]
    dense = np.vstack([a + xs * (b - a) for a, b in zip(route.waypoints_xy[:-1], route.waypoints_xy[1:])])
    in_gap = dense[(dense[:, 0] > 1.85) & (dense[:, 0] < 2.15)]
    assert len(in_gap) and np.all(np.abs(in_gap[:, 1] - 1.5) < 0.35 - YOUBOT_ROUTE_RADIUS_M + 0.03)
    # The heading plan keeps the real 0.58 x 0.38 m rectangle 5 cm clear, turns included.
    assert route.headings_rad is not None and len(route.headings_rad) == len(route.waypoints_xy) - 1
    assert (
        footprint_collision(
            grid, route.waypoints_xy, route.headings_rad, margin_m=0.05, start_yaw_rad=np.pi / 2, goal_yaw_rad=0.0
        )
        is None
    )
    # The circumscribed radius (0.35 m) + margin would close the gap: why the inscribed one is used.
    with pytest.raises(RouteError, match="no path"):
        plan_route(grid, (0.6, 0.5), (3.4, 2.5), robot_radius_m=math.hypot(0.29, 0.19) + 0.05)


def test_footprint_check_sees_headings_and_turns() -> None:
    grid = two_obstacles_0_7_m_apart()
    through = np.array([[1.5, 1.5], [2.5, 1.5]])
    assert footprint_collision(grid, through, np.array([0.0]), margin_m=0.1) is None  # 0.58 m wide with margin
    assert footprint_collision(grid, through, np.array([np.pi / 2]), margin_m=0.1) is not None  # 0.78 m
    turn_inside = (np.array([[1.5, 1.5], [2.0, 1.5], [2.5, 1.5]]), np.array([0.0, np.pi / 2]))
    assert footprint_collision(grid, through, np.array([np.pi / 2])) is None  # 0.58 m across: fits
    x, y, yaw = footprint_collision(grid, *turn_inside)  # but turning there does not (0.68 m at 45 degrees)
    assert (x, y) == (2.0, 1.5) and 0.0 < yaw < np.pi / 2


def test_heading_plan_refuses_a_gap_narrower_than_the_base() -> None:
    boxes = [("low", (2.0, 0.6375), (0.15, 0.6375), 0.0), ("high", (2.0, 2.3625), (0.15, 0.6375), 0.0)]
    grid = OccupancyGrid.from_boxes(boxes, ROOM, 0.025)  # a 0.45 m gap: less than 0.38 + 2 x 0.05
    with pytest.raises(RouteError, match="no heading") as err:
        plan_headings(grid, np.array([[1.0, 1.5], [3.0, 1.5]]), margin_m=0.05)
    assert err.value.cause == "footprint"
    assert len(plan_headings(grid, np.array([[1.0, 1.5], [3.0, 1.5]]), margin_m=0.02)) == 1


def test_replan_through_via_points_in_order() -> None:
    grid = two_obstacles_0_7_m_apart()
    direct = plan_route(grid, (0.6, 0.5), (3.4, 2.5))
    via = [(1.0, 2.5), (3.0, 0.5)]
    route = replan_through(grid, (0.6, 0.5), (3.4, 2.5), via)
    assert len(route.via_indices) == 2
    np.testing.assert_allclose(route.waypoints_xy[list(route.via_indices)], via)
    assert route.via_indices[0] < route.via_indices[1]
    assert route.length_m > direct.length_m
    assert not grid.inflate(YOUBOT_ROUTE_RADIUS_M).occupied_at(route.waypoints_xy).any()
    none = replan_through(grid, (0.6, 0.5), (3.4, 2.5), [])
    assert none.cost == pytest.approx(direct.cost) and none.via_indices == ()
    with pytest.raises(RouteError, match="via point 1") as err:
        replan_through(grid, (0.6, 0.5), (3.4, 2.5), [(1.0, 2.5), (2.0, 0.5)])  # inside the wall
    assert err.value.cause == "via_blocked"


def test_route_edits_then_replan() -> None:
    via = [(1.0, 2.5)]
    via = insert_waypoint(via, 1, (3.0, 0.5))
    assert via == [(1.0, 2.5), (3.0, 0.5)]
    via = move_waypoint(via, 0, (1.0, 2.0))
    via = RouteEdit("insert", 0, (0.8, 1.5)).apply(via)
    assert via == [(0.8, 1.5), (1.0, 2.0), (3.0, 0.5)]
    via = delete_waypoint(via, 2)
    via = RouteEdit("delete", 0).apply(via)
    assert via == [(1.0, 2.0)]
    route = replan_through(two_obstacles_0_7_m_apart(), (0.6, 0.5), (3.4, 2.5), via)
    np.testing.assert_allclose(route.waypoints_xy[route.via_indices[0]], (1.0, 2.0))
    for bad in (
        lambda: move_waypoint(via, 1, (0, 0)),
        lambda: delete_waypoint([], 0),
        lambda: insert_waypoint(via, 3, (0, 0)),
        lambda: insert_waypoint(via, 0, (np.nan, 0)),
        lambda: RouteEdit("move", 0).apply(via),
        lambda: RouteEdit("rotate", 0).apply(via),
        lambda: move_waypoint(via, True, (0, 0)),
    ):
        with pytest.raises(RouteEditError):
            bad()


def test_min_clearance_is_a_lower_bound_on_the_true_distance() -> None:
    grid = OccupancyGrid.from_boxes([("b", (2.0, 1.5), (0.2, 0.2), 0.0)], ROOM, 0.05)
    path = np.array([[0.5, 0.5], [3.5, 0.5]])  # 0.8 m below the box
    clearance = min_clearance_m(grid, path)
    assert 0.8 - 0.1 <= clearance <= 0.8
    assert min_clearance_m(grid, np.array([[0.5, 1.5], [3.5, 1.5]])) == 0.0  # through the box
