"""The simulated youBot: the one boundary between farside and MuJoCo physics.

It knows where the arm, gripper and base live in the scene's MjModel and offers what a
hardware driver would: read joints, command joint references, finger positions and base
velocities, step time. The driver service decides *what* to command; this class only
applies it, clamped to the actuators' ranges.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from common.camera_model import world_from_camera_cv
from common.robot_model import ARM_JOINTS, BASE_JOINTS, GRIPPER_CLOSED_M, GRIPPER_JOINTS, GRIPPER_OPEN_M
from common.transforms import invert, planar_pose, pos_quat_from_pose, pose


BASE_HOLD_GAIN_1_S = 20.0  # position hold of a stopped base (wheel motors holding their angle)


def _ids(model: mujoco.MjModel, kind: mujoco.mjtObj, names: tuple[str, ...]) -> np.ndarray:
    ids = np.array([mujoco.mj_name2id(model, kind, n) for n in names])
    if np.any(ids < 0):
        missing = [n for n, i in zip(names, ids) if i < 0]
        raise ValueError(f"the scene has no {kind.name} named {missing}")
    return ids


class YoubotSim:
    def __init__(self, model: mujoco.MjModel, *, timestep_s: float) -> None:
        model.opt.timestep = timestep_s
        self.model, self.data = model, mujoco.MjData(model)
        J = mujoco.mjtObj
        arm_j, grip_j, base_j = (_ids(model, J.mjOBJ_JOINT, n) for n in (ARM_JOINTS, GRIPPER_JOINTS, BASE_JOINTS))
        self._arm_q, self._arm_v = model.jnt_qposadr[arm_j], model.jnt_dofadr[arm_j]
        self._grip_q = model.jnt_qposadr[grip_j]
        self._base_q, self._base_v = model.jnt_qposadr[base_j], model.jnt_dofadr[base_j]
        self._arm_act = _ids(model, J.mjOBJ_ACTUATOR, tuple(f"{n}_pos" for n in ARM_JOINTS))
        self._grip_act = _ids(model, J.mjOBJ_ACTUATOR, tuple(f"{n}_pos" for n in GRIPPER_JOINTS))
        self._base_act = _ids(model, J.mjOBJ_ACTUATOR, ("base_x_vel", "base_y_vel", "base_yaw_vel"))
        self._ee_site = _ids(model, J.mjOBJ_SITE, ("ee",))[0]
        self._robot_root = _ids(model, J.mjOBJ_BODY, ("base_link",))[0]
        self.camera_names = tuple(mujoco.mj_id2name(model, J.mjOBJ_CAMERA, i) for i in range(model.ncam))
        self.free_bodies = tuple(
            mujoco.mj_id2name(model, J.mjOBJ_BODY, model.jnt_bodyid[j])
            for j in range(model.njnt)
            if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE
        )
        self._free_body_ids = _ids(model, J.mjOBJ_BODY, self.free_bodies) if self.free_bodies else np.zeros(0, int)
        robot_geoms = model.body_rootid[model.geom_bodyid] == self._robot_root
        self._static_boxes = np.array(
            [
                g
                for g in range(model.ngeom)
                if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX
                and not robot_geoms[g]
                and mujoco.mj_id2name(model, J.mjOBJ_GEOM, g)
                # fixed, or an obstacle that moves (the box --disturb obstacle drops)
                and (
                    model.body_dofnum[model.geom_bodyid[g]] == 0
                    or mujoco.mj_id2name(model, J.mjOBJ_GEOM, g).startswith("obstacle")
                )
            ],
            dtype=int,
        )
        self.static_box_names = tuple(mujoco.mj_id2name(model, J.mjOBJ_GEOM, g) for g in self._static_boxes)
        self._obstacle_geoms = {
            i for i in range(model.ngeom) if (mujoco.mj_id2name(model, J.mjOBJ_GEOM, i) or "").startswith("obstacle")
        }
        self._hold_pose: np.ndarray | None = None
        self.arm_reference(self.arm_position)
        self.gripper_reference(GRIPPER_OPEN_M)
        mujoco.mj_forward(model, self.data)

    # --- reading ---------------------------------------------------------------------

    @property
    def time_s(self) -> float:
        return float(self.data.time)

    @property
    def arm_position(self) -> np.ndarray:
        return self.data.qpos[self._arm_q].copy()

    @property
    def arm_velocity(self) -> np.ndarray:
        return self.data.qvel[self._arm_v].copy()

    @property
    def gripper_width_m(self) -> float:
        """The gap between the finger pads (sum of both slides)."""
        return float(np.sum(self.data.qpos[self._grip_q]))

    @property
    def base_pose(self) -> np.ndarray:
        """World (x, y, yaw)."""
        return self.data.qpos[self._base_q].copy()

    @property
    def base_twist(self) -> np.ndarray:
        """Measured (vx, vy, wz) in the base frame."""
        vx_w, vy_w, wz = self.data.qvel[self._base_v]
        yaw = self.data.qpos[self._base_q[2]]
        c, s = math.cos(yaw), math.sin(yaw)
        return np.array([c * vx_w + s * vy_w, -s * vx_w + c * vy_w, wz])

    def ee_in_base(self) -> tuple[np.ndarray, np.ndarray]:
        """End-effector (position, quaternion w,x,y,z) in the base frame."""
        world_from_ee = pose(self.data.site_xmat[self._ee_site].reshape(3, 3), self.data.site_xpos[self._ee_site])
        x, y, yaw = self.base_pose
        return pos_quat_from_pose(invert(planar_pose(x, y, yaw)) @ world_from_ee)

    def world_from_cameras(self) -> np.ndarray:
        return np.array(
            [world_from_camera_cv(self.data.cam_xpos[i], self.data.cam_xmat[i]) for i in range(self.model.ncam)]
        ).reshape(-1, 4, 4)

    def free_body_poses(self) -> tuple[np.ndarray, np.ndarray]:
        ids = self._free_body_ids
        return self.data.xpos[ids].copy().reshape(-1, 3), self.data.xquat[ids].copy().reshape(-1, 4)

    def static_boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """World poses (K, 4, 4) and half sizes (K, 3) of the static box geoms of the world."""
        ids = self._static_boxes
        poses = np.array([pose(self.data.geom_xmat[g].reshape(3, 3), self.data.geom_xpos[g]) for g in ids]).reshape(
            -1, 4, 4
        )
        return poses, self.model.geom_size[ids].copy().reshape(-1, 3)

    def place_free_body(
        self, name: str, position_m: tuple[float, float, float | None], *, yaw_rad: float | None = None
    ) -> None:
        """Move a free body (a disturbance): to ``position_m`` (z None: its height now), at
        rest, upright at ``yaw_rad`` if given, else as it was turned."""
        joint = self.model.body_jntadr[_ids(self.model, mujoco.mjtObj.mjOBJ_BODY, (name,))[0]]
        q, v = self.model.jnt_qposadr[joint], self.model.jnt_dofadr[joint]
        x, y, z = position_m
        self.data.qpos[q : q + 3] = [x, y, self.data.qpos[q + 2] if z is None else z]
        if yaw_rad is not None:
            self.data.qpos[q + 3 : q + 7] = [math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2)]
        self.data.qvel[v : v + 6] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def robot_obstacle_contacts(self) -> int:
        """Contacts between any robot geom and any obstacle geom right now."""
        count = 0
        robot_bodies = self.model.body_rootid == self._robot_root
        for c in self.data.contact[: self.data.ncon]:
            g1, g2 = int(c.geom1), int(c.geom2)
            b1, b2 = self.model.geom_bodyid[g1], self.model.geom_bodyid[g2]
            if (robot_bodies[b1] and g2 in self._obstacle_geoms) or (robot_bodies[b2] and g1 in self._obstacle_geoms):
                count += 1
        return count

    # --- commanding (clamped to the actuators' ranges) ---------------------------------

    def arm_reference(self, q_rad: np.ndarray) -> None:
        lo, hi = self.model.actuator_ctrlrange[self._arm_act].T
        self.data.ctrl[self._arm_act] = np.clip(q_rad, lo, hi)

    def gripper_reference(self, width_m: float) -> None:
        per_finger = float(np.clip(width_m / 2.0, GRIPPER_CLOSED_M, GRIPPER_OPEN_M))
        self.data.ctrl[self._grip_act] = per_finger

    def base_velocity(self, twist_in_base: np.ndarray) -> None:
        """Command a base-frame (vx, vy, wz); the planar joints take world-frame velocities.

        A zero command holds the base where it stopped, as the youBot's wheel motors hold
        their angle: without it, the arm's reaction forces would make the base creep.
        """
        vx, vy, wz = twist_in_base
        yaw = self.data.qpos[self._base_q[2]]
        c, s = math.cos(yaw), math.sin(yaw)
        world = np.array([c * vx - s * vy, s * vx + c * vy, wz])
        if np.any(twist_in_base):
            self._hold_pose = None
        else:
            if self._hold_pose is None:
                self._hold_pose = self.base_pose
            world = np.clip(BASE_HOLD_GAIN_1_S * (self._hold_pose - self.base_pose), -0.05, 0.05)
        lo, hi = self.model.actuator_ctrlrange[self._base_act].T
        self.data.ctrl[self._base_act] = np.clip(world, lo, hi)

    def step(self) -> None:
        mujoco.mj_step(self.model, self.data)
