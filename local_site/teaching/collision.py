"""Collision checks for planned arm motions: coal through Pinocchio, never hand-rolled.

The robot's collision geoms come from the shared MJCF (``pin.buildGeomFromMJCF``); the
world is a list of static obstacles, read from a scene MJCF (every geom welded to the
world: table, plate, floor, boxes) or built by the caller. Pairs checked:
- every arm geom (links 1..5 and fingers) against every obstacle, with a clearance margin;
- every arm geom against the base geoms and against arm geoms that are not adjacent
  (same joint, parent/child or sibling joints touch by construction and are excluded).
The floor is an obstacle here even though the simulator lets the arm pass through it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import coal
import mujoco
import numpy as np
import pinocchio as pin

from common.robot_model import ARM_JOINTS, GRIPPER_JOINTS, GRIPPER_OPEN_M, ROBOT_MJCF, ArmKinematics


class CollisionModelError(ValueError):
    """A scene that cannot be turned into collision obstacles."""


@dataclass(frozen=True)
class Obstacle:
    name: str
    geometry: coal.CollisionGeometry
    base_from_obstacle: np.ndarray  # 4x4


def _coal_shape(geom_type: int, size: np.ndarray, name: str) -> coal.CollisionGeometry:
    """The coal shape of a MuJoCo primitive (MuJoCo sizes are half sizes, coal's are full)."""
    kind = mujoco.mjtGeom
    if geom_type == kind.mjGEOM_BOX:
        return coal.Box(*(2.0 * size[:3]))
    if geom_type == kind.mjGEOM_PLANE:
        return coal.Halfspace(np.array([0.0, 0.0, 1.0]), 0.0)  # solid below the plane's z = 0
    if geom_type == kind.mjGEOM_SPHERE:
        return coal.Sphere(size[0])
    if geom_type == kind.mjGEOM_CAPSULE:
        return coal.Capsule(size[0], 2.0 * size[1])
    if geom_type == kind.mjGEOM_CYLINDER:
        return coal.Cylinder(size[0], 2.0 * size[1])
    raise CollisionModelError(f"static geom {name!r}: type {kind(geom_type).name} is not supported")


def workcell_obstacles(boxes: list[tuple[str, tuple[float, ...], tuple[float, ...]]]) -> list[Obstacle]:
    """The workcell as the local site knows it (deploy/local_site.toml): axis-aligned boxes
    (name, centre, half size) in the base frame, plus the floor. The local site never reads
    the remote site's world file: what it plans around is what its operator configured."""
    obstacles = [Obstacle("floor", coal.Halfspace(np.array([0.0, 0.0, 1.0]), 0.0), np.eye(4))]
    for name, centre, half in boxes:
        if len(centre) != 3 or len(half) != 3 or min(half) <= 0 or not np.all(np.isfinite([*centre, *half])):
            raise CollisionModelError(f"workcell box {name!r}: need a finite centre and positive half sizes")
        placement = np.eye(4)
        placement[:3, 3] = centre
        obstacles.append(Obstacle(name, coal.Box(*(2.0 * np.asarray(half, float))), placement))
    return obstacles


def scene_obstacles(mjcf_path: Path, *, base_from_world: np.ndarray | None = None) -> list[Obstacle]:
    """Every collidable geom welded to the world in ``mjcf_path``, posed in the robot base frame.

    ``base_from_world`` is the inverse of the base's pose in the scene (identity at the
    start pose). Free bodies (graspable objects) are not obstacles.
    """
    try:
        model = mujoco.MjModel.from_xml_path(str(mjcf_path))
    except ValueError as exc:  # MuJoCo reports parse errors as ValueError
        raise CollisionModelError(f"cannot load scene {mjcf_path}: {exc}") from exc
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    base_from_world = np.eye(4) if base_from_world is None else np.asarray(base_from_world, dtype=float)
    out = []
    for g in range(model.ngeom):
        static = model.body_weldid[model.geom_bodyid[g]] == 0
        visual_only = model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0
        if not static or visual_only:
            continue
        name = model.geom(g).name or f"geom_{g}"
        world_from_geom = np.eye(4)
        world_from_geom[:3, :3] = data.geom_xmat[g].reshape(3, 3)
        world_from_geom[:3, 3] = data.geom_xpos[g]
        out.append(
            Obstacle(
                name, _coal_shape(int(model.geom_type[g]), model.geom_size[g], name), base_from_world @ world_from_geom
            )
        )
    return out


class CollisionChecker:
    """Which arm geoms touch the world or the robot itself at a joint configuration."""

    def __init__(
        self,
        kinematics: ArmKinematics,
        obstacles: list[Obstacle],
        *,
        clearance_m: float = 0.002,
        finger_opening_m: float = GRIPPER_OPEN_M,
        robot_mjcf: Path = ROBOT_MJCF,
    ) -> None:
        if clearance_m < 0:
            raise ValueError(f"clearance_m must be >= 0, got {clearance_m}")
        self.kinematics = kinematics
        model = kinematics.model
        self._model, self._data = model, model.createData()
        self.geom_model = pin.buildGeomFromMJCF(model, str(robot_mjcf), pin.GeometryType.COLLISION)
        arm_joints = {model.getJointId(n) for n in (*ARM_JOINTS, *GRIPPER_JOINTS)}
        robot = list(range(len(self.geom_model.geometryObjects)))
        arm = [i for i in robot if self.geom_model.geometryObjects[i].parentJoint in arm_joints]
        # Fingers are checked open by default: the widest they get, so the check is conservative.
        self._finger_idx_q = [model.joints[model.getJointId(n)].idx_q for n in GRIPPER_JOINTS]
        self._finger_opening_m = float(finger_opening_m)

        pin.framesForwardKinematics(model, self._data, kinematics.full_q(np.zeros(5)))
        world_from_base = self._data.oMf[model.getFrameId("base_link")]
        world = []
        for obstacle in obstacles:
            placement = world_from_base * pin.SE3(np.asarray(obstacle.base_from_obstacle, dtype=float))
            world.append(
                self.geom_model.addGeometryObject(pin.GeometryObject(obstacle.name, 0, 0, placement, obstacle.geometry))
            )

        pairs = [(a, o) for a in arm for o in world]
        pairs += [
            (a, b)
            for a in arm
            for b in robot  # each arm/base and arm/arm pair once
            if (b not in arm or a < b) and not self._adjacent(a, b)
        ]
        margins = []
        for a, b in pairs:
            self.geom_model.addCollisionPair(pin.CollisionPair(a, b))
            margins.append(clearance_m if b in world else 0.0)
        objs = self.geom_model.geometryObjects
        self.pair_names: list[tuple[str, str]] = [(objs[a].name, objs[b].name) for a, b in pairs]
        self.geom_data = pin.GeometryData(self.geom_model)
        for request, margin in zip(self.geom_data.collisionRequests, margins):
            request.security_margin = margin

    def _adjacent(self, a: int, b: int) -> bool:
        ja = self.geom_model.geometryObjects[a].parentJoint
        jb = self.geom_model.geometryObjects[b].parentJoint
        parents = self._model.parents
        return ja == jb or parents[ja] == jb or parents[jb] == ja or parents[ja] == parents[jb]

    def collisions(self, q_arm_rad: np.ndarray) -> list[str]:
        """``"<arm geom> vs <other geom>"`` for every pair in contact (or within the clearance)."""
        q = self.kinematics.full_q(q_arm_rad)
        q[self._finger_idx_q] = self._finger_opening_m
        if not pin.computeCollisions(self._model, self._data, self.geom_model, self.geom_data, q, False):
            return []
        return [
            f"{a} vs {b}"
            for (a, b), result in zip(self.pair_names, self.geom_data.collisionResults)
            if result.isCollision()
        ]
