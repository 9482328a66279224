"""Perception on real MuJoCo renders of the pick-and-place world: the overhead camera's
calibration from the floor markers, the colour + depth detector, the tracker's ids, and the
floor map from depth and from the HSV mask. Ground truth comes from the generated layout."""

from __future__ import annotations

import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from common.camera_model import PinholeIntrinsics  # noqa: E402
from common.image_codec import depth_m_to_mm, depth_mm_to_m  # noqa: E402
from local_site.perception.calibration import CalibrationError, calibrate  # noqa: E402
from local_site.perception.detector import ColourDepthDetector, Detection  # noqa: E402
from local_site.perception.service import DEFAULT_CLASSES, MARKER_HSV, MARKERS_XY_M  # noqa: E402
from local_site.perception.tracker import Tracker  # noqa: E402
from local_site.planning.floor_map import FloorMapConfig, floor_grid  # noqa: E402
from local_site.planning.occupancy import OccupancyGrid  # noqa: E402
from remote_site import scenario_world as sw  # noqa: E402
from remote_site.depth_noise import DepthNoise, DepthNoiseConfig  # noqa: E402
from remote_site.rendering import RgbdRenderer  # noqa: E402
from remote_site.world import load_scene  # noqa: E402

WORLD = sw.WorldSpec("medium", 3, 4)


@pytest.fixture(scope="module")
def frame() -> dict:
    model = load_scene(world=WORLD.text())
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    with RgbdRenderer(model, camera_name="overhead", width=1280, height=960) as r:
        rgb, depth = r.render(data)
        truth_wfc = r.world_from_camera(data)
        k = r.intrinsics
    depth = DepthNoise(DepthNoiseConfig(enabled=True), seed=3).apply(depth)
    depth = depth_mm_to_m(depth_m_to_mm(depth))  # as it arrives: 16-bit millimetres
    intr = PinholeIntrinsics(k.width, k.height, k.fx, k.fy, k.cx, k.cy)
    return {"rgb": rgb, "depth": depth, "intr": intr, "truth_wfc": truth_wfc, "layout": sw.layout(WORLD)}


def test_the_local_site_markers_are_the_ones_the_world_has() -> None:
    assert np.allclose(MARKERS_XY_M, sw.FLOOR_MARKERS_XY_M)


def test_calibration_from_four_floor_markers_finds_the_camera(frame: dict) -> None:
    cal = calibrate(frame["rgb"], frame["intr"], MARKERS_XY_M, MARKER_HSV)
    assert cal.rms_px < 1.0
    assert np.linalg.norm(cal.world_from_camera[:3, 3] - frame["truth_wfc"][:3, 3]) < 0.02
    r = cal.world_from_camera[:3, :3].T @ frame["truth_wfc"][:3, :3]
    assert math.degrees(math.acos(np.clip((np.trace(r) - 1) / 2, -1, 1))) < 0.3
    # the homography maps the marker pixels back onto the surveyed floor points
    from local_site.planning.homography import image_to_floor

    assert np.max(np.abs(image_to_floor(cal.floor_from_image, cal.marker_px) - np.array(MARKERS_XY_M))) < 1e-6


def test_calibration_refuses_when_markers_are_missing(frame: dict) -> None:
    rgb = frame["rgb"].copy()
    rgb[:, :300] = 128  # hide the markers on the left of the image
    with pytest.raises(CalibrationError, match="found 2 floor markers"):
        calibrate(rgb, frame["intr"], MARKERS_XY_M, MARKER_HSV)


def test_detector_finds_each_bottle_and_the_box_within_a_few_mm(frame: dict) -> None:
    cal = calibrate(frame["rgb"], frame["intr"], MARKERS_XY_M, MARKER_HSV)
    detector = ColourDepthDetector({k: [tuple(map(tuple, r)) for r in v] for k, v in DEFAULT_CLASSES.items()})
    found = detector.detect(frame["rgb"], frame["depth"], frame["intr"], cal.world_from_camera)
    lay = frame["layout"]
    labels = sorted(d.label for d in found)
    assert labels == sorted([*list(sw.OBJECT_COLOURS)[:3], "box"])  # the wrist marker (high up) is not a box
    for d in found:
        if d.label == "box":
            assert np.linalg.norm(d.position_in_world_m[:2] - lay.box_xy) < 0.005
            err = (d.yaw_rad - lay.stand_pose[2]) % (math.pi / 2)  # the box is square: its yaw is known mod 90 degrees
            assert min(err, math.pi / 2 - err) < math.radians(3)
            continue
        truth = lay.objects_xy[list(sw.OBJECT_COLOURS).index(d.label)]
        assert np.linalg.norm(d.position_in_world_m[:2] - truth) < 0.006  # the gripper opens 9 mm wider than a bottle
        assert abs(d.position_in_world_m[2] - 2 * sw.BOTTLE_HALF_HEIGHT_M) < 0.01  # the top face


def test_floor_map_from_depth_covers_every_obstacle_and_leaves_the_start_free(frame: dict) -> None:
    cal = calibrate(frame["rgb"], frame["intr"], MARKERS_XY_M, MARKER_HSV)
    cfg = FloorMapConfig()
    grid = floor_grid(frame["rgb"], frame["depth"], frame["intr"], cal, (0.0, 0.0), cfg)
    boxes = [(str(i), (x, y), (hx, hy), 0.0) for i, (x, y, hx, hy, _) in enumerate(frame["layout"].obstacles)]
    # every cell whose centre is inside an obstacle is occupied
    inner = OccupancyGrid.from_boxes(
        [(n, c, (h[0] - cfg.resolution_m, h[1] - cfg.resolution_m), y) for n, c, h, y in boxes],
        cfg.extent_m,
        cfg.resolution_m,
    )
    assert not np.any(inner.cells & ~grid.cells)
    # and the floor is not: outside obstacles (grown by two cells) and the task site, nothing
    outer = OccupancyGrid.from_boxes(boxes, cfg.extent_m, cfg.resolution_m).inflate(2 * cfg.resolution_m)
    site = grid.center_of(np.argwhere(grid.cells & ~outer.cells))
    assert np.all(np.linalg.norm(site - np.array(frame["layout"].box_xy), axis=1) < 0.4)
    assert not grid.occupied_at(np.array([[0.0, 0.0], [0.3, 0.0]])).any()  # the robot is not an obstacle


def test_floor_map_from_the_hsv_mask_covers_every_obstacle(frame: dict) -> None:
    cal = calibrate(frame["rgb"], frame["intr"], MARKERS_XY_M, MARKER_HSV)
    cfg = FloorMapConfig(source="hsv")
    grid = floor_grid(frame["rgb"], frame["depth"], frame["intr"], cal, (0.0, 0.0), cfg)
    for x, y, hx, hy, _ in frame["layout"].obstacles:
        assert grid.occupied_at(np.array([[x, y], [x + 0.8 * hx, y + 0.8 * hy], [x - 0.8 * hx, y - 0.8 * hy]])).all()


def det(label: str, x: float, y: float) -> Detection:
    return Detection(label, np.array([x, y, 0.06]), 50, (0.0, 0.0))


def test_tracker_keeps_ids_across_frames_and_shuffled_detections() -> None:
    t = Tracker(gate_m=0.08)
    first = {
        tr.label + str(round(tr.position_in_world_m[0], 1)): tr.id
        for tr in t.update([det("red", 1.0, 0.0), det("red", 1.2, 0.0), det("green", 1.1, 0.3)])
    }
    for k in range(5):  # noisy, in another order, the reds near each other
        tracks = t.update(
            [det("green", 1.1 + 0.01 * k, 0.3), det("red", 1.2 - 0.005 * k, 0.01), det("red", 1.0 + 0.005 * k, -0.01)]
        )
    by_id = {tr.id: tr for tr in tracks}
    assert len(by_id) == 3
    assert by_id[first["red1.0"]].position_in_world_m[0] < by_id[first["red1.2"]].position_in_world_m[0]
    assert by_id[first["green1.1"]].label == "green"
    assert all(tr.hits == 6 for tr in tracks)


def test_tracker_starts_new_tracks_outside_the_gate_and_drops_lost_ones() -> None:
    t = Tracker(gate_m=0.08, max_misses=2)
    (a,) = t.update([det("red", 1.0, 0.0)])
    tracks = t.update([det("red", 1.5, 0.0)])  # too far to be the same bottle
    assert {tr.id for tr in tracks} == {a.id, a.id + 1}
    for _ in range(3):
        tracks = t.update([det("red", 1.5, 0.0)])
    assert [tr.id for tr in tracks] == [a.id + 1]  # the first one was missed 3 > 2 times


def test_frozen_tracks_are_kept_while_unseen() -> None:
    t = Tracker(max_misses=1)
    (a,) = t.update([det("yellow", 0.5, 0.5)])
    t.freeze(a.id)
    for _ in range(5):
        tracks = t.update([])
    assert [tr.id for tr in tracks] == [a.id]
