"""Where to stand and how to get there for one pick-and-place selection (pure, no I/O).

The task's own items (the selected objects and the box) are special on the floor map: the
arm reaches over them, so the growth the map adds for the clutter's sake must not keep the
base away from them. Their blobs are replaced by the items as perception located them
(``task_grid``) for the stand point; the route is planned on the clutter alone with the
full margin, then checked against the items with ``item_margin_m``. A candidate stand point is accepted only if every pick and place
target is reachable top-down from it (IK) and a route with a heading plan reaches it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from common.transforms import invert, planar_pose, transform_points
from local_site.planning.arm_task import ArmTaskConfig, task_targets, unreachable
from local_site.planning.occupancy import OccupancyGrid
from local_site.planning.route import Route, RouteError, footprint_collision, plan_headings, replan_through
from local_site.planning.stand_point import StandPoint, StandPointConfig, StandPointError, find_stand_point
from local_site.teaching.ik import ArmIk

Item = tuple[np.ndarray, float, float]  # floor (x, y) and half size, m; yaw, rad (a square)
BOX_ALLOWANCE_M = 0.005  # the box's outline as perceived: its yaw to ~2 degrees, its centre to ~2 mm


@dataclass(frozen=True)
class TaskPlanConfig:
    # S and D (eq. 21) only narrow the search: what decides is that the footprint is clear
    # and every target has a top-down IK solution (checked per candidate).
    min_distance_m: float = 0.25  # S
    max_distance_m: float = 0.45  # D
    arm_reach_m: float = 0.30  # from the arm mount (top-down reach is ~0.30 m at 0.115 m up)
    reach_slack_m: float = 0.0  # targets must stay reachable this much further out
    footprint_margin_m: float = 0.03  # base to clutter along the route, on top of the map's growth (one cell)
    stand_margin_m: float = 0.0  # base to clutter and items at the stand point (grown by half a cell)
    item_margin_m: float = 0.0  # base to the items along the route (grown by half a cell; items rasterised whole)
    clearance_weight: float = 6.0  # cost per metre at the inflated boundary (x 7): routes keep to the middle of gaps
    clearance_falloff_m: float = 0.3
    map_grow_m: float = 0.03  # what the floor map added around everything it saw

    def __post_init__(self) -> None:
        if not 0 < self.min_distance_m < self.max_distance_m:
            raise ValueError("need 0 < min_distance_m < max_distance_m")


def items_of(tops: np.ndarray, box: np.ndarray, arm: ArmTaskConfig, box_yaw_rad: float = 0.0) -> list[Item]:
    """The selected objects (squares around their discs) and the box (its square outline, at
    the yaw perception measured)."""
    return [(np.asarray(t, float)[:2], arm.object_radius_m, 0.0) for t in tops] + [
        (np.asarray(box, float)[:2], arm.box_half_m + BOX_ALLOWANCE_M, float(box_yaw_rad))]


def clear_items(grid: OccupancyGrid, items: list[tuple[np.ndarray, float]]) -> OccupancyGrid:
    """The grid with every cell centre within each (xy, radius) disc freed."""
    h, w = grid.shape
    rows, cols = np.mgrid[0:h, 0:w]
    centres = grid.center_of(np.stack((rows.ravel(), cols.ravel()), axis=1)).reshape(h, w, 2)
    cells = grid.cells.copy()
    for xy, radius in items:
        cells &= np.linalg.norm(centres - np.asarray(xy, float)[:2], axis=2) > radius
    return grid.with_cells(cells)


def items_grid(grid: OccupancyGrid, items: list[Item]) -> OccupancyGrid:
    """Only the items, as their squares (the cells those overlap)."""
    return OccupancyGrid.from_boxes([(f"item_{k}", xy[:2], (h, h), yaw) for k, (xy, h, yaw) in enumerate(items)],
                                    grid.extent_m, grid.resolution_m)


def grown(items: list[Item], grid: OccupancyGrid, config: TaskPlanConfig) -> list[tuple[np.ndarray, float]]:
    """Discs as far as the map's blobs of the items reach (their squares, its growth and a cell)."""
    return [(xy, h * 2 ** 0.5 + config.map_grow_m + 1.5 * grid.resolution_m) for xy, h, _ in items]


def clutter_grid(grid: OccupancyGrid, items: list[Item], config: TaskPlanConfig) -> OccupancyGrid:
    """The map without the items: what routes are planned and re-checked on."""
    return clear_items(grid, grown(items, grid, config))


def task_grid(grid: OccupancyGrid, items: list[Item], config: TaskPlanConfig) -> OccupancyGrid:
    """The map for this task: the items' blobs replaced by the items as they are."""
    return clear_items(grid, grown(items, grid, config)).merge(items_grid(grid, items))


def route_to(grid: OccupancyGrid, start: np.ndarray, goal_xy: np.ndarray, goal_yaw: float,
             via: list[tuple[float, float]], algorithm: str, config: TaskPlanConfig) -> Route:
    """The route from the base pose ``start`` (x, y, yaw) through ``via`` onto the goal pose."""
    return replan_through(grid, start[:2], goal_xy, via, algorithm=algorithm, start_yaw_rad=float(start[2]),
                          goal_yaw_rad=float(goal_yaw), footprint_margin_m=config.footprint_margin_m,
                          clearance_weight=config.clearance_weight, clearance_falloff_m=config.clearance_falloff_m)


def plan_task(full_grid: OccupancyGrid, tops: np.ndarray, box: np.ndarray, start: np.ndarray, *, algorithm: str,
              config: TaskPlanConfig, arm: ArmTaskConfig, ik: ArmIk, box_yaw_rad: float = 0.0) -> tuple[StandPoint, Route]:
    """The stand point and the route to it; StandPointError or RouteError with the reason."""
    tops, box, start = np.asarray(tops, float).reshape(-1, 3), np.asarray(box, float), np.asarray(start, float)
    items = items_of(tops, box, arm, box_yaw_rad)
    only_items = items_grid(full_grid, items)
    grid = task_grid(full_grid, items, config)  # clutter and items: for the stand point
    clutter = clutter_grid(full_grid, items, config)  # for the route, with the full margin
    routes: dict[tuple[float, float], Route] = {}
    reasons: list[str] = []

    def accept(point: StandPoint) -> bool:
        base_from_world = invert(planar_pose(point.xy_m[0], point.xy_m[1], point.heading_rad))
        targets = task_targets(list(transform_points(base_from_world, tops)),
                               transform_points(base_from_world, box[None])[0], arm)
        why = unreachable(ik, targets, slack_m=config.reach_slack_m)
        if why:
            reasons.append(f"arm cannot reach {why}")
            return False
        try:
            route = route_to(clutter, start, point.xy_m, point.heading_rad, [], algorithm, config)
        except RouteError as exc:
            reasons.append(exc.reason)
            return False
        hit = footprint_collision(only_items, route.waypoints_xy, route.headings_rad, margin_m=config.item_margin_m,
                                  start_yaw_rad=float(start[2]), goal_yaw_rad=point.heading_rad)
        if hit is not None:  # the heading plan did not know the items: plan the yaws again with them
            route = _headings_with_items(route, grid, clutter, only_items, start, point.heading_rad, config) or route
            hit = footprint_collision(only_items, route.waypoints_xy, route.headings_rad, margin_m=config.item_margin_m,
                                      start_yaw_rad=float(start[2]), goal_yaw_rad=point.heading_rad)
        if hit is not None:
            reasons.append(f"the base would touch an object or the box at ({hit[0]:.2f}, {hit[1]:.2f}, {hit[2]:.2f} rad)")
            return False
        routes[(float(point.xy_m[0]), float(point.xy_m[1]))] = route
        return True

    sp_config = StandPointConfig(min_distance_m=config.min_distance_m, max_distance_m=config.max_distance_m,
                                 arm_reach_m=config.arm_reach_m, footprint_margin_m=config.stand_margin_m)
    points = np.vstack((tops[:, :2], box[None, :2]))
    try:
        stand = find_stand_point(points, start[:2], grid, sp_config, accept=accept, max_accept_tries=40,
                                 refused_spacing_m=0.03)
    except StandPointError as exc:
        if exc.cause == "refused" and reasons:
            raise StandPointError(f"{exc.reason}; first: {reasons[0]}", cause="refused") from None
        raise
    return stand, routes[(float(stand.xy_m[0]), float(stand.xy_m[1]))]


def _headings_with_items(route: Route, grid: OccupancyGrid, clutter: OccupancyGrid, only_items: OccupancyGrid,
                         start: np.ndarray, goal_yaw: float, config: TaskPlanConfig) -> Route | None:
    """The same waypoints with yaws planned against clutter and items, if they keep the full
    margin to the clutter; else None."""
    kw = {"start_yaw_rad": float(start[2]), "goal_yaw_rad": float(goal_yaw)}
    try:
        headings = plan_headings(grid, route.waypoints_xy, margin_m=config.item_margin_m, **kw)
    except RouteError:
        return None
    if footprint_collision(clutter, route.waypoints_xy, headings, margin_m=config.footprint_margin_m, **kw) is not None:
        return None
    return dataclasses.replace(route, headings_rad=headings)


def replan_from(full_grid: OccupancyGrid, pose: np.ndarray, goal_xy: np.ndarray, goal_yaw: float, items: list[Item],
                algorithm: str, config: TaskPlanConfig) -> Route:
    """A new route from ``pose`` to the stand point: on the clutter with the full margin, and
    kept off the items (yaws planned again with them if need be); RouteError if none."""
    route = route_to(clutter_grid(full_grid, items, config), pose, goal_xy, goal_yaw, [], algorithm, config)
    return keep_off_items(route, full_grid, items, pose, goal_yaw, config)


def keep_off_items(route: Route, full_grid: OccupancyGrid, items: list[Item], pose: np.ndarray, goal_yaw: float,
                   config: TaskPlanConfig) -> Route:
    """``route`` if it keeps off the items, else the same waypoints with yaws planned again
    with them; RouteError if that does not help either."""
    clutter = clutter_grid(full_grid, items, config)
    only_items = items_grid(full_grid, items)
    kw = {"start_yaw_rad": float(pose[2]), "goal_yaw_rad": float(goal_yaw)}
    if footprint_collision(only_items, route.waypoints_xy, route.headings_rad, margin_m=config.item_margin_m, **kw) is None:
        return route
    fixed = _headings_with_items(route, task_grid(full_grid, items, config), clutter, only_items, pose, goal_yaw, config)
    if fixed is None or footprint_collision(only_items, fixed.waypoints_xy, fixed.headings_rad,
                                            margin_m=config.item_margin_m, **kw) is not None:
        raise RouteError("the new route would touch an object or the box", cause="footprint")
    return fixed


def blocked_ahead(grid: OccupancyGrid, route: Route, segment: int, pose: np.ndarray, goal_yaw: float,
                  config: TaskPlanConfig) -> tuple[float, float, float] | None:
    """Where the rest of ``route`` (from ``pose`` on, segment ``segment`` onwards) now hits the
    task grid, or None."""
    if segment >= len(route.headings_rad):  # only the final turn is left: checked when planned
        return None
    rest = np.vstack((np.asarray(pose, float)[:2], route.waypoints_xy[segment + 1:]))
    return footprint_collision(grid, rest, route.headings_rad[segment:], start_yaw_rad=float(pose[2]),
                               goal_yaw_rad=goal_yaw)
