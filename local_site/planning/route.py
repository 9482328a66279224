"""Base routes on the floor grid: A* or Dijkstra with a clearance cost (seed 003 4.6, seed
004 III-D), line-of-sight simplification, and re-planning through operator via points.

Inflation choice for the youBot (0.58 x 0.38 m, holonomic): the search inflates obstacles by
the *inscribed* radius plus a margin (0.19 + 0.05 m = ``YOUBOT_ROUTE_RADIUS_M``), not the
circumscribed 0.35 m, which would close every 0.7 m gap. A disc that small does not make the
rectangle safe by itself, so every route also gets a heading plan (``plan_headings``): the
yaw the base holds on each segment, chosen so the rectangle, translated along the segment
(sideways if need be: mecanum) and turned in place at the waypoints, clears every obstacle
by ``footprint_margin_m``; where the route hugs a corner too tightly for that, the search
is repeated with fatter discs. No plan at all = no route (RouteError cause "footprint").
The grid's edge counts as an obstacle (unknown beyond).
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from local_site.planning.occupancy import OccupancyGrid, sweep_free

YOUBOT_INSCRIBED_RADIUS_M = 0.19
YOUBOT_ROUTE_RADIUS_M = YOUBOT_INSCRIBED_RADIUS_M + 0.05
YOUBOT_FOOTPRINT_M = (0.58, 0.38)  # length along the heading, width
_SQRT2 = math.sqrt(2.0)
# (d_row, d_col, step in cells) of the 8-connected neighbourhood.
_MOVES = (
    (0, 1, 1.0),
    (1, 0, 1.0),
    (0, -1, 1.0),
    (-1, 0, 1.0),
    (1, 1, _SQRT2),
    (1, -1, _SQRT2),
    (-1, 1, _SQRT2),
    (-1, -1, _SQRT2),
)


class RouteError(Exception):
    """No route; ``cause`` is a stable tag (start_blocked, goal_blocked, via_blocked, no_path,
    outside_grid, footprint), the message says where and why."""

    def __init__(self, reason: str, *, cause: str) -> None:
        super().__init__(reason)
        self.reason = reason
        self.cause = cause


@dataclass(frozen=True, eq=False)
class Route:
    waypoints_xy: np.ndarray  # (N, 2) world metres, start first, goal last
    length_m: float  # of the waypoint polyline
    cost: float  # metres weighted by the clearance factor (>= 1), of the searched grid path
    expanded: int  # cells the search expanded
    headings_rad: np.ndarray | None = None  # (N-1,) yaw to hold on each segment (plan_headings)
    via_indices: tuple[int, ...] = ()  # waypoints that are operator via points


def clearance_factor(
    distance_m: np.ndarray, *, robot_radius_m: float, clearance_weight: float, clearance_falloff_m: float
) -> np.ndarray:
    """(H, W) cost per metre from a grid's ``distance_m()``: 1 + weight at the inflated
    boundary, falling linearly to 1 at ``clearance_falloff_m`` beyond it. Never below 1, so
    the octile distance stays an admissible heuristic."""
    spare_m = np.asarray(distance_m) - robot_radius_m
    return 1.0 + clearance_weight * np.clip(1.0 - spare_m / max(clearance_falloff_m, 1e-9), 0.0, 1.0)


def _check_endpoint(grid: OccupancyGrid, blocked: np.ndarray, xy: np.ndarray, what: str, cause: str) -> tuple[int, int]:
    rc = grid.cell_of(xy)
    if not grid.in_bounds(rc)[0]:
        raise RouteError(f"{what} ({xy[0]:.2f}, {xy[1]:.2f}) is outside the grid {grid.extent_m}", cause="outside_grid")
    r, c = int(rc[0, 0]), int(rc[0, 1])
    if blocked[r, c]:
        raise RouteError(
            f"{what} ({xy[0]:.2f}, {xy[1]:.2f}) is blocked: an obstacle is closer than the robot radius", cause=cause
        )
    return r, c


def _search(
    blocked: np.ndarray, factor: np.ndarray, start: tuple[int, int], goal: tuple[int, int], use_heuristic: bool
) -> tuple[list[int], float, int]:
    """8-connected search (no corner cutting) on flat lists; returns (cells, cost in cells, expanded)."""
    h, w = blocked.shape
    blk, fac = blocked.ravel().tolist(), factor.ravel().tolist()
    s, g_idx = start[0] * w + start[1], goal[0] * w + goal[1]
    gr, gc = goal
    best = {s: 0.0}
    parent = {s: -1}
    closed = bytearray(h * w)
    heap = [(0.0, 0.0, s)]
    expanded = 0
    while heap:
        _, neg_g, i = heapq.heappop(heap)
        if closed[i]:
            continue
        closed[i] = 1
        expanded += 1
        if i == g_idx:
            break
        g = -neg_g
        r, c = divmod(i, w)
        for dr, dc, step in _MOVES:
            rr, cc = r + dr, c + dc
            if rr < 0 or rr >= h or cc < 0 or cc >= w:
                continue
            j = rr * w + cc
            if blk[j] or closed[j] or (dr and dc and (blk[r * w + cc] or blk[rr * w + c])):
                continue
            ng = g + step * 0.5 * (fac[i] + fac[j])
            if ng < best.get(j, math.inf):
                best[j], parent[j] = ng, i
                est = ng
                if use_heuristic:  # octile distance: exact in free space with factor 1
                    dy, dx = abs(rr - gr), abs(cc - gc)
                    est += max(dx, dy) + (_SQRT2 - 1.0) * min(dx, dy)
                heapq.heappush(heap, (est, -ng, j))  # ties: deeper first
    if not closed[g_idx]:
        return [], math.inf, expanded
    cells = [g_idx]
    while parent[cells[-1]] >= 0:
        cells.append(parent[cells[-1]])
    return cells[::-1], best[g_idx], expanded


def _segment_samples(a: np.ndarray, b: np.ndarray, step_m: float) -> np.ndarray:
    n = max(2, math.ceil(float(np.linalg.norm(b - a)) / step_m) + 1)
    return a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)


def _values_at(grid: OccupancyGrid, values: np.ndarray, xy: np.ndarray, outside: float) -> np.ndarray:
    rc = grid.cell_of(xy)
    inside = grid.in_bounds(rc)
    out = np.full(len(rc), outside, dtype=float)
    out[inside] = values[rc[inside, 0], rc[inside, 1]]
    return out


def _heading(a: np.ndarray, b: np.ndarray) -> float | None:
    d = b - a
    return None if float(np.hypot(d[0], d[1])) < 1e-9 else math.atan2(d[1], d[0])


def _shortcut_test(
    grid: OccupancyGrid,
    blocked: np.ndarray,
    distance_m: np.ndarray,
    pts: np.ndarray,
    enough_clearance_m: float,
    footprint: dict[str, float] | None,
):  # -> (i, j, yaw) -> bool
    """Whether the straight line from grid path point i to j may replace the points between:
    it stays off the inflated obstacles, comes no closer to an obstacle than the grid path it
    replaces (one cell of slack; clearance beyond ``enough_clearance_m`` earns nothing), so
    it keeps the clearance the cost bought; and with a ``footprint`` (sweep_free keywords)
    the rectangle translated along it (lengthwise, or at ``yaw``) is free."""
    step = 0.25 * grid.resolution_m
    blocked_f = blocked.astype(float)
    path_d = np.minimum(_values_at(grid, distance_m, pts, 0.0), enough_clearance_m)

    def ok(i: int, j: int, yaw: float | None = None) -> bool:
        samples = _segment_samples(pts[i], pts[j], step)
        if _values_at(grid, blocked_f, samples, 1.0).any():
            return False
        kept_m = float(path_d[i : j + 1].min()) - grid.resolution_m
        if float(_values_at(grid, distance_m, samples, 0.0).min()) < kept_m:
            return False
        yaw = _heading(pts[i], pts[j]) if yaw is None else yaw
        if footprint is None or yaw is None:
            return True
        return bool(sweep_free(grid, np.array([[*pts[i], yaw], [*pts[j], yaw]]), **footprint)[0])

    return ok


def _simplify(ok, n: int, *, farthest: bool) -> list[int]:  # ok from _shortcut_test
    """Greedy shortcutting of an n-point path: to the farthest acceptable point, or (not
    ``farthest``) up to the first unacceptable one (more waypoints, closer to the grid)."""
    keep, anchor = [0], 0
    while anchor < n - 1:
        if farthest:
            j = n - 1
            while j > anchor + 1 and not ok(anchor, j):
                j -= 1
        else:
            j = anchor + 1
            while j + 1 < n and ok(anchor, j + 1):
                j += 1
        keep.append(j)
        anchor = j
    return keep


def _merge_same_heading(ok, idx: list[int], headings: np.ndarray) -> tuple[list[int], np.ndarray]:
    """Drop waypoints between segments the base drives at the same yaw, where the straight
    line at that yaw is acceptable too: a crab along a staircase becomes one segment."""
    keep, out, a = [idx[0]], [], 0
    while a < len(idx) - 1:
        b = a + 1
        while b + 1 < len(idx) and headings[b] == headings[a] and ok(idx[a], idx[b + 1], float(headings[a])):
            b += 1
        keep.append(idx[b])
        out.append(headings[a])
        a = b
    return keep, np.array(out)


def plan_route(
    grid: OccupancyGrid,
    start_xy: Sequence[float],
    goal_xy: Sequence[float],
    *,
    algorithm: str = "astar",
    robot_radius_m: float = YOUBOT_ROUTE_RADIUS_M,
    clearance_weight: float = 2.0,
    clearance_falloff_m: float = 0.4,
    simplify: bool = True,
    footprint_m: tuple[float, float] | None = YOUBOT_FOOTPRINT_M,
    footprint_margin_m: float = 0.05,
    start_yaw_rad: float | None = None,
    goal_yaw_rad: float | None = None,
) -> Route:
    """Least-cost 8-connected route from start to goal, obstacles inflated by ``robot_radius_m``,
    with a heading plan for the ``footprint_m`` (length, width) rectangle (None: a round
    robot, no headings). If the rectangle cannot follow the route (it hugs a corner), the
    search is repeated with discs 5 cm fatter, up to the circumscribed radius + margin.

    ``algorithm`` "astar" (octile heuristic, admissible since every cell costs >= 1 per
    metre) and "dijkstra" return routes of equal cost. Raises RouteError.
    """
    if algorithm not in ("astar", "dijkstra"):
        raise ValueError(f"algorithm must be 'astar' or 'dijkstra', got {algorithm!r}")
    if clearance_weight < 0 or robot_radius_m < 0:
        raise ValueError("clearance_weight and robot_radius_m must be >= 0")
    start, goal = np.asarray(start_xy, float).reshape(2), np.asarray(goal_xy, float).reshape(2)
    distance = grid.distance_m(edge_occupied=True)  # unknown beyond the grid's edge
    radii = [robot_radius_m]
    if footprint_m is not None:
        circumscribed = math.hypot(0.5 * footprint_m[0], 0.5 * footprint_m[1]) + footprint_margin_m
        radii += [r for r in np.arange(robot_radius_m + 0.05, circumscribed + 0.05, 0.05)]
    first: RouteError | None = None
    for k, radius in enumerate(radii):
        try:
            return _plan_once(
                grid,
                distance,
                start,
                goal,
                float(radius),
                algorithm == "astar",
                clearance_weight,
                clearance_falloff_m,
                simplify,
                footprint_m,
                footprint_margin_m,
                start_yaw_rad,
                goal_yaw_rad,
            )
        except RouteError as err:
            if err.cause != "footprint":
                if first is None:
                    raise
                break  # a fatter disc does not fit at all: report the footprint problem
            first = first or err
    assert first is not None
    raise RouteError(f"{first.reason} (also tried robot radii up to {radii[k]:.2f} m)", cause="footprint")


def _plan_once(
    grid: OccupancyGrid,
    distance: np.ndarray,
    start: np.ndarray,
    goal: np.ndarray,
    radius: float,
    astar: bool,
    weight: float,
    falloff: float,
    simplify: bool,
    footprint_m: tuple[float, float] | None,
    margin: float,
    start_yaw: float | None,
    goal_yaw: float | None,
) -> Route:
    blocked = grid.inflate(radius, edge_occupied=True).cells
    factor = clearance_factor(distance, robot_radius_m=radius, clearance_weight=weight, clearance_falloff_m=falloff)
    s = _check_endpoint(grid, blocked, start, "start", "start_blocked")
    g = _check_endpoint(grid, blocked, goal, "goal", "goal_blocked")
    cells, cost_cells, expanded = _search(blocked, factor, s, g, astar)
    if not cells:
        raise RouteError(
            f"no path from ({start[0]:.2f}, {start[1]:.2f}) to ({goal[0]:.2f}, {goal[1]:.2f}) "
            f"with {radius:.2f} m robot radius ({expanded} cells reachable)",
            cause="no_path",
        )
    w = grid.shape[1]
    centres = grid.center_of(np.array([divmod(i, w) for i in cells]))
    dense = np.vstack((start, centres[1:-1], goal)) if len(cells) > 1 else np.vstack((start, goal))
    rect = None if footprint_m is None else {"length_m": footprint_m[0], "width_m": footprint_m[1], "margin_m": margin}
    ok = _shortcut_test(grid, blocked, distance, dense, radius + falloff, rect)
    # Fewest waypoints first: a long shortcut may leave the rectangle no room to line up
    # before a gap; the grid path itself has the most room.
    candidates = (
        [
            lambda: _simplify(ok, len(dense), farthest=True),
            lambda: _simplify(ok, len(dense), farthest=False),
            lambda: _collinear_kept(dense),
        ]
        if simplify
        else [lambda: list(range(len(dense)))]
    )
    headings = None
    for n, make in enumerate(candidates):
        idx = make()
        if footprint_m is None:
            break
        try:
            headings = plan_headings(
                grid,
                dense[idx],
                footprint_m=footprint_m,
                margin_m=margin,
                start_yaw_rad=start_yaw,
                goal_yaw_rad=goal_yaw,
            )
            break
        except RouteError:
            if n == len(candidates) - 1:
                raise
    if headings is not None and simplify:
        idx, headings = _merge_same_heading(ok, idx, headings)
    pts = dense[idx]
    length = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
    return Route(pts, length, cost_cells * grid.resolution_m, expanded, headings)


def _collinear_kept(pts: np.ndarray) -> list[int]:
    """Indices of the path without interior points where the direction does not change."""
    d = np.diff(pts, axis=0)
    turn = np.abs(d[:-1, 0] * d[1:, 1] - d[:-1, 1] * d[1:, 0]) > 1e-12
    return [0, *(np.flatnonzero(turn) + 1).tolist(), len(pts) - 1]


def replan_through(
    grid: OccupancyGrid,
    start_xy: Sequence[float],
    goal_xy: Sequence[float],
    via: Sequence[Sequence[float]],
    **options: object,
) -> Route:
    """A route through the operator's via points in order (seed 003 4.6.2); each leg is
    planned with ``plan_route(**options)``. A blocked via point raises RouteError
    (cause "via_blocked") naming its index."""
    stops = [np.asarray(start_xy, float), *(np.asarray(v, float) for v in via), np.asarray(goal_xy, float)]
    pieces, via_indices, length, cost, expanded = [stops[0][None]], [], 0.0, 0.0, 0
    headings: list[np.ndarray] = []
    start_yaw, goal_yaw = options.pop("start_yaw_rad", None), options.pop("goal_yaw_rad", None)
    for k in range(len(stops) - 1):
        last = k == len(stops) - 2
        yaws = {"start_yaw_rad": start_yaw, "goal_yaw_rad": goal_yaw if last else None}
        try:
            leg = plan_route(grid, stops[k], stops[k + 1], **yaws, **options)  # type: ignore[arg-type]
        except RouteError as err:
            if err.reason.startswith("goal ") and k < len(stops) - 2:  # the leg's goal is via point k
                cause = "via_blocked" if err.cause == "goal_blocked" else err.cause
                raise RouteError(f"via point {k} {err.reason.removeprefix('goal ')}", cause=cause) from err
            if err.cause == "no_path":
                raise RouteError(f"leg {k} of {len(stops) - 1}: {err.reason}", cause="no_path") from err
            raise
        pieces.append(leg.waypoints_xy[1:])
        length, cost, expanded = length + leg.length_m, cost + leg.cost, expanded + leg.expanded
        if leg.headings_rad is not None:
            headings.append(leg.headings_rad)
            start_yaw = float(leg.headings_rad[-1])  # the next leg turns from where this one ends
        if not last:
            via_indices.append(sum(len(p) for p in pieces) - 1)
    all_headings = np.concatenate(headings) if headings else None
    return Route(np.vstack(pieces), length, cost, expanded, all_headings, tuple(via_indices))


def min_clearance_m(
    grid: OccupancyGrid, waypoints_xy: np.ndarray, *, distance_map_m: np.ndarray | None = None
) -> float:
    """A lower bound on the distance from the polyline to any occupied cell (as a square):
    the distance map at each sample, minus the sample's offset from its cell centre and half
    a cell diagonal. 0 if the polyline leaves the grid."""
    dist = grid.distance_m() if distance_map_m is None else distance_map_m
    pts = np.asarray(waypoints_xy, float).reshape(-1, 2)
    step = 0.5 * grid.resolution_m
    samples = np.vstack([_segment_samples(a, b, step) for a, b in zip(pts[:-1], pts[1:])] or [pts])
    rc = grid.cell_of(samples)
    if not grid.in_bounds(rc).all():
        return 0.0
    offset = np.linalg.norm(samples - grid.center_of(rc), axis=1)
    return float(max(0.0, np.min(dist[rc[:, 0], rc[:, 1]] - offset - 0.5 * _SQRT2 * grid.resolution_m)))


_TURN_STEP_RAD = math.radians(2.5)  # yaw samples for turns: corners move < 1.6 cm between them
_FIXED_HEADINGS = np.arange(24) * (math.tau / 24)  # candidate yaws, every 15 degrees


def _arc(yaw0: float, yaw1: float) -> np.ndarray:
    """Yaw samples of an in-place turn from yaw0 to yaw1, ends included."""
    n = max(2, math.ceil(abs(yaw1 - yaw0) / _TURN_STEP_RAD) + 1)
    return np.linspace(yaw0, yaw1, n)


def plan_headings(
    grid: OccupancyGrid,
    waypoints_xy: np.ndarray,
    *,
    footprint_m: tuple[float, float] = YOUBOT_FOOTPRINT_M,
    margin_m: float = 0.05,
    start_yaw_rad: float | None = None,
    goal_yaw_rad: float | None = None,
) -> np.ndarray:
    """(N-1,) yaw to hold on each segment so the rectangle, translated along the segments and
    turned in place at the waypoints (from ``start_yaw_rad`` at the start, onto
    ``goal_yaw_rad`` at the goal, if given), stays ``margin_m`` clear of every occupied or
    unknown cell.

    A small dynamic programme over candidate yaws (every 15 degrees, each segment's direction
    both ways, the start and goal yaws) minimising the total turn (rad) plus the askew angle
    (rad, driving backwards is not askew) times the metres driven askew. Consecutive yaws
    differ by the turn actually checked, so the base may drive sideways or backwards.
    Raises RouteError (cause "footprint").
    """
    pts = np.asarray(waypoints_xy, float).reshape(-1, 2)
    kw = {"length_m": footprint_m[0], "width_m": footprint_m[1], "margin_m": margin_m}
    n_seg = len(pts) - 1
    dirs = [_heading(a, b) for a, b in zip(pts[:-1], pts[1:])]
    cands = []
    for s, d in enumerate(dirs):
        extra = [] if d is None else [d, d + math.pi]
        extra += [start_yaw_rad] if s == 0 and start_yaw_rad is not None else []
        extra += [goal_yaw_rad] if s == n_seg - 1 and goal_yaw_rad is not None else []
        cands.append(np.unique(np.mod(np.concatenate((_FIXED_HEADINGS, extra)), math.tau)))
    seg_free: dict[tuple[int, float], bool] = {}

    def seg_ok(s: int, yaw: float) -> bool:  # translating at a fixed yaw sweeps one hull; symmetric mod pi
        key = (s, round(yaw % math.pi, 9))
        if key not in seg_free:
            seg_free[key] = bool(sweep_free(grid, np.array([[*pts[s], yaw], [*pts[s + 1], yaw]]), **kw)[0])
        return seg_free[key]

    n_yaw = round(math.pi / _TURN_STEP_RAD)
    yaw_step = math.pi / n_yaw
    step_free: dict[tuple[int, int], bool] = {}  # (waypoint, j): turning from yaw j to j + 1 (mod pi) is free

    def turn_ok(w: int, yaw0: float, yaw1: float) -> bool:
        if abs(yaw1 - yaw0) < 1e-12:
            return True
        lo, hi = sorted((yaw0, yaw1))
        first = math.floor(lo / yaw_step)
        for j in range(first, max(math.ceil(hi / yaw_step), first + 1)):  # bracketing steps: conservative
            key = (w, j % n_yaw)
            if key not in step_free:
                poses = np.array([[*pts[w], j * yaw_step], [*pts[w], (j + 1) * yaw_step]])
                step_free[key] = bool(sweep_free(grid, poses, **kw)[0])
            if not step_free[key]:
                return False
        return True

    cost = np.zeros(1)  # before segment 0: one state, the start yaw (free if not given)
    yaw_prev = np.array([math.nan if start_yaw_rad is None else start_yaw_rad])
    yaw_of: list[np.ndarray] = []
    back: list[np.ndarray] = []
    for s in range(n_seg):
        c = cands[s]
        seg_m = float(np.linalg.norm(pts[s + 1] - pts[s]))
        # askew angle mod pi: driving backwards is not askew
        askew = (
            np.zeros(len(c))
            if dirs[s] is None
            else np.abs(np.remainder(c - dirs[s] + 0.5 * math.pi, math.pi) - 0.5 * math.pi)
        )
        new_cost, new_yaw, new_back = np.full(len(c), math.inf), np.zeros(len(c)), np.full(len(c), -1)
        for k in range(len(c)):
            if not seg_ok(s, c[k]):
                continue
            for kp in np.flatnonzero(np.isfinite(cost)):
                y0 = yaw_prev[kp]
                y = c[k] if math.isnan(y0) else y0 + math.remainder(c[k] - y0, math.tau)
                total = cost[kp] + (0.0 if math.isnan(y0) else abs(y - y0)) + seg_m * askew[k]
                if total < new_cost[k] and (math.isnan(y0) or turn_ok(s, y0, y)):
                    new_cost[k], new_yaw[k], new_back[k] = total, y, kp
        if not np.isfinite(new_cost).any():
            a, b = pts[s], pts[s + 1]
            raise RouteError(
                f"no heading lets the {footprint_m[0]:.2f} x {footprint_m[1]:.2f} m base "
                f"(+{margin_m:.2f} m) pass segment {s} from ({a[0]:.2f}, {a[1]:.2f}) to "
                f"({b[0]:.2f}, {b[1]:.2f})",
                cause="footprint",
            )
        cost, yaw_prev = new_cost, new_yaw
        yaw_of.append(new_yaw)
        back.append(new_back)
    if goal_yaw_rad is not None:  # the final turn onto the requested heading, the short way
        for k in np.flatnonzero(np.isfinite(cost)):
            final = yaw_prev[k] + math.remainder(goal_yaw_rad - yaw_prev[k], math.tau)
            cost[k] = cost[k] + abs(final - yaw_prev[k]) if turn_ok(n_seg, yaw_prev[k], final) else math.inf
        if not np.isfinite(cost).any():
            raise RouteError(
                f"the base cannot turn to {goal_yaw_rad:.2f} rad at the goal ({pts[-1][0]:.2f}, {pts[-1][1]:.2f})",
                cause="footprint",
            )
    k = int(np.argmin(cost))
    out = np.zeros(n_seg)
    for s in range(n_seg - 1, -1, -1):
        out[s] = yaw_of[s][k]
        k = int(back[s][k])
    return out


def route_poses(
    waypoints_xy: np.ndarray,
    headings_rad: np.ndarray | None = None,
    *,
    start_yaw_rad: float | None = None,
    goal_yaw_rad: float | None = None,
    step_m: float | None = None,
) -> list[tuple[float, float, float]]:
    """The (x, y, yaw) poses the base passes following the route: in-place turns sampled
    every few degrees, translations by their ends (the sweep between two poses is their
    hull) or, with ``step_m``, every ``step_m`` along them (for checks pose by pose)."""
    pts = np.asarray(waypoints_xy, float).reshape(-1, 2)
    if headings_rad is None:
        dirs = [_heading(a, b) for a, b in zip(pts[:-1], pts[1:])]
        headings_rad = np.array([0.0 if d is None else d for d in dirs])
        for s in range(1, len(headings_rad)):
            headings_rad[s] = headings_rad[s - 1] + math.remainder(headings_rad[s] - headings_rad[s - 1], math.tau)
    yaws = [float(h) for h in headings_rad]
    before = [start_yaw_rad if start_yaw_rad is not None else yaws[0], *yaws[:-1]]
    poses: list[tuple[float, float, float]] = []
    for a, b, y0, y in zip(pts[:-1], pts[1:], before, yaws):
        poses += [(a[0], a[1], t) for t in _arc(y0, y)]
        n = 1 if step_m is None else max(1, math.ceil(float(np.linalg.norm(b - a)) / step_m))
        poses += [(a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), y) for f in np.arange(1, n + 1) / n]
    if goal_yaw_rad is not None:
        end = yaws[-1] + math.remainder(goal_yaw_rad - yaws[-1], math.tau)
        poses += [(pts[-1][0], pts[-1][1], t) for t in _arc(yaws[-1], end)]
    return poses


def footprint_collision(
    grid: OccupancyGrid,
    waypoints_xy: np.ndarray,
    headings_rad: np.ndarray | None = None,
    *,
    footprint_m: tuple[float, float] = YOUBOT_FOOTPRINT_M,
    margin_m: float = 0.0,
    start_yaw_rad: float | None = None,
    goal_yaw_rad: float | None = None,
) -> tuple[float, float, float] | None:
    """The first (x, y, yaw) where the rectangle, holding ``headings_rad`` on each segment
    (default: driving lengthwise, turning the short way) and turning in place between them
    (from ``start_yaw_rad``, and onto ``goal_yaw_rad`` the short way, if given), touches an
    occupied or unknown cell; None if it never does."""
    poses = route_poses(waypoints_xy, headings_rad, start_yaw_rad=start_yaw_rad, goal_yaw_rad=goal_yaw_rad)
    free = sweep_free(grid, np.array(poses), length_m=footprint_m[0], width_m=footprint_m[1], margin_m=margin_m)
    if free.all():
        return None
    x, y, h = poses[int(np.argmin(free)) + 1]  # where the first failing motion ends
    return (float(x), float(y), float(h))


@dataclass(frozen=True)
class RouteEdit:
    """One operator edit of the via points: op "insert" (before ``index``; len appends),
    "move" or "delete"; ``xy_m`` for insert and move."""

    op: str
    index: int
    xy_m: tuple[float, float] | None = None

    def apply(self, via: Sequence[Sequence[float]]) -> list[tuple[float, float]]:
        if self.op == "insert":
            return insert_waypoint(via, self.index, self._xy())
        if self.op == "move":
            return move_waypoint(via, self.index, self._xy())
        if self.op == "delete":
            return delete_waypoint(via, self.index)
        raise RouteEditError(f"unknown route edit {self.op!r} (insert, move or delete)")

    def _xy(self) -> tuple[float, float]:
        if self.xy_m is None:
            raise RouteEditError(f"route edit {self.op!r} needs xy_m")
        return self.xy_m


class RouteEditError(IndexError):
    """A route edit that does not fit the current via points."""


def _point(xy: Sequence[float]) -> tuple[float, float]:
    p = np.asarray(xy, float).reshape(-1)
    if p.shape != (2,) or not np.all(np.isfinite(p)):
        raise RouteEditError(f"a via point must be two finite numbers, got {xy!r}")
    return (float(p[0]), float(p[1]))


def _index(via: Sequence[Sequence[float]], index: int, *, end_ok: bool = False) -> int:
    upper = len(via) + (1 if end_ok else 0)
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not 0 <= index < upper:
        raise RouteEditError(f"via index {index!r} out of range: {len(via)} via points")
    return int(index)


def insert_waypoint(via: Sequence[Sequence[float]], index: int, xy_m: Sequence[float]) -> list[tuple[float, float]]:
    out = [_point(v) for v in via]
    out.insert(_index(via, index, end_ok=True), _point(xy_m))
    return out


def move_waypoint(via: Sequence[Sequence[float]], index: int, xy_m: Sequence[float]) -> list[tuple[float, float]]:
    out = [_point(v) for v in via]
    out[_index(via, index)] = _point(xy_m)
    return out


def delete_waypoint(via: Sequence[Sequence[float]], index: int) -> list[tuple[float, float]]:
    out = [_point(v) for v in via]
    del out[_index(via, index)]
    return out
