"""Where to stand and how to get there for one pick-and-place selection (pure, no I/O).

The task's own items (the selected objects and the box) are special on the floor map: the
arm reaches over them, so the growth the map adds for the clutter's sake must not keep the
base away from them. Their blobs are cleared from the map (``clutter_grid``): stand points
and routes are planned on the clutter alone with the full margin, and the base is checked
against the items exactly (their outlines, grown by the perceived positions' uncertainty,
against the footprint, by coal: item_clearance.py), at the stand point and along the route.
Stand points are searched over the whole candidate set (circles around the objects, the box
and their centroid, several headings), ranked by clearance and reach margin
(``_rank``); a candidate is accepted only if every pick and place target is reachable
top-down from it (IK) and a route with a heading plan reaches it, driving straight in over
its last ``docking_m`` (a turn in place there would sweep a corner over the bottles).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass

import numpy as np

from common.transforms import invert, planar_pose, transform_points
from local_site.planning.arm_task import ArmTaskConfig, task_targets, unreachable
from local_site.planning.item_clearance import clearance_to, floor_prism
from local_site.planning.occupancy import OccupancyGrid
from local_site.planning.route import (
    YOUBOT_FOOTPRINT_M,
    Route,
    RouteError,
    footprint_collision,
    plan_headings,
    replan_through,
    route_poses,
)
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
    stand_item_margin_m: float = 0.025  # base to the items at the stand point (exact outlines, grown by uncertainty):
    # the base stops within ~2 cm of where it was sent (hard seed 5 with 5 mm: it touched the box)
    uncertainty_k: float = 2.0  # items grown by this many standard deviations of their perceived position
    heading_offsets_rad: tuple[float, ...] = (0.0, -0.15, 0.15, -0.3, 0.3)  # stand headings tried, off the centroid
    radial_step_m: float = 0.02
    angular_step_rad: float = math.radians(4.0)
    max_accept_tries: int = 30
    split_accept_tries: int = 10  # per subset, when the task is split over stand points
    rank_clearance_cap_m: float = 0.10  # clearance worth having, to the clutter ...
    rank_item_clearance_cap_m: float = 0.04  # ... to the items (the arm must still reach them) ...
    rank_reach_cap_m: float = 0.04  # ... and reach to spare
    rank_start_weight: float = 0.01  # per metre from the start: a tie-break
    docking_m: tuple[float, ...] = (
        0.3,
        0.18,
    )  # the straight last stretch into the stand point, tried in turn (then none)

    def __post_init__(self) -> None:
        if not 0 < self.min_distance_m < self.max_distance_m:
            raise ValueError("need 0 < min_distance_m < max_distance_m")


def items_of(
    tops: np.ndarray,
    box: np.ndarray,
    arm: ArmTaskConfig,
    box_yaw_rad: float = 0.0,
    uncertainty_m: np.ndarray | None = None,
    k: float = 2.0,
) -> list[Item]:
    """The selected objects (squares around their discs) and the box (its square outline, at
    the yaw perception measured), each grown by ``k`` times its measured position
    uncertainty (one per object, then the box; perception's spread of the track's detections)."""
    n = len(tops)
    grow = np.zeros(n + 1) if uncertainty_m is None else k * np.nan_to_num(np.asarray(uncertainty_m, float), nan=0.0)
    return [(np.asarray(t, float)[:2], arm.object_radius_m + float(grow[i]), 0.0) for i, t in enumerate(tops)] + [
        (np.asarray(box, float)[:2], arm.box_half_m + BOX_ALLOWANCE_M + float(grow[n]), float(box_yaw_rad))
    ]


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
    return OccupancyGrid.from_boxes(
        [(f"item_{k}", xy[:2], (h, h), yaw) for k, (xy, h, yaw) in enumerate(items)], grid.extent_m, grid.resolution_m
    )


def grown(items: list[Item], grid: OccupancyGrid, config: TaskPlanConfig) -> list[tuple[np.ndarray, float]]:
    """Discs as far as the map's blobs of the items reach (their squares, its growth and a cell)."""
    return [(xy, h * 2**0.5 + config.map_grow_m + 1.5 * grid.resolution_m) for xy, h, _ in items]


def clutter_grid(grid: OccupancyGrid, items: list[Item], config: TaskPlanConfig) -> OccupancyGrid:
    """The map without the items: what routes are planned and re-checked on."""
    return clear_items(grid, grown(items, grid, config))


def task_grid(grid: OccupancyGrid, items: list[Item], config: TaskPlanConfig) -> OccupancyGrid:
    """The map for this task: the items' blobs replaced by the items as they are."""
    return clear_items(grid, grown(items, grid, config)).merge(items_grid(grid, items))


def route_to(
    grid: OccupancyGrid,
    start: np.ndarray,
    goal_xy: np.ndarray,
    goal_yaw: float,
    via: list[tuple[float, float]],
    algorithm: str,
    config: TaskPlanConfig,
) -> Route:
    """The route from the base pose ``start`` (x, y, yaw) through ``via`` onto the goal pose."""
    return replan_through(
        grid,
        start[:2],
        goal_xy,
        via,
        algorithm=algorithm,
        start_yaw_rad=float(start[2]),
        goal_yaw_rad=float(goal_yaw),
        footprint_margin_m=config.footprint_margin_m,
        clearance_weight=config.clearance_weight,
        clearance_falloff_m=config.clearance_falloff_m,
    )


def items_hit(
    items: list[Item], route: Route, start_yaw: float, goal_yaw: float, margin_m: float, step_m: float = 0.02
) -> tuple[float, float, float] | None:
    """The first (x, y, yaw) on ``route`` where the footprint comes closer than ``margin_m``
    to an item (exactly, item_clearance.py), or None."""
    poses = route_poses(
        route.waypoints_xy, route.headings_rad, start_yaw_rad=start_yaw, goal_yaw_rad=goal_yaw, step_m=step_m
    )
    least, k = clearance_to(poses, item_prisms(items), YOUBOT_FOOTPRINT_M)
    return None if least >= margin_m else tuple(float(v) for v in poses[k])  # type: ignore[return-value]


def item_prisms(items: list[Item]) -> list:
    return [floor_prism(float(xy[0]), float(xy[1]), yaw, h, h) for xy, h, yaw in items]


def _rank(clutter: OccupancyGrid, items: list[Item], start: np.ndarray, config: TaskPlanConfig):
    """The stand-point ranking: clearance (to the clutter by the map's distance field, to the
    items by the footprint rectangle's distance to their outlines) and the arm's reach margin,
    each worth having up to a cap; the distance from the start only breaks ties."""
    field = clutter.distance_m(edge_occupied=True)
    half = 0.5 * np.asarray(YOUBOT_FOOTPRINT_M)

    def cost(points: np.ndarray, headings: np.ndarray, reach: np.ndarray) -> np.ndarray:
        rc = clutter.cell_of(points)
        inside = clutter.in_bounds(rc)
        to_clutter = np.zeros(len(points))
        to_clutter[inside] = field[rc[inside, 0], rc[inside, 1]] - math.hypot(*half)  # conservative for any yaw
        c, s = np.cos(headings), np.sin(headings)
        to_items = np.full(len(points), math.inf)
        for xy, h, _ in items:
            d = np.asarray(xy, float)[:2] - points
            local = np.abs(np.stack((c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]), axis=1))
            to_items = np.minimum(to_items, np.linalg.norm(np.maximum(local - half, 0.0), axis=1) - h * math.sqrt(2))
        score = (
            np.minimum(np.maximum(to_clutter, 0.0), config.rank_clearance_cap_m)
            + np.minimum(np.maximum(to_items, -1.0), config.rank_item_clearance_cap_m)
            + np.minimum(reach, config.rank_reach_cap_m)
        )
        return -score + config.rank_start_weight * np.linalg.norm(points - start[:2], axis=1)

    return cost


def plan_task(
    full_grid: OccupancyGrid,
    tops: np.ndarray,
    box: np.ndarray,
    start: np.ndarray,
    *,
    algorithm: str,
    config: TaskPlanConfig,
    arm: ArmTaskConfig,
    ik: ArmIk,
    box_yaw_rad: float = 0.0,
    uncertainty_m: np.ndarray | None = None,
) -> tuple[StandPoint, Route]:
    """The stand point and the route to it; StandPointError or RouteError with the reason.
    ``uncertainty_m`` (one per object, then the box) grows each item's outline."""
    tops, box, start = np.asarray(tops, float).reshape(-1, 3), np.asarray(box, float), np.asarray(start, float)
    items = items_of(tops, box, arm, box_yaw_rad, uncertainty_m, config.uncertainty_k)
    clutter = clutter_grid(full_grid, items, config)  # the stand point and the route, with the full margin
    routes: dict[tuple[float, float], Route] = {}
    reasons: list[str] = []

    def accept(point: StandPoint) -> bool:
        here = [(float(point.xy_m[0]), float(point.xy_m[1]), point.heading_rad)]
        least, _ = clearance_to(here, item_prisms(items), YOUBOT_FOOTPRINT_M)
        if least < config.stand_item_margin_m:
            reasons.append(f"the base would stand {least * 100:.1f} cm from an object or the box")
            return False
        base_from_world = invert(planar_pose(point.xy_m[0], point.xy_m[1], point.heading_rad))
        targets = task_targets(
            list(transform_points(base_from_world, tops)), transform_points(base_from_world, box[None])[0], arm
        )
        why = unreachable(ik, targets, slack_m=config.reach_slack_m)
        if why:
            reasons.append(f"arm cannot reach {why}")
            return False
        try:
            routes[(float(point.xy_m[0]), float(point.xy_m[1]))] = replan_from(
                full_grid, start, point.xy_m, point.heading_rad, items, algorithm, config
            )
        except RouteError as exc:
            reasons.append(exc.reason)
            return False
        return True

    sp_config = StandPointConfig(
        min_distance_m=config.min_distance_m,
        max_distance_m=config.max_distance_m,
        arm_reach_m=config.arm_reach_m,
        footprint_margin_m=config.stand_margin_m,
        around_each=True,
        heading_offsets_rad=config.heading_offsets_rad,
        radial_step_m=config.radial_step_m,
        angular_step_rad=config.angular_step_rad,
    )
    points = np.vstack((tops[:, :2], box[None, :2]))
    try:
        stand = find_stand_point(
            points,
            start[:2],
            clutter,
            sp_config,
            accept=accept,
            max_accept_tries=config.max_accept_tries,
            refused_spacing_m=0.03,
            rank=_rank(clutter, items, start, config),
        )
    except StandPointError as exc:
        if exc.cause == "refused" and reasons:
            raise StandPointError(f"{exc.reason}; first: {reasons[0]}", cause="refused") from None
        raise
    return stand, routes[(float(stand.xy_m[0]), float(stand.xy_m[1]))]


def _headings_with_items(
    route: Route,
    grid: OccupancyGrid,
    clutter: OccupancyGrid,
    start: np.ndarray,
    goal_yaw: float,
    config: TaskPlanConfig,
) -> Route | None:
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


def replan_from(
    full_grid: OccupancyGrid,
    pose: np.ndarray,
    goal_xy: np.ndarray,
    goal_yaw: float,
    items: list[Item],
    algorithm: str,
    config: TaskPlanConfig,
) -> Route:
    """A route from ``pose`` to the stand point: on the clutter with the full margin, kept
    off the items (yaws planned again with them if need be), driving straight in over the
    last ``docking_m`` (the first that works, else direct); RouteError (the last reason) if none."""
    clutter = clutter_grid(full_grid, items, config)
    ahead = np.array([math.cos(goal_yaw), math.sin(goal_yaw)])
    backs = [np.asarray(goal_xy, float)[:2] - d * ahead for d in config.docking_m]
    error = RouteError("no route", cause="no_path")
    for via in [*([(float(b[0]), float(b[1]))] for b in backs), []]:
        try:
            route = route_to(clutter, pose, goal_xy, goal_yaw, via, algorithm, config)
            return keep_off_items(route, full_grid, items, pose, goal_yaw, config)
        except RouteError as exc:
            error = exc
    raise error


def keep_off_items(
    route: Route, full_grid: OccupancyGrid, items: list[Item], pose: np.ndarray, goal_yaw: float, config: TaskPlanConfig
) -> Route:
    """``route`` if it keeps ``item_margin_m`` off the items (exactly), else the same
    waypoints with yaws planned again with them; RouteError if that does not help either."""
    hit = items_hit(items, route, float(pose[2]), goal_yaw, config.item_margin_m)
    if hit is None:
        return route
    clutter = clutter_grid(full_grid, items, config)
    fixed = _headings_with_items(route, task_grid(full_grid, items, config), clutter, pose, goal_yaw, config)
    if fixed is None or items_hit(items, fixed, float(pose[2]), goal_yaw, config.item_margin_m) is not None:
        raise RouteError(
            f"the base would touch an object or the box at ({hit[0]:.2f}, {hit[1]:.2f}, {hit[2]:.2f} rad)",
            cause="footprint",
        )
    return fixed


def blocked_ahead(
    grid: OccupancyGrid, route: Route, segment: int, pose: np.ndarray, goal_yaw: float, config: TaskPlanConfig
) -> tuple[float, float, float] | None:
    """Where the rest of ``route`` (from ``pose`` on, segment ``segment`` onwards) now hits the
    task grid, or None."""
    if segment >= len(route.headings_rad):  # only the final turn is left: checked when planned
        return None
    rest = np.vstack((np.asarray(pose, float)[:2], route.waypoints_xy[segment + 1 :]))
    return footprint_collision(
        grid, rest, route.headings_rad[segment:], start_yaw_rad=float(pose[2]), goal_yaw_rad=goal_yaw
    )


@dataclass(frozen=True, eq=False)
class Leg:
    """One stand point of a task and the objects picked from it (indices into the selection)."""

    objects: tuple[int, ...]
    stand: StandPoint
    route: Route  # from the start (the first leg) or the previous leg's stand point


def plan_legs(
    full_grid: OccupancyGrid,
    tops: np.ndarray,
    box: np.ndarray,
    start: np.ndarray,
    *,
    algorithm: str,
    config: TaskPlanConfig,
    arm: ArmTaskConfig,
    ik: ArmIk,
    box_yaw_rad: float = 0.0,
    uncertainty_m: np.ndarray | None = None,
) -> list[Leg]:
    """One stand point for every object if there is one; else the task split as a person
    would: the largest subset one stand point serves, then the rest from a second (and so
    on). StandPointError or RouteError (the whole selection's reason) if no split serves."""
    tops, box = np.asarray(tops, float).reshape(-1, 3), np.asarray(box, float)
    spread = np.zeros(len(tops) + 1) if uncertainty_m is None else np.asarray(uncertainty_m, float)

    def one(indices: tuple[int, ...], here: np.ndarray, tries: int) -> Leg:
        idx = list(indices)
        stand, route = plan_task(
            full_grid,
            tops[idx],
            box,
            here,
            algorithm=algorithm,
            config=dataclasses.replace(config, max_accept_tries=tries),
            arm=arm,
            ik=ik,
            box_yaw_rad=box_yaw_rad,
            uncertainty_m=np.append(spread[idx], spread[-1]),
        )
        return Leg(indices, stand, route)

    def split(indices: tuple[int, ...], here: np.ndarray) -> list[Leg] | None:
        for size in range(len(indices) - 1, 0, -1):
            for subset in itertools.combinations(indices, size):
                try:
                    first = one(subset, here, config.split_accept_tries)
                except (StandPointError, RouteError):
                    continue
                rest = tuple(i for i in indices if i not in subset)
                there = np.array([*first.stand.xy_m, first.stand.heading_rad])
                try:
                    return [first, one(rest, there, config.split_accept_tries)]
                except (StandPointError, RouteError):
                    more = split(rest, there) if len(rest) > 1 else None
                    if more:
                        return [first, *more]
        return None

    everything = tuple(range(len(tops)))
    try:
        return [one(everything, np.asarray(start, float), config.max_accept_tries)]
    except (StandPointError, RouteError) as whole:
        if len(tops) < 2 or whole.cause == "start_blocked":
            raise
        legs = split(everything, np.asarray(start, float))
        if legs is None:
            alone = []  # which objects no stand point serves even on their own, and why
            for i in everything:
                try:
                    one((i,), np.asarray(start, float), config.split_accept_tries)
                except (StandPointError, RouteError) as exc:
                    alone.append(f"selected object {i + 1} cannot be served on its own: {exc.reason}")
            raise type(whole)(
                f"{whole.reason}; no split of the {len(tops)} objects over several stand points serves "
                f"them either{''.join('; ' + a for a in alone)}",
                cause=whole.cause,
            ) from None
        return legs


def leg_items(items: list[Item], leg: Leg) -> list[Item]:
    """The items of one leg: its objects and the box (the last item); the other objects
    stay on the map as obstacles."""
    return [items[i] for i in leg.objects] + [items[-1]]
