"""Where the base should stand to pick a set of selected objects (seed 003 4.6.1, eqs. 19-21).

Candidates are p* = c + r (cos t, sin t) around the objects' centroid c, sampled finely in
r and t. r never needs to exceed D: ||p - c|| <= max_i ||p - x_i|| because c is a convex
combination of the x_i, so r in [0, D] covers every feasible point. A candidate is kept if
S <= ||p* - x_i|| <= D for every object (eq. 21), the arm mount (ahead of the base centre
when the base faces c) is within the arm's reach of every object, the 0.58 x 0.38 m
footprint facing c is collision-free, and the route planner could reach it from the start.
The kept candidate nearest the start wins (eq. 20); the start itself is a candidate, so a
base that already stands well does not move.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from local_site.planning.occupancy import OccupancyGrid, footprint_free
from local_site.planning.route import YOUBOT_FOOTPRINT_M, YOUBOT_ROUTE_RADIUS_M

YOUBOT_ARM_REACH_M = 0.5  # from the shoulder, arm stretched, roughly
YOUBOT_ARM_MOUNT_FORWARD_M = 0.143  # arm base ahead of the base centre
YOUBOT_LENGTH_M, YOUBOT_WIDTH_M = YOUBOT_FOOTPRINT_M


class StandPointError(Exception):
    """No stand point; ``cause`` is a stable tag (too_far_apart, out_of_reach, blocked,
    unreachable, start_blocked, refused), the message says why in numbers."""

    def __init__(self, reason: str, *, cause: str) -> None:
        super().__init__(reason)
        self.reason = reason
        self.cause = cause


def reach_limits_m(
    *,
    arm_reach_m: float = YOUBOT_ARM_REACH_M,
    arm_mount_forward_m: float = YOUBOT_ARM_MOUNT_FORWARD_M,
    half_length_m: float = 0.5 * YOUBOT_LENGTH_M,
    object_radius_m: float = 0.04,
    margin_m: float = 0.05,
) -> tuple[float, float]:
    """(S, D) for eq. 21 from the robot: S keeps the object clear of the base's front edge,
    D is the reach straight ahead (mount offset + arm reach)."""
    return half_length_m + object_radius_m + margin_m, arm_mount_forward_m + arm_reach_m


_S_M, _D_M = reach_limits_m()


@dataclass(frozen=True)
class StandPointConfig:
    min_distance_m: float = _S_M  # S
    max_distance_m: float = _D_M  # D
    arm_reach_m: float | None = YOUBOT_ARM_REACH_M  # None: only eq. 21, no per-object mount check
    arm_mount_forward_m: float = YOUBOT_ARM_MOUNT_FORWARD_M
    length_m: float = YOUBOT_LENGTH_M
    width_m: float = YOUBOT_WIDTH_M
    footprint_margin_m: float = 0.05
    route_robot_radius_m: float | None = YOUBOT_ROUTE_RADIUS_M  # None: skip the reachability check
    radial_step_m: float = 0.02
    angular_step_rad: float = math.radians(2.0)
    around_each: bool = False  # circles around each object too, not only their centroid
    heading_offsets_rad: tuple[float, ...] = (0.0,)  # headings tried, relative to facing the centroid

    def __post_init__(self) -> None:
        if not 0.0 <= self.min_distance_m < self.max_distance_m:
            raise ValueError(f"need 0 <= S < D, got S={self.min_distance_m}, D={self.max_distance_m}")
        if self.radial_step_m <= 0 or self.angular_step_rad <= 0:
            raise ValueError("sampling steps must be positive")


@dataclass(frozen=True, eq=False)
class StandPoint:
    xy_m: np.ndarray  # (2,) base centre in the world
    heading_rad: float  # base +x (the arm side) facing the objects' centroid
    distances_m: np.ndarray  # (K,) base centre to each object
    candidates: int  # candidates meeting the distance constraints
    reach_margin_m: float = math.inf  # the arm's reach less the distance to its farthest object


def _headings(points: np.ndarray, centroid: np.ndarray, objects: np.ndarray) -> np.ndarray:
    d = centroid - points
    near = np.linalg.norm(d, axis=1) < 1e-6  # standing on the centroid: face the first object
    d[near] = objects[0] - points[near]
    return np.arctan2(d[:, 1], d[:, 0])


Rank = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]  # (points, headings, reach margins) -> cost


def candidates(objects: np.ndarray, start: np.ndarray, config: StandPointConfig) -> tuple[np.ndarray, np.ndarray]:
    """(points (N, 2), headings (N,)): the start, then p* = c + r (cos t, sin t) on circles
    around every centre c (the objects' centroid and, with ``config.around_each``, each
    object: a stand point beside one of them is found on its own circles at small r), at
    r in [0, D] and every angle step; each point faces the centroid, turned by every
    ``config.heading_offsets_rad`` (the arm reaches to the side as well as ahead)."""
    centroid = objects.mean(axis=0)
    centres = np.vstack((centroid, objects)) if config.around_each else centroid[None]
    radii = np.arange(0.0, config.max_distance_m + 1e-9, config.radial_step_m)
    angles = np.arange(0.0, math.tau, config.angular_step_rad)
    rr, tt = np.meshgrid(radii, angles)
    ring = np.stack((rr * np.cos(tt), rr * np.sin(tt)), axis=-1).reshape(-1, 2)
    points = np.vstack([start[None], *(c + ring for c in centres)])
    facing = _headings(points, centroid, objects)
    offsets = np.asarray(config.heading_offsets_rad, float)
    heading = (facing[:, None] + offsets[None, :]).ravel()
    return np.repeat(points, len(offsets), axis=0), heading


def find_stand_point(
    objects_xy_m: np.ndarray,
    start_xy_m: Sequence[float],
    grid: OccupancyGrid,
    config: StandPointConfig = StandPointConfig(),
    *,
    accept: Callable[[StandPoint], bool] | None = None,
    max_accept_tries: int = 8,
    refused_spacing_m: float = 0.1,
    rank: Rank | None = None,
) -> StandPoint:
    """The collision-free, reachable stand point for all objects that ranks best (default:
    nearest the start, eq. 20), or StandPointError with the reason.

    ``rank`` gives each candidate a cost (lower first) from its point, heading and reach
    margin (the arm's reach less its farthest object; inf without the reach check).
    ``accept`` is a further, costlier test (e.g. "the route planner finds a route with a
    heading plan to it"); candidates are offered best first, each at least
    ``refused_spacing_m`` from the ones refused before, at most ``max_accept_tries`` times."""
    objects = np.asarray(objects_xy_m, float).reshape(-1, 2)
    start = np.asarray(start_xy_m, float).reshape(2)
    if len(objects) == 0 or not np.all(np.isfinite(objects)) or not np.all(np.isfinite(start)):
        raise ValueError("need at least one finite object position and a finite start")
    s_m, d_m = config.min_distance_m, config.max_distance_m
    cand, heading = candidates(objects, start, config)
    dist = np.linalg.norm(cand[:, None, :] - objects[None, :, :], axis=2)
    ok = np.all((dist >= s_m) & (dist <= d_m), axis=1)
    margin = np.full(len(cand), math.inf)
    if config.arm_reach_m is not None:
        mount = cand + config.arm_mount_forward_m * np.stack((np.cos(heading), np.sin(heading)), axis=1)
        margin = config.arm_reach_m - np.linalg.norm(mount[:, None, :] - objects[None, :, :], axis=2).max(axis=1)
        ok &= margin >= 0.0
    if not ok.any():
        raise _infeasible(objects, s_m, d_m, config)
    idx = np.flatnonzero(ok)
    cost = np.linalg.norm(cand[idx] - start, axis=1) if rank is None else rank(cand[idx], heading[idx], margin[idx])
    idx = idx[np.argsort(cost, kind="stable")]
    reachable = _reachable_cells(grid, start, config.route_robot_radius_m)
    if reachable is None:
        in_reach = np.ones(len(idx), bool)
    else:  # cheap lookup first: footprint checks only where the route planner can get to
        rc = grid.cell_of(cand[idx])
        inside = grid.in_bounds(rc)
        in_reach = np.zeros(len(idx), bool)
        in_reach[inside] = reachable[rc[inside, 0], rc[inside, 1]]

    def free(i: int) -> bool:
        return footprint_free(
            grid,
            cand[i],
            heading[i],
            length_m=config.length_m,
            width_m=config.width_m,
            margin_m=config.footprint_margin_m,
        )

    refused: list[np.ndarray] = []
    for i in idx[in_reach]:
        if any(np.linalg.norm(cand[i] - r) < refused_spacing_m for r in refused) or not free(i):
            continue
        point = StandPoint(cand[i].copy(), float(heading[i]), dist[i].copy(), len(idx), float(margin[i]))
        if accept is None or accept(point):
            return point
        refused.append(cand[i])
        if len(refused) >= max_accept_tries:
            break
    if refused:
        raise StandPointError(
            f"{len(refused)} collision-free, reachable stand points were refused by the caller's "
            f"check, the nearest at ({refused[0][0]:.2f}, {refused[0][1]:.2f})",
            cause="refused",
        )
    if any(free(i) for i in idx[~in_reach][:2000]):
        raise StandPointError(
            f"collision-free stand points exist but none is reachable from the start "
            f"({start[0]:.2f}, {start[1]:.2f}) with {config.route_robot_radius_m:.2f} m robot radius",
            cause="unreachable",
        )
    raise StandPointError(
        f"all {len(idx)} stand points within reach of the {len(objects)} objects put the "
        f"{config.length_m:.2f} x {config.width_m:.2f} m footprint "
        f"(+{config.footprint_margin_m:.2f} m) on an obstacle",
        cause="blocked",
    )


def _reachable_cells(grid: OccupancyGrid, start: np.ndarray, radius_m: float | None) -> np.ndarray | None:
    """(H, W) bool of free inflated cells connected to the start's cell. 4-connectivity is
    exactly what the route search reaches, since it never cuts corners."""
    if radius_m is None:
        return None
    free = ~grid.inflate(radius_m, edge_occupied=True).cells
    rc = grid.cell_of(start)
    if not grid.in_bounds(rc)[0] or not free[rc[0, 0], rc[0, 1]]:
        raise StandPointError(
            f"the start ({start[0]:.2f}, {start[1]:.2f}) is off the grid or closer than "
            f"{radius_m:.2f} m to an obstacle",
            cause="start_blocked",
        )
    _, labels = cv2.connectedComponents(free.astype(np.uint8), connectivity=4)
    return labels == labels[rc[0, 0], rc[0, 1]]


def _infeasible(objects: np.ndarray, s_m: float, d_m: float, config: StandPointConfig) -> StandPointError:
    """Why no point satisfies the distance constraints, in the most telling terms."""
    gaps = np.linalg.norm(objects[:, None, :] - objects[None, :, :], axis=2)
    i, j = np.unravel_index(int(np.argmax(gaps)), gaps.shape)
    if gaps[i, j] > 2.0 * d_m:
        return StandPointError(
            f"objects {i} and {j} are {gaps[i, j]:.2f} m apart: no stand point within {d_m:.2f} m of both",
            cause="too_far_apart",
        )
    reach = "" if config.arm_reach_m is None else f" with the arm ({config.arm_reach_m:.2f} m) reaching each"
    return StandPointError(
        f"no stand point is between {s_m:.2f} and {d_m:.2f} m from all {len(objects)} "
        f"objects{reach} (objects spread {gaps[i, j]:.2f} m)",
        cause="out_of_reach",
    )
