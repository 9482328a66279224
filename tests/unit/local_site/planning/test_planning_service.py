"""The planning service's core on what the overhead camera really sees: floor map, objects,
stand point, route (A* and Dijkstra), route edits, infeasible selections with a reason, and
the check that re-plans when an obstacle appears on the route."""

from __future__ import annotations

import logging
import threading
from types import SimpleNamespace

import itertools
import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from common.camera_model import PinholeIntrinsics  # noqa: E402
from common.messages import ObjectList  # noqa: E402
from common.transforms import invert, planar_pose, transform_points  # noqa: E402
from local_site.perception.calibration import calibrate  # noqa: E402
from local_site.perception.detector import ColourDepthDetector  # noqa: E402
from local_site.perception.service import DEFAULT_CLASSES, MARKER_HSV, MARKERS_XY_M  # noqa: E402
from local_site.planning.arm_task import ArmTaskConfig, place_point, task_targets, unreachable  # noqa: E402
from local_site.planning.floor_map import FloorMapConfig, floor_grid  # noqa: E402
from local_site.planning.occupancy import OccupancyGrid, footprint_free  # noqa: E402
from local_site.planning.route import RouteEdit, RouteError, footprint_collision  # noqa: E402
from local_site.planning.service import rose_with_gripper  # noqa: E402
from local_site.planning.stand_point import StandPointError  # noqa: E402
from local_site.planning.route_drive import NoWayAround, RouteDrive
from local_site.planning.task_plan import (
    TaskPlanConfig,
    blocked_ahead,
    clutter_grid,
    items_hit,  # noqa: E402
    items_of,
    plan_task,
    replan_from,
    route_to,
)
from local_site.teaching.ik import ArmIk  # noqa: E402
from remote_site import scenario_world as sw  # noqa: E402
from remote_site.depth_noise import DepthNoise, DepthNoiseConfig  # noqa: E402
from remote_site.rendering import RgbdRenderer  # noqa: E402
from remote_site.world import load_scene  # noqa: E402

ARM, PLAN = ArmTaskConfig(), TaskPlanConfig()


def seen(world: sw.WorldSpec) -> dict:
    """Grid, bottles and box as the local site perceives them in one overhead frame."""
    model = load_scene(world=world.text())
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    with RgbdRenderer(model, camera_name="overhead", width=1280, height=960) as r:
        rgb, depth = r.render(data)
        k = r.intrinsics
    depth = DepthNoise(DepthNoiseConfig(enabled=True), seed=1).apply(depth)
    intr = PinholeIntrinsics(k.width, k.height, k.fx, k.fy, k.cx, k.cy)
    cal = calibrate(rgb, intr, MARKERS_XY_M, MARKER_HSV)
    found = ColourDepthDetector({n: [tuple(map(tuple, x)) for x in v] for n, v in DEFAULT_CLASSES.items()}).detect(
        rgb, depth, intr, cal.world_from_camera
    )
    return {
        "grid": floor_grid(rgb, depth, intr, cal, (0.0, 0.0), FloorMapConfig()),
        "tops": np.array([d.position_in_world_m for d in found if d.label != "box"]),
        "box": next(d.position_in_world_m for d in found if d.label == "box"),
        "layout": sw.layout(world),
        "box_yaw": next(d.yaw_rad for d in found if d.label == "box"),
    }


@pytest.fixture(scope="module")
def ik() -> ArmIk:
    return ArmIk()


@pytest.fixture(scope="module", params=["easy", "hard"])
def scene(request: pytest.FixtureRequest) -> dict:
    return seen(sw.WorldSpec(request.param, 3, 2))


@pytest.fixture(scope="module")
def easy_scene() -> dict:
    return seen(sw.WorldSpec("easy", 3, 2))


@pytest.mark.parametrize("algorithm", ["astar", "dijkstra"])
def test_plan_reaches_a_stand_point_from_which_the_arm_reaches_everything(
    scene: dict, ik: ArmIk, algorithm: str
) -> None:
    start = np.zeros(3)
    stand, route = plan_task(
        scene["grid"],
        scene["tops"],
        scene["box"],
        start,
        algorithm=algorithm,
        config=PLAN,
        arm=ARM,
        ik=ik,
        box_yaw_rad=scene["box_yaw"],
    )
    assert np.allclose(route.waypoints_xy[0], start[:2]) and np.allclose(route.waypoints_xy[-1], stand.xy_m)
    base_from_world = invert(planar_pose(stand.xy_m[0], stand.xy_m[1], stand.heading_rad))
    tops = transform_points(base_from_world, scene["tops"])
    box = transform_points(base_from_world, scene["box"][None])[0]
    assert unreachable(ik, task_targets(list(tops), box, ARM)) is None
    assert np.all(np.linalg.norm(tops[:, :2], axis=1) >= PLAN.min_distance_m - 1e-6)
    # against the true obstacles (not the map): the route keeps its footprint clear
    lay = scene["layout"]
    truth = OccupancyGrid.from_boxes(
        [(str(i), (x, y), (hx, hy), 0.0) for i, (x, y, hx, hy, _) in enumerate(lay.obstacles)],
        FloorMapConfig().extent_m,
        0.02,
    )
    assert (
        footprint_collision(
            truth,
            route.waypoints_xy,
            route.headings_rad,
            margin_m=0.03,
            start_yaw_rad=0.0,
            goal_yaw_rad=stand.heading_rad,
        )
        is None
    )


def test_astar_and_dijkstra_agree_on_the_cost(scene: dict, ik: ArmIk) -> None:
    a = plan_task(
        scene["grid"],
        scene["tops"],
        scene["box"],
        np.zeros(3),
        algorithm="astar",
        config=PLAN,
        arm=ARM,
        ik=ik,
        box_yaw_rad=scene["box_yaw"],
    )
    d = plan_task(
        scene["grid"],
        scene["tops"],
        scene["box"],
        np.zeros(3),
        algorithm="dijkstra",
        config=PLAN,
        arm=ARM,
        ik=ik,
        box_yaw_rad=scene["box_yaw"],
    )
    assert np.allclose(a[0].xy_m, d[0].xy_m)
    assert a[1].cost == pytest.approx(d[1].cost, rel=1e-9)
    assert a[1].expanded < d[1].expanded  # the heuristic saves work


def test_objects_too_far_apart_are_refused_with_the_reason(scene: dict, ik: ArmIk) -> None:
    tops = scene["tops"].copy()
    tops[0, :2] += [0.0, 1.2]  # one bottle moved a metre away from the others
    with pytest.raises(StandPointError) as err:
        plan_task(scene["grid"], tops, scene["box"], np.zeros(3), algorithm="astar", config=PLAN, arm=ARM, ik=ik)
    assert err.value.cause in ("too_far_apart", "out_of_reach")
    assert "m" in err.value.reason


def test_a_selection_inside_an_obstacle_is_refused(scene: dict, ik: ArmIk) -> None:
    x, y, hx, hy, _ = scene["layout"].obstacles[0]
    tops = np.array([[x, y, 0.06], [x + 0.05, y, 0.06]])
    with pytest.raises((StandPointError, RouteError)):
        plan_task(
            scene["grid"],
            tops,
            np.array([x, y + 0.1, 0.02]),
            np.zeros(3),
            algorithm="astar",
            config=PLAN,
            arm=ARM,
            ik=ik,
        )


def test_route_edits_replan_through_the_via_point_and_a_blocked_one_is_refused(easy_scene: dict, ik: ArmIk) -> None:
    scene = easy_scene
    stand, route = plan_task(
        scene["grid"],
        scene["tops"],
        scene["box"],
        np.zeros(3),
        algorithm="astar",
        config=PLAN,
        arm=ARM,
        ik=ik,
        box_yaw_rad=scene["box_yaw"],
    )
    grid = clutter_grid(scene["grid"], items_of(scene["tops"], scene["box"], ARM, scene["box_yaw"]), PLAN)
    via_xy = (0.3, 0.9 if route.waypoints_xy[1][1] < 0 else -0.9)  # a detour to the other side
    via = RouteEdit("insert", 0, via_xy).apply([])
    edited = route_to(grid, np.zeros(3), stand.xy_m, stand.heading_rad, via, "astar", PLAN)
    assert edited.via_indices and np.allclose(edited.waypoints_xy[edited.via_indices[0]], via_xy)
    assert edited.length_m > route.length_m
    x, y, *_ = scene["layout"].obstacles[0]
    with pytest.raises(RouteError) as err:
        route_to(
            grid, np.zeros(3), stand.xy_m, stand.heading_rad, RouteEdit("move", 0, (x, y)).apply(via), "astar", PLAN
        )
    assert err.value.cause == "via_blocked"


def test_a_new_obstacle_on_the_route_is_seen_as_blocking(easy_scene: dict, ik: ArmIk) -> None:
    scene = easy_scene
    stand, route = plan_task(
        scene["grid"],
        scene["tops"],
        scene["box"],
        np.zeros(3),
        algorithm="astar",
        config=PLAN,
        arm=ARM,
        ik=ik,
        box_yaw_rad=scene["box_yaw"],
    )
    grid = clutter_grid(scene["grid"], items_of(scene["tops"], scene["box"], ARM, scene["box_yaw"]), PLAN)
    assert blocked_ahead(grid, route, 0, np.zeros(3), stand.heading_rad, PLAN) is None
    assert (
        blocked_ahead(grid, route, len(route.headings_rad), np.append(stand.xy_m, 0.0), stand.heading_rad, PLAN) is None
    )
    a, b = route.waypoints_xy[0], route.waypoints_xy[1]
    mid = a + 0.6 * (b - a)
    cells = grid.cells.copy()
    rc = grid.cell_of(mid[None])[0]
    cells[rc[0] - 3 : rc[0] + 4, rc[1] - 3 : rc[1] + 4] = True  # a 0.28 m obstacle dropped on the first leg
    blocked = grid.with_cells(cells)
    assert blocked_ahead(blocked, route, 0, np.zeros(3), stand.heading_rad, PLAN) is not None
    detour = route_to(blocked, np.zeros(3), stand.xy_m, stand.heading_rad, [], "astar", PLAN)
    assert blocked_ahead(blocked, detour, 0, np.zeros(3), stand.heading_rad, PLAN) is None
    # the re-plan the service makes keeps the base off the objects and the box as well
    full = scene["grid"].with_cells(scene["grid"].cells | blocked.cells)
    items = items_of(scene["tops"], scene["box"], ARM, scene["box_yaw"])
    new = replan_from(full, np.zeros(3), stand.xy_m, stand.heading_rad, items, "astar", PLAN)
    assert blocked_ahead(blocked, new, 0, np.zeros(3), stand.heading_rad, PLAN) is None
    assert items_hit(items, new, 0.0, stand.heading_rad, PLAN.item_margin_m) is None  # exact outlines, by coal


def test_place_points_stay_inside_the_box_and_within_reach(ik: ArmIk) -> None:
    box = np.array([0.40, 0.05, 0.02])
    inner = sw.BOX_OUTER_HALF_M - sw.BOX_WALL_M - sw.BOTTLE_RADIUS_M
    points = [place_point(box, i, ARM) for i in range(4)]
    for p in points:
        assert np.linalg.norm(p[:2] - box[:2]) <= inner  # inside the walls whatever the box's yaw
        assert unreachable(ik, [p, p + [0, 0, ARM.approach_height_m]]) is None
    # apart enough that a bottle held 1 cm off its centre still misses the others
    gaps = [np.linalg.norm(a[:2] - b[:2]) for a, b in itertools.combinations(points, 2)]
    assert min(gaps) >= 2 * sw.BOTTLE_RADIUS_M + 0.02
    assert ARM.place_height_m - ARM.grasp_below_top_m > sw.BOX_WALL_M  # the object's bottom clears the box floor
    assert ARM.place_height_m - 0.0125 > sw.BOX_HEIGHT_M  # and the fingertips (12.5 mm past ee) its rim
    assert math.isclose(ARM.box_half_m, sw.BOX_OUTER_HALF_M) and math.isclose(ARM.box_wall_height_m, sw.BOX_HEIGHT_M)


def test_the_generated_stand_pose_is_clear_of_everything(ik: ArmIk) -> None:
    for clutter in ("easy", "medium", "hard"):
        for seed in range(10):
            lay = sw.layout(sw.WorldSpec(clutter, 3, seed))
            grid = OccupancyGrid.from_boxes(
                [(str(i), (x, y), (hx, hy), 0.0) for i, (x, y, hx, hy, _) in enumerate(lay.obstacles)],
                FloorMapConfig().extent_m,
                0.04,
            )
            x, y, yaw = lay.stand_pose
            assert footprint_free(grid, (x, y), yaw, length_m=0.58, width_m=0.38, margin_m=0.1), (clutter, seed)
            assert footprint_free(grid, (0.0, 0.0), 0.0, length_m=0.58, width_m=0.38, margin_m=0.1)


def _objects(top: list[float], hits: int) -> ObjectList:
    return ObjectList(
        camera="overhead",
        ids=[7],
        labels=["red"],
        positions_in_world_m=np.array([top]),
        positions_in_base_m=np.array([top]),
        hits=[hits],
    )


def test_a_grasp_is_confirmed_lifted_only_by_a_track_seen_to_rise_and_refuted_by_one_seen_still_standing() -> None:
    planned = np.array([2.7, 0.1, 0.06])
    judge = lambda objects: rose_with_gripper(objects, 7, planned, hits_before=10, rise_m=0.015, gate_m=0.04)  # noqa: E731
    assert judge(_objects([2.7, 0.1, 0.095], hits=11)) is True  # half way up to the gripper's 7 cm
    assert judge(_objects([2.7, 0.1, 0.07], hits=11)) is None  # a little higher: neither standing nor surely lifted
    assert judge(_objects([2.701, 0.1, 0.063], hits=11)) is False  # seen again where it stood: not lifted
    assert judge(_objects([2.701, 0.1, 0.061], hits=10)) is None  # only the track's last position: cannot tell
    assert judge(_objects([2.9, 0.1, 0.06], hits=11)) is None  # knocked away, not lifted and not standing there
    assert (
        rose_with_gripper(_objects([2.7, 0.1, 0.06], 11), 8, planned, hits_before=0, rise_m=0.015, gate_m=0.04) is None
    )


class _Svc:
    """What RouteDrive reads of its planning service: the map, the pose, the config, a log."""

    def __init__(self, grid, pose: np.ndarray) -> None:
        self.grid, self._pose, self._lock = grid, pose, threading.Lock()
        self.config = SimpleNamespace(plan=PLAN)
        self.node = SimpleNamespace(log=logging.getLogger("test.route_drive"))

    def pose(self) -> np.ndarray:
        return self._pose


@pytest.mark.parametrize("wall_x_m, stops", [(0.7, True), (2.0, False)])  # on the first segment, or beyond it
def test_a_new_obstacle_no_re_plan_avoids_stops_the_base_only_when_it_is_close(
    easy_scene: dict, ik: ArmIk, wall_x_m: float, stops: bool
) -> None:
    scene = easy_scene
    items = items_of(scene["tops"], scene["box"], ARM, scene["box_yaw"])
    stand, route = plan_task(
        scene["grid"], scene["tops"], scene["box"], np.zeros(3), algorithm="astar", config=PLAN, arm=ARM, ik=ik,
        box_yaw_rad=scene["box_yaw"],
    )  # fmt: skip
    grid = scene["grid"]
    cells = grid.cells.copy()
    column = grid.cell_of(np.array([[wall_x_m, 0.0]]))[0][1]
    cells[:, column - 2 : column + 3] = True  # a wall across the whole arena: no way around
    drive = RouteDrive(_Svc(grid.with_cells(cells), np.zeros(3)))
    plan = SimpleNamespace(items=items, stand=stand, algorithm="astar")
    if stops:
        with pytest.raises(NoWayAround, match="the segment the base drives"):
            drive.replan_if_blocked(route, 0, plan)
    else:
        assert drive.replan_if_blocked(route, 0, plan) is None  # further on: drive on, a later map may clear it
