"""The AR preview's virtual robot lines up with the simulated robot when the joints agree."""

from __future__ import annotations

import cv2
import mujoco
import numpy as np
import pytest

from common.camera_model import intrinsics_from_fovy
from common.robot_model import ARM_JOINTS
from common.transforms import invert, planar_pose
from local_site.teaching.ar_preview import RobotOverlay, draw_path
from remote_site.rendering import RgbdRenderer
from remote_site.world import load_scene

W, H = 320, 240


def _robot_mask(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """Pixels where MuJoCo sees a robot geom (segmentation render of the same camera)."""
    with mujoco.Renderer(model, H, W) as renderer:
        renderer.enable_segmentation_rendering()
        renderer.update_scene(data, camera="main")
        seg = renderer.render()
    root = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "base_link")
    geom_ids = seg[..., 0]
    robot_geoms = np.flatnonzero(model.body_rootid[model.geom_bodyid] == root)
    visible = model.geom_rgba[:, 3] > 0
    return np.isin(geom_ids, robot_geoms[visible[robot_geoms]]) & (seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM)


@pytest.mark.parametrize("q", [np.zeros(5), np.array([0.4, 0.5, 0.7, 0.6, 0.3]), np.array([-0.8, 0.2, 1.0, 0.9, -1.0])])
def test_overlay_covers_the_rendered_robot(q):
    model = load_scene()
    data = mujoco.MjData(model)
    for name, value in zip(ARM_JOINTS, q):
        data.joint(name).qpos[0] = value
    data.joint("base_x").qpos[0], data.joint("base_yaw").qpos[0] = (
        -0.2,
        0.2,
    )  # moved (clear of the table): poses are base-relative
    mujoco.mj_forward(model, data)
    with RgbdRenderer(model, camera_name="main", width=W, height=H) as r:
        rgb, _ = r.render(data)
        world_from_camera = r.world_from_camera(data)
    base_from_camera = invert(planar_pose(-0.2, 0.0, 0.2)) @ world_from_camera
    intr = intrinsics_from_fovy(W, H, float(model.cam_fovy[model.camera("main").id]))
    truth = _robot_mask(model, data)
    overlay = np.zeros((H, W), np.uint8)
    for polygon in RobotOverlay().silhouettes(q, intr, base_from_camera):
        cv2.fillConvexPoly(overlay, np.round(polygon * 16).astype(np.int32), 1, shift=4)
    overlay = overlay > 0
    covered = (truth & overlay).sum() / truth.sum()  # the robot is under the overlay...
    near = cv2.dilate(truth.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    inside = (overlay & near).sum() / overlay.sum()  # ...and the overlay is on the robot
    assert covered > 0.97 and inside > 0.97, (covered, inside)


def test_taught_points_land_where_they_project():
    intr = intrinsics_from_fovy(W, H, 58.0)
    base_from_camera = np.eye(4)
    point = np.array([[0.0, 0.0, 1.0]])  # on the optical axis, 1 m ahead
    image = draw_path(np.zeros((H, W, 3), np.uint8), intr, base_from_camera, taught_in_base=point)
    ys, xs = np.nonzero(image.max(axis=2))
    assert abs(np.median(xs) - intr.cx) < 8 and abs(np.median(ys) - intr.cy) < 8
