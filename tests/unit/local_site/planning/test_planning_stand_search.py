"""Issue 19: the stand-point search over the whole candidate set, ranked by clearance and
reach; the base checked against the items exactly (grown by their measured uncertainty);
the floor map and the object tracks fused over frames; a task split over two stand points
when no one serves every object."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.robot_model import ArmKinematics
from common.transforms import invert, planar_pose, transform_points
from local_site.perception.detector import Detection
from local_site.perception.tracker import Tracker
from local_site.planning.arm_task import ArmTaskConfig, task_targets, unreachable
from local_site.planning.floor_map import FloorFusion, FloorMapConfig
from local_site.planning.item_clearance import clearance_to, floor_prism
from local_site.planning.occupancy import OccupancyGrid
from local_site.planning.route import RouteError
from local_site.planning.stand_point import StandPointConfig, StandPointError, candidates, find_stand_point
from local_site.planning.task_plan import TaskPlanConfig, item_prisms, items_hit, items_of, plan_legs, plan_task
from local_site.teaching.ik import ArmIk
from remote_site import scenario_world as sw

ARM, PLAN = ArmTaskConfig(), TaskPlanConfig()
EXTENT = (-0.8, -1.45, 3.5, 1.45)


@pytest.fixture(scope="module")
def ik() -> ArmIk:
    return ArmIk(ArmKinematics())


def truth_grid(world: sw.WorldSpec) -> tuple[OccupancyGrid, np.ndarray, np.ndarray, float, sw.Layout]:
    """The map the overhead camera would make of the generated world without noise:
    obstacles, box and bottles as 3 cm cells, grown by one cell."""
    lay = sw.layout(world)
    yaw = lay.stand_pose[2]
    boxes = [(f"o{i}", (x, y), (hx, hy), 0.0) for i, (x, y, hx, hy, _) in enumerate(lay.obstacles)]
    boxes.append(("box", lay.box_xy, (sw.BOX_OUTER_HALF_M, sw.BOX_OUTER_HALF_M), yaw))
    boxes += [(f"b{i}", xy, (sw.BOTTLE_RADIUS_M, sw.BOTTLE_RADIUS_M), 0.0) for i, xy in enumerate(lay.objects_xy)]
    grid = OccupancyGrid.from_boxes(boxes, EXTENT, 0.03).inflate(0.03)
    tops = np.array([[x, y, 2 * sw.BOTTLE_HALF_HEIGHT_M] for x, y in lay.objects_xy])
    return grid, tops, np.array([*lay.box_xy, sw.BOX_HEIGHT_M]), yaw, lay


def test_clearance_to_items_is_exact() -> None:
    square = floor_prism(1.0, 0.0, 0.0, 0.05, 0.05)
    # footprint 0.58 long at the origin facing +x: its front edge at 0.29, the square's near face at 0.95
    least, k = clearance_to([(0.0, 0.0, 0.0), (0.6, 0.0, 0.0)], [square], (0.58, 0.38))
    assert k == 1 and least == pytest.approx(0.95 - 0.6 - 0.29, abs=1e-6)
    turned, _ = clearance_to([(0.6, 0.0, math.pi / 2)], [square], (0.58, 0.38))
    assert turned == pytest.approx(0.95 - 0.6 - 0.19, abs=1e-6)  # sideways: the half width
    far, where = clearance_to([(-3.0, 0.0, 0.0)], [square], (0.58, 0.38))
    assert far == math.inf and where == -1  # out of range: not computed


def test_items_grow_by_their_measured_uncertainty() -> None:
    tops, box = np.array([[1.0, 0.0, 0.06]]), np.array([1.3, 0.0, 0.035])
    plain = items_of(tops, box, ARM)
    grown = items_of(tops, box, ARM, 0.0, np.array([0.004, 0.002]), k=2.0)
    assert grown[0][1] == pytest.approx(plain[0][1] + 0.008) and grown[1][1] == pytest.approx(plain[1][1] + 0.004)


@pytest.mark.parametrize("seed", [2, 3, 7])
def test_the_generated_stand_pose_is_clear_exactly_but_not_on_the_grid_and_the_search_finds_one(
    seed: int, ik: ArmIk
) -> None:
    """The hard seeds the old search refused: the generator's own pose touches the items'
    3 cm cells, but not the items; the search over all candidates finds a stand point the arm
    serves, clear of the items, and a route that drives straight in."""
    grid, tops, box, yaw, lay = truth_grid(sw.WorldSpec("hard", 3, seed))
    items = items_of(tops, box, ARM, yaw)
    least, _ = clearance_to([lay.stand_pose], item_prisms(items), (0.58, 0.38))
    assert least > 0.02  # the generator keeps the bottles ahead of the front edge
    stand, route = plan_task(
        grid, tops, box, np.zeros(3), algorithm="astar", config=PLAN, arm=ARM, ik=ik, box_yaw_rad=yaw
    )
    here = [(stand.xy_m[0], stand.xy_m[1], stand.heading_rad)]
    assert clearance_to(here, item_prisms(items), (0.58, 0.38))[0] >= PLAN.stand_item_margin_m
    assert items_hit(items, route, 0.0, stand.heading_rad, PLAN.item_margin_m) is None
    base_from_world = invert(planar_pose(stand.xy_m[0], stand.xy_m[1], stand.heading_rad))
    targets = task_targets(
        list(transform_points(base_from_world, tops)), transform_points(base_from_world, box[None])[0], ARM
    )
    assert unreachable(ik, targets) is None
    np.testing.assert_allclose(route.waypoints_xy[-1], stand.xy_m)


def test_candidates_ring_every_object_and_turn_the_heading() -> None:
    objects = np.array([[1.0, 0.0], [1.2, 0.3]])
    config = StandPointConfig(around_each=True, heading_offsets_rad=(0.0, 0.2), angular_step_rad=math.radians(30))
    points, headings = candidates(objects, np.zeros(2), config)
    assert len(points) == len(headings) and len(points) % 2 == 0
    for c in (objects.mean(axis=0), *objects):  # r = 0 on each centre's circle: the centre itself
        assert np.any(np.linalg.norm(points - c, axis=1) < 1e-9)
    np.testing.assert_allclose(headings[1::2] - headings[0::2], 0.2)


def test_the_ranking_decides_the_order_and_the_default_is_nearest() -> None:
    grid = OccupancyGrid.empty((0.0, 0.0, 4.0, 3.0), 0.05)
    objects = np.array([[2.0, 1.5]])
    config = StandPointConfig()
    nearest = find_stand_point(objects, (0.5, 1.5), grid, config)
    most_reach = find_stand_point(objects, (0.5, 1.5), grid, config, rank=lambda p, h, reach: -reach)
    assert nearest.reach_margin_m < most_reach.reach_margin_m
    assert np.linalg.norm(nearest.xy_m - (0.5, 1.5)) < np.linalg.norm(most_reach.xy_m - (0.5, 1.5))


def test_one_noisy_frame_neither_closes_nor_opens_a_cell() -> None:
    config = FloorMapConfig(grow_m=0.0)
    empty = OccupancyGrid.empty((0.0, 0.0, 1.0, 1.0), 0.1)
    wall = empty.cells.copy()
    wall[:, 5] = True
    fusion, hidden = FloorFusion(0.35), np.zeros(empty.shape, bool)
    for _ in range(5):
        fused = fusion.update(empty.with_cells(wall), hidden, config)
    assert np.array_equal(fused.cells, wall)
    noisy = wall.copy()
    noisy[2, 2] = True  # a speck in one frame
    noisy[:, 5] = False  # and the wall missed in the same frame
    assert np.array_equal(fusion.update(empty.with_cells(noisy), hidden, config).cells, wall)
    assert np.array_equal(fusion.update(empty.with_cells(wall), hidden, config).cells, wall)
    new = wall.copy()
    new[7, 1] = True  # an obstacle that stays: on the map from its second frame
    assert not fusion.update(empty.with_cells(new), hidden, config).cells[7, 1]
    assert fusion.update(empty.with_cells(new), hidden, config).cells[7, 1]
    robot = np.zeros(empty.shape, bool)
    robot[:, 4:7] = True  # the robot hides the wall: the cells keep what they had, shown free
    fused = fusion.update(empty.with_cells(np.zeros_like(wall)), robot, config)
    assert not fused.cells[:, 5].any()
    assert fusion.update(empty.with_cells(new), hidden, config).cells[:, 5].all()


def test_a_track_is_the_mean_of_its_detections_with_their_spread_and_restarts_when_the_object_moves() -> None:
    rng = np.random.default_rng(0)
    tracker, truth = Tracker(), np.array([1.0, 0.5, 0.06])
    for _ in range(40):
        tracker.update([Detection("red", truth + np.append(rng.normal(0, 0.003, 2), 0.0), 100, (0.0, 0.0))])
    (track,) = tracker.tracks.values()
    assert np.linalg.norm(track.position_in_world_m[:2] - truth[:2]) < 0.002  # better than one detection
    assert 0.0015 < track.std_m < 0.0045  # the detections' spread, measured
    lifted = truth + np.array([0.0, 0.0, 0.07])
    tracker.update([Detection("red", lifted, 100, (0.0, 0.0))])
    assert np.allclose(track.position_in_world_m, lifted) and track.std_m == 0.0  # moved: the mean starts again


def test_a_selection_no_stand_point_serves_is_split_over_two(ik: ArmIk) -> None:
    grid = OccupancyGrid.empty(EXTENT, 0.03)
    box = np.array([2.0, 0.0, 0.035])
    tops = np.array([[2.0, 0.26, 0.06], [2.0, -0.26, 0.06]])  # either side of the box: out of one stand's reach
    with pytest.raises((StandPointError, RouteError)):
        plan_task(grid, tops, box, np.zeros(3), algorithm="astar", config=PLAN, arm=ARM, ik=ik)
    legs = plan_legs(grid, tops, box, np.zeros(3), algorithm="astar", config=PLAN, arm=ARM, ik=ik)
    assert len(legs) == 2 and sorted(i for leg in legs for i in leg.objects) == [0, 1]
    for leg in legs:
        base_from_world = invert(planar_pose(leg.stand.xy_m[0], leg.stand.xy_m[1], leg.stand.heading_rad))
        mine = [transform_points(base_from_world, tops[i][None])[0] for i in leg.objects]
        assert unreachable(ik, task_targets(mine, transform_points(base_from_world, box[None])[0], ARM)) is None
    np.testing.assert_allclose(legs[1].route.waypoints_xy[0], legs[0].stand.xy_m)  # the second from the first


def test_the_camera_confirms_only_what_stands_inside_the_box() -> None:
    from common.messages import ObjectList
    from local_site.planning.service import seen_in_box

    box, yaw, inner = np.array([2.0, 0.5, 0.035]), math.radians(30), 0.037
    c, s = math.cos(yaw), math.sin(yaw)
    inside = box[:2] + np.array([c * 0.03 - s * 0.03, s * 0.03 + c * 0.03])  # a slot, in the box's frame
    on_wall = box[:2] + np.array([c * 0.05, s * 0.05])  # over the wall along the box's x
    leaning = box[:2] + np.array([-s * 0.03, c * 0.03])  # inside the outline, but its top too high: leaning over
    objects = ObjectList(
        camera="overhead",
        ids=[1, 2, 3, 4, 5],
        labels=["red", "yellow", "green", "box", "magenta"],
        positions_in_world_m=np.array([[*inside, 0.068], [*on_wall, 0.068], [1.2, 0.0, 0.03], box, [*leaning, 0.09]]),
        positions_in_base_m=np.zeros((5, 3)),
        hits=[5, 5, 5, 5, 5],
    )
    assert seen_in_box(objects, ["red", "yellow", "green", "magenta"], box, yaw, inner) == [True, False, False, False]
    high = ObjectList(
        camera="overhead",
        ids=[1],
        labels=["red"],
        positions_in_world_m=np.array([[*inside, 0.15]]),
        positions_in_base_m=np.zeros((1, 3)),
        hits=[5],
    )
    assert seen_in_box(high, ["red"], box, yaw, inner) == [False]  # still in the gripper above the box


def test_one_plan_at_a_time_a_second_and_a_confirm_are_refused_and_cancel_never_waits() -> None:
    """The planning service's request lanes (issue 19, step 2): the slot logic of on_task,
    with the handlers replaced by ones that block until released."""
    import threading

    from common.messages import Reply, TaskRequest
    from local_site.planning.service import PlanningService

    service = PlanningService.__new__(PlanningService)  # the request logic only: no node, no camera
    service._plan_slot, service._planning_now = threading.Lock(), ("", 0.0)
    release, started = threading.Event(), threading.Event()

    def slow_plan(msg: TaskRequest) -> Reply:
        started.set()
        release.wait(10.0)
        return Reply(ok=True, reason="planned")

    service._plan = slow_plan
    service._confirm = lambda msg: Reply(ok=True, reason="confirmed")
    service._cancel = lambda msg: Reply(ok=True, reason="cancelled")
    answers: list[Reply] = []
    first = threading.Thread(
        target=lambda: answers.append(service.on_task(TaskRequest(op="plan", object_ids=[1], box_id=2)))
    )
    first.start()
    assert started.wait(5.0)
    second = service.on_task(TaskRequest(op="plan", object_ids=[1], box_id=2))
    assert not second.ok and "still planning" in second.reason and "plan started" in second.reason
    confirm = service.on_task(TaskRequest(op="confirm", plan_id="p"))
    assert not confirm.ok and "still planning" in confirm.reason
    assert service.on_task(TaskRequest(op="cancel")).ok and first.is_alive()  # answered while the plan still runs
    release.set()
    first.join(5.0)
    assert answers and answers[0].ok
    assert service.on_task(TaskRequest(op="confirm", plan_id="p")).ok  # the slot is free again


def test_a_refusal_names_the_object_no_stand_point_serves(ik: ArmIk) -> None:
    grid = OccupancyGrid.empty(EXTENT, 0.03)
    cells = grid.cells.copy()
    rc = grid.cell_of(np.array([[1.0, 1.0]]))[0]
    cells[rc[0] - 12 : rc[0] + 13, rc[1] - 12 : rc[1] + 13] = True  # a 0.75 m block around the second bottle
    grid = grid.with_cells(cells)
    tops = np.array([[2.0, -0.25, 0.06], [1.0, 1.0, 0.06]])
    with pytest.raises((StandPointError, RouteError), match="selected object 2 cannot be served on its own"):
        plan_legs(grid, tops, np.array([2.0, 0.0, 0.035]), np.zeros(3), algorithm="astar", config=PLAN, arm=ARM, ik=ik)


def test_only_a_silent_robot_before_the_grasp_is_tried_again() -> None:
    from local_site.planning.service import starved_before_grasp

    assert starved_before_grasp(
        "move_above_pick: gripper open refused: no answer: Timeout on farside/youbot/arm/gripper"
    )
    assert starved_before_grasp("move_above_pick: program 5f55e3aa ended as running: ")
    assert not starved_before_grasp("ascend: no answer: Timeout on farside/youbot/arm/program")  # holding it: no
    assert not starved_before_grasp("move_above_pick: (0.700, 0.000, 0.130) has no IK solution")  # not the host's fault
